"""``creste-lab evaluate``: the paper's comparison (Table I over areas, Table III for one long mission).

:func:`evaluate` builds each area's world, draws ``missions_per_area`` missions on the OSM walk graph
(their routes snapped onto paving, :func:`~creste_lab.eval.mission.snap_route_to_paving`), and drives
every mission with every method for ``seeds`` seeds (a seed draws the moving agents and the GPS and
heading noise; all methods see the same ones). Every method plans with the same arc planner and
weights (:class:`~creste_lab.planning.arcs.ArcPlannerConfig`) and takes its lethal mask from the same
sensor obstacle check, :class:`~creste_lab.eval.sensor_geometry.LidarGeometryCost` (rendered LiDAR,
ground steps and columns, tracked agents), as the paper gives every method one avoidance module:

- ``geometric``: geometric-only: that check's lethal mask and its clearance-band cost;
- ``geometric_ideal``: geometric-only on the world's *true* heightmap
  (:class:`~creste_lab.eval.costs.GeometricCost`, an ideal elevation map);
- ``oracle``: the hidden true cost (:class:`~creste_lab.eval.costs.OracleCost`) with the shared
  check's lethal mask; ``oracle_ideal`` (not in the default list): with the true lethal cells;
- ``creste_nocf`` / ``creste``: :class:`~creste_lab.planning.navigator.LearnedCost` around the reward
  models loaded from ``reward_checkpoint_nocf`` / ``reward_checkpoint`` by ``reward_loader``, with the
  shared check's lethal mask. Without a checkpoint, :func:`evaluate` uses the shipped lab rewards trained
  on the ground-truth structured BEV (``--no-shipped-rewards``: their rows say "n/a");
- ``creste_sensors`` (not in the default list): the whole deployed chain in the loop
  (:class:`~creste_lab.eval.closed_loop.SensorLoopCost`): the camera and LiDAR are rendered at the robot's
  pose every ``SensorChain.period_ticks`` ticks and go through the exported encoder and runtime reward
  (``runtime_encoder`` / ``runtime_reward``, default the shipped lab weights), with the shared check's lethal
  mask. It costs ~45 s of CPU per 60–120 m mission (perception at 2 Hz), ~9× a ``creste`` run.

Runs are independent (each builds its own cost source), so they are spread over ``workers``
processes (one thread each; the results are identical to a serial run). Statistics: the rows pool
all missions and seeds; the intervals are 95 % percentile bootstraps resampling missions (their
seeds pooled; within areas for the split rows), :func:`~creste_lab.eval.metrics.bootstrap_intervals`.
NIR and %S count the robot's faults only; interventions caused by moving agents (``"traffic"``,
:meth:`~creste_lab.eval.mission.Operator.fault_of`) are reported apart, as the paper excludes them.

It writes into ``out_dir``: ``table1.{csv,md,json}`` (per area and pooled per split: missions ×
seeds, total route length, AST, %S without intervention and %S reached by the mission's end, NIR and
NIR with traffic, each with its interval, distance, interventions, traffic, goals reached),
``reasons.{csv,md}`` (interventions per reason, robot and traffic, per split and method),
``ratios.{csv,md}`` (each method's NIR over geometric-only's, and CREStE's over CREStE w/o counterfactuals',
with paired intervals), ``runs.{csv,md}`` (one row per run: mission, method, seed, interventions by reason),
``table3.{csv,md,json}`` (the long mission), ``figures/{scope}/{mission}.png`` (one figure per mission:
a panel per method, first seed), ``replays/{scope}/{method}_{mission}_s{seed}.{npz,json}`` and
``summary.json``.
"""

from __future__ import annotations

import csv
import dataclasses
import importlib
import io
import logging
import math
import multiprocessing
import os
import time
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import numpy as np
import tyro

from creste_lab.config import PipelineConfig, fast_mode, get_preset
from creste_lab.data.atomic import atomic_save_json, atomic_write_bytes, atomic_write_text
from creste_lab.eval.costs import AgentObstacles, GeometricCost, OracleCost, TerrainBevFeatures
from creste_lab.eval.metrics import MissionMetrics, aggregate, bootstrap_intervals, bootstrap_ratio, mission_metrics
from creste_lab.eval.mission import (
    REASONS,
    Mission,
    MissionConfig,
    MissionLog,
    OperatorConfig,
    make_missions,
    run_mission,
)
from creste_lab.eval.replay import save_replay
from creste_lab.eval.sensor_geometry import LidarGeometryCost, SensorGeometryConfig
from creste_lab.geometry import BevGrid
from creste_lab.planning.arcs import ArcPlannerConfig
from creste_lab.planning.navigator import CostSource, LearnedCost, NavigatorConfig, RewardModel, navigator_for_rig
from creste_lab.sim.areas import AreaSpec, get_area
from creste_lab.sim.scene import AreaStyle, World

if TYPE_CHECKING:  # for annotations only: presets.py pulls in every stage's config (and torch)
    from creste_lab.presets import PresetConfig

__all__ = [
    "ALL_METHODS",
    "EXTRA_METHODS",
    "LONG_MISSION_AREA",
    "METHOD_LABELS",
    "EvaluationResult",
    "evaluate",
    "make_cost_source",
    "run_comparison",
]

log = logging.getLogger(__name__)

ALL_METHODS = ("geometric", "geometric_ideal", "oracle", "creste_nocf", "creste")
"""The comparison's methods, in table order."""
EXTRA_METHODS = ("oracle_ideal", "creste_sensors")
"""Further methods that can be asked for."""
LEARNED_METHODS = ("creste_nocf", "creste")
"""Methods that need a reward model."""
SENSOR_METHODS = ("creste_sensors",)
"""Methods that run the deployed chain (rendered sensors → encoder → reward) in the loop; they need a
:class:`SensorChain`."""

METHOD_LABELS = {
    "geometric": "Geometric only (LiDAR)",
    "geometric_ideal": "Geometric only (ideal heightmap)",
    "oracle": "Oracle (true cost, LiDAR obstacles)",
    "oracle_ideal": "Oracle (true cost, ideal obstacles)",
    "creste_nocf": "CREStE w/o counterfactuals",
    "creste": "CREStE",
    "creste_sensors": "CREStE (encoder in the loop)",
}

LONG_MISSION_AREA = AreaSpec(
    "long_mission", "heldout", 24.9460, 60.1745, 700.0,
    AreaStyle(sun_azimuth_deg=265.0, sun_elevation_deg=12.0, ambient=0.32, brightness=0.85,
              sky_rgb=(236, 170, 120), palette_seed=101),
)  # fmt: skip
"""A 700 m square over the northern part of the extract (Kaisaniemi park, the railway-station blocks;
it touches the northern edge of the in-distribution Kluuvi area), for the ≥ 1 km mission."""

_SPLIT_NAME = {"train": "in-distribution", "heldout": "held-out"}

PLANNING_WINDOW_M = 7.0
"""The world cost sources sample only ego cells within this (the 6 m arcs plus the footprint read nothing beyond)."""


@dataclass(frozen=True)
class EvaluationResult:
    """What :func:`evaluate` wrote and measured."""

    table1: list[dict[str, str]]
    """Rows of Table I (strings as written)."""
    table3: list[dict[str, str]]
    """Rows of Table III."""
    files: dict[str, Path]
    """Name → path of the tables and the summary."""
    figures: list[Path]
    """Map figures (one per mission)."""
    metrics: dict[str, dict[str, MissionMetrics]]
    """``{area, split label or "long_mission": {method: pooled metrics}}``."""
    intervals: dict[str, dict[str, dict[str, tuple[float, float]]]] = field(default_factory=dict)
    """``{scope: {method: {stat: (lo, hi)}}}``: the bootstrap intervals
    (:func:`~creste_lab.eval.metrics.bootstrap_intervals`)."""
    ratios: dict[str, dict[str, tuple[float, float, float]]] = field(default_factory=dict)
    """``{split label: {method: (NIR ratio to geometric-only, lo, hi)}}``."""
    logs: dict[tuple[str, str, int, int], MissionLog] = field(default_factory=dict, repr=False)
    """``{(scope, method, mission, seed index): log}`` of every run."""
    wall_s: float = 0.0
    """Wall time of the whole comparison, seconds."""
    cf_ratios: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    """``{split label: (NIR of CREStE over CREStE w/o counterfactuals, lo, hi)}`` on the same missions, when both
    ran: what the counterfactuals add in closed loop."""


_ROTATE_EXIT_DEG = NavigatorConfig().rotate_exit_deg
"""The navigator's default turn-in-place exit angle (``evaluate`` and ``run_comparison`` repeat it)."""


def _resolve(spec: str) -> Callable[[Path], RewardModel]:
    mod, _, attr = spec.partition(":")
    try:
        fn = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as e:
        raise ValueError(
            f"evaluate: reward_loader {spec!r} cannot be imported ({e}); pass 'module:function' taking a "
            "checkpoint path and returning a creste_lab.planning.navigator.RewardModel"
        ) from None
    return fn


@dataclass(frozen=True)
class SensorChain:
    """The deployed chain that ``creste_sensors`` puts in the loop (sent to the workers; built per run)."""

    encoder_dir: Path
    """An exported encoder folder (``creste-lab export``; the shipped ``lab_weights("encoder")``)."""
    reward_dir: Path
    """An exported runtime reward trained on that encoder's ``y_bev`` (``lab_weights("reward")``)."""
    period_ticks: int = 5
    """Perceive every this many control ticks (5 at 10 Hz = 2 Hz, as the demo)."""
    precision: str = "auto"
    """The runtime's precision (``RuntimeConfig.precision``; ``"auto"`` times fp32 and bf16 on this CPU and keeps
    the faster)."""
    memory_blend: float | None = 0.5
    """The weight of the newest perception in the chain's map memory (``RuntimeConfig.memory_blend``); ``None``: plan
    on the latest perception alone."""
    memory_near_weight: float = 0.25
    """The memory's weight of readings closer than the LiDAR's nearest ground (``RuntimeConfig.memory_near_weight``)."""

    def source(self, world: World, grid: BevGrid, agents: AgentObstacles, sensor: SensorGeometryConfig) -> CostSource:
        """A fresh :class:`~creste_lab.eval.closed_loop.SensorLoopCost` with the shared LiDAR check's lethal mask."""
        from creste_lab.eval.closed_loop import SensorLoopCost
        from creste_lab.runtime.pipeline import CrestePipeline, RuntimeConfig

        pipe = CrestePipeline.from_exports(Path(self.encoder_dir), Path(self.reward_dir),
                                           RuntimeConfig(precision=self.precision, memory_blend=self.memory_blend,
                                                         memory_near_weight=self.memory_near_weight))
        return SensorLoopCost(pipe, world, agents.agent_set, period_ticks=self.period_ticks, seed=sensor.seed,
                              obstacles=LidarGeometryCost(world, grid, agents, sensor))  # fmt: skip


def make_cost_source(
    method: str,
    world: World,
    grid: BevGrid,
    agents: AgentObstacles,
    *,
    reward_model: RewardModel | SensorChain | None = None,
    sensor: SensorGeometryConfig = SensorGeometryConfig(),
    window_m: float | None = PLANNING_WINDOW_M,
) -> CostSource:
    """A fresh cost source of a method in a world (``creste*`` need ``reward_model``; module docstring).

    Every method but ``geometric_ideal`` / ``oracle_ideal`` gets its lethal mask from a new
    :class:`~creste_lab.eval.sensor_geometry.LidarGeometryCost` (stateful: one per run). The world
    sources sample only the planning window ``window_m`` (``None``: the whole grid; same plans).

    Raises:
        ValueError: on an unknown method, or a learned method without a reward model.
    """
    if method == "geometric":
        return LidarGeometryCost(world, grid, agents, sensor)
    if method == "geometric_ideal":
        return GeometricCost(world, grid, agents, window_m=window_m)
    if method == "oracle":
        shared = LidarGeometryCost(world, grid, agents, sensor)
        return OracleCost(world, grid, agents, window_m=window_m, obstacles=shared)
    if method == "oracle_ideal":
        return OracleCost(world, grid, agents, window_m=window_m)
    if method in LEARNED_METHODS:
        if reward_model is None:
            raise ValueError(f"make_cost_source: method {method!r} needs a reward model")
        if isinstance(reward_model, SensorChain):
            raise ValueError(f"make_cost_source: method {method!r} needs a RewardModel, got a SensorChain")
        make = getattr(reward_model, "make_features", None)  # optional: the model names its perception
        feats = make(world, agents) if callable(make) else TerrainBevFeatures(world, agents)
        return LearnedCost(reward_model, feats, grid, obstacles=LidarGeometryCost(world, grid, agents, sensor))
    if method in SENSOR_METHODS:
        if not isinstance(reward_model, SensorChain):
            raise ValueError(f"make_cost_source: method {method!r} needs a SensorChain (exported encoder and reward)")
        return reward_model.source(world, grid, agents, sensor)
    raise ValueError(
        f"make_cost_source: unknown method {method!r}; valid methods: {', '.join(ALL_METHODS + EXTRA_METHODS)}"
    )


# --------------------------------------------------------------------------------------------
# One run (in this process or a worker)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Setup:
    """What every run shares (sent to the workers once)."""

    world_seed: int
    world_resolution_m: float
    pipeline: PipelineConfig
    """The preset's sensors, rig and BEV grid (frozen dataclasses: picklable for the workers)."""
    mission: MissionConfig
    sensor: SensorGeometryConfig


@dataclass(frozen=True)
class _Scope:
    """A table scope: an area and how its missions are drawn."""

    name: str
    area: AreaSpec
    count: int
    length_m: tuple[float, float]


@dataclass(frozen=True)
class _Run:
    """One closed-loop run: a method on a mission with one seed."""

    scope: _Scope
    method: str
    mission: int
    seed_index: int
    run_seed: int


_STATE: dict = {"setup": None, "models": {}, "env": {}, "osm": None}
"""Per-process state: the shared setup, the reward models, cached worlds, missions and agents."""


def _init_worker(setup: _Setup, models: Mapping[str, RewardModel | SensorChain]) -> None:
    """Process initialiser: one thread, the shared setup and models, an empty cache."""
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        import sys

        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
    except Exception:  # noqa: BLE001 - best effort
        pass
    _STATE.update(setup=setup, models=dict(models), env={})


def _agents_for(world: World, area: AreaSpec, seed: int, density_area_m: float = 200.0) -> AgentObstacles:
    from creste_lab.sim.agents import AgentSet

    sim = get_preset("lab").sim
    scale = (area.size_m / density_area_m) ** 2  # the sim's agent counts are per 200 m area
    n_ped, n_car = round(sim.num_pedestrians * scale), round(sim.num_cars * scale)
    rng = np.random.default_rng([seed, 7])
    try:
        return AgentObstacles(AgentSet.spawn(world, rng, num_pedestrians=n_ped, num_cars=n_car))
    except ValueError as e:  # an area without usable roads: pedestrians only
        log.warning("evaluate: %s; spawning pedestrians only", e)
        return AgentObstacles(AgentSet.spawn(world, rng, num_pedestrians=n_ped, num_cars=0))


def _env(scope: _Scope) -> dict:
    """The scope's world and missions (cached per process; the two most recent scopes are kept)."""
    setup: _Setup = _STATE["setup"]
    cache: dict = _STATE["env"]
    key = (scope.name, scope.area, scope.count, scope.length_m, setup.world_seed, setup.world_resolution_m)
    if key in cache:
        return cache[key]
    from creste_lab.osm import read_osm
    from creste_lab.planning.global_planner import build_walk_graph
    from creste_lab.sim.world import build_world

    if _STATE["osm"] is None:
        _STATE["osm"] = read_osm()
    osm = _STATE["osm"]
    world = build_world(scope.area, resolution_m=setup.world_resolution_m, seed=setup.world_seed, osm=osm)
    graph = build_walk_graph(osm, world.geo)
    rng = np.random.default_rng([setup.world_seed, 11, zlib.crc32(scope.name.encode())])
    missions = make_missions(world, graph, rng, count=scope.count, length_m=scope.length_m)
    while len(cache) >= 2:
        cache.pop(next(iter(cache)))
    cache[key] = {"world": world, "missions": missions, "agents": {}}
    return cache[key]


def _agents(scope: _Scope, run_seed: int) -> AgentObstacles:
    env = _env(scope)
    if run_seed not in env["agents"]:
        env["agents"][run_seed] = _agents_for(env["world"], scope.area, run_seed)
    return env["agents"][run_seed]


def _run_one(run: _Run) -> tuple[_Run, MissionLog, float, float]:
    """Drive one run; returns it with its log, its wall time and its CPU time (seconds)."""
    setup: _Setup = _STATE["setup"]
    t0, c0 = time.perf_counter(), time.process_time()
    env = _env(run.scope)
    world, mission = env["world"], env["missions"][run.mission]
    agents = _agents(run.scope, run.run_seed)
    grid = setup.pipeline.bev.grid
    sensor = replace(setup.sensor, seed=run.run_seed)
    model = _STATE["models"].get(run.method)
    src = make_cost_source(run.method, world, grid, agents, reward_model=model, sensor=sensor)
    mlog = run_mission(world, mission, src, np.random.default_rng([run.run_seed, 13, run.mission]), agents=agents,
                       config=setup.mission, method=run.method)  # fmt: skip
    return run, mlog, time.perf_counter() - t0, time.process_time() - c0


def _figure_one(job: tuple[_Scope, int, dict[str, MissionLog], Path]) -> Path:
    """Write the figure of one mission (a panel per method)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from creste_lab.eval.plots import plot_mission_map

    scope, k, logs, path = job
    world = _env(scope)["world"]
    n = len(logs)
    fig, axes = plt.subplots(1, n, figsize=(6.5 * n, 6.5), squeeze=False)
    for ax, (method, mlog) in zip(axes[0], logs.items()):
        m = mission_metrics(mlog)
        title = (f"{METHOD_LABELS.get(method, method)}\n{mlog.mission.name}: {m.interventions} interventions "
                 f"(+{m.traffic} traffic), %S {m.pct_subgoals:.0f}, {m.distance_m:.0f} m")  # fmt: skip
        plot_mission_map(ax, world, mlog, title=title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


class _Executor:
    """``map`` over jobs in this process (``workers <= 1``) or in a pool of ``workers`` processes.

    Every job is a pure function of its arguments, so both give the same results in the same order.
    """

    def __init__(self, workers: int, setup: _Setup, models: Mapping[str, RewardModel | SensorChain]) -> None:
        self.workers = workers
        self.setup, self.models = setup, dict(models)
        self._pool: ProcessPoolExecutor | None = None
        self._saved: dict | None = None

    def __enter__(self) -> _Executor:
        if self.workers <= 1:
            self._saved = dict(_STATE)
            _init_worker(self.setup, self.models)
        else:
            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_init_worker,
                                             initargs=(self.setup, self.models))  # fmt: skip
        return self

    def map(self, fn: Callable, jobs: list) -> Iterator:
        """``fn(j) for j in jobs``, in the order of ``jobs`` (yielded as they are done)."""
        if self._pool is None:
            return (fn(j) for j in jobs)
        return self._pool.map(fn, jobs, chunksize=1)

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown()
        if self._saved is not None:
            _STATE.clear()
            _STATE.update(self._saved)


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------


def _fmt(x: float | None, nd: int = 1) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return "inf" if math.isinf(x) else f"{x:.{nd}f}"


def _with_ci(x: float, ci: tuple[float, float] | None, nd: int) -> str:
    if ci is None or any(math.isnan(v) for v in ci):
        return _fmt(x, nd)
    return f"{_fmt(x, nd)} [{_fmt(ci[0], nd)}, {_fmt(ci[1], nd)}]"


def _reasons_note(d: Mapping[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items())) or "-"


def _row(scope: str, split: str, method: str, m: MissionMetrics | None, ci: dict | None, route_m: float,
         missions: str) -> dict[str, str]:  # fmt: skip
    base = {"split": split, "area": scope, "method": METHOD_LABELS.get(method, method), "missions": missions,
            "route_m": f"{route_m:.0f}"}  # fmt: skip
    keys = ("AST_s", "pct_S", "pct_S_end", "NIR", "NIR_all", "interventions", "traffic", "distance_m", "goals_reached",
            "interventions_by_reason", "traffic_by_reason")  # fmt: skip
    if m is None:
        return {**base, **dict.fromkeys(keys, "n/a"), "interventions_by_reason": "no reward checkpoint given"}
    ci = ci or {}
    return {
        **base,
        "AST_s": _with_ci(m.ast_s, ci.get("ast_s"), 1),
        "pct_S": _with_ci(m.pct_subgoals, ci.get("pct_subgoals"), 1),
        "pct_S_end": _with_ci(m.pct_subgoals_end, ci.get("pct_subgoals_end"), 1),
        "NIR": _with_ci(m.nir, ci.get("nir"), 2),
        "NIR_all": _with_ci(m.nir_all, ci.get("nir_all"), 2),
        "interventions": str(m.interventions),
        "traffic": str(m.traffic),
        "distance_m": _fmt(m.distance_m, 0),
        "goals_reached": f"{m.successes}/{m.missions}",
        "interventions_by_reason": _reasons_note(m.by_reason),
        "traffic_by_reason": _reasons_note(m.traffic_by_reason),
    }


def _numeric(m: MissionMetrics | None, ci: dict | None) -> dict | None:
    if m is None:
        return None

    def num(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    return {
        "ast_s": num(m.ast_s), "pct_subgoals": num(m.pct_subgoals), "pct_subgoals_end": num(m.pct_subgoals_end),
        "nir": num(m.nir), "nir_all": num(m.nir_all), "distance_m": m.distance_m, "interventions": m.interventions,
        "traffic": m.traffic, "subgoals": m.subgoals, "completed": m.completed, "completed_end": m.completed_end,
        "runs": m.missions, "goals_reached": m.successes, "by_reason": m.by_reason,
        "traffic_by_reason": m.traffic_by_reason,
        "intervals_95": {k: [num(a), num(b)] for k, (a, b) in (ci or {}).items()},
    }  # fmt: skip


def _write_tables(rows: list[dict[str, str]], stem: Path, title: str, notes: Sequence[str] = ()) -> dict[str, Path]:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    csv_path = atomic_write_text(stem.with_suffix(".csv"), buf.getvalue())
    cols = list(rows[0])
    md = [f"### {title}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(r[c] for c in cols) + " |" for r in rows]
    md += ["", *notes] if notes else []
    md_path = atomic_write_text(stem.with_suffix(".md"), "\n".join(md) + "\n")
    return {stem.name + ".csv": csv_path, stem.name + ".md": md_path}


_TABLE_NOTES = (
    "Intervals: 95 % percentile bootstrap over missions (seeds pooled per mission; within areas for the "
    "split rows). NIR = robot-fault interventions per 100 m driven; NIR_all adds the traffic ones (moving "
    "agents hitting a slow robot or blocking it). pct_S: subgoals reached without a robot-fault intervention; "
    "pct_S_end: subgoals reached by the mission's end. missions: missions x seeds.",
)


# --------------------------------------------------------------------------------------------
# The comparison
# --------------------------------------------------------------------------------------------


def evaluate(
    out: Annotated[Path, tyro.conf.arg(aliases=("--out-dir",))] = Path("creste_lab_outputs/evaluate"),
    areas: Sequence[str] = ("kamppi", "kluuvi", "kaisaniemi", "siltasaari"),
    methods: Sequence[str] = ALL_METHODS,
    seed: int = 0,
    seeds: int = 3,
    missions_per_area: int = 10,
    mission_length_m: tuple[float, float] = (60.0, 120.0),
    long_mission: bool = True,
    long_mission_min_m: float = 1000.0,
    long_mission_seeds: int = 1,
    world_resolution_m: float = 0.2,
    preset: str = "lab",
    goal_weight: float | None = None,
    preemptive_operator: bool = False,
    rotate_exit_deg: float | None = _ROTATE_EXIT_DEG,
    workers: int = 2,
    n_boot: int = 2000,
    reward_checkpoint: Path | None = None,
    reward_checkpoint_nocf: Path | None = None,
    reward_loader: str = "creste_lab.eval.learned:load_reward_model",
    shipped_rewards: bool = True,
    runtime_encoder: Path | None = None,
    runtime_reward: Path | None = None,
    runtime_memory_blend: float | None = 0.5,
    runtime_period_ticks: int = 5,
    runtime_memory_near_weight: float = 0.25,
    runtime_precision: str = "fp32",
    figures: bool = True,
    replays: bool = True,
) -> EvaluationResult:
    """Run the closed-loop comparison and write Table I (areas), Table III (long mission), figures and replays.

    Every method drives the same missions with the same agents and GPS noise per seed. The CREStE rows
    use the given checkpoints, else (lab preset) the shipped ground-truth-BEV rewards; a method that
    needs a reward model and has none is reported as "n/a" (never faked). With
    ``CRESTE_LAB_FAST=1`` the run shrinks to one 40–70 m mission per area, one seed and a 300 m "long"
    mission.

    Args:
        out: Folder for tables, figures, replays and summary.json (``--out-dir`` is the older name).
        areas: Map areas (`creste-lab sim areas`); each one's split (train / heldout) labels its rows.
        methods: Any of geometric, geometric_ideal, oracle, oracle_ideal, creste_nocf, creste, creste_sensors
            (the encoder in the loop; ~9× the CPU of creste).
        seed: Master seed (world and missions; seed ``seed + i`` draws run ``i``'s agents and noise).
        seeds: Seeds per mission (agents, GPS and heading noise, LiDAR noise).
        missions_per_area: Missions drawn per area.
        mission_length_m: (min, max) route length of the area missions, metres.
        long_mission: Also run the long mission (Table III) in `LONG_MISSION_AREA`.
        long_mission_min_m: Shortest route of the long mission, metres.
        long_mission_seeds: Seeds of the long mission.
        world_resolution_m: Raster cell of the worlds, metres.
        preset: Preset whose BEV grid the navigator plans on and whose LiDAR is rendered ('lab' or 'paper').
        goal_weight: Arc planner goal weight per metre for every method (default: ArcPlannerConfig's).
        preemptive_operator: The operator also intervenes before the chosen arc enters the road or a lethal cell.
        rotate_exit_deg: Every method's turn in place goes on until the carrot is within this of the heading
            (``NavigatorConfig.rotate_exit_deg``); None: it stops at ``rotate_in_place_deg`` (the navigator before
            2026-12-24, which the closed-loop tables measured until then).
        workers: Processes the runs are spread over (1: in this process).
        n_boot: Bootstrap draws of the intervals.
        reward_checkpoint: Checkpoint of CREStE (trained with counterfactuals).
        reward_checkpoint_nocf: Checkpoint of CREStE trained without counterfactuals.
        reward_loader: 'module:function' that loads a checkpoint path into a RewardModel
            (`creste_lab.planning.navigator.RewardModel`).
        shipped_rewards: Without a checkpoint (lab preset, default loader), drive the CREStE rows with
            the shipped rewards trained on the ground-truth structured BEV (`creste_lab/weights/lab/reward_gt`,
            `reward_gt_nocf`); off, those rows read "n/a".
        runtime_encoder: Exported encoder folder of ``creste_sensors`` (default: the shipped lab encoder).
        runtime_reward: Exported runtime reward folder of ``creste_sensors`` (default: the shipped lab reward,
            trained on that encoder's features).
        runtime_memory_blend: ``creste_sensors`` fuses its perceptions over odometry with this weight on the newest
            (`creste_lab.planning.memory.CostMapMemory`); None: it plans on the latest perception alone.
        runtime_period_ticks: ``creste_sensors`` perceives every this many control ticks (5 at 10 Hz = 2 Hz).
        runtime_memory_near_weight: the memory's weight of readings of ground closer than the LiDAR reaches
            (``RuntimeConfig.memory_near_weight``).
        runtime_precision: ``creste_sensors``'s inference precision (``RuntimeConfig.precision``). The benchmark
            pins ``fp32`` so that two runs compare the same numerics; ``auto`` (the deployed default) times fp32
            and bf16 in each worker and keeps the faster, so under load the choice can differ between runs.
        figures: Write a map figure per mission.
        replays: Write a replay record per run.

    Returns:
        The :class:`EvaluationResult`.

    Raises:
        ValueError: on an unknown area or method, bad counts, or a reward loader that cannot be imported.
    """
    from creste_lab.presets import preset_config

    tree = preset_config(preset)
    models: dict[str, RewardModel | SensorChain] = {}
    if "creste_sensors" in methods:
        if (runtime_encoder is None or runtime_reward is None) and tree.name != "lab":
            raise ValueError(
                "evaluate: creste_sensors with a preset other than 'lab' needs runtime_encoder and runtime_reward"
            )
        from creste_lab.runtime.precision import PRECISIONS
        from creste_lab.runtime.weights import lab_weights

        if runtime_precision not in PRECISIONS:
            raise ValueError(f"runtime_precision must be one of {list(PRECISIONS)}, got {runtime_precision!r}")
        chain = SensorChain(Path(runtime_encoder or lab_weights("encoder")),
                            Path(runtime_reward or lab_weights("reward")), memory_blend=runtime_memory_blend,
                            period_ticks=runtime_period_ticks, memory_near_weight=runtime_memory_near_weight,
                            precision=runtime_precision)  # fmt: skip
        models["creste_sensors"] = chain
        log.info("evaluate: encoder in the loop: %s, %s", chain.encoder_dir, chain.reward_dir)
    if shipped_rewards and tree.name == "lab" and reward_loader == "creste_lab.eval.learned:load_reward_model":
        from creste_lab.runtime.weights import lab_weights

        if reward_checkpoint is None and "creste" in methods:
            reward_checkpoint = lab_weights("reward_gt")
        if reward_checkpoint_nocf is None and "creste_nocf" in methods:
            reward_checkpoint_nocf = lab_weights("reward_gt_nocf")
        log.info("evaluate: CREStE rewards %s, %s", reward_checkpoint, reward_checkpoint_nocf)
    for key, ckpt in (("creste", reward_checkpoint), ("creste_nocf", reward_checkpoint_nocf)):
        if key in methods and ckpt is not None:
            models[key] = _resolve(reward_loader)(Path(ckpt))
    return run_comparison(
        out, areas=areas, methods=methods, seed=seed, seeds=seeds, missions_per_area=missions_per_area,
        mission_length_m=mission_length_m, long_mission=long_mission, long_mission_min_m=long_mission_min_m,
        long_mission_seeds=long_mission_seeds, world_resolution_m=world_resolution_m, preset=tree,
        goal_weight=goal_weight, preemptive_operator=preemptive_operator, rotate_exit_deg=rotate_exit_deg,
        workers=workers, n_boot=n_boot,
        reward_models=models, figures=figures, replays=replays,
    )  # fmt: skip


def run_comparison(
    out_dir: Path,
    *,
    areas: Sequence[str],
    methods: Sequence[str] = ALL_METHODS,
    seed: int = 0,
    seeds: int = 3,
    missions_per_area: int = 10,
    mission_length_m: tuple[float, float] = (60.0, 120.0),
    long_mission: bool = True,
    long_mission_min_m: float = 1000.0,
    long_mission_seeds: int = 1,
    world_resolution_m: float = 0.2,
    preset: str | PresetConfig = "lab",
    goal_weight: float | None = None,
    preemptive_operator: bool = False,
    rotate_exit_deg: float | None = _ROTATE_EXIT_DEG,
    workers: int = 1,
    n_boot: int = 2000,
    sensor: SensorGeometryConfig | None = None,
    mission_config: MissionConfig | None = None,
    reward_models: Mapping[str, RewardModel | SensorChain] | None = None,
    figures: bool = True,
    replays: bool = True,
) -> EvaluationResult:
    """:func:`evaluate` with the reward models given directly (``{"creste": model, "creste_nocf": model}``).

    ``creste_sensors`` takes a :class:`SensorChain` (``{"creste_sensors": chain}``). Methods ``creste`` /
    ``creste_nocf`` missing from ``reward_models`` are reported as "n/a". With
    ``mission_config`` given, ``goal_weight``, ``preemptive_operator`` and ``rotate_exit_deg`` are not applied to it.
    ``preset`` is a name or a :class:`~creste_lab.presets.PresetConfig`: the navigator plans on its
    ``pipeline.bev`` grid with its ``pipeline.rig.footprint_radius_m`` (also applied to a given ``mission_config``,
    :func:`~creste_lab.planning.navigator.navigator_for_rig`); the LiDAR rendered is ``sensor``'s preset (default:
    the one of this name).
    """
    _check_arguments(methods, {"seeds": seeds, "missions_per_area": missions_per_area,
                               "long_mission_seeds": long_mission_seeds, "n_boot": n_boot})  # fmt: skip
    t_start = time.perf_counter()
    plan = _plan_comparison(
        out_dir, areas=areas, methods=methods, seed=seed, seeds=seeds, missions_per_area=missions_per_area,
        mission_length_m=mission_length_m, long_mission=long_mission, long_mission_min_m=long_mission_min_m,
        long_mission_seeds=long_mission_seeds, world_resolution_m=world_resolution_m, preset=preset,
        goal_weight=goal_weight, preemptive_operator=preemptive_operator, rotate_exit_deg=rotate_exit_deg, sensor=sensor,
        mission_config=mission_config,
        reward_models=reward_models,
    )  # fmt: skip
    log.info("evaluate: %d runs (%d scopes, methods %s) on %d worker(s)", len(plan.runs), len(plan.scopes),
             plan.run_methods, workers)  # fmt: skip
    driven = _drive_runs(plan, workers, t_start, figures=figures, replays=replays)
    metrics = _scope_metrics(plan, driven.logs)

    table = _TableOne(n_boot, seed)
    ratios: dict[str, dict[str, tuple[float, float, float]]] = {}
    cf_ratios: dict[str, tuple[float, float, float]] = {}
    for label, scs in _splits(plan):
        table.add_split(label, scs, plan, metrics)
        to_geometric, cf = _paired_ratios(scs, metrics.per_mission, plan.run_methods, n_boot=n_boot, seed=seed)
        if to_geometric:
            ratios[label] = to_geometric
        if cf is not None:
            cf_ratios[label] = cf
    files = _write_table1(table, plan.run_methods, ratios, cf_ratios, plan.out) if table.rows else {}
    rows3: list[dict[str, str]] = []
    if long_mission:
        rows3, files3 = _table3(plan, metrics, table.pooled)
        files |= files3
    if driven.logs:
        title = "Every run: one mission, one method, one seed"
        files |= _write_tables(_run_rows(driven.logs, metrics.run), plan.out / "runs", title)
    wall = time.perf_counter() - t_start
    files["summary.json"] = _write_summary(plan, workers, driven, table.rows, rows3, ratios, cf_ratios, wall)
    log.info("evaluate: %d runs in %.0f s (%.0f s with tables and figures)", len(plan.runs), driven.runs_wall_s, wall)
    return EvaluationResult(table.rows, rows3, files, driven.figures, table.pooled, table.intervals, ratios,
                            driven.logs, wall, cf_ratios)  # fmt: skip


_RunKey = tuple[str, str, int, int]
"""``(scope, method, mission, seed index)`` of a run."""


def _check_arguments(methods: Sequence[str], counts: Mapping[str, int]) -> None:
    """Raise ``ValueError`` on an unknown method or on a count (name → value) below 1."""
    valid = ALL_METHODS + EXTRA_METHODS
    for m in methods:
        if m not in valid:
            raise ValueError(f"evaluate: unknown method {m!r}; valid methods: {', '.join(valid)}")
    for name, v in counts.items():
        if v < 1:
            raise ValueError(f"evaluate: {name} must be >= 1, got {v}")


@dataclass(frozen=True)
class _Plan:
    """The comparison's settings (after fast mode), its shared setup, the methods that run, its scopes and runs."""

    out: Path
    areas: Sequence[str]
    methods: Sequence[str]
    run_methods: list[str]
    seeds: int
    missions_per_area: int
    mission_length_m: tuple[float, float]
    long_min_m: float
    long_mission_seeds: int
    fast: bool
    setup: _Setup
    models: dict[str, RewardModel | SensorChain]
    scopes: list[tuple[_Scope, int]]
    runs: list[_Run]


def _plan_comparison(
    out_dir: Path,
    *,
    areas: Sequence[str],
    methods: Sequence[str],
    seed: int,
    seeds: int,
    missions_per_area: int,
    mission_length_m: tuple[float, float],
    long_mission: bool,
    long_mission_min_m: float,
    long_mission_seeds: int,
    world_resolution_m: float,
    preset: str | PresetConfig,
    goal_weight: float | None,
    preemptive_operator: bool,
    rotate_exit_deg: float | None,
    sensor: SensorGeometryConfig | None,
    mission_config: MissionConfig | None,
    reward_models: Mapping[str, RewardModel | SensorChain] | None,
) -> _Plan:
    """The :class:`_Plan` of :func:`run_comparison`'s arguments (fast mode shrinks the counts and lengths)."""
    from creste_lab.presets import preset_config

    pipeline = preset_config(preset).pipeline
    specs = [get_area(a) for a in areas]
    fast = fast_mode()
    if fast:
        missions_per_area, mission_length_m, long_min, seeds, long_mission_seeds = 1, (40.0, 70.0), 300.0, 1, 1
    else:
        long_min = long_mission_min_m
    if mission_config is None:
        mission_config = _default_mission_config(goal_weight, preemptive_operator, rotate_exit_deg)
    mission_config = replace(mission_config, navigator=navigator_for_rig(pipeline.rig, mission_config.navigator))
    sensor = sensor or SensorGeometryConfig(preset=pipeline.name)
    setup = _Setup(seed, world_resolution_m, pipeline, mission_config, sensor)
    models: dict[str, RewardModel | SensorChain | None] = {
        "creste": None, "creste_nocf": None, **(reward_models or {})
    }  # fmt: skip
    run_methods = [m for m in methods if not (m in LEARNED_METHODS + SENSOR_METHODS and models.get(m) is None)]
    lo_m, hi_m = mission_length_m
    scopes = [(_Scope(a.name, a, missions_per_area, (lo_m, hi_m)), seeds) for a in specs]
    if long_mission:
        area = replace(LONG_MISSION_AREA, size_m=LONG_MISSION_AREA.size_m if not fast else 400.0)
        scopes.append((_Scope("long_mission", area, 1, (long_min, long_min * 1.4)), long_mission_seeds))
    return _Plan(
        Path(out_dir), areas, methods, run_methods, seeds, missions_per_area, mission_length_m, long_min,
        long_mission_seeds, fast, setup, {k: v for k, v in models.items() if v is not None}, scopes,
        _make_runs(scopes, run_methods, seed),
    )  # fmt: skip


def _default_mission_config(goal_weight: float | None, preemptive_operator: bool,
                            rotate_exit_deg: float | None) -> MissionConfig:  # fmt: skip
    """The default mission config, with the arc planner's ``goal_weight`` when given, the turn in place's
    ``rotate_exit_deg`` and the operator's preemption."""
    nav = NavigatorConfig(rotate_exit_deg=rotate_exit_deg)
    if goal_weight is not None:
        nav = replace(nav, arcs=replace(ArcPlannerConfig(), goal_weight=float(goal_weight)))
    return MissionConfig(navigator=nav, operator=OperatorConfig(preemptive=preemptive_operator))


def _make_runs(scopes: Sequence[tuple[_Scope, int]], run_methods: Sequence[str], seed: int) -> list[_Run]:
    """Every run (scope, mission, seed, method), the long mission's first: no idle worker at the end."""
    runs = [_Run(sc, method, k, i, seed + i) for sc, n_seeds in scopes for k in range(sc.count)
            for i in range(n_seeds) for method in run_methods]  # fmt: skip
    runs.sort(key=lambda r: r.scope.name != "long_mission")
    return runs


@dataclass(frozen=True)
class _Driven:
    """What driving the runs gave: their logs, wall and CPU seconds per scope, the figures, the runs' wall time."""

    logs: dict[_RunKey, MissionLog]
    run_wall: dict[str, float]
    run_cpu: dict[str, float]
    figures: list[Path]
    runs_wall_s: float


def _drive_runs(plan: _Plan, workers: int, t_start: float, *, figures: bool, replays: bool) -> _Driven:
    """Drive every run (saving its replay) and then draw the figures, in this process or over ``workers``."""
    logs: dict[_RunKey, MissionLog] = {}
    run_wall: dict[str, float] = {}
    run_cpu: dict[str, float] = {}
    figs: list[Path] = []
    runs = plan.runs
    with _Executor(workers, plan.setup, plan.models) as ex:
        for n_done, (run, mlog, wall, cpu) in enumerate(ex.map(_run_one, runs), 1):
            logs[(run.scope.name, run.method, run.mission, run.seed_index)] = mlog
            run_wall[run.scope.name] = run_wall.get(run.scope.name, 0.0) + wall
            run_cpu[run.scope.name] = run_cpu.get(run.scope.name, 0.0) + cpu
            if n_done % max(1, len(runs) // 20) == 0 or n_done == len(runs):
                log.info("evaluate: %d/%d runs done, %.0f s", n_done, len(runs), time.perf_counter() - t_start)
            if replays:
                stem = plan.out / "replays" / run.scope.name / f"{run.method}_{run.mission}_s{run.seed_index}"
                save_replay(mlog, stem)
        t_runs = time.perf_counter() - t_start
        if figures:
            figs = list(ex.map(_figure_one, _figure_jobs(plan, logs)))
    return _Driven(logs, run_wall, run_cpu, figs, t_runs)


def _figure_jobs(
    plan: _Plan, logs: Mapping[_RunKey, MissionLog]
) -> list[tuple[_Scope, int, dict[str, MissionLog], Path]]:
    """The figure jobs of :func:`_figure_one`: per mission, the first seed's log of every method and the PNG path."""
    jobs = []
    for sc, _n in plan.scopes:
        for k in range(sc.count):
            per = {m: logs[(sc.name, m, k, 0)] for m in plan.run_methods if (sc.name, m, k, 0) in logs}
            if per:
                name = next(iter(per.values())).mission.name
                jobs.append((sc, k, per, plan.out / "figures" / sc.name / f"{name}.png"))
    return jobs


@dataclass(frozen=True)
class _ScopeMetrics:
    """Metrics per run, per scope and method (per mission with its seeds pooled, and per run), and route lengths."""

    run: dict[_RunKey, MissionMetrics]
    per_mission: dict[str, dict[str, list[MissionMetrics]]]
    per_run: dict[str, dict[str, list[MissionMetrics]]]
    route_len: dict[str, float]
    n_seeds: dict[str, int]


def _scope_metrics(plan: _Plan, logs: Mapping[_RunKey, MissionLog]) -> _ScopeMetrics:
    """The :class:`_ScopeMetrics` of the runs' logs."""
    missions_of: dict[str, dict[int, Mission]] = {}
    for (sc_name, _method, k, _i), mlog in logs.items():
        missions_of.setdefault(sc_name, {})[k] = mlog.mission
    per_mission: dict[str, dict[str, list[MissionMetrics]]] = {}
    per_run: dict[str, dict[str, list[MissionMetrics]]] = {}
    run_metrics = {key: mission_metrics(mlog) for key, mlog in logs.items()}
    for sc, n_seeds in plan.scopes:
        for method in plan.run_methods:
            ms, rs = [], []
            for k in range(sc.count):
                mk = [run_metrics[(sc.name, method, k, i)] for i in range(n_seeds)]
                rs += mk
                ms.append(aggregate(mk))
            per_mission.setdefault(sc.name, {})[method] = ms
            per_run.setdefault(sc.name, {})[method] = rs
    scopes = plan.scopes
    route_len = {sc.name: float(sum(m.length_m for m in missions_of.get(sc.name, {}).values())) for sc, _ in scopes}
    return _ScopeMetrics(run_metrics, per_mission, per_run, route_len, {sc.name: n for sc, n in scopes})


def _splits(plan: _Plan) -> Iterator[tuple[str, list[_Scope]]]:
    """The splits that have areas, in table order: their label and their area scopes."""
    area_scopes = [sc for sc, _ in plan.scopes if sc.name != "long_mission"]
    for split in ("train", "heldout"):
        scs = [sc for sc in area_scopes if sc.area.split == split]
        if scs:
            yield _SPLIT_NAME[split], scs


class _TableOne:
    """Table I under construction: its rows as written and as numbers, and the pooled metrics and intervals."""

    def __init__(self, n_boot: int, seed: int) -> None:
        self.n_boot, self.seed = n_boot, seed
        self.rows: list[dict[str, str]] = []
        self.numeric: list[dict] = []
        self.pooled: dict[str, dict[str, MissionMetrics]] = {}
        self.intervals: dict[str, dict[str, dict[str, tuple[float, float]]]] = {}

    def add(
        self, scope: str, key: str, split: str, method: str, unit: list[MissionMetrics] | None, strata: list | None,
        runs: list[MissionMetrics] | None, route_m: float, missions: str,
    ) -> None:  # fmt: skip
        """One row (``scope`` as written, results kept under ``key``); ``unit=None``: n/a."""
        if unit is None:
            self.rows.append(_row(scope, split, method, None, None, route_m, missions))
            self.numeric.append({"split": split, "area": scope, "method": method, "metrics": None})
            return
        if runs is None:
            raise ValueError(f"Table I: {scope}/{method} has per-mission metrics but no per-run metrics")
        agg = aggregate(runs)
        ci = bootstrap_intervals(unit, strata=strata, n_boot=self.n_boot, seed=self.seed) if len(unit) > 1 else {}
        self.pooled.setdefault(key, {})[method] = agg
        self.intervals.setdefault(key, {})[method] = ci
        self.rows.append(_row(scope, split, method, agg, ci, route_m, missions))
        self.numeric.append({"split": split, "area": scope, "method": method, "metrics": _numeric(agg, ci)})

    def add_split(self, label: str, scs: Sequence[_Scope], plan: _Plan, metrics: _ScopeMetrics) -> None:
        """A split's rows: per method, one per area and one pooled ("all"); n/a for the methods that did not run."""
        per_mission, per_run, route_len = metrics.per_mission, metrics.per_run, metrics.route_len
        for method in plan.methods:
            have = method in plan.run_methods
            for sc in scs:
                self.add(sc.name, sc.name, label, method, per_mission[sc.name][method] if have else None, None,
                         per_run[sc.name][method] if have else None, route_len[sc.name],
                         f"{sc.count}x{metrics.n_seeds[sc.name]}")  # fmt: skip
            unit = [x for sc in scs for x in per_mission[sc.name][method]] if have else None
            strata = [sc.name for sc in scs for _ in range(sc.count)]
            rs = [x for sc in scs for x in per_run[sc.name][method]] if have else None
            self.add("all", label, label, method, unit, strata, rs, sum(route_len[sc.name] for sc in scs),
                     f"{sum(sc.count for sc in scs)}x{plan.seeds}")  # fmt: skip


def _paired_ratios(
    scs: Sequence[_Scope], per_mission: Mapping[str, Mapping[str, list[MissionMetrics]]], run_methods: Sequence[str],
    *, n_boot: int, seed: int,
) -> tuple[dict[str, tuple[float, float, float]], tuple[float, float, float] | None]:  # fmt: skip
    """A split's paired NIR ratios: ``({method: over geometric-only}, CREStE over CREStE w/o counterfactuals)``."""
    strata = [sc.name for sc in scs for _ in range(sc.count)]
    to_geometric: dict[str, tuple[float, float, float]] = {}
    if "geometric" in run_methods:
        base = [x for sc in scs for x in per_mission[sc.name]["geometric"]]
        for method in run_methods:
            if method != "geometric":
                mine = [x for sc in scs for x in per_mission[sc.name][method]]
                to_geometric[method] = bootstrap_ratio(mine, base, strata=strata, n_boot=n_boot, seed=seed)
    cf = None
    if "creste" in run_methods and "creste_nocf" in run_methods:
        # what the counterfactuals add, paired on the same missions (below 1: fewer interventions)
        cf = bootstrap_ratio([x for sc in scs for x in per_mission[sc.name]["creste"]],
                             [x for sc in scs for x in per_mission[sc.name]["creste_nocf"]],
                             strata=strata, n_boot=n_boot, seed=seed)  # fmt: skip
    return to_geometric, cf


def _write_table1(table: _TableOne, run_methods: Sequence[str], ratios: Mapping[str, Mapping[str, tuple]],
                  cf_ratios: Mapping[str, tuple], out: Path) -> dict[str, Path]:  # fmt: skip
    """Write Table I, the reasons table and, when there are any, the paired ratios; name → path."""
    title = "Table I: closed-loop missions (AST s, %S, NIR per 100 m)"
    files = _write_tables(table.rows, out / "table1", title, _TABLE_NOTES)
    files["table1.json"] = atomic_save_json(out / "table1.json", {"rows": table.numeric})
    files |= _write_reason_table(table.pooled, run_methods, out / "reasons")
    if ratios or cf_ratios:
        over = METHOD_LABELS["geometric"]
        rrows = [{"split": sp, "method": METHOD_LABELS.get(m, m), "over": over,
                  "NIR_ratio": _with_ci(r, (lo, hi), 2)}
                 for sp, d in ratios.items() for m, (r, lo, hi) in d.items()]  # fmt: skip
        rrows += [{"split": sp, "method": METHOD_LABELS["creste"], "over": METHOD_LABELS["creste_nocf"],
                   "NIR_ratio": _with_ci(r, (lo, hi), 2)} for sp, (r, lo, hi) in cf_ratios.items()]  # fmt: skip
        title = "NIR of one method over another on the same missions, paired bootstrap 95 %"
        files |= _write_tables(rrows, out / "ratios", title)
    return files


def _table3(plan: _Plan, metrics: _ScopeMetrics, pooled: dict[str, dict[str, MissionMetrics]],
            ) -> tuple[list[dict[str, str]], dict[str, Path]]:  # fmt: skip
    """Write Table III (the long mission), adding its pooled metrics to ``pooled``; its rows and name → path."""
    sc = plan.scopes[-1][0]
    rows3: list[dict[str, str]] = []
    num3 = []
    for method in plan.methods:
        have = method in plan.run_methods
        agg = aggregate(metrics.per_run["long_mission"][method]) if have else None
        if agg is not None:
            pooled.setdefault("long_mission", {})[method] = agg
        rows3.append(_row("long_mission", _SPLIT_NAME[sc.area.split], method, agg, None,
                          metrics.route_len["long_mission"], f"1x{plan.long_mission_seeds}"))  # fmt: skip
        num3.append({"method": method, "metrics": _numeric(agg, None)})
    files = _write_tables(rows3, plan.out / "table3", f"Table III: one long mission (>= {plan.long_min_m:.0f} m)")
    files["table3.json"] = atomic_save_json(plan.out / "table3.json", {"rows": num3})
    return rows3, files


def _write_summary(
    plan: _Plan, workers: int, driven: _Driven, rows: list[dict[str, str]], rows3: list[dict[str, str]],
    ratios: Mapping[str, Mapping[str, tuple]], cf_ratios: Mapping[str, tuple], wall: float,
) -> Path:  # fmt: skip
    """Write ``summary.json``: the settings, the timings, the paired ratios and both tables."""
    setup = plan.setup
    run_cpu = driven.run_cpu
    summary = {
        "seed": setup.world_seed, "seeds": plan.seeds, "areas": list(plan.areas), "methods": list(plan.methods),
        "ran": plan.run_methods, "fast_mode": plan.fast, "missions_per_area": plan.missions_per_area,
        "mission_length_m": list(plan.mission_length_m), "world_resolution_m": setup.world_resolution_m,
        "preset": setup.pipeline.name, "workers": workers,
        "goal_weight": setup.mission.navigator.arcs.goal_weight,
        "preemptive_operator": setup.mission.operator.preemptive,
        "rotate_exit_deg": setup.mission.navigator.rotate_exit_deg,
        "sensor_geometry": {k: getattr(setup.sensor, k) for k in setup.sensor.__dataclass_fields__},
        "sensor_chain": {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(chain).items()}
        if isinstance(chain := plan.models.get("creste_sensors"), SensorChain) else None,
        "run_wall_s_by_scope": driven.run_wall, "run_cpu_s_by_scope": run_cpu, "run_cpu_s": sum(run_cpu.values()),
        "runs_wall_s": driven.runs_wall_s, "wall_s": wall,
        "nir_ratio_to_geometric": {sp: {m: list(v) for m, v in d.items()} for sp, d in ratios.items()},
        "nir_ratio_creste_to_nocf": {sp: list(v) for sp, v in cf_ratios.items()},
        "table1": rows, "table3": rows3,
    }  # fmt: skip
    return atomic_save_json(plan.out / "summary.json", _json_safe(summary))


def _run_rows(logs: dict[tuple[str, str, int, int], MissionLog],
              metrics: dict[tuple[str, str, int, int], MissionMetrics]) -> list[dict[str, str]]:  # fmt: skip
    """One row per run (scope, mission, method, seed index), in a stable order: what a paired comparison
    between two evaluations of the same missions needs."""
    rows = []
    for key, mlog in sorted(logs.items()):
        (scope, method, _k, i), m = key, metrics[key]
        rows.append({
            "scope": scope, "mission": mlog.mission.name, "method": method, "seed_index": str(i),
            "distance_m": f"{m.distance_m:.1f}", "interventions": str(m.interventions), "traffic": str(m.traffic),
            "nir": f"{m.nir:.3f}", "pct_subgoals": f"{m.pct_subgoals:.1f}", "goal_reached": str(m.successes),
            "by_reason": ";".join(f"{r}:{n}" for r, n in sorted(m.by_reason.items())),
        })  # fmt: skip
    return rows


def _json_safe(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def _write_reason_table(pooled: Mapping[str, Mapping[str, MissionMetrics]], methods: Sequence[str],
                        stem: Path) -> dict[str, Path]:  # fmt: skip
    rows = []
    for label in _SPLIT_NAME.values():
        for method in methods:
            m = pooled.get(label, {}).get(method)
            if m is None:
                continue
            row = {"split": label, "method": METHOD_LABELS.get(method, method)}
            row |= {r: str(m.by_reason.get(r, 0)) for r in REASONS}
            row["robot_total"] = str(m.interventions)
            row |= {f"traffic_{r}": str(n) for r in REASONS if (n := m.traffic_by_reason.get(r, 0))}
            row["traffic_total"] = str(m.traffic)
            rows.append(row)
    if not rows:
        return {}
    cols = list(dict.fromkeys(k for r in rows for k in r))
    rows = [{c: r.get(c, "0") for c in cols} for r in rows]
    return _write_tables(rows, stem, "Interventions per reason (pooled over the split's missions and seeds)")
