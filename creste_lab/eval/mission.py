"""Closed-loop missions in the embedded world: a unicycle robot, the navigator, a simulated operator.

A :class:`Mission` is an OSM walking route (start → goal, :func:`make_missions` draws them from the
walk graph) with the navigator's 10 m subgoals and the evaluation subgoals the metrics count.
:func:`run_mission` drives it at 10 Hz:

1. the robot (kinematic unicycle, exact constant-curvature integration over a tick,
   :func:`unicycle_step`) gets a noisy GPS position (first-order Gauss–Markov per axis, as
   :func:`creste_lab.sim.gps.gauss_markov_noise`, σ 1.5 m, τ 5 s) and a noisy heading;
2. the :class:`~creste_lab.planning.navigator.Navigator` (with the cost source under test) returns
   ``(v, ω)``;
3. the robot moves; the :class:`Operator` watches it and intervenes when one of its rules fires,
   resetting the robot onto the route.

**Operator rules** (:class:`OperatorConfig`; checked after each move, in this order; none fires
within ``grace_s`` after a reset):

- ``"road"``: the robot's centre is on a :attr:`Terrain.ROAD` cell (the road outside a crosswalk),
  or on a +inf cell of the hidden cost that only the road makes lethal (the edge of a crosswalk or
  ramp, within the cost's 0.3 m inflation of the carriageway);
- ``"lethal"``: the centre is on a cell whose hidden cost is +inf because of a curb, obstacle,
  building or unknown ground within the inflation, or the robot, moving faster than
  ``collision_speed_mps`` towards it, closing in on it, and faster than the agent moves towards it, comes
  within ``agent_margin_m`` of a moving agent's box (detail ``"agent"``; a pedestrian walking into a
  braking robot, or overtaking it, is not the robot's fault: the planner is reactive, as the paper's);
- ``"grass_dirt"``: the robot has stayed more than ``max_offpath_s`` on grass or dirt while paving
  (sidewalk, footway, crosswalk, ramp) lay within ``paved_near_m`` — unpaved park paths with no
  paving nearby are allowed;
- ``"no_arc"``: the navigator has reported no feasible arc for ``blocked_s``;
- ``"no_progress"``: the progress along the route has not grown by ``min_progress_m`` in
  ``no_progress_s``.

With ``preemptive=True`` the operator also intervenes *before* the move when the arc the navigator
chose would bring the robot's centre onto the road or a lethal cell within ``preempt_horizon_s``
(:meth:`Operator.check_plan`; detail ``"ahead: …"``), as a safety driver takes over before the curb.

**Fault**: every intervention carries who caused it (:meth:`Operator.fault_of`): ``"traffic"`` when
moving agents caused it (a collision with an agent at least as fast as the robot, or with a slow or
stopped robot; agents blocking its arcs), else ``"robot"``. The paper excludes overrides for traffic;
:mod:`creste_lab.eval.metrics` counts them apart.

**Routes**: :func:`make_missions` snaps the OSM route onto paving (:func:`snap_route_to_paving`), so
that following the route is never what the grass or lethal rules penalise.

**Progress** is the station (arc length) of the robot's projection onto the route, searched in a
window around the current progress (so a route passing near itself cannot jump) and kept only
while the robot is within ``lateral_m`` of the route; it never decreases.

**Reset**: the operator carries the robot ``reset_advance_m`` further along the route than its
progress and puts it down, at rest and heading along the route, on the nearest *safe* cell (paved,
finite cost equal to its class cost, i.e. at least the 0.8 m soft margin away from anything lethal,
no agent within 1 m) within ``reset_search_m`` of the route there, trying further stations every
0.5 m if none is found. The carried distance does not count as distance driven.

**Evaluation subgoals**: the route split into ``ceil(L / eval_spacing_m)`` equal stretches; subgoal
``k`` (station ``s_k``, the last is the goal) is reached when the progress passes ``s_k − reach_tol_m``;
the goal, when the robot is within ``goal_radius_m`` of it and the progress within the same radius of the
route's end (a robot the navigator stops, by its GPS fix, 1.5 m short of the goal has arrived; the progress
guard keeps a route that passes near its own end from counting it early). The mission ends at the goal or
after ``time_factor × L / v_max + time_margin_s``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import networkx as nx
import numpy as np
from scipy import ndimage

from creste_lab.eval.costs import AgentObstacles, SimFrame, box_distance_m
from creste_lab.planning.global_planner import WalkGraph, densify, route_local
from creste_lab.planning.navigator import CostSource, NavCommand, Navigator, NavigatorConfig, NavObservation
from creste_lab.polyline import arc_length_m, polyline_length_m
from creste_lab.sim.cost import class_cost_lut, lethal_mask
from creste_lab.sim.gps import gauss_markov_noise
from creste_lab.sim.scene import Terrain, World

__all__ = [
    "FAULTS",
    "PAVED",
    "Intervention",
    "Mission",
    "MissionConfig",
    "MissionLog",
    "Operator",
    "OperatorConfig",
    "RouteProgress",
    "make_missions",
    "mission_from_route",
    "route_surface_fractions",
    "run_mission",
    "snap_route_to_paving",
    "unicycle_step",
]

log = logging.getLogger(__name__)

PAVED = (Terrain.SIDEWALK, Terrain.FOOTWAY, Terrain.CROSSWALK, Terrain.RAMP)
"""Surfaces the operator considers the robot's own."""
_OFFPATH = (Terrain.GRASS, Terrain.DIRT)
_BARRIERS = (Terrain.ROAD, Terrain.BUILDING, Terrain.UNKNOWN, Terrain.CURB)

MODES = ("arc", "rotate", "blocked", "arrived")
"""Navigator modes, in the order of the codes stored in :attr:`MissionLog.mode`."""
REASONS = ("lethal", "road", "grass_dirt", "no_progress", "no_arc")
"""Intervention reasons."""
FAULTS = ("robot", "traffic")
"""Who caused an intervention (:attr:`Intervention.fault`)."""


# --------------------------------------------------------------------------------------------
# Configuration and artefacts
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OperatorConfig:
    """The simulated operator's intervention rules and reset (module docstring)."""

    agent_margin_m: float = 0.3
    """Robot centre closer than this to an agent's box is a collision (the cost's inflation), metres."""
    collision_speed_mps: float = 0.1
    """Collisions count only while the robot moves faster than this, m/s."""
    max_offpath_s: float = 5.0
    """Longest stay on grass/dirt next to paving, seconds."""
    paved_near_m: float = 3.0
    """Grass/dirt counts as off-path when paving lies within this distance, metres."""
    blocked_s: float = 3.0
    """Longest wait with no feasible arc, seconds."""
    no_progress_s: float = 20.0
    """Window of the no-progress rule, seconds."""
    min_progress_m: float = 1.0
    """Progress needed within ``no_progress_s``, metres."""
    reset_advance_m: float = 3.0
    """How far past the progress the operator puts the robot back, metres along the route."""
    reset_search_m: float = 6.0
    """Largest distance from the route of the reset cell, metres."""
    grace_s: float = 1.0
    """No rule fires this long after a reset, seconds."""
    inflation_m: float = 0.3
    """Inflation of the world's hidden cost around lethal cells (``operator_cost``'s default), metres:
    an inflated-lethal cell with only road within it is reported as ``"road"``."""
    slow_speed_mps: float = 0.3
    """A robot at or below this speed is "slow": an agent it touches came to it (fault ``"traffic"``), m/s."""
    traffic_radius_m: float = 1.5
    """An agent's box this close to the robot's centre blocks its arcs (the fault rule of ``no_arc`` and
    ``no_progress``), metres."""
    traffic_window_s: float = 4.0
    """An agent touching the robot this long before an intervention makes it ``"traffic"``, seconds."""
    preemptive: bool = False
    """Also intervene *before* a violation: when the arc the navigator chose would bring the robot's
    centre onto the road or a lethal cell within ``preempt_horizon_s`` at its current speed."""
    preempt_horizon_s: float = 1.0
    """Look-ahead of the pre-emptive rule, seconds."""

    def __post_init__(self) -> None:
        for name in ("max_offpath_s", "blocked_s", "no_progress_s", "reset_search_m", "preempt_horizon_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"OperatorConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "agent_margin_m",
            "collision_speed_mps",
            "paved_near_m",
            "min_progress_m",
            "reset_advance_m",
            "grace_s",
            "slow_speed_mps",
            "traffic_radius_m",
            "traffic_window_s",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"OperatorConfig.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class MissionConfig:
    """Everything a closed-loop mission needs besides the world, the mission and the cost source."""

    navigator: NavigatorConfig = field(default_factory=NavigatorConfig)
    """The navigator under test (its speed config sets the tick, 0.1 s)."""
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    """The operator's rules."""
    gps_sigma_m: float = 1.5
    """Stationary σ of the GPS error per axis, metres (the sim's GPS model)."""
    gps_correlation_s: float = 5.0
    """Correlation time of the GPS error, seconds."""
    yaw_sigma_rad: float = 0.03
    """Stationary σ of the heading error (same Gauss–Markov model), rad."""
    eval_spacing_m: float = 10.0
    """Largest spacing of the evaluation subgoals along the route, metres."""
    reach_tol_m: float = 1.0
    """A subgoal counts as reached once the progress is within this of its station, metres."""
    goal_radius_m: float = 3.0
    """The goal is reached within this true distance, metres, once the progress is within it of the route's end
    (the navigator stops within ``NavigatorConfig.arrive_radius_m`` of its GPS fix)."""
    lateral_m: float = 8.0
    """Progress only counts while the robot is within this of the route, metres."""
    time_factor: float = 4.0
    """Time limit = ``time_factor × L / v_max + time_margin_s``."""
    time_margin_s: float = 60.0
    """See ``time_factor``, seconds."""

    def __post_init__(self) -> None:
        for name in ("eval_spacing_m", "goal_radius_m", "lateral_m", "time_factor"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MissionConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("gps_sigma_m", "gps_correlation_s", "yaw_sigma_rad", "reach_tol_m", "time_margin_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"MissionConfig.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class Mission:
    """One navigation task: follow an OSM route from its start to its goal."""

    name: str
    """Identifier, e.g. ``"kamppi_0"``."""
    route_xy_m: np.ndarray
    """(K, 2) float64 route polyline in the world frame, metres (start first)."""
    subgoals_xy_m: np.ndarray
    """(M, 2) the navigator's subgoals (``densify(route, 10 m)``)."""
    start_pose: np.ndarray
    """(3,) start (x_m, y_m, yaw_rad)."""

    def __post_init__(self) -> None:
        r = np.asarray(self.route_xy_m, np.float64)
        if r.ndim != 2 or r.shape[1] != 2 or len(r) < 2 or not np.all(np.isfinite(r)):
            raise ValueError(f"Mission.route_xy_m: expected finite (K >= 2, 2), got {r.shape}")
        if np.shape(self.start_pose) != (3,):
            raise ValueError(f"Mission.start_pose: expected (3,), got {np.shape(self.start_pose)}")

    @property
    def length_m(self) -> float:
        """Route length, metres."""
        return polyline_length_m(self.route_xy_m)


@dataclass(frozen=True)
class Intervention:
    """One operator intervention."""

    t_s: float
    """Time, seconds."""
    tick: int
    """Tick index (row of the log) at which it happened."""
    reason: str
    """One of :data:`REASONS`."""
    detail: str
    """Extra information (e.g. ``"agent"``, the terrain class)."""
    xy_before: tuple[float, float]
    """Where the robot was, world metres."""
    xy_after: tuple[float, float]
    """Where the operator put it."""
    station_after_m: float
    """Route station of the reset point, metres."""
    fault: str = "robot"
    """``"robot"`` (the navigator's fault) or ``"traffic"`` (caused by moving agents; rules in
    :meth:`Operator.fault_of`). The paper excludes overrides for traffic: the metrics count them apart."""


@dataclass(frozen=True, eq=False)
class MissionLog:
    """The replay record of one mission (one row per tick; save with :mod:`creste_lab.eval.replay`)."""

    mission: Mission
    """The mission."""
    method: str
    """Name of the cost source under test."""
    world_name: str
    """Area name."""
    t_s: np.ndarray
    """(T,) time of each tick, seconds."""
    pose: np.ndarray
    """(T, 3) true (x_m, y_m, yaw_rad) at each tick (before its command)."""
    gps_xy_m: np.ndarray
    """(T, 2) the GPS position the navigator saw."""
    v_mps: np.ndarray
    """(T,) commanded speed."""
    omega_rps: np.ndarray
    """(T,) commanded yaw rate."""
    mode: np.ndarray
    """(T,) int8 navigator mode, index into :data:`MODES`."""
    arc_index: np.ndarray
    """(T,) int16 chosen arc (−1: none)."""
    curvature_m_inv: np.ndarray
    """(T,) curvature of the chosen arc."""
    subgoal_index: np.ndarray
    """(T,) int32 the navigator's subgoal index (never decreases)."""
    progress_m: np.ndarray
    """(T,) route progress after the tick's move (and reset)."""
    eval_stations_m: np.ndarray
    """(N,) stations of the evaluation subgoals (the last is the route length)."""
    eval_xy_m: np.ndarray
    """(N, 2) their positions."""
    reached_t_s: np.ndarray
    """(N,) when each was reached (NaN: never)."""
    reached_by_reset: np.ndarray
    """(N,) bool: reached because a reset carried the robot past it."""
    interventions: tuple[Intervention, ...]
    """The interventions, in time order."""
    distance_m: float
    """Distance driven autonomously, metres."""
    duration_s: float
    """Mission time, seconds."""
    success: bool
    """Whether the goal was reached before the time limit."""


# --------------------------------------------------------------------------------------------
# Kinematics and route progress
# --------------------------------------------------------------------------------------------


def unicycle_step(pose: np.ndarray, v_mps: float, omega_rps: float, dt_s: float) -> np.ndarray:
    """Pose after driving ``(v, ω)`` for ``dt_s`` (exact: a constant-curvature arc, or a turn in place).

    Example:
        >>> np.round(unicycle_step(np.array([0.0, 0.0, 0.0]), 1.0, math.pi / 2, 1.0), 6).tolist()
        [0.63662, 0.63662, 1.570796]
    """
    x, y, th = (float(v) for v in pose)
    th2 = th + omega_rps * dt_s
    if abs(omega_rps) < 1e-9:
        x, y = x + v_mps * dt_s * math.cos(th), y + v_mps * dt_s * math.sin(th)
    else:
        r = v_mps / omega_rps
        x, y = x + r * (math.sin(th2) - math.sin(th)), y - r * (math.cos(th2) - math.cos(th))
    th2 = (th2 + math.pi) % (2 * math.pi) - math.pi
    return np.array([x, y, th2])


class RouteProgress:
    """Stations along a route polyline: projection of the robot in a window, and points at stations."""

    def __init__(self, route_xy_m: np.ndarray, step_m: float = 0.25) -> None:
        """Sample ``route_xy_m`` every ``step_m``."""
        xy = np.asarray(route_xy_m, np.float64)
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        xy = np.concatenate([xy[:1], xy[1:][seg > 1e-9]])
        s = arc_length_m(xy)
        self.length_m = float(s[-1])
        self._s_vert, self._xy = s, xy
        self.stations = np.append(np.arange(0.0, self.length_m, step_m), self.length_m)
        self.points = self.at(self.stations)

    def at(self, s_m: np.ndarray | float) -> np.ndarray:
        """(..., 2) route points at stations ``s_m`` (clamped to the route)."""
        s = np.clip(np.asarray(s_m, np.float64), 0.0, self.length_m)
        return np.stack([np.interp(s, self._s_vert, self._xy[:, 0]), np.interp(s, self._s_vert, self._xy[:, 1])], -1)

    def tangent_yaw(self, s_m: float) -> float:
        """Heading of the route at station ``s_m``, rad."""
        a, b = self.at(max(s_m - 0.5, 0.0)), self.at(min(s_m + 0.5, self.length_m))
        d = b - a
        return math.atan2(d[1], d[0]) if np.hypot(*d) > 1e-9 else 0.0

    def project(
        self, xy: np.ndarray, around_m: float, back_m: float = 10.0, ahead_m: float = 20.0
    ) -> tuple[float, float]:
        """(station, distance) of the nearest route sample to ``xy`` within ``[around − back, around + ahead]``."""
        lo = int(np.searchsorted(self.stations, around_m - back_m))
        hi = int(np.searchsorted(self.stations, around_m + ahead_m, side="right"))
        lo, hi = min(lo, len(self.stations) - 1), max(hi, lo + 1)
        d = np.hypot(*(self.points[lo:hi] - np.asarray(xy, np.float64)).T)
        k = int(np.argmin(d))
        return float(self.stations[lo + k]), float(d[k])


# --------------------------------------------------------------------------------------------
# The operator
# --------------------------------------------------------------------------------------------


def _drives_into(box, xy: np.ndarray, velocity: np.ndarray, agent_velocity: np.ndarray, min_speed: float) -> bool:
    """Whether the robot drives into the box: along the direction to the box's nearest point (its centre
    when inside) the two close in on each other faster than ``min_speed``, and the robot moves towards
    the agent faster than ``min_speed`` and faster than the agent moves towards the robot; so an
    agent overtaking the robot or walking into it does not count."""
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    d = xy - np.asarray(box.xy_m)
    u = float(np.clip(d[0] * c + d[1] * s, -box.length_m / 2, box.length_m / 2))
    v = float(np.clip(-d[0] * s + d[1] * c, -box.width_m / 2, box.width_m / 2))
    n = np.asarray(box.xy_m) + u * np.array([c, s]) + v * np.array([-s, c]) - xy
    if np.hypot(*n) < 1e-6:
        n = np.asarray(box.xy_m) - xy
    norm = float(np.hypot(*n))
    if norm < 1e-9:
        return False
    toward = float(velocity @ n) / norm  # robot's speed towards the agent
    agent_toward = -float(agent_velocity @ n) / norm  # agent's speed towards the robot
    # they close in on each other, and mostly because of the robot
    return toward + agent_toward > min_speed and toward > max(min_speed, agent_toward)


class Operator:
    """The simulated safety operator: watches the robot, decides interventions, resets the robot.

    Stateful (timers); :meth:`check` is called once per tick after the robot moved.
    """

    def __init__(self, world: World, route: RouteProgress, config: OperatorConfig = OperatorConfig(),
                 agents: AgentObstacles | None = None) -> None:  # fmt: skip
        """Operator of ``world`` for a mission along ``route``."""
        self.world = world
        self.route = route
        self.config = config
        self.agents = agents if agents is not None else AgentObstacles(None)
        lut = class_cost_lut()
        t = world.terrain
        paved = np.isin(t, np.array([int(c) for c in PAVED], np.uint8))
        self._safe = paved & np.isfinite(world.cost) & (world.cost <= lut[t] + 1e-4)
        # Lethal causes other than the carriageway (curbs, obstacles, buildings, unknown ground): an
        # inflated-lethal cell near only road cells means the robot is leaving the crosswalk / sidewalk
        # onto the road, which is reported as "road".
        self._hard = lethal_mask(t, world.height_m, world.ground_m) & (t != int(Terrain.ROAD))
        self._paved = paved
        self._offpath_s = 0.0
        self._blocked_s = 0.0
        self._last_reset_t = -math.inf
        self._progress_t = 0.0
        self._progress_ref = 0.0
        self._contact_t = -math.inf  # last time an agent touched the robot (any cause)
        self._collider_speed = 0.0  # speed of the agent of the last "agent" collision, m/s
        self._near: list[tuple[float, bool]] = []  # (t, an agent within traffic_radius_m) of recent ticks

    def _cell(self, layer: np.ndarray, xy: np.ndarray, fill):
        ij, inside = self.world.grid.world_to_index(np.asarray(xy, np.float64).reshape(1, 2))
        return layer[ij[0, 0], ij[0, 1]] if inside[0] else fill

    def _paved_within(self, xy: np.ndarray, radius_m: float) -> bool:
        g = self.world.grid
        ij = g.world_to_index(np.asarray(xy, np.float64).reshape(1, 2))[0][0]
        r = math.ceil(radius_m / g.resolution_m)
        i0, i1 = max(ij[0] - r, 0), min(ij[0] + r + 1, g.ny)
        j0, j1 = max(ij[1] - r, 0), min(ij[1] + r + 1, g.nx)
        if i0 >= i1 or j0 >= j1:
            return False
        win = self._paved[i0:i1, j0:j1]
        if not win.any():
            return False
        ii, jj = np.nonzero(win)
        c = g.cell_to_world(np.stack([ii + i0, jj + j0], -1))
        return bool(np.min(np.hypot(*(c - np.asarray(xy)).T)) <= radius_m)

    def _hard_within(self, xy: np.ndarray, radius_m: float) -> bool:
        """Whether a non-road lethal cell (or the raster's edge) lies within ``radius_m`` (+ half a cell) of ``xy``."""
        g = self.world.grid
        ij = g.world_to_index(np.asarray(xy, np.float64).reshape(1, 2))[0][0]
        r = math.ceil(radius_m / g.resolution_m) + 1
        i0, i1, j0, j1 = ij[0] - r, ij[0] + r + 1, ij[1] - r, ij[1] + r + 1
        if i0 < 0 or j0 < 0 or i1 > g.ny or j1 > g.nx:
            return True
        ii, jj = np.nonzero(self._hard[i0:i1, j0:j1])
        if not len(ii):
            return False
        cells = g.cell_to_world(np.stack([ii + i0, jj + j0], -1))
        return bool(np.min(np.hypot(*(cells - np.asarray(xy)).T)) <= radius_m + 0.75 * g.resolution_m)

    def start(self, t_s: float, progress_m: float) -> None:
        """Reset the timers (mission start, or after a reset) at time ``t_s``."""
        self._offpath_s = 0.0
        self._blocked_s = 0.0
        self._progress_t = t_s
        self._progress_ref = progress_m
        self._near = []
        self._contact_t = -math.inf

    def _watch_agents(self, t_s: float, xy: np.ndarray) -> None:
        """Record whether an agent is near the robot, and whether one touches it (for :meth:`fault_of`)."""
        c = self.config
        near = touch = False
        for b in self.agents.boxes_near(t_s, xy, max(c.traffic_radius_m, c.agent_margin_m) + 1.0):
            d = float(box_distance_m(b, xy))
            near |= d <= c.traffic_radius_m
            touch |= d <= c.agent_margin_m
        if touch:
            self._contact_t = t_s
        self._near.append((t_s, near))
        horizon = max(c.blocked_s, c.traffic_window_s) + 1.0
        while self._near and self._near[0][0] < t_s - horizon:
            self._near.pop(0)

    def fault_of(self, reason: str, detail: str, t_s: float, v_mps: float) -> str:
        """Who caused an intervention that fires now: ``"traffic"`` (moving agents) or ``"robot"``.

        ``"traffic"`` when (1) it is a collision with an agent (``"lethal"``, ``"agent"``) while the robot
        was slow (``v ≤ slow_speed_mps``: braking or creeping) or the agent moved at least as fast as the
        robot (the agent came to it: a car on a crossing, a pedestrian walking across its path; the
        planner is reactive, as the paper's); or (2) it is
        ``"no_arc"`` / ``"no_progress"`` and an agent touched the robot (its box within
        ``agent_margin_m`` of the centre, whoever moved) in the last ``traffic_window_s``, or an agent's
        box was within ``traffic_radius_m`` of the robot in at least half of the ticks of the last
        ``blocked_s`` (agents blocking its arcs). Everything else is the robot's fault (road, grass,
        curbs, obstacles, and driving into a slower agent). Timers restart with :meth:`start`.

        Args:
            reason: the intervention's reason.
            detail: its detail.
            t_s: its time, seconds.
            v_mps: the robot's speed in the tick before, m/s.
        """
        c = self.config
        if reason == "lethal" and detail == "agent":
            if abs(v_mps) <= c.slow_speed_mps or self._collider_speed >= abs(v_mps):
                return "traffic"
            return "robot"
        if reason in ("no_arc", "no_progress"):
            if t_s - self._contact_t <= c.traffic_window_s:
                return "traffic"
            recent = [n for t, n in self._near if t > t_s - c.blocked_s - 1e-9]
            if recent and 2 * sum(recent) >= len(recent):
                return "traffic"
        return "robot"

    def check_plan(self, t_s: float, pose: np.ndarray, curvature_m_inv: float, v_mps: float) -> tuple[str, str] | None:
        """The pre-emptive rule: ``(reason, detail)`` when the chosen arc would soon break a rule, else ``None``.

        The arc of curvature ``curvature_m_inv`` from the true ``pose`` is followed for
        ``max(v, 0.3 m/s) × preempt_horizon_s`` (sampled every 0.1 m, the start excluded); the first sample
        on the road (``"road"``, detail ``"ahead: ROAD"``) or on a lethal cell of the hidden cost
        (``"lethal"`` / ``"road"`` as :meth:`check` would say, detail ``"ahead: …"``) fires. Off during the
        grace period.
        """
        from creste_lab.planning.arcs import ArcSet

        c = self.config
        if t_s - self._last_reset_t < c.grace_s:
            return None
        reach = max(abs(v_mps), 0.3) * c.preempt_horizon_s
        s = np.arange(1, max(1, math.ceil(reach / 0.1)) + 1) * min(0.1, reach)
        ego = ArcSet.pose_at(np.array(float(curvature_m_inv)), s)[:, :2]
        cy, sy = math.cos(pose[2]), math.sin(pose[2])
        pts = np.stack([pose[0] + cy * ego[:, 0] - sy * ego[:, 1], pose[1] + sy * ego[:, 0] + cy * ego[:, 1]], -1)
        g = self.world.grid
        ij, inside = g.world_to_index(pts)
        for k in range(len(pts)):
            if not inside[k]:
                return "lethal", "ahead: outside the map"
            terr = int(self.world.terrain[ij[k, 0], ij[k, 1]])
            if terr == int(Terrain.ROAD):
                return "road", "ahead: ROAD"
            if not math.isfinite(float(self.world.cost[ij[k, 0], ij[k, 1]])):
                name = Terrain(terr).name if terr < len(Terrain) else str(terr)
                if self._hard_within(pts[k], c.inflation_m):
                    return "lethal", f"ahead: {name}"
                return "road", f"ahead: edge of {name}"
        return None

    def check(
        self, t_s: float, pose: np.ndarray, v_mps: float, mode: str, progress_m: float, dt_s: float
    ) -> tuple[str, str] | None:
        """The ``(reason, detail)`` of an intervention now, or ``None`` (rules in the module docstring).

        Args:
            t_s: time after the move, seconds.
            pose: (3,) true pose after the move.
            v_mps: speed driven during the tick.
            mode: the navigator's mode this tick.
            progress_m: route progress after the move.
            dt_s: tick length, seconds.
        """
        c = self.config
        xy = np.asarray(pose[:2], np.float64)
        self._watch_agents(t_s, xy)
        if progress_m >= self._progress_ref + c.min_progress_m:
            self._progress_ref, self._progress_t = progress_m, t_s
        terr = int(self._cell(self.world.terrain, xy, int(Terrain.UNKNOWN)))
        if terr in (int(Terrain.GRASS), int(Terrain.DIRT)) and self._paved_within(xy, c.paved_near_m):
            self._offpath_s += dt_s
        else:
            self._offpath_s = 0.0
        self._blocked_s = self._blocked_s + dt_s if mode == "blocked" else 0.0
        if t_s - self._last_reset_t < c.grace_s:
            return None
        if terr == int(Terrain.ROAD):
            return "road", "ROAD"
        if not math.isfinite(float(self._cell(self.world.cost, xy, np.inf))):
            name = Terrain(terr).name if terr < len(Terrain) else str(terr)
            return ("lethal", name) if self._hard_within(xy, c.inflation_m) else ("road", f"edge of {name}")
        if v_mps > c.collision_speed_mps:
            vel = v_mps * np.array([math.cos(pose[2]), math.sin(pose[2])])
            for b in self.agents.boxes_near(t_s, xy, 3.0):
                v_agent = self.agents.velocity(b, t_s)
                if float(box_distance_m(b, xy)) <= c.agent_margin_m and _drives_into(
                    b, xy, vel, v_agent, c.collision_speed_mps
                ):
                    self._collider_speed = float(np.hypot(*v_agent))
                    return "lethal", "agent"
        if self._offpath_s > c.max_offpath_s:
            return "grass_dirt", Terrain(terr).name
        if self._blocked_s > c.blocked_s:
            return "no_arc", ""
        if t_s - self._progress_t > c.no_progress_s:
            return "no_progress", ""
        return None

    def reset_pose(self, t_s: float, progress_m: float) -> tuple[np.ndarray, float]:
        """Where the operator puts the robot down: ``(pose (3,), station)`` (module docstring)."""
        c = self.config
        g = self.world.grid
        s = min(progress_m + c.reset_advance_m, self.route.length_m)
        r = math.ceil(c.reset_search_m / g.resolution_m)
        while True:
            p = self.route.at(s)
            ij = g.world_to_index(p.reshape(1, 2))[0][0]
            i0, i1 = max(ij[0] - r, 0), min(ij[0] + r + 1, g.ny)
            j0, j1 = max(ij[1] - r, 0), min(ij[1] + r + 1, g.nx)
            if i0 < i1 and j0 < j1:
                ii, jj = np.nonzero(self._safe[i0:i1, j0:j1])
                if len(ii):
                    cells = g.cell_to_world(np.stack([ii + i0, jj + j0], -1))
                    d = np.hypot(*(cells - p).T)
                    for k in np.argsort(d)[:50].tolist():
                        if d[k] > c.reset_search_m:
                            break
                        q = cells[k]
                        if all(float(box_distance_m(b, q)) > 1.0 for b in self.agents.boxes_near(t_s, q, 3.0)):
                            self._last_reset_t = t_s
                            return np.array([q[0], q[1], self.route.tangent_yaw(s)]), s
            if s >= self.route.length_m:
                break
            s = min(s + 0.5, self.route.length_m)
        log.warning(
            "Operator.reset_pose: no safe cell near the route after station %.1f m; using the route point", progress_m
        )
        self._last_reset_t = t_s
        p = self.route.at(s)
        return np.array([p[0], p[1], self.route.tangent_yaw(s)]), s


# --------------------------------------------------------------------------------------------
# Missions
# --------------------------------------------------------------------------------------------


class _RouteSurfaces:
    """Per-world rasters the route snapping reads (built once per world: three distance transforms)."""

    def __init__(self, world: World, paved_near_m: float) -> None:
        self.world = world
        g = world.grid
        t = world.terrain
        finite = np.isfinite(world.cost)
        paved = np.isin(t, np.array([int(c) for c in PAVED], np.uint8))
        offpath = np.isin(t, np.array([int(c) for c in _OFFPATH], np.uint8))
        d_paved = ndimage.distance_transform_edt(~paved) * g.resolution_m
        self.offpath = offpath & (d_paved <= paved_near_m)  # grass / dirt the operator's grass rule watches
        self.far_offpath = offpath & ~self.offpath & finite  # unpaved park paths: allowed
        self.lethal = ~finite
        # Lethal because of a barrier (road, curb step, building, unknown ground), not a small column.
        barrier = np.isin(t, np.array([int(c) for c in _BARRIERS], np.uint8))
        barrier |= lethal_mask(np.full(t.shape, int(Terrain.SIDEWALK), np.uint8), world.ground_m, world.ground_m)
        d_barrier = ndimage.distance_transform_edt(~barrier) * g.resolution_m
        self.barrier = self.lethal & (d_barrier <= 0.3 + 0.5 * g.resolution_m)
        self.ok = (paved & finite) | self.far_offpath
        self._targets = []
        target = paved & finite  # paving the operator accepts the robot's centre on
        if target.any():
            d, idx = ndimage.distance_transform_edt(~target, return_indices=True)
            self._targets.append((d * g.resolution_m, idx))

    def classes(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(ok, off-path grass/dirt, lethal, grass/dirt far from paving) masks of world points (outside: lethal)."""
        ij, inside = self.world.grid.world_to_index(pts)
        i, j = np.where(inside, ij[:, 0], 0), np.where(inside, ij[:, 1], 0)
        ok, off, far = inside & self.ok[i, j], inside & self.offpath[i, j], inside & self.far_offpath[i, j]
        return ok, off, ~inside | self.lethal[i, j], far

    def barriers(self, pts: np.ndarray) -> np.ndarray:
        """Mask of world points on lethal cells of a barrier (road, curb, building, unknown; outside: True)."""
        ij, inside = self.world.grid.world_to_index(pts)
        return ~inside | self.barrier[np.where(inside, ij[:, 0], 0), np.where(inside, ij[:, 1], 0)]

    def nearest_paving(self, xy: np.ndarray, radius_m: float) -> np.ndarray | None:
        """Centre of the nearest finite-cost paved cell within ``radius_m`` of ``xy``, or ``None``."""
        ij, inside = self.world.grid.world_to_index(np.asarray(xy, np.float64).reshape(1, 2))
        if not inside[0]:
            return None
        i, j = int(ij[0, 0]), int(ij[0, 1])
        for d, idx in self._targets:
            if d[i, j] <= radius_m:
                return self.world.grid.cell_to_world(np.array([idx[0][i, j], idx[1][i, j]]))
        return None


def _long_runs(mask: np.ndarray, n: float) -> np.ndarray:
    """(N,) bool: the samples of ``mask`` (1-D bool) that belong to a run of more than ``n`` consecutive True."""
    out = np.zeros(len(mask), bool)
    k = 0
    m = mask.tolist()
    while k < len(m):
        if not m[k]:
            k += 1
            continue
        e = k
        while e < len(m) and m[e]:
            e += 1
        if e - k > n:
            out[k:e] = True
        k = e
    return out


def _simplify(xy: np.ndarray, tol_m: float) -> np.ndarray:
    """Douglas–Peucker simplification of a polyline (K, 2): the vertices within ``tol_m`` of the kept line go."""
    xy = np.asarray(xy, np.float64)
    if len(xy) < 3 or tol_m <= 0:
        return xy
    keep = np.zeros(len(xy), bool)
    keep[[0, -1]] = True
    stack = [(0, len(xy) - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        p, q = xy[a], xy[b]
        d = q - p
        n = float(np.hypot(*d))
        r = xy[a + 1 : b] - p
        dist = np.abs(r[:, 0] * d[1] - r[:, 1] * d[0]) / n if n > 1e-12 else np.hypot(r[:, 0], r[:, 1])
        k = int(np.argmax(dist))
        if dist[k] > tol_m:
            keep[a + 1 + k] = True
            stack += [(a, a + 1 + k), (a + 1 + k, b)]
    return xy[keep]


def _short_gaps(move: np.ndarray, fillable: np.ndarray, n: int) -> np.ndarray:
    """(N,) bool: ``fillable`` samples in runs of at most ``n`` not-``move`` samples with ``move`` on both sides."""
    out = np.zeros(len(move), bool)
    idx = np.flatnonzero(move)
    for a, b in zip(idx[:-1].tolist(), idx[1:].tolist()):
        if 1 < b - a <= n + 1 and fillable[a + 1 : b].all():
            out[a + 1 : b] = True
    return out


def _runs_longer(mask: np.ndarray, n: int) -> bool:
    """Whether ``mask`` (1-D bool) holds a run of more than ``n`` consecutive True."""
    run = 0
    for v in mask.tolist():
        run = run + 1 if v else 0
        if run > n:
            return True
    return False


def route_surface_fractions(world: World, route_xy_m: np.ndarray, *, paved_near_m: float = 3.0, step_m: float = 0.2,
                            _surfaces: _RouteSurfaces | None = None) -> dict[str, float]:  # fmt: skip
    """Fractions of a route's length on each kind of surface (sampled every ``step_m``).

    Returns:
        ``{"grass_dirt": on grass or dirt, "offpath": on grass or dirt with paving within
        ``paved_near_m`` (what the operator's grass rule penalises), "lethal": on a +inf cell of the
        hidden cost (road, curb, building, the inflation), "ok": where the operator accepts the robot's
        centre (finite paving, or grass/dirt far from paving)}``.
    """
    surf = _surfaces if _surfaces is not None else _RouteSurfaces(world, paved_near_m)
    pts = RouteProgress(route_xy_m, step_m).points
    ok, off, leth, far = surf.classes(pts)
    n = max(len(pts), 1)
    return {"grass_dirt": float((off | far).sum() / n), "offpath": float(off.sum() / n),
            "lethal": float(leth.sum() / n), "ok": float(ok.sum() / n)}  # fmt: skip


def snap_route_to_paving(
    world: World,
    route_xy_m: np.ndarray,
    *,
    snap_radius_m: float = 3.0,
    paved_near_m: float = 3.0,
    step_m: float = 0.5,
    max_lethal_m: float = 1.2,
    max_barrier_m: float = 0.4,
    max_offpath_m: float = 3.5,
    max_detour: float = 1.1,
    simplify_m: float = 0.3,
    _surfaces: _RouteSurfaces | None = None,
) -> np.ndarray | None:
    """Move the route points the operator would not accept onto the nearest paving, or ``None`` when impossible.

    OSM route lines often run over the grass beside a footway or through the inflation of a curb,
    where the operator penalises a robot that follows them. The route is resampled every ``step_m``;
    a sample on a +inf cell of the hidden cost (road, curb, building), and every sample of a stretch
    longer than ``max_offpath_m / 2`` on *penalised* grass/dirt (paving within ``paved_near_m``: the
    operator's grass rule, which fires after 5 s, i.e. 5 m at full speed), moves to the centre of the
    nearest paved cell of finite cost within ``snap_radius_m``; this repeats (up to three times) on the
    resampled result, whose straight pieces between snapped samples may cross grass again. Grass or
    dirt far from paving (an unpaved park path, which the operator allows) and short penalised
    stretches stay, except that allowed stretches shorter than ``max_offpath_m`` between moved samples
    move too (within ``snap_radius_m + paved_near_m``: a path running about ``paved_near_m`` from the
    paving would otherwise zigzag between the two). The snapped line is simplified (Douglas–Peucker,
    ``simplify_m``), so that its cell-sized jitter does not become subgoal corners. The result is
    rejected when it is more than ``max_detour`` times as long as the route (it weaves in and out of
    paved patches beside a gravel path), when a sample cannot be snapped, or when, checked every 0.2 m, it still crosses in one
    stretch more than ``max_barrier_m`` of the lethal band of a barrier (road, curb step, building:
    e.g. a snapped stretch that jumps a curb), ``max_lethal_m`` of any lethal cells (a pole or a bench
    on the line, which the planner goes round) or ``max_offpath_m`` of penalised grass.

    Args:
        world: the world (terrain and hidden cost).
        route_xy_m: (K, 2) route polyline, world metres.
        snap_radius_m: farthest move of a sample, metres.
        paved_near_m: the operator's ``paved_near_m``, metres.
        step_m: resampling step, metres.
        max_lethal_m: longest lethal stretch left, metres.
        max_barrier_m: longest stretch left in the lethal band of a road, curb, building or unknown ground, metres.
        max_offpath_m: longest penalised grass stretch left, metres.
        max_detour: largest ratio of the snapped to the original length.
        simplify_m: tolerance of the Douglas–Peucker simplification of the snapped line, metres.

    Returns:
        The snapped (M, 2) polyline (start and end are kept when acceptable), or ``None``.

    Raises:
        ValueError: on a non-positive ``snap_radius_m`` or ``step_m``.
    """
    if not snap_radius_m > 0 or not step_m > 0:
        raise ValueError(f"snap_route_to_paving: snap_radius_m and step_m must be > 0, got {snap_radius_m}, {step_m}")
    surf = _surfaces if _surfaces is not None else _RouteSurfaces(world, paved_near_m)
    pts = np.asarray(route_xy_m, np.float64)
    for _ in range(3):  # the straight lines between snapped samples may cross grass again: snap those too
        pts = RouteProgress(pts, step_m).points.copy()
        _, off, leth, far = surf.classes(pts)
        move = leth | _long_runs(off, 0.5 * max_offpath_m / step_m)
        # A path running about paved_near_m from the paving flips between penalised and allowed
        # samples; short allowed gaps between moved samples move too (with a longer reach), or the
        # snapped route would zigzag between the paving and the path.
        gap = _short_gaps(move, far, round(max_offpath_m / step_m))
        if not (move | gap).any():
            break
        for k in np.flatnonzero(move | gap).tolist():
            q = surf.nearest_paving(pts[k], snap_radius_m + (paved_near_m if gap[k] else 0.0))
            if q is None and gap[k]:
                continue
            if q is None:
                log.debug("snap_route_to_paving: no paving within %.1f m of route point %s", snap_radius_m, pts[k])
                return None
            pts[k] = q
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-9])
        pts = pts[keep]
        if len(pts) < 2:
            return None
    # The snapped samples jitter by a cell; densify() would put a subgoal at every jitter (a "corner").
    pts = _simplify(pts, simplify_m)
    if RouteProgress(pts).length_m > max_detour * RouteProgress(route_xy_m).length_m:
        log.debug("snap_route_to_paving: the snapped route weaves (longer than %.2f x the route)", max_detour)
        return None
    fine = RouteProgress(pts, 0.2).points
    _, off, leth, _ = surf.classes(fine)
    bar = surf.barriers(fine)
    if (_runs_longer(bar, round(max_barrier_m / 0.2)) or _runs_longer(leth, round(max_lethal_m / 0.2))
            or _runs_longer(off, round(max_offpath_m / 0.2))):  # fmt: skip
        log.debug("snap_route_to_paving: the snapped route still crosses lethal cells or penalised grass")
        return None
    return pts


def mission_from_route(
    name: str,
    route_xy_m: np.ndarray,
    *,
    subgoal_spacing_m: float = 10.0,
    world: World | None = None,
    snap_radius_m: float = 3.0,
) -> Mission:
    """A :class:`Mission` along a route polyline; the robot starts at its start, facing 3 m along it.

    With ``world`` the route is first snapped onto paving (:func:`snap_route_to_paving`).

    Raises:
        ValueError: when ``world`` is given and the route cannot be snapped.
    """
    if world is not None:
        snapped = snap_route_to_paving(world, route_xy_m, snap_radius_m=snap_radius_m)
        if snapped is None:
            raise ValueError(
                f"mission_from_route: route {name!r} cannot be snapped onto paving within {snap_radius_m} m"
            )
        route_xy_m = snapped
    rp = RouteProgress(route_xy_m)
    p0 = rp.at(0.0)
    yaw = math.atan2(*(rp.at(3.0) - p0)[::-1])
    route = np.asarray(route_xy_m, np.float64)
    return Mission(name, route, densify(route, subgoal_spacing_m), np.array([p0[0], p0[1], yaw]))


def make_missions(
    world: World,
    graph: WalkGraph,
    rng: np.random.Generator,
    *,
    count: int,
    length_m: tuple[float, float] = (80.0, 160.0),
    margin_m: float = 15.0,
    max_tries: int = 200,
    snap_radius_m: float | None = 3.0,
) -> list[Mission]:
    """Draw missions on the walk graph: start and goal are graph nodes on safe paving inside the world.

    The start node is drawn among nodes whose world cell is paved, at least 0.8 m from anything
    lethal, and ``margin_m`` inside the raster; the goal among such nodes whose route distance lies in
    ``length_m``; the route is :func:`~creste_lab.planning.global_planner.route_local` between them
    and must stay ``margin_m`` inside the raster (so the BEV sees the world). With ``snap_radius_m``
    the route is snapped onto paving (:func:`snap_route_to_paving`, so that the route and the
    operator's grass and lethal rules agree) and a draw whose route cannot be snapped is rejected.
    Deterministic given ``rng``.

    Args:
        world: the world (its ``geo`` must be the graph's frame).
        graph: the walk graph (``build_walk_graph(read_osm(), geo=world.geo)``).
        rng: random generator (consumed).
        count: number of missions.
        length_m: (min, max) route length, metres.
        margin_m: distance the route keeps from the raster's edge, metres.
        max_tries: draws before giving up.
        snap_radius_m: farthest snap of a route point onto paving, metres (``None``: the raw OSM route).

    Returns:
        ``count`` missions named ``f"{world.name}_{i}"``.

    Raises:
        ValueError: if the graph is in another frame or not enough missions were found.
    """
    if graph.geo != world.geo:
        raise ValueError("make_missions: the walk graph must be built in the world's frame (geo=world.geo)")
    x0, x1, y0, y1 = world.grid.extent_m
    xy = graph.node_xy_m
    inside = (
        (xy[:, 0] > x0 + margin_m)
        & (xy[:, 0] < x1 - margin_m)
        & (xy[:, 1] > y0 + margin_m)
        & (xy[:, 1] < y1 - margin_m)
    )
    lut = class_cost_lut()
    ij, ok = world.grid.world_to_index(xy)
    safe = np.zeros(len(xy), bool)
    idx = np.flatnonzero(inside & ok)
    t = world.terrain[ij[idx, 0], ij[idx, 1]]
    cst = world.cost[ij[idx, 0], ij[idx, 1]]
    safe[idx] = np.isin(t, np.array([int(c) for c in PAVED], np.uint8)) & np.isfinite(cst) & (cst <= lut[t] + 1e-4)
    cand = graph.node_ids[safe]
    if len(cand) < 2:
        raise ValueError(f"make_missions: fewer than 2 walk-graph nodes on safe paving inside world {world.name!r}")
    cand_set = set(cand.tolist())
    surf = _RouteSurfaces(world, OperatorConfig().paved_near_m) if snap_radius_m is not None else None
    lo, hi = length_m
    out: list[Mission] = []
    for _ in range(max_tries):
        if len(out) == count:
            break
        s = int(cand[rng.integers(len(cand))])
        dist = nx.single_source_dijkstra_path_length(graph.graph, s, cutoff=hi, weight="length_m")
        goals = sorted(n for n, d in dist.items() if lo <= d <= hi and n in cand_set)
        if not goals:
            continue
        g = goals[int(rng.integers(len(goals)))]
        r = route_local(graph, graph.xy_of(s), graph.xy_of(g))
        pts = RouteProgress(r.xy_m, 1.0).points
        if not np.all((pts[:, 0] > x0 + margin_m) & (pts[:, 0] < x1 - margin_m)
                      & (pts[:, 1] > y0 + margin_m) & (pts[:, 1] < y1 - margin_m)):  # fmt: skip
            continue
        route = r.xy_m
        if surf is not None and snap_radius_m is not None:  # both set or both None (above)
            snapped = snap_route_to_paving(world, route, snap_radius_m=snap_radius_m, _surfaces=surf)
            if snapped is None:
                log.debug("make_missions: route %d -> %d cannot be snapped onto paving; drawing again", s, g)
                continue
            route = snapped
        out.append(mission_from_route(f"{world.name}_{len(out)}", route))
    if len(out) < count:
        raise ValueError(f"make_missions: found {len(out)} of {count} missions in {length_m} m on world {world.name!r}")
    return out


def run_mission(
    world: World,
    mission: Mission,
    cost_source: CostSource,
    rng: np.random.Generator,
    *,
    agents: AgentObstacles | None = None,
    config: MissionConfig = MissionConfig(),
    method: str = "",
) -> MissionLog:
    """Drive one mission closed-loop and record it (module docstring).

    Args:
        world: the world the robot drives in (the operator reads its hidden cost).
        mission: the mission.
        cost_source: what the navigator plans on (oracle, geometric, learned …).
        rng: random generator of the GPS and heading noise (consumed).
        agents: moving agents (the operator checks collisions with them; the cost source should see
            the same ones), or ``None``.
        config: the mission config.
        method: name recorded in the log.

    Returns:
        The :class:`MissionLog`.
    """
    drive = _MissionDrive(world, mission, cost_source, rng, agents if agents is not None else AgentObstacles(None),
                          config)  # fmt: skip
    for tick in range(drive.max_ticks):
        if drive.step(tick):
            break
    return drive.mission_log(method)


class _Stations:
    """The evaluation subgoals along a route and when each was reached (module docstring)."""

    def __init__(self, route: RouteProgress, config: MissionConfig) -> None:
        """Split ``route`` into ``ceil(L / eval_spacing_m)`` equal stretches, none reached yet."""
        L = route.length_m
        n_eval = max(1, math.ceil(L / config.eval_spacing_m - 1e-9))
        self.s_m = L * np.arange(1, n_eval + 1) / n_eval
        self.xy_m = route.at(self.s_m)
        self.reached_t = np.full(n_eval, np.nan)
        self.by_reset = np.zeros(n_eval, bool)
        self.goal = route.at(L)
        self.reach_tol_m, self.goal_radius_m = config.reach_tol_m, config.goal_radius_m

    def mark(self, progress_m: float, pose: np.ndarray, t_s: float, *, by_reset: bool = False) -> None:
        """Mark the unreached subgoals ``progress_m`` passes reached; the goal once ``pose`` is within its radius
        and the progress within the same radius of the route's end."""
        hit = self.s_m - self.reach_tol_m <= progress_m
        hit[-1] = (self.s_m[-1] - max(self.reach_tol_m, self.goal_radius_m) <= progress_m
                   and bool(np.hypot(*(pose[:2] - self.goal)) <= self.goal_radius_m))  # fmt: skip
        hit &= np.isnan(self.reached_t)
        self.reached_t[hit] = t_s
        if by_reset:
            self.by_reset[hit] = True

    @property
    def goal_reached(self) -> bool:
        """Whether the goal (the last subgoal) has been reached."""
        return not np.isnan(self.reached_t[-1])


class _MissionDrive:
    """One closed-loop mission under way: the robot's state, the navigator, the operator and the log's rows."""

    def __init__(self, world: World, mission: Mission, cost_source: CostSource, rng: np.random.Generator,
                 agents: AgentObstacles, config: MissionConfig) -> None:  # fmt: skip
        """Set up the subgoals, the time limit, the GPS and heading noise (drawn from ``rng``) and the robot at rest."""
        self.world, self.mission, self.config = world, mission, config
        sp = config.navigator.speed
        self.dt = sp.dt_s
        self.route = RouteProgress(mission.route_xy_m)
        self.stations = _Stations(self.route, config)
        self.max_ticks = math.ceil((config.time_factor * self.route.length_m / sp.v_max_mps + config.time_margin_s)
                                   / self.dt)  # fmt: skip
        times = np.arange(self.max_ticks + 1) * self.dt
        self.ex = gauss_markov_noise(times, config.gps_sigma_m, config.gps_correlation_s, rng)
        self.ey = gauss_markov_noise(times, config.gps_sigma_m, config.gps_correlation_s, rng)
        self.eyaw = gauss_markov_noise(times, config.yaw_sigma_rad, config.gps_correlation_s, rng)
        self.nav = Navigator(cost_source, mission.subgoals_xy_m, config.navigator)
        self.op = Operator(world, self.route, config.operator, agents)
        self.pose = np.asarray(mission.start_pose, np.float64).copy()
        self.v = 0.0
        self.progress = 0.0
        self.op.start(0.0, self.progress)
        keys = ("t", "pose", "gps", "v", "w", "mode", "arc", "kappa", "sg", "prog")
        self.rows: dict[str, list] = {k: [] for k in keys}
        self.interventions: list[Intervention] = []
        self.distance = 0.0
        self.success = False

    def step(self, tick: int) -> bool:
        """One control tick: plan, move (or intervene), count the subgoals reached; whether the goal is reached."""
        t = tick * self.dt
        cmd = self._command(tick, t)
        t_next = t + self.dt
        reason = None
        if self.config.operator.preemptive and cmd.mode == "arc":
            reason = self.op.check_plan(t, self.pose, cmd.curvature_m_inv, max(self.v, cmd.v_mps))
        if reason is None:
            reason = self._move(cmd, t_next)
        if reason is not None:
            self._intervene(reason, tick, t_next)
        self.rows["prog"].append(self.progress)
        self.stations.mark(self.progress, self.pose, t_next)
        self.success = self.stations.goal_reached
        return self.success

    def _command(self, tick: int, t: float) -> NavCommand:
        """The navigator's command on this tick's noisy observation, recorded in the rows."""
        pose = self.pose
        gps = pose[:2] + np.array([self.ex[tick], self.ey[tick]])
        frame = SimFrame(t, float(pose[0]), float(pose[1]), float(pose[2]))
        cmd = self.nav.step(NavObservation(t, gps, float(pose[2] + self.eyaw[tick]), self.v, frame))
        rows = self.rows
        rows["t"].append(t)
        rows["pose"].append(pose.copy())
        rows["gps"].append(gps)
        rows["v"].append(cmd.v_mps)
        rows["w"].append(cmd.omega_rps)
        rows["mode"].append(MODES.index(cmd.mode))
        rows["arc"].append(-1 if cmd.arc_index is None else cmd.arc_index)
        rows["kappa"].append(cmd.curvature_m_inv)
        rows["sg"].append(cmd.subgoal_index)
        return cmd

    def _move(self, cmd: NavCommand, t_next: float) -> tuple[str, str] | None:
        """Drive the command for a tick, update the progress; the operator's reason to intervene, if any."""
        self.pose = unicycle_step(self.pose, cmd.v_mps, cmd.omega_rps, self.dt)
        self.distance += abs(cmd.v_mps) * self.dt
        self.v = cmd.v_mps
        s_proj, d_proj = self.route.project(self.pose[:2], self.progress)
        if d_proj <= self.config.lateral_m:
            self.progress = max(self.progress, s_proj)
        return self.op.check(t_next, self.pose, self.v, cmd.mode, self.progress, self.dt)

    def _intervene(self, reason: tuple[str, str], tick: int, t_next: float) -> None:
        """The operator's intervention: its fault, the reset onto the route, the subgoals it skips, the record."""
        fault = self.op.fault_of(reason[0], reason[1], t_next, self.v)
        before = (float(self.pose[0]), float(self.pose[1]))
        self.pose, s_new = self.op.reset_pose(t_next, self.progress)
        self.v = 0.0
        self.stations.mark(s_new, self.pose, t_next, by_reset=True)
        self.progress = max(self.progress, s_new)
        self.op.start(t_next, self.progress)
        after = (float(self.pose[0]), float(self.pose[1]))
        self.interventions.append(Intervention(t_next, tick, reason[0], reason[1], before, after, s_new, fault))
        log.debug("intervention %s (%s, %s) at t=%.1f s, station %.1f m", reason[0], reason[1], fault, t_next, s_new)

    def mission_log(self, method: str) -> MissionLog:
        """The :class:`MissionLog` of the ticks driven so far (``method`` as its name)."""
        rows, st, T = self.rows, self.stations, len(self.rows["t"])
        return MissionLog(
            mission=self.mission, method=method, world_name=self.world.name,
            t_s=np.asarray(rows["t"], np.float64), pose=np.asarray(rows["pose"], np.float64).reshape(T, 3),
            gps_xy_m=np.asarray(rows["gps"], np.float64).reshape(T, 2), v_mps=np.asarray(rows["v"], np.float64),
            omega_rps=np.asarray(rows["w"], np.float64), mode=np.asarray(rows["mode"], np.int8),
            arc_index=np.asarray(rows["arc"], np.int16), curvature_m_inv=np.asarray(rows["kappa"], np.float64),
            subgoal_index=np.asarray(rows["sg"], np.int32), progress_m=np.asarray(rows["prog"], np.float64),
            eval_stations_m=st.s_m, eval_xy_m=st.xy_m, reached_t_s=st.reached_t, reached_by_reset=st.by_reset,
            interventions=tuple(self.interventions), distance_m=float(self.distance), duration_s=float(T * self.dt),
            success=self.success,
        )  # fmt: skip
