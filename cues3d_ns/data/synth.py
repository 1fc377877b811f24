"""Synthetic indoor room with ground truth: the CPU-sized stand-in for ScanNet.

Why this exists
---------------
Cues3D takes posed RGB images plus per-image 2D masks from a *zero-shot* segmenter (CropFormer / SAM style)
whose mask IDs are arbitrary in every image, and lifts them to globally consistent 3D instances.  Evaluating
that needs a scene with known 3D ground truth *and* 2D masks that fail the way real segmenters fail.  ScanNet
is far too heavy for a 2-core CPU box, so this module procedurally builds a small room and renders it with an
analytic, fully vectorised numpy ray caster (every surface is an axis-aligned box, so a slab test over all
boxes for all pixels of a frame is exact and fast).

What makes it a useful test bed rather than a toy:

* look-alike objects: four *identical* chairs (same geometry and texture, different position/orientation) and
  two identical tables.  Telling them apart is exactly what the method's 3D cues are for, since appearance
  cannot do it;
* small objects that a 2D segmenter often misses: in the default ``tabletop`` layout 16 small things (cups,
  books, toys, bottles; look-alikes among them) stand on the tables, two chair seats, the nightstand, the
  bookshelf, the bed and the sofa, ~20 to ~200 pixels at 160x120 (mean over the views they appear in), besides
  the boxes on the tables and the bedside lamp that the ``basic`` layout (the furniture room alone, 24 objects,
  :data:`LAYOUTS`) has as well;
* "stuff" (walls, floor, ceiling) that an entity segmenter segments too;
* procedural, view-independent (lambertian) textures everywhere, so a NeRF can recover the geometry;
* a simulated 2D segmenter (:func:`simulate_segmenter`) with per-frame ID shuffling, merges, splits, missed
  small masks, wobbly boundaries and unlabeled pixels; and a simulated open-vocabulary semantic segmenter
  with plausible, per-frame independent class confusions.  All rates live in :class:`SegmenterNoise`.

The scene layout (one of :data:`LAYOUTS`) and the camera path are fixed (so results are comparable across seeds);
``seed`` drives the simulated segmenter noise and the GT point sampling.  Everything is deterministic given the seed.

World frame: metres, z up, the room spans [0, 6] x [0, 5] x [0, 2.7].  Cameras follow nerfstudio / OpenGL
conventions (camera looks along -z, +y up, +x right, rays through pixel centres (u + 0.5, v + 0.5)).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from cues3d_ns.io import layout as scene_files
from cues3d_ns.io import safe_io

__all__ = [
    "CLASSES",
    "BASIC_CLASSES",
    "SMALL_CLASSES",
    "LAYOUTS",
    "DEFAULT_LAYOUT",
    "layout_objects",
    "layout_classes",
    "CONFUSIONS",
    "SegmenterNoise",
    "Scene",
    "build_scene",
    "camera_poses",
    "intrinsics",
    "render_frame",
    "cast_rays",
    "surface_colour",
    "write_ply",
    "simulate_segmenter",
    "simulate_semantics",
    "sample_surface_points",
    "generate_scene",
]

SYNTH_VERSION = 1

# --------------------------------------------------------------------------------------------------------------
# Classes (ScanNet-ish names).  Index 0 is "unlabeled"; wall / floor / ceiling are stuff classes, which the
# ScanNet instance benchmark excludes but an entity segmenter still segments.
# --------------------------------------------------------------------------------------------------------------
CLASSES: Tuple[str, ...] = (
    "unlabeled",
    "wall",
    "floor",
    "ceiling",
    "chair",
    "table",
    "bed",
    "sofa",
    "cabinet",
    "bookshelf",
    "lamp",
    "box",
    "picture",
    "door",
    # the small things of the "tabletop" layout (appended, so the basic layout's class ids are unchanged)
    "cup",
    "book",
    "toy",
    "bottle",
)
CLASS_ID: Dict[str, int] = {name: i for i, name in enumerate(CLASSES)}
BASIC_CLASSES: Tuple[str, ...] = CLASSES[: CLASS_ID["door"] + 1]
"""The class list of the basic layout (what ``classes.txt`` held before the small things existed)."""
SMALL_CLASSES: Tuple[str, ...] = CLASSES[len(BASIC_CLASSES):]

# Confusions a real open-vocabulary classifier makes: class -> [(confused class, relative weight), ...].
# Classes missing here (floor, ceiling) are never confused.
CONFUSIONS: Dict[str, List[Tuple[str, float]]] = {
    "chair": [("sofa", 3.0), ("table", 1.0)],
    "sofa": [("chair", 2.0), ("bed", 1.0)],
    "table": [("cabinet", 2.0), ("chair", 0.5)],
    "bed": [("sofa", 2.0), ("table", 0.5)],
    "cabinet": [("table", 1.0), ("bookshelf", 1.5), ("box", 1.0)],
    "bookshelf": [("cabinet", 3.0)],
    "lamp": [("box", 1.0), ("picture", 0.5)],
    "box": [("cabinet", 2.0), ("table", 0.5)],
    "picture": [("door", 2.0), ("wall", 1.0)],
    "door": [("picture", 1.0), ("wall", 1.0), ("cabinet", 0.5)],
    "wall": [("door", 1.0)],
    # small things: confused with each other and with the other small-object class (box), as an open-vocabulary
    # classifier does on a few dozen pixels.  (Entries of the basic classes are left as they were: adding a small
    # class as their confusion would change the basic layout's simulated semantics.)
    "cup": [("bottle", 2.0), ("box", 1.0), ("toy", 0.5)],
    "book": [("box", 2.0), ("picture", 0.5), ("toy", 0.5)],
    "toy": [("box", 2.0), ("cup", 0.5), ("book", 0.5)],
    "bottle": [("cup", 2.0), ("lamp", 0.5), ("toy", 0.5)],
}


@dataclass
class SegmenterNoise:
    """Failure model of the simulated zero-shot 2D segmenter (and of the semantic one).

    Defaults are rough guesses at CropFormer / SAM behaviour on ScanNet-like frames.  Areas are fractions of
    the image area so that the model does not depend on the resolution.
    """

    disconnected_split_prob: float = 0.5
    """Probability that the disconnected visible parts of one object (e.g. a wall seen on both sides of a
    bookshelf) are reported as separate masks, as segmenters without object permanence do."""
    merge_prob: float = 0.10
    """Per thing mask and frame: probability of being merged with an adjacent mask (box + table...)."""
    merge_stuff_weight: float = 0.3
    """Relative weight of stuff neighbours (wall, floor) when choosing the merge partner; things merge with
    things more often (a box with its table, a chair with the table it stands at)."""
    split_prob: float = 0.10
    """Per large mask and frame: probability of being cut in two by a random line through its centroid."""
    split_min_area_frac: float = 0.02
    """Only masks at least this large (fraction of the image) can be split."""
    small_area_frac: float = 0.003
    """Masks smaller than this (fraction of the image) count as small ..."""
    small_drop_prob: float = 0.5
    """... and are missed (set to 0) with this probability."""
    drop_prob: float = 0.03
    """Probability of missing any mask regardless of its size."""
    boundary_jitter_px: float = 0.9
    """Standard deviation (pixels) of the smooth random warp applied to the label map: boundaries wobble by
    about 1-2 px, like real mask borders."""
    boundary_jitter_cell_px: float = 10.0
    """Spatial correlation length (pixels) of that warp."""
    boundary_zero_prob: float = 0.35
    """Fraction of the (2 px wide) mask-boundary band left unlabeled (0), in contiguous stretches rather than
    salt-and-pepper; together with the missed masks this gives a median of ~4 % unlabeled pixels."""
    semantic_confusion_prob: float = 0.20
    """Per (frame, object): probability that the semantic segmenter reports a confused class."""
    stuff_confusion_scale: float = 0.15
    """Stuff is confused much more rarely (wall -> door now and then): its rate is multiplied by this."""


# --------------------------------------------------------------------------------------------------------------
# Procedural textures.  All are functions of the *object-local* surface position, so two instances of the same
# template (the look-alike chairs) have exactly the same texture wherever they stand.
# --------------------------------------------------------------------------------------------------------------
_U64 = np.uint64


def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic integer lattice hash -> [0, 1).  uint64 arithmetic wraps silently, which is what we want."""
    h = (
        ix.astype(np.int64).astype(_U64) * _U64(73856093)
        ^ iy.astype(np.int64).astype(_U64) * _U64(19349663)
        ^ iz.astype(np.int64).astype(_U64) * _U64(83492791)
        ^ _U64((seed * 2654435761) & 0xFFFFFFFF)
    )
    m = _U64(0xFFFFFFFF)
    h &= m
    # murmur3 finaliser: decorrelates neighbouring lattice points
    h ^= h >> _U64(16)
    h = (h * _U64(0x85EBCA6B)) & m
    h ^= h >> _U64(13)
    h = (h * _U64(0xC2B2AE35)) & m
    h ^= h >> _U64(16)
    return h.astype(np.float64) / 4294967296.0


def _value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Trilinear value noise in [0, 1] on the unit lattice, smoothstep-interpolated."""
    i = np.floor(p)
    f = p - i
    i = i.astype(np.int64)
    u = f * f * (3.0 - 2.0 * f)
    out = np.zeros(p.shape[0])
    for dx in (0, 1):
        wx = u[:, 0] if dx else 1.0 - u[:, 0]
        for dy in (0, 1):
            wy = u[:, 1] if dy else 1.0 - u[:, 1]
            for dz in (0, 1):
                wz = u[:, 2] if dz else 1.0 - u[:, 2]
                out += wx * wy * wz * _hash01(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def _fbm(p: np.ndarray, freq, octaves: int = 3, seed: int = 0) -> np.ndarray:
    """Fractal sum of value noise, normalised to [0, 1].  ``freq`` may be a scalar or a per-axis 3-vector."""
    freq = np.asarray(freq, dtype=np.float64)
    total = np.zeros(p.shape[0])
    amp, norm = 1.0, 0.0
    for o in range(octaves):
        total += amp * _value_noise(p * freq * (2.0**o), seed + 101 * o)
        norm += amp
        amp *= 0.5
    return total / norm


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


def _rgb(c: Sequence[float]) -> np.ndarray:
    return np.asarray(c, dtype=np.float64)[None, :]


# Texture signature: (p_local (N,3), normal_axis_local (N,), box_lo_local (N,3), box_hi_local (N,3), params)
TextureFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple], np.ndarray]


def _tex_floor(p, ax, lo, hi, prm):
    x, y = p[:, 0], p[:, 1]
    plank_w, plank_l = 0.14, 1.3
    plank = np.floor(y / plank_w)
    stagger = _hash01(plank, plank * 0, plank * 0, 11) * plank_l
    seg = np.floor((x + stagger) / plank_l)
    tone = _hash01(plank, seg, seg * 0, 12)
    base = _rgb((0.56, 0.38, 0.22)) * (0.72 + 0.5 * tone)[:, None]
    grain = 0.88 + 0.12 * np.sin(x * 31.0 + 9.0 * _fbm(p, (1.2, 7.0, 7.0), 2, 13))
    col = base * grain[:, None]
    gap = (_frac(y / plank_w) < 0.06) | (_frac((x + stagger) / plank_l) < 0.008)
    col[gap] *= 0.5
    return col


def _tex_wall(p, ax, lo, hi, prm):
    tint, period = np.asarray(prm[0]), prm[1]
    s = p[:, 0] + p[:, 1]  # one of x / y is constant on a wall, the other runs along it
    z = p[:, 2]
    stripe = 0.5 + 0.5 * np.sin(2.0 * np.pi * s / period)
    n = _fbm(p, 2.5, 3, 21)
    col = tint[None, :] * (0.78 + 0.14 * stripe + 0.22 * (n - 0.5))[:, None]
    col[z < 0.10] = (0.93, 0.92, 0.90)  # baseboard
    col[(z >= 0.10) & (z < 0.115)] *= 0.6
    return col


def _tex_ceiling(p, ax, lo, hi, prm):
    col = _rgb((0.90, 0.90, 0.88)) * (0.93 + 0.12 * (_fbm(p, 4.0, 2, 31) - 0.5))[:, None]
    lines = (_frac(p[:, 0] / 0.6) < 0.02) | (_frac(p[:, 1] / 0.6) < 0.02)
    col[lines] *= 0.78
    return col


def _tex_wood(p, ax, lo, hi, prm):
    base = _rgb(prm[0])
    grain = 0.86 + 0.12 * np.sin(p[:, 0] * 45.0 + 11.0 * _fbm(p, (1.0, 6.0, 6.0), 2, 41))
    speck = 0.1 * (_fbm(p, 12.0, 2, 42) - 0.5)
    return base * (grain + speck)[:, None]


def _tex_fabric(p, ax, lo, hi, prm):
    c1, c2, cell = _rgb(prm[0]), _rgb(prm[1]), prm[2]
    checker = (np.floor(p[:, 0] / cell) + np.floor(p[:, 1] / cell) + np.floor(p[:, 2] / cell)) % 2 == 0
    col = np.where(checker[:, None], c1, c2)
    return col * (0.9 + 0.2 * (_fbm(p, 25.0, 2, 51) - 0.5))[:, None]


def _tex_sheet(p, ax, lo, hi, prm):
    stripe = np.sin(2.0 * np.pi * p[:, 1] / 0.16) > 0.3
    col = np.where(stripe[:, None], _rgb((0.50, 0.60, 0.80)), _rgb((0.78, 0.82, 0.90)))
    return col * (0.92 + 0.16 * (_fbm(p, 6.0, 2, 61) - 0.5))[:, None]


def _tex_plain(p, ax, lo, hi, prm):
    """Uniform colour with low-frequency blotches (pillows, lamp shades, metal...)."""
    base, freq, amount = _rgb(prm[0]), prm[1], prm[2]
    return base * (1.0 + amount * (_fbm(p, freq, 3, 71) - 0.5))[:, None]


def _tex_cabinet(p, ax, lo, hi, prm):
    col = _rgb((0.84, 0.83, 0.78)) * (0.95 + 0.1 * (_fbm(p, 8.0, 2, 81) - 0.5))[:, None]
    front = (ax == 1) & (p[:, 1] >= hi[:, 1] - 1e-9)
    drawer_gap = front & (_frac((p[:, 2] - lo[:, 2]) / 0.18) < 0.07)
    col[drawer_gap] *= 0.55
    return col


_BOOK_COLOURS = np.array(
    [(0.55, 0.12, 0.10), (0.12, 0.25, 0.55), (0.15, 0.45, 0.2), (0.75, 0.6, 0.2), (0.3, 0.3, 0.32),
     (0.85, 0.85, 0.8), (0.45, 0.2, 0.45), (0.8, 0.35, 0.1)]
)


def _tex_books(p, ax, lo, hi, prm):
    idx = np.floor((p[:, 0] + 10.0) / 0.035)
    h = _hash01(idx, idx * 0, idx * 0, 91)
    col = _BOOK_COLOURS[(h * len(_BOOK_COLOURS)).astype(int) % len(_BOOK_COLOURS)].copy()
    col *= (0.8 + 0.3 * _hash01(idx, idx * 0 + 1, idx * 0, 92))[:, None]
    # books have different heights: above a book's own height we see the dark shelf back behind it
    height = lo[:, 2] + (hi[:, 2] - lo[:, 2]) * (0.7 + 0.3 * _hash01(idx, idx * 0 + 2, idx * 0, 93))
    col[p[:, 2] > height] = (0.12, 0.09, 0.07)
    return col


def _tex_cardboard(p, ax, lo, hi, prm):
    col = _rgb(prm[0]) * (0.88 + 0.24 * (_fbm(p, 14.0, 2, 101) - 0.5))[:, None]
    centre_x = 0.5 * (lo[:, 0] + hi[:, 0])
    col[np.abs(p[:, 0] - centre_x) < 0.025] = prm[1]  # tape / label band
    return col


def _tex_picture(p, ax, lo, hi, prm):
    seed = prm[0]
    v = np.stack([_fbm(p, 3.5, 3, seed + k) for k in range(3)], axis=1)
    col = np.clip((v - 0.5) * 2.8 + 0.5, 0.05, 1.0) * _rgb(prm[1])
    # frame border: distance to the nearest in-plane edge of the (thin) box
    d = np.minimum.reduce([p[:, 0] - lo[:, 0], hi[:, 0] - p[:, 0], p[:, 2] - lo[:, 2], hi[:, 2] - p[:, 2]])
    col[(d < 0.045) | (ax != 1)] = (0.35, 0.25, 0.12)
    return col


def _tex_door(p, ax, lo, hi, prm):
    col = _tex_wood(p, ax, lo, hi, ((0.62, 0.46, 0.30),))
    x, z = p[:, 0], p[:, 2]
    ax_ = np.abs(x)
    for z0, z1 in ((0.25, 0.95), (1.10, 1.85)):  # two recessed panels, drawn as dark outlines
        inside = (ax_ > 0.08) & (ax_ < 0.37) & (z > z0) & (z < z1)
        inner = (ax_ > 0.095) & (ax_ < 0.355) & (z > z0 + 0.015) & (z < z1 - 0.015)
        col[inside & ~inner] *= 0.6
    return col


def _tex_book_cover(p, ax, lo, hi, prm):
    """A book: coloured covers on its two largest faces (normal along the box's thinnest side) and the spine (local
    -x), cream page edges with fine lines elsewhere, a title band in the middle of the covers."""
    col = _rgb(prm[0]) * (0.9 + 0.2 * (_fbm(p, 18.0, 2, 111) - 0.5))[:, None]
    ext = hi - lo
    thin = ext.argmin(-1)
    rows = np.arange(len(p))
    cover = ax == thin
    spine = (ax == 0) & (p[:, 0] <= lo[:, 0] + 1e-9)
    pages = ~cover & ~spine
    across = p[rows, thin] - lo[rows, thin]  # page lines run across the book's thickness
    leaf = 0.86 + 0.1 * (np.sin(2.0 * np.pi * across / 0.004) > 0)
    col[pages] = np.asarray((0.93, 0.90, 0.80))[None] * leaf[pages, None]
    rel = (p - 0.5 * (lo + hi)) / np.maximum(ext, 1e-9)  # -0.5..0.5 along each local axis
    other = np.where(thin[:, None] == np.arange(3)[None], 0.0, np.abs(rel))
    title = cover & (other[:, 0] < 0.3) & (np.sort(other, axis=1)[:, 1] < 0.12)
    col[title] = prm[1]
    return col


def _tex_plush(p, ax, lo, hi, prm):
    """Fur: a base colour with fine, strong blotches."""
    base = _rgb(prm[0])
    return base * (0.8 + 0.4 * _fbm(p, 60.0, 2, 121))[:, None]


# material name -> (texture function, params)
MATERIALS: Dict[str, Tuple[TextureFn, tuple]] = {
    "floor": (_tex_floor, ()),
    "wall_0": (_tex_wall, ((0.80, 0.74, 0.62), 0.30)),
    "wall_1": (_tex_wall, ((0.62, 0.72, 0.78), 0.22)),
    "wall_2": (_tex_wall, ((0.78, 0.66, 0.66), 0.40)),
    "wall_3": (_tex_wall, ((0.70, 0.76, 0.62), 0.26)),
    "ceiling": (_tex_ceiling, ()),
    "wood_dark": (_tex_wood, ((0.36, 0.22, 0.12),)),
    "wood_light": (_tex_wood, ((0.74, 0.58, 0.38),)),
    "wood_bed": (_tex_wood, ((0.50, 0.32, 0.20),)),
    "chair_fabric": (_tex_fabric, ((0.70, 0.16, 0.12), (0.45, 0.10, 0.08), 0.07)),
    "sheet": (_tex_sheet, ()),
    "pillow": (_tex_plain, ((0.92, 0.90, 0.84), 10.0, 0.15)),
    "sofa": (_tex_fabric, ((0.34, 0.44, 0.30), (0.28, 0.36, 0.25), 0.12)),
    "cabinet": (_tex_cabinet, ()),
    "shelf": (_tex_wood, ((0.58, 0.42, 0.26),)),
    "books": (_tex_books, ()),
    "metal": (_tex_plain, ((0.26, 0.26, 0.28), 20.0, 0.2)),
    "shade": (_tex_plain, ((0.95, 0.88, 0.68), 8.0, 0.12)),
    "cardboard": (_tex_cardboard, ((0.72, 0.56, 0.36), (0.85, 0.80, 0.62))),
    "box_blue": (_tex_cardboard, ((0.20, 0.35, 0.70), (0.92, 0.92, 0.92))),
    "picture_a": (_tex_picture, (501, (1.0, 0.85, 0.7))),
    "picture_b": (_tex_picture, (777, (0.7, 0.85, 1.0))),
    "door": (_tex_door, ()),
    # small things (tabletop layout)
    "ceramic_white": (_tex_plain, ((0.93, 0.93, 0.90), 15.0, 0.10)),
    "plastic_blue": (_tex_plain, ((0.15, 0.35, 0.85), 12.0, 0.12)),
    "plastic_red": (_tex_plain, ((0.85, 0.12, 0.10), 12.0, 0.12)),
    "plastic_yellow": (_tex_plain, ((0.95, 0.80, 0.10), 12.0, 0.12)),
    "plastic_green": (_tex_plain, ((0.15, 0.65, 0.25), 12.0, 0.12)),
    "rubber": (_tex_plain, ((0.08, 0.08, 0.09), 30.0, 0.2)),
    "steel": (_tex_plain, ((0.62, 0.64, 0.68), 25.0, 0.2)),
    "glass_green": (_tex_plain, ((0.20, 0.50, 0.28), 10.0, 0.25)),
    "book_red": (_tex_book_cover, ((0.62, 0.10, 0.12), (0.90, 0.80, 0.30))),
    "book_blue": (_tex_book_cover, ((0.10, 0.22, 0.55), (0.92, 0.92, 0.92))),
    "plush": (_tex_plush, ((0.62, 0.42, 0.22),)),
    "plush_light": (_tex_plush, ((0.85, 0.72, 0.52),)),
}

# --------------------------------------------------------------------------------------------------------------
# Object templates: boxes in object-local coordinates (origin at the footprint centre on its support surface,
# the object's front faces +y), with a material each.  Instances are templates rotated by k * 90 deg about z and
# translated, so boxes stay axis-aligned and look-alikes are exact copies.
# --------------------------------------------------------------------------------------------------------------
Box = Tuple[float, float, float, float, float, float]


def _legs(half_x: float, half_y: float, size: float, z1: float, material: str) -> List[Tuple[Box, str]]:
    out = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (half_x - size / 2), sy * (half_y - size / 2)
            out.append(((cx - size / 2, cy - size / 2, 0.0, cx + size / 2, cy + size / 2, z1), material))
    return out


def _bookshelf_template() -> List[Tuple[Box, str]]:
    w, d0, d1, h = 0.6, -0.175, 0.175, 1.9
    boxes: List[Tuple[Box, str]] = [
        ((-w, d0, 0.0, w, d0 + 0.02, h), "shelf"),  # back panel
        ((-w, d0 + 0.02, 0.0, -w + 0.02, d1, h), "shelf"),  # sides
        ((w - 0.02, d0 + 0.02, 0.0, w, d1, h), "shelf"),
        ((-w + 0.02, d0 + 0.02, h - 0.02, w - 0.02, d1, h), "shelf"),  # top
        ((-w + 0.02, d0 + 0.02, 0.0, w - 0.02, d1, 0.08), "shelf"),  # plinth
    ]
    book_x = ((-0.55, 0.15), (-0.2, 0.55), (-0.55, 0.0), (0.0, 0.5))
    shelf_tops = (0.08, 0.48, 0.94, 1.40)
    for (x0, x1), z0 in zip(book_x, shelf_tops):
        if z0 > 0.1:  # a shelf board under this row of books
            boxes.append(((-w + 0.02, d0 + 0.02, z0 - 0.02, w - 0.02, d1, z0), "shelf"))
        boxes.append(((x0, d0 + 0.02, z0, x1, 0.12, z0 + 0.27), "books"))
    return boxes


TEMPLATES: Dict[str, List[Tuple[Box, str]]] = {
    "chair": [
        *_legs(0.23, 0.23, 0.04, 0.44, "wood_dark"),  # legs reach 1 cm into the seat: no hidden slit
        ((-0.23, -0.23, 0.43, 0.23, 0.23, 0.47), "chair_fabric"),  # seat
        ((-0.23, -0.23, 0.47, 0.23, -0.19, 0.92), "chair_fabric"),  # backrest at the back (-y)
    ],
    "table": [
        ((-0.6, -0.4, 0.71, 0.6, 0.4, 0.75), "wood_light"),  # top
        *_legs(0.55, 0.35, 0.05, 0.72, "wood_light"),
    ],
    "bed": [
        ((-0.93, -0.75, 0.0, 1.0, 0.75, 0.30), "wood_bed"),  # base
        ((-1.0, -0.75, 0.0, -0.93, 0.75, 1.0), "wood_bed"),  # headboard at -x
        ((-0.92, -0.73, 0.30, 0.98, 0.73, 0.52), "sheet"),  # mattress
        ((-0.88, -0.60, 0.52, -0.55, 0.60, 0.62), "pillow"),
    ],
    "sofa": [
        ((-1.0, -0.45, 0.0, 1.0, 0.45, 0.40), "sofa"),  # base
        ((-0.8, -0.20, 0.40, 0.8, 0.45, 0.48), "sofa"),  # seat cushion
        ((-1.0, -0.45, 0.40, 1.0, -0.20, 0.88), "sofa"),  # back
        ((-1.0, -0.20, 0.40, -0.8, 0.45, 0.62), "sofa"),  # arms
        ((0.8, -0.20, 0.40, 1.0, 0.45, 0.62), "sofa"),
    ],
    "nightstand": [
        ((-0.22, -0.22, 0.0, 0.22, 0.22, 0.55), "cabinet"),
        ((-0.05, 0.22, 0.38, 0.05, 0.24, 0.41), "metal"),  # knob
    ],
    "bookshelf": _bookshelf_template(),
    "table_lamp": [
        ((-0.07, -0.07, 0.0, 0.07, 0.07, 0.03), "metal"),
        ((-0.012, -0.012, 0.02, 0.012, 0.012, 0.30), "metal"),
        ((-0.11, -0.11, 0.28, 0.11, 0.11, 0.45), "shade"),
    ],
    "floor_lamp": [
        ((-0.15, -0.15, 0.0, 0.15, 0.15, 0.03), "metal"),
        ((-0.02, -0.02, 0.02, 0.02, 0.02, 1.32), "metal"),
        ((-0.18, -0.18, 1.30, 0.18, 0.18, 1.62), "shade"),
    ],
    "small_box": [((-0.11, -0.08, 0.0, 0.11, 0.08, 0.12), "cardboard")],
    "flat_box": [((-0.13, -0.09, 0.0, 0.13, 0.09, 0.10), "box_blue")],
    "floor_box": [((-0.20, -0.20, 0.0, 0.20, 0.20, 0.36), "cardboard")],
    "picture_large": [((-0.5, 0.0, 1.30, 0.5, 0.03, 1.90), "picture_a")],  # back at local y=0 (on the wall)
    "picture_small": [((-0.35, 0.0, 1.35, 0.35, 0.03, 1.85), "picture_b")],
    "door": [
        ((-0.45, 0.0, 0.0, 0.45, 0.04, 2.05), "door"),
        ((0.30, 0.04, 0.98, 0.40, 0.08, 1.02), "metal"),  # handle
    ],
    # ---- small things of the tabletop layout (10 to 36 cm: ~20 to ~200 pixels at 160x120, see LAYOUTS)
    "mug": [
        ((-0.045, -0.045, 0.0, 0.045, 0.045, 0.105), "ceramic_white"),
        ((0.045, -0.009, 0.022, 0.068, 0.009, 0.085), "ceramic_white"),  # handle at +x
    ],
    "book_flat": [((-0.14, -0.10, 0.0, 0.14, 0.10, 0.05), "book_red")],  # a lying hardcover, spine at -x
    "book_display": [((-0.085, -0.015, 0.0, 0.085, 0.015, 0.24), "book_blue")],  # standing, cover to the front
    "notebook": [((-0.105, -0.075, 0.0, 0.105, 0.075, 0.018), "book_blue")],
    "toy_car": [
        ((-0.08, -0.04, 0.015, 0.08, 0.04, 0.055), "plastic_red"),  # body, along x
        ((-0.037, -0.035, 0.055, 0.037, 0.035, 0.085), "plastic_red"),  # cabin
        ((-0.065, -0.046, 0.0, -0.035, 0.046, 0.03), "rubber"),  # wheels (one bar per axle, through the body)
        ((0.035, -0.046, 0.0, 0.065, 0.046, 0.03), "rubber"),
    ],
    "toy_robot": [
        ((-0.045, -0.026, 0.0, 0.045, 0.026, 0.09), "steel"),  # legs
        ((-0.06, -0.04, 0.09, 0.06, 0.04, 0.21), "plastic_yellow"),  # torso
        ((-0.08, -0.016, 0.12, 0.08, 0.016, 0.20), "steel"),  # arms, through the torso
        ((-0.04, -0.04, 0.21, 0.04, 0.04, 0.275), "steel"),  # head
    ],
    "teddy": [
        ((-0.10, -0.075, 0.0, 0.10, 0.075, 0.20), "plush"),  # body
        ((-0.075, -0.07, 0.20, 0.075, 0.07, 0.325), "plush"),  # head
        ((-0.075, -0.02, 0.325, -0.03, 0.02, 0.36), "plush"),  # ears
        ((0.03, -0.02, 0.325, 0.075, 0.02, 0.36), "plush"),
        ((-0.03, 0.07, 0.225, 0.03, 0.095, 0.26), "plush_light"),  # snout, at the front (+y)
    ],
    "toy_blocks": [
        ((-0.08, -0.04, 0.0, 0.0, 0.04, 0.08), "plastic_red"),
        ((0.0, -0.04, 0.0, 0.08, 0.04, 0.08), "plastic_green"),
        ((-0.04, -0.04, 0.08, 0.04, 0.04, 0.16), "plastic_yellow"),
    ],
    "toy_truck": [
        ((-0.15, -0.07, 0.03, 0.06, 0.07, 0.10), "plastic_yellow"),  # load bed, along x
        ((0.06, -0.07, 0.03, 0.15, 0.07, 0.16), "plastic_blue"),  # cab at +x
        ((-0.12, -0.075, 0.0, -0.07, 0.075, 0.05), "rubber"),  # wheels (one bar per axle)
        ((0.07, -0.075, 0.0, 0.12, 0.075, 0.05), "rubber"),
    ],
    "bottle": [
        ((-0.04, -0.04, 0.0, 0.04, 0.04, 0.20), "glass_green"),
        ((-0.015, -0.015, 0.20, 0.015, 0.015, 0.28), "glass_green"),  # neck
        ((-0.018, -0.018, 0.28, 0.018, 0.018, 0.295), "plastic_red"),  # cap
    ],
}

ROOM_SIZE = (6.0, 5.0, 2.7)
_WALL_T = 0.2  # wall / floor / ceiling slab thickness (outside the room; only the inner face is ever seen)

# (name prefix, class, template, origin (x, y, z), yaw in multiples of 90 deg CCW).  Placement keeps the camera
# loop (ellipse 1 m from the walls, 1.3-1.6 m high) free: tall objects stand against the walls.
_LAYOUT: List[Tuple[str, str, str, Tuple[float, float, float], int]] = [
    ("chair", "chair", "chair", (2.75, 1.78, 0.0), 0),  # at table 1, facing +y
    ("chair", "chair", "chair", (3.25, 3.22, 0.0), 2),  # at table 1, facing -y
    ("chair", "chair", "chair", (3.62, 4.10, 0.0), 3),  # at table 2, facing +x
    ("chair", "chair", "chair", (4.85, 1.80, 0.0), 2),  # facing the sofa
    ("table", "table", "table", (3.00, 2.50, 0.0), 0),
    ("table", "table", "table", (4.50, 4.10, 0.0), 0),
    ("bed", "bed", "bed", (1.05, 4.05, 0.0), 0),
    ("sofa", "sofa", "sofa", (4.50, 0.50, 0.0), 0),
    ("cabinet", "cabinet", "nightstand", (0.28, 2.98, 0.0), 3),
    ("bookshelf", "bookshelf", "bookshelf", (5.815, 2.60, 0.0), 1),
    ("lamp", "lamp", "floor_lamp", (0.32, 0.32, 0.0), 0),
    ("lamp", "lamp", "table_lamp", (0.28, 2.98, 0.55), 0),  # on the nightstand
    ("box", "box", "small_box", (3.25, 2.40, 0.75), 1),  # on table 1
    ("box", "box", "flat_box", (4.20, 4.25, 0.75), 0),  # on table 2
    ("box", "box", "floor_box", (5.55, 4.60, 0.0), 0),
    ("picture", "picture", "picture_large", (3.50, 5.00, 0.0), 2),  # on wall y = 5
    ("picture", "picture", "picture_small", (0.00, 4.05, 0.0), 3),  # on wall x = 0, above the bed
    ("door", "door", "door", (1.30, 0.00, 0.0), 0),  # in wall y = 0
]

# The small things the "tabletop" layout adds on the furniture above (same columns).  Look-alikes: three identical
# mugs, three teddies, two sets of blocks and two bottles, each an exact copy of its template.  Support heights: tables
# 0.75, chair seats 0.47, sofa cushion 0.48, mattress 0.52, nightstand 0.55, bookshelf boards 0.94 / 1.40 (its front
# at x = 5.64, world y = 2.60 + the shelf's local x).  The camera loop looks across the room, so the things on the
# central table are seen from ~2 m and those by the walls from 4-5 m (the few under ~50 px).
_SMALL_THINGS: List[Tuple[str, str, str, Tuple[float, float, float], int]] = [
    ("cup", "cup", "mug", (2.62, 2.30, 0.75), 0),  # table 1 (the middle of the room)
    ("cup", "cup", "mug", (2.90, 2.72, 0.75), 1),
    ("book", "book", "book_flat", (3.38, 2.72, 0.75), 0),
    ("toy", "toy", "toy_car", (2.60, 2.70, 0.75), 3),
    ("toy", "toy", "toy_robot", (3.05, 2.55, 0.75), 0),
    ("toy", "toy", "toy_blocks", (3.47, 2.25, 0.75), 0),
    ("toy", "toy", "teddy", (2.75, 1.80, 0.47), 0),  # on chair 1's seat, facing the table
    ("toy", "toy", "teddy", (3.25, 3.20, 0.47), 2),  # on chair 2's seat, facing it
    ("cup", "cup", "mug", (4.72, 3.88, 0.75), 2),  # table 2
    ("bottle", "bottle", "bottle", (4.90, 4.32, 0.75), 0),
    ("toy", "toy", "toy_truck", (4.45, 3.92, 0.75), 0),
    ("toy", "toy", "teddy", (4.10, 0.62, 0.48), 0),  # on the sofa
    ("book", "book", "book_display", (5.90, 2.30, 1.40), 1),  # bookshelf, standing, cover to the room (-x)
    ("toy", "toy", "toy_blocks", (5.78, 2.90, 0.94), 1),  # bookshelf, beside the books
    ("book", "book", "notebook", (1.55, 3.80, 0.52), 0),  # on the bed
    ("bottle", "bottle", "bottle", (0.13, 2.82, 0.55), 0),  # nightstand, beside the lamp
]

LAYOUTS: Dict[str, str] = {
    "tabletop": "the default: the furniture room plus 16 small things (cups, books, toys, bottles) on its surfaces",
    "basic": "the furniture room alone (24 objects), the scene of the measurements made before the small things",
}
"""Layout name -> one-line description (``cues3d synth --layout``)."""
DEFAULT_LAYOUT = "tabletop"


def _check_layout(layout: str) -> str:
    if layout not in LAYOUTS:
        raise ValueError(f"unknown synth layout {layout!r} (choose from {', '.join(LAYOUTS)})")
    return layout


def layout_objects(layout: str = DEFAULT_LAYOUT) -> List[Tuple[str, str, str, Tuple[float, float, float], int]]:
    """The placed objects (prefix, class, template, origin, yaw) of a layout, furniture first."""
    return list(_LAYOUT) + (list(_SMALL_THINGS) if _check_layout(layout) == "tabletop" else [])


def layout_classes(layout: str = DEFAULT_LAYOUT) -> Tuple[str, ...]:
    """The class list (``classes.txt``) of a layout: the basic layout keeps the old 14 classes exactly."""
    return CLASSES if _check_layout(layout) == "tabletop" else BASIC_CLASSES


def _rot(k: int) -> np.ndarray:
    """Rotation by k * 90 degrees counter-clockwise about +z (exact integers, no round-off)."""
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][k % 4]
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


@dataclass
class Scene:
    """Flattened scene: one row per box.  World boxes are used for ray casting, local boxes for texturing."""

    instances: List[dict]  # {"id", "class_id", "name", "template", "origin", "yaw_deg", "boxes"}
    lo: np.ndarray  # (B, 3) world box min
    hi: np.ndarray  # (B, 3) world box max
    box_instance: np.ndarray  # (B,) GT instance id (1..K)
    box_material: np.ndarray  # (B,) index into material_names
    local_lo: np.ndarray  # (B, 3) box min in object-local coordinates
    local_hi: np.ndarray  # (B, 3)
    box_rot: np.ndarray  # (B, 3, 3) local -> world rotation
    box_origin: np.ndarray  # (B, 3) local -> world translation
    material_names: List[str]
    instance_class: np.ndarray  # (K + 1,) class id per instance id, index 0 = unlabeled
    room: Tuple[float, float, float] = ROOM_SIZE

    @property
    def num_instances(self) -> int:
        return len(self.instances)


def build_scene(layout: str = DEFAULT_LAYOUT) -> Scene:
    """The fixed room: 4 walls + floor + ceiling (stuff) and 18 furniture instances (things), plus, in the
    ``tabletop`` layout (the default), 16 small things on the furniture (see :data:`LAYOUTS`).

    Args:
        layout: one of :data:`LAYOUTS`.

    Raises:
        ValueError: unknown ``layout``.
    """
    L, W, H = ROOM_SIZE
    T = _WALL_T
    # The room slabs tile the outside of the room without overlapping: walls normal to x cover the corners so
    # that no ray can escape through a crack between two slabs.
    stuff = [
        ("wall", "wall_0", (-T, -T, -T, 0.0, W + T, H + T)),  # x = 0
        ("wall", "wall_1", (0.0, -T, -T, L, 0.0, H + T)),  # y = 0
        ("wall", "wall_2", (L, -T, -T, L + T, W + T, H + T)),  # x = L
        ("wall", "wall_3", (0.0, W, -T, L, W + T, H + T)),  # y = W
        ("floor", "floor", (0.0, 0.0, -T, L, W, 0.0)),
        ("ceiling", "ceiling", (0.0, 0.0, H, L, W, H + T)),
    ]
    instances: List[dict] = []
    rows: List[Tuple[np.ndarray, np.ndarray, int, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    counters: Dict[str, int] = {}

    def new_name(prefix: str) -> str:
        counters[prefix] = counters.get(prefix, 0) + 1
        return f"{prefix}_{counters[prefix]}"

    for cls, material, box in stuff:
        iid = len(instances) + 1
        lo, hi = np.array(box[:3]), np.array(box[3:])
        name = new_name(cls)
        instances.append(dict(id=iid, class_id=CLASS_ID[cls], name=name, template=None, origin=[0.0, 0.0, 0.0],
                              yaw_deg=0, boxes=[list(map(float, box))]))
        rows.append((lo, hi, iid, material, lo, hi, np.eye(3), np.zeros(3)))

    for prefix, cls, template, origin, k in layout_objects(layout):
        iid = len(instances) + 1
        R, o = _rot(k), np.array(origin, dtype=np.float64)
        world_boxes = []
        for box, material in TEMPLATES[template]:
            llo, lhi = np.array(box[:3]), np.array(box[3:])
            a, b = R @ llo + o, R @ lhi + o
            lo, hi = np.minimum(a, b), np.maximum(a, b)
            world_boxes.append([float(v) for v in np.round(np.concatenate([lo, hi]), 9)])
            rows.append((lo, hi, iid, material, llo, lhi, R, o))
        instances.append(dict(id=iid, class_id=CLASS_ID[cls], name=new_name(prefix), template=template,
                              origin=list(map(float, origin)), yaw_deg=90 * k, boxes=world_boxes))

    material_names = sorted({r[3] for r in rows})
    mat_index = {m: i for i, m in enumerate(material_names)}
    scene = Scene(
        instances=instances,
        lo=np.stack([r[0] for r in rows]),
        hi=np.stack([r[1] for r in rows]),
        box_instance=np.array([r[2] for r in rows], dtype=np.int32),
        box_material=np.array([mat_index[r[3]] for r in rows], dtype=np.int32),
        local_lo=np.stack([r[4] for r in rows]),
        local_hi=np.stack([r[5] for r in rows]),
        box_rot=np.stack([r[6] for r in rows]),
        box_origin=np.stack([r[7] for r in rows]),
        material_names=material_names,
        instance_class=np.array([0] + [inst["class_id"] for inst in instances], dtype=np.int32),
    )
    _check_scene(scene)
    return scene


def _check_scene(scene: Scene, eps: float = 1e-6) -> None:
    """Boxes of different objects may touch but never interpenetrate; furniture stays inside the room."""
    ov = np.all(
        (np.minimum(scene.hi[:, None], scene.hi[None]) - np.maximum(scene.lo[:, None], scene.lo[None])) > eps,
        axis=-1,
    )
    same = scene.box_instance[:, None] == scene.box_instance[None]
    bad = np.argwhere(ov & ~same)
    if len(bad):
        i, j = bad[0]
        names = [scene.instances[scene.box_instance[b] - 1]["name"] for b in (i, j)]
        raise AssertionError(f"synthetic scene objects intersect: {names[0]} and {names[1]}")
    things = scene.instance_class[scene.box_instance] > len(scene_files.STUFF_CLASSES)
    room = np.array(scene.room)
    if np.any(scene.lo[things] < -eps) or np.any(scene.hi[things] > room + eps):
        raise AssertionError("synthetic scene object outside the room")


# --------------------------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------------------------
HFOV_DEG = 65.0


def intrinsics(width: int, height: int, hfov_deg: float = HFOV_DEG) -> Dict[str, float]:
    """Pinhole intrinsics with square pixels and the principal point at the image centre."""
    f = (width / 2.0) / np.tan(np.deg2rad(hfov_deg) / 2.0)
    return dict(fl_x=float(f), fl_y=float(f), cx=width / 2.0, cy=height / 2.0, w=int(width), h=int(height))


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world matrix in the OpenGL convention (columns: right, up, backward = -forward, position)."""
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, up, -fwd, eye
    return c2w


def camera_poses(frames: int) -> List[np.ndarray]:
    """A smooth loop through the room: an ellipse 1 m from the walls at 1.33-1.57 m height with a vertical
    wobble, looking across the room at a target that sweeps around the opposite side and moves up and down, so
    every object is seen from several distances and directions and the central chairs appear together.

    Args:
        frames: the number of poses, evenly spaced around the loop.

    Returns:
        One 4x4 camera-to-world matrix per frame (OpenGL convention, world z up, metres).
    """
    L, W, _ = ROOM_SIZE
    cx, cy = L / 2.0, W / 2.0
    poses = []
    for i in range(frames):
        th = 2.0 * np.pi * i / frames
        eye = np.array([cx + (cx - 1.0) * np.cos(th), cy + (cy - 1.0) * np.sin(th), 1.45 + 0.12 * np.sin(3 * th)])
        phi = th + np.pi + 0.75 * np.sin(2.0 * th)
        target = np.array([cx + 1.7 * np.cos(phi), cy + 1.3 * np.sin(phi), 0.75 + 0.35 * np.sin(5.0 * th + 1.0)])
        poses.append(_look_at(eye, target))
    return poses


def _pixel_dirs_cam(width: int, height: int, K: Dict[str, float]) -> np.ndarray:
    """Camera-space ray directions through pixel centres, z component -1 so that ray t == z-depth."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    d = np.stack([(u - K["cx"]) / K["fl_x"], -(v - K["cy"]) / K["fl_y"], -np.ones_like(u)], axis=-1)
    return d.reshape(-1, 3)


# --------------------------------------------------------------------------------------------------------------
# Ray casting and shading
# --------------------------------------------------------------------------------------------------------------
_LIGHTS = [  # (direction towards the light, intensity): a fixed "sun" and a weak fill
    (np.array([0.40, 0.25, 0.88]) / np.linalg.norm([0.40, 0.25, 0.88]), 0.50),
    (np.array([-0.60, -0.50, 0.30]) / np.linalg.norm([-0.60, -0.50, 0.30]), 0.22),
]
_AMBIENT = 0.38
_CEILING_LIGHT = (np.array([3.0, 2.5, 2.55]), 0.45)  # position, intensity: view-independent gradients


def cast_rays(scene: Scene, origins: np.ndarray, dirs: np.ndarray, chunk: int = 8192):
    """Nearest box hit per ray (slab test against all boxes at once).

    Cameras are always outside every box, so the entry distance of the slab test is the hit distance.  The
    all-boxes search runs in float32 one axis at a time (small temporaries, memory-bound otherwise); the
    winning box is then re-intersected in float64 so depths and hit points are exact.

    Args:
        scene: the room (:func:`build_scene`).
        origins: (3,) or (N, 3) ray origins in metres, outside every box.
        dirs: (N, 3) ray directions (need not be unit; ``t`` is in units of their length).
        chunk: rays per float32 search batch (memory only).

    Returns:
        ``t`` (N,) (inf for no hit), ``box`` (N,) (-1 for no hit), ``axis`` (N,) and ``sign`` (N,) of the hit face
        normal.
    """
    n = dirs.shape[0]
    origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), dirs.shape)
    safe = np.where(np.abs(dirs) < 1e-12, np.where(dirs < 0, -1e-12, 1e-12), dirs)
    inv = 1.0 / safe
    inv32 = inv.astype(np.float32)
    lo32, hi32 = scene.lo.astype(np.float32), scene.hi.astype(np.float32)
    box_out = np.full(n, -1, dtype=np.int64)
    for s in range(0, n, chunk):
        o, iv = origins[s : s + chunk].astype(np.float32), inv32[s : s + chunk]
        tnear = np.full((len(o), len(lo32)), -np.inf, dtype=np.float32)
        tfar = np.full((len(o), len(lo32)), np.inf, dtype=np.float32)
        for a in range(3):
            t1 = (lo32[None, :, a] - o[:, a, None]) * iv[:, a, None]
            t2 = (hi32[None, :, a] - o[:, a, None]) * iv[:, a, None]
            np.maximum(tnear, np.minimum(t1, t2), out=tnear)
            np.minimum(tfar, np.maximum(t1, t2), out=tfar)
        tn = np.where((tnear <= tfar) & (tnear > 1e-6), tnear, np.inf)
        b = tn.argmin(-1)
        box_out[s : s + chunk] = np.where(np.isfinite(tn[np.arange(len(b)), b]), b, -1)
    # exact float64 re-intersection with the winning box
    bb = np.maximum(box_out, 0)
    t1 = (scene.lo[bb] - origins) * inv
    t2 = (scene.hi[bb] - origins) * inv
    tmin = np.minimum(t1, t2)
    axis = tmin.argmax(-1)
    t = np.where(box_out >= 0, tmin.max(-1), np.inf)
    sign = -np.sign(dirs[np.arange(n), axis])
    return t, box_out, axis, sign


def surface_colour(scene: Scene, p: np.ndarray, box: np.ndarray, axis: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """Shaded (view-independent) RGB in [0, 1] of surface points ``p`` lying on face (axis, sign) of ``box``."""
    R = scene.box_rot[box]
    p_local = np.einsum("nji,nj->ni", R, p - scene.box_origin[box])  # R^T (p - o)
    n_world = np.zeros_like(p)
    n_world[np.arange(len(p)), axis] = sign
    n_local = np.einsum("nji,nj->ni", R, n_world)
    ax_local = np.abs(n_local).argmax(-1)
    lo, hi = scene.local_lo[box], scene.local_hi[box]
    # Snap the coordinate along the normal to the exact face value: textures then never flicker between the
    # cells of a 3D pattern because of ray round-off.
    rows = np.arange(len(p))
    face_val = np.where(n_local[rows, ax_local] > 0, hi[rows, ax_local], lo[rows, ax_local])
    p_local[rows, ax_local] = face_val
    albedo = np.zeros_like(p)
    mats = scene.box_material[box]
    for m in np.unique(mats):
        sel = mats == m
        fn, prm = MATERIALS[scene.material_names[m]]
        albedo[sel] = fn(p_local[sel], ax_local[sel], lo[sel], hi[sel], prm)
    light = np.full(len(p), _AMBIENT)
    for ldir, intensity in _LIGHTS:
        light += intensity * np.clip(n_world @ ldir, 0.0, None)
    lpos, lint = _CEILING_LIGHT
    to_l = lpos[None] - p
    dist2 = np.sum(to_l**2, -1)
    light += lint * np.clip(np.sum(n_world * to_l, -1) / np.sqrt(dist2), 0.0, None) / (1.0 + 0.15 * dist2)
    return np.clip(albedo * light[:, None], 0.0, 1.0)


def render_frame(scene: Scene, c2w: np.ndarray, width: int, height: int, K: Optional[Dict[str, float]] = None):
    """Render one view.

    Args:
        scene: the room (:func:`build_scene`).
        c2w: 4x4 (or 3x4) camera-to-world matrix, OpenGL convention (looking along -z).
        width: image width in pixels.
        height: image height in pixels.
        K: pinhole intrinsics as :func:`intrinsics` returns them; None = :func:`intrinsics` of the size.

    Returns:
        (rgb uint8 HxWx3, GT instance id int32 HxW, GT class int32 HxW, z-depth float64 HxW in metres).
    """
    K = K or intrinsics(width, height)
    d = _pixel_dirs_cam(width, height, K) @ c2w[:3, :3].T
    o = c2w[:3, 3]
    t, box, axis, sign = cast_rays(scene, o, d)
    valid = box >= 0  # always true inside the closed room; kept for robustness
    rgb = np.zeros((len(t), 3))
    inst = np.zeros(len(t), dtype=np.int32)
    if valid.any():
        p = o[None] + t[valid, None] * d[valid]
        rgb[valid] = surface_colour(scene, p, box[valid], axis[valid], sign[valid])
        inst[valid] = scene.box_instance[box[valid]]
    depth = np.where(valid, t, 0.0)  # the ray's camera-space z is -1, so t is the z-depth
    sem = scene.instance_class[inst]
    rgb8 = np.round(rgb * 255.0).astype(np.uint8)
    return (rgb8.reshape(height, width, 3), inst.reshape(height, width), sem.reshape(height, width),
            depth.reshape(height, width))


# --------------------------------------------------------------------------------------------------------------
# Simulated zero-shot 2D instance segmenter and open-vocabulary semantic segmenter
# --------------------------------------------------------------------------------------------------------------
def _smooth_noise(shape: Tuple[int, int], cell: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-std random field correlated over ``cell`` pixels (bicubic upsampling of white noise)."""
    h, w = shape
    cell = max(cell, 1.0)
    coarse = rng.standard_normal((int(np.ceil(h / cell)) + 2, int(np.ceil(w / cell)) + 2)).astype(np.float32)
    fine = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    return (fine - fine.mean()) / max(float(fine.std()), 1e-6)


def _warp_field(shape: Tuple[int, int], noise: SegmenterNoise, rng: np.random.Generator):
    """Smooth random displacement field -> remap coordinates (float32).  Nearest-neighbour remapping of a label
    map with it moves every boundary by a coherent ~1-2 px, like the wobbly borders of real masks."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    dx = _smooth_noise(shape, noise.boundary_jitter_cell_px, rng) * noise.boundary_jitter_px
    dy = _smooth_noise(shape, noise.boundary_jitter_cell_px, rng) * noise.boundary_jitter_px
    return xx + dx, yy + dy


def _remap_labels(lab: np.ndarray, maps) -> np.ndarray:
    # float32 holds integers exactly up to 2**24, far beyond our label counts
    out = cv2.remap(lab.astype(np.float32), maps[0], maps[1], interpolation=cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_REPLICATE)
    return np.rint(out).astype(np.int64)


def _boundary(lab: np.ndarray) -> np.ndarray:
    b = np.zeros(lab.shape, dtype=bool)
    b[1:] |= lab[1:] != lab[:-1]
    b[:-1] |= lab[1:] != lab[:-1]
    b[:, 1:] |= lab[:, 1:] != lab[:, :-1]
    b[:, :-1] |= lab[:, 1:] != lab[:, :-1]
    return b


def _frame_rng(seed: int, frame: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(frame), int(stream), 0xC0E5]))


def simulate_segmenter(
    gt_instance: np.ndarray,
    instance_class: np.ndarray,
    rng: np.random.Generator,
    noise: Optional[SegmenterNoise] = None,
    maps=None,
) -> Tuple[np.ndarray, dict]:
    """Turn a GT instance map into what a zero-shot segmenter (CropFormer / SAM) would output for the frame.

    Args:
        gt_instance: (H, W) GT instance map of the frame (0 = none).
        instance_class: maps GT instance id -> class id (to know things from stuff).
        rng: the random generator; every random event of the frame draws from it.
        noise: the failure model (default :class:`SegmenterNoise`).
        maps: an optional precomputed boundary warp (shared with :func:`simulate_semantics`); None = draw one.

    Returns:
        The uint16 mask-ID map (0 = no mask, IDs arbitrary in 1..65535 and unique within the frame) and a dict of
        the events applied, expressed in GT instance ids.
    """
    noise = noise or SegmenterNoise()
    h, w = gt_instance.shape
    area_img = float(h * w)
    n_stuff = len(scene_files.STUFF_CLASSES)
    events: dict = {"drops": [], "merges": [], "splits": [], "disconnected": []}

    # 1) one mask per GT object, optionally one per connected visible part
    lab = np.zeros((h, w), dtype=np.int64)
    src: List[int] = [0]  # working mask label -> GT instance id it came from
    for gid in np.unique(gt_instance):
        if gid == 0:
            continue
        m = (gt_instance == gid).astype(np.uint8)
        lab[m > 0] = len(src)
        src.append(int(gid))
        ncomp, comp, cstats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        # only sizeable parts become masks of their own; slivers seen between chair legs stay with the rest
        big = [c for c in range(1, ncomp) if cstats[c, cv2.CC_STAT_AREA] >= noise.small_area_frac * area_img]
        if len(big) > 1 and rng.random() < noise.disconnected_split_prob:
            events["disconnected"].append(int(gid))
            for c in big[1:]:
                lab[comp == c] = len(src)
                src.append(int(gid))
    is_thing = [False] + [bool(instance_class[g] > n_stuff) for g in src[1:]]

    # 2) missed masks: small ones often, any one occasionally
    areas = np.bincount(lab.ravel(), minlength=len(src))
    for mid in range(1, len(src)):
        if areas[mid] == 0:
            continue
        p_drop = noise.drop_prob
        if areas[mid] < noise.small_area_frac * area_img:
            p_drop = 1.0 - (1.0 - p_drop) * (1.0 - noise.small_drop_prob)
        if rng.random() < p_drop:
            lab[lab == mid] = 0
            events["drops"].append(src[mid])

    # 3) merges of a thing with an adjacent mask (weighted by the shared boundary length)
    kernel = np.ones((3, 3), np.uint8)
    involved = set()
    for mid in rng.permutation(np.arange(1, len(src))):
        mid = int(mid)
        if not is_thing[mid] or mid in involved or rng.random() >= noise.merge_prob:
            continue
        m = (lab == mid).astype(np.uint8)
        if not m.any():
            continue
        ring = (cv2.dilate(m, kernel) > 0) & (m == 0)
        nb = np.bincount(lab[ring], minlength=len(src)).astype(np.float64)
        nb[0] = 0.0
        nb[mid] = 0.0
        for j in involved:
            nb[j] = 0.0  # keep merges pairwise: a real segmenter rarely glues three objects together
        nb *= np.where(np.array(is_thing), 1.0, noise.merge_stuff_weight)
        if nb.sum() <= 0:
            continue
        other = int(rng.choice(len(nb), p=nb / nb.sum()))
        lab[lab == mid] = other
        involved.update((mid, other))
        events["merges"].append([src[mid], src[other]])

    # 4) splits of large masks by a random straight line through the centroid
    areas = np.bincount(lab.ravel(), minlength=len(src))
    yy, xx = np.mgrid[0:h, 0:w]
    for mid in range(1, len(src)):
        if areas[mid] < noise.split_min_area_frac * area_img or rng.random() >= noise.split_prob:
            continue
        sel = lab == mid
        cy, cx = yy[sel].mean(), xx[sel].mean()
        ang = rng.uniform(0.0, np.pi)
        side = sel & (((xx - cx) * np.cos(ang) + (yy - cy) * np.sin(ang)) > 0)
        frac = side.sum() / areas[mid]
        if 0.1 < frac < 0.9:
            lab[side] = len(src)
            src.append(src[mid])
            is_thing.append(is_thing[mid])
            events["splits"].append(src[mid])

    # 5) wobbly boundaries, and some boundary pixels left unlabeled
    if maps is None:
        maps = _warp_field((h, w), noise, rng)
    lab = _remap_labels(lab, maps)
    # Gaps between real masks come in stretches, not salt-and-pepper: threshold a smooth field along the
    # (2 px wide) boundary band.
    gate = _smooth_noise((h, w), noise.boundary_jitter_cell_px / 2.0, rng)
    edge = _boundary(lab)
    if edge.any() and noise.boundary_zero_prob > 0:
        lab[edge & (gate <= np.quantile(gate[edge], min(noise.boundary_zero_prob, 1.0)))] = 0

    # 6) arbitrary per-frame IDs: nothing links a mask ID to the same object in another frame
    present = np.unique(lab)
    present = present[present > 0]
    lut = np.zeros(int(lab.max()) + 1, dtype=np.uint16)
    lut[present] = rng.choice(65535, size=len(present), replace=False).astype(np.uint16) + 1
    out = lut[lab]
    events["num_masks"] = int(len(present))
    return out, events


def simulate_semantics(
    gt_instance: np.ndarray,
    instance_class: np.ndarray,
    sim_instance: np.ndarray,
    rng: np.random.Generator,
    noise: Optional[SegmenterNoise] = None,
    maps=None,
) -> Tuple[np.ndarray, list]:
    """Per-frame open-vocabulary semantic map (uint8 class ids, 0 = none).

    Each visible object gets its GT class, or with probability ``semantic_confusion_prob`` (scaled down for
    stuff) a plausible wrong class, independently per frame, so multi-view voting can beat any single view.
    The map is warped with the same boundary field as the instance masks, and is 0 wherever the instance
    segmenter reported no mask (the semantic labels classify the segmenter's regions).

    Args:
        gt_instance: (H, W) GT instance map of the frame (0 = none).
        instance_class: maps GT instance id -> class id.
        sim_instance: (H, W) the simulated segmenter's mask map of the frame (:func:`simulate_segmenter`).
        rng: the random generator.
        noise: the failure model (default :class:`SegmenterNoise`).
        maps: the boundary warp used for ``sim_instance``; None = draw a new one.

    Returns:
        The semantic map and the confusions applied, as ``[GT instance id, GT class name, class name used]``.
    """
    noise = noise or SegmenterNoise()
    cls_of = instance_class.astype(np.int64).copy()
    confusions = []
    for gid in np.unique(gt_instance):
        if gid == 0:
            continue
        name = CLASSES[cls_of[gid]]
        p = noise.semantic_confusion_prob * (noise.stuff_confusion_scale if name in scene_files.STUFF_CLASSES else 1.0)
        if name in CONFUSIONS and rng.random() < p:
            alts, wts = zip(*CONFUSIONS[name])
            wts = np.asarray(wts) / np.sum(wts)
            new = alts[int(rng.choice(len(alts), p=wts))]
            confusions.append([int(gid), name, new])
            cls_of[gid] = CLASS_ID[new]
    sem = cls_of[gt_instance]
    if maps is None:
        maps = _warp_field(gt_instance.shape, noise, rng)
    sem = _remap_labels(sem, maps)
    sem[sim_instance == 0] = 0
    return sem.astype(np.uint8), confusions


# --------------------------------------------------------------------------------------------------------------
# GT point cloud
# --------------------------------------------------------------------------------------------------------------
POINT_DENSITY_PER_M2 = 1000.0  # ~3 cm spacing: ~150k points for the whole room


def sample_surface_points(scene: Scene, rng: np.random.Generator, density: float = POINT_DENSITY_PER_M2,
                          with_face: bool = False):
    """Uniform-by-area samples on every exposed box face inside the room.

    A face sample is kept only if the point 2 mm in front of it is free space inside the room: this drops
    the outside of the room slabs, faces resting on the floor / a table, the wall behind a picture, the leg
    tops buried in a seat, etc.

    Args:
        scene: the room (:func:`build_scene`).
        rng: the random generator of the sample positions.
        density: samples per square metre of face.
        with_face: also return each point's box face.

    Returns:
        (xyz (N,3) float32, rgb uint8 (N,3), instance (N,), class (N,)) and, with ``with_face``, each point's box face
        (``box * 6 + axis * 2 + (normal sign > 0)``) for :func:`surface_triangles`.
    """
    room_lo, room_hi = np.zeros(3), np.array(scene.room)
    pts, boxes, axes, signs = [], [], [], []
    for b in range(len(scene.lo)):
        for a in range(3):
            u, v = [i for i in range(3) if i != a]
            for sgn, plane in ((-1.0, scene.lo[b, a]), (1.0, scene.hi[b, a])):
                if plane < room_lo[a] - 1e-9 or plane > room_hi[a] + 1e-9:
                    continue
                lo_u, hi_u = max(scene.lo[b, u], 0.0), min(scene.hi[b, u], room_hi[u])
                lo_v, hi_v = max(scene.lo[b, v], 0.0), min(scene.hi[b, v], room_hi[v])
                if hi_u <= lo_u or hi_v <= lo_v:
                    continue
                n = int(round((hi_u - lo_u) * (hi_v - lo_v) * density))
                if n == 0:
                    continue
                p = np.empty((n, 3))
                p[:, a] = plane
                p[:, u] = rng.uniform(lo_u, hi_u, n)
                p[:, v] = rng.uniform(lo_v, hi_v, n)
                pts.append(p)
                boxes.append(np.full(n, b))
                axes.append(np.full(n, a))
                signs.append(np.full(n, sgn))
    p, box, axis, sign = map(np.concatenate, (pts, boxes, axes, signs))
    q = p.copy()
    q[np.arange(len(q)), axis] += 0.002 * sign
    keep = np.all((q > room_lo) & (q < room_hi), axis=-1)
    for s in range(0, len(q), 20000):
        qs = q[s : s + 20000, None]
        inside = np.all((qs >= scene.lo[None]) & (qs <= scene.hi[None]), axis=-1).any(-1)
        keep[s : s + 20000] &= ~inside
    p, box, axis, sign = p[keep], box[keep], axis[keep], sign[keep]
    rgb = np.round(surface_colour(scene, p, box, axis, sign) * 255.0).astype(np.uint8)
    inst = scene.box_instance[box]
    out = (p.astype(np.float32), rgb, inst.astype(np.int32), scene.instance_class[inst].astype(np.int32))
    return out + ((box * 6 + axis * 2 + (sign > 0)).astype(np.int64),) if with_face else out


MESH_MAX_EDGE_M = 0.15  # surface_triangles drops longer triangle edges (they would bridge the holes of a face)


def surface_triangles(xyz: np.ndarray, face: np.ndarray, max_edge: float = MESH_MAX_EDGE_M) -> np.ndarray:
    """A triangle mesh over the sampled points themselves (vertex order kept, so superpoints computed on
    ``gt/mesh.ply`` label ``gt/points.ply``): a 2D Delaunay triangulation of each box face's samples, edges
    longer than ``max_edge`` dropped, every triangle oriented along the face's outward normal.

    Args:
        xyz: (N, 3) sampled points in metres.
        face: (N,) box face of each point (:func:`sample_surface_points` with ``with_face``).
        max_edge: triangles with a longer edge (metres) are dropped.

    Returns:
        (F, 3) int64 vertex indices into ``xyz``.
    """
    from scipy.spatial import Delaunay

    xyz = np.asarray(xyz, dtype=np.float64)
    tris = []
    order = np.argsort(face, kind="stable")
    bounds = np.flatnonzero(np.diff(face[order])) + 1
    for idx in np.split(order, bounds):
        if len(idx) < 3:
            continue
        f = int(face[idx[0]])
        axis, positive = (f % 6) // 2, f % 2 == 1
        uv = xyz[idx][:, [i for i in range(3) if i != axis]]
        try:
            t = idx[Delaunay(uv).simplices]
        except Exception:  # all samples collinear (a sliver face): nothing to triangulate
            continue
        p = xyz[t]
        longest = np.max(np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2), axis=1)
        t, p = t[longest <= max_edge], p[longest <= max_edge]
        normal_along = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])[:, axis]
        flip = (normal_along < 0) if positive else (normal_along > 0)
        t[flip] = t[flip][:, [0, 2, 1]]
        tris.append(t)
    return np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray, instance: np.ndarray, semantic: np.ndarray) -> None:
    """Binary little-endian PLY: float x,y,z; uchar red,green,blue; int instance, semantic (the export format)."""
    from cues3d_ns.io.export import write_labelled_points

    write_labelled_points(path, np.asarray(xyz), np.asarray(rgb, dtype=np.uint8), np.asarray(instance), np.asarray(semantic))


# --------------------------------------------------------------------------------------------------------------
# Dataset writer
# --------------------------------------------------------------------------------------------------------------
_FRAME_DIRS = (scene_files.IMAGES_DIR, scene_files.INSTANCE_DIR, scene_files.SEMANTIC_DIR, f"{scene_files.GT_DIR}/{scene_files.GT_INSTANCE_DIR}",
               f"{scene_files.GT_DIR}/{scene_files.GT_SEMANTIC_DIR}", f"{scene_files.GT_DIR}/{scene_files.GT_DEPTH_DIR}")


def _prepare_output(output: Path) -> None:
    """Create the layout.  A non-empty directory is only reused if it is a previous synth output (then our
    stale frame files are removed so a run with fewer frames leaves no leftovers)."""
    if output.exists() and any(output.iterdir()):
        meta = output / scene_files.TRANSFORMS_FILE
        ok = False
        if meta.is_file():
            try:
                ok = "cues3d_synth" in json.loads(meta.read_text())
            except (OSError, ValueError):
                ok = False
        if not ok:
            raise FileExistsError(f"{output} is not empty and is not a cues3d synth output; refusing to write")
        for sub in _FRAME_DIRS:
            for f in (output / sub).glob("frame_*.png"):
                f.unlink()
    for sub in _FRAME_DIRS:
        (output / sub).mkdir(parents=True, exist_ok=True)


def _imwrite(path: Path, img: np.ndarray) -> None:
    safe_io.write_image(path, img)  # atomic, cv2's False return raises


def generate_scene(
    output: Path,
    frames: int = 100,
    width: int = 160,
    height: int = 120,
    seed: int = 0,
    progress: bool = True,
    noise: Optional[SegmenterNoise] = None,
    layout: str = DEFAULT_LAYOUT,
) -> dict:
    """Render the synthetic room into ``output`` (nerfstudio layout + GT, see the module docstring).

    Args:
        output: the scene folder; a non-empty folder is only reused if it is a previous synth output.
        frames: the number of views along :func:`camera_poses`.
        width: image width in pixels.
        height: image height in pixels.
        seed: seed of all the randomness (segmenter and semantic noise, boundary warps, GT point samples).
        progress: show a progress bar (when ``rich`` is installed).
        noise: the segmenter failure model (default :class:`SegmenterNoise`).
        layout: one of :data:`LAYOUTS`; ``basic`` writes exactly the scene (and class list) of the time before the
            small things.

    Returns:
        A summary dict (frames, objects, classes, mean masks per frame, noise event counts, ...).

    Raises:
        FileExistsError: ``output`` is not empty and not a synth output.
        ValueError: unknown ``layout``.
    """
    t0 = time.time()
    output = Path(output)
    noise = noise or SegmenterNoise()
    classes = layout_classes(layout)
    _prepare_output(output)
    scene = build_scene(layout)
    K = intrinsics(width, height)
    poses = camera_poses(frames)
    for c2w in poses:  # the camera path must stay in free space (cast_rays assumes origins outside all boxes)
        eye = c2w[:3, 3]
        if np.any(np.all((eye >= scene.lo - 0.1) & (eye <= scene.hi + 0.1), axis=-1)):
            raise AssertionError("camera path too close to an object")

    frames_meta = []
    stats = dict(masks=[], gt=[], unlabeled=[], merges=0, splits=0, drops=0, disconnected=0, confusions=0)
    frame_events = []
    seen = np.zeros(scene.num_instances + 1, dtype=np.int64)
    area = np.zeros(scene.num_instances + 1, dtype=np.int64)  # GT pixels per instance over all frames

    bar = None
    if progress:
        try:
            from rich.progress import Progress

            bar = Progress(transient=True)
            task = bar.add_task("[cyan]synth: rendering frames", total=frames)
            bar.start()
        except ImportError:  # rich is optional for this module
            bar = None
    try:
        for i, c2w in enumerate(poses):
            rgb, gt_inst, gt_sem, depth = render_frame(scene, c2w, width, height, K)
            maps = _warp_field((height, width), noise, _frame_rng(seed, i, 0))
            sim_inst, ev = simulate_segmenter(gt_inst, scene.instance_class, _frame_rng(seed, i, 1), noise, maps)
            sim_sem, conf = simulate_semantics(gt_inst, scene.instance_class, sim_inst, _frame_rng(seed, i, 2),
                                               noise, maps)
            name = f"frame_{i:05d}.png"
            _imwrite(output / scene_files.IMAGES_DIR / name, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            _imwrite(output / scene_files.INSTANCE_DIR / name, sim_inst.astype(np.uint16))
            _imwrite(output / scene_files.SEMANTIC_DIR / name, sim_sem.astype(np.uint8))
            _imwrite(output / "gt/instance" / name, gt_inst.astype(np.uint16))
            _imwrite(output / "gt/semantic" / name, gt_sem.astype(np.uint8))
            _imwrite(output / "gt/depth" / name, np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16))
            frames_meta.append(
                {
                    "file_path": f"images/{name}",
                    "transform_matrix": c2w.tolist(),
                    "instance_file_path": f"instances/{name}",
                    "semantic_file_path": f"semantics/{name}",
                }
            )
            ids = np.unique(gt_inst)
            seen[ids[ids > 0]] += 1
            area += np.bincount(gt_inst.ravel(), minlength=len(area))[: len(area)]
            stats["masks"].append(ev["num_masks"])
            stats["gt"].append(int((ids > 0).sum()))
            stats["unlabeled"].append(float((sim_inst == 0).mean()))
            for key in ("merges", "splits", "drops", "disconnected"):
                stats[key] += len(ev[key])
            stats["confusions"] += len(conf)
            frame_events.append(dict(frame=i, **ev, confusions=conf))
            if bar is not None:
                bar.advance(task)
    finally:
        if bar is not None:
            bar.stop()

    transforms = {
        "camera_model": "OPENCV",
        **K,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "frames": frames_meta,
        "cues3d_synth": {"seed": int(seed), "version": SYNTH_VERSION, "generator": "cues3d_ns.data.synth",
                         "layout": layout},
    }
    safe_io.replace_user_file(output / scene_files.TRANSFORMS_FILE, json.dumps(transforms, indent=2))
    safe_io.write_text(output / scene_files.CLASSES_FILE, "\n".join(classes) + "\n")
    gt = output / scene_files.GT_DIR
    # No benchmark_id: the synth room's benchmark label space is its own class ids (export maps them 1:1).
    safe_io.write_text(gt / scene_files.GT_CLASSES_FILE,
        json.dumps([{"id": i, "name": n, "stuff": n in scene_files.STUFF_CLASSES} for i, n in enumerate(classes)], indent=2)
    )
    safe_io.write_text(gt / "instances.json", json.dumps(scene.instances, indent=2))

    xyz, prgb, pinst, psem, pface = sample_surface_points(scene, _frame_rng(seed, 0, 3), with_face=True)
    write_ply(gt / scene_files.GT_POINTS_FILE, xyz, prgb, pinst, psem)
    # The same vertices as a triangle mesh, for `cues3d superpoints gt/mesh.ply` (ScanNet ships its scan as a mesh).
    from cues3d_ns.io.superpoints import write_mesh

    write_mesh(gt / scene_files.GT_MESH_FILE, xyz, surface_triangles(xyz, pface), prgb)
    labels = psem.astype(np.int64) * 1000 + pinst
    safe_io.write_text(gt / scene_files.GT_POINT_LABELS_FILE, "\n".join(map(str, labels.tolist())) + "\n")

    n_stuff = sum(1 for inst in scene.instances if CLASSES[inst["class_id"]] in scene_files.STUFF_CLASSES)
    small = [inst for inst in scene.instances if CLASSES[inst["class_id"]] in SMALL_CLASSES]
    # mean GT pixel area of each small thing over the frames it appears in (what eval's size buckets use)
    small_area = {inst["name"]: round(float(area[inst["id"]] / seen[inst["id"]]), 1) if seen[inst["id"]] else 0.0
                  for inst in small}
    summary = {
        "output": str(output),
        "frames": int(frames),
        "width": int(width),
        "height": int(height),
        "seed": int(seed),
        "layout": layout,
        "objects": scene.num_instances,
        "things": scene.num_instances - n_stuff,
        "stuff": n_stuff,
        "small_things": len(small),
        "classes": len(classes),
        "masks_per_frame_mean": float(np.mean(stats["masks"])) if frames else 0.0,
        "gt_instances_per_frame_mean": float(np.mean(stats["gt"])) if frames else 0.0,
        "unlabeled_pixel_frac_mean": float(np.mean(stats["unlabeled"])) if frames else 0.0,
        "merges": stats["merges"],
        "splits": stats["splits"],
        "drops": stats["drops"],
        "disconnected_splits": stats["disconnected"],
        "semantic_confusions": stats["confusions"],
        "min_views_per_object": int(seen[1:].min()) if frames else 0,
        "points": int(len(xyz)),
        "small_thing_mean_area_px": small_area,
        "noise": asdict(noise),
        "seconds": round(time.time() - t0, 3),
    }
    safe_io.write_text(gt / "segmenter_events.json", json.dumps({"summary": summary, "frames": frame_events}))
    return summary
