"""Expert demonstrations: optimal paths under the hidden operator cost, smoothed and timed.

The simulated operator knows :attr:`World.cost` (cost per metre driven, +inf lethal). Its
demonstration between two points is the minimum-cost path on the world raster, which this module
computes and then turns into something a robot can drive:

1. :func:`plan_expert_path` — Dijkstra on the 8-connected grid graph of ``world.cost``
   (edge cost = mean of the two cells' cost × step length), searched in a window around start
   and goal; long routes are searched coarse-to-fine.
2. :func:`smooth_path` — the staircase grid path becomes a smooth polyline (a Whittaker smoother,
   kept away from lethal and dearer cells), resampled by arc length.
3. :func:`time_parametrise` — a trapezoidal speed profile gives timed (x, y, yaw) poses.

:func:`sample_route` draws start/goal pairs on footways, and :func:`path_true_cost` scores any polyline
against the hidden cost (the polyline measures themselves, :func:`~creste_lab.polyline.hausdorff_m` among
them, are in :mod:`creste_lab.polyline`).

Grid conventions are those of :class:`~creste_lab.geometry.RasterGrid`: arrays are ``[iy, ix]``,
cells are ``ij = (iy, ix)``, and every metres ↔ cells conversion goes through the grid.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.linalg import solveh_banded
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from creste_lab.geometry import RasterGrid
from creste_lab.polyline import arc_length_m, as_polyline, drop_repeats, path_cost, polyline_length_m, resample_polyline
from creste_lab.sim.scene import Terrain, World

__all__ = [
    "ExpertPath",
    "path_true_cost",
    "plan_expert_path",
    "sample_route",
    "smooth_path",
    "time_parametrise",
]

logger = logging.getLogger(__name__)

_SQRT2 = math.sqrt(2.0)
# Each undirected 8-neighbour edge once, as (d_iy, d_ix): east, north, north-east, north-west.
_HALF_OFFSETS = ((0, 1), (1, 0), (1, 1), (1, -1))


# --------------------------------------------------------------------------------------------
# Result type
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ExpertPath:
    """The operator's optimal path between two points, as found on the world raster."""

    xy_m: np.ndarray
    """(K, 2) float64 world-frame polyline: ``start_xy``, the centres of the visited cells, ``goal_xy``."""
    cells_ij: np.ndarray
    """(K − 2, 2) int64 visited cells ``(iy, ix)`` of the world raster, start cell first."""
    cost: float
    """Integrated true cost of :attr:`xy_m` (:func:`path_true_cost`), cost units (cost/m × m)."""
    length_m: float
    """Length of :attr:`xy_m`, metres (the grid staircase, so up to ~8 % above a smooth path)."""

    def __post_init__(self) -> None:
        xy = np.asarray(self.xy_m)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2 or not np.all(np.isfinite(xy)):
            raise ValueError(f"ExpertPath.xy_m: expected finite (K>=2, 2), got {xy.shape}")
        ij = np.asarray(self.cells_ij)
        if ij.ndim != 2 or ij.shape[1] != 2 or not np.issubdtype(ij.dtype, np.integer):
            raise ValueError(f"ExpertPath.cells_ij: expected integer (N, 2), got {ij.shape} {ij.dtype}")
        if not (math.isfinite(self.cost) and self.cost >= 0) or not self.length_m >= 0:
            raise ValueError(f"ExpertPath: cost and length must be finite and >= 0, got {self.cost}, {self.length_m}")

    @property
    def start_xy(self) -> np.ndarray:
        """(2,) the start point."""
        return self.xy_m[0]

    @property
    def goal_xy(self) -> np.ndarray:
        """(2,) the goal point."""
        return self.xy_m[-1]


def path_true_cost(world: World, xy: np.ndarray) -> float:
    """The hidden cost of a world-frame polyline: :func:`~creste_lab.polyline.path_cost` of ``world.cost``.

    ``inf`` if any stretch lies on a lethal cell or leaves the raster.
    """
    return path_cost(world.grid, world.cost, xy)


# --------------------------------------------------------------------------------------------
# Grid graph and Dijkstra
# --------------------------------------------------------------------------------------------


def _grid_graph(
    cost: np.ndarray, step_m: float, *, mask: np.ndarray | None = None, corner_rule: bool = True
) -> tuple[csr_matrix, np.ndarray, np.ndarray]:
    """The 8-connected graph of a cost window.

    Nodes are the finite cells (inside ``mask`` if given), numbered in row-major order. The edge
    between 8-neighbours ``a`` and ``b`` weighs ``(cost[a] + cost[b]) / 2 · |a − b|·step_m``. With
    ``corner_rule`` a diagonal edge also needs both cells it passes between to be finite, so a
    path cannot slip through the corner between two lethal cells (a one-cell diagonal curb line
    stays closed).

    Returns:
        ``(graph, node_of, cells)``: the (n, n) upper-triangular CSR adjacency (use it undirected),
        the (h, w) int64 node index of each cell (−1 = none) and the (n, 2) cell of each node.
    """
    finite = np.isfinite(cost)
    ok = finite if mask is None else finite & mask
    h, w = cost.shape
    cells = np.argwhere(ok)
    node_of = np.full((h, w), -1, dtype=np.int64)
    node_of[ok] = np.arange(len(cells))
    src, dst, wts = [], [], []
    for dy, dx in _HALF_OFFSETS:
        ys, yt = slice(0, h - dy), slice(dy, h)
        xs, xt = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
        valid = ok[ys, xs] & ok[yt, xt]
        if dy and dx and corner_rule:
            valid &= finite[yt, xs] & finite[ys, xt]
        step = step_m * (_SQRT2 if (dy and dx) else 1.0)
        src.append(node_of[ys, xs][valid])
        dst.append(node_of[yt, xt][valid])
        wts.append(0.5 * (cost[ys, xs][valid] + cost[yt, xt][valid]) * step)
    weights = np.concatenate(wts).astype(np.float64)
    # csgraph drops explicit zeros as non-edges: keep free cells connected with a tiny weight.
    weights = np.maximum(weights, 1e-12)
    n = len(cells)
    graph = csr_matrix((weights, (np.concatenate(src), np.concatenate(dst))), shape=(n, n))
    return graph, node_of, cells


def _shortest(graph: csr_matrix, source: int) -> tuple[np.ndarray, np.ndarray]:
    """Single-source Dijkstra on an undirected graph: (distances, predecessors)."""
    dist, pred = dijkstra(graph, directed=False, indices=source, return_predecessors=True)
    return dist, pred


def _backtrack(pred: np.ndarray, source: int, target: int) -> np.ndarray:
    """Node sequence source → target from a predecessor array."""
    nodes = [target]
    while nodes[-1] != source:
        nxt = pred[nodes[-1]]
        if nxt < 0:
            raise RuntimeError("expert: broken predecessor chain")  # cannot happen for reached targets
        nodes.append(int(nxt))
    return np.asarray(nodes[::-1], dtype=np.int64)


def _pool_cost(cost: np.ndarray, factor: int) -> np.ndarray:
    """Coarse cost of ``factor``×``factor`` blocks, a guide for the coarse search.

    A block costs the mean of its finite cells plus a penalty proportional to its lethal fraction
    (so the coarse path prefers clean blocks and is drawn through gaps such as curb ramps), and is
    lethal only when all its cells are. Every fine path maps onto a coarse path of finite blocks,
    so "unreachable" on the coarse graph (searched without the corner rule) is a proof.
    """
    h, w = cost.shape
    H, W = -(-h // factor), -(-w // factor)
    padded = np.full((H * factor, W * factor), np.inf)
    padded[:h, :w] = cost
    blocks = padded.reshape(H, factor, W, factor)
    fin = np.isfinite(blocks)
    n_fin = fin.sum(axis=(1, 3))
    total = np.where(fin, blocks, 0.0).sum(axis=(1, 3))
    mean = total / np.maximum(n_fin, 1)
    finite_vals = cost[np.isfinite(cost)]
    penalty = 25.0 * float(finite_vals.max()) if finite_vals.size else 0.0
    lethal_frac = 1.0 - n_fin / float(factor * factor)
    return np.where(n_fin > 0, mean + penalty * lethal_frac, np.inf)


@dataclass(frozen=True)
class _Window:
    """A rectangular window ``[iy0, iy1) × [ix0, ix1)`` of the world raster."""

    iy0: int
    iy1: int
    ix0: int
    ix1: int

    @property
    def shape(self) -> tuple[int, int]:
        return (self.iy1 - self.iy0, self.ix1 - self.ix0)

    @property
    def cells(self) -> int:
        return (self.iy1 - self.iy0) * (self.ix1 - self.ix0)

    def crop(self, arr: np.ndarray) -> np.ndarray:
        return arr[self.iy0 : self.iy1, self.ix0 : self.ix1]


def _window_around(grid: RasterGrid, ij_a: np.ndarray, ij_b: np.ndarray, margin_cells: int) -> _Window:
    lo = np.minimum(ij_a, ij_b) - margin_cells
    hi = np.maximum(ij_a, ij_b) + margin_cells + 1
    return _Window(max(0, int(lo[0])), min(grid.ny, int(hi[0])), max(0, int(lo[1])), min(grid.nx, int(hi[1])))


def _check_endpoint(world: World, xy: np.ndarray | Sequence[float], name: str) -> np.ndarray:
    """Validate a start/goal point and return its cell (iy, ix)."""
    p = np.asarray(xy, dtype=np.float64).reshape(-1)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise ValueError(f"plan_expert_path: {name} must be a finite (x, y) pair, got {xy!r}")
    ij, inside = world.grid.world_to_index(p)
    if not inside:
        x0, x1, y0, y1 = world.grid.extent_m
        raise ValueError(
            f"plan_expert_path: {name} ({p[0]:.2f}, {p[1]:.2f}) is outside the world raster "
            f"x ∈ [{x0:.1f}, {x1:.1f}), y ∈ [{y0:.1f}, {y1:.1f})"
        )
    c = float(world.cost[ij[0], ij[1]])
    if not math.isfinite(c):
        kind = Terrain(int(world.terrain[ij[0], ij[1]])).name
        raise ValueError(
            f"plan_expert_path: {name} ({p[0]:.2f}, {p[1]:.2f}) lies on a lethal cell "
            f"(iy={ij[0]}, ix={ij[1]}, terrain {kind}, cost {c})"
        )
    return ij


def _search_window(
    world: World,
    win: _Window,
    ij_start: np.ndarray,
    ij_goal: np.ndarray,
    *,
    max_fine_cells: int,
    corridor_m: float,
) -> np.ndarray | None:
    """Optimal cell path (N, 2) in world indices inside a window, or None if unreachable there."""
    cost = win.crop(world.cost).astype(np.float64)
    if np.any(cost < 0):
        raise ValueError("plan_expert_path: world.cost has negative entries in the search window")
    s = ij_start - (win.iy0, win.ix0)
    g = ij_goal - (win.iy0, win.ix0)
    res = world.grid.resolution_m
    mask = None
    if win.cells > max_fine_cells:
        # Coarse-to-fine: a coarse search picks the corridor, a fine search optimises inside it.
        factor = math.ceil(math.sqrt(win.cells / max_fine_cells))
        coarse = _pool_cost(cost, factor)
        graph, node_of, cells = _grid_graph(coarse, res * factor, corner_rule=False)
        cs, cg = node_of[s[0] // factor, s[1] // factor], node_of[g[0] // factor, g[1] // factor]
        dist, pred = _shortest(graph, int(cs))
        if not math.isfinite(dist[cg]):
            return None  # the coarse graph is a relaxation: no coarse path ⇒ no fine path
        path_blocks = cells[_backtrack(pred, int(cs), int(cg))]
        for widen in (1.0, 3.0):
            radius = max(1, math.ceil(widen * corridor_m / (res * factor)))
            cmask = np.zeros(coarse.shape, dtype=bool)
            cmask[path_blocks[:, 0], path_blocks[:, 1]] = True
            yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
            cmask = ndimage.binary_dilation(cmask, structure=(yy**2 + xx**2) <= radius**2)
            mask = np.repeat(np.repeat(cmask, factor, axis=0), factor, axis=1)[: cost.shape[0], : cost.shape[1]]
            path = _fine_search(cost, res, s, g, mask)
            if path is not None:
                return path + (win.iy0, win.ix0)
            logger.debug("plan_expert_path: corridor ×%.0f failed, widening", widen)
        logger.warning("plan_expert_path: coarse corridor missed a passage; searching the full window")
    path = _fine_search(cost, res, s, g, None)
    return None if path is None else path + (win.iy0, win.ix0)


def _fine_search(
    cost: np.ndarray, res: float, s: np.ndarray, g: np.ndarray, mask: np.ndarray | None
) -> np.ndarray | None:
    if mask is not None:
        mask = mask.copy()
        mask[s[0], s[1]] = mask[g[0], g[1]] = True
        rows, cols = np.nonzero(mask)
        y0, y1, x0, x1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
        cost, mask = cost[y0:y1, x0:x1], mask[y0:y1, x0:x1]
        s, g = s - (y0, x0), g - (y0, x0)
        offset = np.array([y0, x0])
    else:
        offset = np.zeros(2, dtype=np.int64)
    graph, node_of, cells = _grid_graph(cost, res, mask=mask)
    ns, ng = int(node_of[s[0], s[1]]), int(node_of[g[0], g[1]])
    dist, pred = _shortest(graph, ns)
    if not math.isfinite(dist[ng]):
        return None
    return cells[_backtrack(pred, ns, ng)] + offset


def plan_expert_path(
    world: World,
    start_xy: np.ndarray | Sequence[float],
    goal_xy: np.ndarray | Sequence[float],
    *,
    margin_m: float = 20.0,
    max_window_m: float = 400.0,
    max_fine_cells: int = 600_000,
    corridor_m: float = 3.0,
) -> ExpertPath:
    """Find the operator's optimal path: Dijkstra on the 8-connected grid of ``world.cost``.

    Edge ``a → b`` between 8-neighbours costs ``(cost[a] + cost[b]) / 2 × step`` with
    ``step = res`` or ``res·√2`` (the trapezoid rule of the line integral, so the result's
    :func:`path_true_cost` equals the graph distance). A diagonal step also needs both cells beside
    it to be finite, so paths never squeeze between two lethal cells that touch at a corner (a
    one-cell diagonal curb line stays closed). NaN costs count as lethal.

    Search window: the bounding box of start and goal, padded by ``margin_m``. When the goal is
    unreachable inside it the margin doubles, until the window reaches ``max_window_m`` per side
    or covers the raster; paths that leave the largest window are not found.

    Coarse-to-fine (speed): a window of more than ``max_fine_cells`` cells is first searched on a
    raster pooled by the smallest factor that fits the budget (block cost = mean of its finite
    cells + a penalty for its lethal fraction), then exactly, at full resolution, inside a corridor
    of ``corridor_m`` around the coarse path (widened ×3, then the full window, if that fails).
    The result is the exact optimum within that corridor; windows within the budget are solved
    exactly. A 200 m route on a 0.1 m raster takes ~0.3–0.4 s on one core (the exact single-level
    search of the same window 0.7–2.5 s, with the same cost in every case measured).

    Args:
        world: the world; only ``grid`` and ``cost`` (and ``terrain`` for messages) are read.
        start_xy: (2,) start in the world frame, metres.
        goal_xy: (2,) goal in the world frame, metres.
        margin_m: initial padding of the search window around start and goal, metres.
        max_window_m: largest window side, metres.
        max_fine_cells: largest window searched at full resolution in one piece.
        corridor_m: half-width of the fine-search corridor around the coarse path, metres.

    Returns:
        The :class:`ExpertPath` (start point, cell centres, goal point).

    Raises:
        ValueError: if start or goal is outside the raster or on a lethal cell, if start and goal
            are farther apart than ``max_window_m``, or if the goal is unreachable.
    """
    ij_s = _check_endpoint(world, start_xy, "start_xy")
    ij_g = _check_endpoint(world, goal_xy, "goal_xy")
    start = np.asarray(start_xy, dtype=np.float64).reshape(2)
    goal = np.asarray(goal_xy, dtype=np.float64).reshape(2)
    res = world.grid.resolution_m
    span_cells = int(np.max(np.abs(ij_g - ij_s)))
    max_cells = round(max_window_m / res)
    if span_cells + 1 > max_cells:
        raise ValueError(
            f"plan_expert_path: start and goal are {span_cells * res:.1f} m apart along an axis, more than "
            f"max_window_m={max_window_m} (raise it, or split the route)"
        )
    margin = max(1, round(margin_m / res))
    path = None
    while True:
        margin_eff = min(margin, (max_cells - span_cells - 1) // 2)
        win = _window_around(world.grid, ij_s, ij_g, margin_eff)
        path = _search_window(world, win, ij_s, ij_g, max_fine_cells=max_fine_cells, corridor_m=corridor_m)
        full = win.shape == world.grid.shape
        if path is not None or margin_eff < margin or full:
            break
        margin *= 2
    if path is None:
        raise ValueError(
            f"plan_expert_path: goal ({goal[0]:.2f}, {goal[1]:.2f}) is unreachable from start "
            f"({start[0]:.2f}, {start[1]:.2f}) on finite-cost cells within a {win.shape[1] * res:.0f} × "
            f"{win.shape[0] * res:.0f} m window"
        )
    centres = world.grid.cell_to_world(path)
    xy = np.concatenate([start[None], centres, goal[None]], axis=0)
    cost = path_true_cost(world, xy)
    if not math.isfinite(cost):  # pragma: no cover - the graph only links finite cells
        raise RuntimeError("plan_expert_path: internal error, the path touches a lethal cell")
    return ExpertPath(xy_m=xy, cells_ij=path.astype(np.int64), cost=cost, length_m=polyline_length_m(xy))


# --------------------------------------------------------------------------------------------
# Smoothing
# --------------------------------------------------------------------------------------------


def _whittaker_matrix(n: int, lam: float, weights: np.ndarray) -> np.ndarray:
    """Upper banded form (3, n) of ``diag(w) + λ DᵀD`` with D the (n−2)×n second difference."""
    ab = np.zeros((3, n))
    diag = np.full(n, 6.0)
    diag[[0, -1]] = 1.0
    diag[[1, -2]] = 5.0
    off1 = np.full(n - 1, -4.0)
    off1[[0, -1]] = -2.0
    if n == 3:
        diag[:] = (1.0, 4.0, 1.0)
    ab[2] = weights + lam * diag
    ab[1, 1:] = lam * off1
    ab[0, 2:] = lam
    return ab


def _whittaker(target: np.ndarray, weights: np.ndarray, lam: float) -> np.ndarray:
    """Minimise Σ wᵢ|yᵢ − targetᵢ|² + λ Σ|yᵢ₋₁ − 2yᵢ + yᵢ₊₁|² (Whittaker–Henderson), both axes at once."""
    return solveh_banded(_whittaker_matrix(len(target), lam, weights), weights[:, None] * target)


class _Clearance:
    """Distance to "obstacles" around a reference path, sampled per point.

    An obstacle for reference point ``i`` is a lethal cell, a cell outside the raster, or a cell
    dearer than ``tolerance`` × the dearest cell the reference crosses within ``window_m`` of
    ``i`` (so smoothing does not cut a sidewalk corner across grass, yet may enter the shallow part
    of a soft cost band, or grass where the reference itself crosses grass). The path is cut into
    chunks of ``chunk`` points; each distinct level of a chunk (levels are rounded up to a ×1.1
    ladder) gets an exact Euclidean distance transform on the chunk's padded bounding box.
    """

    def __init__(
        self, world: World, ref: np.ndarray, *, chunk: int, pad_m: float, window_m: float, tolerance: float = 1.25
    ) -> None:
        self.grid = world.grid
        res = world.grid.resolution_m
        step = float(np.median(np.linalg.norm(np.diff(ref, axis=0), axis=1))) if len(ref) > 1 else res
        ref_cost = world.sample("cost", ref, fill=np.inf).astype(np.float64)
        ref_cost[~np.isfinite(ref_cost)] = 0.0  # only finite costs set a level
        k = max(1, math.ceil(window_m / max(step, 1e-9)))
        level = ndimage.maximum_filter1d(ref_cost, size=2 * k + 1, mode="nearest") * tolerance
        level = 1.1 ** np.ceil(np.log(np.maximum(level, 1e-6)) / math.log(1.1))  # few distinct levels
        self.groups: list[tuple[np.ndarray, int, int, np.ndarray, np.ndarray, np.ndarray]] = []
        pad = math.ceil(pad_m / res) + 2
        for start in range(0, len(ref), chunk):
            sl = slice(start, min(len(ref), start + chunk))
            ij, _ = world.grid.world_to_index(ref[max(0, start - 1) : sl.stop + 1])
            iy0, ix0 = ij.min(axis=0) - pad
            iy1, ix1 = ij.max(axis=0) + pad + 1
            ys, xs = np.arange(iy0, iy1), np.arange(ix0, ix1)
            inside = ((ys >= 0) & (ys < world.grid.ny))[:, None] & ((xs >= 0) & (xs < world.grid.nx))[None, :]
            cy, cx = np.clip(ys, 0, world.grid.ny - 1), np.clip(xs, 0, world.grid.nx - 1)
            cost = world.cost[np.ix_(cy, cx)].astype(np.float64)
            cost[~inside] = np.inf
            for lv in np.unique(level[sl]):
                members = np.arange(sl.start, sl.stop)[level[sl] == lv]
                free = np.isfinite(cost) & (cost <= lv * (1.0 + 1e-6))
                dist = ndimage.distance_transform_edt(free) * res - 0.5 * res  # to the obstacle's edge
                gy, gx = np.gradient(dist)
                self.groups.append((members, int(iy0), int(ix0), dist, gy, gx))

    def __call__(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) clearance in metres (large where unknown) and (N, 2) unit gradient in (x, y)."""
        d = np.full(len(pts), 1e3)
        grad = np.zeros((len(pts), 2))
        for members, iy0, ix0, dist, gy, gx in self.groups:
            uv = self.grid.world_to_cell(pts[members]) - (iy0 + 0.5, ix0 + 0.5)  # cell-centre coordinates
            h, w = dist.shape
            inside = (uv[:, 0] >= 0) & (uv[:, 0] <= h - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= w - 1)
            coords = uv.T
            d_m = ndimage.map_coordinates(dist, coords, order=1, mode="nearest")
            gx_m = ndimage.map_coordinates(gx, coords, order=1, mode="nearest")
            gy_m = ndimage.map_coordinates(gy, coords, order=1, mode="nearest")
            d[members] = np.where(inside, d_m, 1e3)
            grad[members] = np.where(inside[:, None], np.stack([gx_m, gy_m], axis=-1), 0.0)
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        return d, np.where(norm > 1e-9, grad / np.maximum(norm, 1e-12), 0.0)


def smooth_path(
    xy: np.ndarray,
    *,
    world: World | None = None,
    spacing_m: float = 0.1,
    smoothing_length_m: float = 1.0,
    clearance_m: float = 0.3,
    max_cost_increase: float = 0.02,
    iterations: int = 40,
) -> np.ndarray:
    """Turn a staircase grid path into a smooth, drivable polyline resampled by arc length.

    Method: the path is resampled every ``h = spacing_m`` and smoothed with a Whittaker–Henderson
    smoother, minimising ``Σ wᵢ|yᵢ − aᵢ|² + λ Σ|Δ²yᵢ|²`` with ``λ = (smoothing_length_m / h)⁴``
    (it removes wiggles shorter than ~2π·``smoothing_length_m`` and spreads curvature, so the
    heading changes smoothly); the end points are pinned. With a ``world``, points whose
    clearance to an obstacle — a lethal cell, or a cell dearer than 1.25 × the dearest one the
    input crosses within ``smoothing_length_m + clearance_m`` — is below ``clearance_m`` push
    their anchors ``aᵢ`` away along the distance gradient (pushes smoothed along the path and
    faded in near the pinned ends, so they add no kinks), and the smoother is re-solved
    (``iterations`` rounds). The result is checked
    exactly; if it still touches a lethal cell or costs more than ``(1 + max_cost_increase)``
    times the input, the smoothing length is halved and it retries; as a last resort the
    resampled input is returned (logged).

    Args:
        xy: (K, 2) input polyline (e.g. :attr:`ExpertPath.xy_m`), metres.
        world: optional world whose cost constrains the result; without it the smoothing is free.
        spacing_m: arc-length spacing of the output, metres.
        smoothing_length_m: length scale of the smoother, metres.
        clearance_m: clearance the smoother tries to keep from obstacles, metres.
        max_cost_increase: allowed relative cost increase over the input (with ``world``).
        iterations: clearance-correction rounds.

    Returns:
        (M, 2) polyline with ``M − 1`` steps of ``spacing_m`` (the last one shorter), starting and
        ending exactly at ``xy[0]`` and ``xy[-1]``.

    Raises:
        ValueError: on a malformed polyline or non-positive spacing / smoothing length, or if the
            input itself touches a lethal cell of ``world``.
    """
    xy = drop_repeats(as_polyline(xy, "smooth_path", min_points=1))
    if not spacing_m > 0 or not smoothing_length_m > 0:
        raise ValueError(
            f"smooth_path: spacing_m and smoothing_length_m must be > 0, got {spacing_m}, {smoothing_length_m}"
        )
    anchors = resample_polyline(xy, spacing_m)
    if len(anchors) < 4:
        return anchors
    raw_cost = path_true_cost(world, xy) if world is not None else 0.0
    if world is not None and not math.isfinite(raw_cost):
        raise ValueError("smooth_path: the input polyline already touches a lethal cell or leaves the raster")
    clearance = None
    if world is not None:
        chunk = max(8, round(8.0 / spacing_m))
        clearance = _Clearance(
            world, anchors, chunk=chunk, pad_m=clearance_m + 2.0 * smoothing_length_m,
            window_m=smoothing_length_m + clearance_m,
        )  # fmt: skip
    length = smoothing_length_m
    for _attempt in range(4):
        out = _smooth_once(anchors, spacing_m, length, clearance, clearance_m, iterations)
        if world is None:
            return out
        c = path_true_cost(world, out)
        if math.isfinite(c) and c <= raw_cost * (1.0 + max_cost_increase) + 1e-9:
            return out
        logger.debug("smooth_path: cost %.3f vs raw %.3f at length %.2f m, retrying", c, raw_cost, length)
        length *= 0.5
    logger.warning("smooth_path: could not smooth within the cost constraints; returning the resampled input")
    return anchors


def _smooth_once(
    anchors: np.ndarray, h: float, length_m: float, clearance: _Clearance | None, clearance_m: float, iterations: int
) -> np.ndarray:
    """One smoothing run at a given length scale; returns the polyline resampled every ``h``."""
    n = len(anchors)
    lam = (length_m / h) ** 4
    weights = np.ones(n)
    weights[[0, -1]] = 1e9  # pinned end points
    target = anchors.copy()
    y = _whittaker(target, weights, lam)
    if clearance is not None:
        max_push = 2.0 * clearance_m + length_m
        sigma = max(1.0, 0.5 * length_m / h)  # samples
        # Pushes fade in over 2·length from each (pinned) end point, so the path leaves it smoothly.
        idx = np.arange(n)
        taper = np.clip(np.minimum(idx, n - 1 - idx) * h / (2.0 * length_m), 0.0, 1.0)[:, None]
        for _ in range(iterations):
            d, grad = clearance(y)
            deficit = np.clip(clearance_m - d, 0.0, None)
            if not np.any(deficit[1:-1] > 0.02 * clearance_m):
                break
            # Move the anchors along the distance gradient (an integral action: pushes accumulate
            # until the smoothed curve keeps its clearance). Smoothing the pushes along the path
            # keeps neighbouring points — possibly in different clearance chunks — together.
            target += taper * ndimage.gaussian_filter1d(deficit[:, None] * grad, sigma, axis=0, mode="nearest")
            push = target - anchors
            norm = np.linalg.norm(push, axis=1, keepdims=True)
            target = anchors + push * np.minimum(1.0, max_push / np.maximum(norm, 1e-12))
            y = _whittaker(target, weights, lam)
    y[0], y[-1] = anchors[0], anchors[-1]
    return resample_polyline(y, h)


# --------------------------------------------------------------------------------------------
# Time parametrisation
# --------------------------------------------------------------------------------------------


def time_parametrise(
    xy: np.ndarray, *, speed_mps: float = 1.0, rate_hz: float = 10.0, accel_mps2: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Drive a polyline with a trapezoidal speed profile and sample poses at a fixed rate.

    The robot starts at rest, accelerates at ``accel_mps2`` to ``speed_mps``, cruises and brakes
    to a stop exactly at the end (a triangular profile when the path is too short to reach
    cruise). Samples are at ``t_k = k / rate_hz``; the last sample is the first one at or after the
    stop, clamped to the end point (the robot waits there for the rest of that frame). The yaw is
    the heading of the path tangent (central differences at the vertices, interpolated by arc
    length), CCW from +x.

    Args:
        xy: (K, 2) polyline, metres (e.g. from :func:`smooth_path`), positive length.
        speed_mps: cruise speed, m/s.
        rate_hz: sample rate, Hz.
        accel_mps2: acceleration and deceleration, m/s².

    Returns:
        ``(timestamps_s, poses)``: (T,) float64 ``k / rate_hz`` and (T, 3) float64 ``(x_m, y_m,
        yaw_rad)`` in the world frame (use :func:`creste_lab.geometry.se2` for matrices). The
        first pose is ``xy[0]``, the last ``xy[-1]``.

    Raises:
        ValueError: on a malformed or zero-length polyline or non-positive rates.
    """
    pts = drop_repeats(as_polyline(xy, "time_parametrise", min_points=2))
    if len(pts) < 2:
        raise ValueError("time_parametrise: the polyline has zero length")
    for name, v in (("speed_mps", speed_mps), ("rate_hz", rate_hz), ("accel_mps2", accel_mps2)):
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"time_parametrise: {name} must be positive and finite, got {v}")
    s_vert = arc_length_m(pts)
    total = float(s_vert[-1])
    v_peak = min(speed_mps, math.sqrt(accel_mps2 * total))
    t_acc = v_peak / accel_mps2
    s_acc = 0.5 * accel_mps2 * t_acc**2
    t_cruise = (total - 2.0 * s_acc) / v_peak
    t_end = 2.0 * t_acc + t_cruise
    n = math.ceil(t_end * rate_hz - 1e-9)
    t = np.arange(n + 1, dtype=np.float64) / rate_hz
    tb = np.clip(t_end - t, 0.0, None)  # time left before the stop
    s = np.where(
        t <= t_acc,
        0.5 * accel_mps2 * t**2,
        np.where(tb <= t_acc, total - 0.5 * accel_mps2 * tb**2, s_acc + v_peak * (t - t_acc)),
    )
    s = np.clip(s, 0.0, total)
    s[-1] = total
    x = np.interp(s, s_vert, pts[:, 0])
    y = np.interp(s, s_vert, pts[:, 1])
    tangent = np.empty_like(pts)
    tangent[1:-1] = pts[2:] - pts[:-2]
    tangent[0], tangent[-1] = pts[1] - pts[0], pts[-1] - pts[-2]
    heading = np.unwrap(np.arctan2(tangent[:, 1], tangent[:, 0]))
    yaw = np.interp(s, s_vert, heading)
    yaw = (yaw + np.pi) % (2.0 * np.pi) - np.pi
    poses = np.stack([x, y, yaw], axis=-1)
    poses[-1, :2] = pts[-1]
    return t, poses


# --------------------------------------------------------------------------------------------
# Route sampling
# --------------------------------------------------------------------------------------------


def _route_candidates(world: World, on: tuple[int, ...], spacing_m: float) -> np.ndarray:
    """(N, 2) candidate start/goal points: footway vertices resampled, on allowed finite cells."""
    pts = [resample_polyline(f, spacing_m) for f in world.footways if len(f) >= 1]
    allowed = np.isin(world.terrain, np.asarray(on, dtype=np.uint8)) & np.isfinite(world.cost)
    if pts:
        cand = np.concatenate(pts, axis=0)
        ij, inside = world.grid.world_to_index(cand)
        ok = inside.copy()
        ok[inside] = allowed[ij[inside, 0], ij[inside, 1]]
        cand = cand[ok]
        if len(cand):
            return cand
    stride = max(1, round(spacing_m / world.grid.resolution_m))
    ij = np.argwhere(allowed[::stride, ::stride]) * stride
    return world.grid.cell_to_world(ij)


def _ancestor_sums(pred: np.ndarray, step: np.ndarray, flag: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Path length to the root and "crosses a flagged node" for every node of a shortest-path tree.

    ``step[v]`` is the length of the edge ``v → pred[v]`` (0 at roots and unreached nodes).
    Pointer jumping keeps the invariant "``total[v]`` sums the steps from ``v`` up to
    ``parent[v]``", halving the remaining depth each round: O(log depth) vectorised rounds.
    """
    n = len(pred)
    parent = np.where(pred >= 0, pred, np.arange(n))
    total, hit = step.astype(np.float64).copy(), flag.astype(bool).copy()
    while not np.all(parent[parent] == parent):
        total, hit, parent = total + total[parent], hit | hit[parent], parent[parent]
    return total, hit | hit[parent]


def sample_route(
    world: World,
    rng: np.random.Generator,
    *,
    length_m: tuple[float, float] = (30.0, 80.0),
    on: Sequence[Terrain] = (Terrain.SIDEWALK, Terrain.FOOTWAY, Terrain.CROSSWALK),
    prefer_crossing: bool = True,
    candidate_spacing_m: float = 1.0,
    max_tries: int = 20,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw a start/goal pair whose expert path length lies in ``length_m``.

    Candidates are points every ``candidate_spacing_m`` along :attr:`World.footways` that fall on
    cells of the ``on`` classes with finite cost (all such cells when there are no footways). A
    start is drawn among them; one coarse Dijkstra from it (the pooled raster of
    :func:`plan_expert_path`) gives every candidate goal an approximate path length and whether
    the path crosses a crosswalk; a goal is drawn among those in range (among those that cross,
    when ``prefer_crossing`` and any do), and is accepted once :func:`plan_expert_path` confirms
    the length. Deterministic given ``rng``.

    Args:
        world: the world.
        rng: the random generator (consumed).
        length_m: (min, max) expert path length, metres.
        on: terrain classes the start and goal must lie on.
        prefer_crossing: prefer routes through at least one :attr:`Terrain.CROSSWALK` cell.
        candidate_spacing_m: spacing of candidate points along the footways, metres.
        max_tries: number of (start, goal) draws before giving up.

    Returns:
        ``(start_xy, goal_xy)``, two (2,) float64 world-frame points.

    Raises:
        ValueError: on a bad length range, when no cell of the ``on`` classes exists, or when no
            route in range was found in ``max_tries`` draws.
    """
    lo, hi = (float(v) for v in length_m)
    if not 0 < lo <= hi:
        raise ValueError(f"sample_route: length_m must be (min, max) with 0 < min <= max, got {length_m}")
    on_codes = tuple(int(t) for t in on)
    cand = _route_candidates(world, on_codes, candidate_spacing_m)
    if len(cand) == 0:
        names = [Terrain(c).name for c in on_codes]
        raise ValueError(f"sample_route: no finite-cost cell of classes {names} in world {world.name!r}")
    grid, res = world.grid, world.grid.resolution_m
    cand_ij = grid.world_to_index(cand)[0]
    tries = 0
    while tries < max_tries:
        i_start = int(rng.integers(len(cand)))
        start, ij_s = cand[i_start], cand_ij[i_start]
        radius = math.ceil((hi + 10.0) / res)
        win = _window_around(grid, ij_s, ij_s, radius)
        factor = max(1, math.ceil(math.sqrt(win.cells / 600_000)))
        cost = win.crop(world.cost).astype(np.float64)
        coarse = _pool_cost(cost, factor) if factor > 1 else cost
        graph, node_of, cells = _grid_graph(coarse, res * factor, corner_rule=factor == 1)
        rel = (cand_ij - (win.iy0, win.ix0)) // factor
        in_win = (rel[:, 0] >= 0) & (rel[:, 0] < coarse.shape[0]) & (rel[:, 1] >= 0) & (rel[:, 1] < coarse.shape[1])
        src = node_of[(ij_s[0] - win.iy0) // factor, (ij_s[1] - win.ix0) // factor]
        dist, pred = _shortest(graph, int(src))
        step = np.zeros(len(cells))
        has_pred = pred >= 0
        step[has_pred] = np.linalg.norm(cells[has_pred] - cells[pred[has_pred]], axis=1) * res * factor
        cross_fine = win.crop(world.terrain) == int(Terrain.CROSSWALK)
        if factor > 1:
            padded = np.zeros((coarse.shape[0] * factor, coarse.shape[1] * factor), dtype=bool)
            padded[: cross_fine.shape[0], : cross_fine.shape[1]] = cross_fine
            cross_fine = padded.reshape(coarse.shape[0], factor, coarse.shape[1], factor).any(axis=(1, 3))
        length, crosses = _ancestor_sums(pred, step, cross_fine[cells[:, 0], cells[:, 1]])
        goal_nodes = np.full(len(cand), -1)
        goal_nodes[in_win] = node_of[rel[in_win, 0], rel[in_win, 1]]
        reached = (goal_nodes >= 0) & np.isfinite(dist[np.maximum(goal_nodes, 0)])
        ok = reached & (length[np.maximum(goal_nodes, 0)] >= lo) & (length[np.maximum(goal_nodes, 0)] <= hi)
        choices = np.flatnonzero(ok)
        if prefer_crossing:
            crossing = choices[crosses[goal_nodes[choices]]]
            if len(crossing):
                choices = crossing
        for _ in range(3):  # a few goals per start before drawing a new start
            tries += 1
            if len(choices) == 0:
                break
            pick = int(rng.integers(len(choices)))
            goal = cand[choices[pick]]
            choices = np.delete(choices, pick)
            try:
                path = plan_expert_path(world, start, goal)
            except ValueError:
                continue
            if lo <= path.length_m <= hi:
                return start.copy(), goal.copy()
            if tries >= max_tries:
                break
    raise ValueError(
        f"sample_route: no route with expert length in [{lo}, {hi}] m found in {max_tries} draws "
        f"on world {world.name!r} ({len(cand)} candidate points)"
    )
