"""Planner speed: one local-planner step (score_arcs + choose_arc), the global route, and the helpers.

Prints a table of median wall times (µs) over repeated calls, and the fast/reference ratio of the
arc scorer. Run: ``python benchmarks/bench_planner.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from timing import median_time_s

from creste_lab.geometry import BevGrid
from creste_lab.osm import read_osm
from creste_lab.planning.arcs import ArcSet, choose_arc, make_arcs, score_arcs, score_arcs_reference
from creste_lab.planning.global_planner import SubgoalTracker, build_walk_graph, carrot, densify, route
from creste_lab.planning.speed import next_speed, time_optimal_profile


def _median_us(fn, repeats: int) -> float:
    return 1e6 * median_time_s(fn, repeats)


def _local_rows(
    name: str, grid: BevGrid, arcs: ArcSet, rng: np.random.Generator, repeats: int, with_reference: bool
) -> list[tuple[str, float]]:
    """Timings of one local-planner step on a random cost map, without and with 8 obstacles."""
    cost = rng.random(grid.shape)
    lethal = np.zeros(grid.shape, bool)
    xy = grid.cell_centres()
    for cx, cy in rng.uniform([1, -4], [6, 4], (8, 2)):  # eight 0.6 m obstacles ahead
        lethal |= np.hypot(xy[..., 0] - cx, xy[..., 1] - cy) < 0.3
    carrot_xy = np.array([6.0, 1.0])
    free = _median_us(lambda: choose_arc(score_arcs(cost, arcs, grid, carrot_xy)), repeats)
    fast = _median_us(lambda: choose_arc(score_arcs(cost, arcs, grid, carrot_xy, lethal=lethal)), repeats)
    rows = [
        (f"score_arcs + choose_arc, {name}, no lethal", free),
        (f"score_arcs + choose_arc, {name}, 8 obstacles", fast),
    ]
    if with_reference:
        ref = _median_us(
            lambda: score_arcs_reference(cost, arcs, grid, carrot_xy, lethal=lethal), max(3, repeats // 50)
        )
        rows.append((f"score_arcs_reference, {name}, 8 obstacles (x{ref / fast:.0f} slower)", ref))
    return rows


def main(repeats: int = 200) -> None:
    """Time the planner's pieces and print one table."""
    rng = np.random.default_rng(0)
    arcs = make_arcs()
    rows: list[tuple[str, float]] = []

    for name, grid in (
        ("lab 128x128 @0.2 m", BevGrid.centred(128, 128, 0.2)),
        ("paper 256x256 @0.1 m", BevGrid.centred(256, 256, 0.1)),
    ):
        rows += _local_rows(name, grid, arcs, rng, repeats, with_reference=grid.rows == 128)

    t0 = time.perf_counter()
    osm = read_osm()
    t_read = time.perf_counter() - t0
    t0 = time.perf_counter()
    wg = build_walk_graph(osm)
    t_build = time.perf_counter() - t0
    rows.append(("read_osm (Helsinki, cached after the first call)", 1e6 * t_read))
    rows.append((f"build_walk_graph ({wg.num_nodes} nodes, {wg.num_edges} edges)", 1e6 * t_build))
    a, b = (24.9410, 60.1690), (24.9480, 60.1720)
    r = route(wg, a, b)
    rows.append((f"route, {r.length_m:.0f} m (snap + A*)", _median_us(lambda: route(wg, a, b), max(10, repeats // 10))))
    far = route(wg, (24.9370, 60.1660), (24.9520, 60.1780))
    rows.append(
        (
            f"route, {far.length_m:.0f} m (snap + A*)",
            _median_us(lambda: route(wg, (24.9370, 60.1660), (24.9520, 60.1780)), max(10, repeats // 10)),
        )
    )
    rows.append(("densify (10 m)", _median_us(lambda: densify(r, 10.0), repeats)))
    sg = densify(r, 10.0)
    tr = SubgoalTracker(sg)
    p = sg[3] + 0.5
    rows.append(("SubgoalTracker.update", _median_us(lambda: tr.update(p), repeats)))
    rows.append(("carrot", _median_us(lambda: carrot(p, 0.3, sg[5]), repeats)))
    rows.append(("time_optimal_profile (20 m, dt 0.1 s)", _median_us(lambda: time_optimal_profile(20.0), repeats)))
    rows.append(("next_speed", _median_us(lambda: next_speed(5.0, 0.7), repeats)))

    width = max(len(n) for n, _ in rows)
    print(f"{'operation'.ljust(width)}  median µs")
    print(f"{'-' * width}  ---------")
    for n, us in rows:
        print(f"{n.ljust(width)}  {us:9.1f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    main(parser.parse_args().repeats)
