"""Step 3 of iMG, fine local mapping: blocks -> local meshes -> batched MLPs -> fused R3."""
