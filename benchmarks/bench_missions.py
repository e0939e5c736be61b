"""Navigation speed: one planning step, one cost-map build, and closed-loop mission simulation (ticks/s).

Prints median wall times (µs) of ``plan_step`` (31 truncated arcs + speed) on the lab grid, of the
oracle / geometric cost-map builds in a real area, of a whole ``Navigator.step``, and the simulation
speed of one mission per method (ticks per second, and the ratio to real time at 10 Hz).
Run: ``python benchmarks/bench_missions.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from timing import median_time_s

from creste_lab.config import get_preset
from creste_lab.eval.costs import AgentObstacles, GeometricCost, OracleCost, SimFrame
from creste_lab.eval.mission import make_missions, run_mission
from creste_lab.osm import read_osm
from creste_lab.planning.arcs import make_arcs
from creste_lab.planning.global_planner import build_walk_graph
from creste_lab.planning.navigator import CostMap, Navigator, NavObservation, plan_step
from creste_lab.sim.agents import AgentSet
from creste_lab.sim.areas import get_area
from creste_lab.sim.world import build_world


def _median_us(fn, repeats: int) -> float:
    return 1e6 * median_time_s(fn, repeats)


def main(repeats: int = 200) -> None:
    """Time the navigator's pieces and the mission loop; print one table."""
    grid = get_preset("lab").bev.grid
    rng = np.random.default_rng(0)
    arcs = make_arcs()
    rows: list[tuple[str, str]] = []

    cost = rng.random(grid.shape)
    lethal = np.zeros(grid.shape, bool)
    xy = grid.cell_centres()
    for cx, cy in rng.uniform([1, -4], [6, 4], (8, 2)):
        lethal |= np.hypot(xy[..., 0] - cx, xy[..., 1] - cy) < 0.3
    free = CostMap(cost, np.zeros(grid.shape, bool), grid)
    obst = CostMap(cost, lethal, grid)
    c = np.array([6.0, 1.0])
    rows.append(
        (
            "plan_step, lab 128x128, no lethal",
            f"{_median_us(lambda: plan_step(free, c, 0.8, arcs=arcs), repeats):.0f} µs",
        )
    )
    rows.append(
        (
            "plan_step, lab 128x128, 8 obstacles",
            f"{_median_us(lambda: plan_step(obst, c, 0.8, arcs=arcs), repeats):.0f} µs",
        )
    )

    osm = read_osm()
    world = build_world(get_area("kamppi"), resolution_m=0.2, seed=0, osm=osm)
    agents = AgentObstacles(AgentSet.spawn(world, np.random.default_rng(1), num_pedestrians=30, num_cars=10))
    missions = make_missions(world, build_walk_graph(osm, world.geo), np.random.default_rng(0), count=1)
    m = missions[0]
    frame = SimFrame(10.0, float(m.start_pose[0]), float(m.start_pose[1]), float(m.start_pose[2]))
    sources = {"oracle": OracleCost(world, grid, agents), "geometric": GeometricCost(world, grid, agents)}
    for name, src in sources.items():
        rows.append(
            (
                f"{name} cost map (kamppi, 30 peds + 10 cars)",
                f"{_median_us(lambda src=src: src(frame), repeats):.0f} µs",
            )
        )
        nav = Navigator(src, m.subgoals_xy_m)
        obs = NavObservation(10.0, m.start_pose[:2], float(m.start_pose[2]), 0.5, frame)
        rows.append(
            (
                f"Navigator.step with {name} cost",
                f"{_median_us(lambda nav=nav, obs=obs: nav.step(obs), repeats):.0f} µs",
            )
        )
    for name, src in sources.items():
        t0 = time.perf_counter()
        log = run_mission(world, m, src, np.random.default_rng(2), agents=agents)
        dt = time.perf_counter() - t0
        n = len(log.t_s)
        rows.append(
            (
                f"mission {m.length_m:.0f} m, {name}: {n} ticks in {dt:.2f} s",
                f"{n / dt:.0f} ticks/s (x{n * 0.1 / dt:.0f} real time)",
            )
        )
    w = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"{k:<{w}}  {v}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    main(ap.parse_args().repeats)
