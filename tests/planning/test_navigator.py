"""The navigator: reward → cost, one planning step on hand-made maps, the stateful loop, the learned adapter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from creste_lab.geometry import BevGrid
from creste_lab.planning.arcs import make_arcs, score_arcs
from creste_lab.planning.navigator import (
    CostMap,
    CostSource,
    LearnedCost,
    Navigator,
    NavigatorConfig,
    NavObservation,
    RewardModel,
    TorchRewardModel,
    plan_step,
    resample_bev,
    reward_to_cost,
)
from creste_lab.planning.speed import next_speed

GRID = BevGrid.centred(64, 64, 0.2)  # ±6.4 m


def _free() -> CostMap:
    return CostMap(np.zeros(GRID.shape), np.zeros(GRID.shape, bool), GRID)


def _box(x0, x1, y0, y1) -> np.ndarray:
    xy = GRID.cell_centres()
    return (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)


class TestRewardToCost:
    def test_known_values(self):
        r = np.array([[2.0, 4.0], [6.0, 10.0]])
        np.testing.assert_allclose(reward_to_cost(r), [[1.0, 0.75], [0.5, 0.0]])
        valid = np.array([[True, True], [False, True]])
        np.testing.assert_allclose(reward_to_cost(r, valid), [[1.0, 0.75], [1.0, 0.0]])  # invalid = unknown = 1
        np.testing.assert_allclose(reward_to_cost(r, max_cost=244 / 255)[0, 0], 244 / 255)

    def test_invariant_to_affine_reward(self):
        r = np.random.default_rng(0).normal(size=(8, 8))
        np.testing.assert_allclose(reward_to_cost(r), reward_to_cost(3.0 * r + 7.0), atol=1e-6)
        assert np.all(reward_to_cost(np.full((3, 3), 5.0)) == 0.0)

    def test_exception(self):
        with pytest.raises(ValueError, match="reward"):
            reward_to_cost(np.zeros(3))
        with pytest.raises(ValueError, match="valid"):
            reward_to_cost(np.zeros((2, 2)), np.ones((3, 3), bool))


class TestCostMap:
    def test_validation(self):
        with pytest.raises(ValueError, match="shape"):
            CostMap(np.zeros((3, 3)), np.zeros(GRID.shape, bool), GRID)
        with pytest.raises(ValueError, match=r"\[0, 1\]"):
            CostMap(np.full(GRID.shape, 1.5), np.zeros(GRID.shape, bool), GRID)
        with pytest.raises(ValueError, match="bool"):
            CostMap(np.zeros(GRID.shape), np.zeros(GRID.shape), GRID)

    def test_resample_identity_and_fill(self):
        v = np.random.default_rng(1).random(GRID.shape)
        np.testing.assert_array_equal(resample_bev(v, GRID, GRID, -1.0), v)
        small = BevGrid.centred(8, 8, 0.2)
        out = resample_bev(np.ones(small.shape), small, GRID, 0.0)
        assert out.sum() == 64 and out[32, 32] == 1.0 and out[0, 0] == 0.0


class TestPlanStep:
    def test_straight_on_a_free_map(self):
        cmd = plan_step(_free(), np.array([6.0, 0.0]), 0.5)
        arcs = make_arcs()
        assert cmd.mode == "arc" and cmd.arc_index == arcs.straight_index and cmd.omega_rps == 0.0
        assert cmd.v_mps == pytest.approx(next_speed(6.0, 0.5))

    def test_turns_towards_the_carrot(self):
        left = plan_step(_free(), np.array([3.0, 3.0]), 0.5)
        right = plan_step(_free(), np.array([3.0, -3.0]), 0.5)
        assert left.curvature_m_inv > 0 and left.omega_rps > 0
        assert right.curvature_m_inv == pytest.approx(-left.curvature_m_inv)

    def test_angular_speed_limit(self):
        cfg = NavigatorConfig(max_angular_speed_rps=0.5)
        v = 1.0
        for _ in range(30):
            cmd = plan_step(_free(), np.array([0.5, 3.0]), v, config=cfg)
            assert abs(cmd.omega_rps) <= 0.5 + 1e-9
            v = cmd.v_mps
        assert v <= 0.5 / abs(cmd.curvature_m_inv) + 1e-9 and cmd.omega_rps == pytest.approx(cmd.curvature_m_inv * v)

    def test_prefers_cheap_detour_over_costly_straight(self):
        cost = np.where(_box(0.5, 6.4, -0.8, 0.8), 1.0, 0.0)  # a costly strip straight ahead
        cmd = plan_step(CostMap(cost, np.zeros(GRID.shape, bool), GRID), np.array([6.0, 0.0]), 0.5)
        assert cmd.mode == "arc" and cmd.curvature_m_inv != 0.0
        assert cmd.scores.path_cost[cmd.arc_index] < cmd.scores.path_cost[make_arcs().straight_index]

    def test_obstacle_ahead_is_avoided_and_arcs_are_truncated(self):
        lethal = _box(2.0, 2.4, -0.6, 0.6)  # a 1.2 m wide obstacle 2 m ahead
        cm = CostMap(np.zeros(GRID.shape), lethal, GRID)
        cmd = plan_step(cm, np.array([6.0, 0.0]), 0.5)
        sc = cmd.scores
        straight = make_arcs().straight_index
        # truncated: the straight arc is feasible up to the obstacle (minus the footprint radius), but loses
        assert sc.feasible[straight] and 1.2 <= sc.free_length_m[straight] <= 1.65
        assert cmd.arc_index != straight and sc.free_length_m[cmd.arc_index] > sc.free_length_m[straight]
        # without truncation (the paper's plain check) the straight arc is infeasible
        plain = plan_step(cm, np.array([6.0, 0.0]), 0.5, config=NavigatorConfig(truncate_at_lethal=False))
        assert not plain.scores.feasible[straight]

    def test_speed_stops_before_the_obstacle(self):
        lethal = _box(1.5, 6.4, -6.4, 6.4)  # a wall across the whole fan 1.5 m ahead
        cm = CostMap(np.zeros(GRID.shape), lethal, GRID)
        v, x = 1.0, 0.0
        for _ in range(40):  # drive straight at the wall, re-planning from the moved robot's view
            cmd = plan_step(CostMap(np.zeros(GRID.shape), np.roll(lethal, round(x / 0.2), axis=0), GRID),
                            np.array([6.0, 0.0]), v)  # fmt: skip
            v = cmd.v_mps
            x += v * 0.1
        assert v == 0.0 and x < 1.5 - 0.36  # stopped short of the wall's footprint margin
        assert plan_step(cm, np.array([6.0, 0.0]), 0.0).mode in ("arc", "blocked")

    def test_blocked_when_no_arc_is_feasible(self):
        lethal = np.zeros(GRID.shape, bool)
        lethal[30:34, 30:34] = True  # an obstacle on the robot itself: every arc starts in it
        cmd = plan_step(CostMap(np.zeros(GRID.shape), lethal, GRID), np.array([6.0, 0.0]), 0.5)
        assert cmd.mode == "blocked" and cmd.arc_index is None and cmd.v_mps == pytest.approx(0.4)

    def test_rotate_in_place_towards_a_carrot_behind(self):
        cmd = plan_step(_free(), np.array([-4.0, 1.0]), 0.5)
        assert cmd.mode == "rotate" and cmd.v_mps == pytest.approx(0.4) and cmd.omega_rps == 0.0  # brake first
        cmd = plan_step(_free(), np.array([-4.0, 1.0]), 0.0)
        assert cmd.mode == "rotate" and cmd.v_mps == 0.0 and cmd.omega_rps > 0  # then turn left (carrot on the left)

    def test_turn_in_place_goes_on_until_the_carrot_is_ahead(self):
        # a carrot 100° to the left: inside rotate_in_place_deg (110°), so a robot not turning takes an arc ...
        c100 = 4.0 * np.array([math.cos(math.radians(100)), math.sin(math.radians(100))])
        assert plan_step(_free(), c100, 0.0).mode == "arc"
        # ... while one already turning goes on turning towards it, until it lies within rotate_exit_deg (30°)
        cmd = plan_step(_free(), c100, 0.0, rotating=True)
        assert cmd.mode == "rotate" and cmd.omega_rps > 0
        c20 = 4.0 * np.array([math.cos(math.radians(20)), math.sin(math.radians(20))])
        assert plan_step(_free(), c20, 0.0, rotating=True).mode == "arc"
        # rotate_exit_deg = None: no hysteresis (the turn stops at rotate_in_place_deg)
        assert plan_step(_free(), c100, 0.0, rotating=True, config=NavigatorConfig(rotate_exit_deg=None)).mode == "arc"

    def test_rotate_exit_is_validated(self):
        with pytest.raises(ValueError, match="rotate_exit_deg"):
            NavigatorConfig(rotate_exit_deg=120.0)
        with pytest.raises(ValueError, match="rotate_exit_deg"):
            NavigatorConfig(rotate_exit_deg=0.0)

    def test_stops_at_the_goal(self):
        cmd = plan_step(_free(), np.array([0.3, 0.0]), 1.0, goal_distance_m=0.3)
        assert cmd.v_mps < 1.0 and cmd.v_mps == pytest.approx(next_speed(0.3, 1.0))


class TestNavigator:
    def test_subgoal_index_is_monotone_and_arrives(self):
        subgoals = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
        nav = Navigator(lambda frame: _free(), subgoals)
        rng = np.random.default_rng(0)
        pose = np.array([0.0, 0.0, 0.0])
        v, seen = 0.0, []
        for k in range(400):
            gps = pose[:2] + rng.normal(0.0, 0.5, 2)
            cmd = nav.step(NavObservation(0.1 * k, gps, pose[2], v))
            seen.append(cmd.subgoal_index)
            if cmd.mode == "arrived" and cmd.v_mps == 0.0:
                break
            v = cmd.v_mps
            pose = pose + np.array([v * 0.1 * math.cos(pose[2]), v * 0.1 * math.sin(pose[2]), cmd.omega_rps * 0.1])
        assert np.all(np.diff(seen) >= 0) and seen[-1] == 2
        assert np.linalg.norm(pose[:2] - subgoals[-1]) < 3.5

    def test_the_navigator_keeps_turning_until_it_faces_the_carrot(self):
        # the robot faces north; its subgoal lies south-east: 135° to its right, beyond rotate_in_place_deg
        nav = Navigator(lambda frame: _free(), np.array([[10.0, -10.0], [20.0, -20.0]]))
        yaw, modes = math.radians(90.0), []
        for k in range(60):
            cmd = nav.step(NavObservation(0.1 * k, np.zeros(2), yaw, 0.0))
            modes.append(cmd.mode)
            if cmd.mode != "rotate":
                break
            yaw += cmd.omega_rps * 0.1
        bearing = math.degrees(-math.pi / 4 - yaw)
        # it turned right past 110° without stopping there, and took an arc only once within 30°
        assert modes[0] == "rotate" and modes[-1] == "arc" and set(modes[:-1]) == {"rotate"}
        assert abs(bearing) <= 30.0 and len(modes) > 12

    def test_calls_the_cost_source_with_the_frame(self):
        frames = []

        def source(frame):
            frames.append(frame)
            return _free()

        nav = Navigator(source, np.array([[0.0, 0.0], [30.0, 0.0]]))
        nav.step(NavObservation(0.0, np.zeros(2), 0.0, 0.0, frame="sensor-frame-0"))
        assert frames == ["sensor-frame-0"] and nav.last_cost_map is not None


class _ToyReward:
    """Reward = the first feature channel; predicts only for the left half of its grid."""

    def __init__(self):
        self.input_grid = BevGrid.centred(32, 32, 0.4)
        self.reward_grid = self.input_grid
        self.valid_mask = np.zeros(self.reward_grid.shape, bool)
        self.valid_mask[:, :16] = True

    def __call__(self, feats):
        return feats[0] * 2.0 - 1.0


class TestLearnedCost:
    def test_adapter(self):
        model = _ToyReward()
        assert isinstance(model, RewardModel)

        def features(frame, grid):
            f = np.zeros((2, *grid.shape), np.float32)
            f[0, :, :8] = 1.0  # high reward on the far left
            return f

        obstacles = lambda frame: CostMap(np.zeros(GRID.shape), _box(1.0, 1.4, -0.2, 0.2), GRID)
        src = LearnedCost(model, features, GRID, obstacles=obstacles)
        assert isinstance(src, CostSource)
        cm = src("frame")
        left = cm.grid.world_to_index(np.array([[0.0, 5.0]]))[0][0]
        mid_left = cm.grid.world_to_index(np.array([[0.0, 1.0]]))[0][0]
        right = cm.grid.world_to_index(np.array([[0.0, -3.0]]))[0][0]
        assert cm.cost[tuple(left)] == 0.0 and cm.cost[tuple(mid_left)] == 1.0  # min–max over valid cells
        assert cm.cost[tuple(right)] == 1.0  # outside the model's FOV: unknown
        assert cm.lethal.sum() == _box(1.0, 1.4, -0.2, 0.2).sum()  # the shared obstacle check
        assert src.last_reward.shape == (32, 32)

    def test_memory_keeps_what_left_the_models_view(self):
        """With a memory, a cell the reward covered at the first tick keeps its cost after a turn takes it out of the
        model's view; without one it reads unknown (1)."""
        from creste_lab.eval.costs import SimFrame
        from creste_lab.planning.memory import CostMapMemory

        def features(frame, grid):
            f = np.zeros((2, *grid.shape), np.float32)
            f[0, :, :8] = 1.0  # high reward on the far left
            return f

        world_xy = np.array([[0.0, 5.0]])  # 5 m left of the start: covered, the cheapest cells (cost 0)
        turned = SimFrame(0.1, 0.0, 0.0, math.pi)  # turned round: the point is now 5 m to the right, out of view
        for memory, expect in ((CostMapMemory(), 0.0), (None, 1.0)):
            src = LearnedCost(_ToyReward(), features, GRID, memory=memory)
            first = src(SimFrame(0.0, 0.0, 0.0, 0.0))
            (r, c), = GRID.world_to_index(world_xy)[0]
            (r2, c2), = GRID.world_to_index(np.array([[0.0, -5.0]]))[0]
            out = src(turned)
            assert first.cost[r, c] == 0.0
            assert out.cost[r2, c2] == pytest.approx(expect)

    def test_exceptions(self):
        with pytest.raises(TypeError, match="input_grid"):
            LearnedCost(lambda f: f, lambda fr, g: np.zeros((1, *g.shape)), GRID)
        bad = LearnedCost(_ToyReward(), lambda fr, g: np.zeros((2, 5, 5), np.float32), GRID)
        with pytest.raises(ValueError, match="features"):
            bad("frame")

    def test_torch_wrapper(self):
        torch = pytest.importorskip("torch")
        g = BevGrid.centred(16, 16, 0.4)
        conv = torch.nn.Conv2d(3, 1, 1)
        model = TorchRewardModel(conv, g, g)
        out = model(np.ones((3, 16, 16), np.float32))
        assert out.shape == (16, 16) and np.allclose(out, out[0, 0])


def test_truncated_scoring_matches_plain_scoring_without_obstacles():
    arcs = make_arcs()
    cost = np.random.default_rng(3).random(GRID.shape)
    a = score_arcs(cost, arcs, GRID, np.array([5.0, 1.0]))
    b = score_arcs(cost, arcs, GRID, np.array([5.0, 1.0]), lethal=np.zeros(GRID.shape, bool), truncate_at_lethal=True,
                   free_path_weight=0.2)  # fmt: skip
    np.testing.assert_allclose(a.total, b.total)
    np.testing.assert_allclose(b.free_length_m, arcs.length_m)
