"""The shared geometric obstacle module: curbs and obstacles from rendered LiDAR sweeps.

Every method of the closed-loop comparison (:mod:`creste_lab.eval.commands`) takes its lethal mask
from here, as the paper gives every method the same geometric avoidance module:

1. **Sensor**: every ``period_ticks`` control ticks (or at once after a jump of the robot, e.g. an
   operator reset), the rig's LiDAR (the preset's beams, columns and range noise, mounted as
   :func:`creste_lab.sim.generate.rig_at` mounts it) is cast at the robot's true pose with the
   project's ray caster (:func:`creste_lab.sim.render.cast_rays` over
   :func:`~creste_lab.sim.render.scene_window`, moving agents stamped in, with
   :func:`~creste_lab.sim.render.render_lidar`'s range noise and range gate). A beam is cast only
   as far as a return can still be kept (``range_m`` horizontally, ``overhead_m`` up), which is
   what makes a sweep affordable every second.
2. **Tracked agents**: returns within ``agent_margin_m`` of a moving agent's box at the sweep's time
   are removed (a perfect dynamic-object segmentation); the agents themselves are lethal boxes at the
   tick's time (:class:`~creste_lab.eval.costs.AgentObstacles`, as for every source), so the
   comparison is about static geometry.
3. **Elevation map**: the remaining returns (world frame, through the true LiDAR pose) are binned
   into a north-up map of ``map_resolution_m`` cells holding the lowest and the highest return of
   each cell; returns more than ``overhead_m`` above the robot's ground (tree canopies) are ignored.
   The map keeps the last ``memory_keyframes`` keyframes: a sweep becomes a new keyframe when the
   robot moved ``keyframe_m`` or turned ``keyframe_deg`` since the last one (so a robot standing
   still does not forget the curb beside it, which its lowest beam, hitting the ground 1.8 m away,
   no longer sees); a cell not observed in them is unknown.
4. **Ground-step test** (:func:`ground_step_obstacles`): a known cell's ground is its lowest return;
   the local ground is the lowest ground within ``ground_window_cells`` cells. A cell is lethal when
   its highest return stands more than ``obstacle_height_m`` (= :data:`~creste_lab.sim.cost.OBSTACLE_HEIGHT_M`)
   above the local ground (a column: pole, trunk, wall, bench, parked car), or when it is ground-like
   (its ground within ``obstacle_height_m`` of the local ground) and its lowest or highest return
   differs from a known ground-like 8-neighbour's by more than ``step_m`` (a curb; both sides are
   marked, as :func:`creste_lab.sim.cost.lethal_mask` marks them), or from the cell two steps away
   across one unseen cell (the road next to a curb lies in the curb's shadow seen from the sidewalk;
   the three cells are marked).
5. **Cost map** (:class:`LidarGeometryCost`, a :class:`~creste_lab.planning.navigator.CostSource`
   with :class:`~creste_lab.eval.costs.GeometricCost`'s contract): lethal = the detected cells plus
   the tracked agents' boxes; cost = the linear clearance band ``1 − d / clearance_m`` around the
   detected cells. The map is resampled onto the ego grid every tick (max over ``oversample²``
   samples per cell), so the ticks between sweeps see the last detection in their own ego frame.

The step threshold: the world's curbs are 0.15 m, the lip from a sidewalk down to grass 0.10 m
(climbable: :data:`~creste_lab.sim.cost.STEP_LETHAL_M` is 0.12 m). Measured recall and precision
against :func:`~creste_lab.sim.cost.lethal_mask` are in ``docs/benchmark.md``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy import ndimage

from creste_lab.config import get_preset
from creste_lab.geometry import BevGrid, RasterGrid
from creste_lab.planning.navigator import CostMap
from creste_lab.sim.agents import AgentSet
from creste_lab.sim.cost import OBSTACLE_HEIGHT_M
from creste_lab.sim.scene import AgentBox, World

if TYPE_CHECKING:  # for annotations only; the module imports it where it is used, as before
    from creste_lab.eval.costs import AgentObstacles

__all__ = [
    "ElevationMap",
    "LidarGeometryCost",
    "SensorGeometryConfig",
    "ground_step_obstacles",
    "lidar_world_points",
]

log = logging.getLogger(__name__)

_LIDAR_STREAM = 3  # the generator's LiDAR noise stream id (creste_lab.sim.generate)
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


@dataclass(frozen=True)
class SensorGeometryConfig:
    """Parameters of the LiDAR obstacle module (module docstring)."""

    step_m: float = 0.11
    """A ground difference above this between neighbouring ground-like cells is a curb, metres (between
    the climbable 0.10 m sidewalk-to-grass lip and the 0.15 m curb; 0.10 flags half of the lips)."""
    obstacle_height_m: float = OBSTACLE_HEIGHT_M
    """A return this far above the local ground is a column (the world's lethal height), metres."""
    overhead_m: float = 1.5
    """Returns higher than this above the robot's ground are overhead (canopies) and ignored, metres."""
    ground_window_cells: int = 2
    """Half-size of the window of the local ground (the lowest ground within ±this many cells)."""
    range_m: float = 8.0
    """Largest horizontal range of the returns used, metres (the arcs reach 6 m, plus the footprint)."""
    map_resolution_m: float = 0.2
    """Cell edge of the elevation map, metres."""
    map_offset_cells: float = 0.5
    """Shift of the map's grid against the world's raster, in map cells (0: aligned with the world's cells)."""
    memory_keyframes: int = 8
    """Keyframes the map keeps."""
    keyframe_m: float = 0.25
    """A sweep starts a new keyframe after the robot moved this far since the last one, metres."""
    keyframe_deg: float = 15.0
    """… or turned this much, degrees."""
    period_ticks: int = 10
    """Render a sweep every this many calls (10 at 10 Hz control: the static map is refreshed at 1 Hz,
    every metre at full speed; the tracked agents are drawn every tick)."""
    reperceive_jump_m: float = 2.0
    """Render at once when the robot moved farther than this since the last sweep (an operator reset), metres."""
    agent_margin_m: float = 0.15
    """Returns within this distance of a tracked agent's box are the agent's and removed, metres."""
    clearance_m: float = 0.5
    """Width of the cost band around detected obstacles, metres (cost ``1 − d/clearance_m``)."""
    window_m: float = 7.0
    """Ego cells with ``|x|`` or ``|y|`` beyond this read free (the arcs reach 6 m plus the footprint), metres."""
    oversample: int = 2
    """Samples per ego cell edge when the map is resampled onto the ego grid."""
    preset: str = "lab"
    """Preset whose rig and LiDAR are rendered."""
    seed: int = 0
    """Seed of the LiDAR range noise (sweep ``k`` uses the stream ``(seed, k)``)."""

    def __post_init__(self) -> None:
        for name in ("step_m", "obstacle_height_m", "overhead_m", "range_m", "map_resolution_m", "window_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SensorGeometryConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("ground_window_cells", "keyframe_m", "keyframe_deg", "agent_margin_m", "clearance_m",
                     "map_offset_cells"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SensorGeometryConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("memory_keyframes", "period_ticks", "oversample"):
            if getattr(self, name) < 1:
                raise ValueError(f"SensorGeometryConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not self.reperceive_jump_m > 0:
            raise ValueError(f"SensorGeometryConfig.reperceive_jump_m must be > 0, got {self.reperceive_jump_m}")


_DEFAULT = SensorGeometryConfig()


# --------------------------------------------------------------------------------------------
# The detector (pure)
# --------------------------------------------------------------------------------------------


def ground_step_obstacles(
    zmin_m: np.ndarray,
    zmax_m: np.ndarray,
    known: np.ndarray,
    *,
    step_m: float = _DEFAULT.step_m,
    obstacle_height_m: float = _DEFAULT.obstacle_height_m,
    ground_window_cells: int = _DEFAULT.ground_window_cells,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Curbs and columns of a grid of per-cell lowest / highest returns (module docstring, step 4).

    Args:
        zmin_m: (H, W) lowest return of each cell, metres (ignored where not ``known``).
        zmax_m: (H, W) highest return of each cell, metres.
        known: (H, W) bool cells holding at least one return.
        step_m: ground step threshold, metres.
        obstacle_height_m: column threshold above the local ground, metres.
        ground_window_cells: half-size of the local-ground window, cells.

    Returns:
        ``(lethal, step, tall)``: (H, W) bool masks; ``lethal = step | tall``.

    Raises:
        ValueError: on mismatched shapes.

    Example:
        >>> z = np.zeros((3, 4)); z[:, 2:] = 0.15          # a 0.15 m curb between columns 1 and 2
        >>> lethal, step, tall = ground_step_obstacles(z, z, np.ones((3, 4), bool))
        >>> lethal.astype(int).tolist()
        [[0, 1, 1, 0], [0, 1, 1, 0], [0, 1, 1, 0]]
    """
    zmin = np.asarray(zmin_m, np.float64)
    zmax = np.asarray(zmax_m, np.float64)
    kn = np.asarray(known, bool)
    if zmin.shape != zmax.shape or zmin.shape != kn.shape or zmin.ndim != 2:
        raise ValueError(
            f"ground_step_obstacles: zmin_m {zmin.shape}, zmax_m {zmax.shape} and known {kn.shape} must be equal (H, W)"
        )
    g = np.where(kn, zmin, np.inf)
    w = 2 * int(ground_window_cells) + 1
    local = ndimage.minimum_filter(g, size=w, mode="constant", cval=np.inf)
    tall = kn & (np.where(kn, zmax, -np.inf) - local > obstacle_height_m)
    with np.errstate(invalid="ignore"):
        ground_like = kn & (g - local <= obstacle_height_m)
    lo = np.where(ground_like, g, np.nan)
    hi = np.where(ground_like & ~tall, zmax, np.nan)
    step = np.zeros(kn.shape, bool)
    H, W = kn.shape

    def sl(d: int, n: int) -> tuple[slice, slice]:  # cells that have a neighbour at offset d, and those neighbours
        return slice(max(d, 0), n + min(d, 0)), slice(max(-d, 0), n + min(-d, 0))

    for dy, dx in _NEIGHBOURS:
        (ys, yn), (xs, xn) = sl(dy, H), sl(dx, W)
        with np.errstate(invalid="ignore"):  # NaN (unknown or not ground-like) compares False
            d = (np.abs(lo[ys, xs] - lo[yn, xn]) > step_m) | (np.abs(hi[ys, xs] - hi[yn, xn]) > step_m)
        step[ys, xs] |= d
        # Across one unknown cell (the lower side's cell next to a curb lies in the curb's shadow when
        # seen from the upper side): the two known cells and the unseen one between them.
        (ys2, yn2), (xs2, xn2) = sl(2 * dy, H), sl(2 * dx, W)
        with np.errstate(invalid="ignore"):
            d2 = (np.abs(lo[ys2, xs2] - lo[yn2, xn2]) > step_m) | (np.abs(hi[ys2, xs2] - hi[yn2, xn2]) > step_m)
        mid_rows = slice(ys2.start - dy, ys2.stop - dy)  # the neighbour at 2·offset is cell − 2·offset
        mid_cols = slice(xs2.start - dx, xs2.stop - dx)
        d2 &= ~kn[mid_rows, mid_cols]
        step[ys2, xs2] |= d2
        step[mid_rows, mid_cols] |= d2
    return step | tall, step, tall


# --------------------------------------------------------------------------------------------
# The sensor
# --------------------------------------------------------------------------------------------


def lidar_world_points(
    world: World,
    pose_xyyaw: np.ndarray,
    boxes: Sequence[AgentBox] = (),
    *,
    config: SensorGeometryConfig = _DEFAULT,
    sweep_index: int = 0,
) -> tuple[np.ndarray, float]:
    """Render one LiDAR sweep at a robot pose and return its returns in the world frame.

    The rig sits at the world's ground under ``pose`` (:func:`creste_lab.sim.generate.rig_at`); the
    agents in ``boxes`` are stamped into the scene and their returns (within ``agent_margin_m`` of a
    box) removed; returns beyond ``range_m`` horizontally or ``overhead_m`` above the robot's ground
    are dropped.

    Args:
        world: the world.
        pose_xyyaw: (3,) robot pose, world frame.
        boxes: moving agents at the sweep's time.
        config: the module's config (preset, range, noise seed).
        sweep_index: number of the sweep (selects its noise stream).

    Returns:
        ``(points (N, 3) world xyz in metres, ground height under the robot in metres)``.
    """
    from creste_lab.eval.costs import box_distance_m
    from creste_lab.sim.generate import rig_at
    from creste_lab.sim.render import cast_rays, lidar_directions, scene_window

    cfg = get_preset(config.preset)
    lidar = cfg.lidar
    T_wl, _ = rig_at(world, np.asarray(pose_xyyaw, np.float64), cfg)
    ground_z = float(T_wl[2, 3] - cfg.rig.lidar_height_m)
    d_l = lidar_directions(lidar).reshape(-1, 3)
    # A beam's return is kept only within its reach (horizontal range <= range_m, height <= overhead_m
    # above the robot's ground); the cast stops at the longest reach.
    horiz = np.hypot(d_l[:, 0], d_l[:, 1])
    reach = np.minimum(config.range_m / np.maximum(horiz, 1e-9), lidar.max_range_m)
    up = d_l[:, 2] > 1e-9
    rise = config.overhead_m - cfg.rig.lidar_height_m
    reach[up] = np.minimum(reach[up], max(rise, 0.0) / d_l[up, 2] + 1e-6)
    win = scene_window(world, T_wl[:2, 3], config.range_m + 2.0, list(boxes))
    R = T_wl[:3, :3]
    dirs = d_l @ R.T
    hits = cast_rays(win, T_wl[:3, 3], dirs, float(reach.max()), lidar.min_range_m)
    t_hit = np.where(hits.hit & (hits.t_m <= reach), hits.t_m, np.inf)
    rng = np.random.default_rng([config.seed, sweep_index, _LIDAR_STREAM])
    r = t_hit + rng.normal(0.0, lidar.range_noise_m, size=len(t_hit))
    valid = np.isfinite(t_hit) & (r >= lidar.min_range_m) & (r <= lidar.max_range_m)
    p = d_l[valid] * r[valid, None]
    pw = p @ R.T + T_wl[:3, 3]
    keep = (np.hypot(p[:, 0], p[:, 1]) <= config.range_m) & (pw[:, 2] <= ground_z + config.overhead_m)
    pw = pw[keep]
    for b in boxes:
        if len(pw):
            pw = pw[box_distance_m(b, pw[:, :2]) > config.agent_margin_m]
    return pw, ground_z


class ElevationMap:
    """Lowest / highest return per cell of a north-up grid over the last keyframes (module docstring, step 3)."""

    def __init__(self, grid: RasterGrid, memory_keyframes: int) -> None:
        """An empty map on ``grid`` keeping ``memory_keyframes`` keyframes."""
        if memory_keyframes < 1:
            raise ValueError(f"ElevationMap: memory_keyframes must be >= 1, got {memory_keyframes}")
        self.grid = grid
        self.memory = int(memory_keyframes)
        self.zmin = np.full(grid.shape, np.inf, np.float32)
        self.zmax = np.full(grid.shape, -np.inf, np.float32)
        self.stamp = np.full(grid.shape, -(1 << 30), np.int32)
        self.keyframe = 0

    def clear(self) -> None:
        """Forget everything."""
        self.zmin.fill(np.inf)
        self.zmax.fill(-np.inf)
        self.stamp.fill(-(1 << 30))
        self.keyframe = 0

    def add(self, points_xyz: np.ndarray, *, new_keyframe: bool) -> None:
        """Merge world-frame returns (N, 3); ``new_keyframe`` first advances the keyframe counter.

        A cell last observed before the kept keyframes is reset before the new returns are merged.
        """
        if new_keyframe:
            self.keyframe += 1
        p = np.asarray(points_xyz, np.float64).reshape(-1, 3)
        ij, inside = self.grid.world_to_index(p[:, :2])
        if not inside.any():
            return
        flat = ij[inside, 0] * self.grid.nx + ij[inside, 1]
        z = p[inside, 2].astype(np.float32)
        cells = np.unique(flat)
        zmin, zmax, stamp = self.zmin.reshape(-1), self.zmax.reshape(-1), self.stamp.reshape(-1)
        stale = cells[stamp[cells] <= self.keyframe - self.memory]
        zmin[stale], zmax[stale] = np.inf, -np.inf
        np.minimum.at(zmin, flat, z)
        np.maximum.at(zmax, flat, z)
        stamp[cells] = self.keyframe

    def known(self, rows: slice = slice(None), cols: slice = slice(None)) -> np.ndarray:
        """(h, w) bool cells observed within the kept keyframes (optionally of a window)."""
        return self.stamp[rows, cols] > self.keyframe - self.memory


def _map_grid(world: World, resolution_m: float, offset_cells: float) -> RasterGrid:
    """The map's grid over the world, shifted by ``offset_cells`` of a map cell (a real map is not aligned
    with the walls: aligned, the range noise puts half of a wall's returns into the free cell in front)."""
    g = world.grid
    x0, x1, y0, y1 = g.extent_m
    d = offset_cells * resolution_m
    return RasterGrid(x0 - d, y0 - d, resolution_m, math.ceil((x1 - x0) / resolution_m - 1e-9) + 1,
                      math.ceil((y1 - y0) / resolution_m - 1e-9) + 1)  # fmt: skip


class _RasterSampler:
    """Max-pool a north-up raster onto the cells of an ego BEV grid within ``radius_m`` of the robot.

    ``oversample²`` samples per cell; cells farther than ``radius_m`` (in x or y) read ``fill``.
    """

    def __init__(self, raster: RasterGrid, grid: BevGrid, oversample: int, radius_m: float) -> None:
        self.raster = raster
        self.grid = grid
        (r0, c0), _ = grid.world_to_index(np.array([radius_m, radius_m]))
        (r1, c1), _ = grid.world_to_index(np.array([-radius_m, -radius_m]))
        self.rows = slice(max(int(r0), 0), min(int(r1) + 1, grid.rows))
        self.cols = slice(max(int(c0), 0), min(int(c1) + 1, grid.cols))
        offs = ((np.arange(oversample) + 0.5) / oversample - 0.5) * grid.resolution_m
        ox, oy = np.meshgrid(offs, offs, indexing="ij")
        centres = grid.cell_centres()[self.rows, self.cols]
        self._shape = centres.shape[:2]
        self._pts = (centres[None] + np.stack([ox.ravel(), oy.ravel()], -1)[:, None, None, :]).reshape(-1, 2)
        self._k = oversample * oversample

    def __call__(self, layer: np.ndarray, fill: float, x: float, y: float, yaw: float) -> np.ndarray:
        """(H, W) max of ``layer`` over each cell's samples at the pose ``(x, y, yaw)``."""
        c, s = math.cos(yaw), math.sin(yaw)
        p = self._pts
        xy = np.stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1]], -1)
        ij, inside = self.raster.world_to_index(xy)
        v = np.where(inside, layer[np.where(inside, ij[:, 0], 0), np.where(inside, ij[:, 1], 0)], fill)
        out = np.full(self.grid.shape, fill, layer.dtype)
        out[self.rows, self.cols] = v.reshape(self._k, *self._shape).max(0)
        return out


@dataclass(eq=False)
class LidarGeometryCost:
    """The shared sensor obstacle check as a :class:`~creste_lab.planning.navigator.CostSource` (module docstring).

    Same :class:`~creste_lab.planning.navigator.CostMap` contract as
    :class:`~creste_lab.eval.costs.GeometricCost`: lethal = detected curbs and columns plus the tracked
    agents, cost = the clearance band around the detections. Stateful (the elevation map): a frame
    earlier than the previous one (a new mission) clears it.
    """

    world: World
    """The world the LiDAR is rendered in."""
    grid: BevGrid
    """Ego grid of the returned maps."""
    agents: AgentSet | AgentObstacles | None = None
    """Moving agents (an :class:`~creste_lab.eval.costs.AgentObstacles` or an ``AgentSet``), or ``None``."""
    config: SensorGeometryConfig = field(default_factory=SensorGeometryConfig)
    """Module parameters."""
    sweeps: int = field(default=0, init=False)
    """Sweeps rendered so far."""
    last_points: np.ndarray | None = field(default=None, init=False, repr=False)
    """(N, 3) world-frame returns of the last sweep (for plots)."""

    def __post_init__(self) -> None:
        from creste_lab.eval.costs import AgentObstacles

        self._agents = self.agents if isinstance(self.agents, AgentObstacles) else AgentObstacles(self.agents)
        c = self.config
        self.map = ElevationMap(_map_grid(self.world, c.map_resolution_m, c.map_offset_cells), c.memory_keyframes)
        # One raster holds both detections: the clearance-band cost in [0, 1], 2 on detected cells.
        self.cost_w = np.zeros(self.map.grid.shape, np.float32)
        reach = min(c.window_m, c.range_m + c.clearance_m)
        self._sampler = _RasterSampler(self.map.grid, self.grid, c.oversample, reach)
        self._ego = self.grid.cell_centres()
        self._win: tuple[slice, slice] | None = None
        self._last_pose: np.ndarray | None = None
        self._key_pose: np.ndarray | None = None
        self._last_t = -math.inf
        self._calls = 0

    def reset(self) -> None:
        """Forget the map and the detections (a new mission)."""
        self.map.clear()
        self.cost_w.fill(0.0)
        self._win = None
        self._last_pose = self._key_pose = None
        self._calls = 0

    def _window(self, xy: np.ndarray) -> tuple[slice, slice]:
        g = self.map.grid
        r = math.ceil((self.config.range_m + self.config.clearance_m) / g.resolution_m) + 2
        ij = np.floor(g.world_to_cell(np.asarray(xy, np.float64))).astype(int)
        return (slice(max(ij[0] - r, 0), min(ij[0] + r + 1, g.ny)), slice(max(ij[1] - r, 0), min(ij[1] + r + 1, g.nx)))

    def sense(self, t_s: float, pose: np.ndarray) -> None:
        """Render a sweep at ``pose`` (time ``t_s``), merge it into the map and redo the detection around the robot."""
        c = self.config
        pose = np.asarray(pose, np.float64)
        radius = c.range_m * 1.2 + 2.0
        boxes = self._agents.boxes_near(float(t_s), pose[:2], radius)
        pts, _ = lidar_world_points(self.world, pose, boxes, config=c, sweep_index=self.sweeps)
        self.sweeps += 1
        self.last_points = pts
        if self._key_pose is None:
            new_key = True
        else:
            turn = abs((pose[2] - self._key_pose[2] + math.pi) % (2 * math.pi) - math.pi)
            moved = float(np.hypot(*(pose[:2] - self._key_pose[:2])))
            new_key = moved >= c.keyframe_m or turn >= math.radians(c.keyframe_deg)
        if new_key:
            self._key_pose = pose.copy()
        self.map.add(pts, new_keyframe=new_key)
        if self._win is not None:
            self.cost_w[self._win] = 0.0
        win = self._window(pose[:2])
        known = self.map.known(*win)
        lethal, _, _ = ground_step_obstacles(
            self.map.zmin[win], self.map.zmax[win], known, step_m=c.step_m,
            obstacle_height_m=c.obstacle_height_m, ground_window_cells=c.ground_window_cells,
        )  # fmt: skip
        if c.clearance_m > 0 and lethal.any():
            d = ndimage.distance_transform_edt(~lethal) * self.map.grid.resolution_m
            band = np.clip(1.0 - d / c.clearance_m, 0.0, 1.0)
        else:
            band = lethal.astype(np.float32)
        self.cost_w[win] = np.where(lethal, 2.0, band)
        self._win = win
        self._last_pose = pose.copy()

    def __call__(self, frame) -> CostMap:
        """The cost map at a :class:`~creste_lab.eval.costs.SimFrame` (true pose and time)."""
        pose = np.array([frame.x_m, frame.y_m, frame.yaw_rad], np.float64)
        if frame.t_s < self._last_t:
            self.reset()
        self._last_t = float(frame.t_s)
        jumped = (
            self._last_pose is not None
            and float(np.hypot(*(pose[:2] - self._last_pose[:2]))) > self.config.reperceive_jump_m
        )
        if self._last_pose is None or jumped or self._calls % self.config.period_ticks == 0:
            self.sense(frame.t_s, pose)
        self._calls += 1
        v = self._sampler(self.cost_w, 0.0, *pose)
        lethal = (v > 1.5) | self._agents.lethal(frame, self.grid, self._ego, self.config.window_m)
        return CostMap(np.minimum(v, 1.0).astype(np.float32), lethal, self.grid)

    @property
    def lethal_w(self) -> np.ndarray:
        """(ny, nx) bool detected cells of the map grid (``self.map.grid``, around the last sweep)."""
        return self.cost_w > 1.5

    def detected(self, xy_m: np.ndarray) -> np.ndarray:
        """(...,) bool: whether the map cell holding each world point (..., 2) is detected (lethal)."""
        ij, inside = self.map.grid.world_to_index(np.asarray(xy_m, np.float64))
        out = np.zeros(ij.shape[:-1], bool)
        out[inside] = self.cost_w[ij[inside][:, 0], ij[inside][:, 1]] > 1.5
        return out
