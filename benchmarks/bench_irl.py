"""Benchmark: one full counterfactual-IRL training step at the ``paper`` and ``lab`` sizes.

Run ``python benchmarks/bench_irl.py`` (2 torch threads by default). A step is what
:func:`creste_lab.reward.train.train_reward_model` does per batch:

1. the structured BEV (paper: 40 × 256 × 256 encoder output; lab: 17 × 128 × 128 ground truth) is
   max-pooled to 0.2 m and cropped to the forward half (64 × 128) — :func:`reward_grid`;
2. MS-FCN forward (paper or lab widths);
3. soft value iteration, exactly ``--vi-iters`` backups (100; no early stop), under ``no_grad``;
4. expected visitation, ``--horizon`` steps (50), under ``no_grad``;
5. L_IRL with α = 0.5 and a counterfactual per sample, the gradient penalty (double backward) and the
   smoothness penalty, backward, AdamW step.

It prints the median time of each part and of the whole step over ``--repeats`` steps after a
warm-up, and the process CPU time of a step (``cpu``: on a machine shared with other jobs,
wall time with 2 threads is dominated by waiting for the second core, so run it on a quiet
machine, or with ``--threads 1`` where ``cpu`` ≈ wall is the single-core cost).
Targets: paper size, batch 8, 100 VI iterations, 50 visitation steps ≤ 2.5 s on 2 cores; lab Phase I on
5,000 windows for the preset's epochs ≤ 30 min (printed as windows per second and projected minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import statistics
import time

import torch

from creste_lab.config import get_preset
from creste_lab.reward.bev_inputs import reward_input_from_bev
from creste_lab.reward.config import get_reward_preset, reward_grid
from creste_lab.reward.irl import gradient_penalty, irl_visitation_loss, smoothness_penalty, solve_policy
from creste_lab.reward.msfcn import MultiScaleFCN


def _step(preset: str, batch: int, channels: int, vi_iters: int, horizon: int, repeats: int,
          gp_weight: float | None = None) -> dict[str, float]:  # fmt: skip
    spec = reward_grid(get_preset(preset).bev)
    cfg = get_reward_preset(preset, quick=False)
    irl = dataclasses.replace(cfg.irl, vi_iters=vi_iters, vi_tol=None, horizon=horizon, alpha=0.5)
    if gp_weight is not None:
        irl = dataclasses.replace(irl, grad_penalty_weight=gp_weight)
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    model = MultiScaleFCN(channels, cfg.msfcn)
    opt = torch.optim.AdamW(model.parameters(), lr=irl.lr, weight_decay=irl.weight_decay)
    H, W = spec.grid.shape
    bev = torch.rand(batch, channels, spec.bev.rows, spec.bev.cols, generator=g)
    expert = torch.zeros(batch, H, W)
    expert[:, H // 2 :, W // 2] = 1.0
    cf = torch.zeros(batch, H, W)
    cf[:, H // 2 :, W // 2 + 6] = 1.0
    start = torch.tensor([[H - 1, W // 2]] * batch)
    goal = torch.tensor([[H // 2, W // 2]] * batch)
    mask = torch.from_numpy(spec.fov_mask())
    parts: dict[str, list[float]] = {k: [] for k in ("input", "forward", "vi+visitation", "loss+backward+step", "total")}
    cpu: list[float] = []
    for rep in range(repeats + 1):
        c0 = time.process_time()
        t0 = time.perf_counter()
        x = reward_input_from_bev(bev, spec).requires_grad_(True)
        t1 = time.perf_counter()
        r = model(x)
        t2 = time.perf_counter()
        _, visits = solve_policy(r, start, goal, irl, mask=mask)
        t3 = time.perf_counter()
        loss = irl_visitation_loss(r, expert, visits, cf, alpha=irl.alpha, mask=mask,
                                   normalize=irl.visitation == "distribution")  # fmt: skip
        if irl.grad_penalty_weight > 0:
            loss = loss + irl.grad_penalty_weight * gradient_penalty(r, x, mask=mask)
        loss = loss + irl.smooth_weight * smoothness_penalty(r, mask=mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        t4 = time.perf_counter()
        c4 = time.process_time()
        if rep == 0:
            continue  # warm-up
        cpu.append(c4 - c0)
        for k, v in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t4 - t0)):
            parts[k].append(v)
    out = {k: statistics.median(v) for k, v in parts.items()}
    out["cpu"] = statistics.median(cpu)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--vi-iters", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=50)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"CPU {_cpu_model()} ({platform.machine()}); flags: {_cpu_flags()}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; batch {args.batch}, "
          f"{args.vi_iters} VI iterations, {args.horizon} visitation steps")
    for preset, channels, gp in (("paper", 40, None), ("lab", 17, None), ("lab", 17, 0.0)):
        t = _step(preset, args.batch, channels, args.vi_iters, args.horizon, args.repeats, gp)
        detail = "  ".join(f"{k} {1e3 * v:7.1f} ms" for k, v in t.items())
        tag = "" if gp is None else " no GP"
        wps = args.batch / t["total"]
        print(f"{preset:>5} ({channels} ch{tag}): {detail}  -> {wps:.1f} windows/s")
        if preset == "paper":
            verdict = "OK" if t["total"] <= 2.5 else "OVER"
            print(f"       target: full step <= 2.5 s -> {t['total']:.2f} s  [{verdict}]")
        elif gp is None:
            ep = get_reward_preset("lab", quick=False).irl.epochs
            minutes = 5000 * ep / wps / 60
            verdict = "OK" if minutes <= 30 else "OVER"
            print(f"       target: Phase I on 5,000 lab windows x {ep} epochs <= 30 min -> {minutes:.1f} min  [{verdict}]")


def _cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _cpu_flags() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return " ".join(f for f in ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16") if f in have) or "-"
    except OSError:
        pass
    return "unknown"


if __name__ == "__main__":
    main()
