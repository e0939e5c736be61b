"""Benchmark: Objectworld, the standard deep MaxEnt IRL benchmark, with the project's MS-FCN and IRL loss.

Run ``python benchmarks/bench_objectworld.py [--demos 32 128] [--seeds 3] [--iters 200] [--threads 1] [--rows ...]``.
For each number of demonstrations N and seed it builds one 32×32 Objectworld (50 objects, 2 colours, noise 0.3,
γ = 0.9; :mod:`creste_lab.reward.objectworld`), samples 128 expert trajectories of 8 states (N = 32 uses the
first 32 of them), a second random world for transfer, and trains:

- ``msfcn``: :class:`~creste_lab.reward.msfcn.MultiScaleFCN` (widths 8/8, 8/4, 8/8, linear head, no norm, every
  convolution 1×1) on the clipped continuous distance features with input noise 0.1, dihedral augmentation, the
  stationary γ-discounted soft policy, AdamW weight decay 1, reward prior λ = 0.01 (the defaults of
  :class:`~creste_lab.reward.objectworld.ObjectworldTrainConfig`);
- ``msfcn-paper``: the same with the paper's 5/3 kernels (what the receptive field costs);
- ``msfcn-prev``: the previous default (paper kernels, exact finite-horizon MaxEnt visitation, no weight decay,
  prior λ = 0.1);
- ``pointwise``: a width-one FCN (1×1 convolutions, Wulfmeier et al.'s Objectworld network, no trunk), the
  ``msfcn`` settings — what the MaxEnt machinery achieves without any spatial context;
- ``linear``: linear MaxEnt on the discrete features ``[d ≤ k]`` (the published linear baseline), same loss and
  exact finite-horizon visitation; ``linear-stat``: the same with the stationary soft policy of ``msfcn``;
- ``zero``: the zero reward (no learning), for scale.

Every row uses the same demonstrations, MDP and loss; ``--rows`` picks a subset (``zero`` is always shown).

It prints train and transfer EVD as mean ± std over the seeds, in the reward units of the brief (r ∈ {−1, 0, 1})
and ×5 (Levine's toolkit multiplies the reward by ``R_SCALE = 5``; the demonstrations and the learned policies do
not change, so every EVD scales by exactly 5), the training wall time, and the CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import time

import numpy as np
import torch

from creste_lab.reward.objectworld import (
    ObjectworldConfig,
    ObjectworldTrainConfig,
    expected_value_difference,
    make_objectworld,
    sample_demonstrations,
    train_objectworld,
)

LEVINE_R_SCALE = 5.0


def _cpu() -> str:
    name = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{name or 'unknown'} ({os.cpu_count()} logical CPUs, torch threads {torch.get_num_threads()})"


def _configs(iters: int) -> dict[str, ObjectworldTrainConfig]:
    base = ObjectworldTrainConfig(iters=iters)
    paper = dataclasses.replace(base.msfcn, kernels="paper")
    linear = ObjectworldTrainConfig(
        model="linear", lr=0.05, iters=iters, reward_l2=0.0, weight_decay=0.0, visitation="finite", vi_tol=1e-5
    )
    return {
        "msfcn": base,
        "msfcn-paper": dataclasses.replace(base, msfcn=paper),
        "msfcn-prev": dataclasses.replace(
            base, msfcn=paper, visitation="finite", vi_tol=1e-5, weight_decay=0.0, reward_l2=0.1
        ),
        "pointwise": dataclasses.replace(base, model="pointwise"),
        "linear": linear,
        "linear-stat": dataclasses.replace(linear, visitation="stationary", vi_tol=1e-4),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=int, nargs="+", default=[32, 128])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rows", nargs="+", default=None, help="subset of the rows (default: all)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    wcfg = ObjectworldConfig()
    configs = _configs(args.iters)
    if args.rows is not None:
        unknown = sorted(set(args.rows) - set(configs))
        if unknown:
            ap.error(f"unknown rows {unknown}; valid: {sorted(configs)}")
        configs = {k: v for k, v in configs.items() if k in args.rows}
    print(f"CPU: {_cpu()}")
    print(
        f"Objectworld {wcfg.size}x{wcfg.size}, {wcfg.n_objects} objects, C={wcfg.n_colours}, noise {wcfg.noise} "
        f"({wcfg.noise_model}), γ={wcfg.discount}; demos of 8 states; {args.iters} Adam steps; seeds {args.seeds}"
    )
    n_max = max(args.demos)
    results: dict[tuple[str, int], list[tuple[float, float]]] = {}
    walls: dict[str, list[float]] = {}
    t_all = time.perf_counter()
    for seed in range(args.seeds):
        world = make_objectworld(wcfg, np.random.default_rng([seed, 0]))
        transfer = make_objectworld(wcfg, np.random.default_rng([seed, 2]))
        all_demos = sample_demonstrations(world, n_max, np.random.default_rng([seed, 1]))
        for n in args.demos:
            demos = dataclasses.replace(all_demos, states=all_demos.states[:n], actions=all_demos.actions[:n])
            zero = np.zeros((wcfg.size, wcfg.size))
            results.setdefault(("zero", n), []).append(
                (expected_value_difference(world, zero), expected_value_difference(transfer, zero))
            )
            for name, cfg in configs.items():
                fit = train_objectworld(world, demos, cfg, rng=np.random.default_rng([seed, 3]))
                evd = (
                    expected_value_difference(world, fit.reward),
                    expected_value_difference(transfer, fit.predict(transfer)),
                )
                results.setdefault((name, n), []).append(evd)
                walls.setdefault(name, []).append(fit.wall_s)
                print(
                    f"  seed {seed} N={n:4d} {name:11s} train {evd[0]:.2f} transfer {evd[1]:.2f} ({fit.wall_s:.1f} s)",
                    flush=True,
                )
    total = time.perf_counter() - t_all

    def ms(v: list[float], k: float) -> str:
        sd = statistics.pstdev(v) if len(v) > 1 else 0.0
        return f"{k * statistics.fmean(v):5.2f} ± {k * sd:4.2f}"

    for label, k in (("r ∈ {−1, 0, 1}", 1.0), (f"×{LEVINE_R_SCALE:g} (Levine's R_SCALE)", LEVINE_R_SCALE)):
        print(f"\nEVD, {label}: mean ± std over {args.seeds} seeds")
        print(f"{'model':12s}" + "".join(f" | N={n:<4d} train   | N={n:<4d} transfer" for n in args.demos))
        for name in ["zero", *configs]:
            row = f"{name:12s}"
            for n in args.demos:
                v = results[(name, n)]
                row += f" | {ms([a for a, _ in v], k):13s} | {ms([b for _, b in v], k):16s}"
            print(row)
    per_run = ", ".join(f"{k} {statistics.median(v):.1f}" for k, v in walls.items())
    print(f"\nTraining wall time per run (s, median): {per_run}")
    print(f"Total wall time: {total:.0f} s")


if __name__ == "__main__":
    main()
