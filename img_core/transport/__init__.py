"""Optimal transport between point sets (entropic Sinkhorn): the matching every step trains on."""
