"""Benchmark: vectorized 3D instance disambiguation vs a straightforward reference.

Builds a synthetic, ScanNet-scale mask set (default: 240 views, ~13k masks, ~50M back-projected
points, 200 rendered-ID groups of which 60 hold 2-5 look-alike objects placed >= 1 m apart, plus
objects that only one view sees) and runs

* ``ours``: :func:`cues3d_ns.core.disambiguation.disambiguate` (numpy/scipy, vectorized);
* ``reference``: :func:`reference_disambiguate` below, Algorithm 1 written the way its pseudo-code
  reads (python dict of matched label pairs, per-point python loops for relabelling and for
  re-voxelizing the merged cloud, per-mask ``np.unique`` voxelization, cKDTree for the nearest
  neighbours).  It implements the same grouping semantics as ``ours`` (voxel-mean
  representatives, best qualifying ``la`` per ``lb``, sizes snapshotted before relabelling), so
  both should produce the same IDs.

It prints wall and CPU time (the CPU column matters on a shared machine), peak RSS increase,
number of output instances and ARI/NMI against the true objects, plus the "before" score
(rendered IDs as the grouping).  ``ours`` runs single-threaded (like-for-like with the
single-threaded reference), with ``--workers`` threads, and with ``multi_match="union"``.

When the reference would take too long (``--ref-budget`` seconds), it is run on a random subset
of groups only; ``ours`` is then timed on the same subset too (for a like-for-like speed-up) and
the table says so.  ``ours`` always also runs on the full input.

Usage::

    .venv/bin/python benchmarks/disambiguation.py                     # full scale
    .venv/bin/python benchmarks/disambiguation.py --views 60 --point-scale 0.25   # quick
    .venv/bin/python benchmarks/disambiguation.py --skip-ref --views-vote 2       # + the views' vote's cost
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import threading
import time
from typing import Dict, List, Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

# Run as a script from the repository root: make the package importable without installing it.
# (Do not import this file as ``benchmarks.*``: nerfstudio's wheel ships a top-level
# ``benchmarks`` package.)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from cues3d_ns.core.disambiguation import absorb_unsupported, disambiguate, rejoin_within_groups  # noqa: E402
from cues3d_ns.core.grouping_metrics import grouping_scores, unlabelled_as_singletons  # noqa: E402

# ---------------------------------------------------------------------------------------------
# Reference implementation (loop-and-dict, as the pseudo-code reads)
# ---------------------------------------------------------------------------------------------


def _ref_voxelize_mask(points: np.ndarray, voxel_size: float):
    """One mask -> list of (voxel tuple, mean xyz, count)."""
    p = np.asarray(points, dtype=np.float64)
    p = p[np.isfinite(p).all(axis=1)] if p.size else p.reshape(0, 3)
    if p.shape[0] == 0:
        return []
    ijk = np.floor(p / voxel_size).astype(np.int64)
    uniq, inv = np.unique(ijk, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    cnt = np.bincount(inv)
    mean = np.stack([np.bincount(inv, weights=p[:, d]) for d in range(3)], axis=1) / cnt[:, None]
    return [(tuple(v), mean[i], float(cnt[i])) for i, v in enumerate(uniq.tolist())]


def reference_disambiguate(
    points: Sequence[np.ndarray],
    group_ids: Sequence[int],
    voxel_size: float = 0.05,
    match_distance: float = 0.075,
    min_matches: float = 50,
) -> np.ndarray:
    """Algorithm 1, straightforwardly.  Same output contract as ``disambiguate``."""
    L = len(points)
    groups: Dict[int, List[int]] = {}
    for i, g in enumerate(np.asarray(group_ids).tolist()):
        groups.setdefault(g, []).append(i)

    root = list(range(L))
    for members in groups.values():
        # A cloud is a dict of parallel python lists: label, voxel, mean xyz, weight.
        clouds = []
        Z = {}
        for m in members:
            vox = _ref_voxelize_mask(points[m], voxel_size)
            if not vox:
                continue  # empty mask: its own ID (root[m] = m)
            clouds.append(
                {
                    "lab": [m] * len(vox),
                    "vox": [v for v, _, _ in vox],
                    "xyz": [x for _, x, _ in vox],
                    "w": [w for _, _, w in vox],
                }
            )
            Z[m] = [m]

        while len(clouds) > 1:
            nxt = []
            for l in range(len(clouds) // 2):
                A, B = clouds[2 * l], clouds[2 * l + 1]
                tree = cKDTree(np.array(A["xyz"]))
                dist, idx = tree.query(np.array(B["xyz"]), k=1, distance_upper_bound=match_distance)
                # Count matched label pairs in a dictionary.
                O: Dict[Tuple[int, int], int] = {}
                for mb in range(len(B["lab"])):
                    if dist[mb] < match_distance:
                        key = (A["lab"][idx[mb]], B["lab"][mb])
                        O[key] = O.get(key, 0) + 1
                A_lab = np.array(A["lab"])
                B_lab = np.array(B["lab"])
                best: Dict[int, Tuple[int, int]] = {}
                for (la, lb), o in O.items():
                    less = min(int((A_lab == la).sum()), int((B_lab == lb).sum()))
                    if o > less / 2 or o > min_matches:
                        cur = best.get(lb)
                        if cur is None or o > cur[1] or (o == cur[1] and la < cur[0]):
                            best[lb] = (la, o)
                relabel = {lb: la for lb, (la, _) in best.items()}
                for lb, la in relabel.items():
                    Z[la].extend(Z.pop(lb))
                # Relabel B's points, point by point.
                for i in range(len(B["lab"])):
                    if B["lab"][i] in relabel:
                        B["lab"][i] = relabel[B["lab"][i]]
                # Merged cloud A u B, re-voxelized per (label, voxel) with weighted means.
                acc: Dict[Tuple[int, tuple], list] = {}
                for C in (A, B):
                    for lab, v, x, w in zip(C["lab"], C["vox"], C["xyz"], C["w"]):
                        key = (lab, v)
                        if key in acc:
                            a = acc[key]
                            a[0] += x[0] * w
                            a[1] += x[1] * w
                            a[2] += x[2] * w
                            a[3] += w
                        else:
                            acc[key] = [x[0] * w, x[1] * w, x[2] * w, w]
                merged = {"lab": [], "vox": [], "xyz": [], "w": []}
                for (lab, v), (sx, sy, sz, w) in acc.items():
                    merged["lab"].append(lab)
                    merged["vox"].append(v)
                    merged["xyz"].append(np.array([sx / w, sy / w, sz / w]))
                    merged["w"].append(w)
                nxt.append(merged)
            if len(clouds) % 2:
                nxt.append(clouds[-1])
            clouds = nxt

        for la, ms in Z.items():
            for m in ms:
                root[m] = la

    # Number 1..K in order of first appearance.
    ids, out = {}, []
    for r in root:
        if r not in ids:
            ids[r] = len(ids) + 1
        out.append(ids[r])
    return np.array(out, dtype=np.int64)


# ---------------------------------------------------------------------------------------------
# Synthetic ScanNet-scale scene
# ---------------------------------------------------------------------------------------------

_FACES = [(0, -1), (0, 1), (1, -1), (1, 1), (2, -1), (2, 1)]  # (axis, sign) of the box faces


def _surface_samples(rng, shape: str, half: np.ndarray, n: int):
    """n points and outward normals on a box/ellipsoid centred at 0 with half-extents ``half``."""
    if shape == "box":
        areas = np.array([4 * half[(a + 1) % 3] * half[(a + 2) % 3] for a, _ in _FACES])
        face = rng.choice(6, size=n, p=areas / areas.sum())
        p = rng.uniform(-1, 1, size=(n, 3)) * half
        nrm = np.zeros((n, 3))
        for f, (a, s) in enumerate(_FACES):
            sel = face == f
            p[sel, a] = s * half[a]
            nrm[sel, a] = s
        return p, nrm
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    nrm = u / half
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return u * half, nrm


def _view_points(rng, template, view_dir, n, crop, occlude):
    """Partial view of an object (points relative to its centre) from a dense surface template.

    Keeps the side facing the camera, optionally a patch (``crop``: centre, radius) and the part in
    front of an occluding plane (``occlude``: normal, offset), then draws ``n`` points from it with
    depth noise.  Drawing from a template (with replacement; the noise separates duplicates) is
    what makes building 50M points affordable.
    """
    p, nrm, sq = template
    keep = nrm @ view_dir > 0.05
    if crop is not None:
        c, r = crop
        keep &= sq - 2.0 * (p @ c) + c @ c < r * r
    if occlude is not None:
        keep &= p @ occlude[0] > occlude[1]
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return np.zeros((0, 3))
    q = p[idx[rng.integers(0, idx.size, size=n)]]
    # Depth noise along the viewing ray, a little isotropic noise, and 2 % "bleeding" outliers
    # pushed behind the surface (rendered depth at mask edges).
    depth_err = rng.normal(0, 0.01, size=n)
    out = rng.random(n) < 0.02
    depth_err[out] += rng.uniform(0.1, 0.5, size=int(out.sum()))
    return q - depth_err[:, None] * view_dir + rng.normal(0, 0.003, size=(n, 3))


def make_scene(
    views: int = 240,
    point_scale: float = 1.0,
    groups: int = 200,
    multi_groups: int = 60,
    seen_once: int = 300,
    masks_full: int = 13000,
    points_full: float = 50e6,
    seed: int = 0,
    with_frames: bool = False,
    with_views: bool = False,
):
    """Synthetic mask set.  Returns (points list, group ids, true object ids) in frame order (+ the frame of
    each mask with ``with_frames``, + each mask's (L, 3) direction towards its view and its object's (L, 3) centre
    with ``with_views``).

    ``views`` scales the number of views each object is seen in (and thus the masks),
    ``point_scale`` the points per mask.  Defaults give ~13k masks and ~50M points.
    """
    rng = np.random.default_rng(seed)
    room = np.array([12.0, 10.0, 3.0])
    objects = []  # (group, shape, half extents, centre)
    group_objs: List[List[int]] = []
    for g in range(groups):
        k = int(rng.integers(2, 6)) if g < multi_groups else 1
        shape = "box" if rng.random() < 0.6 else "ellipsoid"
        r = rng.random()
        size = rng.uniform(0.2, 0.6) if r < 0.5 else rng.uniform(0.6, 1.2) if r < 0.85 else rng.uniform(1.2, 2.5)
        half = size / 2 * rng.uniform(0.5, 1.0, size=3)
        group_objs.append([])
        for _ in range(k):
            objects.append([g, shape, half, None])
            group_objs[g].append(len(objects) - 1)
    n_multi_view = len(objects)
    for _ in range(seen_once):  # objects one view sees, sharing a rendered ID with a group
        g = int(rng.integers(groups))
        size = rng.uniform(0.15, 0.8)
        objects.append([g, "box" if rng.random() < 0.5 else "ellipsoid", size / 2 * rng.uniform(0.5, 1, 3), None])
        group_objs[g].append(len(objects) - 1)

    # Place each group's objects: look-alikes (and the seen-once ones) >= 1 m apart.
    for g in range(groups):
        placed: List[Tuple[np.ndarray, float]] = []
        for o in group_objs[g]:
            half = objects[o][2]
            for _ in range(1000):
                c = rng.uniform([0, 0, 0], room)
                c[2] = half[2] if rng.random() < 0.6 else rng.uniform(half[2], room[2] - half[2])
                if all(np.linalg.norm(c - c2) > np.linalg.norm(half) + r2 + 1.0 for c2, r2 in placed):
                    break
            placed.append((c, float(np.linalg.norm(half))))
            objects[o][3] = c

    # Views per object (~masks_full in total at 240 views), contiguous-ish frame windows, and a
    # camera direction that turns slowly with the frame index (neighbouring frames overlap most).
    weights = rng.uniform(0.3, 1.7, size=n_multi_view)
    n_views = weights / weights.sum() * (masks_full - seen_once) * views / 240.0
    n_views = np.clip(np.round(n_views), 2, views).astype(int)
    area = np.array([np.prod(np.sort(o[2])[1:]) for o in objects])  # ~ projected area
    records = []  # (frame, object, view_dir, crop, occlusion, relative size)
    for o, obj in enumerate(objects):
        nv = int(n_views[o]) if o < n_multi_view else 1
        span = min(views, max(nv, int(nv * rng.uniform(1.2, 3.0))))
        start = int(rng.integers(0, views - span + 1))
        frames = np.sort(rng.choice(span, size=nv, replace=False)) + start
        az0, rate = rng.uniform(0, 2 * np.pi), rng.uniform(0.01, 0.05) * rng.choice([-1, 1])
        big = np.max(obj[2]) > 0.6
        for f in frames:
            az = az0 + rate * (f - start)
            el = rng.uniform(0.15, 0.9)
            d = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
            crop = None
            if big:  # a large object rarely fits the image: keep a patch around a surface point
                p, nrm = _surface_samples(rng, obj[1], obj[2], 64)
                vis = p[nrm @ d > 0.05]
                if vis.shape[0]:
                    crop = (vis[0], rng.uniform(0.5, 0.9))
            occl = None
            if rng.random() < 0.3:  # partial occlusion: cut by a random plane near the centre
                nvec = rng.normal(size=3)
                nvec /= np.linalg.norm(nvec)
                occl = (nvec, -0.3 * float(np.abs(obj[2] @ np.abs(nvec))))
            records.append((int(f), o, d, crop, occl, rng.lognormal(0.0, 0.5)))

    # Points per mask ~ projected area x lognormal jitter, scaled to the requested total.
    rel = np.array([area[o] * s for _, o, _, _, _, s in records])
    total = points_full * views / 240.0 * point_scale
    counts = np.maximum(1, np.round(rel / rel.sum() * total)).astype(int)

    # Generate object by object (one dense template each), then put the masks in frame order.
    by_obj: Dict[int, List[int]] = {}
    for i, r in enumerate(records):
        by_obj.setdefault(r[1], []).append(i)
    mask_pts: List[np.ndarray] = [None] * len(records)  # type: ignore[list-item]
    for o, recs in by_obj.items():
        g, shape, half, c = objects[o]
        p, nrm = _surface_samples(rng, shape, half, 40000)
        template = (p, nrm, np.einsum("ij,ij->i", p, p))
        for i in recs:
            _, _, d, crop, occl, _ = records[i]
            mask_pts[i] = (_view_points(rng, template, d, int(counts[i]), crop, occl) + c).astype(np.float32)

    order = sorted(range(len(records)), key=lambda i: (records[i][0], records[i][1]))
    pts = [mask_pts[i] for i in order]
    gids = [objects[records[i][1]][0] for i in order]
    tids = [records[i][1] for i in order]
    if with_frames:
        frames = np.array([records[i][0] for i in order], dtype=np.int64)
        out = (pts, np.array(gids, dtype=np.int64), np.array(tids, dtype=np.int64), frames)
        if with_views:
            dirs = np.array([records[i][2] for i in order], dtype=np.float64)
            centres = np.array([objects[records[i][1]][3] for i in order], dtype=np.float64)
            out += (dirs, centres)
        return out
    return pts, np.array(gids, dtype=np.int64), np.array(tids, dtype=np.int64)


def frame_surfaces(pts, frames, dirs, centres, size=(120, 160), focal=80.0):
    """Per frame a :class:`~cues3d_ns.core.view_votes.ViewSurface` (what ``--pipeline.views-vote`` keeps) and each
    mask's ID in its frame (1, 2, ... in mask order).

    The synthetic masks have no shared camera: each frame's camera is put where its objects were seen from on
    average (3 m along each mask's viewing direction), looking at their centres, a 90 degree view at 160x120
    cells like phase 2 keeps, and its masks' points are z-buffered into it (nearest point per cell).  The generator
    gives a frame objects from all over the room, so only ~9 % of the points fall inside their frame's view (on
    their own mask there).  Good for the vote's cost, which is mostly projecting up to ``MAX_VOTE_POINTS`` points
    of an instance into each view of the other (done whether or not they land in the image); a real capture's views
    have a say on more pairs, so its share of the later steps (the k-d test of a separating mask) is larger."""
    from cues3d_ns.core.view_votes import points_surface

    h, w = size
    intrinsics = (focal, focal, w / 2.0, h / 2.0)
    mask_ids = np.zeros(len(pts), dtype=np.int64)
    surfaces = {}
    for f in np.unique(frames).tolist():
        idx = np.flatnonzero(frames == f)
        mask_ids[idx] = np.arange(1, idx.shape[0] + 1)
        eye = (centres[idx] + 3.0 * dirs[idx]).mean(axis=0)
        forward = centres[idx].mean(axis=0) - eye
        forward /= max(np.linalg.norm(forward), 1e-9)
        z = -forward  # OpenGL: the camera looks along -z
        up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
        x = np.cross(up, z)
        x /= np.linalg.norm(x)
        c2w = np.concatenate([np.stack([x, np.cross(z, x), z], axis=1), eye[:, None]], axis=1)
        p = np.concatenate([pts[i] for i in idx])
        owner = np.repeat(mask_ids[idx], [pts[i].shape[0] for i in idx])
        surfaces[f] = points_surface(c2w, intrinsics, p, owner, h, w)
    return mask_ids, surfaces


# ---------------------------------------------------------------------------------------------
# Measuring
# ---------------------------------------------------------------------------------------------


def _rss_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


class _PeakRSS:
    """Peak resident memory increase of a block, in MiB.

    Resets the kernel's high-water mark (``/proc/self/clear_refs``) when allowed, else polls.
    """

    def __enter__(self):
        gc.collect()
        self.base = _rss_kb("VmRSS")
        self.peak = self.base
        self._stop = False
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            self._thread = None
        except OSError:
            self._thread = threading.Thread(target=self._poll, daemon=True)
            self._thread.start()
        return self

    def _poll(self):
        while not self._stop:
            self.peak = max(self.peak, _rss_kb("VmRSS"))
            time.sleep(0.005)

    def __exit__(self, *exc):
        self._stop = True
        if self._thread is None:
            self.peak = _rss_kb("VmHWM")
        else:
            self._thread.join()
        self.mib = max(0, self.peak - self.base) / 1024.0


_CPU: Dict[float, float] = {}  # wall time -> CPU time of the same run (for the table)


def _run(fn, *args, **kw):
    """Result, wall seconds and peak RSS increase (MiB); CPU seconds are kept in ``_CPU``.

    CPU time is printed too because this machine is shared: other processes stretch wall time.
    """
    with _PeakRSS() as mem:
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        dt = time.perf_counter() - t0
        _CPU[dt] = time.process_time() - c0
    return out, dt, mem.mib


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=240, help="views (scales masks per object); 240 = ScanNet scale")
    ap.add_argument("--point-scale", type=float, default=1.0, help="points per mask relative to full scale")
    ap.add_argument("--groups", type=int, default=200)
    ap.add_argument("--multi-groups", type=int, default=60, help="groups holding 2-5 look-alike objects")
    ap.add_argument("--seen-once", type=int, default=300, help="objects seen by a single view")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ref-budget", type=float, default=900.0,
                    help="seconds the reference may take; above that it runs on a random subset of groups")
    ap.add_argument("--ref-groups", type=int, default=None, help="force the reference onto this many random groups")
    ap.add_argument("--skip-ref", action="store_true")
    ap.add_argument("--workers", type=int, default=-1, help="threads for the parallel run of ours (-1: all cores)")
    ap.add_argument("--views-vote", type=int, default=0, metavar="K",
                    help="also time --pipeline.separating-views K with --pipeline.views-vote tree / rejoin (and the "
                         "count alone) on per-frame surfaces (frame_surfaces); 0: skip")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    pts, gids, tids, frames, dirs, centres = make_scene(args.views, args.point_scale, args.groups, args.multi_groups,
                                                       args.seen_once, seed=args.seed, with_frames=True, with_views=True)
    n_pts = sum(p.shape[0] for p in pts)
    print(f"scene: {len(pts)} masks, {n_pts / 1e6:.1f}M points, {len(np.unique(gids))} groups, "
          f"{len(np.unique(tids))} objects, {args.views} views (built in {time.perf_counter() - t0:.1f}s)")

    rows = []
    before = grouping_scores(gids, tids)
    rows.append(("before (rendered IDs)", "full", None, None, before))

    # Single-threaded first (the like-for-like comparison with the single-threaded reference),
    # then with all cores, then the "union" multi-match variant for comparison.
    ours, t_ours, m_ours = _run(disambiguate, pts, gids, workers=1)
    rows.append(("ours (1 thread)", "full", t_ours, m_ours, grouping_scores(ours, tids)))
    par, t_par, m_par = _run(disambiguate, pts, gids, workers=args.workers)
    assert np.array_equal(par, ours), "the thread count must not change the result"
    rows.append((f"ours (workers={args.workers})", "full", t_par, m_par, grouping_scores(par, tids)))
    uni, t_uni, m_uni = _run(disambiguate, pts, gids, workers=args.workers, multi_match="union")
    rows.append(("ours multi_match=union", "full", t_uni, m_uni, grouping_scores(uni, tids)))
    # The passes after the tree that training runs by default (beyond the paper; see disambiguation.py): the rejoin
    # pass with the tree's tau_n (before session 9, for comparison) and without it (its default).
    rej_n, t_rej_n, m_rej_n = _run(rejoin_within_groups, pts, gids, par, min_matches=50)
    rows.append(("+ rejoin, also by tau_n", "full", t_rej_n, m_rej_n, grouping_scores(rej_n, tids)))
    rej, t_rej, m_rej = _run(rejoin_within_groups, pts, gids, par)
    rows.append(("+ rejoin_within_groups", "full", t_rej, m_rej, grouping_scores(rej, tids)))
    npts = [p.shape[0] for p in pts]
    both = absorb_unsupported(rej, gids, frames, npts, min_views=2)
    rows.append(("+ absorb_unsupported(2)", "full", None, None, grouping_scores(both, tids)))
    # Unsupported instances dropped instead (ID 0, scored as singletons: unlabelled masks group with nothing).
    dropped = absorb_unsupported(rej, gids, frames, npts, min_views=2, unsupported="drop")
    sc_drop = grouping_scores(unlabelled_as_singletons(dropped), tids)
    sc_drop["num_pred"] = int(np.unique(dropped[dropped > 0]).shape[0])  # instances, not the singletons
    rows.append(("+ absorb_unsupported drop", "full", None, None, sc_drop))
    if args.views_vote > 0:
        k = args.views_vote
        t = time.perf_counter()
        mids, surfaces = frame_surfaces(pts, frames, dirs, centres)
        print(f"surfaces: {len(surfaces)} views at 160x120 cells in {time.perf_counter() - t:.1f}s")
        # As Cues3DPipeline.disambiguate_masks passes them: the tree keeps two masks of one view apart (K = 1),
        # the rejoin pass counts (or votes over) K views.
        tree_count, count = dict(frames=frames, separating_views=min(k, 1)), dict(frames=frames, separating_views=k)
        tree_vote, vote = (dict(c, mask_ids=mids, surfaces=surfaces) for c in (tree_count, count))
        for name, tree_kw, rejoin_kw in ((f"count K={k}", tree_count, count),
                                         (f"rejoin votes K={k}", tree_count, vote),
                                         (f"tree votes K={k}", tree_vote, vote)):
            tree, t_tree, m_tree = _run(disambiguate, pts, gids, workers=args.workers, **tree_kw)
            rows.append((f"ours, {name}", "full", t_tree, m_tree, grouping_scores(tree, tids)))
            joined, t_join, m_join = _run(rejoin_within_groups, pts, gids, tree, **rejoin_kw)
            rows.append((f"+ rejoin, {name}", "full", t_join, m_join, grouping_scores(joined, tids)))

    if not args.skip_ref:
        # Estimate the reference cost on 5 % of the groups unless a subset size is forced.
        ug = np.unique(gids)
        rng = np.random.default_rng(1234)
        perm = rng.permutation(ug)
        subset = None
        if args.ref_groups is not None:
            subset = perm[: args.ref_groups]
        else:
            probe_groups = perm[: max(1, len(ug) // 20)]
            sel = np.isin(gids, probe_groups)
            idx = np.flatnonzero(sel)
            t = time.perf_counter()
            reference_disambiguate([pts[i] for i in idx], gids[idx])
            t_probe = time.perf_counter() - t
            frac = sum(pts[i].shape[0] for i in idx) / n_pts
            est = t_probe / max(frac, 1e-9)
            print(f"reference probe: {len(probe_groups)} groups ({100 * frac:.1f}% of points) in "
                  f"{t_probe:.1f}s -> full run estimated at {est:.0f}s")
            if est > args.ref_budget:
                k = max(1, int(len(ug) * args.ref_budget / est * 0.8))
                subset = perm[:k]
        if subset is None:
            ref, t_ref, m_ref = _run(reference_disambiguate, pts, gids)
            rows.append(("reference", "full", t_ref, m_ref, grouping_scores(ref, tids)))
            agree = grouping_scores(ours, ref)["ari"]
            scope = "full"
        else:
            idx = np.flatnonzero(np.isin(gids, subset))
            sp, sg, st = [pts[i] for i in idx], gids[idx], tids[idx]
            frac = sum(p.shape[0] for p in sp) / n_pts
            scope = f"subset: {len(subset)}/{len(ug)} groups, {100 * frac:.0f}% pts"
            o_sub, t_os, m_os = _run(disambiguate, sp, sg, workers=1)
            ref, t_ref, m_ref = _run(reference_disambiguate, sp, sg)
            rows.append(("ours (1 thread)", scope, t_os, m_os, grouping_scores(o_sub, st)))
            rows.append(("reference", scope, t_ref, m_ref, grouping_scores(ref, st)))
            agree = grouping_scores(o_sub, ref)["ari"]
            t_ref_full = t_ref * t_ours / t_os
            rows.append(("reference (extrapolated)", "full, est.", t_ref_full, None, None))

    head = (f"{'implementation':<30}{'input':<34}{'wall s':>9}{'cpu s':>9}{'peak MiB':>10}"
            f"{'instances':>10}{'ARI':>8}{'NMI':>8}")
    print()
    print(head)
    print("-" * len(head))
    for name, where, t, m, sc in rows:
        ts = f"{t:9.2f}" if t is not None else f"{'-':>9}"
        ts += f"{_CPU[t]:9.2f}" if t in _CPU else f"{'-':>9}"
        ms = f"{m:10.0f}" if m is not None else f"{'-':>10}"
        if sc is None:
            print(f"{name:<30}{where:<34}{ts}{ms}{'-':>10}{'-':>8}{'-':>8}")
        else:
            print(f"{name:<30}{where:<34}{ts}{ms}{sc['num_pred']:>10}{sc['ari']:8.4f}{sc['nmi']:8.4f}")
    if not args.skip_ref:
        t_r = [r for r in rows if r[0] == "reference"][0][2]
        t_o = [r for r in rows if r[0] == "ours (1 thread)" and r[1] == scope][0][2]
        print(f"\nspeed-up vs reference (same input: {scope}): {t_r / t_o:.1f}x single-threaded, "
              f"{t_r / t_o * t_ours / t_par:.1f}x with workers={args.workers} (scaled from full-input runs); "
              f"ARI(ours, reference) = {agree:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
