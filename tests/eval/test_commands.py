"""The comparison command: Table I rows for every method (n/a without a model), intervals, reasons, figures,
replays; the parallel run equals the serial one; and in a real area the oracle needs far fewer
interventions than geometry alone."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from creste_lab.config import get_preset
from creste_lab.eval.commands import METHOD_LABELS, evaluate, make_cost_source, run_comparison
from creste_lab.eval.costs import AgentObstacles, GeometricCost, OracleCost
from creste_lab.eval.metrics import aggregate, mission_metrics
from creste_lab.eval.mission import make_missions, run_mission
from creste_lab.eval.sensor_geometry import LidarGeometryCost, SensorGeometryConfig
from creste_lab.geometry import BevGrid
from creste_lab.planning.navigator import LearnedCost
from creste_lab.sim.scene import Terrain


class _PavingReward:
    """A toy reward model through the public interface: reward 1 on paving, 0 elsewhere."""

    input_grid = BevGrid.centred(64, 64, 0.4)
    reward_grid = input_grid

    def __call__(self, feats):
        return feats[[int(Terrain.SIDEWALK), int(Terrain.FOOTWAY), int(Terrain.CROSSWALK), int(Terrain.RAMP)]].sum(0)


def test_every_method_shares_the_lidar_obstacle_check(street):
    grid = get_preset("lab").bev.grid
    agents = AgentObstacles(None)
    assert isinstance(make_cost_source("geometric", street, grid, agents), LidarGeometryCost)
    assert isinstance(make_cost_source("geometric_ideal", street, grid, agents), GeometricCost)
    oracle = make_cost_source("oracle", street, grid, agents)
    assert isinstance(oracle, OracleCost) and isinstance(oracle.obstacles, LidarGeometryCost)
    assert make_cost_source("oracle_ideal", street, grid, agents).obstacles is None
    learned = make_cost_source("creste", street, grid, agents, reward_model=_PavingReward())
    assert isinstance(learned, LearnedCost) and isinstance(learned.obstacles, LidarGeometryCost)
    with pytest.raises(ValueError, match="reward model"):
        make_cost_source("creste_nocf", street, grid, agents)


def test_the_encoder_in_the_loop_shares_the_lidar_obstacle_check(street):
    """``creste_sensors``: rendered sensors through the shipped exported chain, with the shared check's lethal mask."""
    from creste_lab.eval.closed_loop import SensorLoopCost
    from creste_lab.eval.commands import SensorChain
    from creste_lab.eval.costs import SimFrame
    from creste_lab.runtime.weights import lab_weights

    grid = get_preset("lab").bev.grid
    agents = AgentObstacles(None)
    chain = SensorChain(lab_weights("encoder"), lab_weights("reward"), period_ticks=3)
    src = make_cost_source("creste_sensors", street, grid, agents, reward_model=chain)
    assert isinstance(src, SensorLoopCost) and isinstance(src.obstacles, LidarGeometryCost)
    assert src.period_ticks == 3
    frames = [SimFrame(0.1 * k, 5.0 + 0.1 * k, 11.5, 0.0) for k in range(4)]   # along the sidewalk, east
    maps = [src(f) for f in frames]
    assert len(src.latency_ms) == 2  # ticks 0 and 3 perceive; 1 and 2 re-use the warped map
    shared = LidarGeometryCost(street, grid, agents, SensorGeometryConfig())
    for f, cm in zip(frames, maps):
        assert cm.cost.shape == cm.lethal.shape and np.isfinite(cm.cost).all()
        np.testing.assert_array_equal(cm.lethal, shared(f).lethal_on(cm.grid))
    with pytest.raises(ValueError, match="SensorChain"):
        make_cost_source("creste_sensors", street, grid, agents, reward_model=_PavingReward())


@pytest.mark.slow
def test_table_rows_reasons_figures_and_replays(tmp_path, monkeypatch):
    monkeypatch.setenv("CRESTE_LAB_FAST", "1")
    methods = ("geometric_ideal", "oracle_ideal", "creste_nocf", "creste")
    res = run_comparison(
        tmp_path, areas=("kamppi",), methods=methods, long_mission=False, n_boot=200,
        sensor=SensorGeometryConfig(period_ticks=20), reward_models={"creste": _PavingReward()},
    )  # fmt: skip
    rows = list(csv.DictReader((tmp_path / "table1.csv").open()))
    assert [r["method"] for r in rows] == [METHOD_LABELS[m] for m in methods for _ in range(2)]
    nocf = [r for r in rows if r["method"] == METHOD_LABELS["creste_nocf"]]
    assert all(r["AST_s"] == "n/a" and r["NIR"] == "n/a" for r in nocf)  # no model: not faked
    for r in rows:
        if r["method"] != METHOD_LABELS["creste_nocf"]:
            assert float(r["pct_S"].split()[0]) >= 0 and float(r["distance_m"]) > 0
            assert r["goals_reached"].endswith("/1")
            assert r["missions"] == "1x1" and int(r["traffic"]) >= 0
    assert (tmp_path / "table1.md").read_text().count("\n| in-distribution") == 8
    js = json.loads((tmp_path / "table1.json").read_text())
    oracle = next(r for r in js["rows"] if r["method"] == "oracle_ideal" and r["area"] == "kamppi")["metrics"]
    assert set(oracle) >= {"nir", "pct_subgoals", "pct_subgoals_end", "traffic", "by_reason", "intervals_95"}
    reasons = list(csv.DictReader((tmp_path / "reasons.csv").open()))
    assert [r["method"] for r in reasons] == [METHOD_LABELS[m] for m in ("geometric_ideal", "oracle_ideal", "creste")]
    assert {"lethal", "road", "grass_dirt", "no_progress", "no_arc", "robot_total", "traffic_total"} <= set(reasons[0])
    ratios = list(csv.DictReader((tmp_path / "ratios.csv").open())) if (tmp_path / "ratios.csv").exists() else []
    assert ratios == []  # no geometric (LiDAR) baseline ran, nor a CREStE w/o counterfactuals: no ratios
    runs = list(csv.DictReader((tmp_path / "runs.csv").open()))
    assert [r["method"] for r in runs] == sorted(("geometric_ideal", "oracle_ideal", "creste"))  # one mission, seed
    for r in runs:
        assert int(r["interventions"]) == sum(int(x.split(":")[1]) for x in r["by_reason"].split(";") if x)
        pooled = res.metrics["kamppi"][r["method"]]
        assert int(r["interventions"]) == pooled.interventions and float(r["distance_m"]) == pytest.approx(
            pooled.distance_m, abs=0.05)
    assert len(res.figures) == 1 and res.figures[0].stat().st_size > 10_000  # one figure per mission
    assert len(list((tmp_path / "replays" / "kamppi").glob("*.npz"))) == 3
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["goal_weight"] == 0.02 and summary["sensor_geometry"]["period_ticks"] == 20
    assert not (tmp_path / "table3.csv").exists()


@pytest.mark.slow
def test_parallel_run_equals_the_serial_run(tmp_path, monkeypatch):
    monkeypatch.setenv("CRESTE_LAB_FAST", "1")
    kw = dict(areas=("kluuvi",), methods=("geometric", "geometric_ideal"), long_mission=False, figures=False,
              replays=False, n_boot=200, sensor=SensorGeometryConfig(period_ticks=20))  # fmt: skip
    serial = run_comparison(tmp_path / "serial", workers=1, **kw)
    parallel = run_comparison(tmp_path / "parallel", workers=2, **kw)
    assert serial.logs.keys() == parallel.logs.keys() and len(serial.logs) == 2
    for key, a in serial.logs.items():
        b = parallel.logs[key]
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.arc_index, b.arc_index)
        assert a.interventions == b.interventions and a.distance_m == b.distance_m
    assert serial.table1 == parallel.table1


@pytest.mark.slow
def test_counterfactual_ratio_pairs_the_same_missions(tmp_path, monkeypatch):
    """Two identical rewards as CREStE and CREStE w/o counterfactuals drive identically: the paired ratio is 1."""
    monkeypatch.setenv("CRESTE_LAB_FAST", "1")
    res = run_comparison(
        tmp_path, areas=("kluuvi",), methods=("geometric", "creste_nocf", "creste"), long_mission=False,
        figures=False, replays=False, n_boot=200, sensor=SensorGeometryConfig(period_ticks=20),
        reward_models={"creste": _PavingReward(), "creste_nocf": _PavingReward()},
    )  # fmt: skip
    assert set(res.ratios["in-distribution"]) == {"creste_nocf", "creste"}
    r, lo, hi = res.cf_ratios["in-distribution"]
    if res.metrics["kluuvi"]["creste"].interventions:
        assert r == lo == hi == 1.0
    else:
        assert np.isnan(r)  # 0 / 0
    rows = list(csv.DictReader((tmp_path / "ratios.csv").open()))
    assert [(x["method"], x["over"]) for x in rows][-1] == (METHOD_LABELS["creste"], METHOD_LABELS["creste_nocf"])


def test_exceptions(tmp_path):
    with pytest.raises(ValueError, match="unknown method"):
        evaluate(tmp_path, areas=("kamppi",), methods=("magic",))
    with pytest.raises(ValueError, match="unknown area"):
        evaluate(tmp_path, areas=("atlantis",))
    with pytest.raises(ValueError, match="seeds"):
        evaluate(tmp_path, areas=("kamppi",), seeds=0)
    with pytest.raises(ValueError, match="reward_loader"):
        evaluate(
            tmp_path, areas=("kamppi",), reward_checkpoint=tmp_path / "x.ckpt", reward_loader="no_such_module:load"
        )
    with pytest.raises(ValueError, match="runtime_precision"):
        evaluate(tmp_path, areas=("kamppi",), methods=("creste_sensors",), runtime_precision="fp64")


@pytest.fixture(scope="module")
def kamppi():
    from creste_lab.osm import read_osm
    from creste_lab.planning.global_planner import build_walk_graph
    from creste_lab.sim.agents import AgentSet
    from creste_lab.sim.areas import get_area
    from creste_lab.sim.world import build_world

    osm = read_osm()
    world = build_world(get_area("kamppi"), resolution_m=0.2, seed=0, osm=osm)
    agents = AgentObstacles(AgentSet.spawn(world, np.random.default_rng(1), num_pedestrians=30, num_cars=10))
    missions = make_missions(
        world, build_walk_graph(osm, world.geo), np.random.default_rng(0), count=2, length_m=(80.0, 150.0)
    )
    return world, agents, missions


@pytest.mark.slow
def test_oracle_needs_far_fewer_interventions_than_geometry(kamppi):
    world, agents, missions = kamppi
    grid = get_preset("lab").bev.grid
    out = {}
    for name, src in (("oracle", OracleCost(world, grid, agents, window_m=7.0)),
                      ("geometric", GeometricCost(world, grid, agents, window_m=7.0))):  # fmt: skip
        logs = [run_mission(world, m, src, np.random.default_rng(2), agents=agents) for m in missions]
        for lg in logs:
            assert np.all(np.diff(lg.subgoal_index) >= 0)  # the subgoal index never goes backwards
            assert np.all(np.diff(lg.progress_m) >= 0)
        out[name] = aggregate([mission_metrics(lg) for lg in logs])
    assert out["geometric"].interventions >= 3
    assert out["oracle"].interventions <= out["geometric"].interventions / 2
    assert out["oracle"].pct_subgoals > out["geometric"].pct_subgoals


def test_planning_window_gives_the_same_plans(street):
    from creste_lab.eval.mission import mission_from_route

    mission = mission_from_route("street_0", np.array([[2.0, 11.5], [55.0, 11.5]]))
    grid = get_preset("lab").bev.grid
    full = run_mission(street, mission, OracleCost(street, grid), np.random.default_rng(0))
    win = run_mission(street, mission, OracleCost(street, grid, window_m=7.0), np.random.default_rng(0))
    np.testing.assert_array_equal(full.pose, win.pose)
    np.testing.assert_array_equal(full.arc_index, win.arc_index)
