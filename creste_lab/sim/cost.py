"""The hidden operator cost of the embedded world (the preferences the expert and the simulated operator share).

The simulated operator prefers paved pedestrian surfaces, tolerates grass and dirt, uses the road
only on crosswalks, and never drives into a curb or an obstacle. That preference is a per-class cost
per metre (:data:`CLASS_COST`), made lethal (+inf) wherever the geometry says the robot cannot go
(a solid column taller than :data:`OBSTACLE_HEIGHT_M`, a ground step steeper than
:data:`STEP_LETHAL_M`), then inflated by the robot's half-width and softened just beyond it.

The expert demonstrations are optimal paths under this cost, and the operator that labels
counterfactuals and counts interventions reads the same map, so it is kept hidden from the learner.

Example:
    >>> t = np.full((5, 5), int(Terrain.SIDEWALK), np.uint8)
    >>> t[2, 4] = int(Terrain.POLE)
    >>> g = np.zeros((5, 5), np.float32)
    >>> h = g.copy()
    >>> h[2, 4] = 1.0
    >>> c = operator_cost(t, h, g, resolution_m=0.1, inflation_m=0.1, soft_margin_m=0.0)
    >>> bool(np.isinf(c[2, 3])), float(c[2, 1])
    (True, 1.0)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType

import numpy as np
from scipy import ndimage

from creste_lab.sim.scene import Terrain

__all__ = ["CLASS_COST", "OBSTACLE_HEIGHT_M", "STEP_LETHAL_M", "class_cost_lut", "lethal_mask", "operator_cost"]

_INF = math.inf

CLASS_COST: Mapping[Terrain, float] = MappingProxyType(
    {
        Terrain.UNKNOWN: _INF,  # nothing known there (outside the map, water): never plan through it
        Terrain.ROAD: _INF,  # the carriageway is off limits except on crosswalks
        Terrain.SIDEWALK: 1.0,
        Terrain.FOOTWAY: 1.0,
        Terrain.CROSSWALK: 1.0,  # the only legal way across a road
        Terrain.GRASS: 2.5,  # allowed, but the operator would rather stay on paving
        Terrain.DIRT: 3.0,  # rougher than grass
        Terrain.BUILDING: _INF,
        Terrain.CURB: _INF,  # the 0.15 m step is more than a Jackal can climb
        Terrain.RAMP: 1.0,  # lowered curb: where crossings and driveways meet the sidewalk
        Terrain.POLE: _INF,
        Terrain.TREE: _INF,  # the trunk; the canopy is overhead and costs nothing
        Terrain.BENCH: _INF,
        Terrain.PARKED_CAR: _INF,
        Terrain.PEDESTRIAN: _INF,  # moving agents never appear in the static raster, but stay lethal if stamped
        Terrain.CAR: _INF,
    }
)
"""Operator cost per metre driven on each :class:`Terrain` class (+inf is lethal)."""

OBSTACLE_HEIGHT_M = 0.25
"""A solid column rising more than this above its ground (``height_m − ground_m``) is lethal."""

STEP_LETHAL_M = 0.12
"""A ground step larger than this to any 8-neighbour is lethal on both sides: the robot may mount the
0.10 m lip from a sidewalk (0.15 m) onto grass (0.05 m), never a 0.15 m curb."""


def class_cost_lut() -> np.ndarray:
    """(256,) float32 lookup table ``terrain code → cost per metre``; codes outside :class:`Terrain` are +inf."""
    lut = np.full(256, np.inf, np.float32)
    for cls, cost in CLASS_COST.items():
        lut[int(cls)] = cost
    return lut


def _max_step(ground_m: np.ndarray) -> np.ndarray:
    """(H, W) largest absolute ground difference to any in-bounds 8-neighbour."""
    g = ground_m.astype(np.float32, copy=False)
    out = np.zeros(g.shape, np.float32)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            ys = slice(max(dy, 0), g.shape[0] + min(dy, 0))  # cells that have this neighbour
            yn = slice(max(-dy, 0), g.shape[0] + min(-dy, 0))
            xs = slice(max(dx, 0), g.shape[1] + min(dx, 0))
            xn = slice(max(-dx, 0), g.shape[1] + min(-dx, 0))
            np.maximum(out[ys, xs], np.abs(g[ys, xs] - g[yn, xn]), out=out[ys, xs])
    return out


def lethal_mask(terrain: np.ndarray, height_m: np.ndarray, ground_m: np.ndarray) -> np.ndarray:
    """Cells the robot must never enter, before inflation.

    A cell is lethal when its class costs +inf in :data:`CLASS_COST`, when a solid column stands more
    than :data:`OBSTACLE_HEIGHT_M` above its ground, or when its ground steps by more than
    :data:`STEP_LETHAL_M` to an 8-neighbour.

    Args:
        terrain: (H, W) uint8 :class:`Terrain` codes.
        height_m: (H, W) top of the solid column, metres.
        ground_m: (H, W) ground height, metres.

    Returns:
        (H, W) bool.
    """
    _check(terrain, height_m, ground_m)
    base = class_cost_lut()[terrain]
    tall = (height_m.astype(np.float32) - ground_m.astype(np.float32)) > OBSTACLE_HEIGHT_M
    return np.isinf(base) | tall | (_max_step(ground_m) > STEP_LETHAL_M)


def operator_cost(
    terrain: np.ndarray,
    height_m: np.ndarray,
    ground_m: np.ndarray,
    *,
    resolution_m: float,
    inflation_m: float = 0.3,
    soft_margin_m: float = 0.5,
    soft_extra: float = 1.0,
) -> np.ndarray:
    """The hidden operator cost per metre of every cell (+inf is lethal).

    ``cost = CLASS_COST[terrain]`` where free; every cell within ``inflation_m`` of a lethal cell
    (see :func:`lethal_mask`) is lethal too (the robot is a point inflated by its half-width); a cell
    at distance ``d`` in ``(inflation_m, inflation_m + soft_margin_m]`` pays
    ``soft_extra · (1 − (d − inflation_m) / soft_margin_m)`` on top, so optimal paths keep clear of
    curbs and poles instead of grazing them. Distances are exact Euclidean cell-centre distances
    computed from integer offsets, so the map is bit-identical on any machine.

    Args:
        terrain: (H, W) uint8 :class:`Terrain` codes.
        height_m: (H, W) top of the solid column, metres.
        ground_m: (H, W) ground height, metres.
        resolution_m: cell edge, metres.
        inflation_m: robot half-width, metres.
        soft_margin_m: width of the soft band beyond the inflation, metres (0 disables it).
        soft_extra: extra cost per metre at the inner edge of the soft band.

    Returns:
        (H, W) float32 cost per metre driven.

    Raises:
        ValueError: on mismatched shapes or non-positive resolution / negative margins.
    """
    _check(terrain, height_m, ground_m)
    if not resolution_m > 0:
        raise ValueError(f"operator_cost: resolution_m must be > 0, got {resolution_m}")
    if inflation_m < 0 or soft_margin_m < 0 or soft_extra < 0:
        raise ValueError(
            "operator_cost: inflation_m, soft_margin_m and soft_extra must be >= 0, "
            f"got {inflation_m}, {soft_margin_m}, {soft_extra}"
        )
    cost = class_cost_lut()[terrain]
    lethal = lethal_mask(terrain, height_m, ground_m)
    if not lethal.any():
        return cost
    # Nearest lethal cell of every cell (feature transform, integer indices), then the exact distance.
    ft = ndimage.distance_transform_edt(~lethal, return_distances=False, return_indices=True)
    iy = np.arange(terrain.shape[0], dtype=np.int32)[:, None]
    ix = np.arange(terrain.shape[1], dtype=np.int32)[None, :]
    dy = ft[0] - iy
    dx = ft[1] - ix
    d_m = np.sqrt((dy * dy + dx * dx).astype(np.float64)) * resolution_m
    tol = 1e-6 * resolution_m  # 3 cells × 0.1 m must count as 0.3 m
    cost = cost.copy()
    cost[d_m <= inflation_m + tol] = np.inf
    if soft_margin_m > 0 and soft_extra > 0:
        w = 1.0 - (d_m - inflation_m) / soft_margin_m
        band = (d_m > inflation_m + tol) & (w > 0.0) & np.isfinite(cost)
        cost[band] += (soft_extra * w[band]).astype(np.float32)
    return cost


def _check(terrain: np.ndarray, height_m: np.ndarray, ground_m: np.ndarray) -> None:
    if terrain.ndim != 2 or terrain.dtype != np.uint8:
        raise ValueError(f"operator_cost: terrain must be (H, W) uint8, got {terrain.shape} {terrain.dtype}")
    if height_m.shape != terrain.shape or ground_m.shape != terrain.shape:
        raise ValueError(
            f"operator_cost: height_m {height_m.shape} and ground_m {ground_m.shape} must match terrain {terrain.shape}"
        )
