"""File formats and names: PLY, label maps, export writers, crash-safe writes, and the layout (every file, folder
and key name the package reads or writes, defined once). Imports only ``cues3d_ns.core`` and ``cues3d_ns.io``."""
