"""Global planning on OpenStreetMap: walking graph → route → 10 m subgoals → 6 m carrot.

The paper's global layer (CREStE §V, reference §6.5) in four pure steps plus one small
stateful tracker:

1. :func:`build_walk_graph` turns an :class:`~creste_lab.osm.OsmExtract` into a
   :class:`WalkGraph`: an undirected ``networkx.Graph`` over the OSM node ids of the walkable ways,
   with each edge weighted by its length in metres in the local UTM frame
   (:class:`~creste_lab.geo.GeoFrame`).
2. :func:`route` snaps a GPS start and goal (``(lon, lat)``, GeoJSON order) to the nearest *edge*
   (not node: OSM nodes can be 50 m apart on a straight footway) and runs A* with the Euclidean
   heuristic, giving a :class:`Route`.
3. :func:`densify` resamples the route into subgoals at most ``spacing_m`` apart (the paper: 10 m).
4. :class:`SubgoalTracker` picks the current subgoal with the paper's rule, and :func:`carrot`
   projects it onto the 6 m circle in the robot's ego frame, where the local arc planner
   (:mod:`creste_lab.planning.arcs`) aims.

Which ways are walkable (:func:`is_walkable`, defaults in :data:`DEFAULT_WALKABLE_HIGHWAYS`):

- always: ``footway`` (incl. ``footway=sidewalk`` / ``footway=crossing``), ``path``, ``pedestrian``,
  ``living_street``, ``residential``, ``service``, ``cycleway``, ``track``, ``bridleway``,
  ``crossing`` (a common mis-tag of crossing ways) and ``trail`` (non-standard, present in the
  bundled Helsinki extract, footpath-like);
- the larger roads in :data:`DEFAULT_ROAD_HIGHWAYS` (``unclassified``, ``tertiary``, ``secondary``,
  ``primary``, ``trunk`` and their ``*_link`` variants) only when tagged
  ``foot=yes|designated|permissive`` or ``sidewalk=both|left|right|yes``: where sidewalks are
  mapped as separate ways (Helsinki) the robot routes on those and crosses at the mapped crossings;
- never: ``steps`` (a wheeled robot; add it to ``walkable_highways`` for a legged one),
  ``foot=no`` / ``foot=use_sidepath``, ``access=no|private`` without a foot permission,
  motorways, platforms, corridors, elevators, construction.

Example:
    >>> from creste_lab.osm import read_osm
    >>> g = build_walk_graph(read_osm())                                     # doctest: +SKIP
    >>> r = route(g, (24.9410, 60.1690), (24.9480, 60.1720))                 # doctest: +SKIP
    >>> subgoals = densify(r, 10.0)                                          # doctest: +SKIP
"""

from __future__ import annotations

import heapq
import logging
import math
from dataclasses import dataclass, field
from itertools import count, pairwise
from typing import Any

import networkx as nx
import numpy as np

from creste_lab.geo import GeoFrame
from creste_lab.osm import OSM_ATTRIBUTION, OsmExtract

__all__ = [
    "DEFAULT_ROAD_HIGHWAYS",
    "DEFAULT_WALKABLE_HIGHWAYS",
    "EdgeSnap",
    "GlobalPlannerConfig",
    "NoRouteError",
    "Route",
    "RouteError",
    "SnapError",
    "SubgoalTracker",
    "WalkGraph",
    "build_walk_graph",
    "carrot",
    "densify",
    "is_walkable",
    "route",
    "route_local",
    "select_subgoal",
    "snap_to_graph",
]

log = logging.getLogger(__name__)

DEFAULT_WALKABLE_HIGHWAYS: frozenset[str] = frozenset(
    {
        "footway",
        "path",
        "pedestrian",
        "living_street",
        "residential",
        "service",
        "cycleway",
        "track",
        "bridleway",
        "crossing",
        "trail",
    }
)
"""``highway=*`` values a wheeled sidewalk robot may always use (``steps`` deliberately absent)."""

DEFAULT_ROAD_HIGHWAYS: frozenset[str] = frozenset(
    {
        "unclassified",
        "tertiary",
        "tertiary_link",
        "secondary",
        "secondary_link",
        "primary",
        "primary_link",
        "trunk",
        "trunk_link",
    }
)
"""``highway=*`` values that are walkable only with a ``foot=`` permission or a ``sidewalk=`` on the way."""

_FOOT_YES = frozenset({"yes", "designated", "permissive"})
_FOOT_NO = frozenset({"no", "use_sidepath"})
_SIDEWALK_YES = frozenset({"both", "left", "right", "yes"})
_ACCESS_NO = frozenset({"no", "private"})


@dataclass(frozen=True)
class GlobalPlannerConfig:
    """Everything the global layer needs (graph, snapping, subgoals, carrot)."""

    walkable_highways: frozenset[str] = DEFAULT_WALKABLE_HIGHWAYS
    """``highway=*`` values that are always walkable (see the module docstring)."""
    road_highways: frozenset[str] = DEFAULT_ROAD_HIGHWAYS
    """``highway=*`` values walkable only with ``foot=yes|designated|permissive`` or a ``sidewalk=`` tag."""
    keep_largest_component: bool = True
    """Drop walkable fragments not connected to the largest component, so a GPS point never snaps
    onto an isolated piece of footway from which no route exists."""
    max_snap_m: float = 30.0
    """A start or goal farther than this from every walkable edge is rejected (:class:`SnapError`)."""
    subgoal_spacing_m: float = 10.0
    """Largest distance between consecutive subgoals along the route (the paper: 10 m)."""
    corner_deg: float = 25.0
    """Route vertices turning by more than this are kept as subgoals, so subgoals never cut a corner."""
    lead_m: float = 4.5
    """GPS noise margin of :class:`SubgoalTracker`: a subgoal counts as passed once the robot is
    within this distance of its crossing line (3σ of the sim's 1.5 m GPS)."""
    reached_radius_m: float = 2.0
    """A subgoal this close to the robot counts as passed."""
    max_pass_dist_m: float = 15.0
    """A subgoal is only ever passed by a robot within this distance of it (rejects GPS outliers)."""
    carrot_radius_m: float = 6.0
    """Radius of the carrot circle around the robot (the paper: 6 m)."""

    def __post_init__(self) -> None:
        for name in ("max_snap_m", "subgoal_spacing_m", "lead_m", "max_pass_dist_m", "carrot_radius_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GlobalPlannerConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.corner_deg <= 180:
            raise ValueError(f"GlobalPlannerConfig.corner_deg must be in (0, 180], got {self.corner_deg}")
        if self.reached_radius_m < 0:
            raise ValueError(f"GlobalPlannerConfig.reached_radius_m must be >= 0, got {self.reached_radius_m}")


_DEFAULTS = GlobalPlannerConfig()


class RouteError(ValueError):
    """Base class of the global planner's errors."""


class SnapError(RouteError):
    """A start or goal lies too far from the walking graph."""


class NoRouteError(RouteError):
    """Start and goal lie on parts of the graph that are not connected."""


# --------------------------------------------------------------------------------------------
# Graph
# --------------------------------------------------------------------------------------------


def is_walkable(tags: dict[str, str], config: GlobalPlannerConfig = _DEFAULTS) -> bool:
    """Whether a way with these OSM tags belongs to the walking graph (rules in the module docstring).

    Example:
        >>> is_walkable({"highway": "footway", "footway": "sidewalk"}), is_walkable({"highway": "steps"})
        (True, False)
        >>> is_walkable({"highway": "primary"}), is_walkable({"highway": "primary", "sidewalk": "both"})
        (False, True)
    """
    hw = tags.get("highway")
    if hw is None:
        return False
    foot = tags.get("foot")
    if foot in _FOOT_NO:
        return False
    if tags.get("access") in _ACCESS_NO and foot not in _FOOT_YES:
        return False
    if hw in config.walkable_highways:
        return True
    if hw in config.road_highways:
        return foot in _FOOT_YES or tags.get("sidewalk") in _SIDEWALK_YES
    return False


@dataclass(frozen=True, eq=False)
class WalkGraph:
    """The walking graph of an OSM extract, in a local metric frame.

    ``graph`` is the reference structure (networkx; use it with any networkx algorithm). The arrays
    are the same data laid out for vectorised snapping; row ``i`` of the node arrays is node
    ``node_ids[i]``.
    """

    graph: nx.Graph
    """Undirected; nodes are OSM node ids with attributes ``xy_m`` (local x east, y north, metres)
    and ``lonlat_deg``; edges carry ``length_m`` (metres in the local UTM frame), ``way_ids``
    (tuple of OSM way ids) and ``highway``."""
    geo: GeoFrame
    """The local frame all metric coordinates are in."""
    node_ids: np.ndarray
    """(N,) int64 OSM node ids."""
    node_xy_m: np.ndarray
    """(N, 2) float64 local (x, y) of the nodes, metres."""
    node_lonlat_deg: np.ndarray
    """(N, 2) float64 WGS84 (lon, lat) of the nodes."""
    edge_index: np.ndarray
    """(E, 2) int64 rows into the node arrays, one per graph edge."""
    _row_of: dict[int, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n = len(self.node_ids)
        if np.shape(self.node_xy_m) != (n, 2) or np.shape(self.node_lonlat_deg) != (n, 2):
            raise ValueError(f"WalkGraph: node_xy_m and node_lonlat_deg must be ({n}, 2)")
        if np.ndim(self.edge_index) != 2 or np.shape(self.edge_index)[1] != 2:
            raise ValueError(f"WalkGraph.edge_index must be (E, 2), got {np.shape(self.edge_index)}")
        object.__setattr__(self, "_row_of", {int(v): i for i, v in enumerate(self.node_ids.tolist())})

    @property
    def num_nodes(self) -> int:
        """Number of nodes."""
        return len(self.node_ids)

    @property
    def num_edges(self) -> int:
        """Number of edges."""
        return len(self.edge_index)

    def xy_of(self, node_id: int) -> np.ndarray:
        """(2,) local position of an OSM node of the graph."""
        return self.node_xy_m[self._row_of[int(node_id)]]


def build_walk_graph(
    osm: OsmExtract, geo: GeoFrame | None = None, *, config: GlobalPlannerConfig = _DEFAULTS
) -> WalkGraph:
    """Build the walking graph of an extract.

    Consecutive nodes of every walkable way (:func:`is_walkable`) become an edge whose weight is
    their Euclidean distance in the local UTM frame (UTM scale error ≤ 0.04 % inside a zone). Ways
    sharing a node pair give one edge with the shorter length and the union of their way ids.

    Args:
        osm: the extract (:func:`creste_lab.osm.read_osm`).
        geo: the local frame; default: UTM around the centre of the extract's bounds.
        config: walkable set and component filtering.

    Returns:
        The :class:`WalkGraph`.

    Raises:
        ValueError: if the extract holds no walkable way.
    """
    if geo is None:
        lo0, la0, lo1, la1 = osm.bounds_lonlat
        geo = GeoFrame.around((lo0 + lo1) / 2.0, (la0 + la1) / 2.0)
    ways = [w for w in osm.ways if is_walkable(w.tags, config)]
    if not ways:
        raise ValueError(
            f"build_walk_graph: {osm.path} has no walkable ways (highway in {sorted(config.walkable_highways)})"
        )

    lonlat = {}
    for w in ways:
        for nid, ll in zip(w.node_ids.tolist(), w.lonlat_deg):
            lonlat[nid] = ll
    ids = np.fromiter(lonlat.keys(), np.int64, len(lonlat))
    ll = np.array(list(lonlat.values()), np.float64).reshape(-1, 2)
    x, y = geo.to_local(ll[:, 0], ll[:, 1])
    xy = np.stack([x, y], -1)
    row_of = {int(n): i for i, n in enumerate(ids.tolist())}

    G = nx.Graph()
    for i, n in enumerate(ids.tolist()):
        G.add_node(n, xy_m=(float(xy[i, 0]), float(xy[i, 1])), lonlat_deg=(float(ll[i, 0]), float(ll[i, 1])))
    for w in ways:
        nids = w.node_ids.tolist()
        hw = w.tags["highway"]
        for a, b in pairwise(nids):
            if a == b:
                continue
            length = float(np.hypot(*(xy[row_of[a]] - xy[row_of[b]])))
            if G.has_edge(a, b):
                d = G.edges[a, b]
                d["length_m"] = min(d["length_m"], length)
                if w.id not in d["way_ids"]:
                    d["way_ids"] = d["way_ids"] + (w.id,)
            else:
                G.add_edge(a, b, length_m=length, way_ids=(w.id,), highway=hw)

    if config.keep_largest_component:
        comps = list(nx.connected_components(G))
        keep = max(comps, key=len)
        if len(keep) < G.number_of_nodes():
            log.info(
                "build_walk_graph: dropping %d nodes in %d fragments", G.number_of_nodes() - len(keep), len(comps) - 1
            )
            G = G.subgraph(keep).copy()

    kept = np.array(sorted(G.nodes), np.int64)
    rows = np.array([row_of[int(n)] for n in kept.tolist()], np.int64)
    node_xy, node_ll = xy[rows], ll[rows]
    row_of = {int(n): i for i, n in enumerate(kept.tolist())}
    edge_index = np.array([(row_of[u], row_of[v]) for u, v in G.edges], np.int64).reshape(-1, 2)
    log.info("build_walk_graph: %d nodes, %d edges from %d ways", len(kept), len(edge_index), len(ways))
    return WalkGraph(G, geo, kept, node_xy, node_ll, edge_index)


# --------------------------------------------------------------------------------------------
# Snapping and A*
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EdgeSnap:
    """Where a point lands on the graph: ``xy_m = (1 − t)·xy(u) + t·xy(v)``."""

    u: int
    """OSM id of the edge's first node."""
    v: int
    """OSM id of the edge's second node."""
    t: float
    """Position along the edge in [0, 1] (0 at ``u``)."""
    xy_m: tuple[float, float]
    """The snapped point, local metres."""
    distance_m: float
    """Distance from the query point to the snapped point."""
    edge_length_m: float
    """Length of the edge (its ``length_m``)."""


def snap_to_graph(graph: WalkGraph, xy_m: np.ndarray) -> EdgeSnap:
    """Project a local point onto the nearest edge of the graph (exact, brute force over edges).

    Args:
        graph: the walking graph.
        xy_m: (2,) local (x, y), metres.

    Returns:
        The nearest :class:`EdgeSnap`.
    """
    p = np.asarray(xy_m, np.float64).reshape(2)
    A = graph.node_xy_m[graph.edge_index[:, 0]]
    B = graph.node_xy_m[graph.edge_index[:, 1]]
    AB = B - A
    L2 = np.einsum("ij,ij->i", AB, AB)
    t = np.clip(np.einsum("ij,ij->i", p - A, AB) / np.maximum(L2, 1e-18), 0.0, 1.0)
    Q = A + t[:, None] * AB
    d2 = np.einsum("ij,ij->i", Q - p, Q - p)
    k = int(np.argmin(d2))
    u, v = int(graph.node_ids[graph.edge_index[k, 0]]), int(graph.node_ids[graph.edge_index[k, 1]])
    return EdgeSnap(
        u,
        v,
        float(t[k]),
        (float(Q[k, 0]), float(Q[k, 1])),
        float(math.sqrt(d2[k])),
        graph.graph.edges[u, v]["length_m"],
    )


_START, _GOAL = "_start", "_goal"


def _astar(graph: WalkGraph, s: EdgeSnap, g: EdgeSnap) -> tuple[list[Any], float]:
    """A* from the snapped start to the snapped goal; virtual end nodes sit inside their edges.

    The heuristic is the straight-line distance in the local frame; edge lengths are straight-line
    segment lengths in that frame, so it is consistent and the result is exactly shortest.
    """
    G = graph.graph
    gx, gy = g.xy_m
    pos = G.nodes

    def h(n: Any) -> float:
        if n == _GOAL:
            return 0.0
        x, y = s.xy_m if n == _START else pos[n]["xy_m"]
        return math.hypot(x - gx, y - gy)

    goal_links = {g.u: g.t * g.edge_length_m, g.v: (1.0 - g.t) * g.edge_length_m}
    start_links: list[tuple[Any, float]] = [(s.u, s.t * s.edge_length_m), (s.v, (1.0 - s.t) * s.edge_length_m)]
    if {s.u, s.v} == {g.u, g.v}:
        # Both on one edge: the direct stretch along it is a candidate too.
        tg = g.t if g.u == s.u else 1.0 - g.t
        start_links.append((_GOAL, abs(tg - s.t) * s.edge_length_m))

    def neighbours(n: Any):
        if n == _START:
            yield from start_links
            return
        for m, d in G.adj[n].items():
            yield m, d["length_m"]
        if n in goal_links:
            yield _GOAL, goal_links[n]

    tie = count()
    best: dict[Any, float] = {_START: 0.0}
    parent: dict[Any, Any] = {_START: None}
    heap = [(h(_START), next(tie), _START)]
    closed: set[Any] = set()
    while heap:
        _, _, n = heapq.heappop(heap)
        if n in closed:
            continue
        if n == _GOAL:
            path = [n]
            while parent[path[-1]] is not None:
                path.append(parent[path[-1]])
            return path[::-1], best[_GOAL]
        closed.add(n)
        gn = best[n]
        for m, w in neighbours(n):
            if m in closed:
                continue
            c = gn + w
            if c < best.get(m, math.inf):
                best[m] = c
                parent[m] = n
                heapq.heappush(heap, (c + h(m), next(tie), m))
    raise NoRouteError(
        f"route: no walkable path between the start (edge {s.u}–{s.v}) and the goal (edge {g.u}–{g.v}); "
        "they lie on disconnected parts of the walking graph"
    )


# --------------------------------------------------------------------------------------------
# Route
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Route:
    """A walkable route: a polyline in the local frame and in WGS84, with its OSM provenance."""

    node_ids: tuple[int | None, ...]
    """(K,) OSM node id of each vertex; ``None`` for a snapped start/goal inside an edge."""
    xy_m: np.ndarray
    """(K, 2) float64 local (x east, y north) vertices, metres; first = snapped start, last = snapped goal."""
    lonlat_deg: np.ndarray
    """(K, 2) float64 WGS84 (lon, lat) of the vertices."""
    length_m: float
    """Length along the polyline, metres (= the A* cost)."""
    way_ids: tuple[int, ...]
    """OSM way ids traversed, in order, without repeats."""
    geo: GeoFrame
    """The local frame of ``xy_m``."""
    start_snap_m: float = 0.0
    """Distance from the requested start to the graph, metres."""
    goal_snap_m: float = 0.0
    """Distance from the requested goal to the graph, metres."""

    def __post_init__(self) -> None:
        xy = np.asarray(self.xy_m)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 1:
            raise ValueError(f"Route.xy_m: expected (K, 2) with K >= 1 (an empty route is invalid), got {xy.shape}")
        if not np.all(np.isfinite(xy)):
            raise ValueError("Route.xy_m: contains NaN or inf")
        if np.shape(self.lonlat_deg) != xy.shape:
            raise ValueError(f"Route.lonlat_deg: expected shape {xy.shape}, got {np.shape(self.lonlat_deg)}")
        if len(self.node_ids) != len(xy):
            raise ValueError(f"Route.node_ids: expected {len(xy)} entries, got {len(self.node_ids)}")
        if not self.length_m >= 0:
            raise ValueError(f"Route.length_m must be >= 0, got {self.length_m}")

    @property
    def start_xy_m(self) -> np.ndarray:
        """(2,) first vertex."""
        return self.xy_m[0]

    @property
    def goal_xy_m(self) -> np.ndarray:
        """(2,) last vertex."""
        return self.xy_m[-1]

    def to_geojson(self) -> dict:
        """The route as an RFC 7946 FeatureCollection holding one LineString in ``[lon, lat]`` order.

        RFC 7946 has no ``crs`` member (coordinates are always WGS84), so the local UTM frame is
        given in the properties (``utm_crs``, ``local_origin_utm_m``). The result is plain
        JSON-serialisable Python (``json.dumps`` works on it); QGIS, geojson.io and folium open it.
        """
        coords = [[float(lo), float(la)] for lo, la in self.lonlat_deg]
        if len(coords) == 1:
            coords = coords * 2  # a LineString needs two positions; a zero-length route repeats its point
        lons = [c[0] for c in coords]
        lats = [c[1] for c in coords]
        return {
            "type": "FeatureCollection",
            "bbox": [min(lons), min(lats), max(lons), max(lats)],
            "features": [
                {
                    "type": "Feature",
                    "geometry": {"type": "LineString", "coordinates": coords},
                    "properties": {
                        "length_m": float(self.length_m),
                        "utm_crs": f"EPSG:{self.geo.utm_epsg}",
                        "local_origin_utm_m": [self.geo.origin_easting_m, self.geo.origin_northing_m],
                        "osm_way_ids": [int(w) for w in self.way_ids],
                        "osm_node_ids": [None if n is None else int(n) for n in self.node_ids],
                        "start_snap_m": float(self.start_snap_m),
                        "goal_snap_m": float(self.goal_snap_m),
                        "attribution": OSM_ATTRIBUTION,
                    },
                }
            ],
        }


def _check_lonlat(p: Any, name: str) -> tuple[float, float]:
    try:
        lon, lat = (float(v) for v in p)
    except (TypeError, ValueError):
        raise ValueError(f"route: {name} must be a (lon, lat) pair of numbers, got {p!r}") from None
    if not (math.isfinite(lon) and math.isfinite(lat) and -180 <= lon <= 180 and -90 <= lat <= 90):
        raise ValueError(f"route: {name} = ({lon}, {lat}) is not a valid (lon, lat) in degrees")
    return lon, lat


def _snap_checked(
    graph: WalkGraph, xy: np.ndarray, name: str, max_snap_m: float, lonlat: tuple[float, float] | None = None
) -> EdgeSnap:
    snap = snap_to_graph(graph, xy)
    if snap.distance_m > max_snap_m:
        hint = ""
        if lonlat is not None and -90 <= lonlat[0] <= 90:  # was it given as (lat, lon)?
            xs, ys = graph.geo.to_local(np.array([lonlat[1]]), np.array([lonlat[0]]))
            if snap_to_graph(graph, np.array([xs[0], ys[0]])).distance_m <= max_snap_m:
                hint = f" ({lonlat[1]}, {lonlat[0]}) would be on the graph: pass (lon, lat), not (lat, lon)."
        raise SnapError(
            f"route: the {name} is {snap.distance_m:.1f} m from the nearest walkable way "
            f"(limit max_snap_m = {max_snap_m} m); is it inside the extract?{hint}"
        )
    return snap


def route(
    graph: WalkGraph,
    start_lonlat: tuple[float, float],
    goal_lonlat: tuple[float, float],
    *,
    max_snap_m: float = _DEFAULTS.max_snap_m,
) -> Route:
    """Shortest walkable route between two GPS points.

    Both points are snapped to the nearest point of the nearest edge (:func:`snap_to_graph`), then
    A* with the Euclidean heuristic finds the shortest path between the two snapped points.

    Args:
        graph: the walking graph (:func:`build_walk_graph`).
        start_lonlat: start as ``(lon, lat)`` degrees (GeoJSON order, not lat/lon).
        goal_lonlat: goal as ``(lon, lat)`` degrees.
        max_snap_m: largest accepted distance from a point to the graph, metres.

    Returns:
        The :class:`Route` from the snapped start to the snapped goal.

    Raises:
        ValueError: if a point is not a valid (lon, lat).
        SnapError: if a point is farther than ``max_snap_m`` from the graph.
        NoRouteError: if no path connects them.
    """
    snaps = []
    for name, p in (("start", start_lonlat), ("goal", goal_lonlat)):
        lon, lat = _check_lonlat(p, name)
        x, y = graph.geo.to_local(np.array([lon]), np.array([lat]))
        snaps.append(_snap_checked(graph, np.array([x[0], y[0]]), name, max_snap_m, (lon, lat)))
    s, g = snaps
    return _route_snapped(graph, s, g)


def route_local(
    graph: WalkGraph, start_xy_m: np.ndarray, goal_xy_m: np.ndarray, *, max_snap_m: float = _DEFAULTS.max_snap_m
) -> Route:
    """:func:`route` for points given in the graph's local frame (metres)."""
    pts = []
    for name, p in (("start", start_xy_m), ("goal", goal_xy_m)):
        xy = np.asarray(p, float)
        if xy.shape != (2,) or not np.all(np.isfinite(xy)):
            raise ValueError(f"route_local: {name} must be a finite (x, y) in metres, got {p!r}")
        pts.append(_snap_checked(graph, xy, name, max_snap_m))
    return _route_snapped(graph, *pts)


def _snap_node(snap: EdgeSnap, tol_m: float = 1e-6) -> int | None:
    """OSM id of the edge end a snapped point sits on (within ``tol_m``), or ``None`` inside the edge."""
    if snap.t * snap.edge_length_m <= tol_m:
        return snap.u
    if (1.0 - snap.t) * snap.edge_length_m <= tol_m:
        return snap.v
    return None


def _route_snapped(graph: WalkGraph, s: EdgeSnap, g: EdgeSnap) -> Route:
    path, cost = _astar(graph, s, g)
    G = graph.graph
    ids: list[int | None] = []
    xys: list[tuple[float, float]] = []
    for n in path:
        # A virtual end on an OSM node is that node (A* may step from it straight to the edge's far end).
        ids.append(_snap_node(s) if n == _START else _snap_node(g) if n == _GOAL else int(n))
        xys.append(s.xy_m if n == _START else g.xy_m if n == _GOAL else G.nodes[n]["xy_m"])
    # Way ids of the traversed stretches (a zero-length stretch to a snapped end traverses nothing).
    way_ids: list[int] = []
    for (a, b), pa, pb in zip(pairwise(path), xys[:-1], xys[1:]):
        if math.dist(pa, pb) < 1e-9:
            continue
        if a == _START:
            ws = G.edges[s.u, s.v]["way_ids"]
        elif b == _GOAL:
            ws = G.edges[g.u, g.v]["way_ids"]
        else:
            ws = G.edges[a, b]["way_ids"]
        if ws[0] not in way_ids:
            way_ids.append(ws[0])
    # A snapped end that coincides with its neighbouring node is that node (keep the id that is not None).
    if len(xys) > 1 and math.dist(xys[0], xys[1]) < 1e-6:
        ids, xys = [ids[1] if ids[1] is not None else ids[0], *ids[2:]], xys[1:]
    if len(xys) > 1 and math.dist(xys[-1], xys[-2]) < 1e-6:
        ids, xys = [*ids[:-2], ids[-2] if ids[-2] is not None else ids[-1]], xys[:-1]
    xy = np.asarray(xys, np.float64).reshape(-1, 2)
    lon, lat = graph.geo.to_wgs84(xy[:, 0], xy[:, 1])
    for k, n in enumerate(ids):  # exact OSM coordinates where a vertex is an OSM node
        if n is not None:
            lon[k], lat[k] = G.nodes[n]["lonlat_deg"]
    return Route(
        tuple(ids), xy, np.stack([lon, lat], -1), float(cost), tuple(way_ids), graph.geo, s.distance_m, g.distance_m
    )


# --------------------------------------------------------------------------------------------
# Subgoals
# --------------------------------------------------------------------------------------------


def densify(
    route: Route | np.ndarray,
    spacing_m: float = _DEFAULTS.subgoal_spacing_m,
    *,
    corner_deg: float = _DEFAULTS.corner_deg,
) -> np.ndarray:
    """Resample a route into subgoals at most ``spacing_m`` apart, ending exactly at the goal.

    The polyline is cut at its corners (vertices that turn by more than ``corner_deg``); each piece
    is split into ``ceil(length / spacing_m)`` equal arc-length steps. So consecutive subgoals are at
    most ``spacing_m`` apart (along the route, hence also in a straight line), they lie on the
    route, they keep its corners, the first is the route's start and the last its goal.

    Args:
        route: a :class:`Route` or a (K, 2) polyline in metres.
        spacing_m: largest spacing, metres (the paper: 10 m).
        corner_deg: turn angle above which a vertex is kept.

    Returns:
        (M, 2) float64 subgoals in the route's local frame, M >= 1 (M = 1 for a zero-length route).

    Raises:
        ValueError: on an empty polyline or a non-positive spacing.
    """
    xy = np.asarray(route.xy_m if isinstance(route, Route) else route, np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) == 0:
        raise ValueError(f"densify: expected a non-empty (K, 2) route, got shape {xy.shape}")
    if not spacing_m > 0:
        raise ValueError(f"densify: spacing_m must be > 0, got {spacing_m}")
    start, goal = xy[0].copy(), xy[-1].copy()
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    xy = np.concatenate([xy[:1], xy[1:][seg > 1e-9]])  # drop repeated vertices
    if len(xy) == 1:  # a (numerically) zero-length route: its start, and its goal if that differs at all
        return start[None].copy() if np.array_equal(start, goal) else np.stack([start, goal])
    d = np.diff(xy, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])
    heading = np.arctan2(d[:, 1], d[:, 0])
    turn = np.abs((np.diff(heading) + np.pi) % (2 * np.pi) - np.pi)
    cuts = np.concatenate([[0.0], s[1:-1][turn > math.radians(corner_deg)], [s[-1]]])
    stations = [np.array([0.0])]
    for a, b in pairwise(cuts):
        n = max(1, math.ceil((b - a) / spacing_m - 1e-9))
        stations.append(a + (b - a) * np.arange(1, n + 1) / n)
    st = np.concatenate(stations)
    out = np.stack([np.interp(st, s, xy[:, 0]), np.interp(st, s, xy[:, 1])], -1)
    out[0], out[-1] = start, goal  # exactly the given ends, even where near-duplicates were dropped
    return out


def _tangents(subgoals: np.ndarray) -> np.ndarray:
    """(M, 2) unit direction from which the route arrives at each subgoal (the first: where it leaves)."""
    d = np.diff(subgoals, axis=0)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    return np.concatenate([u[:1], u])


def select_subgoal(
    subgoals_xy: np.ndarray,
    tangents: np.ndarray,
    robot_xy: np.ndarray,
    index: int,
    *,
    lead_m: float = _DEFAULTS.lead_m,
    reached_radius_m: float = _DEFAULTS.reached_radius_m,
    max_pass_dist_m: float = _DEFAULTS.max_pass_dist_m,
) -> int:
    """One step of the paper's subgoal rule, robust to GPS noise: the index of the next subgoal ahead.

    The paper takes, among the subgoals closer to the final goal than the robot, the one farthest
    from the goal, i.e. the first subgoal the robot has not passed yet. "Passed" is decided locally
    at each subgoal, by the line through it perpendicular to the direction the route arrives from
    (``tangents[j]``): starting at ``index``, subgoal ``j`` is passed while

    - the robot is within ``max_pass_dist_m`` of it, and
    - it is within ``lead_m`` of that line or beyond it, ``(p − g_j) · t_j > −lead_m``, or within
      ``reached_radius_m`` of the subgoal,

    and the index moves past every passed subgoal (never past the last one). It never decreases.
    Why noise cannot select a subgoal behind the robot: a kept subgoal has ``(p − g_j)·t_j ≤ −lead_m``
    for the measured position ``p``; with a GPS error ``e``, the true position satisfies
    ``(p_true − g_j)·t_j ≤ −lead_m + |e| < 0`` whenever ``|e| < lead_m``, so the robot is still before
    the subgoal's line; and as the robot reaches a subgoal, ``(p − g_j)·t_j ≥ −|e| − step > −lead_m``
    passes it, provided it moves less than ``lead_m − |e|`` between updates (at 10 Hz: always).
    Unlike projecting ``p`` onto the whole route, this test moves by at most ``|e|``
    (it is 1-Lipschitz), also at corners and on routes that pass close to themselves. (Using the
    arrival direction rather than the corner bisector also keeps a sharp corner from being passed
    while the robot is still far before it.)

    Args:
        subgoals_xy: (M, 2) subgoals, metres.
        tangents: (M, 2) unit route directions at the subgoals.
        robot_xy: (2,) robot position (e.g. GPS in the same local frame), metres.
        index: the current index (the result is never smaller).
        lead_m: noise margin, metres.
        reached_radius_m: radius around a subgoal that also counts as passing it, metres.
        max_pass_dist_m: a subgoal farther than this from the robot is never passed, metres.

    Returns:
        The new index in ``[index, M − 1]``.
    """
    p = np.asarray(robot_xy, np.float64).reshape(2)
    j, last = int(index), len(subgoals_xy) - 1
    while j < last:
        rel = p - subgoals_xy[j]
        dist = math.hypot(rel[0], rel[1])
        if dist > max_pass_dist_m:
            break
        if not (rel @ tangents[j] > -lead_m or dist <= reached_radius_m):
            break
        j += 1
    return j


class SubgoalTracker:
    """The current subgoal along a densified route, updated from (noisy) robot positions.

    State is one integer, the index of the current subgoal; :meth:`update` applies
    :func:`select_subgoal`, so the index is monotone and a subgoal the robot has passed is never
    selected while the GPS error stays below ``lead_m``.

    Example:
        >>> tr = SubgoalTracker(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]))
        >>> tr.update(np.array([0.5, 0.3])), tr.update(np.array([6.0, 0.0])), tr.update(np.array([2.0, 0.0]))
        (1, 2, 2)
    """

    def __init__(self, subgoals_xy: np.ndarray, config: GlobalPlannerConfig = _DEFAULTS) -> None:
        """Track ``subgoals_xy`` ((M, 2), metres, e.g. :func:`densify`), starting before the first one."""
        sg = np.array(subgoals_xy, np.float64)
        if sg.ndim != 2 or sg.shape[1] != 2 or len(sg) == 0:
            raise ValueError(f"SubgoalTracker: expected (M, 2) subgoals with M >= 1, got {sg.shape}")
        if not np.all(np.isfinite(sg)):
            raise ValueError("SubgoalTracker: subgoals contain NaN or inf")
        if len(sg) > 1 and np.any(np.linalg.norm(np.diff(sg, axis=0), axis=1) < 1e-9):
            raise ValueError("SubgoalTracker: consecutive subgoals must differ (use densify)")
        self.subgoals_xy = sg
        """(M, 2) the subgoals, metres."""
        self.tangents = _tangents(sg) if len(sg) > 1 else np.array([[1.0, 0.0]])
        """(M, 2) unit direction from which the route arrives at each subgoal."""
        self.config = config
        self.index = 0
        """Index of the current subgoal; never decreases."""

    @property
    def current(self) -> np.ndarray:
        """(2,) the current subgoal, metres."""
        return self.subgoals_xy[self.index]

    @property
    def goal(self) -> np.ndarray:
        """(2,) the final goal."""
        return self.subgoals_xy[-1]

    def update(self, robot_xy: np.ndarray) -> int:
        """Advance past the subgoals the robot has passed; return the current index."""
        p = np.asarray(robot_xy, np.float64).reshape(2)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"SubgoalTracker.update: robot position must be finite, got {p}")
        c = self.config
        self.index = select_subgoal(
            self.subgoals_xy, self.tangents, p, self.index,
            lead_m=c.lead_m, reached_radius_m=c.reached_radius_m, max_pass_dist_m=c.max_pass_dist_m,
        )  # fmt: skip
        return self.index

    def arrived(self, robot_xy: np.ndarray, radius_m: float | None = None) -> bool:
        """Whether the last subgoal is current and the robot is within ``radius_m`` (default: reached radius)."""
        r = self.config.reached_radius_m if radius_m is None else radius_m
        return (
            self.index == len(self.subgoals_xy) - 1
            and float(np.linalg.norm(np.asarray(robot_xy, float) - self.goal)) <= r
        )


def carrot(
    robot_xy: np.ndarray, robot_yaw: float, subgoal_xy: np.ndarray, radius_m: float = _DEFAULTS.carrot_radius_m
) -> np.ndarray:
    """The subgoal in the robot's ego frame, pulled onto the carrot circle when outside it.

    ``d = R(−yaw)·(subgoal − robot)``; if ``|d| > radius_m`` it is scaled to length ``radius_m``
    (the point where the straight line to the subgoal crosses the circle), otherwise it is the
    subgoal itself. So ``|carrot| ≤ radius_m`` always.

    Args:
        robot_xy: (2,) robot position in the world frame, metres.
        robot_yaw: heading of the robot's x axis, rad CCW from world +x.
        subgoal_xy: (2,) subgoal in the world frame, metres.
        radius_m: carrot radius, metres (the paper: 6 m).

    Returns:
        (2,) ego-frame (x forward, y left) carrot, metres.

    Example:
        >>> carrot(np.array([0.0, 0.0]), np.pi / 2, np.array([0.0, 10.0])).round(6).tolist()
        [6.0, 0.0]
    """
    if not radius_m > 0:
        raise ValueError(f"carrot: radius_m must be > 0, got {radius_m}")
    r = np.asarray(robot_xy, np.float64).reshape(2)
    g = np.asarray(subgoal_xy, np.float64).reshape(2)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(g)) and math.isfinite(robot_yaw)):
        raise ValueError("carrot: inputs must be finite")
    c, s = math.cos(robot_yaw), math.sin(robot_yaw)
    dx, dy = g - r
    d = np.array([c * dx + s * dy, -s * dx + c * dy])
    n = float(np.hypot(d[0], d[1]))
    return d * (radius_m / n) if n > radius_m else d
