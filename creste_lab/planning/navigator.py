"""The navigator: cost source → cost map → 31 arcs → chosen arc → 1-D time-optimal speed → (v, ω).

One :meth:`Navigator.step` per control tick (10 Hz), headless, no I/O. The pieces:

1. A **cost source** (:class:`CostSource`) turns whatever the robot perceives this tick (a
   sensor frame, or in the embedded world the true pose) into a :class:`CostMap`: an ego-frame
   cost in [0, 1] on a :class:`~creste_lab.geometry.BevGrid` plus a bool lethal mask. Sources:

   - :class:`LearnedCost` (here): any reward model ``r_φ`` (BEV features → reward map) plugged in
     through the small :class:`RewardModel` interface; ``cost = normalise(−reward)`` exactly as the
     CREStE runtime builds its cost map (reference §6.4, :func:`reward_to_cost`), with the
     shared geometric obstacle check of the paper's planner as its lethal mask;
   - ``OracleCost`` and ``GeometricCost`` (:mod:`creste_lab.eval.costs`), which read the embedded
     world (its hidden operator cost / only its geometry).

2. **Global guidance**: a :class:`~creste_lab.planning.global_planner.SubgoalTracker` over the
   densified OSM route, updated from the (noisy) GPS position; the current subgoal is projected onto
   the 6 m carrot circle in the ego frame (:func:`~creste_lab.planning.global_planner.carrot`).

3. **Local planning** (:func:`plan_step`, pure): the arc fan is scored on the cost map
   (:func:`~creste_lab.planning.arcs.score_arcs`: discounted cost + 0.1 × distance to the carrot,
   infeasible where an arc passes within the footprint radius of a lethal cell), the cheapest
   feasible arc wins, and :func:`~creste_lab.planning.speed.next_speed` gives the speed along it
   (stopping at the end of its free part, or at the goal when the last subgoal is current), capped so
   that ``|ω| = |κ|·v ≤ max_angular_speed``. ``ω = κ·v``, saturated at ``max_angular_speed`` for the
   few ticks in which the robot is still braking down to a tight arc's speed. By default arcs are *truncated* at their
   first lethal contact rather than rejected (graph_navigation's free path length, with its 0.2
   weight on the lost length); an arc whose free part is shorter than ``min_free_length_m`` is
   infeasible.

   Special cases (the ``mode`` of :class:`NavCommand`): ``"rotate"``: the carrot lies more than
   ``rotate_in_place_deg`` off the heading (e.g. after overshooting a corner): brake, then turn in
   place towards it (a skid-steer robot can) until it lies within ``rotate_exit_deg``; ``"blocked"``: no arc is feasible: brake to a stop
   and wait (the operator decides); ``"arrived"``: the last subgoal is current and the GPS fix is
   within ``arrive_radius_m`` of the goal: brake to a stop.

The :class:`RewardModel` interface (for ``creste_lab/reward/``):

- attribute ``input_grid: BevGrid`` — the grid of the BEV features it reads;
- attribute ``reward_grid: BevGrid`` — the grid of the reward map it returns (e.g. the forward half,
  ``input_grid.pooled(2).forward_half()`` as in the reference's 64×128 crop);
- ``__call__(bev_features) -> reward``: ``(C, H, W)`` float32 numpy features on ``input_grid`` to a
  ``(Hr, Wr)`` float reward on ``reward_grid`` (higher is better, any real scale; torch models wrap
  with :class:`TorchRewardModel`);
- optional attribute ``valid_mask: (Hr, Wr) bool`` — cells the model predicts for (its FOV); other
  cells read as unknown (cost 1);
- optional method ``make_features(world, agents) -> BevFeatureSource`` — the perception it was trained
  on, used by the closed-loop evaluation in the embedded world (``creste_lab.eval.commands``).

``creste_lab.eval.learned.load_reward_model(path)`` wraps a ``creste-lab reward train`` checkpoint
folder this way.

The BEV features come from a :class:`BevFeatureSource` (the perception encoder; in the embedded world
a ground-truth stand-in, ``creste_lab.eval.costs.TerrainBevFeatures``).

Example:
    >>> import numpy as np
    >>> from creste_lab.geometry import BevGrid
    >>> grid = BevGrid.centred(64, 64, 0.2)
    >>> cm = CostMap(np.zeros(grid.shape), np.zeros(grid.shape, bool), grid)
    >>> cmd = plan_step(cm, np.array([6.0, 0.0]), 0.5)
    >>> cmd.mode, cmd.arc_index == 15, round(cmd.v_mps, 2), cmd.omega_rps
    ('arc', True, 0.55, 0.0)
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from creste_lab.config import RigConfig
from creste_lab.geometry import BevGrid
from creste_lab.planning.arcs import ArcPlannerConfig, ArcScores, ArcSet, make_arcs, score_arcs
from creste_lab.planning.global_planner import GlobalPlannerConfig, SubgoalTracker, carrot
from creste_lab.planning.speed import SpeedConfig, next_speed

if TYPE_CHECKING:  # planning.memory imports this module
    from creste_lab.planning.memory import CostMapMemory

__all__ = [
    "BevFeatureSource",
    "CostMap",
    "CostSource",
    "LearnedCost",
    "NavCommand",
    "NavObservation",
    "Navigator",
    "NavigatorConfig",
    "RewardModel",
    "TorchRewardModel",
    "navigator_for_rig",
    "plan_step",
    "resample_bev",
    "reward_to_cost",
]

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# Cost maps and their sources
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CostMap:
    """A normalised ego-frame cost map with its lethal mask (what the local planner reads)."""

    cost: np.ndarray
    """(H, W) float cost in [0, 1] on :attr:`grid` (0 = preferred, 1 = worst or unknown)."""
    lethal: np.ndarray
    """(H, W) bool cells the robot must not touch (obstacles, not inflated: the planner inflates by
    its footprint radius)."""
    grid: BevGrid
    """The ego-frame grid (x forward, y left, robot at the ego origin)."""

    def __post_init__(self) -> None:
        c = np.asarray(self.cost)
        if c.shape != self.grid.shape:
            raise ValueError(f"CostMap.cost: expected the grid's shape {self.grid.shape}, got {c.shape}")
        if not np.issubdtype(c.dtype, np.floating):
            raise ValueError(f"CostMap.cost: expected a float array, got {c.dtype}")
        lo, hi = (float(c.min()), float(c.max())) if c.size else (0.0, 0.0)
        if not (0.0 <= lo and hi <= 1.0):
            raise ValueError(f"CostMap.cost: values must lie in [0, 1], got [{lo}, {hi}]")
        m = np.asarray(self.lethal)
        if m.shape != self.grid.shape or m.dtype != np.bool_:
            raise ValueError(f"CostMap.lethal: expected bool {self.grid.shape}, got {m.dtype} {m.shape}")

    def lethal_on(self, grid: BevGrid) -> np.ndarray:
        """The lethal mask on ``grid``: this map's own when it is the same grid, else resampled (nearest cell;
        cells outside this map are not lethal). Lets one source's obstacles serve another's cost."""
        return self.lethal if grid == self.grid else resample_bev(self.lethal, self.grid, grid, False).astype(bool)


@runtime_checkable
class CostSource(Protocol):
    """Anything that gives this tick's :class:`CostMap` from this tick's perception input.

    ``frame`` is whatever the source consumes: a sensor frame on a robot, a
    :class:`creste_lab.eval.costs.SimFrame` (true pose and time) in the embedded world.
    """

    grid: BevGrid
    """The grid of the cost maps it returns."""

    def __call__(self, frame: Any) -> CostMap:
        """The cost map seen from ``frame``."""
        ...


@runtime_checkable
class RewardModel(Protocol):
    """The interface a learned reward ``r_φ`` must satisfy to drive the navigator (module docstring)."""

    input_grid: BevGrid
    """Grid of the BEV features the model reads."""
    reward_grid: BevGrid
    """Grid of the reward map the model returns."""

    def __call__(self, bev_features: np.ndarray) -> np.ndarray:
        """``(C, H, W)`` float32 features on ``input_grid`` → ``(Hr, Wr)`` reward on ``reward_grid``."""
        ...


class BevFeatureSource(Protocol):
    """Perception: this tick's ``(C, H, W)`` float32 BEV features on a grid, from ``frame``."""

    def __call__(self, frame: Any, grid: BevGrid) -> np.ndarray:
        """Features seen from ``frame`` on ``grid``."""
        ...


def reward_to_cost(
    reward: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    max_cost: float = 1.0,
    calibration: tuple[float, float] | None = None,
) -> np.ndarray:
    """Invert and normalise a reward map into a cost in [0, 1] (reference §6.4).

    Without ``calibration`` (the reference runtime): ``cost = (max r − r) / (max r − min r)`` over the
    ``valid`` cells of this map (all when ``None``). With ``calibration = (r_lo, r_hi)`` — a fixed range
    measured on the training set and stored with the reward — ``cost = (r_hi − r) / (r_hi − r_lo)``,
    so a cost value means the same in every frame (a frame of plain sidewalk stays cheap instead of
    having its best cell stretched to 0 and its worst to 1). Either way the valid cells are clamped to
    ``[0, max_cost]`` (the runtime clamps to 244/255); invalid cells (outside the model's FOV, i.e.
    unknown) get 1. A constant reward gives cost 0 everywhere valid without a calibration.

    Args:
        reward: (H, W) reward, higher is better.
        valid: optional (H, W) bool cells that carry a prediction.
        max_cost: upper clamp of the valid cells' cost, in (0, 1].
        calibration: optional fixed ``(r_lo, r_hi)`` reward range mapped to cost (1, 0), ``r_hi > r_lo``.

    Returns:
        (H, W) float32 cost.

    Example:
        >>> reward_to_cost(np.array([[0.0, 1.0, 2.0]])).tolist()
        [[1.0, 0.5, 0.0]]
    """
    r = np.asarray(reward, np.float64)
    if r.ndim != 2:
        raise ValueError(f"reward_to_cost: expected an (H, W) reward, got {r.shape}")
    if not 0 < max_cost <= 1:
        raise ValueError(f"reward_to_cost: max_cost must be in (0, 1], got {max_cost}")
    v = np.ones(r.shape, bool) if valid is None else np.asarray(valid, bool)
    if v.shape != r.shape:
        raise ValueError(f"reward_to_cost: valid must have the reward's shape {r.shape}, got {v.shape}")
    v = v & np.isfinite(r)
    out = np.ones(r.shape, np.float32)
    if calibration is not None:
        lo, hi = (float(c) for c in calibration)
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise ValueError(f"reward_to_cost: calibration must be finite (r_lo, r_hi) with r_hi > r_lo, got {calibration}")
        out[v] = np.clip((hi - r[v]) / (hi - lo), 0.0, max_cost)
        return out
    if v.any():
        hi, lo = float(r[v].max()), float(r[v].min())
        span = hi - lo
        c = (hi - r[v]) / span if span > 0 else np.zeros(int(v.sum()))
        out[v] = np.clip(c, 0.0, max_cost)
    return out


def resample_bev(values: np.ndarray, src: BevGrid, dst: BevGrid, fill: float) -> np.ndarray:
    """Nearest-cell resampling of an ego-frame map from grid ``src`` onto grid ``dst`` (``fill`` outside ``src``)."""
    v = np.asarray(values)
    if v.shape != src.shape:
        raise ValueError(f"resample_bev: values must have the source grid's shape {src.shape}, got {v.shape}")
    ij, inside = src.world_to_index(dst.cell_centres())
    out = np.full(dst.shape, fill, dtype=np.result_type(v.dtype, np.asarray(fill).dtype))
    out[inside] = v[ij[inside][:, 0], ij[inside][:, 1]]
    return out


class TorchRewardModel:
    """Wrap a torch ``nn.Module`` (``(B, C, H, W)`` → ``(B, 1, Hr, Wr)`` or ``(B, Hr, Wr)``) as a :class:`RewardModel`.

    Runs in eval mode under ``torch.inference_mode()`` with a batch of one; the output is squeezed to (Hr, Wr).
    With ``channels_last`` the module and its input use the channels-last memory layout (about 1.6× faster
    for the MS-FCN on CPU, the same values to fp32 rounding).
    """

    def __init__(
        self,
        module: Any,
        input_grid: BevGrid,
        reward_grid: BevGrid,
        *,
        valid_mask: np.ndarray | None = None,
        device: str = "cpu",
        channels_last: bool = False,
    ) -> None:
        """Wrap ``module`` whose input lies on ``input_grid`` and output on ``reward_grid``."""
        import torch

        self.module = module.eval().to(device)
        if channels_last:
            self.module = self.module.to(memory_format=torch.channels_last)
        self.input_grid = input_grid
        self.reward_grid = reward_grid
        self.valid_mask = valid_mask
        self.device = device
        self.channels_last = channels_last

    @property
    def cost_calibration(self) -> tuple[float, float] | None:
        """The module's fixed ``(r_lo, r_hi)`` cost range from training, if it has one (None: per-frame min–max)."""
        return getattr(self.module, "cost_calibration", None)

    def __call__(self, bev_features: np.ndarray) -> np.ndarray:
        """Reward map (Hr, Wr) of one ``(C, H, W)`` feature map."""
        import torch

        x = torch.as_tensor(np.asarray(bev_features, np.float32), device=self.device)[None]
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            r = self.module(x)
        r = r.detach().to("cpu").numpy().astype(np.float64)
        return r.reshape(r.shape[-2:])


@dataclass
class LearnedCost:
    """A :class:`CostSource` from a learned reward: features → ``r_φ`` → ``normalise(−r)`` → planning grid.

    The reward map is converted with :func:`reward_to_cost` (over the model's ``valid_mask`` when it
    has one, with its fixed ``cost_calibration`` when it has one) and resampled onto :attr:`grid`; cells the reward does not cover read 1 (unknown, as the
    runtime's 255). The lethal mask comes from ``obstacles`` (the shared geometric obstacle check of
    the paper's planner, e.g. ``GeometricCost``), or is empty.
    """

    model: RewardModel
    """The reward model (interface in the module docstring)."""
    features: BevFeatureSource
    """Perception producing the model's input features on ``model.input_grid``."""
    grid: BevGrid
    """Planning grid of the returned cost maps."""
    obstacles: CostSource | None = None
    """Source of the lethal mask (its cost is ignored); ``None``: nothing is lethal."""
    max_cost: float = 1.0
    """Clamp of the normalised learned cost (the runtime uses 244/255)."""
    memory: CostMapMemory | None = None
    """Fuse every tick's cost with the earlier ticks' over the frame's pose (a
    :class:`~creste_lab.planning.memory.CostMapMemory`; frames must carry ``x_m``, ``y_m``, ``yaw_rad``, as the
    embedded world's ``SimFrame``), the cells the reward covers being the known ones; ``None``: each tick's own map."""
    last_reward: np.ndarray | None = field(default=None, init=False, repr=False)
    """(Hr, Wr) the last reward map (for plots)."""

    def __post_init__(self) -> None:
        for name in ("input_grid", "reward_grid"):
            if not isinstance(getattr(self.model, name, None), BevGrid):
                raise TypeError(f"LearnedCost: model must have a BevGrid attribute {name!r} (see RewardModel)")
        if not callable(self.model):
            raise TypeError("LearnedCost: model must be callable (bev_features) -> reward")

    def __call__(self, frame: Any) -> CostMap:
        """The learned cost map seen from ``frame``."""
        feats = np.asarray(self.features(frame, self.model.input_grid), np.float32)
        ig = self.model.input_grid
        if feats.ndim != 3 or feats.shape[1:] != ig.shape:
            raise ValueError(f"LearnedCost: features must be (C, {ig.rows}, {ig.cols}), got {feats.shape}")
        reward = np.asarray(self.model(feats), np.float64)
        rg = self.model.reward_grid
        if reward.shape != rg.shape:
            raise ValueError(f"LearnedCost: the model returned {reward.shape}, its reward_grid is {rg.shape}")
        self.last_reward = reward
        cost_r = reward_to_cost(reward, getattr(self.model, "valid_mask", None), max_cost=self.max_cost,
                                calibration=getattr(self.model, "cost_calibration", None))  # fmt: skip
        cost = resample_bev(cost_r, rg, self.grid, 1.0).astype(np.float32)
        if self.obstacles is not None:
            lethal = self.obstacles(frame).lethal_on(self.grid)
        else:
            lethal = np.zeros(self.grid.shape, bool)
        if self.memory is None:
            return CostMap(cost, lethal, self.grid)
        valid = getattr(self.model, "valid_mask", None)
        covered = np.ones(rg.shape, bool) if valid is None else np.asarray(valid, bool)
        known = resample_bev(covered, rg, self.grid, False).astype(bool)
        pose = np.array([frame.x_m, frame.y_m, frame.yaw_rad], np.float64)
        return self.memory.update(CostMap(cost, lethal, self.grid), pose, known=known)


# --------------------------------------------------------------------------------------------
# One planning step (pure)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NavigatorConfig:
    """The navigator's planners and its special-case rules."""

    arcs: ArcPlannerConfig = field(default_factory=ArcPlannerConfig)
    """Arc fan and scoring weights (31 arcs, γ = 0.95, goal weight 0.02 per metre)."""
    speed: SpeedConfig = field(default_factory=SpeedConfig)
    """Speed/acceleration limits and the control period (10 Hz)."""
    global_planner: GlobalPlannerConfig = field(default_factory=GlobalPlannerConfig)
    """Subgoal tracking and carrot radius (6 m)."""
    max_angular_speed_rps: float = 1.0
    """|ω| limit, rad/s: on tight arcs the speed is capped at ``max_angular_speed / |κ|``."""
    rotate_in_place_deg: float = 110.0
    """A carrot more than this off the heading makes the robot stop and turn in place towards it."""
    rotate_exit_deg: float | None = 30.0
    """Once turning in place, keep turning until the carrot is within this of the heading (hysteresis); ``None``:
    stop turning as soon as it is within ``rotate_in_place_deg``. Without it a robot whose cheapest arcs lead away
    from a carrot just past ``rotate_in_place_deg`` dithers at that boundary (turn towards it, arc away, turn back) at
    walking pace for tens of seconds."""
    rotate_speed_rps: float = 0.8
    """Turn-in-place rate, rad/s."""
    arrive_radius_m: float = 2.0
    """Arrived when the last subgoal is current and the GPS fix is this close to it."""
    truncate_at_lethal: bool = True
    """Cut arcs at their first lethal contact (graph_navigation's free path) instead of rejecting them:
    on curved sidewalks every 6 m arc touches something eventually."""
    min_free_length_m: float = 0.5
    """Shortest free path of a feasible arc, metres (when truncating)."""
    free_path_weight: float = 0.2
    """Weight of the normalised lost length of a truncated arc (graph_navigation's 0.2)."""

    def __post_init__(self) -> None:
        for name in ("max_angular_speed_rps", "rotate_speed_rps", "arrive_radius_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"NavigatorConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.rotate_in_place_deg <= 180:
            raise ValueError(f"NavigatorConfig.rotate_in_place_deg must be in (0, 180], got {self.rotate_in_place_deg}")
        if self.rotate_exit_deg is not None and not 0 < self.rotate_exit_deg <= self.rotate_in_place_deg:
            raise ValueError(f"NavigatorConfig.rotate_exit_deg must be None or in (0, rotate_in_place_deg = "
                             f"{self.rotate_in_place_deg}], got {self.rotate_exit_deg}")  # fmt: skip


_DEFAULTS = NavigatorConfig()


def navigator_for_rig(rig: RigConfig, config: NavigatorConfig = _DEFAULTS) -> NavigatorConfig:
    """``config`` with the arc planner's footprint radius taken from the robot's rig.

    The robot's size is written once, in :attr:`RigConfig.footprint_radius_m <creste_lab.config.RigConfig>`; the
    runtime pipeline, the closed-loop evaluation and the demo build their planner through this, so a rig with a
    larger robot makes the same arcs infeasible everywhere. A ``config`` whose footprint was set to something other
    than the default and the rig's is overridden with a warning (set the rig's field instead).

    Example:
        >>> navigator_for_rig(RigConfig(footprint_radius_m=0.5)).arcs.footprint_radius_m
        0.5
    """
    radius = rig.footprint_radius_m
    given = config.arcs.footprint_radius_m
    if given == radius:
        return config
    if given != _DEFAULTS.arcs.footprint_radius_m:
        log.warning("NavigatorConfig.arcs.footprint_radius_m = %s is replaced by the rig's footprint_radius_m = %s "
                    "(the robot's size lives in RigConfig)", given, radius)  # fmt: skip
    return dataclasses.replace(config, arcs=dataclasses.replace(config.arcs, footprint_radius_m=radius))


@dataclass(frozen=True, eq=False)
class NavCommand:
    """The output of one control tick."""

    v_mps: float
    """Forward speed command, m/s (held for one tick)."""
    omega_rps: float
    """Yaw rate command, rad/s (CCW positive); ``κ·v`` on an arc."""
    mode: str
    """``"arc"``, ``"rotate"``, ``"blocked"`` (no feasible arc) or ``"arrived"``."""
    arc_index: int | None
    """Index of the chosen arc in the fan, ``None`` unless ``mode == "arc"``."""
    curvature_m_inv: float
    """Curvature of the chosen arc (0 otherwise), 1/m."""
    carrot_xy: np.ndarray
    """(2,) ego-frame carrot the arcs were scored against, metres."""
    scores: ArcScores | None = None
    """Per-arc scores (``None`` when the arcs were not scored: rotate / arrived)."""
    subgoal_index: int = 0
    """Index of the current subgoal (set by :class:`Navigator`)."""


def _brake(v_now: float, speed: SpeedConfig) -> float:
    return max(0.0, v_now - speed.d_max_mps2 * speed.dt_s)


def plan_step(
    cost_map: CostMap,
    carrot_xy: np.ndarray,
    v_now: float,
    *,
    goal_distance_m: float | None = None,
    arcs: ArcSet | None = None,
    config: NavigatorConfig = _DEFAULTS,
    rotating: bool = False,
) -> NavCommand:
    """One local-planning step: score the arcs, pick the best feasible one, choose the speed.

    Args:
        cost_map: this tick's :class:`CostMap`.
        carrot_xy: (2,) ego-frame carrot, metres.
        v_now: current forward speed, m/s (>= 0).
        goal_distance_m: distance to the final goal when the last subgoal is current (the robot then
            stops there), else ``None``.
        arcs: the arc fan (default: :func:`~creste_lab.planning.arcs.make_arcs` of ``config.arcs``).
        config: the navigator config.
        rotating: whether the last command turned in place (with ``config.rotate_exit_deg`` the turn then goes on
            until the carrot is within that angle).

    Returns:
        The :class:`NavCommand` (mode ``"arc"``, ``"rotate"`` or ``"blocked"``).
    """
    c = np.asarray(carrot_xy, np.float64).reshape(2)
    sp = config.speed
    if not (math.isfinite(v_now) and v_now >= 0):
        raise ValueError(f"plan_step: v_now must be finite and >= 0, got {v_now}")
    bearing = math.atan2(c[1], c[0]) if np.hypot(*c) > 1e-9 else 0.0
    limit = config.rotate_exit_deg if rotating and config.rotate_exit_deg is not None else config.rotate_in_place_deg
    if abs(bearing) > math.radians(limit):
        v = _brake(v_now, sp)
        w = math.copysign(config.rotate_speed_rps, bearing) if v == 0.0 else 0.0
        return NavCommand(v, w, "rotate", None, 0.0, c)
    arcs = make_arcs(config.arcs) if arcs is None else arcs
    scores = score_arcs(
        cost_map.cost, arcs, cost_map.grid, c, lethal=cost_map.lethal, config=config.arcs,
        truncate_at_lethal=config.truncate_at_lethal, min_free_length_m=config.min_free_length_m,
        free_path_weight=config.free_path_weight,
    )  # fmt: skip
    best = scores.best
    if best is None:
        return NavCommand(_brake(v_now, sp), 0.0, "blocked", None, 0.0, c, scores)
    kappa = float(arcs.curvature_m_inv[best])
    remaining = float(arcs.length_m[best] if scores.free_length_m is None else scores.free_length_m[best])
    if goal_distance_m is not None:
        remaining = min(remaining, max(float(goal_distance_m), 0.0))
    v_max = sp.v_max_mps if kappa == 0 else min(sp.v_max_mps, config.max_angular_speed_rps / abs(kappa))
    v = next_speed(remaining, v_now, v_max=v_max, a_max=sp.a_max_mps2, d_max=sp.d_max_mps2, dt_s=sp.dt_s)
    # While still braking down to the arc's speed cap the yaw rate saturates at the limit.
    w = float(np.clip(kappa * v, -config.max_angular_speed_rps, config.max_angular_speed_rps))
    return NavCommand(v, w, "arc", best, kappa, c, scores)


# --------------------------------------------------------------------------------------------
# The stateful navigator
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NavObservation:
    """What the navigator gets each tick."""

    t_s: float
    """Time, seconds."""
    gps_xy_m: np.ndarray
    """(2,) GPS position in the route's local frame (x east, y north), metres (noisy)."""
    yaw_rad: float
    """Heading of the robot's x axis, rad CCW from east (compass / odometry)."""
    speed_mps: float
    """Current forward speed (odometry), m/s."""
    frame: Any = None
    """Perception input handed to the cost source (a sensor frame; in the sim a ``SimFrame``)."""


class Navigator:
    """Perception → cost map → arcs → speed → (v, ω), one :meth:`step` per tick.

    State: the :class:`~creste_lab.planning.global_planner.SubgoalTracker` (monotone subgoal index) and whether the
    last command turned in place (``NavigatorConfig.rotate_exit_deg``). Everything else is recomputed each tick from
    the observation.
    """

    def __init__(
        self,
        cost_source: CostSource | Callable[[Any], CostMap],
        subgoals_xy: np.ndarray,
        config: NavigatorConfig = _DEFAULTS,
    ) -> None:
        """Navigate along ``subgoals_xy`` ((M, 2) local metres, e.g. ``densify(route)``) using ``cost_source``."""
        self.cost_source = cost_source
        self.config = config
        self.tracker = SubgoalTracker(subgoals_xy, config.global_planner)
        self.arcs = make_arcs(config.arcs)
        self.last_cost_map: CostMap | None = None
        """The cost map of the last :meth:`step` (for plots and replays)."""
        self._rotating = False

    @property
    def subgoal_index(self) -> int:
        """Index of the current subgoal (never decreases)."""
        return self.tracker.index

    def step(self, obs: NavObservation) -> NavCommand:
        """One control tick: update the subgoal from GPS, build the carrot, plan, command.

        Args:
            obs: this tick's :class:`NavObservation`.

        Returns:
            The :class:`NavCommand`, with ``subgoal_index`` set.
        """
        gps = np.asarray(obs.gps_xy_m, np.float64).reshape(2)
        idx = self.tracker.update(gps)
        sp = self.config.speed
        gcfg = self.config.global_planner
        last = idx == len(self.tracker.subgoals_xy) - 1
        goal_d = float(np.linalg.norm(self.tracker.goal - gps)) if last else None
        c = carrot(gps, obs.yaw_rad, self.tracker.current, gcfg.carrot_radius_m)
        if last and goal_d is not None and goal_d <= self.config.arrive_radius_m:
            self._rotating = False
            cmd = NavCommand(_brake(obs.speed_mps, sp), 0.0, "arrived", None, 0.0, c, subgoal_index=idx)
            return cmd
        cm = self.cost_source(obs.frame)
        self.last_cost_map = cm
        cmd = plan_step(cm, c, max(float(obs.speed_mps), 0.0), goal_distance_m=goal_d, arcs=self.arcs,
                        config=self.config, rotating=self._rotating)  # fmt: skip
        self._rotating = cmd.mode == "rotate"
        return NavCommand(
            cmd.v_mps, cmd.omega_rps, cmd.mode, cmd.arc_index, cmd.curvature_m_inv, cmd.carrot_xy, cmd.scores, idx
        )
