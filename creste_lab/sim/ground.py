"""Paint the ground of one area and raise its curbs and ramps (steps 3–4 of :func:`~creste_lab.sim.world.build_world`).

:func:`_paint_ground` rasterises the classified features (:mod:`creste_lab.sim.osm_features`) with ``cv2``
(sub-pixel ``shift``, thickness in cells) by priority: noise-mixed grass/dirt open land < grass and park polygons <
unpaved ways < footways and sidewalks (OSM ones, plus generated bands along residential+ roads where OSM maps none,
except in dual-carriageway medians) < roads (driveways lose to footways: a sidewalk runs on across a driveway) <
crosswalks (OSM crossing ways, and crossing nodes drawn across their road) < buildings. Each layer is one helper,
in the order :func:`_paint_ground` calls them; :func:`_apply_priorities` merges them.

:func:`_curbs_and_ramps` raises sidewalks and footways by :data:`CURB_HEIGHT_M`, marks the raised cells that touch
the road as :attr:`~creste_lab.sim.scene.Terrain.CURB`, except where a crossing or a driveway meets the sidewalk:
those become :attr:`~creste_lab.sim.scene.Terrain.RAMP`, sloping linearly down to the road over
:data:`RAMP_LENGTH_M`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import cv2
import numpy as np
from scipy.spatial import cKDTree

from creste_lab.geometry import RasterGrid
from creste_lab.sim.areas import AreaSpec
from creste_lab.sim.osm_features import (
    _SURF_TILES,
    SIDEWALK_WIDTH_M,
    _Area,
    _Features,
    _Node,
    _parse_float,
    _quantise_mm,
    _Road,
)
from creste_lab.sim.raster import _distance_to, _extend, _Painter, _resample, _rng, _runs, _value_noise
from creste_lab.sim.scene import Terrain

__all__ = [
    "SIDEWALK_ROAD_TYPES",
    "CROSSING_WIDTH_M",
    "CROSSING_EXTEND_M",
    "RAMP_SIDE_MARGIN_M",
    "CURB_HEIGHT_M",
    "DRIVEWAY_MAX_CROSSING_M",
    "RAMP_LENGTH_M",
    "GROUND_HEIGHT_M",
]

# --------------------------------------------------------------------------------------------
# Geometry constants (metres)
# --------------------------------------------------------------------------------------------

SIDEWALK_ROAD_TYPES = frozenset(
    {"motorway", "trunk", "primary", "secondary", "tertiary", "residential", "unclassified",
     "trunk_link", "primary_link", "secondary_link", "tertiary_link"}
)  # fmt: skip
"""Roads that get generated sidewalk bands where OSM maps none ("residential and up")."""

CROSSING_WIDTH_M = 3.0
"""Width of a crosswalk."""

CROSSING_EXTEND_M = 2.0
"""OSM crossing ways are lengthened by this at both ends so they always reach the sidewalk."""

RAMP_SIDE_MARGIN_M = 0.5
"""A curb ramp is this much wider than its crosswalk on each side."""

CURB_HEIGHT_M = 0.15
"""Height of sidewalks and footways above the road (the curb step)."""

DRIVEWAY_MAX_CROSSING_M = 8.0
"""A service road that runs under pedestrian paving for at most this long is a driveway crossing
(ramps at both edges); longer overlaps are a road alongside a footway (curbs)."""

RAMP_LENGTH_M = 1.2
"""A curb ramp falls linearly from :data:`CURB_HEIGHT_M` to 0 over this distance to the road."""

GROUND_HEIGHT_M: Mapping[Terrain, float] = MappingProxyType(
    {
        Terrain.UNKNOWN: 0.0, Terrain.ROAD: 0.0, Terrain.CROSSWALK: 0.0, Terrain.SIDEWALK: CURB_HEIGHT_M,
        Terrain.FOOTWAY: CURB_HEIGHT_M, Terrain.CURB: CURB_HEIGHT_M, Terrain.GRASS: 0.05, Terrain.DIRT: 0.05,
        Terrain.BUILDING: CURB_HEIGHT_M,
    }
)  # fmt: skip
"""Ground height of each surface class (ramps slope; objects stand on the ground beneath them)."""


# --------------------------------------------------------------------------------------------
# 3. Ground painting
# --------------------------------------------------------------------------------------------


@dataclass
class _Ground:
    terrain: np.ndarray
    surface: np.ndarray
    """(ny, nx) uint8 texture code of paved pedestrian cells."""
    driveway: np.ndarray
    """(ny, nx) bool where footways and sidewalks cross a driveway (their edges become ramps)."""
    corridor: np.ndarray
    """(ny, nx) bool crossing corridors widened by the ramp margin."""
    xing_seg: np.ndarray
    """(ny, nx) int32 1-based crossing segment id (0 = none)."""
    xing_segments: list[tuple[np.ndarray, np.ndarray, float]]
    """Crossing segments (start, end, width) in world metres."""
    lane_marks: np.ndarray
    """(ny, nx) bool lane-marking cells."""
    building_index: np.ndarray
    """(ny, nx) int32 1-based index into the kept building list (0 = none)."""
    buildings: list[_Area]
    generated_sidewalks: list[np.ndarray]
    synth_crossings: list[np.ndarray]
    stats: dict[str, int]


def _sidewalk_sides(tags: Mapping[str, str]) -> list[int]:
    """Sides (+1 left, −1 right of the way direction) that may get a generated sidewalk."""
    v = tags.get("sidewalk", "both")
    sides = {"left": {1}, "right": {-1}, "no": set(), "none": set(), "separate": set()}.get(v, {1, -1})
    for key, side in (("sidewalk:left", {1}), ("sidewalk:right", {-1}), ("sidewalk:both", {1, -1})):
        val = tags.get(key)
        if val in ("no", "separate", "none"):
            sides -= side
        elif val == "yes":
            sides |= side
    return sorted(sides)


class _MedianTest:
    """Finds where a generated sidewalk would lie in the median of a dual carriageway.

    A point beside road A is in a median when another road, parallel to A, runs on that side of A
    within the sidewalk offset plus that road's half-width, a sidewalk and 8 m.
    """

    def __init__(self, roads: list[_Road]) -> None:
        pts, tans, ids, half = [], [], [], []
        for r in roads:
            p_, t_, _ = _resample(r.way.xy, 1.0)
            pts.append(p_)
            tans.append(t_)
            ids.append(np.full(len(p_), r.way.id, np.int64))
            half.append(np.full(len(p_), r.width_m / 2))
        self.tree = cKDTree(np.concatenate(pts)) if pts and sum(len(x) for x in pts) else None
        if self.tree is not None:
            self.tan = np.concatenate(tans + [np.zeros((1, 2))])  # padded: index n means "no neighbour"
            self.ids = np.concatenate(ids + [np.array([-1], np.int64)])
            self.half = np.concatenate(half + [np.zeros(1)])
            self.pts = np.concatenate(pts + [np.zeros((1, 2))])

    def in_median(self, way_id: int, centre: np.ndarray, tan: np.ndarray, out: np.ndarray, off_m: float) -> np.ndarray:
        """(M,) bool for centre-line samples (M, 2) with tangents and outward normals (M, 2)."""
        if self.tree is None:
            return np.zeros(len(centre), bool)
        reach = off_m + 20.0
        _, j = self.tree.query(centre, k=24, distance_upper_bound=reach)
        d = self.pts[j] - centre[:, None, :]
        lateral = d[..., 0] * out[:, None, 0] + d[..., 1] * out[:, None, 1]
        along = d[..., 0] * tan[:, None, 0] + d[..., 1] * tan[:, None, 1]
        par = np.abs(self.tan[j, 0] * tan[:, None, 0] + self.tan[j, 1] * tan[:, None, 1]) > 0.85
        other = (self.ids[j] != way_id) & (self.ids[j] >= 0)
        hit = (
            other
            & par
            & (lateral > 1.0)
            & (lateral < off_m + self.half[j] + SIDEWALK_WIDTH_M + 8.0)
            & (np.abs(along) < 10.0)
        )
        return hit.any(axis=1)


def _paint_ground(p: _Painter, f: _Features, nodes: list[_Node], area: AreaSpec, seed: int) -> _Ground:
    """Rasterise the features into the terrain classes and the layers the later steps need (module docstring)."""
    terrain = _open_land(p.grid, area, seed)
    grass, dirt, water, ped_area, surface = _paint_areas(p, f)
    fw, sw, cover_pts = _paint_walkways(p, f, dirt, surface)
    fw |= ped_area
    r_main, r_serv = _paint_roads(p, f)
    generated = _generate_sidewalks(p, f, cover_pts, ped_area, sw, surface)
    segs, synth = _crossing_segments(f, nodes)
    xing, corridor, xing_seg = _paint_crossings(p, segs)
    driveway = _paint_driveways(p, f, (fw > 0) | (sw > 0) | (xing > 0))
    building_index = np.zeros(p.grid.shape, np.int32)
    for i, a in enumerate(f.buildings, start=1):
        p.area(building_index, a, i)
    lane = _paint_lane_marks(p, f)
    _apply_priorities(terrain, surface, grass, dirt, water, fw, sw, xing, r_main, r_serv, building_index)
    stats = {"generated_sidewalks": len(generated), "synth_crossings": len(synth), "crossing_segments": len(segs)}
    return _Ground(
        terrain,
        surface,
        driveway > 0,
        corridor > 0,
        xing_seg,
        segs,
        lane > 0,
        building_index,
        f.buildings,
        generated,
        synth,
        stats,
    )


def _mask(grid: RasterGrid) -> np.ndarray:
    """An empty (ny, nx) uint8 layer."""
    return np.zeros(grid.shape, np.uint8)


def _open_land(grid: RasterGrid, area: AreaSpec, seed: int) -> np.ndarray:
    """(ny, nx) uint8 terrain of the open land: a noise-driven, deterministic mix of grass and dirt."""
    fill = _value_noise(_rng(seed, area.name, "fill"), grid, 9.0, 3)
    return np.where(fill > np.float32(0.6), np.uint8(Terrain.DIRT), np.uint8(Terrain.GRASS)).astype(np.uint8)


def _paint_areas(p: _Painter, f: _Features) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Grass, dirt, water and pedestrian-area layers, and the surface codes of the pedestrian areas."""
    grass, dirt, water, ped_area, surface = (_mask(p.grid) for _ in range(5))
    for a in f.grass_areas:
        p.area(grass, a, 1)
    for a in f.dirt_areas:
        p.area(dirt, a, 1)
    for a in f.water_areas:
        p.area(water, a, 1)
    for a, code in f.ped_areas:
        p.area(ped_area, a, 1)
        p.area(surface, a, code)
    return grass, dirt, water, ped_area, surface


def _paint_walkways(
    p: _Painter, f: _Features, dirt: np.ndarray, surface: np.ndarray
) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Draw the OSM walkable ways: unpaved ones onto ``dirt``, paved ones onto new footway and sidewalk layers
    (and their codes onto ``surface``).

    Returns:
        ``(footway layer, sidewalk layer, points every 0.5 m along every way)``.
    """
    fw, sw = _mask(p.grid), _mask(p.grid)
    cover_pts: list[np.ndarray] = []
    for ft in f.foot:
        if ft.terrain == Terrain.DIRT:
            p.line(dirt, ft.way.xy, ft.width_m, 1)
        else:
            p.line(sw if ft.terrain == Terrain.SIDEWALK else fw, ft.way.xy, ft.width_m, 1)
            p.line(surface, ft.way.xy, ft.width_m, ft.surface)
        pts, _, _ = _resample(ft.way.xy, 0.5)
        if len(pts):
            cover_pts.append(pts)
    return fw, sw, cover_pts


def _paint_roads(p: _Painter, f: _Features) -> tuple[np.ndarray, np.ndarray]:
    """Main-road and driveway/parking layers; hairline gaps where main road ways of different widths meet are
    closed."""
    r_main, r_serv = _mask(p.grid), _mask(p.grid)
    for r in f.roads:
        p.line(r_serv if r.driveway else r_main, r.way.xy, r.width_m, 1)
    for a in f.parking_areas:
        p.area(r_serv, a, 1)
    k = 2 * max(1, int(round(0.3 / p.res))) + 1
    r_main = cv2.morphologyEx(r_main, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    return r_main, r_serv


def _generate_sidewalks(
    p: _Painter,
    f: _Features,
    cover_pts: list[np.ndarray],
    ped_area: np.ndarray,
    sw: np.ndarray,
    surface: np.ndarray,
) -> list[np.ndarray]:
    """Draw sidewalk bands along residential+ roads where OSM maps none onto ``sw`` and ``surface``.

    A band is left out within 4 m of an OSM walkable way, on a pedestrian area and in the median of a dual
    carriageway (:class:`_MedianTest`).

    Returns:
        The generated band pieces, (K, 2) world-frame polylines.
    """
    g = p.grid
    cover_tree = cKDTree(np.concatenate(cover_pts)) if cover_pts else None
    medians = _MedianTest([r for r in f.roads if not r.driveway])
    generated: list[np.ndarray] = []
    cover_m = 4.0
    for r in f.roads:
        if r.kind not in SIDEWALK_ROAD_TYPES:
            continue
        pts, tan, _ = _resample(r.way.xy, 1.0)
        if len(pts) < 2:
            continue
        left = np.stack([-tan[:, 1], tan[:, 0]], -1)
        off = r.width_m / 2 + SIDEWALK_WIDTH_M / 2 - 0.15  # overlap the road a little: no gap before the curb
        for side in _sidewalk_sides(r.way.tags):
            q = _quantise_mm(pts + (side * off) * left)
            covered = medians.in_median(r.way.id, pts, tan, side * left, off)
            if cover_tree is not None:
                covered |= np.isfinite(cover_tree.query(q, distance_upper_bound=cover_m)[0])
            ij, inside = g.world_to_index(q)
            covered[inside] |= ped_area[ij[inside, 0], ij[inside, 1]] > 0
            for a, b in _runs(~covered, 3):
                piece = q[a:b]
                p.line(sw, piece, SIDEWALK_WIDTH_M, 1)
                p.line(surface, piece, SIDEWALK_WIDTH_M, _SURF_TILES)
                generated.append(piece)
    return generated


def _crossing_segments(
    f: _Features, nodes: list[_Node]
) -> tuple[list[tuple[np.ndarray, np.ndarray, float]], list[np.ndarray]]:
    """Crosswalk segments: the OSM crossing ways, then crossing nodes on roads that no crossing way covers.

    Returns:
        ``(segments (start, end, width) in world metres, the node crossings as (2, 2) polylines)``.
    """
    segs, xing_nodes, xing_tree = _way_crossings(f)
    synth = _node_crossings(f, nodes, xing_nodes, xing_tree)
    segs += [(ab[0], ab[1], CROSSING_WIDTH_M) for ab in synth]
    return segs, synth


def _way_crossings(f: _Features) -> tuple[list[tuple[np.ndarray, np.ndarray, float]], set[int], cKDTree | None]:
    """Segments of the OSM crossing ways (lengthened by :data:`CROSSING_EXTEND_M`), their node ids and a tree of
    points every 0.5 m along them (None if there are none)."""
    segs: list[tuple[np.ndarray, np.ndarray, float]] = []
    xing_nodes: set[int] = set()
    xing_pts: list[np.ndarray] = []
    for w in f.crossings:
        xy = _extend(w.xy, CROSSING_EXTEND_M)
        width = _parse_float(w.tags.get("width"))
        width = width if width is not None and 1.5 <= width <= 8.0 else CROSSING_WIDTH_M
        for a, b in zip(xy[:-1], xy[1:]):
            segs.append((a, b, width))
        xing_nodes.update(int(i) for i in w.node_ids)
        pts, _, _ = _resample(w.xy, 0.5)
        if len(pts):
            xing_pts.append(pts)
    xing_tree = cKDTree(np.concatenate(xing_pts)) if xing_pts else None
    return segs, xing_nodes, xing_tree


def _node_crossings(
    f: _Features, nodes: list[_Node], xing_nodes: set[int], xing_tree: cKDTree | None
) -> list[np.ndarray]:
    """Crossings drawn across their road for the ``highway=crossing`` nodes on a road that are not part of, nor
    within 3 m of, an OSM crossing way; each a (2, 2) polyline from sidewalk to sidewalk."""
    node_on_road: dict[int, tuple[int, int]] = {}
    for ri, r in enumerate(f.roads):
        for k, nid in enumerate(r.way.node_ids.tolist()):
            node_on_road.setdefault(nid, (ri, k))
    synth: list[np.ndarray] = []
    for n in nodes:
        if n.tags.get("highway") != "crossing" or n.id in xing_nodes or n.id not in node_on_road:
            continue
        if xing_tree is not None and np.isfinite(xing_tree.query(np.asarray(n.xy), distance_upper_bound=3.0)[0]):
            continue
        ri, k = node_on_road[n.id]
        road = f.roads[ri]
        xy = road.way.xy
        d = xy[min(k + 1, len(xy) - 1)] - xy[max(k - 1, 0)]
        dn = math.sqrt(float(d[0] * d[0] + d[1] * d[1]))
        if dn < 1e-6:
            continue
        nrm = np.array([-d[1] / dn, d[0] / dn])
        half = road.width_m / 2 + SIDEWALK_WIDTH_M
        c = np.asarray(n.xy)
        a, b = _quantise_mm(c - half * nrm), _quantise_mm(c + half * nrm)
        synth.append(np.stack([a, b]))
    return synth


def _paint_crossings(
    p: _Painter, segs: list[tuple[np.ndarray, np.ndarray, float]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crosswalk layer, ramp corridors (widened by :data:`RAMP_SIDE_MARGIN_M`) and 1-based segment ids."""
    xing, corridor = _mask(p.grid), _mask(p.grid)
    xing_seg = np.zeros(p.grid.shape, np.int32)
    for k, (a, b, width) in enumerate(segs, start=1):
        ab = np.stack([a, b])
        p.line(xing, ab, width, 1)
        p.line(xing_seg, ab, width, k)
        p.line(corridor, ab, width + 2 * RAMP_SIDE_MARGIN_M, 1)
    return xing, corridor, xing_seg


def _paint_driveways(p: _Painter, f: _Features, ped_now: np.ndarray) -> np.ndarray:
    """Layer of where a short stretch (at most :data:`DRIVEWAY_MAX_CROSSING_M`) of a service road passes under
    the pedestrian cells ``ped_now``."""
    driveway = _mask(p.grid)
    for r in f.roads:
        if not r.driveway:
            continue
        pts, _, _ = _resample(r.way.xy, 0.25)
        if len(pts) < 2:
            continue
        ij, inside = p.grid.world_to_index(pts)
        on_ped = np.zeros(len(pts), bool)
        on_ped[inside] = ped_now[ij[inside, 0], ij[inside, 1]]
        for a, b in _runs(on_ped, 1):
            if (b - a) * 0.25 <= DRIVEWAY_MAX_CROSSING_M:
                piece = pts[max(a - 2, 0) : min(b + 2, len(pts))]
                p.line(driveway, piece if len(piece) >= 2 else pts[:2], r.width_m, 1)
    return driveway


def _paint_lane_marks(p: _Painter, f: _Features) -> np.ndarray:
    """Lane-marking layer: dashed centre lines (3 m line, 6 m gap) on two-way streets."""
    lane = _mask(p.grid)
    for r in f.roads:
        if r.kind == "service" or r.way.tags.get("oneway") == "yes" or r.width_m < 5.5:
            continue
        pts, _, s = _resample(r.way.xy, 0.5)
        if len(pts) < 2:
            continue
        on = (np.floor(s / 9.0) * 9.0 + 3.0) > s
        for a, b in _runs(on, 2):
            p.line(lane, pts[a:b], 0.12, 1)
    return lane


def _apply_priorities(
    terrain: np.ndarray,
    surface: np.ndarray,
    grass: np.ndarray,
    dirt: np.ndarray,
    water: np.ndarray,
    fw: np.ndarray,
    sw: np.ndarray,
    xing: np.ndarray,
    r_main: np.ndarray,
    r_serv: np.ndarray,
    building_index: np.ndarray,
) -> None:
    """Merge the layers into ``terrain`` (in place) by priority; crosswalk cells off the paving get tile codes."""
    ped = (fw > 0) | (sw > 0)
    xg = xing > 0
    terrain[grass > 0] = Terrain.GRASS
    terrain[dirt > 0] = Terrain.DIRT
    terrain[water > 0] = Terrain.UNKNOWN
    terrain[fw > 0] = Terrain.FOOTWAY
    terrain[(sw > 0) | xg] = Terrain.SIDEWALK
    surface[xg & ~ped] = _SURF_TILES
    rs = r_serv > 0
    rm = r_main > 0
    terrain[rs & ~ped] = Terrain.ROAD  # footways and sidewalks run on across driveways and yards
    terrain[rm] = Terrain.ROAD
    terrain[xg & (rm | (rs & ~ped))] = Terrain.CROSSWALK
    terrain[building_index > 0] = Terrain.BUILDING


# --------------------------------------------------------------------------------------------
# 4. Curbs and ramps
# --------------------------------------------------------------------------------------------


def _curbs_and_ramps(gr: _Ground, resolution_m: float) -> np.ndarray:
    """Mark curbs and ramps in ``gr.terrain`` (in place); return the (ny, nx) float32 ground height."""
    t = gr.terrain
    lowered = (t == Terrain.ROAD) | (t == Terrain.CROSSWALK)
    raised = (t == Terrain.SIDEWALK) | (t == Terrain.FOOTWAY)
    d_m = _distance_to(lowered, resolution_m)
    tol = 1e-6 * resolution_m
    near = raised & (d_m <= RAMP_LENGTH_M + tol)
    # Ramps where a crossing meets the sidewalk, and where a sidewalk crosses a driveway / yard entrance.
    ramp = near & (gr.corridor | gr.driveway)
    touching = raised & (d_m <= math.sqrt(2.0) * resolution_m + tol)  # 8-neighbour of a road cell
    curb = touching & ~ramp
    t[ramp] = Terrain.RAMP
    t[curb] = Terrain.CURB
    lut = np.zeros(256, np.float32)
    for cls, h in GROUND_HEIGHT_M.items():
        lut[int(cls)] = h
    ground = lut[t]
    ground[ramp] = (CURB_HEIGHT_M * np.minimum(d_m[ramp] / RAMP_LENGTH_M, 1.0)).astype(np.float32)
    return ground
