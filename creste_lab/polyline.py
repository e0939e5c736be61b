"""Polylines in metres: length, arc-length resampling, the exact line integral of a raster, Hausdorff distance.

The one place the project measures paths: expert drives, counterfactual candidates, planned arcs and annotated
trajectories are all (K, 2) float arrays of points in metres, and every stage that compares or prices them calls
these functions.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from creste_lab.geometry import RasterGrid

__all__ = ["as_polyline", "drop_repeats", "polyline_length_m", "arc_length_m", "resample_polyline", "path_cost", "hausdorff_m"]


def as_polyline(xy: np.ndarray, name: str, *, min_points: int = 1) -> np.ndarray:
    """``xy`` as a finite (K ≥ ``min_points``, 2) float64 array; ``ValueError`` naming ``name`` otherwise."""
    arr = np.asarray(xy, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected a (K, 2) polyline, got shape {arr.shape}")
    if len(arr) < min_points:
        raise ValueError(f"{name}: need at least {min_points} points, got {len(arr)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf")
    return arr


def polyline_length_m(xy: np.ndarray) -> float:
    """Total length of a (K, 2) polyline, metres.

    Example:
        >>> polyline_length_m(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]]))
        6.0
    """
    xy = as_polyline(xy, "polyline_length_m")
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


def drop_repeats(xy: np.ndarray, tol_m: float = 1e-9) -> np.ndarray:
    """Drop points that repeat their predecessor (keeps the last point exactly)."""
    if len(xy) < 2:
        return xy
    keep = np.ones(len(xy), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1) > tol_m
    out = xy[keep]
    out[-1] = xy[-1]
    return out


def arc_length_m(xy: np.ndarray) -> np.ndarray:
    """(K,) cumulative arc length along a (K, 2) polyline, starting at 0, metres.

    Example:
        >>> arc_length_m(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 5.0]])).tolist()
        [0.0, 5.0, 6.0]
    """
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def resample_polyline(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Resample a polyline by arc length: points every ``spacing_m``, plus the exact end point.

    Args:
        xy: (K, 2) polyline, metres.
        spacing_m: arc-length step, metres (> 0). The last step is the remainder (≤ spacing).

    Returns:
        (M, 2) points on the input polyline; ``out[0] == xy[0]`` and ``out[-1] == xy[-1]``.

    Example:
        >>> resample_polyline(np.array([[0.0, 0.0], [1.0, 0.0]]), 0.4)[:, 0].tolist()
        [0.0, 0.4, 0.8, 1.0]
    """
    xy = drop_repeats(as_polyline(xy, "resample_polyline"))
    if not spacing_m > 0:
        raise ValueError(f"resample_polyline: spacing_m must be > 0, got {spacing_m}")
    if len(xy) < 2:
        return xy.copy()
    s = arc_length_m(xy)
    total = s[-1]
    n = math.floor(total / spacing_m + 1e-9)
    targets = np.arange(n + 1) * spacing_m
    if total - targets[-1] > 1e-6 * spacing_m:
        targets = np.append(targets, total)
    else:
        targets[-1] = total
    out = np.stack([np.interp(targets, s, xy[:, 0]), np.interp(targets, s, xy[:, 1])], axis=-1)
    out[0], out[-1] = xy[0], xy[-1]
    return out


def _trace_cells(grid: RasterGrid, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split every segment of a polyline at the raster's cell boundaries.

    Returns ``(seg, ij, length_m, inside)`` for the M pieces of positive length: the segment each
    piece belongs to (M,), its cell ``(iy, ix)`` (M, 2), its length (M,) and whether the cell lies
    inside the raster (M,). Pieces of zero length (a segment grazing a cell corner) are dropped.
    """
    uv = grid.world_to_cell(xy)  # (K, 2) continuous (iy, ix)
    p, d = uv[:-1], np.diff(uv, axis=0)
    seg_len = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    n_seg = len(p)
    segs = [np.arange(n_seg), np.arange(n_seg)]
    ts = [np.zeros(n_seg), np.ones(n_seg)]
    for axis in (0, 1):
        lo = np.minimum(p[:, axis], p[:, axis] + d[:, axis])
        hi = np.maximum(p[:, axis], p[:, axis] + d[:, axis])
        first = np.floor(lo) + 1.0  # grid lines strictly inside (lo, hi)
        count = np.maximum(0, np.ceil(hi) - first).astype(np.int64)
        if count.sum() == 0:
            continue
        seg = np.repeat(np.arange(n_seg), count)
        k = first[seg] + (np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count))
        segs.append(seg)
        ts.append((k - p[seg, axis]) / d[seg, axis])
    seg_all = np.concatenate(segs)
    t_all = np.clip(np.concatenate(ts), 0.0, 1.0)
    order = np.lexsort((t_all, seg_all))
    seg_all, t_all = seg_all[order], t_all[order]
    same = seg_all[1:] == seg_all[:-1]
    seg = seg_all[:-1][same]
    t0, t1 = t_all[:-1][same], t_all[1:][same]
    length = (t1 - t0) * seg_len[seg]
    keep = length > 1e-9
    seg, t0, t1, length = seg[keep], t0[keep], t1[keep], length[keep]
    mid = p[seg] + 0.5 * (t0 + t1)[:, None] * d[seg]
    ij = np.floor(mid).astype(np.int64)
    inside = (ij[:, 0] >= 0) & (ij[:, 0] < grid.ny) & (ij[:, 1] >= 0) & (ij[:, 1] < grid.nx)
    return seg, ij, length, inside


def path_cost(grid: RasterGrid, cost: np.ndarray, xy: np.ndarray) -> float:
    """Integrate a per-metre cost raster along a polyline: Σ over the cells it crosses of cost × length inside.

    The integral is exact for the piecewise-constant raster (each segment is split at the cell
    boundaries). On a grid path through cell centres it equals a planner's edge sum
    (mean of the two cells' cost × step length), so expert and policy paths are scored alike.

    Args:
        grid: the raster's geometry (world frame).
        cost: (ny, nx) cost per metre on ``grid`` (+inf lethal).
        xy: (K, 2) world-frame polyline, metres. ``K = 1`` gives 0.

    Returns:
        The cost (cost units), or ``inf`` if any stretch of positive length lies on a lethal
        (non-finite) cell or outside the raster.

    Raises:
        ValueError: if ``xy`` is not a finite (K, 2) array.
    """
    xy = as_polyline(xy, "path_cost", min_points=1)
    if len(xy) < 2:
        return 0.0
    _, ij, length, inside = _trace_cells(grid, xy)
    if not np.all(inside):
        return math.inf
    c = cost[ij[:, 0], ij[:, 1]].astype(np.float64)
    if not np.all(np.isfinite(c)):
        return math.inf
    return float(np.dot(c, length))


def hausdorff_m(a: np.ndarray, b: np.ndarray, *, resolution_m: float = 0.02) -> float:
    """Symmetric Hausdorff distance between two polylines (their continuous curves, not vertices).

    Both curves are densified to ``resolution_m`` and compared with k-d trees, so the result is
    within ``resolution_m`` of the exact value.

    Args:
        a: (Ka, 2) polyline, metres.
        b: (Kb, 2) polyline, metres.
        resolution_m: densification step.

    Returns:
        ``max(sup_{p∈a} d(p, b), sup_{q∈b} d(q, a))``, metres.

    Example:
        >>> round(hausdorff_m(np.array([[0.0, 0.0], [2.0, 0.0]]), np.array([[0.0, 1.0], [2.0, 1.0]])), 3)
        1.0
    """
    a = as_polyline(a, "hausdorff_m(a)")
    b = as_polyline(b, "hausdorff_m(b)")
    if not resolution_m > 0:
        raise ValueError(f"hausdorff_m: resolution_m must be > 0, got {resolution_m}")
    da, db = resample_polyline(a, resolution_m), resample_polyline(b, resolution_m)
    d_ab = cKDTree(db).query(da)[0].max()
    d_ba = cKDTree(da).query(db)[0].max()
    return float(max(d_ab, d_ba))
