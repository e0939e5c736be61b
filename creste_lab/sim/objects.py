"""Stand the static objects of one area on its ground (step 5 of :func:`~creste_lab.sim.world.build_world`).

:func:`_place_objects` places trees (trunk + canopy slab, from OSM tree nodes and tree rows), poles (street lamps,
bollard nodes and bollard rows), benches (their long side along the nearest walkable way) and seeded parked cars
along the kerb side of parking roads (:func:`_park_cars`). An object is stamped only if its whole footprint lies
inside the raster, on allowed ground and on no other object.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from creste_lab.geometry import RasterGrid
from creste_lab.sim.areas import AreaSpec
from creste_lab.sim.osm_features import _Features, _Node, _quantise_mm, _Road
from creste_lab.sim.raster import _resample, _rng, _seg_lengths
from creste_lab.sim.scene import Terrain

__all__ = [
    "PARKING_ROAD_TYPES",
    "TREE_TRUNK_RADIUS_M",
    "TREE_CANOPY_RADIUS_M",
    "TREE_CANOPY_LO_M",
    "TREE_CANOPY_HI_M",
    "TREE_ROW_SPACING_M",
    "POLE_RADIUS_M",
    "LAMP_HEIGHT_M",
    "BOLLARD_HEIGHT_M",
    "BOLLARD_ROW_SPACING_M",
    "BENCH_SIZE_M",
    "CAR_SIZE_M",
    "CAR_FILL_PROB",
]

# --------------------------------------------------------------------------------------------
# Sizes (metres)
# --------------------------------------------------------------------------------------------

PARKING_ROAD_TYPES = frozenset({"tertiary", "residential", "unclassified", "living_street", "service"})
"""Roads along whose edges parked cars are seeded."""

TREE_TRUNK_RADIUS_M = 0.2
TREE_CANOPY_RADIUS_M = (1.5, 2.5)
TREE_CANOPY_LO_M = (2.2, 2.5)
TREE_CANOPY_HI_M = (5.0, 7.0)
TREE_ROW_SPACING_M = 7.0
POLE_RADIUS_M = 0.12
LAMP_HEIGHT_M = 4.0
BOLLARD_HEIGHT_M = 1.0
BOLLARD_ROW_SPACING_M = 1.5
BENCH_SIZE_M = (1.6, 0.5, 0.5)
"""Bench length, depth, height."""
CAR_SIZE_M = (4.4, 1.8, 1.5)
"""Parked car length, width, height."""
CAR_FILL_PROB = 0.7
"""Probability that a parking slot along a parking road side holds a car."""

# --------------------------------------------------------------------------------------------
# Footprints and stamping
# --------------------------------------------------------------------------------------------

_FREE_GROUND = np.zeros(256, bool)
_FREE_GROUND[[Terrain.SIDEWALK, Terrain.FOOTWAY, Terrain.GRASS, Terrain.DIRT]] = True


@dataclass
class _Objects:
    """Objects being placed: rasters and per-object records."""

    index: np.ndarray
    """(ny, nx) int32 1-based object index (0 = none)."""
    records: list[tuple[Terrain, tuple[float, float], float, tuple[int, int, int]]] = field(default_factory=list)
    """(kind, centre, height above ground, colour) per object."""


def _patch(grid: RasterGrid, cx: float, cy: float, r: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cell index grids (yy, xx) and cell-centre offsets (px, py) of the square of half-size r around (cx, cy)."""
    res = grid.resolution_m
    ix0 = max(int(math.floor((cx - r - grid.x0_m) / res)), 0)
    ix1 = min(int(math.floor((cx + r - grid.x0_m) / res)) + 1, grid.nx)
    iy0 = max(int(math.floor((cy - r - grid.y0_m) / res)), 0)
    iy1 = min(int(math.floor((cy + r - grid.y0_m) / res)) + 1, grid.ny)
    yy, xx = np.mgrid[iy0 : max(iy1, iy0), ix0 : max(ix1, ix0)]
    px = grid.x0_m + (xx + 0.5) * res - cx
    py = grid.y0_m + (yy + 0.5) * res - cy
    return yy, xx, px, py


def _disc(grid: RasterGrid, c: tuple[float, float], r: float) -> tuple[np.ndarray, np.ndarray]:
    """Cells whose centres lie within r of c (at least the cell containing c, if inside)."""
    yy, xx, px, py = _patch(grid, c[0], c[1], r + grid.resolution_m)
    m = px * px + py * py <= r * r
    if not m.any():
        (iy, ix), inside = grid.world_to_index(np.asarray(c))
        return (np.array([iy]), np.array([ix])) if inside else (np.zeros(0, int), np.zeros(0, int))
    return yy[m], xx[m]


def _box(
    grid: RasterGrid, c: tuple[float, float], u: np.ndarray, length: float, width: float
) -> tuple[np.ndarray, np.ndarray]:
    """Cells whose centres lie in the rectangle of the given length along unit u and width across it."""
    yy, xx, px, py = _patch(grid, c[0], c[1], 0.5 * math.sqrt(length * length + width * width) + grid.resolution_m)
    along = px * u[0] + py * u[1]
    across = py * u[0] - px * u[1]
    m = (np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)
    return yy[m], xx[m]


def _try_place(
    objs: _Objects,
    terrain: np.ndarray,
    allowed: np.ndarray,
    cells: tuple[np.ndarray, np.ndarray],
    kind: Terrain,
    centre: tuple[float, float],
    height: float,
    colour: tuple[int, int, int],
    expected: int,
) -> bool:
    """Stamp an object if its whole footprint is inside the raster, on allowed ground and free."""
    ys, xs = cells
    if len(ys) == 0 or len(ys) < expected:
        return False
    if not allowed[terrain[ys, xs]].all() or objs.index[ys, xs].any():
        return False
    objs.records.append((kind, centre, height, colour))
    objs.index[ys, xs] = len(objs.records)
    return True


_Canopy = tuple[np.ndarray, np.ndarray, float, float]
"""A placed tree's canopy: ``(cells_y, cells_x, lo, hi)``, slab bottom and top above the ground (metres)."""


def _place_objects(
    grid: RasterGrid,
    f: _Features,
    nodes: list[_Node],
    terrain: np.ndarray,
    walk_lines: list[np.ndarray],
    area: AreaSpec,
    seed: int,
) -> tuple[_Objects, list[_Canopy]]:
    """Place trees, poles, benches and parked cars.

    Returns:
        The objects, and per placed tree its canopy ``(cells_y, cells_x, lo, hi)`` (slab bottom and
        top above the ground, metres).
    """
    objs = _Objects(np.zeros(grid.shape, np.int32))
    canopies = _place_trees(grid, f, nodes, terrain, objs, _rng(seed, area.name, "trees"))
    _place_poles(grid, f, nodes, terrain, objs)
    _place_benches(grid, nodes, terrain, walk_lines, objs, _rng(seed, area.name, "benches"))
    _park_cars(grid, f, terrain, objs, _rng(seed, area.name, "cars"))
    return objs, canopies


def _inside(grid: RasterGrid, c: tuple[float, float]) -> bool:
    """Whether a point lies in the world square the (centred, square) raster covers."""
    half = grid.nx * grid.resolution_m / 2
    return -half <= c[0] < half and -half <= c[1] < half


def _n_disc(grid: RasterGrid, r: float) -> int:
    """Cells a disc of radius r covers away from the border (so clipped objects are refused)."""
    return max(1, int(math.floor(math.pi * (r / grid.resolution_m) ** 2 * 0.6)))


def _place_trees(
    grid: RasterGrid, f: _Features, nodes: list[_Node], terrain: np.ndarray, objs: _Objects, rng: np.random.Generator
) -> list[_Canopy]:
    """Stand the trees of the OSM tree nodes and tree rows (every :data:`TREE_ROW_SPACING_M`).

    Returns:
        The canopy of every placed tree.
    """
    canopies: list[_Canopy] = []
    tree_pts = [n.xy for n in nodes if n.tags.get("natural") == "tree"]
    for w in f.tree_rows:
        pts, _, _ = _resample(w.xy, TREE_ROW_SPACING_M)
        tree_pts.extend((float(x), float(y)) for x, y in _quantise_mm(pts))
    for c in tree_pts:
        r_can = rng.uniform(*TREE_CANOPY_RADIUS_M)
        lo = rng.uniform(*TREE_CANOPY_LO_M)
        hi = rng.uniform(*TREE_CANOPY_HI_M)
        if not _inside(grid, c):
            continue
        trunk = _disc(grid, c, TREE_TRUNK_RADIUS_M)
        n_min = _n_disc(grid, TREE_TRUNK_RADIUS_M)
        if _try_place(objs, terrain, _FREE_GROUND, trunk, Terrain.TREE, c, lo + 0.25, (92, 70, 50), n_min):
            cy, cx = _disc(grid, c, r_can)
            canopies.append((cy, cx, lo, hi))
    return canopies


def _place_poles(grid: RasterGrid, f: _Features, nodes: list[_Node], terrain: np.ndarray, objs: _Objects) -> None:
    """Stand street lamps, bollard nodes and bollard rows (every :data:`BOLLARD_ROW_SPACING_M`)."""
    poles = [(n.xy, LAMP_HEIGHT_M) for n in nodes if n.tags.get("highway") == "street_lamp"]
    poles += [(n.xy, BOLLARD_HEIGHT_M) for n in nodes if n.tags.get("barrier") == "bollard"]
    for w in f.bollard_rows:
        pts, _, _ = _resample(w.xy, BOLLARD_ROW_SPACING_M)
        poles.extend(((float(x), float(y)), BOLLARD_HEIGHT_M) for x, y in _quantise_mm(pts))
    for c, h in poles:
        if _inside(grid, c):
            col = (70, 74, 78) if h > 2 else (52, 52, 56)
            _try_place(objs, terrain, _FREE_GROUND, _disc(grid, c, POLE_RADIUS_M), Terrain.POLE, c, h, col, 1)


def _place_benches(
    grid: RasterGrid,
    nodes: list[_Node],
    terrain: np.ndarray,
    walk_lines: list[np.ndarray],
    objs: _Objects,
    rng: np.random.Generator,
) -> None:
    """Stand the OSM benches, their long side along the nearest walkable way within 6 m (else a seeded heading)."""
    res = grid.resolution_m
    samples, tangents = [], []
    for line in walk_lines:
        pts, tan, _ = _resample(line, 0.5)
        samples.append(pts)
        tangents.append(tan)
    walk_tree = cKDTree(np.concatenate(samples)) if samples and sum(len(s) for s in samples) else None
    all_tan = np.concatenate(tangents) if tangents else np.zeros((0, 2))
    bl, bw, bh = BENCH_SIZE_M
    for n in nodes:
        if n.tags.get("amenity") != "bench":
            continue
        a = rng.uniform(0.0, 2.0 * math.pi)
        u = np.array([math.cos(a), math.sin(a)])
        if walk_tree is not None:
            dist, j = walk_tree.query(np.asarray(n.xy))
            if dist < 6.0:
                u = all_tan[j]
        if _inside(grid, n.xy):
            cells = _box(grid, n.xy, u, bl, bw)
            n_min = max(1, int(bl * bw / res**2 * 0.6))
            _try_place(objs, terrain, _FREE_GROUND, cells, Terrain.BENCH, n.xy, bh, (118, 84, 56), n_min)


# --------------------------------------------------------------------------------------------
# Parked cars
# --------------------------------------------------------------------------------------------


_CAR_COLOURS = [
    (235, 235, 232),
    (30, 30, 34),
    (160, 164, 168),
    (96, 98, 104),
    (28, 46, 92),
    (150, 28, 30),
    (40, 78, 60),
    (190, 160, 110),
]


_PARKING_BANNED = frozenset({"no", "no_stopping", "no_parking", "no_standing", "fire_lane", "separate"})
_PARKING_MARKED = frozenset(
    {"parallel", "diagonal", "perpendicular", "lane", "street_side", "on_kerb", "half_on_kerb", "yes"}
)


def _parking_sides(tags: Mapping[str, str]) -> dict[int, float]:
    """Probability that each side (+1 left, −1 right of the way) is a parking side.

    0 where the OSM parking tags forbid parking, 1 where they map a parking lane, 0.5 otherwise.
    """
    p = {1: 0.5, -1: 0.5}
    for prefix in ("parking:lane:", "parking:"):
        for key, sides in (("both", (1, -1)), ("left", (1,)), ("right", (-1,))):
            v = tags.get(prefix + key)
            for side in sides:
                if v in _PARKING_BANNED:
                    p[side] = 0.0
                elif v in _PARKING_MARKED and p[side] > 0.0:
                    p[side] = 1.0
    return p


def _junction_nodes(roads: list[_Road]) -> set[int]:
    """Nodes where streets meet (not the split points between consecutive ways of one street)."""
    ends: dict[int, int] = {}
    interior: dict[int, int] = {}
    for rd in roads:
        ids = rd.way.node_ids.tolist()
        for k, nid in enumerate(ids):
            d = ends if k in (0, len(ids) - 1) else interior
            d[nid] = d.get(nid, 0) + 1
    out = {n for n, c in ends.items() if c + interior.get(n, 0) >= 3 or (interior.get(n, 0) and c)}
    out |= {n for n, c in interior.items() if c >= 2}
    return out


def _park_cars(grid: RasterGrid, f: _Features, terrain: np.ndarray, objs: _Objects, rng: np.random.Generator) -> None:
    """Seed parked cars along the kerb side of parking roads, clear of crosswalks, ramps and junctions."""
    res = grid.resolution_m
    cl, cw, ch = CAR_SIZE_M
    keep_out = ((terrain == Terrain.CROSSWALK) | (terrain == Terrain.RAMP)).astype(np.uint8)
    r = max(1, int(round(1.5 / res)))
    keep_out = cv2.dilate(keep_out, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))) > 0
    allowed = np.zeros(256, bool)
    allowed[Terrain.ROAD] = True
    junctions = _junction_nodes(f.roads)
    half = grid.nx * res / 2
    for rd in f.roads:
        if rd.kind not in PARKING_ROAD_TYPES or (rd.kind == "service" and not rd.driveway):
            continue
        side_draw = rng.random(2)
        if rd.width_m < (4.0 if rd.kind == "service" else 5.0):
            continue
        p_side = _parking_sides(rd.way.tags)
        sides = [sd for sd, u in zip((1, -1), side_draw.tolist()) if u < p_side[sd]]
        if rd.kind == "service" or rd.width_m < 6.0:
            sides = sides[:1]  # a narrow street keeps one lane free
        xy = rd.way.xy
        cum = np.concatenate([[0.0], np.cumsum(_seg_lengths(xy))])
        junction_s = [float(cum[k]) for k, nid in enumerate(rd.way.node_ids.tolist()) if nid in junctions]
        pts, tan, s = _resample(xy, 0.25)
        if len(pts) < 2:
            continue
        total = float(s[-1])
        off = rd.width_m / 2 - cw / 2 - 0.2
        for side in sides:
            pos = float(rng.uniform(0.3, 2.5))
            while pos + cl < total - 0.3:
                fill_u, gap = float(rng.random()), float(rng.uniform(0.8, 2.5))
                mid = pos + cl / 2
                if fill_u < CAR_FILL_PROB and all(abs(mid - js) > 8.0 for js in junction_s):
                    j = int(round(mid / total * (len(s) - 1)))
                    u = tan[j]
                    c_arr = _quantise_mm(pts[j] + side * off * np.array([-u[1], u[0]]))
                    c = (float(c_arr[0]), float(c_arr[1]))
                    if -half <= c[0] < half and -half <= c[1] < half:
                        cells = _box(grid, c, u, cl, cw)
                        if len(cells[0]) and not keep_out[cells].any():
                            col = _CAR_COLOURS[int(rng.integers(len(_CAR_COLOURS)))]
                            _try_place(
                                objs,
                                terrain,
                                allowed,
                                cells,
                                Terrain.PARKED_CAR,
                                c,
                                ch,
                                col,
                                int(cl * cw / res**2 * 0.8),
                            )
                pos += cl + gap
