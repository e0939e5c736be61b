"""Moving agents: closed-form, seeded tracks that keep pedestrians on walkways and cars on the road."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from creste_lab.sim.agents import DEFAULT_ID_BASE, DRIVABLE, WALKABLE, AgentSet, AgentTrack, keep_clear_of
from creste_lab.sim.scene import AgentBox, Terrain, World

TIMES = np.arange(0.0, 90.0, 0.1)


def _corners(box: AgentBox) -> np.ndarray:
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    a = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1], [0, 0]]) * [box.length_m / 2, box.width_m / 2]
    return np.asarray(box.xy_m) + a @ np.array([[c, s], [-s, c]])


def _distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    u = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + u * (b - a))))


def _classes(world: World, xy: np.ndarray) -> np.ndarray:
    return world.sample("terrain", xy, fill=0).astype(int)


@pytest.fixture(scope="module")
def agents(street_world) -> AgentSet:
    return AgentSet.spawn(street_world, np.random.default_rng(3), num_pedestrians=12, num_cars=4)


def _track(route, mode="pingpong", speed=1.0, phase=0.0, kind=Terrain.PEDESTRIAN) -> AgentTrack:
    return AgentTrack(kind=kind, instance_id=DEFAULT_ID_BASE, route_xy_m=np.asarray(route, float), mode=mode,
                      speed_mps=speed, phase_m=phase, length_m=0.5, width_m=0.5, height_m=1.7, rgb=(1, 2, 3))  # fmt: skip


class TestAgentTrack:
    def test_known_values_pingpong(self):
        tr = _track([[0.0, 0.0], [10.0, 0.0]])
        assert tr.cycle_m == 20.0
        assert tr.pose_at(3.0) == pytest.approx((3.0, 0.0, 0.0))
        x, y, yaw = tr.pose_at(13.0)  # past the end, walking back
        assert (x, y) == pytest.approx((7.0, 0.0)) and abs(yaw) == pytest.approx(math.pi)
        assert tr.pose_at(-3.0)[:2] == pytest.approx((3.0, 0.0))  # t < 0 is fine (periodic)

    def test_known_values_loop(self):
        square = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 0.0]]
        tr = _track(square, mode="loop", speed=2.0, phase=1.0)
        assert tr.cycle_m == 16.0
        assert tr.pose_at(0.0) == pytest.approx((1.0, 0.0, 0.0))
        assert tr.pose_at(2.5)[:2] == pytest.approx((4.0, 2.0))
        assert tr.pose_at(2.5)[2] == pytest.approx(math.pi / 2)
        assert tr.pose_at(8.0)[:2] == pytest.approx((1.0, 0.0))

    @settings(max_examples=50, deadline=None)
    @given(st.floats(-1e3, 1e3), st.sampled_from(["pingpong", "loop"]))
    def test_invariants_periodic_and_on_route(self, t, mode):
        route = [[0.0, 0.0], [5.0, 0.0], [5.0, 3.0], [0.0, 0.0]]
        tr = _track(route, mode=mode, speed=1.3, phase=0.7)
        period = tr.cycle_m / tr.speed_mps
        a, b = tr.pose_at(t), tr.pose_at(t + period)
        assert a[:2] == pytest.approx(b[:2], abs=1e-6)
        # the centre is on the route polyline
        r = np.asarray(route)
        assert min(_distance_to_segment(np.array(a[:2]), r[i], r[i + 1]) for i in range(len(r) - 1)) < 1e-6

    def test_exception(self):
        with pytest.raises(ValueError, match="mode"):
            _track([[0.0, 0.0], [1.0, 0.0]], mode="bounce")
        with pytest.raises(ValueError, match="loop"):
            _track([[0.0, 0.0], [1.0, 0.0]], mode="loop")
        with pytest.raises(ValueError, match="route_xy_m"):
            _track([[0.0, 0.0]])
        with pytest.raises(ValueError, match="kind"):
            _track([[0.0, 0.0], [1.0, 0.0]], kind=Terrain.BENCH)


class TestAgentSet:
    def test_smoke_counts_ids_and_dimensions(self, agents):
        peds = [t for t in agents.tracks if t.kind == Terrain.PEDESTRIAN]
        cars = [t for t in agents.tracks if t.kind == Terrain.CAR]
        assert len(peds) == 12 and len(cars) == 4 and len(agents) == 16
        ids = [t.instance_id for t in agents.tracks]
        assert ids == list(range(DEFAULT_ID_BASE, DEFAULT_ID_BASE + 16))
        for p in peds:
            assert 1.0 <= p.speed_mps <= 1.5
            assert 0.4 <= p.length_m <= 0.6 and 0.45 <= p.width_m <= 0.6 and 1.55 <= p.height_m <= 1.9
        for c in cars:
            assert 4.0 <= c.speed_mps <= 8.0
            assert 4.2 <= c.length_m <= 4.7 and 1.7 <= c.width_m <= 1.9 and 1.4 <= c.height_m <= 1.6
        assert len({t.rgb for t in agents.tracks}) > 10  # colours vary
        boxes = agents.boxes_at(0.0)
        assert [b.instance_id for b in boxes] == ids and all(isinstance(b, AgentBox) for b in boxes)

    def test_id_base_is_configurable(self, street_world):
        a = AgentSet.spawn(street_world, np.random.default_rng(0), num_pedestrians=2, num_cars=1, id_base=5_000)
        assert [t.instance_id for t in a.tracks] == [5_000, 5_001, 5_002] and a.id_base == 5_000

    def test_deterministic_by_seed(self, street_world, agents):
        again = AgentSet.spawn(street_world, np.random.default_rng(3), num_pedestrians=12, num_cars=4)
        assert json.dumps(again.state_dict()) == json.dumps(agents.state_dict())
        other = AgentSet.spawn(street_world, np.random.default_rng(4), num_pedestrians=12, num_cars=4)
        assert json.dumps(other.state_dict()) != json.dumps(agents.state_dict())

    def test_boxes_are_a_pure_function_of_time(self, agents):
        late_first = agents.boxes_at(77.7)
        for t in (0.0, 12.3, 50.0):
            agents.boxes_at(t)
        assert agents.boxes_at(77.7) == late_first

    def test_continuous_in_time(self, agents):
        poses = np.stack([agents.poses_at(t) for t in TIMES])  # (T, N, 3)
        step = np.linalg.norm(np.diff(poses[:, :, :2], axis=0), axis=-1)  # per 0.1 s
        speeds = np.array([t.speed_mps for t in agents.tracks])
        assert np.all(step <= speeds[None] * 0.1 + 1e-9)
        assert np.all(step.max(axis=0) > 0.5 * speeds * 0.1)  # everyone moves

    def test_pedestrians_stay_on_walkable_cells(self, street_world, agents):
        walk = {int(c) for c in WALKABLE}
        peds = [k for k, t in enumerate(agents.tracks) if t.kind == Terrain.PEDESTRIAN]
        poses = np.stack([agents.poses_at(t) for t in TIMES])
        centres = poses[:, peds, :2].reshape(-1, 2)
        assert set(np.unique(_classes(street_world, centres)).tolist()) <= walk
        # small lateral offsets: every route vertex within 0.3 m of its footway's centre line
        for k in peds:
            route = agents.tracks[k].route_xy_m
            d = min(max(_distance_to_segment(p, f[0], f[-1]) for p in route) for f in street_world.footways)
            assert d <= 0.3 + 1e-9

    def test_cars_stay_on_road_or_crosswalk(self, street_world, agents):
        drive = {int(c) for c in DRIVABLE}
        for t in TIMES[::3]:
            for box in agents.boxes_at(float(t)):
                if box.kind == Terrain.CAR:
                    assert set(_classes(street_world, _corners(box)).tolist()) <= drive, (t, box)

    def test_cars_keep_to_lanes(self, agents):
        cars = [k for k, t in enumerate(agents.tracks) if t.kind == Terrain.CAR]
        for t in TIMES[::5]:
            poses = agents.poses_at(float(t))[cars]
            assert np.all(np.abs(np.abs(poses[:, 1] - 19.5) - 1.75) < 1e-6)  # a lane centre, 1.75 m off the centre line

    def test_city_world(self, city_world):
        a = AgentSet.spawn(city_world, np.random.default_rng(0), num_pedestrians=20, num_cars=8)
        walk, drive = {int(c) for c in WALKABLE}, {int(c) for c in DRIVABLE}
        for t in TIMES[::10]:
            for box in a.boxes_at(float(t)):
                if box.kind == Terrain.CAR:
                    assert set(_classes(city_world, _corners(box)).tolist()) <= drive
                else:
                    assert int(_classes(city_world, np.asarray(box.xy_m)[None])[0]) in walk

    def test_state_dict_json_round_trip(self, agents):
        restored = AgentSet.from_dict(json.loads(json.dumps(agents.state_dict())))
        for t in (0.0, 3.3, 61.7):
            assert restored.boxes_at(t) == agents.boxes_at(t)
        assert restored.id_base == agents.id_base

    def test_zero_agents(self, street_world):
        assert len(AgentSet.spawn(street_world, np.random.default_rng(0), num_pedestrians=0, num_cars=0)) == 0
        assert AgentSet(()).boxes_at(1.0) == [] and AgentSet(()).poses_at(1.0).shape == (0, 3)

    def test_exception(self, street_world):
        bare = dataclasses.replace(street_world, footways=(), roads=())
        with pytest.raises(ValueError, match="footways"):
            AgentSet.spawn(bare, np.random.default_rng(0), num_pedestrians=1, num_cars=0)
        with pytest.raises(ValueError, match="roads"):
            AgentSet.spawn(bare, np.random.default_rng(0), num_pedestrians=0, num_cars=1)
        with pytest.raises(ValueError, match=">= 0"):
            AgentSet.spawn(street_world, np.random.default_rng(0), num_pedestrians=-1, num_cars=0)
        with pytest.raises(ValueError, match="format"):
            AgentSet.from_dict({"format": "something/else", "agents": [], "id_base": 0})
        tr = _track([[0.0, 0.0], [1.0, 0.0]])
        with pytest.raises(ValueError, match="unique"):
            AgentSet((tr, tr))
        with pytest.raises(ValueError, match="id_base"):
            AgentSet((tr,), id_base=DEFAULT_ID_BASE + 1)


def _box_distance(box: AgentBox, p) -> float:
    """Distance from a point to a box (0 inside), written independently of keep_clear_of."""
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    d = np.asarray(p, float) - np.asarray(box.xy_m)
    local = np.array([[c, s], [-s, c]]) @ d
    out = np.maximum(np.abs(local) - [box.length_m / 2, box.width_m / 2], 0.0)
    return float(np.hypot(*out))


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi), st.floats(0.3, 4.7), st.floats(0.3, 1.9), st.floats(0.0, 2.0),
)  # fmt: skip
def test_keep_clear_of_puts_near_boxes_exactly_at_the_clearance_and_leaves_others(x, y, yaw, length, width, clearance):
    b = AgentBox(Terrain.CAR, 7, (x, y), yaw, length, width, 1.5, (1, 2, 3))
    (out,) = keep_clear_of([b], (0.0, 0.0), clearance)
    if _box_distance(b, (0.0, 0.0)) >= clearance:
        assert out is b
    else:
        assert _box_distance(out, (0.0, 0.0)) == pytest.approx(clearance, abs=1e-9)
        assert dataclasses.replace(out, xy_m=b.xy_m) == b  # only the centre moves
        shift = np.asarray(out.xy_m) - b.xy_m
        assert abs(np.dot(shift, [math.cos(yaw), math.sin(yaw)])) < 1e-9  # sideways, across the heading


def test_a_pedestrian_walking_past_the_robot_steps_aside_smoothly():
    # walks along +x, 0.3 m left of the robot's centre, past a robot standing at the origin
    xs = np.arange(-4.0, 4.0, 0.01)
    boxes = [AgentBox(Terrain.PEDESTRIAN, 1, (float(x), 0.3), 0.0, 0.5, 0.5, 1.7, (0, 0, 0)) for x in xs]
    moved = keep_clear_of(boxes, (0.0, 0.0), 1.0)
    y = np.array([m.xy_m[1] for m in moved])
    assert min(_box_distance(m, (0.0, 0.0)) for m in moved) == pytest.approx(1.0)
    assert y.max() == pytest.approx(1.25)  # half-width 0.25 + clearance 1.0 while level with the robot
    assert np.abs(np.diff(y)).max() < 0.1  # no jump between 1 cm steps
    assert np.array_equal(y[np.abs(xs) > 1.26], np.full((np.abs(xs) > 1.26).sum(), 0.3))  # far away: on its own line
    with pytest.raises(ValueError, match="clearance_m"):
        keep_clear_of(boxes, (0.0, 0.0), -1.0)
