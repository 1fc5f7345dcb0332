"""Training machinery: the batched MLPs, their optimiser, and the process's runtime settings."""
