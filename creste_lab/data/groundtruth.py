"""Optional ground truth of a sequence: its maps beside the sensors, and their resampling into the ego BEV.

A generated sequence keeps the embedded world's true rasters around its route and the expert's path in
``sim_gt/{sequence}/`` (written by ``creste-lab sim generate``). They are what label generation and the encoder are
evaluated against, what reward learning trains on before an encoder exists, and what the simulated operator
labels counterfactuals by. A recorded sequence has no such folder (:func:`has_ground_truth`), and every stage runs
without it; only evaluation against the truth needs it. Any source of maps with a ``grid`` and a ``sample`` lookup
(:class:`RasterLayers`: the world itself, or a crop read from disk) works with :func:`bev_layer`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from creste_lab.data.npz import load_npz
from creste_lab.geometry import BevGrid, RasterGrid

__all__ = ["RasterLayers", "WorldCrop", "SequenceGroundTruth", "has_ground_truth", "load_ground_truth", "sample_layer",
           "bev_layer", "ego_to_world_xy", "world_to_ego_xy"]

_LAYERS = ("terrain", "instance", "ground_m", "height_m", "overhang_lo_m", "overhang_hi_m", "cost")


class RasterLayers(Protocol):
    """Aligned world-frame rasters with a nearest-cell lookup: the embedded world, or a :class:`WorldCrop`."""

    @property
    def grid(self) -> RasterGrid:
        """Geometry shared by every layer (world frame)."""
        ...

    def sample(self, layer: str, xy_m: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Values of ``layer`` (``"terrain"``, ``"cost"``, ``"ground_m"`` …) at (..., 2) world points."""
        ...


def sample_layer(grid: RasterGrid, arr: np.ndarray, xy_m: np.ndarray, fill: float = np.nan) -> np.ndarray:
    """Nearest-cell lookup of a raster (``(ny, nx, ...)`` on ``grid``) at (..., 2) world points; ``fill`` outside."""
    ij, inside = grid.world_to_index(xy_m)
    out = np.full(ij.shape[:-1] + arr.shape[2:], fill, dtype=np.result_type(arr.dtype, np.asarray(fill).dtype))
    out[inside] = arr[ij[inside][:, 0], ij[inside][:, 1]]
    return out


@dataclass(frozen=True)
class WorldCrop:
    """Aligned world-frame rasters of the static scene: a sequence's crop as stored in ``sim_gt/{seq}/world.npz``, and
    the part of the embedded world (``sim.scene.World``, which adds appearance and map geometry) that ground truth
    reads."""

    grid: RasterGrid
    """Raster geometry shared by every layer (world frame)."""
    terrain: np.ndarray
    """(ny, nx) uint8 :class:`~creste_lab.data.classes.Terrain` of the top surface."""
    instance: np.ndarray
    """(ny, nx) int32 instance id (0 = none): each building, object and terrain patch has one."""
    ground_m: np.ndarray
    """(ny, nx) float32 ground surface height (curbs raise sidewalks; objects excluded), metres."""
    height_m: np.ndarray
    """(ny, nx) float32 top of the solid column (ground where free, object top where occupied)."""
    overhang_lo_m: np.ndarray
    """(ny, nx) float32 bottom of a floating slab (tree canopy); +inf where none."""
    overhang_hi_m: np.ndarray
    """(ny, nx) float32 top of the floating slab; +inf where none."""
    cost: np.ndarray
    """(ny, nx) float32 hidden operator cost per metre driven; +inf is lethal."""

    def sample(self, layer: str, xy_m: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Nearest-cell lookup of a layer at (..., 2) world points; ``fill`` outside the raster."""
        return sample_layer(self.grid, getattr(self, layer), xy_m, fill)


@dataclass(frozen=True)
class SequenceGroundTruth:
    """Everything the generator kept beside a sequence's sensors."""

    world: WorldCrop
    expert_xy_m: np.ndarray
    """(K, 2) expert path, world frame."""
    expert_cost: float
    """Its integrated true cost."""
    start_xy_m: np.ndarray
    goal_xy_m: np.ndarray
    root: Path
    sequence: str

    def frame(self, frame: int) -> dict[str, np.ndarray]:
        """Per-frame ground truth: camera depth (mm), camera class/instance, LiDAR per-point class/instance."""
        return load_npz(self.root / "sim_gt" / self.sequence / "frames" / f"{frame}.npz",
                        required=("camera_depth_mm", "camera_terrain", "camera_instance", "lidar_terrain", "lidar_instance"))  # fmt: skip


def has_ground_truth(root: str | Path, sequence: str) -> bool:
    """Whether a sequence carries ground truth (``sim_gt/{sequence}/world.npz``): generated ones do, recorded ones not."""
    return (Path(root) / "sim_gt" / str(sequence) / "world.npz").is_file()


def load_ground_truth(root: str | Path, sequence: str) -> SequenceGroundTruth:
    """Read ``sim_gt/{sequence}/`` of a generated folder.

    Raises:
        FileNotFoundError / ValueError: naming the missing or malformed file.
    """
    base = Path(root) / "sim_gt" / sequence
    w = load_npz(base / "world.npz", required=_LAYERS + ("grid",))
    x0, y0, res, nx, ny = w["grid"].tolist()
    crop = WorldCrop(RasterGrid(x0, y0, res, int(nx), int(ny)), **{k: w[k] for k in _LAYERS})
    e = load_npz(base / "expert.npz", required=("xy_m", "cost", "start_xy", "goal_xy"))
    return SequenceGroundTruth(crop, e["xy_m"], float(e["cost"]), e["start_xy"], e["goal_xy"], Path(root), sequence)


def ego_to_world_xy(T_world_ego: np.ndarray, xy_ego: np.ndarray) -> np.ndarray:
    """(..., 2) ego-frame points to world (x, y) (planar part of the pose)."""
    R = np.asarray(T_world_ego)[:2, :2]
    t = np.asarray(T_world_ego)[:2, 3]
    xy = np.asarray(xy_ego, dtype=np.float64)
    return xy[..., 0:1] * R[:, 0] + xy[..., 1:2] * R[:, 1] + t


def world_to_ego_xy(T_world_ego: np.ndarray, xy_world: np.ndarray) -> np.ndarray:
    """(..., 2) world (x, y) to the ego frame (planar part of the pose)."""
    R = np.asarray(T_world_ego)[:2, :2]
    d = np.asarray(xy_world, dtype=np.float64) - np.asarray(T_world_ego)[:2, 3]
    return np.stack([d @ R[:, 0], d @ R[:, 1]], -1)


def bev_layer(world: RasterLayers, layer: str, T_world_ego: np.ndarray, grid: BevGrid, *, fill: float = 0, reduce: str = "centre") -> np.ndarray:
    """Resample a world layer onto the ego BEV grid.

    Args:
        world: the world, or a sequence's :class:`WorldCrop`.
        layer: a raster field (``"terrain"``, ``"cost"``, ``"ground_m"`` …).
        T_world_ego: 4×4 pose of the ego frame (only x, y, yaw are used).
        grid: the BEV grid.
        fill: value outside the world raster.
        reduce: ``"centre"`` samples each BEV cell centre (nearest world cell); ``"max"`` / ``"min"``
            take the extreme over the world cells inside the BEV cell (sub-sampled on a k×k lattice,
            k = BEV resolution / world resolution), useful for lethal costs and heights.

    Returns:
        (rows, cols) array of the layer's dtype (float where ``fill`` needs it).
    """
    if layer not in {"terrain", "instance", "ground_m", "height_m", "cost", "overhang_lo_m", "overhang_hi_m"}:
        raise ValueError(f"bev_layer: unknown layer {layer!r}")
    centres = grid.cell_centres()
    if reduce == "centre":
        return world.sample(layer, ego_to_world_xy(T_world_ego, centres), fill=fill)
    if reduce not in ("max", "min"):
        raise ValueError(f"bev_layer: reduce must be 'centre', 'max' or 'min', got {reduce!r}")
    k = max(1, int(round(grid.resolution_m / world.grid.resolution_m)))
    offs = (np.arange(k) + 0.5) / k - 0.5
    pick = np.maximum if reduce == "max" else np.minimum
    out = world.sample(layer, ego_to_world_xy(T_world_ego, centres + offs[0] * grid.resolution_m), fill=fill)
    for ox in offs:
        for oy in offs:
            pts = centres + np.array([ox, oy]) * grid.resolution_m
            out = pick(out, world.sample(layer, ego_to_world_xy(T_world_ego, pts), fill=fill))
    return out
