"""Expert demonstrations: optimal paths under the hidden cost, smoothing, timing and route sampling.

The worlds come from ``conftest.py`` (a 60 × 40 m street and a 240 × 140 m district), so these
tests do not depend on the OSM world builder.
"""

from __future__ import annotations

import dataclasses
import math

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from creste_lab.polyline import hausdorff_m, polyline_length_m, resample_polyline
from creste_lab.sim.expert import (
    ExpertPath,
    path_true_cost,
    plan_expert_path,
    sample_route,
    smooth_path,
    time_parametrise,
)
from creste_lab.sim.scene import Terrain, World


def _terrain_along(world: World, path: ExpertPath) -> np.ndarray:
    return world.terrain[path.cells_ij[:, 0], path.cells_ij[:, 1]]


def _yaw_steps(xy: np.ndarray) -> np.ndarray:
    d = np.diff(xy, axis=0)
    return np.abs(np.diff(np.unwrap(np.arctan2(d[:, 1], d[:, 0]))))


def _with_cost(world: World, cost: np.ndarray) -> World:
    return dataclasses.replace(world, cost=cost.astype(np.float32))


def _random_cost_world(world_from_terrain, seed: int, ny: int = 12, nx: int = 15) -> World:
    rng = np.random.default_rng(seed)
    cost = rng.uniform(0.5, 4.0, size=(ny, nx))
    cost[rng.random((ny, nx)) < 0.25] = np.inf
    cost[0, 0] = cost[-1, -1] = 1.0
    terrain = np.full((ny, nx), int(Terrain.SIDEWALK), np.uint8)
    return _with_cost(world_from_terrain(terrain, 0.5), cost)


def _networkx_distance(cost: np.ndarray, res: float, src: tuple[int, int], dst: tuple[int, int]) -> float:
    """Reference: the same 8-connected graph, built cell by cell, solved by networkx."""
    g = nx.Graph()
    ny, nx_ = cost.shape
    for iy in range(ny):
        for ix in range(nx_):
            if not math.isfinite(cost[iy, ix]):
                continue
            g.add_node((iy, ix))
            for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
                jy, jx = iy + dy, ix + dx
                if not (0 <= jy < ny and 0 <= jx < nx_) or not math.isfinite(cost[jy, jx]):
                    continue
                if dy and dx and not (math.isfinite(cost[iy + dy, ix]) and math.isfinite(cost[iy, ix + dx])):
                    continue  # no corner cutting between two lethal cells
                step = res * (math.sqrt(2.0) if dy and dx else 1.0)
                g.add_edge((iy, ix), (jy, jx), weight=0.5 * (cost[iy, ix] + cost[jy, jx]) * step)
    try:
        return nx.dijkstra_path_length(g, src, dst)
    except nx.NetworkXNoPath:
        return math.inf


# --------------------------------------------------------------------------------------------


class TestPlanExpertPath:
    def test_smoke(self, street_world):
        p = plan_expert_path(street_world, (5.0, 14.5), (50.0, 14.5))
        assert isinstance(p, ExpertPath)
        assert p.xy_m.shape[1] == 2 and p.cells_ij.shape == (len(p.xy_m) - 2, 2)
        np.testing.assert_array_equal(p.start_xy, [5.0, 14.5])
        np.testing.assert_array_equal(p.goal_xy, [50.0, 14.5])
        assert p.length_m == pytest.approx(polyline_length_m(p.xy_m))
        assert p.cost == pytest.approx(path_true_cost(street_world, p.xy_m))

    def test_known_values_straight_sidewalk(self, street_world):
        # Cell centres on one row of sidewalk (cost 1/m): the optimum is the straight row.
        p = plan_expert_path(street_world, (5.05, 14.55), (15.05, 14.55))
        assert p.length_m == pytest.approx(10.0)
        assert p.cost == pytest.approx(10.0)
        np.testing.assert_allclose(p.xy_m[:, 1], 14.55)

    def test_start_and_goal_in_one_cell(self, street_world):
        p = plan_expert_path(street_world, (5.01, 14.51), (5.08, 14.57))
        assert len(p.cells_ij) == 1 and len(p.xy_m) == 3
        assert p.length_m < 0.15 and p.cost == pytest.approx(p.length_m)

    def test_avoids_lethal_cells(self, street_world):
        p = plan_expert_path(street_world, (10.0, 14.5), (45.0, 38.0))
        assert np.all(np.isfinite(street_world.cost[p.cells_ij[:, 0], p.cells_ij[:, 1]]))
        lethal = {int(Terrain.ROAD), int(Terrain.CURB), int(Terrain.BUILDING)}
        assert not lethal & set(_terrain_along(street_world, p).tolist())
        assert math.isfinite(path_true_cost(street_world, p.xy_m))

    def test_uses_the_crosswalk(self, street_world):
        p = plan_expert_path(street_world, (10.0, 14.5), (10.0, 24.5))
        in_road_band = (p.cells_ij[:, 0] >= 160) & (p.cells_ij[:, 0] < 230)
        assert in_road_band.any()
        assert set(_terrain_along(street_world, p)[in_road_band].tolist()) == {int(Terrain.CROSSWALK)}
        assert int(Terrain.RAMP) in set(_terrain_along(street_world, p).tolist())  # through the curb ramps

    def test_prefers_crosswalk_over_a_drivable_road(self, street_variant):
        # Road merely expensive (10/m) and no curbs: crossing straight would be allowed but dearer.
        world = street_variant(road_cost=10.0, curbs=False)
        p = plan_expert_path(world, (25.0, 14.5), (25.0, 24.5))
        terr = _terrain_along(world, p)
        assert int(Terrain.ROAD) not in set(terr.tolist())
        assert int(Terrain.CROSSWALK) in set(terr.tolist())

    def test_prefers_sidewalk_over_grass(self, street_world, street_variant):
        start, goal = (6.5, 37.0), (25.0, 24.5)  # L-shaped sidewalk vs a diagonal across grass
        p = plan_expert_path(street_world, start, goal)
        on_grass = _terrain_along(street_world, p) == int(Terrain.GRASS)
        assert on_grass.mean() < 0.01
        # The same map with free grass cuts the corner: the planner follows the cost, not the class.
        cheap = plan_expert_path(street_variant(grass_cost=1.0), start, goal)
        assert (_terrain_along(street_world, cheap) == int(Terrain.GRASS)).mean() > 0.5
        assert cheap.length_m < p.length_m - 5.0

    @pytest.mark.parametrize("seed", range(6))
    def test_matches_networkx_reference(self, terrain_world, seed):
        world = _random_cost_world(terrain_world, seed)
        ny, nx_ = world.grid.shape
        start = world.grid.cell_to_world(np.array([0, 0]))
        goal = world.grid.cell_to_world(np.array([ny - 1, nx_ - 1]))
        ref = _networkx_distance(world.cost.astype(np.float64), world.grid.resolution_m, (0, 0), (ny - 1, nx_ - 1))
        if math.isinf(ref):
            with pytest.raises(ValueError, match="unreachable"):
                plan_expert_path(world, start, goal)
        else:
            p = plan_expert_path(world, start, goal)
            assert p.cost == pytest.approx(ref, rel=1e-5)  # float32 costs

    def test_coarse_to_fine_close_to_exact(self, street_world):
        exact = plan_expert_path(street_world, (3.0, 14.0), (55.0, 38.0))
        coarse = plan_expert_path(street_world, (3.0, 14.0), (55.0, 38.0), max_fine_cells=20_000)
        assert math.isfinite(path_true_cost(street_world, coarse.xy_m))
        assert exact.cost <= coarse.cost <= exact.cost * 1.01

    def test_window_grows_until_the_goal_is_reachable(self, street_world):
        # The crosswalk (x ≈ 30) is 20+ m outside a 2 m margin around start and goal.
        small = plan_expert_path(street_world, (5.0, 14.5), (5.0, 24.5), margin_m=2.0)
        big = plan_expert_path(street_world, (5.0, 14.5), (5.0, 24.5), margin_m=60.0)
        assert small.cost == pytest.approx(big.cost)

    def test_long_route_across_the_district(self, city_world):
        # Speed is measured in benchmarks/, not here; this checks a 200 m route plans and is sane.
        p = plan_expert_path(city_world, (5.0, 57.5), (200.0, 70.5))
        assert p.length_m > 195.0 and math.isfinite(p.cost)

    def test_exception_start_on_lethal(self, street_world):
        with pytest.raises(ValueError, match=r"start_xy .* lethal cell .*BUILDING"):
            plan_expert_path(street_world, (45.0, 30.0), (10.0, 14.5))

    def test_exception_goal_on_curb(self, street_world):
        with pytest.raises(ValueError, match=r"goal_xy .* lethal cell .*CURB"):
            plan_expert_path(street_world, (10.0, 14.5), (10.0, 15.85))

    def test_exception_goal_outside(self, street_world):
        with pytest.raises(ValueError, match=r"goal_xy .* outside the world raster"):
            plan_expert_path(street_world, (10.0, 14.5), (70.0, 14.5))

    def test_exception_unreachable(self, street_world):
        cost = street_world.cost.copy()
        cost[40:80, 430:470] = np.inf  # a sealed lethal box in the southern grass ...
        cost[50:70, 440:460] = 3.0  # ... with a pocket of grass inside
        world = _with_cost(street_world, cost)
        with pytest.raises(ValueError, match="unreachable"):
            plan_expert_path(world, (10.0, 14.5), (45.0, 6.0))

    def test_exception_too_far_apart(self, street_world):
        with pytest.raises(ValueError, match="max_window_m"):
            plan_expert_path(street_world, (1.0, 14.5), (59.0, 14.5), max_window_m=30.0)

    def test_exception_malformed_point(self, street_world):
        with pytest.raises(ValueError, match="finite"):
            plan_expert_path(street_world, (np.nan, 1.0), (10.0, 14.5))


class TestPathTrueCost:
    def test_known_values(self, street_world):
        assert path_true_cost(street_world, np.array([[1.0, 14.5], [3.0, 14.5]])) == pytest.approx(2.0)
        # half a metre of grass (3/m) then half a metre of sidewalk (1/m)
        assert path_true_cost(street_world, np.array([[5.0, 12.5], [5.0, 13.5]])) == pytest.approx(2.0)
        # a diagonal through uniform sidewalk
        assert path_true_cost(street_world, np.array([[1.03, 13.2], [2.51, 15.1]])) == pytest.approx(
            math.hypot(1.48, 1.9)
        )
        assert path_true_cost(street_world, np.array([[4.0, 14.0]])) == 0.0

    def test_lethal_and_outside_are_infinite(self, street_world):
        assert path_true_cost(street_world, np.array([[10.0, 14.5], [10.0, 24.5]])) == math.inf  # across the road
        assert path_true_cost(street_world, np.array([[59.0, 14.5], [61.0, 14.5]])) == math.inf

    @settings(max_examples=40, deadline=None)
    @given(
        st.lists(st.tuples(st.floats(0.5, 59.5), st.floats(0.5, 12.5)), min_size=2, max_size=6),
        st.floats(0.05, 0.95),
    )
    def test_invariants(self, street_world, pts, frac):
        world = street_world
        xy = np.array(pts)
        c = path_true_cost(world, xy)
        assert c == pytest.approx(path_true_cost(world, xy[::-1]), rel=1e-9, abs=1e-9)  # direction-free
        mid = xy[0] + frac * (xy[1] - xy[0])
        split = np.concatenate([xy[:1], mid[None], xy[1:]])
        assert path_true_cost(world, split) == pytest.approx(c, rel=1e-9, abs=1e-9)  # additive
        assert c >= 2.0 * polyline_length_m(xy) - 1e-9  # grass/dirt only, both ≥ 2/m

    def test_exception(self, street_world):
        with pytest.raises(ValueError, match=r"\(K, 2\)"):
            path_true_cost(street_world, np.zeros((3, 3)))


class TestHausdorff:
    def test_known_values(self):
        a = np.array([[0.0, 0.0], [10.0, 0.0]])
        assert hausdorff_m(a, a + [0.0, 1.5]) == pytest.approx(1.5, abs=0.02)
        assert hausdorff_m(a, np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]])) == pytest.approx(0.0, abs=1e-9)
        # a detour: the peak of the tent is 3 m from the straight segment
        tent = np.array([[0.0, 0.0], [5.0, 3.0], [10.0, 0.0]])
        assert hausdorff_m(a, tent) == pytest.approx(3.0, abs=0.02)
        assert hausdorff_m(np.array([[2.0, 2.0]]), a) == pytest.approx(math.hypot(8.0, 2.0), abs=0.02)

    @settings(max_examples=30, deadline=None)
    @given(st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=1, max_size=5),
           st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), min_size=1, max_size=5))  # fmt: skip
    def test_invariants(self, a, b):
        a, b = np.array(a), np.array(b)
        d = hausdorff_m(a, b)
        assert d == pytest.approx(hausdorff_m(b, a), abs=1e-9)
        assert d >= 0 and hausdorff_m(a, a) == pytest.approx(0.0, abs=1e-9)
        # never below the distance of any vertex to the other curve's vertices minus the densification
        assert d <= max(np.linalg.norm(a[:, None] - b[None], axis=-1).max(), 0.0) + 1e-9

    def test_exception(self):
        with pytest.raises(ValueError):
            hausdorff_m(np.zeros((2, 3)), np.zeros((2, 2)))


class TestSmoothPath:
    ROUTES = (((10.0, 14.5), (10.0, 24.5)), ((6.5, 37.0), (55.0, 14.0)), ((3.0, 3.0), (58.0, 38.0)))

    @pytest.mark.parametrize("start,goal", ROUTES)
    def test_invariants_on_the_street(self, street_world, start, goal):
        raw = plan_expert_path(street_world, start, goal)
        smooth = smooth_path(raw.xy_m, world=street_world, spacing_m=0.1)
        np.testing.assert_array_equal(smooth[0], raw.xy_m[0])
        np.testing.assert_array_equal(smooth[-1], raw.xy_m[-1])
        steps = np.linalg.norm(np.diff(smooth, axis=0), axis=1)
        np.testing.assert_allclose(steps[:-1], 0.1, rtol=2e-3)  # chords of arc-length steps
        assert 0 < steps[-1] <= 0.1 + 1e-9
        cost = path_true_cost(street_world, smooth)
        assert math.isfinite(cost), "smoothed path touches a lethal cell"
        assert raw.cost * 0.9 <= cost <= raw.cost * 1.03
        assert _yaw_steps(smooth).max() < 0.15, "heading turns more than 0.15 rad per 0.1 m"
        assert hausdorff_m(smooth, raw.xy_m) < 1.0

    @pytest.mark.parametrize("start,goal", ROUTES)
    def test_inflated_operator_like_cost(self, street_variant, start, goal):
        # Lethal inflation and soft cost bands around curbs and buildings, as in the real operator cost.
        world = street_variant(inflated=True)
        raw = plan_expert_path(world, start, goal)
        smooth = smooth_path(raw.xy_m, world=world)
        cost = path_true_cost(world, smooth)
        assert math.isfinite(cost) and cost <= raw.cost * 1.03
        assert _yaw_steps(smooth).max() < 0.15

    def test_long_route_in_the_city(self, city_world):
        raw = plan_expert_path(city_world, (78.5, 5.0), (168.5, 135.0))
        smooth = smooth_path(raw.xy_m, world=city_world)
        cost = path_true_cost(city_world, smooth)
        assert math.isfinite(cost) and cost <= raw.cost * 1.03
        assert _yaw_steps(smooth).max() < 0.15

    def test_smooths_a_staircase_without_a_world(self):
        stairs = np.array([[0.1 * ((k + 1) // 2), 0.1 * (k // 2)] for k in range(200)])  # 45° in 0.1 m steps
        smooth = smooth_path(stairs)
        assert _yaw_steps(stairs).max() == pytest.approx(math.pi / 2)
        assert _yaw_steps(smooth[20:-20]).max() < 0.01
        assert polyline_length_m(smooth) < polyline_length_m(stairs)

    def test_short_input_is_resampled(self):
        out = smooth_path(np.array([[0.0, 0.0], [0.25, 0.0]]))
        np.testing.assert_allclose(out, [[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.25, 0.0]])

    def test_exception(self, street_world):
        with pytest.raises(ValueError, match="spacing_m"):
            smooth_path(np.array([[0.0, 0.0], [1.0, 0.0]]), spacing_m=0.0)
        with pytest.raises(ValueError, match="lethal"):
            smooth_path(np.array([[10.0, 14.5], [10.0, 24.5]]), world=street_world)


class TestTimeParametrise:
    def test_known_values_straight(self):
        xy = np.array([[0.0, 0.0], [10.0, 0.0]])
        t, poses = time_parametrise(xy, speed_mps=1.0, rate_hz=10.0, accel_mps2=0.5)
        # 2 s to accelerate (1 m), 8 s cruise, 2 s to stop (1 m): 12 s.
        assert len(t) == 121
        np.testing.assert_array_equal(t, np.arange(121) / 10.0)
        np.testing.assert_array_equal(poses[0], [0.0, 0.0, 0.0])
        np.testing.assert_array_equal(poses[-1, :2], [10.0, 0.0])
        assert poses[20, 0] == pytest.approx(1.0) and poses[100, 0] == pytest.approx(9.0)
        np.testing.assert_allclose(poses[:, 2], 0.0)

    @pytest.mark.parametrize("speed,rate", [(1.0, 10.0), (1.5, 20.0), (0.7, 5.0)])
    def test_invariants_on_a_smoothed_route(self, street_world, speed, rate):
        raw = plan_expert_path(street_world, (10.0, 14.5), (10.0, 24.5))
        xy = smooth_path(raw.xy_m, world=street_world)
        t, poses = time_parametrise(xy, speed_mps=speed, rate_hz=rate, accel_mps2=0.5)
        np.testing.assert_array_equal(t, np.arange(len(t)) / rate)
        np.testing.assert_array_equal(poses[-1, :2], xy[-1])
        np.testing.assert_array_equal(poses[0, :2], xy[0])
        v = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) * rate
        assert v.max() <= speed + 1e-6
        assert np.median(v) == pytest.approx(speed, rel=0.02)  # mostly cruising
        assert np.abs(np.diff(v)).max() * rate <= 0.5 + 0.05  # acceleration bounded (chords on curves aside)
        assert v[0] < speed and v[-1] < speed  # smooth start and stop
        yaw_rate = np.abs(np.diff(np.unwrap(poses[:, 2]))) * rate
        assert yaw_rate.max() < 2.5 * speed  # 0.2 rad per 0.1 m at most

    def test_short_path_is_triangular(self):
        _t, poses = time_parametrise(np.array([[0.0, 0.0], [0.0, 0.5]]), speed_mps=1.0, accel_mps2=0.5)
        v = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) * 10.0
        assert v.max() < 0.55  # peak √(a·L) = 0.5 m/s
        np.testing.assert_allclose(poses[:, 2], math.pi / 2)

    def test_exception(self):
        with pytest.raises(ValueError, match="zero length"):
            time_parametrise(np.array([[1.0, 1.0], [1.0, 1.0]]))
        with pytest.raises(ValueError, match="rate_hz"):
            time_parametrise(np.array([[0.0, 0.0], [1.0, 0.0]]), rate_hz=0.0)
        with pytest.raises(ValueError, match="at least 2"):
            time_parametrise(np.array([[0.0, 0.0]]))


class TestSampleRoute:
    def test_deterministic_by_seed(self, street_world):
        a = sample_route(street_world, np.random.default_rng(7), length_m=(20.0, 50.0))
        b = sample_route(street_world, np.random.default_rng(7), length_m=(20.0, 50.0))
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        others = [sample_route(street_world, np.random.default_rng(s), length_m=(20.0, 50.0)) for s in (8, 9, 10)]
        assert any(not (np.array_equal(a[0], o[0]) and np.array_equal(a[1], o[1])) for o in others)

    @pytest.mark.parametrize("seed", range(4))
    def test_length_classes_and_crossing(self, street_world, seed):
        lo, hi = 20.0, 50.0
        start, goal = sample_route(street_world, np.random.default_rng(seed), length_m=(lo, hi), prefer_crossing=True)
        allowed = {int(Terrain.SIDEWALK), int(Terrain.FOOTWAY), int(Terrain.CROSSWALK)}
        for p in (start, goal):
            assert int(street_world.sample("terrain", p[None], fill=0)[0]) in allowed
        path = plan_expert_path(street_world, start, goal)
        assert lo <= path.length_m <= hi
        assert int(Terrain.CROSSWALK) in set(_terrain_along(street_world, path).tolist())

    def test_long_routes_in_the_city(self, city_world):
        start, goal = sample_route(city_world, np.random.default_rng(0), length_m=(150.0, 220.0))
        assert 150.0 <= plan_expert_path(city_world, start, goal).length_m <= 220.0

    def test_without_footways_uses_cells(self, street_world):
        world = dataclasses.replace(street_world, footways=())
        start, goal = sample_route(world, np.random.default_rng(1), length_m=(10.0, 30.0), on=(Terrain.SIDEWALK,))
        assert street_world.sample("terrain", np.stack([start, goal]), fill=0).tolist() == [int(Terrain.SIDEWALK)] * 2

    def test_exception(self, street_world):
        with pytest.raises(ValueError, match="no route"):
            sample_route(street_world, np.random.default_rng(0), length_m=(300.0, 400.0), max_tries=3)
        with pytest.raises(ValueError, match="length_m"):
            sample_route(street_world, np.random.default_rng(0), length_m=(50.0, 20.0))
        with pytest.raises(ValueError, match="no finite-cost cell"):
            sample_route(street_world, np.random.default_rng(0), on=(Terrain.PARKED_CAR,))


def test_resample_polyline_keeps_the_curve():
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    out = resample_polyline(xy, 0.3)
    assert polyline_length_m(out) == pytest.approx(2.0, abs=0.1)  # the corner is cut by one chord
    on_input = [min(abs(p[1]) if p[0] <= 1.0 else 1.0, abs(p[0] - 1.0)) for p in out]
    np.testing.assert_allclose(on_input, 0.0, atol=1e-12)
    np.testing.assert_array_equal(out[[0, -1]], xy[[0, -1]])
