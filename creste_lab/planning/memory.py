"""A cost map that remembers what earlier perceptions saw, carried along by the robot's odometry.

A camera sees a narrow wedge: the reward grid's field of view is about a metre wide one metre ahead of the robot,
and every cell outside it reads as unknown (cost 1). Planning on the latest perception alone, every arc that turns
leaves the wedge within a metre or two and is priced as if it ran into the unknown, so the planner keeps going
straight, alongside a pond's edge or towards a bench, until no arc is free. The paper's deployed planner
(graph_navigation's cost-map client) does not plan on one frame: it accumulates the maps over odometry, so the ground
beside the robot, seen when it was still ahead, stays known.

:class:`CostMapMemory` does that. It keeps the costs in a world-fixed raster of the ego grid's resolution around the
robot (re-centred by whole cells as the robot drives, so a remembered value never moves), and on every new
perception (:meth:`CostMapMemory.update`) it reads the raster at the ego cells and fuses cell by cell:

- a cell the new perception sees and the memory knows: ``blend · new + (1 − blend) · remembered``;
- a cell only the new perception sees: the new cost;
- a cell only the memory knows: the remembered cost (it left the field of view, e.g. beside the robot);
- a cell neither knows: unknown, cost 1;

then writes the cells the perception saw back into the raster (each raster cell takes the ego cell its centre lies
in, so a turn leaves no holes). Between perceptions, :meth:`CostMapMemory.at` reads the raster in the current ego
frame. Each value is resampled once on the way in and once on the way out; re-warping an ego-frame memory on every
update instead would let the remembered cells creep by up to half a cell per update (with the 10 Hz updates of the
ground-truth perception they would travel along with the robot). The lethal mask is not remembered: it is the
latest perception's, warped (:func:`warp_ego`; obstacle checks keep their own memory, and agents move). A pose jump
longer than ``reset_jump_m`` (an operator putting the robot down elsewhere, a relocalisation) clears the memory.

Not every reading is worth the same. Ground closer than ``near_m`` (by default the nearest ground the LiDAR's
lowest beam reaches, 1.8 m on the lab rig) has no LiDAR return to anchor the camera's features, so the encoder places
them by its predicted depth alone, and on held-out areas those readings are the least reliable ones
(``docs/runtime.md``). With ``near_weight < 1`` such a reading counts less: each raster cell keeps the trust ``t`` of
what it remembers (1 for a reading beyond ``near_m``, ``near_weight`` for one inside it), and a reading of weight
``w`` enters with the share ``s = blend · w / max(w, t)``; the cell's trust becomes ``s · w + (1 − s) · t``. A cell
seen well from afar then barely moves when the robot drives over it, and a cell seen only up close still takes the
reading. With every weight 1 the rule is the plain blend.

The reference's client keeps ``min(new, old + 255 / inflation_rate)`` for every newly seen cell, a cost that falls at
once and rises by a fixed step per update; this module uses a plain blend instead (documented in ``docs/runtime.md``),
which treats a cheaper and a dearer new reading alike.

Example:
    >>> import numpy as np
    >>> from creste_lab.geometry import BevGrid, ego_to_world, world_to_ego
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

from creste_lab.geometry import BevGrid, ego_to_world, world_to_ego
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
    ij, inside = grid.world_to_index(world_to_ego(pose_then, ego_to_world(pose_now, xy)))
    out = np.full(len(xy), fill, dtype=np.result_type(v.dtype, np.asarray(fill).dtype))
    ij = ij[inside]
    out[inside] = v[ij[:, 0], ij[:, 1]]
    return out.reshape(grid.shape)


class CostMapMemory:
    """Cost maps fused over odometry in a world-fixed raster (module docstring). Stateful: one per robot and run."""

    def __init__(self, blend: float = 0.5, reset_jump_m: float = 2.0, margin_m: float = 4.0, *,
                 keep_unseen: bool = True, near_m: float = 0.0, near_weight: float = 1.0) -> None:
        """``blend``: weight of the newest perception where the memory also knows a cell, in (0, 1] (1: the newest
        reading replaces the remembered one, but cells out of view are still kept). ``reset_jump_m``: a pose jump
        longer than this between two calls clears the memory, metres (> 0). ``margin_m``: how far the robot may move
        from the raster's centre before the raster is re-centred (by whole cells, so no value moves), metres (> 0).
        ``keep_unseen``: the returned maps show remembered cells the new perception does not see; ``False``: they read
        unknown (1), so the memory only averages the cells in view over time (an ablation of the two effects).
        ``near_m``, ``near_weight``: a reading of a cell closer to the robot than ``near_m`` metres (≥ 0) weighs
        ``near_weight`` (in (0, 1]) against 1 for the others (module docstring).

        Raises:
            ValueError: on a blend or near weight outside (0, 1], a jump or margin that is not > 0, a negative near_m.
        """
        if not 0.0 < blend <= 1.0:
            raise ValueError(f"CostMapMemory: blend must be in (0, 1], got {blend}")
        if not reset_jump_m > 0:
            raise ValueError(f"CostMapMemory: reset_jump_m must be > 0, got {reset_jump_m}")
        if not margin_m > 0:
            raise ValueError(f"CostMapMemory: margin_m must be > 0, got {margin_m}")
        if not near_m >= 0:
            raise ValueError(f"CostMapMemory: near_m must be >= 0, got {near_m}")
        if not 0.0 < near_weight <= 1.0:
            raise ValueError(f"CostMapMemory: near_weight must be in (0, 1], got {near_weight}")
        self.blend = float(blend)
        self.reset_jump_m = float(reset_jump_m)
        self.margin_m = float(margin_m)
        self.keep_unseen = bool(keep_unseen)
        self.near_m, self.near_weight = float(near_m), float(near_weight)
        self.reset()

    def reset(self) -> None:
        """Forget everything."""
        self._cost: np.ndarray | None = None  # (n, n) world raster, [ix, iy]; NaN = unknown
        self._trust = np.zeros((0, 0), np.float32)  # (n, n) trust of what each raster cell remembers
        self._origin = np.zeros(2)  # world (x, y) of the raster's corner, a multiple of the resolution
        self._grid: BevGrid | None = None
        self._pose: np.ndarray | None = None  # pose of the last update
        self._lethal: np.ndarray | None = None  # the last perception's lethal mask, in its ego frame
        self._known: np.ndarray | None = None  # ego-frame known cells after the last update
        self._last = np.zeros((0, 0), np.float32)  # the last returned cost
        self._centres = np.zeros((0, 2))  # the ego grid's cell centres, (H·W, 2)
        self._reading_weight = np.zeros((0, 0), np.float32)  # (H, W) weight of a reading in each ego cell

    @property
    def known(self) -> np.ndarray | None:
        """(H, W) bool cells the memory knows, in the ego frame of the last update (``None`` before the first)."""
        return self._known

    # -- the world raster ---------------------------------------------------------------------

    def _start(self, grid: BevGrid, pose: np.ndarray) -> None:
        res = grid.resolution_m
        reach = float(np.abs(grid.cell_centres()).max()) * math.sqrt(2.0) + res
        n = int(math.ceil(2.0 * (reach + self.margin_m) / res))
        self._grid, self._cost = grid, np.full((n, n), np.nan, np.float32)
        self._trust = np.ones((n, n), np.float32)
        self._centres = grid.cell_centres().reshape(-1, 2)
        near = (np.hypot(*self._centres.T) < self.near_m).reshape(grid.shape)
        self._reading_weight = np.where(near, np.float32(self.near_weight), np.float32(1.0)).astype(np.float32)
        self._origin = np.floor((pose[:2] - 0.5 * n * res) / res) * res

    def _recentre(self, pose: np.ndarray) -> None:
        assert self._cost is not None and self._grid is not None
        res, n = self._grid.resolution_m, self._cost.shape[0]
        centre = self._origin + 0.5 * n * res
        if float(np.abs(pose[:2] - centre).max()) <= self.margin_m:
            return
        shift = np.round((pose[:2] - centre) / res).astype(int)  # whole cells
        new, trust = np.full_like(self._cost, np.nan), np.ones_like(self._trust)
        src = [slice(max(0, s), min(n, n + s)) for s in shift]
        dst = [slice(max(0, -s), min(n, n - s)) for s in shift]
        new[dst[0], dst[1]] = self._cost[src[0], src[1]]
        trust[dst[0], dst[1]] = self._trust[src[0], src[1]]
        self._cost, self._trust, self._origin = new, trust, self._origin + shift * res

    def _raster_index(self, world_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        assert self._cost is not None and self._grid is not None
        ij = np.floor((world_xy - self._origin) / self._grid.resolution_m).astype(np.int64)
        n = self._cost.shape[0]
        return ij, (ij >= 0).all(-1) & (ij < n).all(-1)

    def _lookup(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raster indices of the ego cells' centres seen from ``pose`` and which of them lie inside the raster."""
        return self._raster_index(ego_to_world(pose, self._centres))

    @staticmethod
    def _read(raster: np.ndarray, lookup: tuple[np.ndarray, np.ndarray], shape: tuple[int, int]) -> np.ndarray:
        """(H, W) ``raster`` at a :meth:`_lookup`'s cells (NaN outside the raster)."""
        ij, inside = lookup
        out = np.full(len(ij), np.nan, np.float32)
        out[inside] = raster[ij[inside, 0], ij[inside, 1]]
        return out.reshape(shape)

    def _sample(self, grid: BevGrid, pose: np.ndarray) -> np.ndarray:
        """(H, W) the cost raster at the ego cells' centres seen from ``pose`` (NaN where unknown)."""
        assert self._cost is not None
        return self._read(self._cost, self._lookup(pose), grid.shape)

    def _write(self, grid: BevGrid, pose: np.ndarray, values: np.ndarray, known: np.ndarray,
               trust: np.ndarray) -> None:  # fmt: skip
        """Every raster cell whose centre lies in a ``known`` ego cell takes that cell's value and trust (no holes)."""
        assert self._cost is not None
        res, n = grid.resolution_m, self._cost.shape[0]
        seen = ego_to_world(pose, self._centres)  # the ego cells' centres in the world: their bounding box
        lo = np.clip(np.floor((seen.min(0) - self._origin) / res).astype(int) - 1, 0, n)
        hi = np.clip(np.ceil((seen.max(0) - self._origin) / res).astype(int) + 1, 0, n)
        ix, iy = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
        world = self._origin + (np.stack([ix, iy], -1).reshape(-1, 2) + 0.5) * res
        e_ij, inside = grid.world_to_index(world_to_ego(pose, world))
        take = np.zeros(len(world), bool)
        take[inside] = known[e_ij[inside, 0], e_ij[inside, 1]]
        rx, ry = ix.reshape(-1)[take], iy.reshape(-1)[take]
        self._cost[rx, ry] = values[e_ij[take, 0], e_ij[take, 1]]
        self._trust[rx, ry] = trust[e_ij[take, 0], e_ij[take, 1]]

    # -- the interface ------------------------------------------------------------------------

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
        if self._cost is None or self._pose is None or float(np.hypot(*(pose[:2] - self._pose[:2]))) > self.reset_jump_m:
            self._start(grid, pose)
        self._recentre(pose)
        new = np.asarray(cost_map.cost, np.float32)
        assert self._cost is not None
        look = self._lookup(pose)  # one lookup for the cost and the trust
        old = self._read(self._cost, look, grid.shape)
        old_known = ~np.isnan(old)
        w = self._reading_weight
        if self.near_weight == 1.0:  # every reading weighs the same: the plain blend
            share, trust = np.float32(self.blend), np.ones(grid.shape, np.float32)
        else:
            t_old = np.nan_to_num(self._read(self._trust, look, grid.shape), nan=1.0)
            share = self.blend * w / np.maximum(w, t_old)
            trust = np.where(old_known, share * w + (1.0 - share) * t_old, w).astype(np.float32)
        fused = np.where(old_known, share * new + (1.0 - share) * np.nan_to_num(old), new)
        cost = np.where(new_known, fused, np.where(old_known, old, np.float32(1.0))).astype(np.float32)
        self._write(grid, pose, cost, new_known, trust)
        self._pose, self._lethal, self._known = pose.copy(), np.asarray(cost_map.lethal, bool).copy(), new_known | old_known
        if not self.keep_unseen:
            cost = np.where(new_known, cost, np.float32(1.0)).astype(np.float32)
        self._last = cost
        return CostMap(cost, self._lethal.copy(), grid)

    def at(self, pose: np.ndarray) -> CostMap:
        """The memory in the ego frame at ``pose`` (between perceptions; cells it does not know read 1; the last
        perception's lethal mask, warped).

        Raises:
            RuntimeError: before the first :meth:`update`.
        """
        if self._cost is None or self._grid is None or self._pose is None or self._lethal is None:
            raise RuntimeError("CostMapMemory.at: nothing remembered yet (call update first)")
        pose = np.asarray(pose, np.float64).reshape(3)
        g = self._grid
        if self.keep_unseen:
            v = self._sample(g, pose)
            cost = np.where(np.isnan(v), np.float32(1.0), v).astype(np.float32)
        else:  # only what the last perception saw
            cost = warp_ego(self._last, g, self._pose, pose, 1.0).astype(np.float32)
        return CostMap(cost, warp_ego(self._lethal, g, self._pose, pose, False).astype(bool), g)
