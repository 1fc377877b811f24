"""Scene preparation: dataset converters, .sens reader, mask import / SAM, the synthetic scene, input checks.

Uses ``cues3d_ns.core`` and ``cues3d_ns.io``; never nerfstudio."""
