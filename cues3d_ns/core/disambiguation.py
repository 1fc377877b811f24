"""3D instance identity disambiguation (Cues3D, Sec. 3.3, Algorithm 1).

After phase 1 every 2D mask carries the instance ID ``u`` that the NeRF renders for it, and the
masks that share one ID form a group ``G_u``.  Look-alike objects in different places often share
an ID, so each group is split into real objects here, using the masks' back-projected 3D points.

Per group (groups never interact) the masks are merged along a pairwise tree in frame order:

* every mask ``P_l`` is voxelized and each of its points is labelled with its mask index ``l``;
* round ``r`` merges clouds ``(0, 1), (2, 3), ...``; an odd last cloud passes through unchanged;
  rounds repeat until one cloud is left;
* merging ``A = P_{2l-1}`` and ``B = P_{2l}``: every point of ``B`` looks up its nearest neighbour
  in ``A``; the pair is *matched* when the distance is strictly below ``match_distance``.  Matched
  pairs are counted per label pair ``(la, lb)`` into ``o_ab``; with
  ``less = min(|A == la|, |B == lb|)`` the labels are joined when
  ``o_ab > less / 2  or  o_ab > min_matches`` (the second rule rescues large objects such as beds,
  whose views overlap by many points but by less than half of the smaller view);
* joined ``B`` labels are relabelled to their ``A`` label, the index sets ``Z`` are united
  (union-find over mask indices) and the merged cloud ``A u B`` becomes the next round's input.

The result gives every 2D mask a globally unique instance ID, so that phase 3 can supervise the
instance field with consistent labels ("3D Masks ID Correction").

Design choices (documented where the paper is silent or ambiguous)
--------------------------------------------------------------------
* **Representative point.**  A voxel of size ``voxel_size`` is represented by the *mean* of the
  raw points of that label inside it, and carries their count as a weight.  Re-voxelizing a
  merged cloud per ``(voxel, label)`` combines duplicates with the weighted mean, so at every
  stage the cloud of a label is exactly "the voxel-mean down-sampling of the union of the raw
  points of all masks with that label" -- a definition that does not depend on the merge history.
  Means keep real geometry (SAM3D keeps one real point per voxel); voxel centres would put all
  points on a lattice, where distances take a few discrete values and a threshold that equals one
  of them (e.g. ``match_distance == voxel_size``) flips under floating-point rounding, and where
  exact nearest-neighbour ties between labels are common and broken arbitrarily by the k-d tree.
* **Label sizes** ``|A == la|`` are counted in voxels of the current clouds (both clouds are
  voxelized, as in the paper), measured once per comparison, *before* any relabelling.  The
  pseudo-code relabels inside the loop over pairs, which would make later sizes depend on the
  dictionary order; taking a snapshot makes the rule order-independent.
* **One ``lb`` qualifying for several ``la``.**  The paper relabels ``B``'s points ``lb -> la``;
  once relabelled, a second qualifying ``la`` finds no ``lb`` points left, so a literal reading
  joins ``lb`` to the *first* qualifying ``la``.  We make that choice deterministic and sensible:
  among the qualifying ``la`` the one with the largest overlap wins (tie: smaller label).  This is
  ``multi_match="best"`` (default).  ``multi_match="union"`` instead unites ``lb`` with *all*
  qualifying ``la`` (transitively): that repairs an object split into two ``A`` labels (two
  labels that sit in one cloud are never compared again, so only a bridging ``lb`` can join
  them), but it also lets one under-segmented mask that covers two touching look-alikes chain
  them into one instance.  Since wrongly merged instances cannot be undone later while a split
  object only costs a duplicate ID, the paper-faithful ``"best"`` is the default.  (On the
  synthetic ScanNet-scale benchmark, whose look-alikes stand >= 1 m apart so that the failure
  mode never occurs, ``"union"`` scores ARI 0.997 against 0.992: it repairs fragmented views of
  large objects.  Real scenes with touching look-alikes may reverse that; both are available.)
* **Direction.**  Only ``B -> A`` queries are made, as in Alg. 1.  (SAM3D also runs ``A -> B``.)
* **Thresholds.**  The paper's strict ``o_ab > less / 2`` is used; the reference notes describe
  SAM3D's ``overlap >= 0.5 * min(...)``.  We follow the paper (evaluated exactly in integers as
  ``2 * o_ab > less``).  SAM3D also drops labels with < 50 points at every level; we drop nothing,
  because every 2D mask needs an ID.
* **Empty masks** (no finite points) never enter the tree -- they carry no geometry and including
  them would only shift the pairing of the others -- and each gets its own new ID.  Non-finite
  points (NaN/inf depth) are ignored.
* **Units.**  ``voxel_size`` and ``match_distance`` are in the units of ``points`` (voxel keys
  are ``floor(p / voxel_size)``) and ``min_matches`` counts voxel representatives, so scaling the
  points and both distances by ``s`` gives the same result -- which is how the model converts the
  paper's metres into nerfstudio's rescaled frame.
* **Pre-down-sampled input.**  Masks already reduced with :func:`voxel_downsample` on the same
  grid give the same voxels (up to float32 rounding of means that sit on a voxel face), but each
  representative then weighs 1 instead of its point count, so merged representatives become
  unweighted means of the masks' voxel means -- a slight, harmless change of the geometry.

Implementation
--------------
Everything per point is vectorized.  Voxelization counts points into per-mask dense voxel grids
with ``np.bincount`` (falling back to one sort of packed int64 keys when a mask's box is mostly
empty), in chunks of consecutive masks so temporaries stay bounded.  A comparison builds one
k-d tree on ``A`` (skipped when the two clouds' boxes are further apart than the match
distance), counts overlaps with ``np.unique`` on packed ``(la, lb)`` keys, keeps label sizes in
one array per group, relabels with a union-find gather and re-voxelizes only the joined labels.
Groups are independent and run on a thread pool (``workers``): the k-d tree and numpy's large
array operations release the GIL, and results are collected per group, so the output does not
depend on the number of threads.  Memory stays near the input (which is never copied as a
whole) plus the voxelized clouds of the groups in flight.
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from cues3d_ns.core.semantics import instance_classes
from cues3d_ns.core.view_votes import ViewSurface, kept_apart, masks_by_view, view_evidence

__all__ = [
    "DisambiguationStats",
    "absorb_unsupported",
    "adopt_unsupported_stuff",
    "disambiguate",
    "disambiguate_group",
    "rejoin_same_class",
    "rejoin_within_groups",
    "voxel_downsample",
]

# Packed int64 keys must stay below this bound (one bit of headroom for sign and products).
_KEY_LIMIT = 1 << 62
# Raw points voxelized at once; bounds the temporaries (~100 bytes per point, per thread).
_CHUNK_POINTS = 1 << 21
_MULTI_MATCH_MODES = ("best", "union")
UNSUPPORTED_MODES = ("join", "drop")
"""What :func:`absorb_unsupported` does with an instance seen in too few views."""
# k-d tree queries with at least this many points also use ``workers`` threads.
_PARALLEL_QUERY_MIN = 4096


@dataclasses.dataclass(frozen=True)
class DisambiguationStats:
    """Counts that the training code logs before/after disambiguation."""

    num_masks: int  # all input masks
    num_empty_masks: int  # masks without a finite point (each got its own ID)
    num_groups: int  # distinct rendered IDs, i.e. instances *before* disambiguation
    num_instances: int  # distinct output IDs, i.e. instances *after* disambiguation
    num_split_groups: int  # groups that were split into more than one instance
    num_merges: int  # label joins, i.e. non-empty masks minus their instances
    num_comparisons: int  # pairwise cloud comparisons (tree nodes)
    max_rounds: int  # depth of the deepest merge tree
    num_leaf_voxels: int  # voxelized points of all masks (the size of the initial clouds)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


class _Cloud(NamedTuple):
    """A voxelized, labelled point cloud (one node of the merge tree).

    ``(lab, vox)`` pairs are unique.  Points come in a deterministic order that depends on the
    merge history (each leaf: x-major voxel order).
    """

    lab: np.ndarray  # (n,) int64 label = local index of the label's root mask
    vox: np.ndarray  # (n,) int64 voxel key, consistent inside the group
    xyz: np.ndarray  # (n, 3) float64 mean of the raw points of this label in this voxel
    w: np.ndarray  # (n,) float64 number of raw points behind the representative
    lo: np.ndarray  # (3,) float64 lower corner of a box containing every point
    hi: np.ndarray  # (3,) float64 upper corner
    labs: np.ndarray  # (k,) int64 the distinct labels, sorted


class _GroupCounters:
    def __init__(self) -> None:
        self.empty = 0
        self.merges = 0
        self.comparisons = 0
        self.rounds = 0
        self.leaf_voxels = 0

    def add(self, other: "_GroupCounters") -> None:
        self.empty += other.empty
        self.merges += other.merges
        self.comparisons += other.comparisons
        self.rounds = max(self.rounds, other.rounds)
        self.leaf_voxels += other.leaf_voxels


def _num_threads(workers: int) -> int:
    if workers == -1:
        try:
            return len(os.sched_getaffinity(0))  # the cores this process may actually use
        except AttributeError:  # pragma: no cover - not on Linux
            return os.cpu_count() or 1
    return int(workers)


# --------------------------------------------------------------------------------------------
# Voxelization helpers
# --------------------------------------------------------------------------------------------


def _as_points(p) -> np.ndarray:
    """Validate one mask's points as a (Q, 3) float array (float32 stays float32: no copy)."""
    a = np.asarray(p)
    if a.size == 0:
        return np.empty((0, 3), dtype=a.dtype if np.issubdtype(a.dtype, np.floating) else np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"each mask's points must have shape (Q, 3), got {a.shape}")
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    return a


def _prepare(p) -> np.ndarray:
    """Validated finite points of one mask.

    NaN and +-inf propagate into a sum (a fast contiguous pass), so the exact row filter only
    runs when something is off; an overflowing sum just triggers that filter too.
    """
    a = _as_points(p)
    if a.shape[0] and not np.isfinite(a.sum()):
        a = a[np.isfinite(a).all(axis=1)]
    return a


def _reduce(keys: np.ndarray, xyz: np.ndarray, w: np.ndarray):
    """Group rows by key: sorted unique keys, weighted mean of ``xyz`` (n, 3), summed weight."""
    order = np.argsort(keys, kind="stable")  # inputs are a few sorted runs: timsort merges them
    sk = keys[order]
    starts = np.flatnonzero(np.concatenate(([True], sk[1:] != sk[:-1])))
    ws = w[order]
    wsum = np.add.reduceat(ws, starts)
    sums = np.add.reduceat(xyz[order] * ws[:, None], starts, axis=0)
    return sk[starts], sums / wsum[:, None], wsum


def _local_cells(fk, sizes, mlo, mdim) -> np.ndarray:
    """Index of every point's voxel in its own mask's bounding grid (x-major), as float64.

    Exact: the grids are checked to hold fewer than 2^52 cells.  A python loop over masks keeps
    the per-mask constants scalar (cheaper than repeating them per point).
    """
    P = fk[0].shape[0]
    cell = np.empty(P, dtype=np.float64)
    tmp = np.empty(P, dtype=np.float64)
    s = 0
    for m, q in enumerate(sizes.tolist()):
        e = s + q
        c, t = cell[s:e], tmp[s:e]
        dz = mdim[m, 2]
        np.subtract(fk[0][s:e], mlo[m, 0], out=c)
        c *= mdim[m, 1] * dz
        np.subtract(fk[1][s:e], mlo[m, 1], out=t)
        t *= dz
        c += t
        c += fk[2][s:e]
        c -= mlo[m, 2]
        s = e
    return cell


def _leaf_voxels(masks: Sequence[np.ndarray], voxel_size: float) -> Tuple[List[_Cloud], int]:
    """Voxelize every (finite, non-empty) mask of one group.

    Returns one cloud per mask, labelled with the mask's position in ``masks``, and the size
    ``nvox`` of the group's voxel key space (``0 <= vox < nvox``).  Keys are shared by the whole
    group so that merged clouds can be re-voxelized per ``(label, voxel)``.  Voxel of a point:
    ``floor(p / voxel_size)``; representative: the mean of the voxel's points (float64); each
    mask's voxels come in x-major order.

    Consecutive masks are processed in chunks of about ``_CHUNK_POINTS`` points.  Each point gets
    the index of its voxel in its mask's bounding grid; the voxels are then reduced by counting
    (``np.bincount`` over the chunk's concatenated grids) or, when the grids are mostly empty
    (masks with far outliers), by one sort.
    """
    L = len(masks)
    sizes = np.array([m.shape[0] for m in masks], dtype=np.int64)
    chunks, start, acc = [], 0, 0
    for i, q in enumerate(sizes.tolist()):
        acc += q
        if acc >= _CHUNK_POINTS or i == L - 1:
            chunks.append((start, i + 1))
            start, acc = i + 1, 0

    blo = np.empty((L, 3))  # raw bounds of every mask: its cloud's box
    bhi = np.empty((L, 3))
    parts = []  # per chunk: mask, absolute voxel index (3 columns), mean, count
    for s, e in chunks:
        # (3, P) layout: every per-axis operation below then runs on contiguous memory.
        # float64 once here, rather than inside every divide and weighted bincount below.
        cols = np.concatenate([m.T for m in masks[s:e]], axis=1, dtype=np.float64)
        n = sizes[s:e]
        starts = np.concatenate(([0], np.cumsum(n)[:-1]))
        for k in range(3):
            blo[s:e, k] = np.minimum.reduceat(cols[k], starts)
            bhi[s:e, k] = np.maximum.reduceat(cols[k], starts)
        fk = []
        for k in range(3):
            f = np.divide(cols[k], voxel_size)
            fk.append(np.floor(f, out=f))
        # floor is monotone: the bounds' voxels are the extreme voxels of each mask.
        mlo = np.floor(blo[s:e] / voxel_size)
        mdim = np.floor(bhi[s:e] / voxel_size) - mlo + 1
        vol = np.prod(mdim, axis=1)
        P = cols.shape[1]
        owner = np.arange(e - s, dtype=np.int64)
        maxvol, total = float(vol.max()), float(vol.sum())
        if maxvol < 2.0**52 and total <= 4 * P + (1 << 20):
            mode = "count"  # the grids are small: count into them
        elif maxvol < 2.0**52 and (e - s) * int(maxvol) < _KEY_LIMIT:
            mode = "sort"  # mostly empty grids (masks with far outliers): sort (mask, cell) keys
        else:
            mode = "rows"  # grids beyond exact float64/int64 keys (voxel_size tiny vs scene)
        if mode != "rows":
            local = _local_cells(fk, n, mlo, mdim).astype(np.int64)
            del fk
            md = mdim.astype(np.int64)
            if mode == "count":
                # The chunk's grids side by side in one dense array.
                base = np.concatenate(([0], np.cumsum(md.prod(axis=1))[:-1]))
                cell = local + np.repeat(base, n)
                del local
                cnt = np.bincount(cell, minlength=int(total))
                occ = np.flatnonzero(cnt)
                w = cnt[occ].astype(np.float64)
                sums = [np.bincount(cell, weights=cols[k], minlength=int(total))[occ] for k in range(3)]
                del cell, cnt
                m = np.searchsorted(base, occ, side="right") - 1
            else:
                key = local + np.repeat(owner * int(maxvol), n)
                del local
                order = np.argsort(key)
                sk = key[order]
                del key
                first = np.flatnonzero(np.concatenate(([True], sk[1:] != sk[:-1])))
                w = np.diff(np.append(first, P)).astype(np.float64)
                sums = [np.add.reduceat(cols[k][order], first) for k in range(3)]
                m, occ = np.divmod(sk[first], int(maxvol))
                base = np.zeros(e - s, dtype=np.int64)
                del order, sk
            loc = occ - base[m]
            lx, r = np.divmod(loc, md[m, 1] * md[m, 2])
            ly, lz = np.divmod(r, md[m, 2])
            ijk = np.stack((lx, ly, lz), axis=1) + mlo.astype(np.int64)[m]
            del loc, lx, ly, lz, r
        else:
            # Unique (mask, i, j, k) rows: slow, but only for absurd voxel sizes.
            ijk = np.stack(fk, axis=1).astype(np.int64)
            del fk
            rows = np.column_stack((np.repeat(owner, n), ijk))
            uniq, inv = np.unique(rows, axis=0, return_inverse=True)
            inv = inv.reshape(-1)
            w = np.bincount(inv).astype(np.float64)
            sums = [np.bincount(inv, weights=cols[k]) for k in range(3)]
            m, ijk = uniq[:, 0], uniq[:, 1:]
            del rows, uniq, inv
        xyz = np.stack(sums, axis=1)
        xyz /= w[:, None]
        parts.append((m + s, ijk, xyz, w))
        del cols, sums

    lab, ijk, xyz, w = (np.concatenate([p[k] for p in parts]) for k in range(4))
    del parts
    ilo = np.floor(blo.min(axis=0) / voxel_size).astype(np.int64)
    dims = [int(d) for d in np.floor(bhi.max(axis=0) / voxel_size).astype(np.int64) - ilo + 1]
    nvox = dims[0] * dims[1] * dims[2]  # python ints: no overflow
    if L * nvox < _KEY_LIMIT:
        g = ijk - ilo
        vox = (g[:, 0] * dims[1] + g[:, 1]) * dims[2] + g[:, 2]
    else:
        # Huge extent in voxels: number the group's occupied voxels instead (lexicographic, so
        # the x-major order is kept); there are at most as many as points, so keys fit.
        uniq, vox = np.unique(ijk, axis=0, return_inverse=True)
        vox = vox.reshape(-1).astype(np.int64)
        nvox = int(uniq.shape[0])
        if L * nvox >= _KEY_LIMIT:  # pragma: no cover - needs ~2^31 masks x voxels
            raise ValueError("group too large for int64 (label, voxel) keys")
    del ijk

    # Rows are sorted by mask, so each mask's voxels form one contiguous run.
    run = np.searchsorted(lab, np.arange(L + 1, dtype=np.int64))
    leaves = []
    for i in range(L):
        a, b = run[i], run[i + 1]
        # Voxel means lie inside the raw points' box: a free, conservative bounding box.
        leaves.append(_Cloud(lab[a:b], vox[a:b], xyz[a:b], w[a:b], blo[i], bhi[i], lab[a : a + 1]))
    return leaves, nvox


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Down-sample a point cloud to one representative per occupied voxel.

    The representative is the mean of the points inside the voxel -- the same representative
    :func:`disambiguate` uses.  Non-finite points are dropped.

    Args:
        points: (N, 3) point cloud.
        voxel_size: voxel edge, in the units of ``points``; voxels are ``floor(p / voxel_size)``.

    Returns:
        An ``(M, 3)`` array of the input's float dtype, ordered by voxel index (x-major, then y, then z), so the output
        is deterministic.

    Raises:
        ValueError: ``voxel_size`` is not > 0.
    """
    if not voxel_size > 0:
        raise ValueError("voxel_size must be > 0")
    a = _prepare(points)
    if a.shape[0] == 0:
        return np.empty((0, 3), dtype=a.dtype)
    leaves, _ = _leaf_voxels([a], voxel_size)
    return leaves[0].xyz.astype(a.dtype, copy=False)


# --------------------------------------------------------------------------------------------
# One comparison (Alg. 1 inner loop)
# --------------------------------------------------------------------------------------------


def _count_rule(seen: np.ndarray, separating_views: int) -> Callable[[List[int], List[int]], bool]:
    """The views count as a ``refuse`` rule: two sets of labels are kept apart when their masks share
    ``separating_views`` views (``seen`` is only read: ``_merge`` unites the rows of the joined labels)."""

    def refuse(labs_a: List[int], labs_b: List[int]) -> bool:
        return int(np.count_nonzero(seen[labs_a].any(axis=0) & seen[labs_b].any(axis=0))) >= separating_views

    return refuse


def _edges_by_rule(pla, plb, o, refuse):
    """``multi_match="best"`` edges under a ``refuse`` rule (lists of labels -> keep apart?).

    Candidates go in order of overlap (largest first; ties: smaller la, then smaller lb); each lb joins the first
    la that it is not kept apart from -- la grown by the lbs already joined to it in this comparison.  Without
    refusals this is the plain "best" rule (each lb: its largest-overlap la)."""
    order = np.lexsort((plb, pla, -o))
    taken = set()
    edges_la, edges_lb = [], []
    grown = {}
    for la, lb in zip(pla[order].tolist(), plb[order].tolist()):
        if lb in taken:
            continue
        labs = grown.get(la, [la])
        if refuse(labs, [lb]):
            continue
        grown[la] = labs + [lb]
        taken.add(lb)
        edges_la.append(la)
        edges_lb.append(lb)
    if not edges_la:
        return None, None
    return np.asarray(edges_la, dtype=np.int64), np.asarray(edges_lb, dtype=np.int64)


def _merge(
    A: _Cloud,
    B: _Cloud,
    *,
    parent: np.ndarray,
    lab_size: np.ndarray,
    flag: np.ndarray,
    nvox: int,
    match_distance: float,
    min_matches: float,
    multi_match: str,
    workers: int,
    need_cloud: bool,
    counters: _GroupCounters,
    seen: Optional[np.ndarray] = None,
    separating_views: int = 0,
    refuse: Optional[Callable[[List[int], List[int]], bool]] = None,
) -> Optional[_Cloud]:
    """Compare ``A`` and ``B`` (Alg. 1), update the union-find, return the merged cloud.

    ``seen`` (labels x views, bool; rows of roots are the unions of their masks' views) with ``separating_views``
    > 0 refuses a join of two labels that both have masks in that many views (see :func:`disambiguate`).
    ``refuse`` (instead of the count): called with two lists of labels, True keeps them apart (the views' vote)."""
    counters.comparisons += 1
    if refuse is None and seen is not None:
        refuse = _count_rule(seen, separating_views)
    L = parent.shape[0]
    lo = np.minimum(A.lo, B.lo)
    hi = np.maximum(A.hi, B.hi)
    edges_la = edges_lb = None
    # Boxes further apart than the match distance cannot match: skip the k-d tree entirely
    # (common at the bottom of the tree, where consecutive masks often show different objects).
    apart = bool((B.lo >= A.hi + match_distance).any() or (A.lo >= B.hi + match_distance).any())
    if not apart and match_distance > 0:
        tree = cKDTree(A.xyz, balanced_tree=False, compact_nodes=False)
        # Threads only pay off for big queries (starting them costs ~0.1 ms).
        nq = B.lab.shape[0]
        dist, j = tree.query(
            B.xyz,
            k=1,
            distance_upper_bound=match_distance,
            workers=workers if nq >= _PARALLEL_QUERY_MIN else 1,
        )
        del tree
        hit = dist < match_distance  # strict, as in the paper (misses come back as inf)
        if A.labs.shape[0] == 1 and B.labs.shape[0] == 1:
            # Fast path (most comparisons near the leaves): one label on each side.
            o = int(np.count_nonzero(hit))
            la, lb = A.labs, B.labs
            if o and (2 * o > min(lab_size[la[0]], lab_size[lb[0]]) or o > min_matches):
                if refuse is None or not refuse([int(la[0])], [int(lb[0])]):
                    edges_la, edges_lb = la, lb
        elif hit.any():
            la = A.lab[j[hit]]
            lb = B.lab[hit]
            pair, o = np.unique(la * L + lb, return_counts=True)
            pla, plb = np.divmod(pair, L)
            # Label sizes in voxels of the current clouds, snapshotted before relabelling.
            less = np.minimum(lab_size[pla], lab_size[plb])
            ok = (2 * o > less) | (o > min_matches)
            if ok.any() and refuse is not None:
                edges_la, edges_lb = _edges_by_rule(pla[ok], plb[ok], o[ok], refuse)
            elif ok.any():
                pla, plb, o = pla[ok], plb[ok], o[ok]
                if multi_match == "best":
                    # Per lb keep the la with the largest overlap; tie -> smaller la.
                    order = np.lexsort((pla, -o, plb))
                    pla, plb = pla[order], plb[order]
                    first = np.concatenate(([True], plb[1:] != plb[:-1]))
                    edges_la, edges_lb = pla[first], plb[first]
                else:
                    edges_la, edges_lb = pla, plb

    if edges_la is None:
        if not need_cloud:
            return None
        # Nothing joined: labels stay distinct, (label, voxel) pairs stay unique.
        return _Cloud(
            np.concatenate((A.lab, B.lab)),
            np.concatenate((A.vox, B.vox)),
            np.concatenate((A.xyz, B.xyz)),
            np.concatenate((A.w, B.w)),
            lo,
            hi,
            np.concatenate((A.labs, B.labs)),
        )

    # Union-find update.  Labels in a cloud are always roots, and every A label is smaller than
    # every B label (A holds earlier masks), so the root of a joined set is its smallest label:
    # for "best" that is the la itself (each lb has one edge, so components are stars on la).
    if multi_match == "best":
        if seen is not None:  # a joined label's views are its masks' views
            np.logical_or.at(seen, edges_la, seen[edges_lb])
        parent[edges_lb] = edges_la
        nodes = np.concatenate((edges_la, edges_lb))
        counters.merges += int(edges_lb.shape[0])
    else:
        nodes, inv = np.unique(np.concatenate((edges_la, edges_lb)), return_inverse=True)
        k, ne = nodes.shape[0], edges_la.shape[0]
        inv = inv.reshape(-1)
        graph = coo_matrix((np.ones(ne, dtype=np.int8), (inv[:ne], inv[ne:])), shape=(k, k))
        ncomp, comp = connected_components(graph, directed=False)
        comp_root = np.full(ncomp, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(comp_root, comp, nodes)
        parent[nodes] = comp_root[comp]
        counters.merges += int(k - ncomp)
    if not need_cloud:
        return None

    labs = np.concatenate((A.labs, B.labs))
    labs = labs[parent[labs] == labs]  # the surviving roots, still sorted
    if A.labs.shape[0] == 1 and B.labs.shape[0] == 1:
        # Everything joined into one label: re-voxelize the whole merged cloud by voxel.
        uk, mean, wsum = _reduce(
            np.concatenate((A.vox, B.vox)),
            np.concatenate((A.xyz, B.xyz)),
            np.concatenate((A.w, B.w)),
        )
        lab_size[labs[0]] = uk.shape[0]
        return _Cloud(np.full(uk.shape[0], labs[0], dtype=np.int64), uk, mean, wsum, lo, hi, labs)

    # Only the points of joined labels can collide in (label, voxel); re-voxelize just those.
    flag[nodes] = True
    selA = flag[A.lab]
    selB = flag[B.lab]
    flag[nodes] = False
    lab_j = parent[np.concatenate((A.lab[selA], B.lab[selB]))]
    vox_j = np.concatenate((A.vox[selA], B.vox[selB]))
    uk, mean, wsum = _reduce(
        lab_j * nvox + vox_j,
        np.concatenate((A.xyz[selA], B.xyz[selB])),
        np.concatenate((A.w[selA], B.w[selB])),
    )
    lab_r, vox_r = np.divmod(uk, nvox)
    ur, cr = np.unique(lab_r, return_counts=True)
    lab_size[ur] = cr  # sizes of the surviving labels after re-voxelization
    keepA, keepB = ~selA, ~selB
    return _Cloud(
        np.concatenate((A.lab[keepA], B.lab[keepB], lab_r)),
        np.concatenate((A.vox[keepA], B.vox[keepB], vox_r)),
        np.concatenate((A.xyz[keepA], B.xyz[keepB], mean)),
        np.concatenate((A.w[keepA], B.w[keepB], wsum)),
        lo,
        hi,
        labs,
    )


def _group_roots(
    masks: List[np.ndarray],
    voxel_size: float,
    match_distance: float,
    min_matches: float,
    multi_match: str,
    workers: int,
    counters: _GroupCounters,
    frames: Optional[np.ndarray] = None,
    separating_views: int = 0,
    vote: Optional[Callable[[np.ndarray, np.ndarray], bool]] = None,
) -> np.ndarray:
    """Root mask (local index) of every mask of one group; empty masks are their own root.

    ``masks``: ``_prepare`` output per mask, in frame order; ``frames``: each mask's view (only with
    ``separating_views`` > 0); ``vote``: called with two arrays of local mask indices, True keeps them apart
    (replaces the count).
    """
    L = len(masks)
    parent = np.arange(L, dtype=np.int64)
    nonempty = [i for i, m in enumerate(masks) if m.shape[0] > 0]
    if not nonempty:
        return parent
    # Leaves are labelled with their position among the non-empty masks (frame order preserved).
    leaves, nvox = _leaf_voxels([masks[i] for i in nonempty], voxel_size)
    n = len(leaves)
    counters.leaf_voxels += sum(c.lab.shape[0] for c in leaves)
    if n == 1:
        return parent
    sub_parent = np.arange(n, dtype=np.int64)
    lab_size = np.array([c.lab.shape[0] for c in leaves], dtype=np.int64)
    flag = np.zeros(n, dtype=bool)
    seen = None
    if separating_views > 0:
        _, view = np.unique(np.asarray(frames)[nonempty], return_inverse=True)
        seen = np.zeros((n, int(view.max()) + 1), dtype=bool)
        seen[np.arange(n), view.reshape(-1)] = True

    refuse = None
    if vote is not None:
        where = np.asarray(nonempty, dtype=np.int64)

        def refuse(labs_a: List[int], labs_b: List[int]) -> bool:  # labels are roots of sub_parent
            root = sub_parent.copy()
            while True:
                up = sub_parent[root]
                if np.array_equal(up, root):
                    break
                root = up
            return vote(where[np.isin(root, labs_a)], where[np.isin(root, labs_b)])

    clouds: List[_Cloud] = leaves
    rounds = 0
    while len(clouds) > 1:
        last_round = len(clouds) == 2
        nxt: List[_Cloud] = []
        for i in range(0, len(clouds) - 1, 2):
            nxt.append(
                _merge(
                    clouds[i],
                    clouds[i + 1],
                    parent=sub_parent,
                    lab_size=lab_size,
                    flag=flag,
                    nvox=nvox,
                    match_distance=match_distance,
                    min_matches=min_matches,
                    multi_match=multi_match,
                    workers=workers,
                    need_cloud=not last_round,  # the root's cloud is never used
                    counters=counters,
                    seen=seen,
                    separating_views=separating_views,
                    refuse=refuse,
                )
            )
        if len(clouds) % 2:
            nxt.append(clouds[-1])
        clouds = nxt
        rounds += 1
    counters.rounds = max(counters.rounds, rounds)

    # Resolve the union-find forest by pointer jumping (depth <= number of rounds).
    while True:
        nxt_parent = sub_parent[sub_parent]
        if np.array_equal(nxt_parent, sub_parent):
            break
        sub_parent = nxt_parent
    idx = np.asarray(nonempty, dtype=np.int64)
    parent[idx] = idx[sub_parent]
    return parent


def _check_params(voxel_size, match_distance, min_matches, multi_match, workers) -> None:
    if not (workers == -1 or (isinstance(workers, (int, np.integer)) and workers >= 1)):
        raise ValueError("workers must be -1 (all cores) or >= 1")
    if not voxel_size > 0:
        raise ValueError("voxel_size must be > 0")
    if not match_distance >= 0:
        raise ValueError("match_distance must be >= 0")
    if not min_matches >= 0:
        raise ValueError("min_matches must be >= 0")
    if multi_match not in _MULTI_MATCH_MODES:
        raise ValueError(f"multi_match must be one of {_MULTI_MATCH_MODES}, got {multi_match!r}")


def _check_frames(frames, n: int, separating_views: int) -> Optional[np.ndarray]:
    """Per-mask views as an int64 array (None when the view rule is off)."""
    if not separating_views >= 0:
        raise ValueError("separating_views must be >= 0")
    if separating_views == 0:
        return None
    if frames is None:
        raise ValueError("separating_views needs each mask's frame")
    fr = np.asarray(frames, dtype=np.int64).reshape(-1)
    if fr.shape[0] != n:
        raise ValueError(f"got {n} masks but {fr.shape[0]} frames")
    return fr


def _check_vote(fr: Optional[np.ndarray], surfaces, mask_ids, n: int) -> Optional[np.ndarray]:
    """Per-mask IDs as an int64 array when the views' vote is on (separating views and surfaces given), else None."""
    if fr is None or surfaces is None:
        return None
    mid = np.asarray(mask_ids, dtype=np.int64).reshape(-1) if mask_ids is not None else None
    if mid is None or mid.shape[0] != n:
        raise ValueError("the views' vote needs each mask's ID in its view (mask_ids, one per mask)")
    return mid


def _mask_index(frames: np.ndarray, mask_ids: np.ndarray) -> Dict[Tuple[int, int], int]:
    """``{(frame, mask ID): position}`` of masks given by their frames and IDs (the vote looks masks up by view)."""
    return {(int(f), int(m)): i for i, (f, m) in enumerate(zip(frames.tolist(), mask_ids.tolist()))}


def _evidence(prepared, frames: np.ndarray, mask_ids: np.ndarray, surfaces, tolerance: float, mine, theirs,
              index: Dict[Tuple[int, int], int]):
    """:func:`~cues3d_ns.core.view_votes.view_evidence` of two sets of masks (indices into ``prepared``);
    ``index``: :func:`_mask_index` of ``frames`` / ``mask_ids``, the masks that may be looked up."""
    mine, theirs = np.asarray(mine, dtype=np.int64), np.asarray(theirs, dtype=np.int64)
    cloud = [np.concatenate([prepared[i] for i in m] or [np.zeros((0, 3))]) for m in (mine, theirs)]

    def mask_points(view: int, mask: int):
        i = index.get((view, mask))
        return None if i is None else prepared[i]

    return view_evidence(cloud[0], masks_by_view(frames[mine], mask_ids[mine]), cloud[1],
                         masks_by_view(frames[theirs], mask_ids[theirs]), surfaces, tolerance,
                         mask_points=mask_points)


def _first_appearance_ids(roots: np.ndarray) -> np.ndarray:
    """Relabel arbitrary ints to 1..K in order of first appearance."""
    if roots.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    _, first, inv = np.unique(roots, return_index=True, return_inverse=True)
    rank = np.empty(first.shape[0], dtype=np.int64)
    rank[np.argsort(first)] = np.arange(first.shape[0], dtype=np.int64)
    return rank[inv.reshape(-1)] + 1


def disambiguate_group(
    points: Sequence[np.ndarray],
    voxel_size: float = 0.05,
    match_distance: float = 0.075,
    min_matches: float = 50,
    *,
    multi_match: str = "best",
    workers: int = -1,
) -> np.ndarray:
    """Disambiguate the masks of ONE group ``G_u`` (all masks given belong to it).

    Args:
        points: one ``(Q_l, 3)`` array per mask, in frame order.
        voxel_size, match_distance, min_matches, multi_match, workers: see :func:`disambiguate`.

    Returns:
        ``(L,)`` int64 object index per mask, ``0..K-1`` in order of first appearance.
    """
    _check_params(voxel_size, match_distance, min_matches, multi_match, workers)
    prepared = [_prepare(p) for p in points]
    counters = _GroupCounters()
    roots = _group_roots(
        prepared,
        voxel_size,
        match_distance,
        min_matches,
        multi_match,
        _num_threads(workers),
        counters,
    )
    return _first_appearance_ids(roots) - 1


def disambiguate(
    points: Sequence[np.ndarray],
    group_ids: Union[Sequence[int], np.ndarray],
    voxel_size: float = 0.05,
    match_distance: float = 0.075,
    min_matches: float = 50,
    *,
    multi_match: str = "best",
    workers: int = -1,
    return_stats: bool = False,
    frames: Optional[Union[Sequence[int], np.ndarray]] = None,
    separating_views: int = 0,
    mask_ids: Optional[Union[Sequence[int], np.ndarray]] = None,
    surfaces: Optional[Mapping[int, ViewSurface]] = None,
):
    """Give every 2D mask a globally unique instance ID (Cues3D Alg. 1, per rendered-ID group).

    Args:
        points: ``L`` arrays of shape ``(Q_l, 3)`` (float32 or float64), the back-projected 3D
            points of each 2D mask, in frame order (the order defines the merge tree).  Empty
            arrays are allowed; non-finite points are ignored.
        group_ids: ``(L,)`` ints, the rendered instance ID ``u`` of each mask.  Masks with the same
            value are disambiguated together; different values never share an output ID.
        voxel_size: voxel edge used to down-sample every cloud (paper: 0.05 in nerfstudio's scene units).
        match_distance: ``tau_d``; a point pair matches when its distance is strictly below it
            (paper: 0.075 in scene units).  Same unit as ``points``.
        min_matches: ``tau_n``; labels also join when strictly more points than this match
            (paper: 50).  Counted in voxel representatives.
        multi_match: ``"best"`` (paper; default) joins a B label to its single best qualifying A
            label; ``"union"`` joins it to all of them (see the module docstring).
        workers: threads (``-1``: all cores available to the process; ``1``: run serially).
            Groups run in parallel and large k-d tree queries are split; the result does not
            depend on it.
        return_stats: also return a :class:`DisambiguationStats`.
        frames: ``(L,)`` the view of each mask; needed with ``separating_views``.
        separating_views: beyond the paper; 0 (default) = off.  Two labels that both have their own mask in this
            many views are never joined: in those views the segmenter drew them as two objects, which 3D overlap
            alone cannot tell from one object -- a cup standing on a table has every point within ``tau_d`` of the
            table's, so the half-overlap rule joins it whenever the instance field gave both one slot.  Needs
            ``multi_match="best"``; each B label then joins its best-overlapping A label among those it is not
            separated from.
        mask_ids, surfaces: with ``separating_views`` > 0, each mask's ID in its view and per view its
            :class:`~cues3d_ns.core.view_votes.ViewSurface`: the views then vote
            (:func:`~cues3d_ns.core.view_votes.view_evidence`, tolerance ``match_distance``; two labels stay apart
            when at least ``separating_views`` views separate them and more separate than join).  A view where
            only one label has a mask also separates them when the other's points, seen from it, lie on another
            mask -- the cup of view 3 and the table of view 7 meet alone at a leaf, and view 7 drew the cup apart.

    Returns:
        ``(L,)`` int64 IDs ``>= 1``; masks judged to be one object share exactly one value.  IDs are
        ``1..K`` numbered in order of first appearance in the input, so the output is
        deterministic.  With ``return_stats=True``: ``(ids, stats)``.
    """
    _check_params(voxel_size, match_distance, min_matches, multi_match, workers)
    gid = np.asarray(group_ids).reshape(-1)
    L = len(points)
    if gid.shape[0] != L:
        raise ValueError(f"got {L} point arrays but {gid.shape[0]} group ids")
    fr = _check_frames(frames, L, separating_views)
    if separating_views > 0 and multi_match != "best":
        raise ValueError("separating_views needs multi_match='best'")
    mid = _check_vote(fr, surfaces, mask_ids, L)

    roots = np.arange(L, dtype=np.int64)
    members_per_group: List[np.ndarray] = []
    if L:
        _, inv = np.unique(gid, return_inverse=True)
        inv = inv.reshape(-1)
        order = np.argsort(inv, kind="stable")  # stable: keeps frame order inside a group
        members_per_group = np.split(order, np.flatnonzero(np.diff(inv[order])) + 1)

    n_threads = _num_threads(workers)
    pooled = n_threads > 1 and len(members_per_group) > 1
    # With a pool the cores are busy with groups already: k-d queries then stay single-threaded.
    query_workers = 1 if pooled else n_threads

    def run_group(members: np.ndarray):
        counters = _GroupCounters()
        prepared = [_prepare(points[i]) for i in members]
        counters.empty = sum(1 for m in prepared if m.shape[0] == 0)
        vote = None
        if mid is not None:
            index = _mask_index(fr[members], mid[members])

            def vote(mine: np.ndarray, theirs: np.ndarray) -> bool:
                return kept_apart(_evidence(prepared, fr[members], mid[members], surfaces, match_distance, mine,
                                            theirs, index), separating_views)
        local = _group_roots(
            prepared, voxel_size, match_distance, min_matches, multi_match, query_workers, counters,
            frames=None if fr is None else fr[members], separating_views=separating_views, vote=vote,
        )
        return local, counters

    if pooled:
        # Groups are independent: run them on a thread pool (the k-d tree and numpy's large
        # array operations release the GIL).  Results are collected per group, so the output
        # does not depend on scheduling.  Big groups (by points) first, for load balance.
        load = [sum(len(points[i]) for i in m) for m in members_per_group]
        work = sorted(range(len(members_per_group)), key=lambda g: -load[g])
        with ThreadPoolExecutor(max_workers=n_threads) as pool:
            futures = {g: pool.submit(run_group, members_per_group[g]) for g in work}
            results = [futures[g].result() for g in range(len(members_per_group))]
    else:
        results = [run_group(m) for m in members_per_group]

    total = _GroupCounters()
    num_split = 0
    for members, (local, c) in zip(members_per_group, results):
        roots[members] = members[local]
        num_split += int(np.unique(local).shape[0] > 1)
        total.add(c)
    ids = _first_appearance_ids(roots)
    if not return_stats:
        return ids
    stats = DisambiguationStats(
        num_masks=L,
        num_empty_masks=total.empty,
        num_groups=len(members_per_group),
        num_instances=int(ids.max()) if L else 0,
        num_split_groups=num_split,
        num_merges=total.merges,
        num_comparisons=total.comparisons,
        max_rounds=total.rounds,
        num_leaf_voxels=total.leaf_voxels,
    )
    return ids, stats


# --------------------------------------------------------------------------------------------
# Passes after the tree (beyond the paper; each an option, measured in the README)
# --------------------------------------------------------------------------------------------


def rejoin_within_groups(
    points: Sequence[np.ndarray],
    group_ids: Union[Sequence[int], np.ndarray],
    ids: Union[Sequence[int], np.ndarray],
    voxel_size: float = 0.05,
    match_distance: float = 0.075,
    min_matches: float = float("inf"),
    *,
    max_sweeps: int = 100,
    frames: Optional[Union[Sequence[int], np.ndarray]] = None,
    separating_views: int = 0,
    mask_ids: Optional[Union[Sequence[int], np.ndarray]] = None,
    surfaces: Optional[Mapping[int, ViewSurface]] = None,
) -> np.ndarray:
    """Compare the instances of each rendered group again, all pairs, until nothing joins.

    The pairwise tree compares two labels once, when their subtrees meet; two labels that sit in one cloud are never
    compared again.  So when views 1 and 2 of a wall see disjoint halves (no overlap: two labels) and view 3 sees
    both halves, view 3 joins only one of them and the wall stays two instances for good.  Here each instance is
    the voxel-mean cloud of all its masks' points, and the tree's rule is applied to every pair of instances *of
    one group* (groups still never interact: the instance field said they differ, and touching surfaces of
    different groups -- a cup on a table, a wall on the floor -- would pass the half-overlap rule): the smaller
    instance's points look up their nearest neighbour in the larger one, and with ``o`` matches below
    ``match_distance`` they join when ``2 o > |smaller|`` or ``o > min_matches`` (sizes in voxels; by default only
    the first rule: ``min_matches`` is infinite).  Why not the tree's ``tau_n`` here: the tree compares single masks,
    where ``tau_n`` (50) rescues two views of a large object that overlap by less than half; an instance is the union
    of many masks, and the contact strip between two large touching instances of one group grows with their size --
    on the tabletop room's second capture a bed and 24 of the floor's masks became one instance by it (the
    half-overlap rule is scale-free).  Per sweep each instance joins at most its best qualifying partner (largest
    ``o``; ties: smaller ID), as ``multi_match="best"`` does in the tree, so one under-segmented mask covering two
    look-alikes cannot chain them in one step; sweeps repeat on the joined clouds until none joins.  Decisions of a
    sweep use the clouds at its start, so the result does not depend on the order of the pairs.

    Args:
        points: per mask ``(Q, 3)`` points (as given to :func:`disambiguate`).
        group_ids: per mask rendered ID.
        ids: per mask instance ID from :func:`disambiguate`.
        voxel_size, match_distance: as in :func:`disambiguate` (same units).
        min_matches: instances also join when more than this many points match (``inf``: never by count alone).
        max_sweeps: safety bound (each sweep that changes anything removes at least one instance).
        frames, separating_views: as in :func:`disambiguate`: two instances that both have masks in
            ``separating_views`` views are never joined (the partner is then the best one it is not separated from,
            and a sweep's unions keep the rule for the joined sets too); 0 = off.
        mask_ids, surfaces: with ``separating_views`` > 0, each mask's ID in its view and per view its
            :class:`~cues3d_ns.core.view_votes.ViewSurface`: then the views vote
            (:func:`~cues3d_ns.core.view_votes.view_evidence`, tolerance ``match_distance``), and two instances
            are kept apart only when at least ``separating_views`` views separate them *and* more views separate
            than join them (a table the segmenter split in a few views joins back, the views that drew it whole
            join it; a cup on it is joined by no view).  None: the count alone.

    Returns:
        ``(L,)`` int64 IDs ``1..K`` in order of first appearance; instances of different groups never share one.
    """
    _check_params(voxel_size, match_distance, min_matches, "best", 1)
    fr = _check_frames(frames, len(points), separating_views)
    mid = _check_vote(fr, surfaces, mask_ids, len(points))
    vote = mid is not None
    counting = fr is not None and not vote
    index = _mask_index(fr, mid) if vote else None
    ids = np.asarray(ids, dtype=np.int64).reshape(-1).copy()
    gid = np.asarray(group_ids).reshape(-1)
    if ids.shape[0] != len(points) or gid.shape[0] != len(points):
        raise ValueError(f"got {len(points)} point arrays, {gid.shape[0]} group ids and {ids.shape[0]} ids")
    prepared = [_prepare(p) for p in points]
    for g in np.unique(gid):
        members = np.flatnonzero(gid == g)
        for _ in range(max_sweeps):
            labs = np.unique(ids[members])
            if labs.shape[0] < 2:
                break
            clouds = {}
            for lab in labs.tolist():
                pts = [prepared[i] for i in members[ids[members] == lab] if prepared[i].shape[0]]
                if pts:
                    clouds[lab] = voxel_downsample(np.concatenate(pts).astype(np.float64), voxel_size)
            if len(clouds) < 2:
                break
            order = sorted(clouds, key=lambda lab: (-clouds[lab].shape[0], lab))  # larger first
            lo = {lab: clouds[lab].min(axis=0) for lab in order}
            hi = {lab: clouds[lab].max(axis=0) for lab in order}
            trees = {}
            best = {}  # smaller label -> (overlap, larger label)
            # Per instance: the views of its masks (the count reads them) or its masks themselves (the vote).
            views = {lab: set(fr[members[ids[members] == lab]].tolist()) for lab in clouds} if counting else {}
            held = {lab: members[ids[members] == lab] for lab in clouds} if vote else {}

            def apart(mine, theirs) -> bool:  # mask indices of two instances (or unions of them)
                return kept_apart(_evidence(prepared, fr, mid, surfaces, match_distance, mine, theirs, index),
                                  separating_views)

            for a_pos, big in enumerate(order):
                for small in order[a_pos + 1:]:
                    if ((lo[small] >= hi[big] + match_distance).any() or (lo[big] >= hi[small] + match_distance).any()):
                        continue
                    if counting and len(views[big] & views[small]) >= separating_views:
                        continue  # (with the vote: only once the pair passes the 3D test, below; it costs more)
                    if big not in trees:
                        trees[big] = cKDTree(clouds[big])
                    dist, _ = trees[big].query(clouds[small], k=1, distance_upper_bound=match_distance)
                    o = int(np.count_nonzero(dist < match_distance))
                    if o and (2 * o > clouds[small].shape[0] or o > min_matches):
                        if vote and apart(held[big], held[small]):
                            continue
                        prev = best.get(small)
                        if prev is None or o > prev[0] or (o == prev[0] and big < prev[1]):
                            best[small] = (o, big)
            if not best:
                break
            # Union of the chosen edges (each smaller instance -> its best larger one).
            parent = {lab: lab for lab in clouds}

            def find(x):
                while parent[x] != x:
                    parent[x] = parent[parent[x]]
                    x = parent[x]
                return x

            for small, (_, big) in sorted(best.items()):
                ra, rb = find(big), find(small)
                if ra != rb:
                    if fr is not None:  # two partners of one instance may be separated from each other
                        if vote:
                            if (ra, rb) != (big, small) and apart(held[ra], held[rb]):
                                continue
                            held[min(ra, rb)] = np.concatenate([held[ra], held[rb]])
                        else:
                            if len(views[ra] & views[rb]) >= separating_views:
                                continue
                            views[min(ra, rb)] = views[ra] | views[rb]
                    parent[max(ra, rb)] = min(ra, rb)
            lut = {lab: find(lab) for lab in clouds}
            ids[members] = [lut.get(v, v) for v in ids[members].tolist()]
    return _first_appearance_ids(ids)


def rejoin_same_class(
    points: Sequence[np.ndarray],
    ids: Union[Sequence[int], np.ndarray],
    mask_classes: Union[Sequence[int], np.ndarray],
    voxel_size: float = 0.05,
    match_distance: float = 0.075,
    min_matches: float = float("inf"),
    classes: Optional[Sequence[int]] = None,
) -> np.ndarray:
    """Instances of one semantic class join across rendered groups by :func:`rejoin_within_groups`' rule.

    Every pass above keeps the rendered groups apart, so an object the instance field gave two slots -- on the
    tabletop room the floor, seen in 110 masks under one rendered ID and 50 under another -- stays two instances.
    Comparing 3D overlap across groups alone cannot repair it: things standing on the floor or on a chair lie as
    much within ``match_distance`` of it as its other half does.  Here the 2D semantic maps, which the method reads
    anyway (Sec. 3.5), separate those cases: each instance takes the class most of its masks vote for (each mask's
    class from :func:`cues3d_ns.core.semantics.mask_classes`; class 0 does not vote; ties → smaller class), and
    only instances of the same class are compared, all pairs, with the rejoin pass's half-overlap rule (the
    smaller instance's voxels within ``match_distance`` of the larger's; best partner per sweep; sweeps until none
    joins).  Instances without a class, and masks without an ID (0: dropped by :func:`absorb_unsupported`), join
    nothing.  ``classes`` limits the pass to some classes (the pipeline passes the stuff classes): on the tabletop
    room, with every class, look-alike things whose instances carry a few stray points (two chairs, two pairs of
    toys) joined as well.

    Args:
        points: per mask ``(Q, 3)`` points (as given to :func:`disambiguate`).
        ids: per mask instance ID (0 = no instance), e.g. from :func:`absorb_unsupported`.
        mask_classes: per mask semantic class (0 = none).
        voxel_size, match_distance, min_matches: as in :func:`rejoin_within_groups` (same units).
        classes: the classes whose instances are compared (None: every class but 0).

    Returns:
        ``(L,)`` int64 IDs ``1..K`` in order of first appearance (0 stays 0).
    """
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    cls = np.asarray(mask_classes, dtype=np.int64).reshape(-1)
    if ids.shape[0] != len(points) or cls.shape[0] != len(points):
        raise ValueError(f"got {len(points)} point arrays, {ids.shape[0]} ids and {cls.shape[0]} mask classes")
    out = np.zeros_like(ids)
    kept = np.flatnonzero(ids != 0)
    if kept.shape[0] == 0:
        return out
    labs, inverse = np.unique(ids[kept], return_inverse=True)
    inst_class = instance_classes(_class_votes(inverse, cls[kept], labs.shape[0]))
    if classes is not None:
        inst_class = np.where(np.isin(inst_class, np.asarray(list(classes), dtype=np.int64)), inst_class, 0)
    # The partition the rejoin pass works in: the instance's class, or the instance alone when it has none.
    partition = np.where(inst_class > 0, inst_class, -1 - np.arange(labs.shape[0]))[inverse]
    # Already 1..K in order of first appearance among the kept masks, which is their order among all masks.
    out[kept] = rejoin_within_groups([points[i] for i in kept.tolist()], partition, ids[kept], voxel_size=voxel_size,
                                     match_distance=match_distance, min_matches=min_matches)
    return out


def _renumber_keeping_zero(ids: np.ndarray) -> np.ndarray:
    """IDs ``1..K`` in order of first appearance for the nonzero entries; 0 stays 0."""
    out = np.zeros_like(ids)
    kept = ids != 0
    out[kept] = _first_appearance_ids(ids[kept])
    return out


def _support(ids: np.ndarray, frames: np.ndarray, num_points: np.ndarray) -> Dict[int, Tuple[int, int]]:
    """Per label of ``ids`` (one entry per mask): (distinct views of its masks that have a usable point, its points)
    -- the multi-view evidence min-views counts."""
    support = {}
    for lab in np.unique(ids).tolist():
        m = ids == lab
        support[lab] = (int(np.unique(frames[m & (num_points > 0)]).shape[0]), int(num_points[m].sum()))
    return support


def _best_supported(labels: Sequence[int], support: Dict[int, Tuple[int, int]]) -> int:
    """The label with the most views, then the most points, then the smaller label."""
    return min(labels, key=lambda lab: (-support[lab][0], -support[lab][1], lab))


def absorb_unsupported(
    ids: Union[Sequence[int], np.ndarray],
    group_ids: Union[Sequence[int], np.ndarray],
    frames: Union[Sequence[int], np.ndarray],
    num_points: Union[Sequence[int], np.ndarray],
    min_views: int = 2,
    unsupported: str = "join",
) -> np.ndarray:
    """Instances found in fewer than ``min_views`` training views join their rendered group's best-supported one.

    Disambiguation can only *split* a group where 3D points say two masks are apart.  A mask whose rendered depth
    is wrong (a floater, the background through a gap; on the demo scene such masks are off by a median of several
    metres) matches nothing and becomes an instance of its own, seen in one view: multi-view evidence, the whole
    basis of the method, says nothing for it, while the instance field's rendered ID -- a consensus over all views
    -- put it in its group.  So an instance whose masks come from fewer than ``min_views`` distinct views (masks
    without any usable point count as seen in no view) takes the ID of the group's instance with the most views
    (ties: most points, then the smaller ID), which is what the rendered ID alone would have said; a group whose
    instances all lack support keeps them.  ``min_views=1`` turns this off (the paper: every mask that matches
    nothing stays an instance).  ``unsupported="drop"`` gives such instances ID 0 instead (no label: their pixels
    are left out of phase 3's cross-entropy, as masks without a valid pixel are), so a mask of wrong depth cannot
    hand its pixels to another object of its group.

    Args:
        ids: per mask instance ID (e.g. from :func:`disambiguate`).
        group_ids: per mask rendered ID.
        frames: per mask training view index.
        num_points: per mask number of usable 3D points (0: no geometry).
        min_views: distinct views an instance needs to stand alone.
        unsupported: ``"join"`` (the group's best-supported instance) or ``"drop"`` (ID 0).

    Returns:
        ``(L,)`` int64 IDs ``1..K`` in order of first appearance (0: dropped).
    """
    ids = np.asarray(ids, dtype=np.int64).reshape(-1).copy()
    gid = np.asarray(group_ids).reshape(-1)
    fr = np.asarray(frames).reshape(-1)
    npts = np.asarray(num_points).reshape(-1)
    if not (ids.shape == gid.shape == fr.shape == npts.shape):
        raise ValueError("ids, group_ids, frames and num_points must have one entry per mask")
    if min_views < 1:
        raise ValueError("min_views must be >= 1")
    if unsupported not in UNSUPPORTED_MODES:
        raise ValueError(f"unsupported must be one of {UNSUPPORTED_MODES}, got {unsupported!r}")
    if min_views == 1 or ids.shape[0] == 0:
        return _first_appearance_ids(ids)
    for g in np.unique(gid):
        members = np.flatnonzero(gid == g)
        support = _support(ids[members], fr[members], npts[members])
        strong = [lab for lab, (views, _) in support.items() if views >= min_views]
        if not strong:
            continue
        main = _best_supported(strong, support)
        weak = [lab for lab, (views, _) in support.items() if views < min_views]
        ids[members[np.isin(ids[members], weak)]] = main if unsupported == "join" else 0
    return _renumber_keeping_zero(ids)


def _class_votes(ids: np.ndarray, cls: np.ndarray, num_labels: int) -> np.ndarray:
    """``(num_labels, C)`` counts of the masks of each label (0..num_labels-1) per semantic class (class 0 does not
    vote)."""
    votes = np.zeros((num_labels, int(cls.max(initial=0)) + 1), dtype=np.int64)
    voting = cls > 0
    np.add.at(votes, (ids[voting], cls[voting]), 1)
    return votes


def adopt_unsupported_stuff(
    ids_before: Union[Sequence[int], np.ndarray],
    ids: Union[Sequence[int], np.ndarray],
    group_ids: Union[Sequence[int], np.ndarray],
    frames: Union[Sequence[int], np.ndarray],
    num_points: Union[Sequence[int], np.ndarray],
    mask_classes: Union[Sequence[int], np.ndarray],
    stuff_classes: Sequence[int],
) -> np.ndarray:
    """Masks of a dropped *stuff* instance take the best-supported instance of their class instead of no label.

    :func:`absorb_unsupported` (``unsupported="drop"``) takes the labels of an instance seen in too few views, so
    that a mask of wrong depth gives no pixel to another object.  For the textureless surfaces of a room that is most
    of a class: on the tabletop room 17 of 88 ceiling masks became one-view instances (their rendered depth is
    metres off, so nothing overlaps them) and lost their labels; phase 3 never trained those pixels, and the views
    rendered the ceiling as a wall.  For stuff the instance is not what is scored -- PQ^scene ignores stuff IDs and
    the ScanNet benchmark does not score wall, floor or ceiling -- while its pixels' class is; the 2D semantic maps
    name that class.  So a dropped instance whose masks' majority class (class 0 does not vote; ties → smaller
    class) is one of ``stuff_classes`` gives its masks the ID of the instance of that class with the most distinct
    views (ties: most points, then the smaller ID), preferring one that shares a rendered group with it; things keep
    ``absorb_unsupported``'s rule.  A class without any kept instance adopts nothing.

    Args:
        ids_before: per mask instance ID before ``absorb_unsupported`` (nonzero).
        ids: per mask ID after it and any later pass (0 = dropped), e.g. :func:`rejoin_same_class`'s output.
        group_ids: per mask rendered ID.
        frames: per mask training view index.
        num_points: per mask number of usable 3D points.
        mask_classes: per mask semantic class (0 = none).
        stuff_classes: the classes whose dropped instances are adopted (wall, floor, ceiling).

    Returns:
        ``(L,)`` int64 IDs ``1..K`` in order of first appearance (0: still dropped).
    """
    before = np.asarray(ids_before, dtype=np.int64).reshape(-1)
    out = np.asarray(ids, dtype=np.int64).reshape(-1).copy()
    gid = np.asarray(group_ids).reshape(-1)
    fr = np.asarray(frames).reshape(-1)
    npts = np.asarray(num_points).reshape(-1)
    cls = np.asarray(mask_classes, dtype=np.int64).reshape(-1)
    if not (before.shape == out.shape == gid.shape == fr.shape == npts.shape == cls.shape):
        raise ValueError("ids_before, ids, group_ids, frames, num_points and mask_classes need one entry per mask")
    dropped = (out == 0) & (before != 0)
    stuff = np.asarray(list(stuff_classes), dtype=np.int64)
    if not dropped.any() or stuff.shape[0] == 0:
        return out
    kept = np.flatnonzero(out != 0)
    if kept.shape[0] == 0:
        return out
    kept_labs, kept_inv = np.unique(out[kept], return_inverse=True)
    kept_class = instance_classes(_class_votes(kept_inv, cls[kept], kept_labs.shape[0]))
    support = _support(out[kept], fr[kept], npts[kept])  # as absorb_unsupported counts it
    drop_labs, drop_inv = np.unique(before[dropped], return_inverse=True)
    drop_idx = np.flatnonzero(dropped)
    drop_class = instance_classes(_class_votes(drop_inv, cls[drop_idx], drop_labs.shape[0]))
    for d in range(drop_labs.shape[0]):
        c = drop_class[d]
        candidates = kept_labs[kept_class == c].tolist() if c > 0 and np.isin(c, stuff) else []
        if not candidates:
            continue
        members = drop_idx[drop_inv == d]
        groups = np.unique(gid[members])
        near = [lab for lab in candidates if np.isin(gid[kept[out[kept] == lab]], groups).any()]
        out[members] = _best_supported(near or candidates, support)
    return _renumber_keeping_zero(out)
