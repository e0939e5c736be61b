"""Collect and classify the OSM features of one area (steps 1–2 of :func:`~creste_lab.sim.world.build_world`).

:func:`_collect` projects the OSM ways, multipolygon relations (building blocks with courtyards, squares) and tagged
nodes near the area into the world frame (``GeoFrame.around(area centre)``), rounded to the millimetre;
:func:`_classify` sorts them into the :class:`_Features` lists the ground painter draws: roads, footways, crossings,
areas (:func:`_add_area`) and buildings. The carriageway and footway widths used for the classification live here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from creste_lab.geo import GeoFrame
from creste_lab.osm import OsmExtract
from creste_lab.sim.scene import Terrain

__all__ = [
    "ROAD_WIDTH_M",
    "LANE_WIDTH_M",
    "FOOT_WIDTH_M",
    "SIDEWALK_WIDTH_M",
    "UNPAVED_SURFACES",
    "GRASS_LANDUSE",
    "GRASS_LEISURE",
    "GRASS_NATURAL",
    "DIRT_NATURAL",
]

# --------------------------------------------------------------------------------------------
# Widths (metres) and tag sets
# --------------------------------------------------------------------------------------------

ROAD_WIDTH_M: Mapping[str, float] = MappingProxyType(
    {
        "motorway": 12.0, "trunk": 11.0, "primary": 10.0, "secondary": 8.0, "tertiary": 7.0,
        "residential": 6.0, "unclassified": 6.0, "living_street": 5.0, "service": 4.0, "busway": 4.0,
        "motorway_link": 6.0, "trunk_link": 6.0, "primary_link": 6.0, "secondary_link": 6.0, "tertiary_link": 6.0,
    }
)  # fmt: skip
"""Carriageway width by ``highway`` type when the way has no ``width`` or ``lanes`` tag."""

LANE_WIDTH_M = 3.25
"""Width of one lane, used when a road carries a ``lanes`` tag."""

FOOT_WIDTH_M: Mapping[str, float] = MappingProxyType(
    {"footway": 2.5, "path": 1.8, "cycleway": 2.5, "pedestrian": 6.0, "trail": 1.5, "bridleway": 2.0, "track": 3.0}
)
"""Width of walkable ways by ``highway`` type (``footway=sidewalk`` ways use :data:`SIDEWALK_WIDTH_M`)."""

SIDEWALK_WIDTH_M = 2.5
"""Width of OSM sidewalks and of the generated sidewalk bands."""

UNPAVED_SURFACES = frozenset(
    {
        "unpaved",
        "gravel",
        "fine_gravel",
        "dirt",
        "ground",
        "compacted",
        "earth",
        "mud",
        "sand",
        "pebblestone",
        "woodchips",
    }
)
GRASS_LANDUSE = frozenset({"grass", "meadow", "village_green", "recreation_ground", "forest", "flowerbed"})
GRASS_LEISURE = frozenset({"park", "garden"})
GRASS_NATURAL = frozenset({"grass", "scrub", "heath", "grassland", "wood"})
DIRT_NATURAL = frozenset({"sand", "bare_rock", "scree", "shingle", "beach"})
_SKIP_BUILDINGS = frozenset({"no", "roof", "atrium", "entrance", "underpass_entrance", "construction", "ship"})

# Surface texture codes of paved pedestrian cells.
_SURF_PLAIN, _SURF_ASPHALT, _SURF_TILES, _SURF_COBBLE = 0, 1, 2, 3
_SURFACE_CODE = {
    "asphalt": _SURF_ASPHALT, "concrete": _SURF_ASPHALT, "paved": _SURF_PLAIN, "paving_stones": _SURF_TILES,
    "cobblestone": _SURF_COBBLE, "sett": _SURF_COBBLE, "unhewn_cobblestone": _SURF_COBBLE, "stone": _SURF_COBBLE,
    "paved;cobblestone": _SURF_COBBLE,
}  # fmt: skip

# --------------------------------------------------------------------------------------------
# Tag parsing
# --------------------------------------------------------------------------------------------


def _parse_float(value: str | None) -> float | None:
    """``"12"``, ``"12.5 m"``, ``"3,5"`` → float; None if missing or unparseable."""
    if not value:
        return None
    try:
        return float(value.split(";")[0].strip().split()[0].replace(",", "."))
    except (ValueError, IndexError):
        return None


def _is_underground(tags: Mapping[str, str]) -> bool:
    """Tunnels, building passages, indoor and below-ground features are not part of the surface."""
    if tags.get("tunnel") in ("yes", "building_passage", "culvert") or tags.get("indoor") == "yes":
        return True
    if tags.get("location") in ("underground", "indoor"):
        return True
    layer = _parse_float(tags.get("layer"))
    if layer is not None and layer < 0:
        return True
    for part in tags.get("level", "").split(";"):
        lv = _parse_float(part)
        if lv is not None and lv < 0:
            return True
    return False


# --------------------------------------------------------------------------------------------
# Collect and classify (steps 1–2)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Way:
    id: int
    xy: np.ndarray
    """(K, 2) world metres."""
    node_ids: np.ndarray
    tags: Mapping[str, str]

    @property
    def closed(self) -> bool:
        return len(self.node_ids) >= 4 and self.node_ids[0] == self.node_ids[-1]


@dataclass(frozen=True)
class _Node:
    id: int
    xy: tuple[float, float]
    tags: Mapping[str, str]


def _quantise_mm(xy: np.ndarray) -> np.ndarray:
    # Projection runs through PROJ's trigonometry; rounding to 1 mm removes any last-bit differences.
    return np.round(xy * 1000.0) / 1000.0


@dataclass(frozen=True)
class _Area:
    """A polygon feature: a closed way, or a multipolygon relation with holes (courtyards)."""

    id: int
    tags: Mapping[str, str]
    outers: list[np.ndarray]
    """Outer rings, each (K, 2) world metres, closed (first point repeated last)."""
    inners: list[np.ndarray] = field(default_factory=list)
    """Holes."""


def _collect(osm: OsmExtract, geo: GeoFrame, lim_m: float) -> tuple[list[_Way], list[_Area], list[_Node]]:
    """Project the extract into the world frame and keep what meets ``[-lim, lim]²``.

    Returns:
        Ways whose bounding box meets the square, multipolygon relations assembled into rings, and
        the tagged nodes inside the square.
    """

    def meets(xy: np.ndarray) -> bool:
        return not (
            xy[:, 0].max() < -lim_m or xy[:, 0].min() > lim_m or xy[:, 1].max() < -lim_m or xy[:, 1].min() > lim_m
        )

    ways = osm.ways
    lens = np.array([len(w.lonlat_deg) for w in ways])
    ll = np.concatenate([w.lonlat_deg for w in ways])
    x, y = geo.to_local(ll[:, 0], ll[:, 1])
    xy_all = _quantise_mm(np.stack([np.asarray(x), np.asarray(y)], -1))
    by_id: dict[int, _Way] = {}
    out_w: list[_Way] = []
    start = 0
    for w, n in zip(ways, lens.tolist()):
        way = _Way(w.id, xy_all[start : start + n], w.node_ids, w.tags)
        start += n
        by_id[w.id] = way
        if meets(way.xy):
            out_w.append(way)
    out_a: list[_Area] = []
    for rel in osm.relations:
        if rel.tags.get("type") != "multipolygon":
            continue
        members = [(by_id.get(ref), role) for kind, ref, role in rel.members if kind == "w"]
        if not any(w is not None and meets(w.xy) for w, _ in members):
            continue
        outers = _assemble_rings([w for w, role in members if w is not None and role != "inner"])
        inners = _assemble_rings([w for w, role in members if w is not None and role == "inner"])
        if outers:
            out_a.append(_Area(rel.id, rel.tags, outers, inners))
    out_n: list[_Node] = []
    if osm.nodes:
        nl = np.array([[n.lon_deg, n.lat_deg] for n in osm.nodes])
        nx_, ny_ = geo.to_local(nl[:, 0], nl[:, 1])
        nxy = _quantise_mm(np.stack([np.asarray(nx_), np.asarray(ny_)], -1))
        inside = (np.abs(nxy[:, 0]) <= lim_m) & (np.abs(nxy[:, 1]) <= lim_m)
        for i in np.flatnonzero(inside).tolist():
            n = osm.nodes[i]
            out_n.append(_Node(n.id, (float(nxy[i, 0]), float(nxy[i, 1])), n.tags))
    return out_w, out_a, out_n


def _assemble_rings(ways: list[_Way]) -> list[np.ndarray]:
    """Join member ways end to end (by shared node ids) into closed rings; open leftovers are dropped."""
    pool = [(w.node_ids.tolist(), w.xy) for w in ways]
    rings: list[np.ndarray] = []
    while pool:
        ids, first = pool.pop(0)
        parts = [first]
        while ids[0] != ids[-1]:
            for k, (ids2, xy2) in enumerate(pool):
                if ids2[0] == ids[-1]:
                    ids, part = ids + ids2[1:], xy2[1:]
                elif ids2[-1] == ids[-1]:
                    ids, part = ids + ids2[::-1][1:], xy2[::-1][1:]
                else:
                    continue
                parts.append(part)
                pool.pop(k)
                break
            else:
                break
        if ids[0] == ids[-1] and len(ids) >= 4:
            rings.append(np.concatenate(parts))
    return rings


@dataclass(frozen=True)
class _Road:
    way: _Way
    kind: str
    width_m: float

    @property
    def driveway(self) -> bool:
        """A service road that footways may cross at sidewalk level (not a bus or tram lane)."""
        t = self.way.tags
        transit = t.get("psv") in ("yes", "designated") or t.get("bus") == "designated" or t.get("service") == "bus"
        return self.kind == "service" and not transit and (_parse_float(t.get("lanes")) or 1) < 2


@dataclass(frozen=True)
class _Foot:
    way: _Way
    terrain: Terrain
    """SIDEWALK, FOOTWAY or DIRT."""
    width_m: float
    surface: int


@dataclass
class _Features:
    roads: list[_Road] = field(default_factory=list)
    foot: list[_Foot] = field(default_factory=list)
    crossings: list[_Way] = field(default_factory=list)
    ped_areas: list[tuple[_Area, int]] = field(default_factory=list)
    grass_areas: list[_Area] = field(default_factory=list)
    dirt_areas: list[_Area] = field(default_factory=list)
    water_areas: list[_Area] = field(default_factory=list)
    parking_areas: list[_Area] = field(default_factory=list)
    buildings: list[_Area] = field(default_factory=list)
    tree_rows: list[_Way] = field(default_factory=list)
    bollard_rows: list[_Way] = field(default_factory=list)


def _road_width(tags: Mapping[str, str], kind: str) -> float:
    w = _parse_float(tags.get("width"))
    if w is not None and 2.0 <= w <= 30.0:
        return w
    lanes = _parse_float(tags.get("lanes"))
    if lanes is not None and 1 <= lanes <= 8:
        return min(max(lanes * LANE_WIDTH_M, 3.0), 20.0)
    return ROAD_WIDTH_M[kind]


def _classify(ways: list[_Way], relation_areas: list[_Area]) -> _Features:
    """Sort the collected ways and multipolygons into the feature lists the painter draws."""
    f = _Features()
    for w in ways:
        t = w.tags
        if _is_underground(t):
            continue
        hw = t.get("highway")
        surface = t.get("surface", "")
        is_area = w.closed and (t.get("area") == "yes" or hw is None)
        if hw is not None and hw in ROAD_WIDTH_M and not is_area:
            f.roads.append(_Road(w, hw, _road_width(t, hw)))
        elif (hw in FOOT_WIDTH_M or t.get("footway") == "crossing") and not is_area:
            if t.get("footway") == "crossing" or t.get("cycleway") == "crossing" or t.get("path") == "crossing":
                f.crossings.append(w)
                continue
            sidewalk = t.get("footway") == "sidewalk" or t.get("cycleway") == "sidewalk"
            width = _parse_float(t.get("width"))
            if width is None or not 0.8 <= width <= 20.0:
                width = SIDEWALK_WIDTH_M if sidewalk else FOOT_WIDTH_M.get(hw or "", SIDEWALK_WIDTH_M)
            if surface in UNPAVED_SURFACES:
                f.foot.append(_Foot(w, Terrain.DIRT, width, _SURF_PLAIN))
            else:
                cls = Terrain.SIDEWALK if sidewalk else Terrain.FOOTWAY
                default = _SURF_TILES if sidewalk else _SURF_PLAIN
                f.foot.append(_Foot(w, cls, width, _SURFACE_CODE.get(surface, default)))
        else:
            if t.get("natural") == "tree_row":
                f.tree_rows.append(w)
            if t.get("barrier") == "bollard" and not w.closed:
                f.bollard_rows.append(w)
            if w.closed:
                _add_area(f, _Area(w.id, t, [w.xy]))
    for a in relation_areas:
        if not _is_underground(a.tags):
            _add_area(f, a)
    return f


def _add_area(f: _Features, a: _Area) -> None:
    t = a.tags
    surface = t.get("surface", "")
    if "building" in t:
        if t["building"] not in _SKIP_BUILDINGS:
            f.buildings.append(a)
    elif (
        t.get("highway") in FOOT_WIDTH_M
        or t.get("area:highway") in ("footway", "pedestrian")
        or t.get("place") == "square"
    ):
        f.ped_areas.append((a, _SURFACE_CODE.get(surface, _SURF_TILES)))
    elif t.get("amenity") == "parking" and t.get("parking", "surface") in ("surface", "lane", "street_side"):
        f.parking_areas.append(a)
    elif t.get("natural") == "water" or t.get("landuse") in ("basin", "reservoir", "pond"):
        f.water_areas.append(a)
    elif surface in UNPAVED_SURFACES or t.get("leisure") == "playground" or t.get("natural") in DIRT_NATURAL:
        f.dirt_areas.append(a)
    elif (
        t.get("landuse") in GRASS_LANDUSE
        or t.get("leisure") in GRASS_LEISURE
        or t.get("natural") in GRASS_NATURAL
        or (t.get("leisure") == "pitch" and surface in ("", "grass"))
        or surface == "grass"
    ):
        f.grass_areas.append(a)
