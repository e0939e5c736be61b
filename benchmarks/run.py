"""One table of the deployed chain's stage latencies and ratios, from one run.

``python benchmarks/run.py [--presets lab paper] [--threads 2] [--repeats 5] [--no-compile] [--compile-presets lab] [--json F]``

It prints the machine first (CPU model, the flags that matter — AVX-512, VNNI, bf16, AMX — torch's CPU
kernel level, CUDA) and this machine's convolution peak with the run's thread count: the fp32 GFLOP/s of
one large 3×3 convolution (128 → 128 channels on 64 × 64, the faster of NCHW and NHWC), and the bf16 one
where the CPU has bf16 units.

For each preset it builds the runtime chain (:class:`creste_lab.runtime.CrestePipeline`) on one real
frame of the embedded world (the bundled sample for ``lab``, one live render for ``paper``) and times
each stage (preprocess, perception, reward, cost, plan) as the median of ``--repeats`` frames, in:

- fp32 eager (the baseline of every ratio);
- fp32 + channels-last;
- bf16 autocast (fast only with bf16 units: AMX or AVX-512-BF16);
- bf16 + channels-last;
- ``auto`` (the default: the start-up probe of :mod:`creste_lab.runtime.precision` picks one of the
  above; the row names its choice and the probe's time);
- ``torch.compile`` of the CNN trunk and the reward (fp32, and bf16 + channels-last), when the
  compiler works here.

Each row also gives the convolutions' share of the machine's peak: the chain's convolution FLOPs per
frame (``torch.utils.flop_counter``, perception + reward) over the perception + reward time, divided by
the fp32 peak (bf16 rows on AMX machines can exceed 100 % of it).

Then the fast kernels against their references, in the same run: the expected-depth soft splat
(vectorised vs the per-point loop reference), and soft value iteration (vectorised vs the per-state
reference) — which the runtime does *not* run at all (value iteration is training only).

The ``lab`` chain uses the shipped weights when present; ``paper`` an untrained model of the paper's
sizes (weights do not change the time). Numbers on a shared 2-core machine are noisy: the ratios
within one run are what to compare.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import statistics
import time
from collections.abc import Sequence

import torch
from timing import median_time_s

from creste_lab.config import get_preset
from creste_lab.encoder.config import encoder_config
from creste_lab.encoder.export import input_contract, load_exported
from creste_lab.encoder.model import CresteEncoder
from creste_lab.reward.config import get_reward_preset
from creste_lab.reward.msfcn import MultiScaleFCN
from creste_lab.runtime.pipeline import STAGES, CrestePipeline, RuntimeConfig
from creste_lab.runtime.precision import clear_cache, machine_info


def _frame(preset: str):
    if preset == "lab":
        from creste_lab.data.coda import CodaDataset
        from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root

        return CodaDataset(sample_root()).frame(SAMPLE_SEQUENCE, 0)
    from creste_lab.sim.generate import live_frames

    return next(live_frames("kamppi", preset=preset, num_frames=1))


def _models(preset: str, frame):
    pc = get_preset(preset)
    if preset == "lab":
        try:
            from creste_lab.reward.train import load_checkpoint
            from creste_lab.runtime.weights import lab_weights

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


def conv_peak_gflops(dtype: torch.dtype = torch.float32, repeats: int = 5) -> float:
    """GFLOP/s of one large 3×3 convolution (1 × 128 × 64 × 64 → 128 channels), the faster memory format.

    2 · C_in · C_out · 9 · H · W FLOPs (one multiply-add = 2); a compute-bound shape, so its rate is close
    to what the machine's convolution kernels can reach with the current thread count.
    """
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, 128, 64, 64, generator=g)
    conv = torch.nn.Conv2d(128, 128, 3, padding=1, bias=False).eval()
    flops = 2 * 128 * 128 * 9 * 64 * 64
    best = 0.0
    for fmt in (torch.contiguous_format, torch.channels_last):
        c, xi = copy.deepcopy(conv).to(memory_format=fmt), x.contiguous(memory_format=fmt)
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if dtype == torch.bfloat16 else contextlib.nullcontext()
        with torch.inference_mode(), ctx:
            best = max(best, flops / median_time_s(lambda: c(xi), repeats) / 1e9)
    return best


def conv_flops(pipe: CrestePipeline, frame) -> float:
    """Convolution FLOPs of one frame's perception + reward (fp32; 2 per multiply-add)."""
    from torch.utils.flop_counter import FlopCounterMode

    inputs = pipe.preprocess(frame)
    with FlopCounterMode(display=False) as fc, torch.inference_mode():
        pipe.reward(pipe.perceive(*inputs))
    return float(sum(n for op, n in fc.get_flop_counts()["Global"].items() if "convolution" in str(op)))


def chain_table(preset: str, repeats: int, compile_ok: bool, only: Sequence[str] | None = None) -> list[dict]:
    frame = _frame(preset)
    enc, contract, reward, pc, what = _models(preset, frame)
    variants = [("fp32 eager", RuntimeConfig(precision="fp32")), ("fp32 + channels-last", RuntimeConfig(precision="fp32", channels_last=True)),
                ("bf16", RuntimeConfig(precision="bf16")), ("bf16 + channels-last", RuntimeConfig(precision="bf16", channels_last=True)),
                ("auto", RuntimeConfig(precision="auto"))]  # fmt: skip
    if compile_ok:
        variants += [("fp32 compiled", RuntimeConfig(precision="fp32", compile=True)),
                     ("bf16 + cl compiled", RuntimeConfig(precision="bf16", channels_last=True, compile=True))]  # fmt: skip
    if only:
        unknown = set(only) - {n for n, _ in variants}
        if unknown:
            raise SystemExit(f"--variants: unknown {sorted(unknown)}; choose from {[n for n, _ in variants]}")
        variants = [v for v in variants if v[0] in only or v[0] == "fp32 eager"]  # the baseline of every ratio
    rows = []
    flops = None
    for name, rc in variants:
        clear_cache()  # the auto row probes in this run
        t0 = time.perf_counter()
        pipe = CrestePipeline(copy.deepcopy(enc), contract, copy.deepcopy(reward), pc, rc)
        build_s = time.perf_counter() - t0
        if flops is None:
            flops = conv_flops(pipe, frame)
        if rc.precision == "auto":
            name = f"auto → {pipe.precision.name}"
        try:
            t = _time_chain(pipe, frame, repeats, warmup=3 if rc.compile else 1)
        except Exception as e:  # a compiler failure is reported, not fatal
            print(f"  {preset} {name}: failed ({type(e).__name__}: {str(e).splitlines()[0][:120]})")
            continue
        rows.append({"preset": preset, "variant": name, "weights": what, "conv_gflop": flops / 1e9, "build_s": build_s,
                     "precision": pipe.precision.to_dict(), **t})  # fmt: skip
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
    ap.add_argument("--variants", nargs="+", default=None,
                    help="only these rows (fp32 eager is always timed: it is every ratio's baseline), e.g. skip the bf16 "
                         "rows of the paper preset on a CPU without bf16 units, where each takes minutes")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    compile_ok = (not args.no_compile) and _compile_works()
    info = machine_info()
    print(f"threads {args.threads}, repeats {args.repeats}, torch {torch.__version__}")
    print(f"CPU {info.cpu_model}; flags {info.shown_flags}; torch CPU capability {info.capability}; CUDA {info.cuda_device or 'none'}")
    peak = conv_peak_gflops(torch.float32, args.repeats)
    peak_bf16 = conv_peak_gflops(torch.bfloat16, args.repeats) if info.bf16_hardware else None
    print(f"convolution peak (3×3, 128 → 128 ch, 64², threads {args.threads}): fp32 {peak:.1f} GFLOP/s"
          + (f", bf16 {peak_bf16:.1f} GFLOP/s" if peak_bf16 else " (bf16 not measured: no bf16 units)"))  # fmt: skip
    chain: list[dict] = []
    for p in args.presets:
        chain += chain_table(p, args.repeats, compile_ok and p in args.compile_presets, args.variants)
    for r in chain:
        r["conv_gflops"] = r["conv_gflop"] / ((r["perception"] + r["reward"]) / 1e3)
        r["fraction_of_fp32_peak"] = r["conv_gflops"] / peak
    hdr = (f"{'preset':6} {'variant':30} " + " ".join(f"{s:>10}" for s in (*STAGES, "total"))
           + f" {'Hz':>7} {'× fp32':>7} {'GFLOP/s':>8} {'% peak':>7}")  # fmt: skip
    print("\nstage latency, ms (median); GFLOP/s = conv FLOPs / (perception + reward); % of the fp32 conv peak\n" + hdr)
    for r in chain:
        base = next(b for b in chain if b["preset"] == r["preset"] and b["variant"] == "fp32 eager")
        print(f"{r['preset']:6} {r['variant']:30} " + " ".join(f"{r[s]:10.2f}" for s in (*STAGES, "total"))
              + f" {1e3 / r['total']:7.2f} {base['total'] / r['total']:7.2f} {r['conv_gflops']:8.1f} {100 * r['fraction_of_fp32_peak']:6.1f}%")  # fmt: skip
    for p in args.presets:
        auto = next((r for r in chain if r["preset"] == p and r["variant"].startswith("auto")), None)
        if auto is not None:
            ms = ", ".join(f"{n} {v:.0f} ms" for n, v in auto["precision"]["frame_ms"].items())
            print(f"{p}: {auto['conv_gflop']:.2f} GFLOP of convolutions per frame; auto's start-up probe took "
                  f"{auto['build_s']:.2f} s (build included; probe frames: {ms})")  # fmt: skip
    kern = kernel_table(args.repeats)
    print("\nfast kernels vs references, ms")
    for k in kern:
        print(f"  {k['kernel']:62} fast {k['fast_ms']:9.2f}  reference {k['reference_ms']:10.2f}  ×{k['reference_ms'] / k['fast_ms']:,.0f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"threads": args.threads, "machine": info.summary(), "conv_peak_gflops": {"fp32": peak, "bf16": peak_bf16},
                       "chain": chain, "kernels": kern}, f, indent=1)  # fmt: skip


if __name__ == "__main__":
    main()
