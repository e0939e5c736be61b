"""Tests of the local arc planner: closed-form arcs, scoring on a cost map, feasibility, choice."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from creste_lab.geometry import BevGrid
from creste_lab.planning.arcs import (
    ArcPlannerConfig,
    ArcScores,
    ArcSet,
    choose_arc,
    make_arcs,
    score_arcs,
    score_arcs_reference,
)

GRID = BevGrid.centred(128, 128, 0.2)  # the lab preset's grid: ±12.8 m at 0.2 m
CARROT_AHEAD = np.array([6.0, 0.0])


@pytest.fixture(scope="module")
def arcs() -> ArcSet:
    return make_arcs()


def _set_cell(m: np.ndarray, xy, value) -> None:
    (r, c), inside = GRID.world_to_index(np.asarray(xy, float))
    assert inside
    m[r, c] = value


class TestArcSet:
    def test_shapes(self, arcs):
        assert len(arcs) == 31
        assert arcs.poses.shape == (31, 30, 3) and arcs.s_m.shape == (31, 30)
        assert arcs.curvature_m_inv[arcs.straight_index] == 0.0
        np.testing.assert_array_equal(arcs.curvature_m_inv, -arcs.curvature_m_inv[::-1])  # symmetric fan
        assert arcs.curvature_m_inv.max() == pytest.approx(1.5)
        np.testing.assert_allclose(arcs.s_m[:, -1], arcs.length_m)  # the end is sampled, the start is not
        assert np.all(arcs.s_m[:, 0] > 0)

    def test_lengths_capped_at_quarter_turn(self, arcs):
        assert arcs.length_m.max() == pytest.approx(6.0)
        turn = np.abs(arcs.curvature_m_inv * arcs.length_m)
        assert np.all(turn <= math.pi / 2 + 1e-12)

    def test_known_values_endpoint(self, arcs):
        for k, L, end in zip(arcs.curvature_m_inv, arcs.length_m, arcs.end_poses):
            if k == 0:
                expected = [L, 0.0, 0.0]
            else:
                expected = [math.sin(k * L) / k, (1 - math.cos(k * L)) / k, k * L]
            np.testing.assert_allclose(end, expected, atol=1e-12)

    def test_left_is_positive_curvature(self, arcs):
        assert np.all(arcs.end_poses[arcs.curvature_m_inv > 0, 1] > 0)
        assert np.all(arcs.end_poses[arcs.curvature_m_inv < 0, 1] < 0)

    @settings(max_examples=200, deadline=None)
    @given(k=st.floats(-5, 5), s=st.floats(0, 10))
    def test_pose_matches_unicycle_integration(self, k, s):
        # Integrate dx = cos θ ds, dy = sin θ ds, dθ = κ ds (the reference's getControls) with RK-exact steps.
        n = 2000
        th = k * s * (np.arange(n) + 0.5) / n
        x, y = np.sum(np.cos(th)) * s / n, np.sum(np.sin(th)) * s / n
        pose = ArcSet.pose_at(np.array(k), np.array(s))
        np.testing.assert_allclose(pose, [x, y, k * s], atol=1e-5 * (1 + s * s * (1 + k * k)))

    def test_smooth_through_zero_curvature(self):
        small = ArcSet.pose_at(np.array([1e-9, -1e-9, 0.0]), np.array(6.0))
        np.testing.assert_allclose(small, [[6.0, 0.0, 0.0]] * 3, atol=1e-7)  # y = κs²/2 = 1.8e-8
        assert np.all(np.isfinite(ArcSet.pose_at(np.array(0.0), np.linspace(0, 10, 5))))

    def test_config_exceptions(self):
        with pytest.raises(ValueError, match="discount"):
            ArcPlannerConfig(discount=1.5)
        with pytest.raises(ValueError, match="num_arcs"):
            ArcPlannerConfig(num_arcs=0)
        with pytest.raises(ValueError, match="unknown_cost"):
            ArcPlannerConfig(unknown_cost=2.0)


class TestScoreArcs:
    def test_smoke_shapes(self, arcs):
        s = score_arcs(np.zeros(GRID.shape), arcs, GRID, CARROT_AHEAD)
        assert isinstance(s, ArcScores)
        for a in (s.total, s.path_cost, s.goal_cost, s.feasible):
            assert a.shape == (31,)
        assert s.feasible.all() and np.all(s.path_cost == 0)

    def test_uniform_map_goes_to_the_carrot(self, arcs):
        cost = np.full(GRID.shape, 0.3)
        assert arcs.curvature_m_inv[choose_arc(score_arcs(cost, arcs, GRID, CARROT_AHEAD))] == 0.0
        left = choose_arc(score_arcs(cost, arcs, GRID, np.array([3.0, 3.0])))
        right = choose_arc(score_arcs(cost, arcs, GRID, np.array([3.0, -3.0])))
        assert arcs.curvature_m_inv[left] > 0 > arcs.curvature_m_inv[right]
        assert arcs.curvature_m_inv[left] == -arcs.curvature_m_inv[right]  # mirror symmetry

    def test_prefers_cheap_detour_over_costly_straight(self, arcs):
        # A costly strip (1.0) straight ahead on cheap ground (0.1), the carrot at its far end.
        cost = np.full(GRID.shape, 0.1)
        xy = GRID.cell_centres()
        strip = (xy[..., 0] > 1.0) & (xy[..., 0] < 7.0) & (np.abs(xy[..., 1]) < 0.8)
        cost[strip] = 1.0
        s = score_arcs(cost, arcs, GRID, CARROT_AHEAD)
        best = choose_arc(s)
        straight = arcs.straight_index
        assert best != straight and s.feasible.all()
        assert s.path_cost[best] < s.path_cost[straight] - 0.5
        assert s.goal_cost[best] > s.goal_cost[straight]  # it gives up some progress for it
        r, c = np.floor(GRID.world_to_cell(arcs.xy_m[best])).astype(int).T
        assert not strip[r, c].any()  # the chosen arc never touches the strip
        # Weighting progress enough makes the straight arc worth its cost again ...
        assert choose_arc(score_arcs(cost, arcs, GRID, CARROT_AHEAD, goal_weight=1.0)) == straight
        # ... and without the strip it is the choice anyway.
        assert choose_arc(score_arcs(np.full(GRID.shape, 0.1), arcs, GRID, CARROT_AHEAD)) == straight

    def test_lethal_cell_on_arc_makes_it_infeasible(self, arcs):
        lethal = np.zeros(GRID.shape, bool)
        _set_cell(lethal, arcs.xy_m[arcs.straight_index, 14], True)
        s = score_arcs(np.zeros(GRID.shape), arcs, GRID, CARROT_AHEAD, lethal=lethal)
        assert not s.feasible[arcs.straight_index] and s.total[arcs.straight_index] == np.inf
        assert s.feasible[0] and s.feasible[-1]  # the tightest arcs stay well away
        assert choose_arc(s) != arcs.straight_index

    def test_footprint_radius(self, arcs):
        # A lethal cell whose edge is 0.2 m beside the straight arc: hit by a 0.36 m footprint, not by 0.15 m.
        lethal = np.zeros(GRID.shape, bool)
        _set_cell(lethal, (3.05, -0.35), True)  # cell spans y ∈ (−0.4, −0.2]: its edge is 0.2 m from y = 0
        i = arcs.straight_index
        assert not score_arcs(np.zeros(GRID.shape), arcs, GRID, CARROT_AHEAD, lethal=lethal).feasible[i]
        assert score_arcs(
            np.zeros(GRID.shape), arcs, GRID, CARROT_AHEAD, lethal=lethal, footprint_radius_m=0.15
        ).feasible[i]

    def test_all_infeasible_gives_none(self, arcs):
        lethal = np.zeros(GRID.shape, bool)
        _set_cell(lethal, (0.1, 0.0), True)  # under the robot
        s = score_arcs(np.zeros(GRID.shape), arcs, GRID, CARROT_AHEAD, lethal=lethal)
        assert not s.feasible.any() and choose_arc(s) is None and s.best is None

    def test_bilinear_is_exact_on_a_linear_field(self, arcs):
        xy = GRID.cell_centres()
        cost = np.clip(0.5 + 0.03 * xy[..., 0] - 0.02 * xy[..., 1], 0, 1)
        s = score_arcs(cost, arcs, GRID, CARROT_AHEAD, discount=1.0)
        p = arcs.xy_m
        expected = (0.5 + 0.03 * p[..., 0] - 0.02 * p[..., 1]).mean(1)
        np.testing.assert_allclose(s.path_cost, expected, atol=1e-12)

    def test_discount_and_normalisation(self, arcs):
        cost = np.full(GRID.shape, 0.4)
        s = score_arcs(cost, arcs, GRID, CARROT_AHEAD)
        np.testing.assert_allclose(s.path_cost, 0.4)  # a weighted mean of a constant
        raw = score_arcs(cost, arcs, GRID, CARROT_AHEAD, normalise=False)
        np.testing.assert_allclose(raw.path_cost, 0.4 * (0.95**arcs.s_m).sum(1))

    def test_outside_the_grid_reads_unknown_cost(self, arcs):
        small = BevGrid.centred(10, 10, 0.2)  # ±1 m: every arc leaves it
        s = score_arcs(np.zeros(small.shape), arcs, small, CARROT_AHEAD, unknown_cost=1.0, discount=1.0)
        inside = small.contains(arcs.xy_m)
        np.testing.assert_allclose(s.path_cost, 1.0 - inside.mean(1))

    def test_goal_cost(self, arcs):
        s = score_arcs(np.zeros(GRID.shape), arcs, GRID, np.array([2.0, 1.0]), goal_weight=0.5)
        np.testing.assert_allclose(s.goal_cost, 0.5 * np.linalg.norm(arcs.end_poses[:, :2] - [2.0, 1.0], axis=1))

    def test_a_config_sets_the_weights_and_a_keyword_overrides_it(self, arcs):
        cost = np.random.default_rng(3).uniform(0, 1, GRID.shape)
        cfg = ArcPlannerConfig(discount=0.8, goal_weight=0.5, unknown_cost=0.2)
        by_config = score_arcs(cost, arcs, GRID, CARROT_AHEAD, config=cfg)
        by_hand = score_arcs(cost, arcs, GRID, CARROT_AHEAD, discount=0.8, goal_weight=0.5, unknown_cost=0.2)
        np.testing.assert_array_equal(by_config.total, by_hand.total)
        assert not np.allclose(by_config.total, score_arcs(cost, arcs, GRID, CARROT_AHEAD).total)
        over = score_arcs(cost, arcs, GRID, CARROT_AHEAD, config=cfg, goal_weight=0.0)
        np.testing.assert_array_equal(over.goal_cost, 0.0)
        np.testing.assert_allclose(score_arcs_reference(cost, arcs, GRID, CARROT_AHEAD, config=cfg).total, by_config.total,
                                   rtol=1e-9, atol=1e-12)  # fmt: skip

    @pytest.mark.parametrize(
        ("grid", "radius", "density"),
        [
            (GRID, 0.36, 0.002),
            (GRID, 0.36, 0.03),
            (BevGrid.centred(64, 64, 0.4), 1.0, 0.01),
            (BevGrid(40, 64, 0.25, 8.0, 8.0), 0.0, 0.05),
        ],
    )
    def test_matches_reference(self, arcs, grid, radius, density):
        rng = np.random.default_rng(3)
        for _ in range(3):
            cost = rng.random(grid.shape)
            lethal = rng.random(grid.shape) < density
            carrot = rng.uniform(-6, 6, 2)
            kw = {"lethal": lethal, "footprint_radius_m": radius, "discount": 0.9, "goal_weight": 0.2}
            fast, ref = score_arcs(cost, arcs, grid, carrot, **kw), score_arcs_reference(cost, arcs, grid, carrot, **kw)
            np.testing.assert_array_equal(fast.feasible, ref.feasible)
            np.testing.assert_allclose(fast.path_cost, ref.path_cost, atol=1e-12)
            np.testing.assert_allclose(fast.goal_cost, ref.goal_cost, atol=1e-12)
            np.testing.assert_allclose(fast.total, ref.total, atol=1e-12)
            assert choose_arc(fast) == choose_arc(ref)

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"cost_map": np.zeros((64, 128))}, "shape"),
            ({"cost_map": np.full((128, 128), 1.5)}, r"\[0, 1\]"),
            ({"cost_map": np.full((128, 128), -0.1)}, r"\[0, 1\]"),
            ({"cost_map": np.full((128, 128), np.nan)}, r"\[0, 1\]"),
            ({"carrot_xy": np.array([np.inf, 0.0])}, "carrot"),
            ({"carrot_xy": np.zeros(3)}, "carrot"),
            ({"lethal": np.zeros((128, 128))}, "bool mask"),
            ({"lethal": np.zeros((10, 10), bool)}, "bool mask"),
            ({"discount": 0.0}, "discount"),
        ],
    )
    def test_exception(self, arcs, kwargs, match):
        args = {"cost_map": np.zeros(GRID.shape), "carrot_xy": CARROT_AHEAD}
        args.update(kwargs)
        cost_map, carrot = args.pop("cost_map"), args.pop("carrot_xy")
        with pytest.raises(ValueError, match=match):
            score_arcs(cost_map, arcs, GRID, carrot, **args)

    def test_exception_integer_cost(self, arcs):
        with pytest.raises(TypeError, match="float"):
            score_arcs(np.zeros(GRID.shape, np.uint8), arcs, GRID, CARROT_AHEAD)
