"""The local planner: constant-curvature arcs scored on the cost map (the paper's 31-arc DWA).

Each control tick the robot considers ``num_arcs`` arcs from its current pose, evenly spaced in
curvature over ``±max_curvature_m_inv`` (an odd count, so the straight arc is one of them), and
takes the cheapest feasible one (reference §6.5, graph_navigation's ``AckermannSampler``
and ``DeepCostMapEvaluator``):

- **Poses** (ego frame: x forward, y left; κ > 0 turns left), closed form at arc length s:
  ``x = sin(κs)/κ``, ``y = (1 − cos κs)/κ``, ``θ = κs``; written as ``x = s·sinc(κs/π)`` and
  ``y = (κs²/2)·sinc²(κs/2π)`` (numpy's normalised sinc), which is exact and smooth through κ = 0.
- **Length**: ``min(length_m, max_turn_rad/|κ|)``: every arc is 6 m long (about the 6 m carrot
  circle and the 6.4 m costmap crop) unless that would turn by more than a quarter circle, as
  graph_navigation caps its arcs; without the cap the tightest arcs would loop on the spot.
- **Defaults**: 31 arcs, ``max_curvature_m_inv = 1.5`` (turn radius 0.67 m; the stored
  CREStE-style graph_navigation config; its HEAD config uses 2.5), 30 samples per arc at
  ``s = L·k/30, k = 1..30`` (the shared start pose s = 0 carries no information and is left out).
- **Path cost**: the cost map is sampled **bilinearly** between cell centres (clamped at the
  border; samples outside the grid read ``unknown_cost`` = 1, like the runtime's 255 = unknown),
  and the samples are averaged with weights ``discount ** s`` (graph_navigation's 0.95 per metre of
  arc travelled). The weighted *mean* (``normalise=True``, the default) keeps the path cost in
  [0, 1] for arcs of every length; the plain discounted sum is available with ``normalise=False``.
- **Goal cost**: ``goal_weight × ‖arc end − carrot‖`` (metres).
- **Feasibility**: one geometric check shared by all arcs: an arc is infeasible when any of its
  samples lies within ``footprint_radius_m`` of (the square of) a lethal cell. Infeasible arcs
  score ``+inf``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from creste_lab.geometry import BevGrid

__all__ = ["ArcPlannerConfig", "ArcScores", "ArcSet", "choose_arc", "make_arcs", "score_arcs", "score_arcs_reference"]


@dataclass(frozen=True)
class ArcPlannerConfig:
    """The local planner's arcs and scoring weights."""

    num_arcs: int = 31
    """Number of arcs (odd keeps the straight arc in the set)."""
    max_curvature_m_inv: float = 1.5
    """Largest |curvature| (1/turn radius), 1/m; arcs are evenly spaced over ±this."""
    length_m: float = 6.0
    """Arc length (planning horizon), metres."""
    max_turn_rad: float = math.pi / 2
    """Largest heading change along an arc; tighter arcs are shortened to ``max_turn_rad/|κ|``."""
    samples: int = 30
    """Poses sampled per arc (evenly in arc length, the end included, the start excluded)."""
    discount: float = 0.95
    """Per-metre discount of the cost along an arc, in (0, 1]."""
    goal_weight: float = 0.02
    """Weight of the arc-end-to-carrot distance, 1/m. With the path cost a discounted *mean* in [0, 1]
    and arc ends 0–12 m from the 6 m carrot, 0.02 keeps the goal term at about a tenth of the cost's
    range (the paper's "goal ≈ 1/10 of the learned cost"); at 0.1 the goal term decided, and the true
    cost hardly beat geometry alone (``docs/benchmark.md``, section 3)."""
    footprint_radius_m: float = 0.36
    """Radius of the circle bounding the robot, metres. The default is :class:`~creste_lab.config.RigConfig`'s (the
    circle around its 0.55 × 0.45 m box); a planner built for a pipeline takes its rig's
    (:func:`~creste_lab.planning.navigator.navigator_for_rig`)."""
    unknown_cost: float = 1.0
    """Cost read by samples outside the cost map."""

    def __post_init__(self) -> None:
        if self.num_arcs < 1 or self.samples < 1:
            raise ValueError(
                f"ArcPlannerConfig: need num_arcs >= 1 and samples >= 1, got {self.num_arcs}, {self.samples}"
            )
        if self.max_curvature_m_inv < 0 or not self.length_m > 0 or not self.max_turn_rad > 0:
            raise ValueError("ArcPlannerConfig: need max_curvature_m_inv >= 0, length_m > 0 and max_turn_rad > 0")
        if not 0 < self.discount <= 1:
            raise ValueError(f"ArcPlannerConfig.discount must be in (0, 1], got {self.discount}")
        if self.goal_weight < 0 or self.footprint_radius_m < 0:
            raise ValueError("ArcPlannerConfig: goal_weight and footprint_radius_m must be >= 0")
        if not 0 <= self.unknown_cost <= 1:
            raise ValueError(f"ArcPlannerConfig.unknown_cost must be in [0, 1], got {self.unknown_cost}")


_D = ArcPlannerConfig()


@dataclass(frozen=True, eq=False)
class ArcSet:
    """A fan of constant-curvature arcs from the ego origin (x forward, y left)."""

    curvature_m_inv: np.ndarray
    """(N,) float64 signed curvature of each arc, 1/m (> 0 turns left)."""
    length_m: np.ndarray
    """(N,) float64 length of each arc, metres."""
    s_m: np.ndarray
    """(N, S) float64 arc length of each sample, metres."""
    poses: np.ndarray
    """(N, S, 3) float64 sampled poses (x_m, y_m, theta_rad) in the ego frame."""

    def __post_init__(self) -> None:
        n = len(self.curvature_m_inv)
        if np.shape(self.length_m) != (n,) or np.ndim(self.s_m) != 2 or len(self.s_m) != n:
            raise ValueError("ArcSet: curvature_m_inv (N,), length_m (N,) and s_m (N, S) must agree")
        if np.shape(self.poses) != np.shape(self.s_m) + (3,):
            raise ValueError(f"ArcSet.poses: expected shape {np.shape(self.s_m) + (3,)}, got {np.shape(self.poses)}")

    def __len__(self) -> int:
        return len(self.curvature_m_inv)

    @property
    def xy_m(self) -> np.ndarray:
        """(N, S, 2) sampled positions."""
        return self.poses[..., :2]

    @property
    def end_poses(self) -> np.ndarray:
        """(N, 3) pose at the end of each arc."""
        return self.poses[:, -1]

    @property
    def straight_index(self) -> int:
        """Index of the arc with the smallest |curvature|."""
        return int(np.argmin(np.abs(self.curvature_m_inv)))

    @staticmethod
    def pose_at(curvature_m_inv: np.ndarray, s_m: np.ndarray) -> np.ndarray:
        """Closed-form constant-curvature pose (..., 3) = (x, y, θ) after arc length ``s_m`` (broadcast).

        Example:
            >>> ArcSet.pose_at(np.array(0.0), np.array(2.0)).tolist()
            [2.0, 0.0, 0.0]
            >>> np.round(ArcSet.pose_at(np.array(1.0), np.array(np.pi / 2)), 12).tolist()
            [1.0, 1.0, 1.570796326795]
        """
        k, s = np.broadcast_arrays(np.asarray(curvature_m_inv, np.float64), np.asarray(s_m, np.float64))
        ks = k * s
        x = s * np.sinc(ks / np.pi)  # sin(κs)/κ
        y = 0.5 * k * s * s * np.sinc(ks / (2 * np.pi)) ** 2  # (1 − cos κs)/κ = 2 sin²(κs/2)/κ
        return np.stack([x, y, ks], -1)


def make_arcs(config: ArcPlannerConfig = _D) -> ArcSet:
    """Build the arc fan of a config (defaults: 31 arcs over ±1.5 m⁻¹, 6 m, 30 samples).

    Example:
        >>> a = make_arcs()
        >>> len(a), a.poses.shape, float(a.curvature_m_inv[a.straight_index])
        (31, (31, 30, 3), 0.0)
    """
    n = config.num_arcs
    k = config.max_curvature_m_inv * np.linspace(-1.0, 1.0, n) if n > 1 else np.zeros(1)
    k = 0.5 * (k - k[::-1])  # exactly mirror-symmetric, and exactly 0 in the middle of an odd fan
    with np.errstate(divide="ignore"):
        length = np.minimum(config.length_m, config.max_turn_rad / np.abs(k))
    s = length[:, None] * np.arange(1, config.samples + 1)[None, :] / config.samples
    return ArcSet(k, length, s, ArcSet.pose_at(k[:, None], s))


@dataclass(frozen=True, eq=False)
class ArcScores:
    """Per-arc scores of one planning step (lower is better)."""

    total: np.ndarray
    """(N,) ``path_cost + goal_cost`` (+ the free-path term when truncating), ``+inf`` for infeasible arcs."""
    path_cost: np.ndarray
    """(N,) discounted cost along the arc (in [0, 1] when normalised)."""
    goal_cost: np.ndarray
    """(N,) ``goal_weight × ‖arc end − carrot‖``."""
    feasible: np.ndarray
    """(N,) bool: no sample within the footprint radius of a lethal cell (with ``truncate_at_lethal``:
    the free part of the arc is at least ``min_free_length_m`` long)."""
    free_length_m: np.ndarray | None = None
    """(N,) length of each arc before its first sample within the footprint radius of a lethal cell
    (the whole length when none is); ``None`` from :func:`score_arcs_reference`."""

    @property
    def best(self) -> int | None:
        """Index of the best feasible arc, ``None`` if none is feasible."""
        return choose_arc(self)


def _check_inputs(cost_map: np.ndarray, grid: BevGrid, carrot_xy: np.ndarray, lethal: np.ndarray | None):
    cost = np.asarray(cost_map)
    if cost.shape != grid.shape:
        raise ValueError(f"score_arcs: cost_map must have the grid's shape {grid.shape}, got {cost.shape}")
    if not np.issubdtype(cost.dtype, np.floating):
        raise TypeError(f"score_arcs: cost_map must be a float array in [0, 1], got dtype {cost.dtype}")
    lo, hi = float(cost.min()), float(cost.max())
    if not (0.0 <= lo and hi <= 1.0):  # also rejects NaN
        raise ValueError(f"score_arcs: cost_map values must lie in [0, 1] (normalised cost), got [{lo}, {hi}]")
    c = np.asarray(carrot_xy, np.float64)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise ValueError(f"score_arcs: carrot_xy must be a finite (2,) ego-frame point, got {c!r}")
    if lethal is not None:
        lethal = np.asarray(lethal)
        if lethal.shape != grid.shape or lethal.dtype != np.bool_:
            raise ValueError(
                f"score_arcs: lethal must be a bool mask of shape {grid.shape}, got {lethal.dtype} {lethal.shape}"
            )
    return cost, c, lethal


def _lethal_hits(rc: np.ndarray, lethal: np.ndarray, grid: BevGrid, radius_m: float) -> np.ndarray:
    """(P,) whether each continuous (row, col) point is within ``radius_m`` of a lethal cell's square."""
    hit = np.zeros(len(rc), bool)
    if not lethal.any():
        return hit
    # Cells whose square a point can touch within radius_m lie within ±k of the point's own cell
    # (the −1 side needs the +1 when the point sits exactly on a cell edge).
    k = math.floor(radius_m / grid.resolution_m) + 1
    # Only the window of cells the samples can reach matters (the arcs cover a fraction of the map).
    lo = np.maximum(np.floor(rc.min(0)).astype(np.int64) - k, 0)
    hi = np.minimum(np.floor(rc.max(0)).astype(np.int64) + k + 1, lethal.shape)
    if np.any(lo >= hi):
        return hit
    lethal = lethal[lo[0] : hi[0], lo[1] : hi[1]]
    if not lethal.any():
        return hit
    rc = rc - lo
    H, W = lethal.shape
    base = np.floor(rc).astype(np.int64)
    # Pre-filter: `near[i + k, j + k]` says whether any lethal cell lies in rows i±k, cols j±k
    # (a separable box dilation by shifted ORs, over the grid extended by k on every side).
    pad = np.pad(lethal, 2 * k)
    rows = np.zeros((H + 2 * k, W + 4 * k), bool)
    for d in range(2 * k + 1):
        rows |= pad[d : d + H + 2 * k]
    near = np.zeros((H + 2 * k, W + 2 * k), bool)
    for d in range(2 * k + 1):
        near |= rows[:, d : d + W + 2 * k]
    bi, bj = base[:, 0] + k, base[:, 1] + k
    ok = (bi >= 0) & (bi < H + 2 * k) & (bj >= 0) & (bj < W + 2 * k)
    idx = np.nonzero(ok)[0]
    idx = idx[near[bi[idx], bj[idx]]]
    if len(idx) == 0:
        return hit
    # Exact test: squared distance from the point to each neighbouring cell's square is separable,
    # gap_row² + gap_col²; look the cells up in the padded mask (always in range there).
    r = np.arange(-k, k + 1)
    cr = base[idx, 0, None] + r  # (P', 2k+1) neighbouring rows
    cc = base[idx, 1, None] + r
    gr = np.maximum(np.maximum(cr - rc[idx, 0, None], rc[idx, 0, None] - (cr + 1)), 0.0) * grid.resolution_m
    gc = np.maximum(np.maximum(cc - rc[idx, 1, None], rc[idx, 1, None] - (cc + 1)), 0.0) * grid.resolution_m
    close = (gr * gr)[:, :, None] + (gc * gc)[:, None, :] <= radius_m * radius_m  # (P', 2k+1, 2k+1)
    flat = (cr + 2 * k)[:, :, None] * pad.shape[1] + (cc + 2 * k)[:, None, :]
    hit[idx] = np.any(close & pad.ravel()[flat], axis=(1, 2))
    return hit


def _bilinear(cost: np.ndarray, rc: np.ndarray, unknown: float) -> np.ndarray:
    """Sample ``cost`` at continuous (row, col) points, bilinear between cell centres (edge-clamped)."""
    H, W = cost.shape
    q = rc - 0.5  # cell centres at integer coordinates
    f = np.floor(q)
    fr, fc = (q - f).T
    i0 = f.astype(np.int64)
    r0, r1 = np.clip(i0[:, 0], 0, H - 1), np.clip(i0[:, 0] + 1, 0, H - 1)
    c0, c1 = np.clip(i0[:, 1], 0, W - 1), np.clip(i0[:, 1] + 1, 0, W - 1)
    flat = cost.ravel()
    top = flat[r0 * W + c0] * (1 - fc) + flat[r0 * W + c1] * fc
    bottom = flat[r1 * W + c0] * (1 - fc) + flat[r1 * W + c1] * fc
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < H) & (rc[:, 1] >= 0) & (rc[:, 1] < W)
    return np.where(inside, top + (bottom - top) * fr, unknown)


def _weights(config: ArcPlannerConfig | None, discount: float | None, goal_weight: float | None,
             footprint_radius_m: float | None, unknown_cost: float | None) -> tuple[float, float, float, float]:
    """The scoring weights: each given one, else ``config``'s (else the defaults')."""
    c = config or _D
    return (c.discount if discount is None else discount, c.goal_weight if goal_weight is None else goal_weight,
            c.footprint_radius_m if footprint_radius_m is None else footprint_radius_m,
            c.unknown_cost if unknown_cost is None else unknown_cost)  # fmt: skip


def score_arcs(
    cost_map: np.ndarray,
    arcs: ArcSet,
    grid: BevGrid,
    carrot_xy: np.ndarray,
    *,
    discount: float | None = None,
    goal_weight: float | None = None,
    lethal: np.ndarray | None = None,
    footprint_radius_m: float | None = None,
    unknown_cost: float | None = None,
    normalise: bool = True,
    truncate_at_lethal: bool = False,
    min_free_length_m: float = 0.5,
    free_path_weight: float = 0.0,
    config: ArcPlannerConfig | None = None,
) -> ArcScores:
    """Score every arc on a cost map (vectorised over arcs and samples; rules in the module docstring).

    ``path_cost_n = Σ_k γ^{s_nk} c(p_nk) / Σ_k γ^{s_nk}`` (or without the denominator when
    ``normalise=False``), ``goal_cost_n = w_goal ‖p_n,end − carrot‖``, total = their sum, ``+inf``
    where infeasible.

    With ``truncate_at_lethal`` an arc is instead cut at its first sample near a lethal cell (the
    *free path* of graph_navigation's DWA): its path cost averages the samples before the cut, its goal
    cost is measured from the last free sample, it is feasible when the free part is at least
    ``min_free_length_m`` long, and ``free_path_weight × (1 − free / length)`` is added to its total
    (graph_navigation weighs the normalised free path length by 0.2). The speed controller then stops
    at the end of the free part (:attr:`ArcScores.free_length_m`).

    Args:
        cost_map: (H, W) float cost in [0, 1] on ``grid`` (0 = free, 1 = worst).
        arcs: the arc fan (:func:`make_arcs`).
        grid: the cost map's ego-frame grid (the only metres ↔ cells converter).
        carrot_xy: (2,) ego-frame carrot (:func:`~creste_lab.planning.global_planner.carrot`), metres.
        discount: per-metre discount γ in (0, 1] (default: ``config``'s).
        goal_weight: weight of the end-to-carrot distance, 1/m (default: ``config``'s).
        lethal: optional (H, W) bool mask of cells the robot must not touch.
        footprint_radius_m: robot radius for the lethal check, metres (default: ``config``'s).
        unknown_cost: cost of samples outside the grid, in [0, 1] (default: ``config``'s).
        normalise: divide the discounted sum by the sum of the discount weights.
        truncate_at_lethal: cut arcs at their first lethal contact instead of rejecting them.
        min_free_length_m: shortest free part of a feasible truncated arc, metres.
        free_path_weight: weight of the normalised lost length of a truncated arc.
        config: the planner settings the four weights above default to (default: ``ArcPlannerConfig()``).

    Returns:
        :class:`ArcScores`.

    Raises:
        ValueError: on a cost map of the wrong shape or with values outside [0, 1] (or NaN), a bad
            carrot, a lethal mask that is not a bool array of the grid's shape, or bad weights.
        TypeError: on a non-float cost map.
    """
    cost, c, lethal = _check_inputs(cost_map, grid, carrot_xy, lethal)
    discount, goal_weight, footprint_radius_m, unknown_cost = _weights(config, discount, goal_weight, footprint_radius_m,
                                                                       unknown_cost)  # fmt: skip
    if not 0 < discount <= 1 or goal_weight < 0 or footprint_radius_m < 0 or not 0 <= unknown_cost <= 1:
        raise ValueError(
            "score_arcs: need 0 < discount <= 1, goal_weight >= 0, footprint_radius_m >= 0, unknown_cost in [0, 1]"
        )
    N, S = arcs.s_m.shape
    xy = arcs.poses[..., :2].reshape(-1, 2)
    rc = grid.world_to_cell(xy)
    vals = _bilinear(cost, rc, unknown_cost).reshape(N, S)
    w = discount**arcs.s_m
    path = (vals * w).sum(1)
    if normalise:
        path = path / w.sum(1)
    end = arcs.poses[:, -1, :2]
    goal = goal_weight * np.hypot(end[:, 0] - c[0], end[:, 1] - c[1])
    free = arcs.length_m.copy()
    extra = 0.0
    if lethal is None:
        feasible = np.ones(N, bool)
    else:
        hits = _lethal_hits(rc, lethal, grid, footprint_radius_m).reshape(N, S)
        any_hit = hits.any(1)
        first = np.where(any_hit, hits.argmax(1), S)  # samples [0, first) are free
        free = np.where(first > 0, arcs.s_m[np.arange(N), np.maximum(first - 1, 0)], 0.0)
        if not truncate_at_lethal:
            feasible = np.logical_not(any_hit)
        else:
            feasible = (first > 0) & (free >= min_free_length_m - 1e-9)
            cut = np.flatnonzero(any_hit & (first > 0))
            if len(cut):
                keep = np.arange(S)[None, :] < first[cut, None]
                wk = w[cut] * keep
                path[cut] = (vals[cut] * wk).sum(1) / (wk.sum(1) if normalise else 1.0)
                e = arcs.poses[cut, first[cut] - 1, :2]
                goal[cut] = goal_weight * np.hypot(e[:, 0] - c[0], e[:, 1] - c[1])
            extra = free_path_weight * (1.0 - free / arcs.length_m)
    total = np.where(feasible, path + goal + extra, np.inf)
    return ArcScores(total, path, goal, feasible, free)


def score_arcs_reference(
    cost_map: np.ndarray,
    arcs: ArcSet,
    grid: BevGrid,
    carrot_xy: np.ndarray,
    *,
    discount: float | None = None,
    goal_weight: float | None = None,
    lethal: np.ndarray | None = None,
    footprint_radius_m: float | None = None,
    unknown_cost: float | None = None,
    normalise: bool = True,
    config: ArcPlannerConfig | None = None,
) -> ArcScores:
    """Slow, loop-based :func:`score_arcs` (same contract), kept to test the fast one against."""
    cost, c, lethal = _check_inputs(cost_map, grid, carrot_xy, lethal)
    discount, goal_weight, footprint_radius_m, unknown_cost = _weights(config, discount, goal_weight, footprint_radius_m,
                                                                       unknown_cost)  # fmt: skip
    H, W = grid.shape
    res = grid.resolution_m
    lethal_xy = grid.cell_to_world(np.argwhere(lethal)) if lethal is not None else np.zeros((0, 2))
    N, S = arcs.s_m.shape
    path, goal, feas = np.zeros(N), np.zeros(N), np.ones(N, bool)
    for n in range(N):
        num = den = 0.0
        for k in range(S):
            x, y = arcs.poses[n, k, :2]
            r, col = grid.world_to_cell(np.array([x, y]))
            if 0 <= r < H and 0 <= col < W:
                qr, qc = r - 0.5, col - 0.5
                r0, c0 = math.floor(qr), math.floor(qc)
                v = 0.0
                for dr, dc, wgt in ((0, 0, (1 - (qr - r0)) * (1 - (qc - c0))), (0, 1, (1 - (qr - r0)) * (qc - c0)),
                                    (1, 0, (qr - r0) * (1 - (qc - c0))), (1, 1, (qr - r0) * (qc - c0))):  # fmt: skip
                    v += wgt * cost[min(max(r0 + dr, 0), H - 1), min(max(c0 + dc, 0), W - 1)]
            else:
                v = unknown_cost
            wk = discount ** arcs.s_m[n, k]
            num, den = num + wk * v, den + wk
            for cx, cy in lethal_xy:  # distance from the sample to the lethal cell's square
                gx = max(abs(x - cx) - res / 2, 0.0)
                gy = max(abs(y - cy) - res / 2, 0.0)
                if gx * gx + gy * gy <= footprint_radius_m**2:
                    feas[n] = False
        path[n] = num / den if normalise else num
        ex, ey = arcs.poses[n, -1, :2]
        goal[n] = goal_weight * math.hypot(ex - c[0], ey - c[1])
    return ArcScores(np.where(feas, path + goal, np.inf), path, goal, feas)


def choose_arc(scores: ArcScores) -> int | None:
    """Index of the lowest-total feasible arc (ties: the first), or ``None`` when every arc is infeasible."""
    if not np.any(scores.feasible):
        return None
    return int(np.argmin(scores.total))
