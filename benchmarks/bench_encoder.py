"""Benchmark: per-stage inference latency of the encoder at both presets, fp32 vs bf16 (CPU autocast).

Run ``python benchmarks/bench_encoder.py [--presets lab paper] [--threads 2]``. For each preset it
times, on one untrained model in eval mode with batch 1: ``f_rgbd`` (trunk + decoder + heads), the
lift + splat (soft and depth-distribution, and the soft splat with ``lift_depth="lidar"``), and ``f_bev``, in fp32 and under
``torch.autocast("cpu", dtype=torch.bfloat16)``, plus the whole forward (soft splat), and prints the
bf16 / fp32 speed-up of each stage and each stage's share of the forward — ratios from one run, which
survive a shared machine's noise better than the absolute times. These CPUs have AMX (``amx_bf16``);
convolutions gain less than matmuls. Timings on a shared machine are noisy: run it twice.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses

import numpy as np
import torch
from timing import median_time_s

from creste_lab.config import get_preset
from creste_lab.encoder.config import encoder_config
from creste_lab.encoder.model import CresteEncoder, feature_p2p
from creste_lab.geometry import T_CAM_FROM_ROBOT_AXES, intrinsics_from_fov, rot_y, se3
from creste_lab.types import Calibration


def _calib(pc) -> Calibration:
    cam = pc.camera
    K = intrinsics_from_fov(cam.width_px, cam.height_px, cam.hfov_deg)
    T_lidar_cam = se3(rot_y(np.radians(pc.rig.camera_pitch_deg)), pc.rig.camera_offset_m) @ np.linalg.inv(T_CAM_FROM_ROBOT_AXES)
    return Calibration(K, cam.width_px, cam.height_px, np.linalg.inv(T_lidar_cam))


def bench(preset: str, repeats: int) -> None:
    pc = get_preset(preset)
    cfg = encoder_config(preset)
    torch.manual_seed(0)
    model = CresteEncoder(cfg, pc).eval()
    dist_model = CresteEncoder(dataclasses.replace(cfg, splat=dataclasses.replace(cfg.splat, mode="distribution")), pc).eval()
    lidar_model = CresteEncoder(dataclasses.replace(cfg, splat=dataclasses.replace(cfg.splat, lift_depth="lidar")), pc).eval()
    H, W = pc.camera.height_px, pc.camera.width_px
    rgb = torch.rand(1, 3, H, W)
    depth = torch.rand(1, 1, H, W) * 10 * (torch.rand(1, 1, H, W) < 0.05)
    p2p = torch.tensor(feature_p2p(_calib(pc))).float()[None]
    print(f"preset {preset}: image {H}×{W}, BEV {pc.bev.grid.rows}², z_rgbd {cfg.rgbd.feature_channels} ch, splat {cfg.splat.channels} ch")
    with torch.no_grad():
        r = model.rgbd(rgb, depth)
        bev_in = model.splat(r, r.features, p2p)[0]
        dist_model._plan(p2p, *r.features.shape[-2:])  # the plan is built once per calibration
        stages = {
            "f_rgbd": lambda: model.rgbd(rgb, depth),
            "lift+soft splat": lambda: model.splat(r, r.features, p2p),
            "lift+distribution": lambda: dist_model.splat(r, r.features, p2p),
            "lift (lidar)+soft": lambda: lidar_model.splat(r, r.features, p2p, depth),
            "f_bev": lambda: model.bev_net(bev_in),
            "forward (soft)": lambda: model(rgb, depth, p2p),
        }
        table = {}
        for name, fn in stages.items():
            res = {}
            for dtype in ("fp32", "bf16"):
                ctx = torch.autocast("cpu", dtype=torch.bfloat16) if dtype == "bf16" else contextlib.nullcontext()

                def run(fn=fn, ctx=ctx):
                    with ctx:
                        fn()

                try:
                    res[dtype] = median_time_s(run, repeats)
                except RuntimeError as e:  # e.g. a sparse op without a bf16 kernel
                    res[dtype] = float("nan")
                    print(f"  {name} {dtype}: {type(e).__name__}: {str(e)[:80]}")
            table[name] = res
            print(f"  {name:18s} fp32 {res['fp32'] * 1e3:9.1f} ms   bf16 {res['bf16'] * 1e3:9.1f} ms   speed-up {res['fp32'] / res['bf16']:.2f}×")
        whole = table["forward (soft)"]
        shares = ", ".join(f"{n} {table[n]['fp32'] / whole['fp32']:.0%}/{table[n]['bf16'] / whole['bf16']:.0%}" for n in ("f_rgbd", "lift+soft splat", "f_bev"))
        print(f"  share of the forward (fp32/bf16): {shares}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["lab", "paper"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    for p in args.presets:
        bench(p, args.repeats)
    print(f"machine load average (1 min): {open('/proc/loadavg').read().split()[0]} on {torch.get_num_threads()} threads")


if __name__ == "__main__":
    main()
