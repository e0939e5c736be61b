"""Build the static embedded world of one area from the real OSM extract.

:func:`build_world` turns an :class:`~creste_lab.sim.areas.AreaSpec` into a
:class:`~creste_lab.sim.scene.World`: north-up rasters (row 0 = south, see
:class:`~creste_lab.geometry.RasterGrid`) of terrain class, instance id, ground and column heights,
tree canopies, colours and the hidden operator cost. The steps, in order, each in its own module:

1. :func:`~creste_lab.sim.osm_features._collect` projects the OSM ways, multipolygon relations (building blocks
   with courtyards, squares) and tagged nodes near the area into the world frame
   (``GeoFrame.around(area centre)``), rounded to the millimetre.
2. :func:`~creste_lab.sim.osm_features._classify` sorts them into roads, footways, crossings, areas and buildings.
3. :func:`~creste_lab.sim.ground._paint_ground` rasterises them with ``cv2`` (sub-pixel ``shift``, thickness in
   cells; :class:`~creste_lab.sim.raster._Painter`) by priority: noise-mixed grass/dirt open land < grass and park
   polygons < unpaved ways < footways and sidewalks (OSM ones, plus generated bands along residential+ roads where
   OSM maps none, except in dual-carriageway medians) < roads (driveways lose to footways: a sidewalk runs on
   across a driveway) < crosswalks (OSM crossing ways, and crossing nodes drawn across their road) < buildings.
4. :func:`~creste_lab.sim.ground._curbs_and_ramps` raises sidewalks and footways by :data:`CURB_HEIGHT_M`, marks
   the raised cells that touch the road as :attr:`Terrain.CURB`, except where a crossing or a driveway meets
   the sidewalk: those become :attr:`Terrain.RAMP`, sloping linearly down to the road over
   :data:`RAMP_LENGTH_M`.
5. :func:`~creste_lab.sim.objects._place_objects` stands trees (trunk + canopy slab), lamp posts, bollards,
   benches and seeded parked cars on the ground.
6. Instances (one per building, object and connected ground patch; :func:`_label_instances`), colours
   (:func:`~creste_lab.sim.appearance._paint_albedo`) and the operator cost
   (:func:`~creste_lab.sim.cost.operator_cost`).

This module keeps the entry point and assembles the :class:`~creste_lab.sim.scene.World`; the constants in
``__all__`` are re-exported from the step modules that use them (:mod:`~creste_lab.sim.osm_features`,
:mod:`~creste_lab.sim.ground`; the object sizes are in :mod:`~creste_lab.sim.objects` and the building heights in
:mod:`~creste_lab.sim.appearance`).

Determinism: the same (area, resolution, seed) gives byte-identical arrays on any machine. Random
numbers come only from ``np.random.Generator(PCG64)`` streams; array maths uses + − × ÷, ``sqrt``,
``floor`` and integer ops (transcendental functions only on Python scalars); rasterisation is
``cv2``'s integer fixed-point drawing; distances come from integer feature transforms.

Example:
    >>> from creste_lab.sim.areas import get_area
    >>> w = build_world(get_area("kamppi"), resolution_m=0.2)  # doctest: +SKIP
    >>> w.terrain.shape  # doctest: +SKIP
    (1000, 1000)
"""

from __future__ import annotations

import logging
import time

import numpy as np
from scipy import ndimage

from creste_lab.geo import GeoFrame
from creste_lab.geometry import RasterGrid
from creste_lab.osm import OsmExtract, read_osm
from creste_lab.sim.appearance import _building_looks, _paint_albedo, _palette
from creste_lab.sim.areas import AreaSpec
from creste_lab.sim.cost import operator_cost
from creste_lab.sim.ground import (
    CROSSING_WIDTH_M,
    CURB_HEIGHT_M,
    GROUND_HEIGHT_M,
    RAMP_LENGTH_M,
    _curbs_and_ramps,
    _Ground,
    _paint_ground,
)
from creste_lab.sim.objects import _Canopy, _Objects, _place_objects
from creste_lab.sim.osm_features import FOOT_WIDTH_M, ROAD_WIDTH_M, SIDEWALK_WIDTH_M, _classify, _collect, _Features
from creste_lab.sim.raster import _clip_polyline, _Painter, _rng
from creste_lab.sim.scene import StaticObject, Terrain, World

__all__ = [
    "build_world",
    "ROAD_WIDTH_M",
    "FOOT_WIDTH_M",
    "SIDEWALK_WIDTH_M",
    "CROSSING_WIDTH_M",
    "CURB_HEIGHT_M",
    "RAMP_LENGTH_M",
    "GROUND_HEIGHT_M",
]

log = logging.getLogger(__name__)

_COLLECT_MARGIN_M = 30.0  # ways this far outside the square still paint into it


def build_world(area: AreaSpec, *, resolution_m: float = 0.1, seed: int = 0, osm: OsmExtract | None = None) -> World:
    """Build the static world of one area from the OSM extract.

    Args:
        area: which square of the map, its split and its style.
        resolution_m: raster cell edge, metres (0.1 m for data generation; coarser is faster).
        seed: seed of everything random (open-land mix, untagged building heights, tree sizes,
            parked cars, textures). The same (area, resolution, seed) gives byte-identical arrays.
        osm: the extract to read (default: the bundled Helsinki extract via
            :func:`~creste_lab.osm.read_osm`).

    Returns:
        A :class:`~creste_lab.sim.scene.World` in ``GeoFrame.around(area centre)``: x east, y north,
        the raster covering the square ``[-size/2, size/2]²``.

    Raises:
        ValueError: on a bad resolution or seed, or an area outside the extract.
    """
    t_start = time.perf_counter()
    n, osm = _checked_cells(area, resolution_m, seed, osm)
    geo = GeoFrame.around(area.centre_lon_deg, area.centre_lat_deg)
    half = n * resolution_m / 2
    grid = RasterGrid(-half, -half, resolution_m, n, n)

    ways, rel_areas, nodes = _collect(osm, geo, half + _COLLECT_MARGIN_M)
    feats = _classify(ways, rel_areas)
    gr = _paint_ground(_Painter(grid), feats, nodes, area, seed)
    ground = _curbs_and_ramps(gr, resolution_m)
    terrain = gr.terrain
    footways, roads = _map_lines(feats, gr, half)

    heights, roof, facade = _building_looks(
        gr.buildings, _rng(seed, area.name, "heights"), _rng(seed, area.name, "colours"), area.style.palette_seed
    )
    height, bmask, kept_b = _raise_buildings(gr, ground, heights)
    objs, canopies = _place_objects(grid, feats, nodes, terrain, list(footways), area, seed)
    lo, hi = _stand_objects(terrain, height, ground, objs, canopies)
    instance, static = _label_instances(terrain, gr, heights, bmask, kept_b, objs)

    pal = _palette(area.style)
    # Buildings absent from the raster still consumed colours above; fine, the lookup is by index.
    albedo, side_albedo = _paint_albedo(grid, terrain, gr, objs, roof, facade, pal, _rng(seed, area.name, "texture"))
    cost = operator_cost(terrain, height, ground, resolution_m=resolution_m)

    world = World(
        name=area.name,
        split=area.split,
        geo=geo,
        grid=grid,
        terrain=terrain,
        instance=instance,
        ground_m=ground.astype(np.float32),
        height_m=height.astype(np.float32),
        overhang_lo_m=lo,
        overhang_hi_m=hi,
        albedo=albedo,
        side_albedo=side_albedo,
        cost=cost,
        style=area.style,
        objects=tuple(static),
        footways=footways,
        roads=roads,
    )
    _log_built(area, n, resolution_m, len(kept_b), objs, gr, cost, t_start)
    return world


def _checked_cells(area: AreaSpec, resolution_m: float, seed: int, osm: OsmExtract | None) -> tuple[int, OsmExtract]:
    """Check the arguments of :func:`build_world`; return the raster's cells per side and the extract to read.

    Raises:
        ValueError: on a bad resolution or seed, or an area outside the extract.
    """
    if not 0.02 <= resolution_m <= 2.0:
        raise ValueError(f"build_world: resolution_m must be in [0.02, 2.0] m, got {resolution_m}")
    if seed < 0:
        raise ValueError(f"build_world: seed must be >= 0, got {seed}")
    n = int(round(area.size_m / resolution_m))
    if n > 10000:
        raise ValueError(f"build_world: {area.size_m} m at {resolution_m} m is {n}² cells; use a coarser resolution")
    osm = read_osm() if osm is None else osm
    lon0, lat0, lon1, lat1 = osm.bounds_lonlat
    if not (lon0 <= area.centre_lon_deg <= lon1 and lat0 <= area.centre_lat_deg <= lat1):
        raise ValueError(f"build_world: area {area.name} centre lies outside the extract bounds {osm.bounds_lonlat}")
    return n, osm


def _map_lines(feats: _Features, gr: _Ground, half: float) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """Walkable and drivable polylines (world frame, clipped to the square ``[-half, half]²``)."""
    walk_src = (
        [ft.way.xy for ft in feats.foot] + [w.xy for w in feats.crossings] + gr.synth_crossings + gr.generated_sidewalks
    )
    footways = tuple(piece for xy in walk_src for piece in _clip_polyline(xy, -half, half))
    roads = tuple(piece for r in feats.roads for piece in _clip_polyline(r.way.xy, -half, half))
    return footways, roads


def _raise_buildings(
    gr: _Ground, ground: np.ndarray, heights: list[float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column heights: the ground, plus each building's height on its cells.

    Returns:
        ``(height (ny, nx) float32, the building cells, the sorted 1-based indices of the buildings left on the
        raster)``.
    """
    height = ground.copy()
    bmask = gr.terrain == Terrain.BUILDING
    kept_b = np.unique(gr.building_index[bmask])
    bh = np.zeros(len(gr.buildings) + 1, np.float32)
    bh[1:] = heights
    height[bmask] = ground[bmask] + bh[gr.building_index[bmask]]
    return height, bmask, kept_b


def _stand_objects(
    terrain: np.ndarray, height: np.ndarray, ground: np.ndarray, objs: _Objects, canopies: list[_Canopy]
) -> tuple[np.ndarray, np.ndarray]:
    """Write the objects' classes into ``terrain`` and their heights into ``height`` (in place).

    Returns:
        The (ny, nx) float32 bottom and top of the tree canopy slabs (+inf where none); a canopy cell inside a
        building or another solid column gets no slab.
    """
    lo = np.full(terrain.shape, np.inf, np.float32)
    hi = np.full(terrain.shape, np.inf, np.float32)
    omask = objs.index > 0
    if objs.records:
        kind_lut = np.array([int(r[0]) for r in objs.records], np.uint8)
        oh = np.array([r[2] for r in objs.records], np.float32)
        oi = objs.index[omask] - 1
        terrain[omask] = kind_lut[oi]
        height[omask] = ground[omask] + oh[oi]
    for cy, cx, c_lo, c_hi in canopies:
        base = float(np.min(ground[cy, cx])) if len(cy) else 0.0
        z_lo, z_hi = np.float32(base + c_lo), np.float32(base + c_hi)
        free = height[cy, cx] < z_lo  # no slab inside a building or another solid column
        cy, cx = cy[free], cx[free]
        lo[cy, cx] = np.where(np.isfinite(lo[cy, cx]), np.minimum(lo[cy, cx], z_lo), z_lo)
        hi[cy, cx] = np.where(np.isfinite(hi[cy, cx]), np.maximum(hi[cy, cx], z_hi), z_hi)
    return lo, hi


_GROUND_CLASSES = (
    Terrain.ROAD, Terrain.SIDEWALK, Terrain.FOOTWAY, Terrain.CROSSWALK, Terrain.GRASS, Terrain.DIRT,
    Terrain.CURB, Terrain.RAMP, Terrain.UNKNOWN,
)  # fmt: skip


def _label_instances(
    terrain: np.ndarray, gr: _Ground, heights: list[float], bmask: np.ndarray, kept_b: np.ndarray, objs: _Objects
) -> tuple[np.ndarray, list[StaticObject]]:
    """Instance ids: buildings, then objects, then every 8-connected patch of each ground class.

    Returns:
        ``(instance (ny, nx) int32, the buildings and objects as static objects)``.
    """
    instance = np.zeros(terrain.shape, np.int32)
    b_ids = np.zeros(len(gr.buildings) + 1, np.int32)
    static: list[StaticObject] = []
    next_id = 1
    for i in kept_b.tolist():
        w = gr.buildings[i - 1]
        b_ids[i] = next_id
        ring = w.outers[0][:-1]
        static.append(
            StaticObject(
                Terrain.BUILDING, next_id, (float(ring[:, 0].mean()), float(ring[:, 1].mean())), float(heights[i - 1])
            )
        )
        next_id += 1
    instance[bmask] = b_ids[gr.building_index[bmask]]
    omask = objs.index > 0
    if objs.records:
        o_ids = np.arange(next_id, next_id + len(objs.records), dtype=np.int32)
        instance[omask] = o_ids[objs.index[omask] - 1]
        for (kind, c, h, _), oid in zip(objs.records, o_ids.tolist()):
            static.append(StaticObject(kind, oid, c, float(h)))
        next_id += len(objs.records)
    eight = np.ones((3, 3), bool)
    for cls in _GROUND_CLASSES:
        lab, k = ndimage.label(terrain == cls, structure=eight)
        if k:
            m = lab > 0
            instance[m] = lab[m].astype(np.int32) + np.int32(next_id - 1)
            next_id += k
    return instance, static


def _log_built(
    area: AreaSpec,
    n: int,
    resolution_m: float,
    n_buildings: int,
    objs: _Objects,
    gr: _Ground,
    cost: np.ndarray,
    t_start: float,
) -> None:
    """Log a one-line summary of a built world."""
    kinds = [r[0] for r in objs.records]
    log.info(
        "built world %s (%s): %dx%d cells at %.2f m; %d buildings, %d trees, %d poles, %d benches, %d parked cars, "
        "%d crossing segments (%d from nodes), %d generated sidewalk runs, %.1f%% finite cost; %.1f s",
        area.name, area.split, n, n, resolution_m, n_buildings, kinds.count(Terrain.TREE), kinds.count(Terrain.POLE),
        kinds.count(Terrain.BENCH), kinds.count(Terrain.PARKED_CAR), gr.stats["crossing_segments"],
        gr.stats["synth_crossings"], gr.stats["generated_sidewalks"], 100.0 * float(np.isfinite(cost).mean()),
        time.perf_counter() - t_start,
    )  # fmt: skip
