"""img-capture's application: depth recordings and cameras in, isomorphic meshes out.

In data-flow order: ``sources`` read recordings and cameras into ``frames`` (DepthFrame);
``rig`` and ``live`` turn a turntable while a camera takes views; ``fusion`` makes one upright,
turntable-centred cloud of the views; ``app`` hands the cloud to iMG (``img_core``) and writes
the outputs, with the pictures of ``outputs`` (preview.png, the Rerun log); ``batch`` runs many
inputs into one dataset; ``cli`` is the command line. ``synth`` writes test recordings the way
real recorders do.
"""
