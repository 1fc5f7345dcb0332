"""Batch mode: many scans in, one isomorphic-mesh dataset out (``img-capture --batch``).

In data-flow order: ``inputs`` expands the command's paths, folders and globs into items;
``keys`` names what each item's mesh depends on (its input's content and the mesh settings), so
that a rerun skips what is done; ``work`` meshes one item inside a worker process, exactly as the
single modes do; ``pool`` (processes on this machine) and ``ray_pool`` (actors on a Ray cluster)
run the items on warm workers; ``dataset`` writes each finished item and the stacked arrays
(read back by :mod:`img_core.dataset`); ``run`` drives it all.
"""
