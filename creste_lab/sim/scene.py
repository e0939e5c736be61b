"""The embedded world's data model: terrain classes, the static world raster and moving agents.

A :class:`World` is a 2.5-D scene: per cell a solid column from the ground up to ``height_m``,
plus an optional floating slab ``[overhang_lo_m, overhang_hi_m)`` (tree canopies). The camera and
LiDAR renderer (:mod:`creste_lab.sim.render`) ray-cast exactly this, so every sensor agrees with
the ground truth kept here. Moving agents are oriented boxes (:class:`AgentBox`) stamped into the
raster at render time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from creste_lab.data.classes import DYNAMIC_CLASSES, Terrain
from creste_lab.data.groundtruth import WorldCrop
from creste_lab.geo import GeoFrame

__all__ = ["Terrain", "AreaStyle", "StaticObject", "AgentBox", "World", "DYNAMIC_CLASSES"]


@dataclass(frozen=True)
class AreaStyle:
    """Appearance of an area: what makes held-out neighbourhoods look different."""

    sun_azimuth_deg: float = 135.0
    """Direction the sunlight comes from, degrees CCW from east."""
    sun_elevation_deg: float = 45.0
    """Sun elevation above the horizon, degrees."""
    ambient: float = 0.45
    """Ambient light fraction in [0, 1]."""
    brightness: float = 1.0
    """Global exposure multiplier."""
    sky_rgb: tuple[int, int, int] = (150, 185, 225)
    """Sky colour."""
    palette_seed: int = 0
    """Seed of the per-class colour and texture variation."""


@dataclass(frozen=True)
class StaticObject:
    """One static object of the world (pole, tree, bench, parked car, building)."""

    kind: Terrain
    """Its class."""
    instance_id: int
    """Its id in :attr:`World.instance`."""
    xy_m: tuple[float, float]
    """Centre in the world frame."""
    height_m: float
    """Top above the ground."""


@dataclass(frozen=True)
class AgentBox:
    """A moving agent at one instant: an oriented box standing on the ground."""

    kind: Terrain
    """:attr:`Terrain.PEDESTRIAN` or :attr:`Terrain.CAR`."""
    instance_id: int
    """Unique id (disjoint from static instance ids)."""
    xy_m: tuple[float, float]
    """Centre in the world frame."""
    yaw_rad: float
    """Heading of the box's length axis, CCW from +x."""
    length_m: float
    """Extent along the heading."""
    width_m: float
    """Extent across the heading."""
    height_m: float
    """Height above the ground."""
    rgb: tuple[int, int, int]
    """Body colour."""


@dataclass(frozen=True)
class World(WorldCrop):
    """The static scene of one area, as aligned north-up rasters in the world frame (x east, y north): the ground-truth
    layers of :class:`~creste_lab.data.groundtruth.WorldCrop` (grid, terrain, instance, heights, overhangs, hidden
    cost) plus what only the renderer and the route sampler need."""

    name: str
    """Area name, e.g. ``"kamppi"``."""
    split: str
    """``"train"`` (in-distribution) or ``"heldout"``."""
    geo: GeoFrame
    """Geo-reference of the world frame."""
    albedo: np.ndarray
    """(ny, nx, 3) uint8 colour of the top surface (texture baked in)."""
    side_albedo: np.ndarray
    """(ny, nx, 3) uint8 colour of the column's vertical faces (walls, curb faces, trunks)."""
    style: AreaStyle
    """Lighting and palette."""
    objects: tuple[StaticObject, ...] = ()
    """Static objects (for ground truth and instance lookups)."""
    footways: tuple[np.ndarray, ...] = ()
    """Walkable OSM ways as (K, 2) world-frame polylines (routes follow them)."""
    roads: tuple[np.ndarray, ...] = ()
    """Drivable OSM ways as (K, 2) polylines (cars follow them)."""

    def __post_init__(self) -> None:
        shape = self.grid.shape
        for name, dt in (("terrain", np.uint8), ("instance", np.int32), ("ground_m", np.float32),
                         ("height_m", np.float32), ("overhang_lo_m", np.float32),
                         ("overhang_hi_m", np.float32), ("cost", np.float32)):  # fmt: skip
            arr = getattr(self, name)
            if arr.shape != shape or arr.dtype != dt:
                raise ValueError(f"World.{name}: expected {shape} {np.dtype(dt)}, got {arr.shape} {arr.dtype}")
        for name in ("albedo", "side_albedo"):
            arr = getattr(self, name)
            if arr.shape != shape + (3,) or arr.dtype != np.uint8:
                raise ValueError(f"World.{name}: expected {shape + (3,)} uint8, got {arr.shape} {arr.dtype}")
        if self.split not in ("train", "heldout"):
            raise ValueError(f"World.split must be 'train' or 'heldout', got {self.split!r}")

