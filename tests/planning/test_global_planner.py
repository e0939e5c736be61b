"""Tests of the global layer: walking graph, A* route, GeoJSON, subgoals, tracker and carrot."""

from __future__ import annotations

import itertools
import json
import math

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from creste_lab.osm import OsmExtract, OsmWay, read_osm
from creste_lab.planning.global_planner import (
    GlobalPlannerConfig,
    NoRouteError,
    Route,
    SnapError,
    SubgoalTracker,
    build_walk_graph,
    carrot,
    densify,
    is_walkable,
    route,
    route_local,
    snap_to_graph,
)

# Two GPS points in central Helsinki, ~510 m apart as the crow flies, both a few metres off a way.
A_LONLAT = (24.9410, 60.1690)
B_LONLAT = (24.9480, 60.1720)


@pytest.fixture(scope="module")
def osm():
    return read_osm()


@pytest.fixture(scope="module")
def wg(osm):
    return build_walk_graph(osm)


def _cum(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def _dist_to_polyline(p: np.ndarray, poly: np.ndarray) -> float:
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1)))


def _augmented_length(wg, start_xy, goal_xy) -> float:
    """Shortest length between two points via networkx, on the graph with the snapped points inserted."""
    s, g = snap_to_graph(wg, start_xy), snap_to_graph(wg, goal_xy)
    G = wg.graph.copy()
    G.add_edge("S", s.u, length_m=s.t * s.edge_length_m)
    G.add_edge("S", s.v, length_m=(1 - s.t) * s.edge_length_m)
    G.add_edge("G", g.u, length_m=g.t * g.edge_length_m)
    G.add_edge("G", g.v, length_m=(1 - g.t) * g.edge_length_m)
    if {s.u, s.v} == {g.u, g.v}:
        tg = g.t if g.u == s.u else 1 - g.t
        G.add_edge("S", "G", length_m=abs(tg - s.t) * s.edge_length_m)
    return nx.shortest_path_length(G, "S", "G", weight="length_m")


class TestWalkGraph:
    def test_smoke(self, wg):
        assert wg.num_nodes > 3000 and wg.num_edges > 3000
        assert nx.is_connected(wg.graph)  # keep_largest_component
        n = next(iter(wg.graph.nodes))
        assert set(wg.graph.nodes[n]) >= {"xy_m", "lonlat_deg"}
        _u, _v, d = next(iter(wg.graph.edges(data=True)))
        assert set(d) >= {"length_m", "way_ids", "highway"}
        assert wg.geo.utm_epsg == 32635  # Helsinki: UTM 35N

    def test_edge_weights_are_metres(self, wg):
        import pyproj

        geod = pyproj.Geod(ellps="WGS84")
        G = wg.graph
        for u, v, d in list(G.edges(data=True))[::200]:
            xy = np.subtract(G.nodes[u]["xy_m"], G.nodes[v]["xy_m"])
            assert d["length_m"] == pytest.approx(float(np.hypot(*xy)), abs=1e-9)
            (lo1, la1), (lo2, la2) = G.nodes[u]["lonlat_deg"], G.nodes[v]["lonlat_deg"]
            true_m = geod.inv(lo1, la1, lo2, la2)[2]
            assert d["length_m"] == pytest.approx(true_m, rel=1e-3, abs=1e-3)  # UTM scale error < 0.04 %

    def test_arrays_match_graph(self, wg):
        for i in range(0, wg.num_nodes, 500):
            n = int(wg.node_ids[i])
            np.testing.assert_allclose(wg.node_xy_m[i], wg.graph.nodes[n]["xy_m"])
            np.testing.assert_allclose(wg.xy_of(n), wg.graph.nodes[n]["xy_m"])
        assert len(wg.edge_index) == wg.graph.number_of_edges()

    @pytest.mark.parametrize(
        ("tags", "expected"),
        [
            ({"highway": "footway", "footway": "sidewalk"}, True),
            ({"highway": "footway", "footway": "crossing"}, True),
            ({"highway": "residential"}, True),
            ({"highway": "cycleway"}, True),
            ({"highway": "cycleway", "foot": "no"}, False),
            ({"highway": "steps"}, False),
            ({"highway": "primary"}, False),
            ({"highway": "primary", "sidewalk": "both"}, True),
            ({"highway": "secondary", "foot": "designated"}, True),
            ({"highway": "service", "access": "private"}, False),
            ({"highway": "service", "access": "private", "foot": "yes"}, True),
            ({"highway": "motorway", "foot": "yes"}, False),
            ({"building": "yes"}, False),
        ],
    )
    def test_walkable_rules(self, tags, expected):
        assert is_walkable(tags) is expected

    def test_walkable_set_is_configurable(self):
        cfg = GlobalPlannerConfig(walkable_highways=frozenset({"footway", "steps"}))
        assert is_walkable({"highway": "steps"}, cfg) and not is_walkable({"highway": "residential"}, cfg)

    def test_no_excluded_ways_in_graph(self, wg, osm):
        highways = {d["highway"] for _, _, d in wg.graph.edges(data=True)}
        assert "steps" not in highways and "primary" not in highways and "footway" in highways
        ways = {w.id: w for w in osm.ways}
        for _, _, d in list(wg.graph.edges(data=True))[::50]:
            assert all(is_walkable(ways[w].tags) for w in d["way_ids"])

    def test_exception_no_walkable_ways(self):
        w = OsmWay(1, np.array([1, 2]), np.array([[24.94, 60.17], [24.941, 60.17]]), {"highway": "motorway"})
        osm = OsmExtract("synthetic", (), (w,), (24.94, 60.17, 24.941, 60.17))
        with pytest.raises(ValueError, match="no walkable ways"):
            build_walk_graph(osm)


class TestRoute:
    def test_matches_networkx_node_to_node(self, wg):
        # GPS points exactly on two OSM nodes ~300-800 m apart: the route is a pure node-to-node path.
        ia = int(np.argmin(np.linalg.norm(wg.node_lonlat_deg - A_LONLAT, axis=1)))
        ib = int(np.argmin(np.linalg.norm(wg.node_lonlat_deg - B_LONLAT, axis=1)))
        na, nb = int(wg.node_ids[ia]), int(wg.node_ids[ib])
        assert 300 < np.linalg.norm(wg.node_xy_m[ia] - wg.node_xy_m[ib]) < 800
        r = route(wg, tuple(wg.node_lonlat_deg[ia]), tuple(wg.node_lonlat_deg[ib]))
        expected = nx.shortest_path_length(wg.graph, na, nb, weight="length_m")
        assert r.length_m == pytest.approx(expected, abs=0.01)
        assert r.node_ids[0] == na and r.node_ids[-1] == nb
        assert r.start_snap_m < 1e-3 and r.goal_snap_m < 1e-3

    def test_matches_networkx_between_gps_points(self, wg):
        r = route(wg, A_LONLAT, B_LONLAT)
        xa, ya = wg.geo.to_local(np.array([A_LONLAT[0]]), np.array([A_LONLAT[1]]))
        xb, yb = wg.geo.to_local(np.array([B_LONLAT[0]]), np.array([B_LONLAT[1]]))
        expected = _augmented_length(wg, np.array([xa[0], ya[0]]), np.array([xb[0], yb[0]]))
        assert 300 < r.length_m < 1500
        assert r.length_m == pytest.approx(expected, abs=0.01)

    def test_matches_networkx_random_pairs(self, wg):
        rng = np.random.default_rng(7)
        done = 0
        while done < 8:
            i, j = rng.integers(wg.num_nodes, size=2)
            p = wg.node_xy_m[i] + rng.normal(0, 3, 2)
            q = wg.node_xy_m[j] + rng.normal(0, 3, 2)
            if not 300 < np.linalg.norm(p - q) < 800:
                continue
            r = route_local(wg, p, q)
            assert r.length_m == pytest.approx(_augmented_length(wg, p, q), abs=0.01)
            done += 1

    def test_same_edge_shortcut(self, wg):
        # Start and goal on the same edge: the direct stretch between them.
        u, v, _ = max(wg.graph.edges(data="length_m"), key=lambda e: e[2])  # the longest edge
        pu, pv = wg.xy_of(u), wg.xy_of(v)
        p, q = pu + 0.3 * (pv - pu), pu + 0.6 * (pv - pu)
        r = route_local(wg, p, q)
        assert r.length_m == pytest.approx(0.3 * np.linalg.norm(pv - pu), abs=1e-6)
        assert r.node_ids == (None, None)

    @pytest.mark.parametrize(("start", "goal", "expected"), [(1, 3, (1, 2, 3)), (3, 1, (3, 2, 1)), (1, 2, (1, 2)), (2, 3, (2, 3))])
    def test_known_values_ends_on_nodes_of_the_end_edges(self, start, goal, expected):
        # A 3-node line A-B-C: an end on a node of the route's first or last edge keeps that node's id.
        lonlat = np.array([[24.94, 60.17], [24.941, 60.17], [24.942, 60.17]])
        w = OsmWay(1, np.array([1, 2, 3]), lonlat, {"highway": "footway"})
        g = build_walk_graph(OsmExtract("synthetic", (), (w,), (24.94, 60.17, 24.942, 60.17)))
        r = route_local(g, g.xy_of(start), g.xy_of(goal))
        assert r.node_ids == expected
        np.testing.assert_allclose(r.xy_m, np.stack([g.xy_of(n) for n in expected]), atol=1e-6)
        assert route(g, tuple(lonlat[start - 1]), tuple(lonlat[goal - 1])).node_ids == expected

    def test_polyline_is_consistent(self, wg, osm):
        r = route(wg, A_LONLAT, B_LONLAT)
        assert r.length_m == pytest.approx(_cum(r.xy_m)[-1], abs=1e-6)
        assert r.xy_m.shape == r.lonlat_deg.shape == (len(r.node_ids), 2)
        real = [n for n in r.node_ids if n is not None]
        for a, b in itertools.pairwise(real):
            assert wg.graph.has_edge(a, b)
        assert r.start_snap_m < 30 and r.goal_snap_m < 30
        x, y = wg.geo.to_local(r.lonlat_deg[:, 0], r.lonlat_deg[:, 1])
        np.testing.assert_allclose(np.stack([x, y], -1), r.xy_m, atol=1e-3)
        way_ids = {w.id for w in osm.ways}
        assert r.way_ids and set(r.way_ids) <= way_ids and len(set(r.way_ids)) == len(r.way_ids)

    def test_geojson(self, wg):
        r = route(wg, A_LONLAT, B_LONLAT)
        gj = json.loads(json.dumps(r.to_geojson()))  # plain JSON
        assert gj["type"] == "FeatureCollection" and len(gj["features"]) == 1
        f = gj["features"][0]
        assert f["type"] == "Feature" and f["geometry"]["type"] == "LineString"
        coords = np.array(f["geometry"]["coordinates"])
        assert coords.shape == (len(r.xy_m), 2)
        lon, lat = coords[:, 0], coords[:, 1]  # RFC 7946: [lon, lat]
        assert np.all((24.9 < lon) & (lon < 25.0)) and np.all((60.1 < lat) & (lat < 60.2))
        assert np.allclose(coords[0], A_LONLAT, atol=3e-4) and np.allclose(coords[-1], B_LONLAT, atol=3e-4)
        props = f["properties"]
        assert props["length_m"] == pytest.approx(r.length_m)
        assert props["utm_crs"] == "EPSG:32635"
        assert props["osm_way_ids"] == list(r.way_ids)
        assert "crs" not in gj  # RFC 7946 removed it
        lo0, la0, lo1, la1 = gj["bbox"]
        assert lo0 <= lon.min() and lon.max() <= lo1 and la0 <= lat.min() and lat.max() <= la1

    def test_zero_length_route(self, wg):
        r = route(wg, A_LONLAT, A_LONLAT)
        assert r.length_m == pytest.approx(0.0, abs=1e-9)
        assert len(r.xy_m) == 1
        assert len(r.to_geojson()["features"][0]["geometry"]["coordinates"]) == 2
        np.testing.assert_allclose(densify(r), r.xy_m)

    def test_exception_goal_off_graph(self, wg):
        with pytest.raises(SnapError, match="goal is .* m from the nearest walkable way"):
            route(wg, A_LONLAT, (24.90, 60.17))  # ~2 km west of the extract
        with pytest.raises(SnapError, match="start"):
            route(wg, (24.90, 60.17), B_LONLAT)

    def test_exception_snap_limit_is_configurable(self, wg):
        with pytest.raises(SnapError, match="max_snap_m = 0.5"):
            route(wg, A_LONLAT, B_LONLAT, max_snap_m=0.5)  # A is ~8 m off its footway

    def test_exception_lat_lon_swapped(self, wg):
        with pytest.raises(SnapError, match=r"pass \(lon, lat\), not \(lat, lon\)"):
            route(wg, (A_LONLAT[1], A_LONLAT[0]), B_LONLAT)

    @pytest.mark.parametrize("bad", [(200.0, 60.0), (24.9, 95.0), (float("nan"), 60.17), (24.9,), "24.9,60.1"])
    def test_exception_invalid_point(self, wg, bad):
        with pytest.raises(ValueError, match="start"):
            route(wg, bad, B_LONLAT)

    def test_exception_invalid_local_point(self, wg):
        with pytest.raises(ValueError, match="goal must be a finite"):
            route_local(wg, wg.node_xy_m[0], np.array([np.nan, 0.0]))

    def test_exception_no_route(self, osm):
        g = build_walk_graph(osm, config=GlobalPlannerConfig(keep_largest_component=False))
        comps = sorted(nx.connected_components(g.graph), key=len)
        small, big = next(iter(comps[0])), next(iter(comps[-1]))
        with pytest.raises(NoRouteError, match="disconnected"):
            route_local(g, g.xy_of(small), g.xy_of(big))

    def test_exception_empty_route(self, wg):
        with pytest.raises(ValueError, match="empty route"):
            Route((), np.zeros((0, 2)), np.zeros((0, 2)), 0.0, (), wg.geo)
        with pytest.raises(ValueError, match="node_ids"):
            Route((1,), np.zeros((2, 2)), np.zeros((2, 2)), 0.0, (), wg.geo)


class TestDensify:
    def test_helsinki_route(self, wg):
        r = route(wg, A_LONLAT, B_LONLAT)
        sg = densify(r, 10.0)
        gaps = np.linalg.norm(np.diff(sg, axis=0), axis=1)
        assert gaps.max() <= 10.0 + 1e-9 and gaps.min() > 0
        assert np.array_equal(sg[-1], r.goal_xy_m) and np.array_equal(sg[0], r.start_xy_m)
        assert len(sg) >= math.ceil(r.length_m / 10.0)
        assert max(_dist_to_polyline(p, r.xy_m) for p in sg) < 1e-6  # on the route
        assert _cum(sg)[-1] == pytest.approx(r.length_m, rel=0.02)  # corners kept: hardly any cut

    def test_keeps_corners(self):
        poly = np.array([[0.0, 0.0], [23.0, 0.0], [23.0, 17.0]])
        sg = densify(poly, 10.0)
        assert any(np.allclose(p, [23.0, 0.0]) for p in sg)
        assert len(sg) == 1 + 3 + 2

    @settings(max_examples=60, deadline=None)
    @given(
        pts=st.lists(st.tuples(st.floats(-100, 100), st.floats(-100, 100)), min_size=1, max_size=12),
        spacing=st.floats(0.5, 30.0),
    )
    def test_invariants(self, pts, spacing):
        poly = np.array(pts, float)
        sg = densify(poly, spacing)
        assert np.array_equal(sg[-1], poly[-1]) and np.array_equal(sg[0], poly[0])
        if len(sg) > 1:
            assert np.linalg.norm(np.diff(sg, axis=0), axis=1).max() <= spacing * (1 + 1e-9) + 1e-9
            assert max(_dist_to_polyline(p, poly) for p in sg) < 1e-6 * (1 + np.abs(poly).max())

    def test_exception(self):
        with pytest.raises(ValueError, match="non-empty"):
            densify(np.zeros((0, 2)))
        with pytest.raises(ValueError, match="spacing_m"):
            densify(np.zeros((2, 2)), 0.0)


def _walk(subgoals: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """True robot positions every ``step_m`` along the subgoal polyline, and their arc lengths."""
    s = _cum(subgoals)
    st_ = np.append(np.arange(0.0, s[-1], step_m), s[-1])
    return np.stack([np.interp(st_, s, subgoals[:, 0]), np.interp(st_, s, subgoals[:, 1])], -1), st_


class TestSubgoalTracker:
    def test_known_values(self):
        tr = SubgoalTracker(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]))
        assert tr.update(np.array([0.0, 0.0])) == 1
        assert tr.update(np.array([5.0, 0.0])) == 1  # 5 m before subgoal 1: keep it
        assert tr.update(np.array([6.0, 0.0])) == 2  # within lead_m = 4.5 m of its line
        assert tr.update(np.array([0.0, 0.0])) == 2  # never backwards
        assert not tr.arrived(np.array([15.0, 0.0])) and tr.arrived(np.array([19.0, 0.5]))

    def test_outlier_does_not_skip(self):
        tr = SubgoalTracker(np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]]))
        tr.update(np.array([0.0, 0.0]))
        assert tr.update(np.array([60.0, 0.0])) == 1  # a GPS jump far ahead passes nothing

    def test_noisy_gps_on_helsinki_route(self, wg):
        sg = densify(route(wg, A_LONLAT, B_LONLAT), 10.0)
        s_sub = _cum(sg)
        rng = np.random.default_rng(1234)
        for _ in range(3):
            tr = SubgoalTracker(sg)
            true_xy, s_true = _walk(sg, 0.1)  # 1 m/s at 10 Hz
            gps = true_xy + rng.normal(0.0, 1.5, true_xy.shape)
            idx = np.array([tr.update(p) for p in gps])
            assert np.all(np.diff(idx) >= 0)  # monotone
            ahead = (s_sub[idx] > s_true) | (idx == len(sg) - 1)
            assert ahead.all(), f"selected a subgoal behind the robot at steps {np.nonzero(~ahead)[0][:5]}"
            assert idx[-1] == len(sg) - 1
            # ...and never far ahead: at most one spacing past two noise margins (the second at corners).
            assert (s_sub[idx] - s_true).max() < 10.0 + 2 * 4.5 + 4 * math.sqrt(2) * 1.5

    @settings(max_examples=50, deadline=None)
    @given(
        turns=st.lists(st.floats(-1.9, 1.9), min_size=1, max_size=8),
        lengths=st.lists(st.floats(3.0, 25.0), min_size=2, max_size=9),
        seed=st.integers(0, 2**32 - 1),
        adversarial=st.booleans(),
    )
    def test_bounded_noise_never_selects_behind(self, turns, lengths, seed, adversarial):
        # Guarantee: with |GPS error| < lead_m, a passed subgoal is never selected (corners up to ~110°).
        n = min(len(turns) + 1, len(lengths))
        heading = np.concatenate([[0.0], np.cumsum(turns[: n - 1])])
        steps = np.stack([np.cos(heading), np.sin(heading)], -1) * np.array(lengths[:n])[:, None]
        sg = densify(np.vstack([[0.0, 0.0], np.cumsum(steps, 0)]), 10.0)
        cfg = GlobalPlannerConfig()
        tr = SubgoalTracker(sg, cfg)
        true_xy, s_true = _walk(sg, 0.5)
        rng = np.random.default_rng(seed)
        if adversarial:  # always pull the fix backwards along the route direction
            s_sub = _cum(sg)
            seg = np.clip(np.searchsorted(s_sub, s_true, side="right") - 1, 0, len(sg) - 2)
            d = sg[seg + 1] - sg[seg]
            noise = -0.95 * cfg.lead_m * d / np.linalg.norm(d, axis=1, keepdims=True)
        else:
            ang = rng.uniform(0, 2 * np.pi, len(true_xy))
            noise = (
                0.95
                * cfg.lead_m
                * np.sqrt(rng.uniform(0, 1, len(true_xy)))[:, None]
                * np.stack([np.cos(ang), np.sin(ang)], -1)
            )
        idx = np.array([tr.update(p) for p in true_xy + noise])
        s_sub = _cum(sg)
        assert np.all(np.diff(idx) >= 0)
        assert np.all((s_sub[idx] > s_true - 1e-9) | (idx == len(sg) - 1))

    def test_exception(self):
        with pytest.raises(ValueError, match="M >= 1"):
            SubgoalTracker(np.zeros((0, 2)))
        with pytest.raises(ValueError, match="consecutive"):
            SubgoalTracker(np.array([[0.0, 0.0], [0.0, 0.0]]))
        with pytest.raises(ValueError, match="finite"):
            SubgoalTracker(np.array([[0.0, 0.0], [1.0, 0.0]])).update(np.array([np.nan, 0.0]))


class TestCarrot:
    def test_known_values(self):
        np.testing.assert_allclose(carrot(np.zeros(2), 0.0, np.array([3.0, 4.0])), [3.0, 4.0])  # inside: itself
        np.testing.assert_allclose(carrot(np.zeros(2), 0.0, np.array([30.0, 40.0])), [3.6, 4.8])  # on the circle
        np.testing.assert_allclose(
            carrot(np.array([1.0, 1.0]), np.pi / 2, np.array([1.0, 11.0])), [6.0, 0.0], atol=1e-12
        )
        np.testing.assert_allclose(carrot(np.zeros(2), np.pi / 2, np.array([10.0, 0.0])), [0.0, -6.0], atol=1e-12)

    @settings(max_examples=200, deadline=None)
    @given(
        robot=st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)),
        yaw=st.floats(-10, 10),
        goal=st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)),
        radius=st.floats(0.5, 20.0),
    )
    def test_invariants(self, robot, yaw, goal, radius):
        r, g = np.array(robot), np.array(goal)
        c = carrot(r, yaw, g, radius)
        assert np.linalg.norm(c) <= radius * (1 + 1e-12)
        rel = g - r
        world = np.array([math.cos(yaw) * c[0] - math.sin(yaw) * c[1], math.sin(yaw) * c[0] + math.cos(yaw) * c[1]])
        if np.linalg.norm(rel) <= radius:
            np.testing.assert_allclose(world, rel, atol=1e-9 * (1 + np.abs(rel).max()))
        else:  # same direction, on the circle
            assert np.linalg.norm(c) == pytest.approx(radius)
            np.testing.assert_allclose(world / radius, rel / np.linalg.norm(rel), atol=1e-9)

    def test_exception(self):
        with pytest.raises(ValueError, match="radius_m"):
            carrot(np.zeros(2), 0.0, np.ones(2), 0.0)
        with pytest.raises(ValueError, match="finite"):
            carrot(np.zeros(2), float("nan"), np.ones(2))
