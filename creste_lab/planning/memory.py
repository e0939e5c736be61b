"""A cost map that remembers what earlier perceptions saw, carried along by the robot's odometry.

A camera sees a narrow wedge: the reward grid's field of view is about a metre wide one metre ahead of the robot,
and every cell outside it reads as unknown (cost 1). Planning on the latest perception alone, every arc that turns
leaves the wedge within a metre or two and is priced as if it ran into the unknown, so the planner keeps going
straight, alongside a pond's edge or towards a bench, until no arc is free. The paper's deployed planner
(graph_navigation's cost-map client) does not plan on one frame: it accumulates the maps over odometry, so the ground
beside the robot, seen when it was still ahead, stays known.

:class:`CostMapMemory` does that. On every new perception (:meth:`CostMapMemory.update`) the remembered map is
re-expressed in the new ego frame (:func:`warp_ego`, nearest cell) and fused cell by cell:

- a cell the new perception sees and the memory knows: ``blend · new + (1 − blend) · remembered``;
- a cell only the new perception sees: the new cost;
- a cell only the memory knows: the remembered cost (it left the field of view, e.g. beside the robot);
- a cell neither knows: unknown, cost 1.

Between perceptions, :meth:`CostMapMemory.at` gives the memory in the current ego frame. The lethal mask is not
remembered: it is the latest perception's, warped (obstacle checks keep their own memory, and agents move). A pose
jump longer than ``reset_jump_m`` (an operator putting the robot down elsewhere, a relocalisation) clears the memory.
Cells behind the grid's edge are forgotten as the robot drives on.

The reference's client keeps ``min(new, old + 255 / inflation_rate)`` for every newly seen cell, a cost that falls at
once and rises by a fixed step per update; this module uses a plain blend instead (documented in ``docs/runtime.md``),
which treats a cheaper and a dearer new reading alike.

Example:
    >>> import numpy as np
    >>> from creste_lab.geometry import BevGrid
    >>> from creste_lab.planning.navigator import CostMap
    >>> g = BevGrid.centred(4, 4, 1.0)
    >>> mem = CostMapMemory(blend=0.5)
    >>> seen = np.zeros(g.shape, bool); seen[0, 1] = True      # one cell 1.5 m ahead, 0.5 m left
    >>> c = np.where(seen, 0.25, 1.0).astype(np.float32)
    >>> m = mem.update(CostMap(c, np.zeros(g.shape, bool), g), np.zeros(3), known=seen)
    >>> m = mem.update(CostMap(np.ones(g.shape, np.float32), np.zeros(g.shape, bool), g), np.array([1.0, 0.0, 0.0]),
    ...                known=np.zeros(g.shape, bool))            # 1 m on, the new frame sees nothing
    >>> float(m.cost[1, 1]), int(mem.known.sum())                # the cell is now 0.5 m ahead, still known
    (0.25, 1)
"""

from __future__ import annotations

import math

import numpy as np

from creste_lab.geometry import BevGrid
from creste_lab.planning.navigator import CostMap

__all__ = ["CostMapMemory", "warp_ego"]


def warp_ego(values: np.ndarray, grid: BevGrid, pose_then: np.ndarray, pose_now: np.ndarray, fill: float | bool) -> np.ndarray:
    """Re-express an ego-frame map seen at world pose ``(x, y, yaw)`` ``pose_then`` in the ego frame at ``pose_now``.

    Nearest cell; cells of the new frame that fall outside the old map get ``fill``.

    Example:
        >>> g = BevGrid.centred(4, 4, 1.0)
        >>> v = np.zeros(g.shape); v[0, 1] = 5.0                       # 1.5 m ahead, 0.5 m left
        >>> w = warp_ego(v, g, np.zeros(3), np.array([1.0, 0.0, 0.0]), -1.0)
        >>> float(w[1, 1]), float(w[0, 1])                             # now 0.5 m ahead; the far row was never seen
        (5.0, -1.0)
    """
    v = np.asarray(values)
    if v.shape != grid.shape:
        raise ValueError(f"warp_ego: values must have the grid's shape {grid.shape}, got {v.shape}")
    xy = grid.cell_centres().reshape(-1, 2)
    x1, y1, t1 = (float(a) for a in pose_now)
    x0, y0, t0 = (float(a) for a in pose_then)
    c1, s1 = math.cos(t1), math.sin(t1)
    wx, wy = x1 + c1 * xy[:, 0] - s1 * xy[:, 1], y1 + s1 * xy[:, 0] + c1 * xy[:, 1]
    c0, s0 = math.cos(t0), math.sin(t0)
    dx, dy = wx - x0, wy - y0
    ij, inside = grid.world_to_index(np.stack([c0 * dx + s0 * dy, -s0 * dx + c0 * dy], 1))
    out = np.full(len(xy), fill, dtype=np.result_type(v.dtype, np.asarray(fill).dtype))
    ij = ij[inside]
    out[inside] = v[ij[:, 0], ij[:, 1]]
    return out.reshape(grid.shape)


class CostMapMemory:
    """Cost maps fused over odometry (module docstring). Stateful: one per robot and run."""

    def __init__(self, blend: float = 0.5, reset_jump_m: float = 2.0) -> None:
        """``blend``: weight of the newest perception where the memory also knows a cell, in (0, 1] (1: the newest
        reading replaces the remembered one, but cells out of view are still kept). ``reset_jump_m``: a pose jump
        longer than this between two calls clears the memory, metres (> 0).

        Raises:
            ValueError: on a blend outside (0, 1] or a jump that is not > 0.
        """
        if not 0.0 < blend <= 1.0:
            raise ValueError(f"CostMapMemory: blend must be in (0, 1], got {blend}")
        if not reset_jump_m > 0:
            raise ValueError(f"CostMapMemory: reset_jump_m must be > 0, got {reset_jump_m}")
        self.blend = float(blend)
        self.reset_jump_m = float(reset_jump_m)
        self.reset()

    def reset(self) -> None:
        """Forget everything."""
        self._cost: np.ndarray | None = None
        self._known: np.ndarray | None = None
        self._lethal: np.ndarray | None = None
        self._grid: BevGrid | None = None
        self._pose: np.ndarray | None = None

    @property
    def known(self) -> np.ndarray | None:
        """(H, W) bool cells the memory knows, in the ego frame of the last update (``None`` before the first)."""
        return self._known

    def _jumped(self, pose: np.ndarray) -> bool:
        assert self._pose is not None
        return float(np.hypot(*(pose[:2] - self._pose[:2]))) > self.reset_jump_m

    def update(self, cost_map: CostMap, pose: np.ndarray, known: np.ndarray | None = None) -> CostMap:
        """Fuse a new perception seen at world pose ``pose`` ``(x, y, yaw)``; returns the fused map in its ego frame.

        Args:
            cost_map: the new perception's cost map (its lethal mask is kept as it is).
            pose: (3,) the world pose the perception was made at (odometry or GPS; any frame that is consistent).
            known: (H, W) bool cells the perception sees (its field of view); default: cells with cost < 1.

        Raises:
            ValueError: a ``known`` mask of the wrong shape, or a cost map on another grid than the memory's.
        """
        pose = np.asarray(pose, np.float64).reshape(3)
        grid = cost_map.grid
        new_known = np.asarray(cost_map.cost < 1.0) if known is None else np.asarray(known, bool)
        if new_known.shape != grid.shape:
            raise ValueError(f"CostMapMemory.update: known must have the grid's shape {grid.shape}, got {new_known.shape}")
        if self._grid is not None and grid != self._grid:
            raise ValueError("CostMapMemory.update: the cost map's grid differs from the remembered maps' (reset first)")
        new_cost = np.asarray(cost_map.cost, np.float32)
        if self._cost is None or self._pose is None or self._known is None or self._jumped(pose):
            cost, kn = np.where(new_known, new_cost, np.float32(1.0)), new_known.copy()
        else:
            old = warp_ego(self._cost, grid, self._pose, pose, 1.0)
            old_known = warp_ego(self._known, grid, self._pose, pose, False).astype(bool)
            both = new_known & old_known
            cost = np.where(new_known, new_cost, np.where(old_known, old, np.float32(1.0)))
            cost = np.where(both, self.blend * new_cost + (1.0 - self.blend) * old, cost)
            kn = new_known | old_known
        self._cost, self._known = cost.astype(np.float32), kn
        self._lethal, self._grid, self._pose = np.asarray(cost_map.lethal, bool).copy(), grid, pose.copy()
        return CostMap(self._cost.copy(), self._lethal.copy(), grid)

    def at(self, pose: np.ndarray) -> CostMap:
        """The memory in the ego frame at ``pose`` (between perceptions; cells it does not know read 1).

        Raises:
            RuntimeError: before the first :meth:`update`.
        """
        if self._cost is None or self._grid is None or self._pose is None or self._lethal is None:
            raise RuntimeError("CostMapMemory.at: nothing remembered yet (call update first)")
        pose = np.asarray(pose, np.float64).reshape(3)
        g = self._grid
        cost = warp_ego(self._cost, g, self._pose, pose, 1.0).astype(np.float32)
        lethal = warp_ego(self._lethal, g, self._pose, pose, False).astype(bool)
        return CostMap(cost, lethal, g)
