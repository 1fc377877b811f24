"""Every file, folder and key name the package reads or writes, and the stuff classes: defined here once.

A scene folder (``cues3d convert``, ``cues3d synth``, ``cues3d masks``)::

    SCENE/transforms.json  images/  instances/  semantics/  classes.txt  [depth/]
    SCENE/gt/              instance/ semantic/ depth/ (+ intrinsics.json)  classes.json  points.ply
                           points_labels.txt  [mesh.ply  instances.json]

A run folder (``ns-train cues3d``, then ``cues3d vote / query / export / eval``)::

    RUN/config.yml  nerfstudio_models/  phase2_summary.json  phase2_masks.npz  [corrected_instances/]
    RUN/semantic_votes.npz + .json  instance_classes.json  eval.json  eval_frames.png  eval_3d/
"""

from __future__ import annotations

from cues3d_ns.core.semantics import DEFAULT_STUFF

# ---------------------------------------------------------------------------------------------------- classes
STUFF_CLASSES = DEFAULT_STUFF
"""Classes that are stuff (panoptic evaluation, ScanNet convention), by name, in every label set and the synth."""

# ---------------------------------------------------------------------------------------------------- scene
TRANSFORMS_FILE = "transforms.json"
IMAGES_DIR = "images"
INSTANCE_KEY = "instance_file_path"
"""transforms.json frame key of a frame's 2D instance mask."""
SEMANTIC_KEY = "semantic_file_path"
"""transforms.json frame key of a frame's 2D semantic map."""
INSTANCE_DIR = "instances"
"""Default folder of the 2D instance masks, ``<image stem>.png``."""
SEMANTIC_DIR = "semantics"
"""Default folder of the 2D semantic maps, ``<image stem>.png``."""
CLASSES_FILE = "classes.txt"
"""One class name per line, line 0 'unlabeled'."""
MASKS_RUN_STATE = ".cues3d_masks_run.json"
"""In instances/ while a resumable ``cues3d masks sam`` run is unfinished."""

# ---------------------------------------------------------------------------------------------------- scene/gt
GT_DIR = "gt"
GT_INSTANCE_DIR = "instance"
GT_SEMANTIC_DIR = "semantic"
GT_DEPTH_DIR = "depth"
"""GT/depth/<stem>.png (uint16 millimetres, 0 = invalid) or <stem>.npy (float32 metres)."""
GT_DEPTH_INTRINSICS_FILE = "intrinsics.json"
"""GT/depth/intrinsics.json: fl_x fl_y cx cy w h of the depth camera."""
GT_CLASSES_FILE = "classes.json"
"""GT/classes.json: [{"id", "name", "stuff", "benchmark_id"?}]."""
GT_POINTS_FILE = "points.ply"
GT_POINT_LABELS_FILE = "points_labels.txt"
"""One GT label per point of points.ply, ScanNet encoding class * 1000 + instance."""
GT_MESH_FILE = "mesh.ply"
GT_INSTANCES_FILE = "instances.json"
SCENE_INPUT_FOLDERS = (GT_DIR, INSTANCE_DIR, SEMANTIC_DIR, IMAGES_DIR)
"""A scene's input folders, which output options refuse to write into."""

# ---------------------------------------------------------------------------------------------------- run
PHASE2_SUMMARY_FILE = "phase2_summary.json"
PHASE2_MASKS_FILE = "phase2_masks.npz"
CORRECTED_MAPS_DIR = "corrected_instances"
VOTES_FILE = "semantic_votes.npz"
INSTANCE_CLASSES_FILE = "instance_classes.json"
EVAL_FILE = "eval.json"
EVAL_FIGURE_FILE = "eval_frames.png"
EVAL_PREDICTIONS_DIR = "eval_3d"
"""Beside eval.json: <section>.npz per 3D row."""
DISAMBIGUATE_DIR = "disambiguate"
DEMO_REPORT_FILE = "demo_report.json"
LABELLED_POINTS_FILE = "labelled_points.ply"

# ---------------------------------------------------------------------------------------------------- batches
SUMMARY_MD = "summary.md"
SUMMARY_CSV = "summary.csv"
