"""Expert demonstrations on the reward grid: windows of expert drives, and their visitations.

Where the drives come from is not this module's business: a recorded sequence's own poses
(:func:`sequence_demo_set`, the robot driven by its operator), or the embedded world's planned expert routes
(``build_demo_set`` of the ``sim.demos`` module). Either way:

1. :func:`select_windows` cuts 50-pose windows every 10 frames and filters them as the reference's
   ``build_splits.filter_by_poses`` (reference §1.4): enough poses left, the robot ends in front of
   where it started, start-to-end displacement ≥ ``min_distance_m``; the symmetric Hausdorff
   distance to the straight chord is kept as the window's *deviation* (curvature).
2. Each window is expressed in the ego frame of its first pose (reference §1.5) and rasterised onto
   the reward grid (:func:`rasterise_path`); the expert's goal is its last in-grid pose.

Rasterisation: the polyline is densified to ``0.25`` cell and each sample is binned into its cell.
``weighting="binary"`` (default, as the reference's ρ_E, §4.5) marks every touched cell with 1 —
a path mask; ``"time"`` spreads the duration of every pose interval uniformly over its samples, so
a cell's value is the time spent in it (seconds) and a robot that slows down or waits weighs more.
The loss normalises either to sum 1.

Where the path leaves the grid: poses just behind the grid's bottom edge (the robot's own position,
x ∈ (−res, 0]) are clamped into the last row as the reference clamps to row 63; the path is cut at the
first pose outside the grid after that (:func:`in_grid_prefix`). A trajectory with no pose on the grid
raises ``ValueError``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.spatial.distance import directed_hausdorff
from torch import Tensor

from creste_lab.geometry import BevGrid, ego_to_world, world_to_ego
from creste_lab.reward.bev_inputs import world_bev_cost, world_bev_features
from creste_lab.reward.config import DemoConfig, RewardGridSpec

if TYPE_CHECKING:  # presets.py imports creste_lab.reward.config, as this package does
    from creste_lab.presets import PresetConfig

__all__ = [
    "sequence_demo_set",
    "concat_demo_sets",
    "DemoWindow",
    "DemoSet",
    "chord_hausdorff_m",
    "select_windows",
    "window_ego_xy",
    "ego_to_world",
    "in_grid_prefix",
    "path_cells",
    "rasterise_path",
    "balanced_resample",
]

logger = logging.getLogger(__name__)


def chord_hausdorff_m(xy: np.ndarray) -> float:
    """Symmetric Hausdorff distance between a path and the straight segment from its start to its end.

    Both are sampled with ``len(xy)`` points, as the reference's ``filter_by_poses`` (§1.4).

    Example:
        >>> chord_hausdorff_m(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]]))
        1.0
    """
    xy = np.asarray(xy, dtype=np.float64)
    chord = np.linspace(xy[0], xy[-1], len(xy))
    return float(max(directed_hausdorff(xy, chord)[0], directed_hausdorff(chord, xy)[0]))


def window_ego_xy(poses_xyyaw: np.ndarray, start: int, count: int) -> np.ndarray:
    """(count, 2) positions of poses ``start…start+count−1`` in the ego frame of pose ``start``.

    Indices past the end are clamped to the last pose (as the reference, §1.5).
    """
    poses = np.asarray(poses_xyyaw, dtype=np.float64)
    idx = np.minimum(np.arange(start, start + count), len(poses) - 1)
    return world_to_ego(poses[start], poses[idx, :2])


def select_windows(poses_xyyaw: np.ndarray, cfg: DemoConfig) -> list[tuple[int, float]]:
    """Window starts that pass the reference's pose filter, with their chord deviation (§1.4).

    A start ``k`` (every ``cfg.stride_poses``) is kept when ``k + horizon ≤ T``, the last relative
    x ≥ 0 (the robot ends in front), the start-to-end displacement ≥ ``cfg.min_distance_m`` and the
    chord Hausdorff ≥ ``cfg.min_deviation_m``.

    Returns:
        ``[(start, deviation_m), …]``.
    """
    poses = np.asarray(poses_xyyaw, dtype=np.float64)
    H = cfg.horizon_poses
    out = []
    for k in range(0, len(poses) - H + 1, cfg.stride_poses):
        xy = window_ego_xy(poses, k, H)
        if xy[-1, 0] < xy[0, 0] or float(np.linalg.norm(xy[-1] - xy[0])) < cfg.min_distance_m:
            continue
        dev = chord_hausdorff_m(xy)
        if dev < cfg.min_deviation_m:
            continue
        out.append((k, dev))
    return out


def _check_xy(xy: np.ndarray, name: str) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 1:
        raise ValueError(f"{name}: expected a (K >= 1, 2) ego-frame path in metres, got shape {xy.shape}")
    if not np.all(np.isfinite(xy)):
        raise ValueError(f"{name}: the path contains NaN or inf")
    return xy


def path_cells(xy_ego: np.ndarray, grid: BevGrid) -> np.ndarray:
    """(K, 2) continuous (row, col) of ego points, the band just below the grid clamped into its last row."""
    rc = grid.world_to_cell(_check_xy(xy_ego, "path_cells"))
    behind = (rc[:, 0] >= grid.rows) & (rc[:, 0] < grid.rows + 1.0)
    rc[behind, 0] = grid.rows - 1e-6
    return rc


def in_grid_prefix(xy_ego: np.ndarray, grid: BevGrid) -> int:
    """Number of leading poses on the grid (after clamping the robot's own cell, see the module docstring).

    Raises:
        ValueError: if the first pose is off the grid (the trajectory does not start on it).
    """
    rc = path_cells(xy_ego, grid)
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < grid.rows) & (rc[:, 1] >= 0) & (rc[:, 1] < grid.cols)
    if not inside[0]:
        x, y = np.asarray(xy_ego, dtype=np.float64)[0]
        raise ValueError(
            f"trajectory starts off the {grid.rows}x{grid.cols} reward grid at ego ({x:.2f}, {y:.2f}) m "
            f"(grid x in ({grid.x_min_m:.1f}, {grid.x_max_m:.1f}], y in ({grid.y_min_m:.1f}, {grid.y_max_m:.1f}])"
        )
    return int(np.argmin(inside)) if not inside.all() else len(rc)


def _densify(rc: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples every ≤ ``step`` cells along a polyline, and the segment index of each sample."""
    if len(rc) == 1:
        return rc.copy(), np.zeros(1, np.int64)
    seg = np.linalg.norm(np.diff(rc, axis=0), axis=1)
    n = np.maximum(1, np.ceil(seg / step).astype(np.int64))
    pts, ids = [], []
    for i, m in enumerate(n):
        t = np.arange(m)[:, None] / m
        pts.append(rc[i] + t * (rc[i + 1] - rc[i]))
        ids.append(np.full(m, i))
    pts.append(rc[-1:])
    ids.append(np.array([len(rc) - 2]))
    return np.concatenate(pts), np.concatenate(ids)


def rasterise_path(
    xy_ego: np.ndarray,
    grid: BevGrid,
    *,
    weighting: str = "binary",
    timestamps_s: np.ndarray | None = None,
    step_cells: float = 0.25,
    cut_at_exit: bool = True,
) -> Tensor:
    """Rasterise an ego-frame path onto the grid, interpolating between poses.

    Args:
        xy_ego: (K, 2) path in the ego frame, metres.
        grid: the reward grid.
        weighting: ``"binary"`` (touched cells = 1, the reference's ρ_E) or ``"time"`` (seconds per cell).
        timestamps_s: (K,) pose times for ``"time"``; None assumes equal intervals of 1.
        step_cells: densification step, cells.
        cut_at_exit: keep only the leading in-grid part (:func:`in_grid_prefix`); otherwise every
            in-grid sample counts.

    Returns:
        (H, W) float32 visitation (not normalised).

    Raises:
        ValueError: on a malformed path, an unknown weighting, or a path with no pose on the grid.
    """
    if weighting not in ("binary", "time"):
        raise ValueError(f"rasterise_path: weighting must be 'binary' or 'time', got {weighting!r}")
    rc = path_cells(xy_ego, grid)
    t = np.arange(len(rc), dtype=np.float64) if timestamps_s is None else np.asarray(timestamps_s, np.float64)
    if t.shape != (len(rc),):
        raise ValueError(f"rasterise_path: timestamps_s must be ({len(rc)},), got {t.shape}")
    if cut_at_exit:
        n = in_grid_prefix(xy_ego, grid)
        rc, t = rc[:n], t[:n]
    pts, seg = _densify(rc, step_cells)
    ij = np.floor(pts).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < grid.rows) & (ij[:, 1] >= 0) & (ij[:, 1] < grid.cols)
    if not ok.any():
        raise ValueError(f"rasterise_path: no point of the path lies on the {grid.rows}x{grid.cols} grid")
    out = np.zeros(grid.shape, np.float64)
    if weighting == "binary":
        out[ij[ok, 0], ij[ok, 1]] = 1.0
    else:
        if len(rc) == 1:
            w = np.ones(1)
        else:
            dt = np.diff(t)
            counts = np.bincount(seg[:-1], minlength=len(dt)).astype(np.float64)
            w = np.append(dt[seg[:-1]] / np.maximum(counts[seg[:-1]], 1), 0.0)
        np.add.at(out, (ij[ok, 0], ij[ok, 1]), w[ok])
    return torch.from_numpy(out.astype(np.float32))


@dataclass(frozen=True)
class DemoWindow:
    """One expert demonstration: a window of an expert drive, in the ego frame of its first pose."""

    sequence: str
    """Route id, ``"{area}_r{index:03d}"`` (the annotation store's sequence key)."""
    frame: int
    """Index of the window's first pose in the route (the store's frame key)."""
    area: str
    """Area name."""
    pose_xyyaw: np.ndarray
    """(3,) world pose (x, y, yaw) of the first pose: the ego frame."""
    xy_ego: np.ndarray
    """(50, 2) expert positions in the ego frame, metres (all 50, before the in-grid cut)."""
    n_in_grid: int
    """Leading poses on the reward grid; ``xy_ego[:n_in_grid]`` is the supervised path."""
    start_cell: tuple[int, int]
    """(row, col) of the robot on the reward grid (the policy's start state)."""
    goal_cell: tuple[int, int]
    """(row, col) of the last in-grid pose (the absorbing goal)."""
    deviation_m: float
    """Hausdorff distance of the window to its straight chord (§1.4), metres."""

    @property
    def path_ego(self) -> np.ndarray:
        """(n_in_grid, 2) the supervised, in-grid part of the expert path."""
        return self.xy_ego[: self.n_in_grid]


@dataclass(frozen=True)
class DemoSet:
    """A batch-ready set of demonstrations on one reward grid."""

    spec: RewardGridSpec
    """The reward grid derivation."""
    windows: tuple[DemoWindow, ...]
    """N windows."""
    features: Tensor
    """(N, C, H, W) structured BEV inputs (ground truth, :mod:`~creste_lab.reward.bev_inputs`, or the encoder's
    ``y_bev``): float32, or float16 to halve the memory of large encoder sets (training and prediction cast each batch
    to float32)."""
    expert_visits: Tensor
    """(N, H, W) float32 rasterised expert paths (not normalised)."""
    start_cells: Tensor
    """(N, 2) long (row, col) start states."""
    goal_cells: Tensor
    """(N, 2) long (row, col) goal states."""
    cost: Tensor | None = None
    """(N, H, W) float32 hidden operator cost on the grid (+inf lethal) — evaluation only, never trained on; None for
    windows without ground truth (a recorded sequence)."""

    def __post_init__(self) -> None:
        N = len(self.windows)
        H, W = self.spec.grid.shape
        if self.features.ndim != 4 or self.features.shape[0] != N or tuple(self.features.shape[2:]) != (H, W):
            raise ValueError(f"DemoSet.features: expected ({N}, C, {H}, {W}), got {tuple(self.features.shape)}")
        if self.features.dtype not in (torch.float32, torch.float16):
            raise ValueError(f"DemoSet.features: expected float32 or float16, got {self.features.dtype}")
        for name in ("expert_visits", "cost"):
            if (name == "expert_visits" or self.cost is not None) and tuple(getattr(self, name).shape) != (N, H, W):
                raise ValueError(f"DemoSet.{name}: expected ({N}, {H}, {W}), got {tuple(getattr(self, name).shape)}")
        for name in ("start_cells", "goal_cells"):
            if tuple(getattr(self, name).shape) != (N, 2):
                raise ValueError(f"DemoSet.{name}: expected ({N}, 2), got {tuple(getattr(self, name).shape)}")

    def __len__(self) -> int:
        return len(self.windows)

    @property
    def grid(self) -> BevGrid:
        """The reward grid."""
        return self.spec.grid

    def subset(self, idx: Sequence[int]) -> DemoSet:
        """The windows at ``idx`` (a list of indices; repeats allowed)."""
        i = torch.as_tensor(list(idx), dtype=torch.long)
        return DemoSet(self.spec, tuple(self.windows[k] for k in i.tolist()), self.features[i],
                       self.expert_visits[i], self.start_cells[i], self.goal_cells[i],
                       None if self.cost is None else self.cost[i])  # fmt: skip

    def require_cost(self, who: str) -> Tensor:
        """The hidden cost, or a ``ValueError`` naming ``who`` when these windows have no ground truth."""
        if self.cost is None:
            raise ValueError(f"{who}: these windows have no hidden cost (their sequences have no ground truth, "
                             "e.g. a recorded drive); score them on a generated sequence or the embedded world")
        return self.cost

    def key(self, k: int) -> tuple[str, int]:
        """The (sequence, frame) key of window k."""
        return (self.windows[k].sequence, self.windows[k].frame)


def _cell(grid: BevGrid, rc: np.ndarray) -> tuple[int, int]:
    r = int(np.clip(np.floor(rc[0]), 0, grid.rows - 1))
    c = int(np.clip(np.floor(rc[1]), 0, grid.cols - 1))
    return (r, c)


def make_window(sequence: str, area: str, poses: np.ndarray, start: int, deviation_m: float, cfg: DemoConfig,
                grid: BevGrid) -> DemoWindow | None:  # fmt: skip
    """One :class:`DemoWindow` (None when its in-grid part is a single cell)."""
    xy = window_ego_xy(poses, start, cfg.horizon_poses)
    n = in_grid_prefix(xy, grid)
    rc = path_cells(xy[:n], grid)
    s_cell = _cell(grid, grid.world_to_cell(np.zeros(2)))
    g_cell = _cell(grid, rc[-1])
    if g_cell == s_cell:
        return None
    pose = np.array(poses[start], dtype=np.float64)
    return DemoWindow(sequence, int(start), area, pose, xy, n, s_cell, g_cell, float(deviation_m))


def balanced_resample(deviations_m: np.ndarray, rng: np.random.Generator, *, bins: int = 20) -> np.ndarray:
    """Indices oversampling rare curvatures, as the reference's ``balanced_infos_resampling`` (§1.4).

    Deviations are binned into ``bins`` bins of ``linspace(min, max, bins)``; a bin holding a fraction
    f of the samples gets ``int(n_bin · ((1/bins)/(f + 1e−3) − 1))`` extra draws with replacement.

    Returns:
        (M,) int64 indices, every original index once plus the extra draws.
    """
    d = np.asarray(deviations_m, dtype=np.float64)
    idx = [np.arange(len(d))]
    if len(d) == 0 or np.ptp(d) == 0:
        return idx[0]
    edges = np.linspace(d.min(), d.max(), bins)
    which = np.clip(np.digitize(d, edges) - 1, 0, bins - 1)
    for b in range(bins):
        members = np.flatnonzero(which == b)
        if len(members) == 0:
            continue
        f = len(members) / len(d)
        extra = int(len(members) * ((1.0 / bins) / (f + 1e-3) - 1.0))
        if extra > 0:
            idx.append(rng.choice(members, size=extra, replace=True))
    return np.concatenate(idx)


def sequence_demo_set(root: str | Path, sequence: str, *, preset: str | PresetConfig = "lab",
                      frames: Sequence[int] | None = None, every: int = 5,
                      features: Callable[[DemoWindow], Tensor] | None = None) -> DemoSet:  # fmt: skip
    """Expert windows starting at ``frames`` (default: every ``every``-th frame) of a recorded or generated sequence.

    The expert of a window is the recorded drive itself: the robot's poses (``poses/dense``), as its operator drove
    it (the generator drives its planned expert path). Its inputs are ``features(window)`` — e.g. the perceptual
    encoder's ``y_bev`` of the window's first frame, cut to the reward grid (:func:`~creste_lab.runtime.weights.\
encoder_window_features`) — or, by default, the ground-truth structured BEV of the sequence's world crop.

    Ground truth (``sim_gt/``, :func:`~creste_lab.data.groundtruth.has_ground_truth`) is optional: without it the
    windows have no hidden cost (``cost`` is None; training does not need it) and ``features`` must be given.
    ``preset`` (a name or a :class:`~creste_lab.presets.PresetConfig`) gives the reward grid (its ``pipeline.bev``)
    and the window settings (its ``reward.demos``, quick under ``CRESTE_LAB_FAST``).

    Returns:
        A :class:`DemoSet` whose keys are ``(sequence, frame)`` (as the inspector stores annotations).

    Raises:
        ValueError: no usable window, or neither ``features`` nor ground truth.
    """
    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.groundtruth import has_ground_truth, load_ground_truth
    from creste_lab.presets import preset_config
    from creste_lab.reward.config import get_reward_preset, reward_grid

    tree = preset_config(preset)
    ds = CodaDataset(root)
    gt = load_ground_truth(root, sequence) if has_ground_truth(root, sequence) else None
    if gt is None and features is None:
        raise ValueError(f"sequence_demo_set: {root}/{sequence} has no ground truth (sim_gt/{sequence}), so its "
                         "windows need features=... (e.g. the encoder's y_bev, runtime.weights.encoder_window_features)")
    traj = ds.poses(sequence)
    poses = np.c_[traj.xyz_m[:, :2], traj.yaw_rad]
    spec = reward_grid(tree.pipeline.bev)
    cfg = get_reward_preset(tree).demos
    starts = list(frames) if frames is not None else list(range(0, len(poses), every))
    windows = []
    for k in starts:
        dev = chord_hausdorff_m(window_ego_xy(poses, k, cfg.horizon_poses))
        w = make_window(sequence, ds.meta(sequence).get("area", "?"), poses, k, dev, cfg, spec.grid)
        if w is not None:
            windows.append(w)
    if not windows:
        raise ValueError(f"sequence_demo_set: no usable expert window in {root}/{sequence} at frames {starts}")
    make: Callable[[DemoWindow], Tensor]
    if features is not None:
        make = features
    elif gt is not None:
        crop = gt.world
        make = lambda w: world_bev_features(crop, w.pose_xyyaw, spec.grid)
    else:  # ruled out on entry, before any sensor file is read
        raise ValueError(f"sequence_demo_set: {root}/{sequence} needs features=... or ground truth (sim_gt/{sequence})")
    feats = torch.stack([_feature_tensor(make(w)) for w in windows])
    visits = torch.stack([rasterise_path(w.xy_ego, spec.grid, weighting="binary") for w in windows])
    cost = None if gt is None else torch.stack([torch.from_numpy(world_bev_cost(gt.world, w.pose_xyyaw, spec.grid))
                                                for w in windows])  # fmt: skip
    return DemoSet(spec, tuple(windows), feats, visits, torch.tensor([w.start_cell for w in windows]),
                   torch.tensor([w.goal_cell for w in windows]), cost)  # fmt: skip


def _feature_tensor(x) -> Tensor:
    """A window's features as float16 when given so (a large encoder set), float32 otherwise."""
    t = torch.as_tensor(x)
    return t if t.dtype == torch.float16 else t.float()


def concat_demo_sets(sets: Sequence[DemoSet]) -> DemoSet:
    """One :class:`DemoSet` of several on the same reward grid (windows in order)."""
    if not sets:
        raise ValueError("concat_demo_sets: no demo sets")
    spec = sets[0].spec
    for d in sets[1:]:
        if d.spec != spec or d.features.shape[1] != sets[0].features.shape[1]:
            raise ValueError("concat_demo_sets: demo sets differ in reward grid or feature channels")
    have_cost = [d.cost is not None for d in sets]
    if any(have_cost) and not all(have_cost):
        raise ValueError("concat_demo_sets: some demo sets have a hidden cost (ground truth) and some do not")
    return DemoSet(spec, tuple(w for d in sets for w in d.windows), torch.cat([d.features for d in sets]),
                   torch.cat([d.expert_visits for d in sets]), torch.cat([d.start_cells for d in sets]),
                   torch.cat([d.goal_cells for d in sets]),
                   torch.cat([d.require_cost("concat_demo_sets") for d in sets]) if all(have_cost) else None)  # fmt: skip
