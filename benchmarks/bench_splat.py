"""Benchmark: lift-splat pooling at the ``paper`` size, fast kernels vs the baselines, in one run.

Run ``python benchmarks/bench_splat.py`` (2 torch threads by default). It prints, for the
depth-distribution lift (19,584 feature pixels × 128 depth bins × 96 channels into a 256² grid):

1. forward time of the precomputed sparse scatter (:func:`depth_lift_splat`), of a filtered
   ``index_add_`` over the materialised (N·D, C) volume and of LSS's cumsum trick, and the ratios;
2. forward + backward time of the sparse scatter;
3. the extra memory of each forward (peak RSS growth over the inputs, each measured in a fresh
   process), and the ratio fast / index_add;

and the forward time of the expected-depth bilinear soft splat (:func:`soft_splat`).
All three depth-lift kernels get the same precomputed geometry (cells and keep mask), so only the
pooling is timed. Issue targets: fast ≥ 5× index_add_, ≥ 20× cumsum, ≤ 0.25× index_add_'s extra
memory; soft splat ≤ 15 ms forward. Timings on a shared machine are noisy: run it twice.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from collections.abc import Callable

import numpy as np
import torch
from timing import median_time_s

from creste_lab.config import get_preset
from creste_lab.encoder.splat import (
    DepthBins,
    build_depth_lift_plan,
    depth_lift_cells,
    depth_lift_splat,
    depth_lift_splat_cumsum,
    depth_lift_splat_index_add,
    expected_points,
    soft_splat,
)
from creste_lab.geometry import T_CAM_FROM_ROBOT_AXES, intrinsics_from_fov, pixel_to_lidar_matrix, rot_y, se3


def _setup():
    cfg = get_preset("paper")
    H, W = cfg.camera.height_px // 4, cfg.camera.width_px // 4  # 128 × 153 = 19,584 feature pixels
    K = intrinsics_from_fov(cfg.camera.width_px, cfg.camera.height_px, cfg.camera.hfov_deg)
    T_lidar_cam = se3(rot_y(np.radians(cfg.rig.camera_pitch_deg)), cfg.rig.camera_offset_m) @ np.linalg.inv(T_CAM_FROM_ROBOT_AXES)
    p2p = torch.tensor(pixel_to_lidar_matrix(K, np.linalg.inv(T_lidar_cam), 4.0))[None]
    bins = DepthBins(0.3, 25.6, 128)
    grid = cfg.bev.grid
    g = torch.Generator().manual_seed(0)
    probs = torch.softmax(torch.randn(1, bins.num, H, W, generator=g), 1)
    feats = torch.randn(1, 96, H, W, generator=g)
    return H, W, p2p, bins, grid, probs, feats


def _kernels(H, W, p2p, bins, grid, probs, feats) -> dict[str, Callable[[], object]]:
    plan = build_depth_lift_plan(p2p, H, W, bins, grid)
    ck = depth_lift_cells(p2p, H, W, bins, grid)
    return {
        "fast": lambda: depth_lift_splat(probs, feats, plan).contiguous(),
        "index_add": lambda: depth_lift_splat_index_add(probs, feats, ck, grid).contiguous(),
        "cumsum": lambda: depth_lift_splat_cumsum(probs, feats, ck, grid).contiguous(),
    }


def _status_kib(field: str) -> int:
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def _memory_worker(name: str, threads: int, q) -> None:
    torch.set_num_threads(threads)
    H, W, p2p, bins, grid, probs, feats = _setup()
    fn = _kernels(H, W, p2p, bins, grid, probs, feats)[name]
    before = _status_kib("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:  # Linux: "5" resets the peak RSS (VmHWM) to the current RSS
        f.write("5")
    fn()
    q.put((_status_kib("VmHWM") - before) / 1024.0)  # MiB


def _extra_memory_mib(name: str, threads: int) -> float:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_memory_worker, args=(name, threads, q))
    p.start()
    out = q.get()
    p.join()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    H, W, p2p, bins, grid, probs, feats = _setup()
    t = time.perf_counter()
    plan = build_depth_lift_plan(p2p, H, W, bins, grid)
    t_plan = time.perf_counter() - t
    print(f"depth-distribution lift at the paper size: {H * W} px × {bins.num} bins × {feats.shape[1]} ch → {grid.rows}×{grid.cols}")
    print(f"  plan: {plan.src.numel():,} kept (pixel, bin) pairs of {H * W * bins.num:,}, {plan.num_entries:,} sparse entries, built in {t_plan:.2f} s (once per calibration)")
    ks = _kernels(H, W, p2p, bins, grid, probs, feats)
    times = {"fast": median_time_s(ks["fast"], args.repeats), "index_add": median_time_s(ks["index_add"], 2), "cumsum": median_time_s(ks["cumsum"], 2)}
    for k, v in times.items():
        print(f"  forward {k:10s} {v * 1e3:9.1f} ms")
    print(f"  ratio index_add / fast = {times['index_add'] / times['fast']:.1f}×   (target ≥ 5×)")
    print(f"  ratio cumsum / fast    = {times['cumsum'] / times['fast']:.1f}×   (target ≥ 20×)")
    p, f = probs.clone().requires_grad_(), feats.clone().requires_grad_()
    go = torch.randn(1, feats.shape[1], grid.rows, grid.cols)

    def fwd_bwd() -> None:
        p.grad = f.grad = None
        (depth_lift_splat(p, f, plan) * go).sum().backward()

    print(f"  forward+backward fast  {median_time_s(fwd_bwd, args.repeats) * 1e3:9.1f} ms")
    mem = {k: _extra_memory_mib(k, args.threads) for k in ("fast", "index_add", "cumsum")}
    for k, v in mem.items():
        print(f"  extra memory {k:10s} {v:9.1f} MiB")
    print(f"  memory fast / index_add = {mem['fast'] / max(mem['index_add'], 1e-9):.3f}   (target ≤ 0.25)")
    depth = bins.expected_depth(probs)
    pts = expected_points(depth, p2p.float())
    fpts = feats.reshape(1, feats.shape[1], H * W)
    t_soft = median_time_s(lambda: soft_splat(pts, fpts, grid), args.repeats)
    print(f"expected-depth bilinear soft splat ({H * W} points × {feats.shape[1]} ch): forward {t_soft * 1e3:.1f} ms   (target ≤ 15 ms)")
    print(f"machine load average (1 min): {open('/proc/loadavg').read().split()[0]} on {torch.get_num_threads()} threads")


if __name__ == "__main__":
    main()
