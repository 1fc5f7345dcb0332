"""Geometry on arrays, shared by the steps: mesh operations, sampling, normalisation, the cloud's
measures, local surface fits, hole filling, relaxation, inliers and the evaluation metrics."""
