"""Missions: unicycle kinematics, route progress, every operator rule on a hand-made case, closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from creste_lab.eval.costs import AgentObstacles, GeometricCost, OracleCost
from creste_lab.eval.metrics import mission_metrics
from creste_lab.eval.mission import (
    MissionConfig,
    Operator,
    OperatorConfig,
    RouteProgress,
    mission_from_route,
    route_surface_fractions,
    run_mission,
    snap_route_to_paving,
    unicycle_step,
)
from creste_lab.eval.replay import load_replay, save_replay
from creste_lab.geometry import BevGrid
from creste_lab.sim.agents import AgentSet, AgentTrack
from creste_lab.sim.scene import Terrain

GRID = BevGrid.centred(64, 64, 0.2)
ROUTE = np.array([[2.0, 11.5], [55.0, 11.5]])


def _ped(route_xy, speed, phase=0.0, iid=1_000_000) -> AgentTrack:
    return AgentTrack(
        kind=Terrain.PEDESTRIAN, instance_id=iid, route_xy_m=np.asarray(route_xy, float), mode="pingpong",
        speed_mps=speed, phase_m=phase, length_m=0.5, width_m=0.5, height_m=1.7, rgb=(1, 2, 3),
    )  # fmt: skip


def _first(fired: list) -> int:
    """Index of the first tick at which a rule fired (-1: never)."""
    return next((k for k, f in enumerate(fired) if f is not None), -1)


class TestUnicycle:
    def test_known_values(self):
        np.testing.assert_allclose(unicycle_step(np.zeros(3), 1.0, 0.0, 2.0), [2.0, 0.0, 0.0])
        # a quarter circle of radius 1: from (0, 0) heading east to (1, 1) heading north
        np.testing.assert_allclose(
            unicycle_step(np.zeros(3), math.pi / 2, math.pi / 2, 1.0), [1.0, 1.0, math.pi / 2], atol=1e-12
        )
        np.testing.assert_allclose(unicycle_step(np.array([1.0, 2.0, 0.0]), 0.0, 1.0, 0.5), [1.0, 2.0, 0.5])

    def test_matches_arc_geometry(self):
        from creste_lab.planning.arcs import ArcSet

        kappa, v, dt = 0.7, 1.0, 0.1
        p = np.zeros(3)
        for _ in range(20):
            p = unicycle_step(p, v, kappa * v, dt)
        np.testing.assert_allclose(p, ArcSet.pose_at(np.array(kappa), np.array(2.0)), atol=1e-9)


class TestRouteProgress:
    def test_project_and_window(self):
        # a U-shaped route: the return leg passes 4 m from the outward one
        rp = RouteProgress(np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 4.0], [0.0, 4.0]]))
        assert rp.length_m == pytest.approx(44.0)
        s, d = rp.project(np.array([5.0, 1.0]), around_m=0.0)
        assert s == pytest.approx(5.0) and d == pytest.approx(1.0)
        s, _ = rp.project(np.array([5.0, 3.0]), around_m=35.0)  # on the way back: the window picks the return leg
        assert s == pytest.approx(39.0)
        assert rp.tangent_yaw(10.0) == pytest.approx(0.0)
        assert rp.tangent_yaw(30.0) == pytest.approx(math.pi)


class TestOperatorRules:
    def _op(self, street, agents=None, **kw):
        op = Operator(street, RouteProgress(ROUTE), OperatorConfig(**kw), AgentObstacles(agents))
        op.start(0.0, 0.0)
        return op

    def test_clean_driving_never_intervenes(self, street):
        op = self._op(street)
        for k in range(100):  # 10 s along the sidewalk at 1 m/s with progress
            assert op.check(0.1 * (k + 1), np.array([2.0 + 0.1 * k, 11.0, 0.0]), 1.0, "arc", 0.1 * k, 0.1) is None

    def test_road(self, street):
        assert self._op(street).check(5.0, np.array([10.0, 16.5, 0.0]), 1.0, "arc", 0.0, 0.1) == ("road", "ROAD")

    def test_road_edge_of_a_crosswalk_counts_as_road(self, street):
        # on the crosswalk, 0.1 m from the carriageway: +inf only because of the road → "road"
        reason = self._op(street).check(5.0, np.array([30.1, 16.5, 0.0]), 1.0, "arc", 0.0, 0.1)
        assert reason == ("road", "edge of CROSSWALK")
        assert (
            self._op(street).check(5.0, np.array([31.5, 16.5, 0.0]), 1.0, "arc", 0.0, 0.1) is None
        )  # its middle is fine

    def test_lethal_cell(self, street):
        # next to the pole (inflated by 0.3 m): the centre is on a +inf cell
        reason = self._op(street).check(5.0, np.array([40.1, 12.3, 0.0]), 0.5, "arc", 0.0, 0.1)
        assert reason is not None and reason[0] == "lethal"

    def test_agent_collision_only_when_driving_into_it(self, street):
        still = AgentSet((_ped([[20.0, 11.5], [20.0001, 11.5]], 0.0),))  # a pedestrian standing at (20, 11.5)
        op = self._op(street, still)
        assert op.check(5.0, np.array([19.5, 11.5, 0.0]), 0.8, "arc", 0.0, 0.1) == ("lethal", "agent")
        assert self._op(street, still).check(5.0, np.array([19.5, 11.5, 0.0]), 0.05, "arc", 0.0, 0.1) is None  # stopped
        assert (
            self._op(street, still).check(5.0, np.array([20.5, 11.5, 0.0]), 0.8, "arc", 0.0, 0.1) is None
        )  # driving away
        # a faster pedestrian overtaking the robot from behind is not the robot's fault
        fast = AgentSet((_ped([[0.0, 11.5], [60.0, 11.5]], 1.5, phase=19.8),))  # at x = 19.8 at t = 0, walking east
        assert self._op(street, fast).check(0.0, np.array([20.2, 11.5, 0.0]), 0.5, "arc", 0.0, 0.1) is None

    def test_grass_dirt_timer(self, street):
        op = self._op(street, max_offpath_s=2.0)
        pose = np.array([10.0, 9.0, 0.0])  # on grass, 1 m from the sidewalk
        fired = [op.check(0.1 * (k + 1), pose, 0.5, "arc", 0.1 * k, 0.1) for k in range(25)]
        assert _first(fired) in (19, 20) and fired[_first(fired)] == ("grass_dirt", "GRASS")  # after ~2 s

    def test_grass_far_from_paving_is_allowed(self, street):
        op = self._op(street, max_offpath_s=1.0)
        pose = np.array([10.0, 3.0, 0.0])  # 7 m from the sidewalk (an unpaved park, say)
        assert all(op.check(0.1 * (k + 1), pose, 0.5, "arc", 0.1 * k, 0.1) is None for k in range(30))

    def test_no_feasible_arc(self, street):
        op = self._op(street, blocked_s=1.0)
        fired = [op.check(0.1 * (k + 1), np.array([10.0, 11.0, 0.0]), 0.0, "blocked", 0.0, 0.1) for k in range(12)]
        assert _first(fired) in (9, 10) and fired[_first(fired)] == ("no_arc", "")  # after ~1 s

    def test_no_progress(self, street):
        op = self._op(street, no_progress_s=5.0)
        pose = np.array([10.0, 11.0, 0.0])
        fired = [op.check(0.1 * (k + 1), pose, 0.3, "arc", 8.0 + 0.001 * k, 0.1) for k in range(52)]
        assert _first(fired) in (49, 50) and fired[_first(fired)] == ("no_progress", "")  # after ~5 s

    def test_reset_lands_safe_ahead_and_grace(self, street):
        op = self._op(street, reset_advance_m=3.0)
        pose, s = op.reset_pose(5.0, progress_m=10.0)
        assert s >= 13.0 and pose[0] >= 14.0  # at least 3 m further along the route
        ij = street.grid.world_to_index(pose[:2])[0]
        assert street.terrain[ij[0], ij[1]] == Terrain.SIDEWALK and street.cost[ij[0], ij[1]] == 1.0  # safe paving
        assert pose[2] == pytest.approx(0.0)  # heading along the route
        assert op.check(5.5, np.array([10.0, 16.5, 0.0]), 1.0, "arc", 13.0, 0.1) is None  # grace period
        assert op.check(6.5, np.array([10.0, 16.5, 0.0]), 1.0, "arc", 13.0, 0.1) == ("road", "ROAD")


class TestGoal:
    def test_a_robot_stopped_short_of_the_goal_within_its_radius_has_arrived(self):
        from creste_lab.eval.mission import _Stations

        route = RouteProgress(ROUTE)  # 53 m along y = 11.5, the goal at (55, 11.5)
        st = _Stations(route, MissionConfig())  # goal radius 3 m, subgoal tolerance 1 m
        st.mark(50.5, np.array([52.5, 11.5, 0.0]), 1.0)  # 2.5 m short: the navigator stopped by its GPS fix
        assert st.goal_reached and st.reached_t[-1] == 1.0

    def test_the_goal_needs_both_the_distance_and_the_progress(self):
        from creste_lab.eval.mission import _Stations

        st = _Stations(RouteProgress(ROUTE), MissionConfig())
        st.mark(49.5, np.array([51.5, 11.5, 0.0]), 1.0)  # 3.5 m short
        assert not st.goal_reached
        st.mark(53.0, np.array([55.0, 15.0, 0.0]), 2.0)  # at the end's station, but 3.5 m off the goal
        assert not st.goal_reached
        st.mark(10.0, np.array([55.0, 12.0, 0.0]), 3.0)  # beside the goal with the progress far back: not yet
        assert not st.goal_reached
        st.mark(50.2, np.array([53.0, 12.0, 0.0]), 4.0)
        assert st.goal_reached and st.reached_t[-1] == 4.0


class TestClosedLoop:
    def test_oracle_drives_the_street_without_intervention(self, street, tmp_path):
        mission = mission_from_route("street_0", ROUTE)
        log = run_mission(street, mission, OracleCost(street, GRID), np.random.default_rng(0), method="oracle")
        m = mission_metrics(log)
        assert log.success and m.interventions == 0 and m.pct_subgoals == 100.0
        assert 50.0 < log.distance_m < 56.0
        assert np.all(np.diff(log.subgoal_index) >= 0) and log.subgoal_index[-1] == len(mission.subgoals_xy_m) - 1
        assert np.all(np.diff(log.progress_m) >= 0)
        assert np.all(log.v_mps <= 1.0 + 1e-9)
        # the pole at (40, 12.5) is passed on the free side
        near = np.abs(log.pose[:, 0] - 40.1) < 0.5
        assert np.all(log.pose[near, 1] < 12.0)
        # replay round trip
        save_replay(log, tmp_path / "r")
        back = load_replay(tmp_path / "r")
        np.testing.assert_array_equal(back.pose, log.pose)
        np.testing.assert_array_equal(back.arc_index, log.arc_index)
        assert back.interventions == log.interventions and back.success == log.success
        # the map figure names what it draws: the paths and every terrain class in view, nothing else
        import matplotlib.pyplot as plt

        from creste_lab.eval.plots import plot_mission_map

        fig, ax = plt.subplots()
        plot_mission_map(ax, street, log)
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        plt.close(fig)
        assert {"OSM route", "driven", "start", "goal"} <= set(labels)
        present = {Terrain(int(c)).name.lower() for c in np.unique(street.terrain)}
        assert {"road", "sidewalk", "grass"} <= set(labels) and set(labels) - {"OSM route", "subgoals (10 m)", "driven",
                                                                                "start", "goal"} <= present  # fmt: skip

    def test_geometric_gets_intervened_off_the_sidewalk(self, street):
        # the route runs on the grass beside the sidewalk; the oracle keeps to the paving, the
        # geometric baseline (which cannot tell grass from paving) follows the route onto the grass
        route = np.array([[2.0, 9.0], [55.0, 9.0]])
        mission = mission_from_route("street_grass", route)
        cfg = MissionConfig(operator=OperatorConfig(max_offpath_s=3.0))
        geo = mission_metrics(
            run_mission(street, mission, GeometricCost(street, GRID), np.random.default_rng(0), config=cfg)
        )
        ora = mission_metrics(
            run_mission(street, mission, OracleCost(street, GRID), np.random.default_rng(0), config=cfg)
        )
        assert geo.by_reason.get("grass_dirt", 0) >= 1
        assert ora.interventions < geo.interventions


class TestRouteSnapping:
    def test_grass_points_move_onto_the_paving(self, street):
        # an OSM-like route 1 m south of the sidewalk, on the grass (the operator penalises following it)
        route = np.array([[2.0, 9.0], [55.0, 9.0]])
        before = route_surface_fractions(street, route)
        assert before["offpath"] == pytest.approx(1.0)
        snapped = snap_route_to_paving(street, route)
        assert snapped is not None
        after = route_surface_fractions(street, snapped)
        assert after["offpath"] == 0.0 and after["lethal"] == 0.0 and after["ok"] == 1.0
        ij = street.grid.world_to_index(snapped)[0]
        assert np.all(street.terrain[ij[:, 0], ij[:, 1]] == Terrain.SIDEWALK)
        assert np.all(np.abs(snapped[:, 1] - 10.1) < 0.11)  # the nearest sidewalk cells, 1.1 m north
        m = mission_from_route("snapped", route, world=street)
        np.testing.assert_allclose(m.route_xy_m, snapped)

    def test_short_grass_stretches_and_park_paths_stay(self, street):
        # 1.6 m over the grass (far shorter than the operator tolerates) between two sidewalk stretches
        route = np.array([[2.0, 11.5], [20.0, 11.5], [20.0, 9.7], [21.0, 9.7], [21.0, 11.5], [40.0, 11.5]])
        snapped = snap_route_to_paving(street, route)
        assert snapped is not None and route_surface_fractions(street, snapped)["offpath"] > 0.0
        park = np.array([[5.0, 3.0], [50.0, 3.0]])  # 7 m from any paving: an unpaved path the operator allows
        np.testing.assert_allclose(snap_route_to_paving(street, park)[[0, -1]], park)

    def test_unsnappable_route_is_rejected(self, street):
        through_building = np.array([[25.0, 27.0], [35.0, 27.0]])  # inside the building, no paving within 3 m
        assert snap_route_to_paving(street, through_building) is None
        with pytest.raises(ValueError, match="cannot be snapped"):
            mission_from_route("bad", through_building, world=street)
        along_road = np.array([[2.0, 16.5], [28.0, 16.5]])  # the carriageway, 3.5 m from the sidewalk
        assert snap_route_to_paving(street, along_road) is None


class TestFaults:
    def _op(self, street, agents=None, **kw):
        op = Operator(street, RouteProgress(ROUTE), OperatorConfig(**kw), AgentObstacles(agents))
        op.start(0.0, 0.0)
        return op

    def test_pedestrian_walking_into_a_stopped_robot_is_traffic(self, street):
        # the robot waits at (20, 11.5); a pedestrian walks up to it along the sidewalk and stays in front
        walker = AgentSet((_ped([[14.0, 11.5], [20.3, 11.5]], 1.2),))  # reaches the robot after ~5 s, then turns
        op = self._op(street, walker, blocked_s=3.0)
        pose = np.array([20.0, 11.5, math.pi])
        fired = None
        for k in range(80):
            t = 0.1 * (k + 1)
            r = op.check(t, pose, 0.0, "blocked" if t > 4.0 else "arc", 0.0, 0.1)
            if r is not None:
                fired = (r, op.fault_of(*r, t, 0.0))
                break
        assert fired is not None and fired[0] == ("no_arc", "") and fired[1] == "traffic"

    def test_robot_driving_into_a_standing_pedestrian_is_its_fault(self, street):
        still = AgentSet((_ped([[20.0, 11.5], [20.0001, 11.5]], 0.0),))
        op = self._op(street, still)
        r = op.check(5.0, np.array([19.5, 11.5, 0.0]), 0.8, "arc", 0.0, 0.1)
        assert r == ("lethal", "agent") and op.fault_of(*r, 5.0, 0.8) == "robot"
        assert op.fault_of("lethal", "agent", 5.0, 0.2) == "traffic"  # a braking robot touched by an agent

    def test_blocked_with_no_agent_near_is_the_robots_fault(self, street):
        op = self._op(street, blocked_s=1.0)
        fired = [op.check(0.1 * (k + 1), np.array([10.0, 11.0, 0.0]), 0.0, "blocked", 0.0, 0.1) for k in range(12)]
        r = fired[_first(fired)]
        assert r == ("no_arc", "") and op.fault_of(*r, 1.1, 0.0) == "robot"
        assert op.fault_of("road", "ROAD", 1.1, 0.0) == "robot"

    def test_fault_is_recorded_and_replayed(self, street, tmp_path):
        from creste_lab.eval.mission import Intervention, MissionLog

        i = Intervention(1.0, 3, "no_arc", "", (0.0, 0.0), (1.0, 0.0), 2.0, "traffic")
        mission = mission_from_route("m", ROUTE)
        T = 2
        log = MissionLog(
            mission=mission, method="x", world_name="street", t_s=np.arange(T) * 0.1, pose=np.zeros((T, 3)),
            gps_xy_m=np.zeros((T, 2)), v_mps=np.zeros(T), omega_rps=np.zeros(T), mode=np.zeros(T, np.int8),
            arc_index=np.zeros(T, np.int16), curvature_m_inv=np.zeros(T), subgoal_index=np.zeros(T, np.int32),
            progress_m=np.zeros(T), eval_stations_m=np.array([53.0]), eval_xy_m=np.zeros((1, 2)),
            reached_t_s=np.array([np.nan]), reached_by_reset=np.zeros(1, bool), interventions=(i,),
            distance_m=1.0, duration_s=0.2, success=False,
        )  # fmt: skip
        save_replay(log, tmp_path / "r")
        back = load_replay(tmp_path / "r")
        assert back.interventions[0].fault == "traffic"
        m = mission_metrics(back)
        assert m.interventions == 0 and m.traffic == 1


class TestPreemptiveOperator:
    def test_arc_into_the_road_fires_before_the_move(self, street):
        op = Operator(street, RouteProgress(ROUTE), OperatorConfig(preemptive=True))
        op.start(0.0, 0.0)
        near_curb = np.array([10.0, 12.3, math.pi / 2])  # 0.7 m from the curb, heading north at 1 m/s
        r = op.check_plan(5.0, near_curb, 0.0, 1.0)
        assert r is not None and r[0] in ("lethal", "road") and r[1].startswith("ahead")
        assert op.check_plan(5.0, np.array([10.0, 11.5, 0.0]), 0.0, 1.0) is None  # along the sidewalk: fine
        assert op.check_plan(5.0, near_curb, 1.2, 1.0) is not None  # a left turn still meets it

    def test_closed_loop_preemptive_stops_the_robot_before_the_road(self, street):
        # a route that runs onto the carriageway at x = 30 (the crosswalk is x ∈ [30, 33)) is driven by the
        # geometric baseline; the pre-emptive operator intervenes while the robot is still off the road
        route = np.array([[2.0, 11.5], [28.0, 11.5], [28.0, 18.0]])
        mission = mission_from_route("into_road", route)
        cfg = MissionConfig(operator=OperatorConfig(preemptive=True))
        log = run_mission(street, mission, GeometricCost(street, GRID), np.random.default_rng(0), config=cfg)
        ahead = [i for i in log.interventions if i.detail.startswith("ahead")]
        assert ahead
        for i in ahead:  # the robot's centre was still on an acceptable cell
            ij = street.grid.world_to_index(np.array(i.xy_before))[0]
            assert street.terrain[ij[0], ij[1]] != Terrain.ROAD and np.isfinite(street.cost[ij[0], ij[1]])
