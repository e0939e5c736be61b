"""Ground-truth structured BEV maps from the embedded world, on the reward grid.

Before an encoder exists (and always for teaching) the reward trains on the world's true maps,
laid out like the encoder's ``y_bev = [static | dynamic | elevation]``:

==========  ========================================================================================
channels    content
==========  ========================================================================================
0 … 13      one-hot static class (:class:`~creste_lab.data.classes.Terrain` ``UNKNOWN`` … ``PARKED_CAR``):
            1 where any world cell of that class lies inside the reward cell (a max-pooled one-hot,
            as the reference max-pools its class logits, reference §4.1)
14          dynamic occupancy (pedestrians, cars); the static raster has none, so 0 unless given
15          elevation min: lowest ground in the cell minus the ground under the robot, metres
16          elevation max: highest solid top in the cell minus the ground under the robot, metres
==========  ========================================================================================

Elevations are clipped to the BEV's z range [−2, 1] m. The maps are computed directly on the
reward grid (:func:`creste_lab.reward.config.reward_grid`): every reward cell is sampled on a k×k
lattice of world cells (k = reward resolution / world resolution), which equals rendering the
preset's BEV at world resolution, max/min-pooling it and keeping the forward half.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from creste_lab.data.classes import DYNAMIC_CLASSES, Terrain
from creste_lab.data.groundtruth import ego_to_world_xy
from creste_lab.geometry import BevGrid, rot_z, se3
from creste_lab.reward.config import RewardGridSpec

__all__ = [
    "STATIC_CLASSES",
    "NUM_GT_CHANNELS",
    "ELEVATION_RANGE_M",
    "pose_matrix",
    "world_bev_features",
    "world_bev_cost",
    "world_bev_terrain",
    "reward_input_from_bev",
]

STATIC_CLASSES: tuple[Terrain, ...] = tuple(t for t in Terrain if t not in DYNAMIC_CLASSES)
"""The 14 static classes, in channel order."""
NUM_GT_CHANNELS = len(STATIC_CLASSES) + 1 + 2
"""C of the ground-truth structured BEV: 14 static + 1 dynamic + 2 elevation = 17."""
ELEVATION_RANGE_M = (-2.0, 1.0)
"""Clip range of the elevation channels (the BEV's z range), metres relative to the robot's ground."""


def pose_matrix(x_m: float, y_m: float, yaw_rad: float) -> np.ndarray:
    """4×4 ``T_world_ego`` of a planar pose (ego x forward, y left).

    Example:
        >>> pose_matrix(1.0, 2.0, 0.0)[:3, 3].tolist()
        [1.0, 2.0, 0.0]
    """
    return se3(rot_z(yaw_rad), (x_m, y_m, 0.0))


def _lattice(world, grid: BevGrid) -> tuple[np.ndarray, int]:
    """(k·k, H, W, 2) ego points of a k×k lattice inside every grid cell, and k."""
    k = max(1, round(grid.resolution_m / world.grid.resolution_m))
    offs = (np.arange(k) + 0.5) / k - 0.5
    centres = grid.cell_centres()
    pts = [centres + np.array([ox, oy]) * grid.resolution_m for ox in offs for oy in offs]
    return np.stack(pts), k


def _sample(world, layer: str, T_world_ego: np.ndarray, pts: np.ndarray, fill: float) -> np.ndarray:
    return world.sample(layer, ego_to_world_xy(T_world_ego, pts), fill=fill)


def world_bev_terrain(world, pose_xyyaw: np.ndarray, grid: BevGrid) -> np.ndarray:
    """(H, W) uint8 terrain class at every reward-cell centre (for pictures and the annotator)."""
    T = pose_matrix(*np.asarray(pose_xyyaw, dtype=np.float64))
    return world.sample("terrain", ego_to_world_xy(T, grid.cell_centres()), fill=0).astype(np.uint8)


def world_bev_features(
    world, pose_xyyaw: np.ndarray, grid: BevGrid, *, dynamic: np.ndarray | None = None
) -> Tensor:
    """The ground-truth structured BEV around a pose, on the reward grid (see the module table).

    Args:
        world: the world (or a ``WorldCrop``, :class:`~creste_lab.data.groundtruth.RasterLayers`): ``grid``, ``terrain``,
            ``ground_m``, ``height_m`` and ``sample`` are read.
        pose_xyyaw: (3,) robot pose ``(x_m, y_m, yaw_rad)`` in the world frame.
        grid: the reward grid (:attr:`RewardGridSpec.grid`).
        dynamic: optional (H, W) bool/float dynamic occupancy on the same grid.

    Returns:
        (17, H, W) float32 tensor.

    Raises:
        ValueError: on a malformed pose or dynamic map.
    """
    pose = np.asarray(pose_xyyaw, dtype=np.float64)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"world_bev_features: pose must be a finite (x, y, yaw), got {pose}")
    T = pose_matrix(*pose)
    pts, _ = _lattice(world, grid)
    terrain = _sample(world, "terrain", T, pts, 0).astype(np.int64)  # (k², H, W); outside → UNKNOWN
    onehot = np.zeros((len(STATIC_CLASSES), grid.rows, grid.cols), np.float32)
    for c, cls in enumerate(STATIC_CLASSES):
        onehot[c] = (terrain == int(cls)).any(0)
    ground0 = float(world.sample("ground_m", pose[None, :2], fill=0.0)[0])
    if not math.isfinite(ground0):
        ground0 = 0.0
    # Outside the world raster the ground is taken as flat at the robot's level (its class is UNKNOWN).
    lo = np.min(_sample(world, "ground_m", T, pts, ground0), axis=0) - ground0
    hi = np.max(_sample(world, "height_m", T, pts, ground0), axis=0) - ground0
    elev = np.clip(np.stack([lo, hi]), *ELEVATION_RANGE_M).astype(np.float32)
    dyn = np.zeros((1, grid.rows, grid.cols), np.float32)
    if dynamic is not None:
        d = np.asarray(dynamic, dtype=np.float32)
        if d.shape != grid.shape:
            raise ValueError(f"world_bev_features: dynamic must be {grid.shape}, got {d.shape}")
        dyn[0] = d
    return torch.from_numpy(np.concatenate([onehot, dyn, elev]))


def world_bev_cost(world, pose_xyyaw: np.ndarray, grid: BevGrid) -> np.ndarray:
    """(H, W) float32 hidden operator cost per metre, the max over each reward cell (+inf lethal).

    For evaluation and the oracle reward only — the learner never sees it.
    """
    pose = np.asarray(pose_xyyaw, dtype=np.float64)
    pts, _ = _lattice(world, grid)
    c = _sample(world, "cost", pose_matrix(*pose), pts, np.inf)
    return np.max(c, axis=0).astype(np.float32)


def reward_input_from_bev(y_bev: Tensor, spec: RewardGridSpec) -> Tensor:
    """Cut the reward input out of a full structured BEV (e.g. the encoder's): forward half, max-pooled.

    Equivalent to the reference's ``max_pool2d(k=2, s=2)`` followed by keeping rows 0..63 (reference §4.1),
    but crops first so only the forward half is pooled.

    Args:
        y_bev: (B, C, rows, cols) on :attr:`RewardGridSpec.bev`.
        spec: the reward grid derivation.

    Returns:
        (B, C, H, W) on :attr:`RewardGridSpec.grid`, detached from ``y_bev``'s graph.

    Raises:
        ValueError: if ``y_bev`` is not on the spec's BEV grid.

    Example:
        >>> from creste_lab.config import get_preset
        >>> from creste_lab.reward.config import reward_grid
        >>> reward_input_from_bev(torch.zeros(1, 40, 256, 256), reward_grid(get_preset("paper").bev)).shape
        torch.Size([1, 40, 64, 128])
    """
    if y_bev.ndim != 4 or tuple(y_bev.shape[-2:]) != spec.bev.shape:
        raise ValueError(f"reward_input_from_bev: expected (B, C, {spec.bev.rows}, {spec.bev.cols}), got {tuple(y_bev.shape)}")
    x = y_bev.detach()[:, :, : spec.grid.rows * spec.pool]
    return F.max_pool2d(x, spec.pool) if spec.pool > 1 else x
