"""``cues3d convert {scannet,replica,scannetpp}``: tyro turns each field docstring into --help."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional, Tuple

from cues3d_ns.data.convert.replica import convert_replica
from cues3d_ns.data.convert.scannet import convert_scannet
from cues3d_ns.data.convert.scannetpp import convert_scannetpp


def _size(width: int, height: int) -> Tuple[int, int]:
    return (int(width), int(height))


@dataclass
class ConvertScanNet:
    """Convert a ScanNet v2 / ScanNet200 scene (its .sens or SensReader export + label zips + scan files) to the cues3d layout."""

    src: Path
    """Scene folder scans/<scene>/ with <scene>.sens (read directly) or its SensReader export color/, pose/, intrinsic/ [depth/]; optionally label-filt/, instance-filt/."""
    dst: Path
    """Output scene folder (transforms.json, images/, gt/, classes.txt)."""
    stride: int = 1
    """Keep one frame in every STRIDE frames (ScanNet runs at 30 fps; 10 is a common choice, see docs/datasets.md)."""
    sharpest: bool = False
    """Keep the sharpest frame (variance of the Laplacian) of each STRIDE window instead of the first."""
    width: int = 640
    """Output image width (the paper scales every image to 640x480)."""
    height: int = 480
    """Output image height."""
    label_set: Literal["scannet20", "scannet200"] = "scannet20"
    """Class set of the GT: scannet20 (embedded) or scannet200 (needs --class-list)."""
    label_map: Optional[Path] = None
    """scannetv2-labels.combined.tsv (default: looked up next to the scene and two folders up)."""
    class_list: Optional[Path] = None
    """For scannet200: the benchmark's scannet200_constants.py, or an '<id> <name>' list in the TSV's id space."""
    scan_dir: Optional[Path] = None
    """Folder with <scene>_vh_clean_2.ply, <scene>.aggregation.json, <scene>_vh_clean_2.0.010000.segs.json (default: SRC)."""
    gt: bool = True
    """Write GT (2D maps, labelled vertices, classes); --no-gt converts images and poses only."""
    overwrite: bool = False
    """Write into a non-empty DST that is not an earlier cues3d convert output."""

    def main(self) -> None:
        convert_scannet(self.src, self.dst, stride=self.stride, size=_size(self.width, self.height),
                        label_set=self.label_set, label_map=self.label_map, class_list=self.class_list,
                        scan_dir=self.scan_dir, gt=self.gt, sharpest=self.sharpest, overwrite=self.overwrite)


@dataclass
class ConvertReplica:
    """Convert a Replica sequence (NICE-SLAM results/ + traj.txt, or Semantic-NeRF Sequence_N/) to the cues3d layout."""

    src: Path
    """Sequence folder: NICE-SLAM's Replica/<scene>/ or Semantic-NeRF's <scene>/[Sequence_1/]."""
    dst: Path
    """Output scene folder."""
    stride: int = 1
    """Keep one frame in every STRIDE frames."""
    sharpest: bool = False
    """Keep the sharpest frame of each STRIDE window instead of the first."""
    width: int = 640
    """Output image width."""
    height: int = 480
    """Output image height."""
    source_width: Optional[int] = None
    """Width the intrinsics refer to (default: 1200 for NICE-SLAM, the image width for Semantic-NeRF)."""
    source_height: Optional[int] = None
    """Height the intrinsics refer to (default: 680 for NICE-SLAM, the image height for Semantic-NeRF)."""
    fx: Optional[float] = None
    """Focal length x in source pixels (default: 600 NICE-SLAM; from --hfov for Semantic-NeRF)."""
    fy: Optional[float] = None
    """Focal length y in source pixels (default: as fx)."""
    cx: Optional[float] = None
    """Principal point x, pixel i's centre at i as in the renderers' configs (default: 599.5 NICE-SLAM; (W-1)/2 Semantic-NeRF); written +0.5 (nerfstudio convention)."""
    cy: Optional[float] = None
    """Principal point y, same convention (default: 339.5 NICE-SLAM; (H-1)/2 Semantic-NeRF); written +0.5."""
    hfov: float = 90.0
    """Horizontal field of view in degrees of the Semantic-NeRF renderings."""
    semantic_info: Optional[Path] = None
    """Replica's info_semantic.json (class names for Semantic-NeRF's semantic_class ids)."""
    overwrite: bool = False
    """Write into a non-empty DST that is not an earlier cues3d convert output."""

    def main(self) -> None:
        convert_replica(self.src, self.dst, stride=self.stride, size=_size(self.width, self.height),
                        width=self.source_width, height=self.source_height, fx=self.fx, fy=self.fy, cx=self.cx,
                        cy=self.cy, hfov=self.hfov, semantic_info=self.semantic_info, sharpest=self.sharpest,
                        overwrite=self.overwrite)


@dataclass
class ConvertScanNetpp:
    """Convert a ScanNet++ scene (DSLR or iPhone nerfstudio transforms + scans/ annotations) to the cues3d layout."""

    src: Path
    """Scene folder data/<scene_id>/ (with dslr/, iphone/, scans/), or its dslr/ or iphone/ folder."""
    dst: Path
    """Output scene folder."""
    device: Literal["dslr", "iphone"] = "dslr"
    """dslr or iphone."""
    transforms: Optional[Path] = None
    """transforms file (default DEVICE/nerfstudio/transforms.json; e.g. nerfstudio/transforms_undistorted.json)."""
    stride: int = 1
    """Keep one frame in every STRIDE frames."""
    width: int = 640
    """Output image width."""
    height: int = 480
    """Output image height."""
    undistort: bool = True
    """Undistort OPENCV_FISHEYE (DSLR) images to pinhole (official balance=0 rule); --no-undistort keeps the fisheye model."""
    include_test_frames: bool = True
    """Also convert the transforms' test_frames (those whose images exist)."""
    classes: Optional[Path] = None
    """Class list, one name per line (e.g. metadata/semantic_benchmark/top100_instance.txt); default: the scene's labels."""
    gt: bool = True
    """Write the labelled GT vertices from scans/."""
    overwrite: bool = False
    """Write into a non-empty DST that is not an earlier cues3d convert output."""

    def main(self) -> None:
        convert_scannetpp(self.src, self.dst, device=self.device, transforms=self.transforms, stride=self.stride,
                          size=_size(self.width, self.height), undistort=self.undistort,
                          include_test_frames=self.include_test_frames, classes=self.classes, gt=self.gt,
                          overwrite=self.overwrite)
