"""Pure numpy/torch algorithms: losses, disambiguation, 3D masks, semantics, geometry, CLIP features, metrics.

Imports nothing of the package outside ``cues3d_ns.core`` and never nerfstudio (``tests/method/test_layers.py``).
"""
