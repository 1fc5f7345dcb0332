"""The three iMG steps, each deforming the mesh of the one before: global mapping (R1, one MLP on
the whole cloud), coarse mapping (R2, 32 local MLPs) and fine mapping (R3, adaptive blocks)."""
