"""What a run leaves beside its meshes for people to look at: the preview sheet
(:mod:`capture.outputs.preview`, drawn by :mod:`capture.outputs.render`) and the Rerun
recording (:mod:`capture.outputs.rerun_log`)."""
