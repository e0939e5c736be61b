"""Benchmark: soft value iteration and state visitation, fast kernels vs the per-state loop references.

Run ``python benchmarks/bench_mdp.py`` (2 torch threads). One run prints:

1. per-iteration soft-VI time and per-step visitation time of the fast kernels at the ``lab``
   reward size (64×128, batch 10) and the ``paper`` sizes (256×256, batch 1 and 8), against the
   loop references. The references are timed on a small grid and scaled per state (their cost is
   linear in the number of cells, which the 64×64 row checks), and against the plain
   out-of-place conv + logsumexp backup that autograd uses;
2. the issue's budget: 100 VI iterations + 50 visitation steps at batch 8 on 256×256;
3. backups needed to reach ``tol = 1e-3`` at γ = 0.99 (what a converged solve costs).

``--compile`` also times a ``torch.compile``-d functional backup (compilation takes tens of seconds).
Targets (issue): on 256², batch 1, ≤ 1.2 ms per VI iteration, ≤ 1 ms per visitation step,
≥ 50× faster than the per-state loop; budget ≤ 2.5 s.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F
from timing import median_time_s

from creste_lab.reward.mdp import (
    ACTION_DELTAS,
    cells_to_distribution,
    cells_to_mask,
    soft_value_iteration,
    soft_value_iteration_reference,
    state_visitation,
    state_visitation_reference,
    transition_kernel,
)


def _problem(
    B: int, H: int, W: int, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    reward = F.avg_pool2d(torch.rand(B, 1, H, W, generator=g), 5, 1, 2)[:, 0].to(dtype) * 3.0
    goal = cells_to_mask(torch.tensor([[H // 8, W // 2]] * B), H, W)
    start = cells_to_distribution(torch.tensor([[H - 1, W // 2]] * B), H, W, dtype=dtype)
    return reward, goal, start


def _functional_backup(U: torch.Tensor, r: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    return torch.logsumexp(F.conv2d(U[:, None], K, padding=1) + r[:, None], dim=1)


def _sliced_backup(U: torch.Tensor, r: torch.Tensor, discount: float, slip: float) -> torch.Tensor:
    H, W = U.shape[1:]
    Up = F.pad(U, (1, 1, 1, 1))
    N = torch.stack([Up[:, 1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W] for dr, dc in ACTION_DELTAS], 1)
    ev = (1 - slip) * N + slip / 2 * (N.roll(1, 1) + N.roll(-1, 1))
    return torch.logsumexp(r[:, None] + discount * ev, dim=1)


def reference_cost_per_state(repeats: int) -> tuple[float, float, float]:
    """Seconds per cell of one reference VI backup and one reference visitation step (32×32), and
    the per-cell VI cost measured at 64×64 (linearity check)."""
    r, goal, start = _problem(1, 32, 32, torch.float64)
    with torch.no_grad():
        vi = median_time_s(lambda: soft_value_iteration_reference(r, goal, max_iters=1, tol=None), repeats) / (32 * 32)
        policy = soft_value_iteration(r, goal, max_iters=20, tol=None)
        vis = median_time_s(lambda: state_visitation_reference(policy, start, horizon=2), repeats) / (2 * 32 * 32)
        r64, goal64, _ = _problem(1, 64, 64, torch.float64)
        vi64 = median_time_s(lambda: soft_value_iteration_reference(r64, goal64, max_iters=1, tol=None), 1) / (64 * 64)
    return vi, vis, vi64


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per measurement (median)")
    parser.add_argument("--iters", type=int, default=100, help="VI backups per timed solve")
    parser.add_argument("--compile", action="store_true", help="also time a torch.compile-d functional backup")
    args = parser.parse_args()
    torch.set_num_threads(2)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, slip 0.2, γ 0.99")

    ref_vi, ref_vis, ref_vi64 = reference_cost_per_state(max(1, args.repeats // 2))
    print(
        f"reference per cell: VI backup {ref_vi * 1e6:.1f} µs (32²), {ref_vi64 * 1e6:.1f} µs (64²); "
        f"visitation step {ref_vis * 1e6:.1f} µs (32²)"
    )

    sizes = [("lab", 10, 64, 128), ("paper", 1, 256, 256), ("paper", 8, 256, 256)]
    if args.compile:
        compiled = torch.compile(_sliced_backup, dynamic=False)
    header = (
        f"{'preset':<6} {'B':>2} {'H×W':>8} | {'VI fast':>8} {'VI ref':>9} {'ratio':>7} {'conv+lse':>8} {'ratio':>5}"
        f"{' compiled':>9} | {'vis fast':>8} {'vis ref':>9} {'ratio':>7}"
    )
    print("\nper-iteration soft VI / per-step visitation, ms (ref = per-state loop, scaled per cell)")
    print(header)
    print("-" * len(header))
    for preset, B, H, W in sizes:
        reward, goal, start = _problem(B, H, W)
        cells = B * H * W
        with torch.no_grad():
            solve = lambda: soft_value_iteration(reward, goal, max_iters=args.iters, tol=None)  # noqa: E731
            vi = median_time_s(solve, args.repeats) / args.iters
            policy = soft_value_iteration(reward, goal, max_iters=args.iters, tol=None)
            vis = median_time_s(lambda: state_visitation(policy, start, horizon=50), args.repeats) / 50
            K = 0.99 * transition_kernel(0.2)
            U = policy.V - policy.exit_value[:, None, None]
            func = median_time_s(lambda: _functional_backup(U, reward, K), args.repeats * 4)
            comp = ""
            if args.compile:
                comp = f"{median_time_s(lambda: compiled(U, reward, 0.99, 0.2), args.repeats * 4) * 1e3:9.3f}"
        print(
            f"{preset:<6} {B:>2} {f'{H}×{W}':>8} | {vi * 1e3:8.3f} {ref_vi * cells * 1e3:9.1f}"
            f" {ref_vi * cells / vi:6.0f}×"
            f" {func * 1e3:8.3f} {func / vi:4.1f}×{comp:>9} | {vis * 1e3:8.3f} {ref_vis * cells * 1e3:9.1f}"
            f" {ref_vis * cells / vis:6.0f}×"
        )

    print("\nbudget: 100 VI iterations + 50 visitation steps (target ≤ 2.5 s at paper size, batch 8)")
    for preset, B, H, W in [("paper", 8, 256, 256), ("lab", 10, 64, 128)]:
        reward, goal, start = _problem(B, H, W)

        def solve() -> None:
            with torch.no_grad():
                state_visitation(soft_value_iteration(reward, goal, max_iters=100, tol=None), start, horizon=50)

        print(f"  {preset:<6} B={B:<2} {H}×{W}: {median_time_s(solve, max(1, args.repeats // 2)):.3f} s")

    print("\nconvergence: backups to tol = 1e-3 (max |ΔV|, checked every 10), γ = 0.99")
    reward, goal, _ = _problem(10, 64, 128)
    for name, g in (("goal", goal), ("no goal", None)):
        t0 = time.perf_counter()
        with torch.no_grad():
            p = soft_value_iteration(reward, g, max_iters=5000, tol=1e-3)
        print(f"  lab B=10 {name:<8}: {p.iters} backups, {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
