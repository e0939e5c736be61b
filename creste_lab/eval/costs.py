"""Cost sources that read the embedded world: the oracle (hidden true cost) and the geometric baseline.

Both implement :class:`~creste_lab.planning.navigator.CostSource`: called with a :class:`SimFrame`
(true pose and time) they return a :class:`~creste_lab.planning.navigator.CostMap` on their ego
grid. World layers are resampled onto the BEV with ``oversample × oversample`` samples per BEV cell,
reduced by max, so one-cell curbs and poles never fall between samples.

- :class:`OracleCost`: the hidden operator cost (:attr:`World.cost`, cost per metre) normalised to
  [0, 1] with a fixed range, ``(c − cost_lo) / (cost_hi − cost_lo)`` (defaults 1 → 0, i.e.
  paving, and 4 → 1: dirt plus the full soft margin), +inf → 1; lethal = the *uninflated* lethal cells
  of :func:`creste_lab.sim.cost.lethal_mask` (lethal classes incl. the road off crosswalks, tall
  columns, curb steps), since the planner inflates by its footprint, or, with ``obstacles``, the lethal
  mask of another source (the evaluation passes the shared LiDAR obstacle check,
  :class:`~creste_lab.eval.sensor_geometry.LidarGeometryCost`, so the oracle differs from the other
  methods only by its cost). A fixed range (not per-map min–max) keeps the meaning of a cost value the
  same from tick to tick.
- :class:`GeometricCost`: the geometric-only baseline with an *ideal* elevation map (the evaluation's
  ``geometric_ideal``; its ``geometric`` reads the LiDAR instead, :mod:`creste_lab.eval.sensor_geometry`). Lethal =
  columns taller than :data:`~creste_lab.sim.cost.OBSTACLE_HEIGHT_M` above their ground and ground
  steps above :data:`~creste_lab.sim.cost.STEP_LETHAL_M` (curbs), read from the world's true
  heightmap (an ideal elevation map: its failures come from what geometry cannot tell — road vs
  sidewalk, grass — not from sensing noise); cost = a linear band ``1 − d / clearance_m`` within
  ``clearance_m`` of an obstacle, 0 elsewhere.
- Both see moving agents (:class:`AgentObstacles`) as lethal boxes at the frame's time.
- :class:`TerrainBevFeatures`: a ground-truth stand-in for the perception encoder's BEV features
  (one-hot terrain class incl. agents, height above ground, ground height) for a learned reward
  (:class:`~creste_lab.planning.navigator.LearnedCost`) until the encoder exists.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from creste_lab.geometry import BevGrid
from creste_lab.planning.navigator import CostMap, CostSource
from creste_lab.polyline import arc_length_m
from creste_lab.sim.agents import AgentSet
from creste_lab.sim.cost import lethal_mask
from creste_lab.sim.scene import AgentBox, Terrain, World

__all__ = [
    "AgentObstacles",
    "GeometricCost",
    "OracleCost",
    "SimFrame",
    "TerrainBevFeatures",
    "WorldSampler",
    "box_distance_m",
]


@dataclass(frozen=True)
class SimFrame:
    """The perception input of one tick in the embedded world: the true pose and the time."""

    t_s: float
    """Simulation time, seconds (agents move with it)."""
    x_m: float
    """True x (east) in the world frame, metres."""
    y_m: float
    """True y (north), metres."""
    yaw_rad: float
    """True heading, rad CCW from east."""


class WorldSampler:
    """Resample world rasters onto an ego BEV grid at a pose (``oversample²`` samples per cell).

    The ego-frame sample lattice is built once (through ``BevGrid.cell_centres``); each call rotates
    it into the world and indexes the raster through ``RasterGrid.world_to_index``. With
    ``window_m`` only the cells with ``|x|, |y| <= window_m`` are sampled (the others read the fill
    value): the arc planner reads nothing beyond its 6 m arcs plus the footprint, so a 7 m window
    gives the same plans for a third of the work.
    """

    def __init__(self, world: World, grid: BevGrid, oversample: int = 2, window_m: float | None = None) -> None:
        """Sampler of ``world`` on ``grid`` with ``oversample`` samples per cell edge (within ``window_m``)."""
        if oversample < 1:
            raise ValueError(f"WorldSampler: oversample must be >= 1, got {oversample}")
        if window_m is not None and not window_m > 0:
            raise ValueError(f"WorldSampler: window_m must be > 0 or None, got {window_m}")
        self.world = world
        self.grid = grid
        self.rows, self.cols = slice(0, grid.rows), slice(0, grid.cols)
        if window_m is not None:
            (r0, c0), _ = grid.world_to_index(np.array([window_m, window_m]))
            (r1, c1), _ = grid.world_to_index(np.array([-window_m, -window_m]))
            self.rows = slice(max(int(r0), 0), min(int(r1) + 1, grid.rows))
            self.cols = slice(max(int(c0), 0), min(int(c1) + 1, grid.cols))
        offs = ((np.arange(oversample) + 0.5) / oversample - 0.5) * grid.resolution_m
        centres = grid.cell_centres()[self.rows, self.cols]  # (h, w, 2)
        self._shape = centres.shape[:2]
        ox, oy = np.meshgrid(offs, offs, indexing="ij")
        self._pts = (centres[None] + np.stack([ox.ravel(), oy.ravel()], -1)[:, None, None, :]).reshape(-1, 2)
        self._k = oversample * oversample

    def indices(self, frame: SimFrame) -> tuple[np.ndarray, np.ndarray]:
        """Flat raster indices (K·H·W,) of the samples and the mask of those inside the raster."""
        c, s = math.cos(frame.yaw_rad), math.sin(frame.yaw_rad)
        p = self._pts
        xy = np.stack([frame.x_m + c * p[:, 0] - s * p[:, 1], frame.y_m + s * p[:, 0] + c * p[:, 1]], -1)
        ij, inside = self.world.grid.world_to_index(xy)
        flat = np.where(inside, ij[:, 0] * self.world.grid.nx + ij[:, 1], 0)
        return flat, inside

    def reduce_max(self, raster: np.ndarray, flat: np.ndarray, inside: np.ndarray, fill) -> np.ndarray:
        """(H, W) max over each cell's samples of ``raster`` (``fill`` for samples outside it or the window)."""
        v = np.where(inside, raster.ravel()[flat], fill).reshape(self._k, *self._shape).max(0)
        if self._shape == self.grid.shape:
            return v
        out = np.full(self.grid.shape, fill, v.dtype)
        out[self.rows, self.cols] = v
        return out


def box_distance_m(box: AgentBox, xy: np.ndarray) -> np.ndarray:
    """(...,) distance from world points (..., 2) to an agent's oriented box (0 inside)."""
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    d = np.asarray(xy, np.float64) - np.asarray(box.xy_m)
    u = np.abs(d[..., 0] * c + d[..., 1] * s) - box.length_m / 2
    v = np.abs(-d[..., 0] * s + d[..., 1] * c) - box.width_m / 2
    return np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0))


class AgentObstacles:
    """Moving agents near the robot, as boxes and as a lethal mask on an ego grid.

    Only tracks whose route's bounding box comes within the query radius are evaluated, so the cost
    of a tick does not grow with the number of agents in a large world.
    """

    def __init__(self, agents: AgentSet | None) -> None:
        """Wrap ``agents`` (``None``: a world without moving agents)."""
        self.agent_set = agents
        """The wrapped :class:`~creste_lab.sim.agents.AgentSet` (what a sensor renderer draws), or ``None``."""
        self.tracks = tuple(agents.tracks) if agents is not None else ()
        if self.tracks:
            lo = np.array([t.route_xy_m.min(0) - max(t.length_m, t.width_m) for t in self.tracks])
            hi = np.array([t.route_xy_m.max(0) + max(t.length_m, t.width_m) for t in self.tracks])
        else:
            lo = hi = np.zeros((0, 2))
        self._lo, self._hi = lo, hi
        self._cache_t: float = math.nan
        self._index_of = {t.instance_id: i for i, t in enumerate(self.tracks)}
        self._cache: dict[int, AgentBox] = {}
        self._s_vert = [arc_length_m(t.route_xy_m) for t in self.tracks]  # per-route arc lengths, computed once
        self._speed = np.array([t.speed_mps for t in self.tracks], np.float64)
        self._size = np.array([max(t.length_m, t.width_m) for t in self.tracks], np.float64)
        self._last = np.full((len(self.tracks), 3), np.nan)  # (t, x, y) of each track's last evaluated box

    def _box(self, i: int, t_s: float) -> AgentBox:
        """``self.tracks[i].box_at(t_s)``, without recomputing the route's arc lengths."""
        return self.tracks[i].box_at(t_s, s_vert=self._s_vert[i])

    def boxes_near(self, t_s: float, xy: np.ndarray, radius_m: float) -> list[AgentBox]:
        """Boxes at time ``t_s`` whose centre lies within ``radius_m`` (plus the box size) of ``xy``."""
        if not self.tracks:
            return []
        if t_s != self._cache_t:  # boxes are pure functions of t: evaluate each track once per time
            self._cache_t, self._cache = t_s, {}
        p = np.asarray(xy, np.float64).reshape(2)
        near = np.all((p > self._lo - radius_m) & (p < self._hi + radius_m), axis=1)
        # An agent last seen at (t0, x0, y0) is within speed·|t − t0| of there: skip those that cannot be near.
        last = self._last
        with np.errstate(invalid="ignore"):
            reach = np.hypot(last[:, 1] - p[0], last[:, 2] - p[1]) - self._speed * np.abs(t_s - last[:, 0])
        near &= ~(reach > radius_m + 2.0 * self._size)  # NaN (never evaluated) stays a candidate
        cand = np.flatnonzero(near)
        out = []
        for i in cand.tolist():
            b = self._cache.get(i)
            if b is None:
                b = self._cache[i] = self._box(i, t_s)
                last[i] = (t_s, b.xy_m[0], b.xy_m[1])
            if math.hypot(b.xy_m[0] - p[0], b.xy_m[1] - p[1]) <= radius_m + max(b.length_m, b.width_m):
                out.append(b)
        return out

    def velocity(self, box: AgentBox, t_s: float, dt_s: float = 0.1) -> np.ndarray:
        """(2,) world velocity of an agent at ``t_s`` (central difference of its closed-form track), m/s."""
        i = self._index_of[box.instance_id]
        a = self.tracks[i].pose_at(t_s - dt_s / 2)
        b = self.tracks[i].pose_at(t_s + dt_s / 2)
        return np.array([b[0] - a[0], b[1] - a[1]]) / dt_s

    def lethal(self, frame: SimFrame, grid: BevGrid, ego_xy: np.ndarray | None = None,
               window_m: float | None = None) -> np.ndarray:  # fmt: skip
        """(H, W) bool BEV cells whose square overlaps an agent's box (centre within half a diagonal).

        With ``window_m`` only agents that can reach the cells with ``|x|, |y| <= window_m`` are drawn.
        """
        out = np.zeros(grid.shape, bool)
        radius = math.hypot(max(abs(grid.x_max_m), abs(grid.x_min_m)), max(abs(grid.y_max_m), abs(grid.y_min_m)))
        if window_m is not None:
            radius = min(radius, math.sqrt(2.0) * (window_m + grid.resolution_m))
        boxes = self.boxes_near(frame.t_s, np.array([frame.x_m, frame.y_m]), radius)
        if not boxes:
            return out
        ego = grid.cell_centres() if ego_xy is None else ego_xy
        c, s = math.cos(frame.yaw_rad), math.sin(frame.yaw_rad)
        half_cell = grid.resolution_m * math.sqrt(0.5)
        for b in boxes:
            dx, dy = b.xy_m[0] - frame.x_m, b.xy_m[1] - frame.y_m
            rc = grid.world_to_cell(np.array([c * dx + s * dy, -s * dx + c * dy]))
            r = math.ceil((0.5 * math.hypot(b.length_m, b.width_m) + grid.resolution_m) / grid.resolution_m)
            i0, i1 = max(int(rc[0]) - r, 0), min(int(rc[0]) + r + 1, grid.rows)
            j0, j1 = max(int(rc[1]) - r, 0), min(int(rc[1]) + r + 1, grid.cols)
            if i0 >= i1 or j0 >= j1:
                continue
            e = ego[i0:i1, j0:j1]
            wxy = np.stack([frame.x_m + c * e[..., 0] - s * e[..., 1], frame.y_m + s * e[..., 0] + c * e[..., 1]], -1)
            out[i0:i1, j0:j1] |= box_distance_m(b, wxy) <= half_cell
        return out


def _sample_cost_map(
    src: OracleCost | GeometricCost, frame: SimFrame, cost_fill: np.float32, lethal_fill: bool
) -> CostMap:
    """Max-pool a source's world-resolution cost and lethal rasters onto its ego grid, then add the agents."""
    flat, inside = src._sampler.indices(frame)
    cost = src._sampler.reduce_max(src._cost01, flat, inside, cost_fill)
    lethal = src._sampler.reduce_max(src._lethal, flat, inside, lethal_fill)
    lethal |= src._agents.lethal(frame, src.grid, src._ego, src.window_m)
    return CostMap(cost, lethal, src.grid)


def _agents_or_empty(agents: AgentSet | AgentObstacles | None) -> AgentObstacles:
    return agents if isinstance(agents, AgentObstacles) else AgentObstacles(agents)


@dataclass(eq=False)
class OracleCost:
    """The hidden true cost of the world as a :class:`CostMap` (module docstring)."""

    world: World
    """The world (its ``cost``, ``terrain``, ``height_m``, ``ground_m`` are read)."""
    grid: BevGrid
    """Ego grid of the returned maps."""
    agents: AgentSet | AgentObstacles | None = None
    """Moving agents (lethal), or ``None``."""
    cost_lo: float = 1.0
    """World cost mapped to 0 (paving), cost per metre."""
    cost_hi: float = 4.0
    """World cost mapped to 1, cost per metre."""
    oversample: int = 2
    """Samples per BEV cell edge."""
    window_m: float | None = None
    """Sample only cells with ``|x|, |y| <=`` this (others: cost 1, lethal), metres; ``None``: the whole grid."""
    obstacles: CostSource | None = None
    """Source of the lethal mask instead of the true one (the shared sensor obstacle check of
    :mod:`creste_lab.eval.sensor_geometry`, which includes the agents); ``None``: the true lethal cells."""
    _sampler: WorldSampler = field(init=False, repr=False)
    _cost01: np.ndarray = field(init=False, repr=False)
    _lethal: np.ndarray = field(init=False, repr=False)
    _agents: AgentObstacles = field(init=False, repr=False)
    _ego: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.cost_hi > self.cost_lo:
            raise ValueError(f"OracleCost: need cost_hi > cost_lo, got {self.cost_lo}, {self.cost_hi}")
        w = self.world
        c = (w.cost.astype(np.float32) - np.float32(self.cost_lo)) / np.float32(self.cost_hi - self.cost_lo)
        self._cost01 = np.clip(np.where(np.isfinite(c), c, 1.0), 0.0, 1.0).astype(np.float32)
        self._lethal = lethal_mask(w.terrain, w.height_m, w.ground_m)
        self._sampler = WorldSampler(w, self.grid, self.oversample, self.window_m)
        self._agents = _agents_or_empty(self.agents)
        self._ego = self.grid.cell_centres()

    def __call__(self, frame: SimFrame) -> CostMap:
        """The oracle cost map at ``frame`` (off the world raster: cost 1, lethal)."""
        if self.obstacles is None:
            return _sample_cost_map(self, frame, np.float32(1.0), True)
        flat, inside = self._sampler.indices(frame)
        cost = self._sampler.reduce_max(self._cost01, flat, inside, np.float32(1.0))
        return CostMap(cost, self.obstacles(frame).lethal_on(self.grid), self.grid)


@dataclass(eq=False)
class GeometricCost:
    """The geometric-only baseline: obstacles from the heightmap, a clearance band, nothing else."""

    world: World
    """The world (only ``height_m`` and ``ground_m`` are read)."""
    grid: BevGrid
    """Ego grid of the returned maps."""
    agents: AgentSet | AgentObstacles | None = None
    """Moving agents (lethal, seen by their height), or ``None``."""
    clearance_m: float = 0.5
    """Width of the cost band around obstacles, metres (cost 1 − d/clearance_m inside it)."""
    oversample: int = 2
    """Samples per BEV cell edge."""
    window_m: float | None = None
    """Sample only cells with ``|x|, |y| <=`` this (others: cost 0, free), metres; ``None``: the whole grid."""
    _sampler: WorldSampler = field(init=False, repr=False)
    _cost01: np.ndarray = field(init=False, repr=False)
    _lethal: np.ndarray = field(init=False, repr=False)
    _agents: AgentObstacles = field(init=False, repr=False)
    _ego: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.clearance_m >= 0:
            raise ValueError(f"GeometricCost: clearance_m must be >= 0, got {self.clearance_m}")
        w = self.world
        flat_class = np.full(w.terrain.shape, int(Terrain.SIDEWALK), np.uint8)  # classes carry no cost here
        self._lethal = lethal_mask(flat_class, w.height_m, w.ground_m)
        if self.clearance_m > 0 and self._lethal.any():
            d = ndimage.distance_transform_edt(~self._lethal) * w.grid.resolution_m
            self._cost01 = np.clip(1.0 - d / self.clearance_m, 0.0, 1.0).astype(np.float32)
        else:
            self._cost01 = self._lethal.astype(np.float32)
        self._sampler = WorldSampler(w, self.grid, self.oversample, self.window_m)
        self._agents = _agents_or_empty(self.agents)
        self._ego = self.grid.cell_centres()

    def __call__(self, frame: SimFrame) -> CostMap:
        """The geometric cost map at ``frame`` (off the world raster: cost 0, free)."""
        return _sample_cost_map(self, frame, np.float32(0.0), False)


@dataclass(eq=False)
class TerrainBevFeatures:
    """Ground-truth BEV features (a :class:`~creste_lab.planning.navigator.BevFeatureSource`).

    Channels: ``len(Terrain)`` one-hot terrain classes (agents stamped as PEDESTRIAN / CAR), then
    height above ground (m, clipped to [0, 3]), then ground height (m). A stand-in for the encoder's
    ``[static | dynamic | elevation]`` map in the embedded world.
    """

    world: World
    """The world."""
    agents: AgentSet | AgentObstacles | None = None
    """Moving agents, or ``None``."""
    _samplers: dict = field(default_factory=dict, init=False, repr=False)
    _agents: AgentObstacles = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._agents = _agents_or_empty(self.agents)

    @property
    def num_channels(self) -> int:
        """Number of feature channels."""
        return len(Terrain) + 2

    def __call__(self, frame: SimFrame, grid: BevGrid) -> np.ndarray:
        """(C, H, W) float32 features at ``frame`` on ``grid``."""
        s = self._samplers.get(grid)
        if s is None:
            s = self._samplers[grid] = WorldSampler(self.world, grid, 1)
        flat, inside = s.indices(frame)
        terr = np.where(inside, self.world.terrain.ravel()[flat], int(Terrain.UNKNOWN)).reshape(grid.shape)
        box = self._agents.lethal(frame, grid)
        terr = np.where(box, int(Terrain.PEDESTRIAN), terr)
        out = np.zeros((self.num_channels, *grid.shape), np.float32)
        out[: len(Terrain)] = terr[None] == np.arange(len(Terrain))[:, None, None]
        ground = np.where(inside, self.world.ground_m.ravel()[flat], 0.0).reshape(grid.shape)
        top = np.where(inside, self.world.height_m.ravel()[flat], 0.0).reshape(grid.shape)
        out[len(Terrain)] = np.clip(np.where(box, 1.7, top - ground), 0.0, 3.0)
        out[len(Terrain) + 1] = ground
        return out
