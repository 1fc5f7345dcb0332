"""The iMG benchmark harness (``python -m img_core.bench``): the paper's experiments, its data
and tables. Not part of the library: no module outside ``img_core.bench`` imports it."""
