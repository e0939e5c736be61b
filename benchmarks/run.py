"""One table of the deployed chain's stage latencies and ratios, from one run.

``python benchmarks/run.py [--presets lab paper] [--threads 2] [--repeats 5] [--no-compile] [--compile-presets lab] [--json F]``

For each preset it builds the runtime chain (:class:`creste_lab.runtime.CrestePipeline`) on one real
frame of the embedded world (the bundled sample for ``lab``, one live render for ``paper``) and times
each stage (preprocess, perception, reward, cost, plan) as the median of ``--repeats`` frames, in:

- fp32 eager (the baseline of every ratio);
- bf16 autocast (the AMX units of these CPUs);
- bf16 + channels-last;
- ``torch.compile`` of the CNN trunk and the reward (fp32, and bf16 + channels-last), when the
  compiler works here.

Then the fast kernels against their references, in the same run: the expected-depth soft splat
(vectorised vs the per-point loop reference), and soft value iteration (vectorised vs the per-state
reference) — which the runtime does *not* run at all (value iteration is training only).

The ``lab`` chain uses the shipped weights when present; ``paper`` an untrained model of the paper's
sizes (weights do not change the time). Numbers on a shared 2-core machine are noisy: the ratios
within one run are what to compare.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import statistics

import numpy as np
import torch
from timing import median_time_s

from creste_lab.config import get_preset
from creste_lab.encoder.config import encoder_config
from creste_lab.encoder.export import input_contract, load_exported
from creste_lab.encoder.model import CresteEncoder
from creste_lab.reward.config import get_reward_preset
from creste_lab.reward.msfcn import MultiScaleFCN
from creste_lab.runtime.pipeline import STAGES, CrestePipeline, RuntimeConfig


def _frame(preset: str):
    if preset == "lab":
        from creste_lab.data.coda import CodaDataset
        from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root

        return CodaDataset(sample_root()).frame(SAMPLE_SEQUENCE, 0)
    from creste_lab.runtime.sources import live_frames

    return next(live_frames("kamppi", preset=preset, num_frames=1))


def _models(preset: str, frame):
    pc = get_preset(preset)
    if preset == "lab":
        try:
            from creste_lab.runtime.weights import lab_weights
            from creste_lab.reward.train import load_checkpoint

            enc, contract = load_exported(lab_weights("encoder"))
            return enc, contract, load_checkpoint(lab_weights("reward")), pc, "shipped lab weights"
        except FileNotFoundError:
            pass
    torch.manual_seed(0)
    cfg = encoder_config(preset)
    enc = CresteEncoder(cfg, pc).eval()
    enc.rgbd.semantic_head = None
    contract = input_contract(enc, pc, frame.calib)
    reward = MultiScaleFCN(len(contract["outputs"]["y_bev"]), get_reward_preset(preset).msfcn).eval()
    return enc, contract, reward, pc, "untrained"


def _time_chain(pipe: CrestePipeline, frame, repeats: int, warmup: int) -> dict[str, float]:
    for _ in range(warmup):
        pipe.step(frame)
    rows = [pipe.step(frame).latency_ms for _ in range(repeats)]
    out = {s: statistics.median(r[s] for r in rows) for s in STAGES}
    out["total"] = statistics.median(sum(r.values()) for r in rows)
    return out


def chain_table(preset: str, repeats: int, compile_ok: bool) -> list[dict]:
    frame = _frame(preset)
    enc, contract, reward, pc, what = _models(preset, frame)
    variants = [("fp32 eager", RuntimeConfig()), ("bf16", RuntimeConfig(precision="bf16")),
                ("bf16 + channels-last", RuntimeConfig(precision="bf16", channels_last=True))]  # fmt: skip
    if compile_ok:
        variants += [("fp32 compiled", RuntimeConfig(compile=True)),
                     ("bf16 + cl compiled", RuntimeConfig(precision="bf16", channels_last=True, compile=True))]  # fmt: skip
    rows = []
    for name, rc in variants:
        pipe = CrestePipeline(copy.deepcopy(enc), contract, copy.deepcopy(reward), pc, rc)
        try:
            t = _time_chain(pipe, frame, repeats, warmup=3 if rc.compile else 1)
        except Exception as e:  # a compiler failure is reported, not fatal
            print(f"  {preset} {name}: failed ({type(e).__name__}: {str(e).splitlines()[0][:120]})")
            continue
        rows.append({"preset": preset, "variant": name, "weights": what, **t})
    return rows


def kernel_table(repeats: int) -> list[dict]:
    from creste_lab.encoder.splat import soft_splat, soft_splat_reference
    from creste_lab.reward.mdp import soft_value_iteration, soft_value_iteration_reference

    pc = get_preset("lab")
    g = torch.Generator().manual_seed(0)
    grid = pc.bev.grid
    n = (pc.camera.height_px // 4) * (pc.camera.width_px // 4)
    pts = torch.stack([torch.rand(1, n, generator=g) * 24 - 12, torch.rand(1, n, generator=g) * 24 - 12, torch.rand(1, n, generator=g) * 2.5 - 1.8], -1)
    feats = torch.randn(1, 32, n, generator=g)
    rows = []
    fast = 1e3 * median_time_s(lambda: soft_splat(pts, feats, grid), repeats)
    ref = 1e3 * median_time_s(lambda: soft_splat_reference(pts, feats, grid), 1)
    rows.append({"kernel": f"soft splat, lab ({n} points × 32 ch → {grid.rows}²)", "fast_ms": fast, "reference_ms": ref})
    r = -torch.rand(1, 24, 24, generator=g)
    fast = 1e3 * median_time_s(lambda: soft_value_iteration(r, max_iters=100, tol=None), repeats)
    ref = 1e3 * median_time_s(lambda: soft_value_iteration_reference(r.double(), max_iters=100, tol=None), 1)
    rows.append({"kernel": "soft value iteration, 24² × 100 iterations (training only)", "fast_ms": fast, "reference_ms": ref})
    return rows


def _compile_works() -> bool:
    try:
        f = torch.compile(lambda x: torch.relu(x) * 2)
        f(torch.randn(8))
        return True
    except Exception as e:  # pragma: no cover - toolchain dependent
        print(f"torch.compile unavailable here ({type(e).__name__}); compiled rows skipped")
        return False


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["lab", "paper"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--compile-presets", nargs="+", default=["lab"],
                    help="presets that also get the compiled rows (compiling the paper model takes many minutes on 2 cores)")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    compile_ok = (not args.no_compile) and _compile_works()
    print(f"threads {args.threads}, repeats {args.repeats}, torch {torch.__version__}")
    chain: list[dict] = []
    for p in args.presets:
        chain += chain_table(p, args.repeats, compile_ok and p in args.compile_presets)
    hdr = f"{'preset':6} {'variant':22} " + " ".join(f"{s:>10}" for s in (*STAGES, "total")) + f" {'Hz':>7} {'× fp32':>7}"
    print("\nstage latency, ms (median)\n" + hdr)
    for r in chain:
        base = next(b for b in chain if b["preset"] == r["preset"] and b["variant"] == "fp32 eager")
        print(f"{r['preset']:6} {r['variant']:22} " + " ".join(f"{r[s]:10.2f}" for s in (*STAGES, "total"))
              + f" {1e3 / r['total']:7.2f} {base['total'] / r['total']:7.2f}")  # fmt: skip
    kern = kernel_table(args.repeats)
    print("\nfast kernels vs references, ms")
    for k in kern:
        print(f"  {k['kernel']:62} fast {k['fast_ms']:9.2f}  reference {k['reference_ms']:10.2f}  ×{k['reference_ms'] / k['fast_ms']:,.0f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": args.threads, "chain": chain, "kernels": kern}, f, indent=1)


if __name__ == "__main__":
    main()
