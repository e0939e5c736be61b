"""Benchmark: post-training int8 quantisation of the chain's convolutions, accuracy and speed against fp32.

``python benchmarks/bench_int8.py [--threads 1] [--calibration 16] [--every 2]``

Why this is a benchmark and not a ``RuntimeConfig.precision``: it runs, but it is not accurate enough
for what it gains (docs/runtime.md, "int8"). What it quantises:

- ``f_bev`` (the BEV U-Net) and the reward MS-FCN, by FX graph-mode static quantisation
  (``torch.ao.quantization.quantize_fx``, the default qconfig of torch's quantised engine: per-channel
  int8 weights, histogram-calibrated uint8 activations, BatchNorm folded). The final 1×1 projections of
  ``f_bev``'s heads and the reward's one-channel head stay fp32 (they write the metric outputs). Variant
  ``decoders``: ``f_bev``'s shared ResNet encoder stays fp32 too.
- ``f_rgbd`` stays fp32: its EfficientNet trunk pads each convolution from the input's shape at run time
  (``SameConv2d``), which FX cannot trace; the lift-splat's sparse pooling has no quantised kernel.

Calibration: frames spread over the bundled sample drive; evaluation: the other frames (every
``--every``-th), the carrot on the drive's planned route. Printed: cost-map difference over the FOV
(max and mean |Δ|), the reward's relative difference, chosen-arc agreement, and the stage latencies.
``torch.ao.quantization`` is deprecated in favour of the separate ``torchao`` package; in torch 2.13 it
still works (its deprecation warnings are silenced here) and needs nothing beyond torch.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from creste_lab.types import SensorFrame

if TYPE_CHECKING:
    from creste_lab.reward.config import RewardGridSpec

log = logging.getLogger(__name__)


class _BevGraph(nn.Module):
    """``BevBackbone.forward`` without its shape check and dataclass output (traceable by FX)."""

    def __init__(self, bev: nn.Module) -> None:
        super().__init__()
        self.bev = bev

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:  # noqa: D102
        hw = x.shape[-2:]
        l1, l3 = self.bev.trunk(x)
        b = self.bev
        return b.static_head(l3, l1, hw), b.dynamic_head(l3, l1, hw), b.elevation_head(l3, l1, hw)


class _RewardGraph(nn.Module):
    """``MultiScaleFCN`` up to its head, without the input checks (traceable by FX)."""

    def __init__(self, reward: nn.Module) -> None:
        super().__init__()
        self.reward = reward

    def forward(self, x: Tensor) -> Tensor:  # noqa: D102
        return self.reward.head(self.reward.features(x))


class QuantizedBev(nn.Module):
    """An int8 ``f_bev`` with the fp32 one's interface: (B, C, rows, cols) → :class:`~creste_lab.encoder.bev.BevOutput`."""

    def __init__(self, graph: nn.Module) -> None:
        super().__init__()
        self.graph = graph

    def forward(self, bev: Tensor) -> nn.Module:  # noqa: D102
        from creste_lab.encoder.bev import BevOutput

        return BevOutput(*self.graph(bev.contiguous()))


class QuantizedReward(nn.Module):
    """An int8 reward with the fp32 one's interface and attributes (``in_channels``, ``config``, ``cost_calibration``)."""

    def __init__(self, graph: nn.Module, like: nn.Module) -> None:
        super().__init__()
        self.graph = graph
        self.in_channels = like.in_channels
        self.config = like.config
        self.cost_calibration = getattr(like, "cost_calibration", None)

    def forward(self, x: Tensor) -> Tensor:  # noqa: D102
        r = self.graph(x.contiguous())[:, 0]
        return F.relu(r) if self.config.output == "relu" else r


def _quantize(graph: nn.Module, inputs: Sequence[Tensor], float_modules: Sequence[str]) -> nn.Module:
    from torch.ao.quantization import get_default_qconfig_mapping
    from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx

    qmap = get_default_qconfig_mapping(torch.backends.quantized.engine)
    for name in float_modules:
        qmap = qmap.set_module_name(name, None)
    with warnings.catch_warnings():
        # torch.ao.quantization's deprecation notices and observer warnings, on every call.
        warnings.simplefilter("ignore")
        prepared = prepare_fx(graph.eval(), qmap, (inputs[0],))
        with torch.inference_mode():
            for x in inputs:
                prepared(x)
        return convert_fx(prepared)


def quantize_int8(encoder: nn.Module, reward: nn.Module | None, inputs: Sequence[tuple[Tensor, Tensor, Tensor]],
                  spec: RewardGridSpec, keep_trunk_fp32: bool = False) -> tuple[nn.Module, nn.Module | None]:  # fmt: skip
    """Quantise ``encoder.bev_net`` and ``reward`` (module docstring), calibrated on ``inputs``.

    Args:
        encoder: the fp32 :class:`~creste_lab.encoder.model.CresteEncoder`, eval mode, on the CPU; its
            ``bev_net`` is replaced in place by a :class:`QuantizedBev`.
        reward: the fp32 MS-FCN reading the encoder's ``y_bev`` through
            :func:`~creste_lab.reward.bev_inputs.reward_input_from_bev` (``None``: perception only).
        inputs: ``(rgb, depth_m, p2p)`` model inputs of the calibration frames (a few tens suffice).
        spec: the reward grid the reward reads (:func:`~creste_lab.reward.config.reward_grid`).
        keep_trunk_fp32: also keep ``f_bev``'s shared encoder (stem, layers 1–3) in fp32.

    Returns:
        ``(encoder, reward)``, the reward a :class:`QuantizedReward` (or ``None``).

    Raises:
        ValueError: no calibration input.
    """
    from creste_lab.reward.bev_inputs import reward_input_from_bev

    if not inputs:
        raise ValueError("quantize_int8: needs at least one calibration frame")
    bev_in: list[Tensor] = []
    hook = encoder.bev_net.register_forward_pre_hook(lambda _m, args: bev_in.append(args[0].contiguous().clone()))
    try:
        with torch.inference_mode():
            y = [encoder(rgb, depth, p2p).y_bev.float().contiguous() for rgb, depth, p2p in inputs]
    finally:
        hook.remove()
    heads = [f"bev.{h}.proj" for h in ("static_head", "dynamic_head", "elevation_head")]
    if keep_trunk_fp32:
        heads += ["bev.stem", "bev.layer1", "bev.layer2", "bev.layer3"]
    encoder.bev_net = QuantizedBev(_quantize(_BevGraph(encoder.bev_net), bev_in, heads))
    if reward is not None:
        x = [reward_input_from_bev(t, spec).contiguous() for t in y]
        reward = QuantizedReward(_quantize(_RewardGraph(reward), x, ["reward.head"]), reward)
    log.info("int8: f_bev%s and the reward quantised, calibrated on %d frames (f_rgbd and the splat stay fp32)", "'s decoders" if keep_trunk_fp32 else "", len(inputs))
    return encoder, reward


def sample_calibration_frames(n: int = 16) -> list[SensorFrame]:
    """``n`` frames spread over the bundled sample drive (the default int8 calibration set)."""
    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
    from creste_lab.runtime.sources import coda_frames

    total = len(CodaDataset(sample_root()).frames(SAMPLE_SEQUENCE))
    picks = sorted({round(i * (total - 1) / max(n - 1, 1)) for i in range(n)})
    return [f for f in coda_frames(sample_root(), [SAMPLE_SEQUENCE], frames=picks) if isinstance(f, SensorFrame)]


def evaluate(variant: str, calibration: int, every: int) -> dict:
    """Quantise the shipped lab chain (``variant``: ``full`` or ``decoders``) and compare it with fp32."""
    import copy
    import statistics

    import numpy as np

    from creste_lab.data.groundtruth import load_ground_truth
    from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
    from creste_lab.runtime.pipeline import CrestePipeline, RuntimeConfig
    from creste_lab.runtime.runner import PathGuidance
    from creste_lab.runtime.sources import coda_frames
    from creste_lab.runtime.weights import lab_weights

    fp32 = CrestePipeline.from_exports(lab_weights("encoder"), lab_weights("reward"), RuntimeConfig(precision="fp32"))
    cal = sample_calibration_frames(calibration)
    inputs = [tuple(t.clone() for t in fp32.preprocess(f)) for f in cal]
    t0 = time.perf_counter()
    enc, rew = quantize_int8(copy.deepcopy(fp32.encoder), copy.deepcopy(fp32.reward_net), inputs, fp32.spec, keep_trunk_fp32=variant == "decoders")
    cal_s = time.perf_counter() - t0
    q = CrestePipeline(enc, fp32.contract, rew, fp32.pipeline, RuntimeConfig(precision="fp32"))
    guide = PathGuidance(load_ground_truth(sample_root(), SAMPLE_SEQUENCE).expert_xy_m)
    used = {f.frame for f in cal}
    frames = [f for f in coda_frames(sample_root(), [SAMPLE_SEQUENCE]) if isinstance(f, SensorFrame) and f.frame not in used][::every]
    d_max, d_mean, r_rel, agree, lat = [], [], [], 0, {"fp32": [], "int8": []}
    for fr in frames:
        carrot, _ = guide.carrot(fr.T_world_lidar)
        a, b = fp32.step(fr, carrot, 1.0), q.step(fr, carrot, 1.0)
        d = np.abs(a.cost_map.cost - b.cost_map.cost)[fp32.fov]
        d_max.append(float(d.max()))
        d_mean.append(float(d.mean()))
        r_rel.append(float(np.abs(a.reward - b.reward).mean() / np.abs(a.reward).mean()))
        agree += a.command.arc_index == b.command.arc_index
        lat["fp32"].append(a.total_ms)
        lat["int8"].append(b.total_ms)
        lat.setdefault("fp32 perception", []).append(a.latency_ms["perception"] + a.latency_ms["reward"])
        lat.setdefault("int8 perception", []).append(b.latency_ms["perception"] + b.latency_ms["reward"])
    med = {k: statistics.median(v[1:]) for k, v in lat.items()}  # the first frame warms up
    return {"variant": variant, "frames": len(frames), "calibration_frames": len(cal), "calibration_s": cal_s,
            "cost_abs_diff_max": max(d_max), "cost_abs_diff_mean": float(np.mean(d_mean)), "reward_rel_diff_mean": float(np.mean(r_rel)),
            "arc_agreement": agree / len(frames), "fp32_ms": med["fp32"], "int8_ms": med["int8"],
            "fp32_perception_reward_ms": med["fp32 perception"], "int8_perception_reward_ms": med["int8 perception"]}  # fmt: skip


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--calibration", type=int, default=16, help="calibration frames from the sample drive")
    ap.add_argument("--every", type=int, default=2, help="evaluate every n-th of the other frames")
    ap.add_argument("--variants", nargs="+", default=["full", "decoders"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, engine {torch.backends.quantized.engine}, threads {args.threads}")
    for v in args.variants:
        r = evaluate(v, args.calibration, args.every)
        print(f"{v:9} ({r['frames']} frames, calibrated on {r['calibration_frames']} in {r['calibration_s']:.1f} s): "
              f"cost |Δ| max {r['cost_abs_diff_max']:.3f} mean {r['cost_abs_diff_mean']:.4f}; reward mean rel. diff {r['reward_rel_diff_mean']:.3f}; "
              f"same arc {r['arc_agreement']:.0%}; frame {r['fp32_ms']:.1f} → {r['int8_ms']:.1f} ms ({r['fp32_ms'] / r['int8_ms']:.2f}×), "
              f"perception + reward {r['fp32_perception_reward_ms']:.1f} → {r['int8_perception_reward_ms']:.1f} ms")  # fmt: skip


if __name__ == "__main__":
    main()
