"""The whole chain in the loop: closed-loop missions whose cost maps come from rendered sensors through the runtime.

:class:`SensorLoopCost` is a :class:`~creste_lab.planning.navigator.CostSource` for
:func:`creste_lab.eval.mission.run_mission`: every ``period_ticks`` control ticks it renders the
camera and the LiDAR of the embedded world at the robot's true pose (moving agents included), runs
:class:`~creste_lab.runtime.pipeline.CrestePipeline`'s stages (contract check → encoder → reward → cost
→ LiDAR obstacles) and keeps the cost map; in the ticks between, the last map is re-expressed in the
robot's current ego frame (ego-motion compensation, nearest cell; cells it never saw read as
unknown, cost 1). Every perception is fused into the pipeline's map memory
(``RuntimeConfig.memory_blend``, :class:`~creste_lab.planning.memory.CostMapMemory`; on by default), so the
ground beside the robot, seen when it was ahead, stays known; without it, every turning arc leaves the camera's
narrow field of view within a metre or two. Perception at 2 Hz (``period_ticks = 5`` at 10 Hz control) is what a
CPU affords; the arcs are still re-planned every tick.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from creste_lab.planning.memory import warp_ego
from creste_lab.planning.navigator import CostMap, CostSource
from creste_lab.runtime.pipeline import CrestePipeline
from creste_lab.types import SensorFrame

if TYPE_CHECKING:  # for annotations only; the simulator is imported where it is used
    from creste_lab.sim.agents import AgentSet
    from creste_lab.sim.scene import World

__all__ = ["SensorLoopCost", "warp_cost_map"]


def warp_cost_map(cm: CostMap, pose_then: np.ndarray, pose_now: np.ndarray) -> CostMap:
    """Re-express a cost map seen at world pose ``(x, y, yaw)`` ``pose_then`` in the ego frame at ``pose_now``.

    Nearest cell (:func:`~creste_lab.planning.memory.warp_ego`); cells never seen read 1 and are not lethal.

    Example:
        >>> from creste_lab.geometry import BevGrid
        >>> g = BevGrid.centred(4, 4, 1.0)
        >>> c = np.zeros(g.shape, np.float32); c[0, 1] = 0.5   # the cell 1.5 m ahead, 0.5 m left
        >>> w = warp_cost_map(CostMap(c, np.zeros(g.shape, bool), g), np.zeros(3), np.array([1.0, 0.0, 0.0]))
        >>> float(w.cost[1, 1]), float(w.cost[0, 1])   # now 0.5 m ahead; the far row was never seen
        (0.5, 1.0)
    """
    g = cm.grid
    cost = warp_ego(np.asarray(cm.cost, np.float32), g, pose_then, pose_now, 1.0).astype(np.float32)
    return CostMap(cost, warp_ego(cm.lethal, g, pose_then, pose_now, False).astype(bool), g)


@dataclass(eq=False)
class SensorLoopCost:
    """Rendered sensors → runtime chain → cost map, every ``period_ticks`` ticks (module docstring)."""

    pipeline: CrestePipeline
    """The deployed chain (its preset's sensors are rendered)."""
    world: World
    """The :class:`~creste_lab.sim.scene.World` the robot drives in."""
    agents: AgentSet | None = None
    """The :class:`~creste_lab.sim.agents.AgentSet` (rendered and seen by the LiDAR), or ``None``."""
    period_ticks: int = 5
    """Perceive every this many calls."""
    seed: int = 0
    """Sensor-noise seed of the renders."""
    reperceive_jump_m: float = 2.0
    """Perceive at once when the robot moved farther than this since the last perception (an operator reset)."""
    obstacles: CostSource | None = None
    """A :class:`~creste_lab.planning.navigator.CostSource` whose lethal mask replaces the pipeline's own
    LiDAR obstacle check (its cost is ignored), called every tick: e.g. the closed-loop benchmark's shared
    :class:`~creste_lab.eval.sensor_geometry.LidarGeometryCost`, so that CREStE and geometric-only avoid
    the same detected obstacles and differ only in the cost. ``None``: the pipeline's own mask."""
    latency_ms: list[dict[str, float]] = field(default_factory=list, init=False)
    """Stage latencies of every perception."""
    _last: tuple[CostMap, np.ndarray] | None = field(default=None, init=False, repr=False)
    _calls: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.period_ticks < 1:
            raise ValueError(f"SensorLoopCost.period_ticks must be >= 1, got {self.period_ticks}")
        from creste_lab.sim.generate import rig_calibration

        self.grid = self.pipeline.spec.grid
        self.calib = rig_calibration(self.pipeline.pipeline)
        self.pipeline.reset_memory()  # the pipeline's map memory (RuntimeConfig.memory_blend) starts empty

    def perceive(self, t_s: float, pose: np.ndarray) -> CostMap:
        """Render at ``pose`` and run the chain's perception stages; returns the cost map."""
        import time

        from creste_lab.sim.generate import render_sensors

        k = len(self.latency_ms)
        t0 = time.perf_counter()
        T_wl, lid, cam = render_sensors(self.world, self.agents, pose, t_s, self.pipeline.pipeline, self.seed, k)
        frame = SensorFrame("loop", k, float(t_s), cam.image_rgb, lid.sweep[lid.valid], self.calib, T_wl)
        render_ms = (time.perf_counter() - t0) * 1e3
        _, cm, lat = self.pipeline.perceive_cost(frame)
        self.latency_ms.append({"render": render_ms, **lat})
        return cm

    def __call__(self, frame) -> CostMap:
        """The cost map at a :class:`~creste_lab.eval.costs.SimFrame` (true pose and time)."""
        pose = np.array([frame.x_m, frame.y_m, frame.yaw_rad])
        jumped = self._last is not None and float(np.hypot(*(pose[:2] - self._last[1][:2]))) > self.reperceive_jump_m
        if self._last is None or jumped or self._calls % self.period_ticks == 0:
            self._last = (self.pipeline.fuse(self.perceive(frame.t_s, pose), pose), pose)
            out = self._last[0]
        else:
            out = warp_cost_map(self._last[0], self._last[1], pose)
        self._calls += 1
        if self.obstacles is not None:
            out = CostMap(out.cost, self.obstacles(frame).lethal_on(out.grid), out.grid)
        return out
