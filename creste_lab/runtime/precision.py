"""Choose the chain's numerics for the machine it runs on: ``precision="auto"``.

Neither fixed choice suits every machine. bf16 autocast is ~4× faster than fp32 on CPUs with AMX
(``amx_bf16``), but where the CPU has no bf16 units oneDNN emulates it: on an AVX2-only AMD EPYC the lab
chain ran ~12× *slower* in bf16 + channels-last (2.2 s against 0.19 s a frame in fp32, one thread; plain
bf16 4.5 s). So ``auto`` looks at the machine, then measures:

1. :func:`machine_info` — CPU model and feature flags (``/proc/cpuinfo``), torch's CPU kernel level
   (``torch.backends.cpu.get_cpu_capability()``) and the CUDA device, if any;
2. :func:`candidates` — fp32 eager, fp32 channels-last, and bf16 + channels-last only where bf16 has
   hardware behind it (``amx_bf16`` or ``avx512_bf16``, or a CUDA device);
3. :func:`resolve_precision` — times each candidate with a probe the caller supplies (the pipeline runs
   its own encoder and reward on a synthetic frame of the contract's size: one warm-up and two timed
   frames each, 1.2–1.5 s for the ``lab`` chain on one AVX2 core) and keeps the fastest. fp32 eager is the
   baseline and always measured; another candidate wins only if it beats the baseline by its
   :attr:`Candidate.min_speedup`, so the result is never a choice that measured slower than fp32 eager.
   Results are cached per process, keyed by the machine, the device, the thread count and the caller's
   key (the pipeline's model shapes), so a second pipeline of the same models does not probe again.

``"fp32"`` and ``"bf16"`` pass through unchanged (the caller's ``channels_last`` kept).
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field

import torch

__all__ = ["PRECISIONS", "BF16_FLAGS", "MachineInfo", "parse_cpuinfo", "machine_info", "Candidate", "FP32_EAGER", "FP32_CHANNELS_LAST",
           "BF16_CHANNELS_LAST", "candidates", "PrecisionChoice", "resolve_precision", "time_per_call", "clear_cache"]  # fmt: skip

log = logging.getLogger(__name__)

PRECISIONS = ("auto", "fp32", "bf16")
"""Valid :attr:`~creste_lab.runtime.pipeline.RuntimeConfig.precision` values."""

BF16_FLAGS = ("amx_bf16", "avx512_bf16")
"""CPU flags of hardware bf16 arithmetic; without one, bf16 convolutions are emulated (slower than fp32)."""

_SHOWN_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")


@dataclass(frozen=True)
class MachineInfo:
    """What the precision choice depends on."""

    cpu_model: str
    """``model name`` of ``/proc/cpuinfo`` (``"unknown"`` where unreadable)."""
    cpu_flags: frozenset[str]
    """Its ``flags`` (empty where unreadable)."""
    capability: str
    """``torch.backends.cpu.get_cpu_capability()``: the vector kernels torch dispatches to (``AVX2``, ``AVX512``…)."""
    cuda_device: str | None = None
    """Name of CUDA device 0, ``None`` without CUDA."""

    @property
    def bf16_hardware(self) -> bool:
        """The CPU has bf16 arithmetic units (:data:`BF16_FLAGS`)."""
        return any(f in self.cpu_flags for f in BF16_FLAGS)

    @property
    def shown_flags(self) -> str:
        """The flags that matter here (vector width, VNNI, bf16, AMX), space-separated, ``-`` for none."""
        return " ".join(f for f in _SHOWN_FLAGS if f in self.cpu_flags) or "-"

    def summary(self) -> str:
        """One line: model, flags, torch capability, CUDA."""
        return f"{self.cpu_model}; flags {self.shown_flags}; torch CPU capability {self.capability}; CUDA {self.cuda_device or 'none'}"


def parse_cpuinfo(text: str) -> tuple[str, frozenset[str]]:
    r"""The CPU model name and flags of a ``/proc/cpuinfo`` text (its first processor).

    Example:
        >>> model, flags = parse_cpuinfo("model name\t: AMD EPYC\nflags\t\t: fpu avx2\n")
        >>> model, sorted(flags)
        ('AMD EPYC', ['avx2', 'fpu'])
    """
    model, flags = "unknown", frozenset[str]()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model == "unknown":
            model = value.strip() or "unknown"
        elif key in ("flags", "Features") and not flags:  # x86 / ARM
            flags = frozenset(value.split())
    return model, flags


@functools.cache
def machine_info() -> MachineInfo:
    """This machine's :class:`MachineInfo` (read once per process)."""
    import platform

    try:
        with open("/proc/cpuinfo") as f:
            model, flags = parse_cpuinfo(f.read())
    except OSError:
        model, flags = platform.processor() or "unknown", frozenset()
    cuda = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return MachineInfo(model, flags, torch.backends.cpu.get_cpu_capability(), cuda)


@dataclass(frozen=True)
class Candidate:
    """One setting ``auto`` may pick."""

    name: str
    precision: str
    """``"fp32"`` or ``"bf16"``."""
    channels_last: bool
    min_speedup: float
    """Speed-up over fp32 eager it must measure to be picked: a margin over timing noise, larger for bf16,
    which also costs accuracy (relative error ~1e-2 instead of ~1e-6)."""


FP32_EAGER = Candidate("fp32", "fp32", False, 1.0)
FP32_CHANNELS_LAST = Candidate("fp32 + channels-last", "fp32", True, 1.05)
BF16_CHANNELS_LAST = Candidate("bf16 + channels-last", "bf16", True, 1.2)


def candidates(info: MachineInfo, device: str = "cpu") -> tuple[Candidate, ...]:
    """The settings worth timing on ``device`` of this machine, fp32 eager first.

    Example:
        >>> amd = MachineInfo("AMD EPYC", frozenset({"avx2"}), "AVX2")
        >>> [c.name for c in candidates(amd)]
        ['fp32', 'fp32 + channels-last']
    """
    bf16 = info.bf16_hardware if device == "cpu" else device.startswith("cuda")
    return (FP32_EAGER, FP32_CHANNELS_LAST) + ((BF16_CHANNELS_LAST,) if bf16 else ())


@dataclass(frozen=True)
class PrecisionChoice:
    """What runs, and why."""

    requested: str
    """The configured precision (``"auto"``, ``"fp32"``, ``"bf16"``)."""
    precision: str
    """What runs: ``"fp32"`` or ``"bf16"``."""
    channels_last: bool
    name: str
    """Human-readable setting, e.g. ``"fp32 + channels-last"``."""
    frame_ms: dict[str, float] = field(default_factory=dict)
    """Probe time of one frame per candidate, ms (empty when nothing was probed)."""
    reason: str = "requested"

    def to_dict(self) -> dict:
        """JSON-serialisable record (for a run's ``report.json``)."""
        return {"requested": self.requested, "precision": self.precision, "channels_last": self.channels_last, "name": self.name,
                "frame_ms": self.frame_ms, "reason": self.reason}  # fmt: skip


def time_per_call(fn: Callable[[], object], *, warmup: int = 1, iters: int = 2, give_up_s: float | None = None,
                  sync: Callable[[], None] | None = None) -> float:  # fmt: skip
    """Fastest wall time of ``fn`` in seconds over ``iters`` calls, after ``warmup`` untimed calls.

    The minimum, not the median: with two or three samples on a shared machine, other work only ever adds
    time. When the warm-up alone exceeds ``give_up_s`` the candidate is clearly slower and its warm-up time
    is returned without timing it further (bf16 without bf16 hardware costs seconds per frame).
    """
    sync = sync or (lambda: None)
    t0 = time.perf_counter()
    for _ in range(warmup):
        fn()
    sync()
    first = (time.perf_counter() - t0) / max(warmup, 1)
    if give_up_s is not None and first > give_up_s:
        return first
    best = float("inf")
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        sync()
        best = min(best, time.perf_counter() - t0)
    return best if iters > 0 else first


Probe = Callable[[Candidate, "float | None"], float]
"""``probe(candidate, give_up_s) -> seconds per frame`` (see :func:`time_per_call`)."""

_CACHE: dict[Hashable, PrecisionChoice] = {}


def clear_cache() -> None:
    """Forget every ``auto`` result of this process (the next pipeline probes again)."""
    _CACHE.clear()


def resolve_precision(requested: str, channels_last: bool = False, *, probe: Probe | None = None, device: str = "cpu",
                      key: Hashable = None, info: MachineInfo | None = None, give_up_factor: float = 3.0) -> PrecisionChoice:  # fmt: skip
    """The precision and memory format to run (module docstring).

    Args:
        requested: one of :data:`PRECISIONS`.
        channels_last: the configured memory format, kept for an explicit precision (``auto`` decides it).
        probe: times one candidate (required for ``auto``).
        device: ``"cpu"`` or ``"cuda[:N]"``.
        key: what else the timing depends on (the models and input size); part of the cache key.
        info: the machine (default: :func:`machine_info`).
        give_up_factor: a candidate whose warm-up frame takes this many times fp32 eager's frame is not
            timed further.

    Returns:
        The :class:`PrecisionChoice`; for ``auto`` one whose probe time is at most fp32 eager's.

    Raises:
        ValueError: ``requested`` is not one of :data:`PRECISIONS`, or ``auto`` without a probe.
    """
    if requested not in PRECISIONS:
        raise ValueError(f"RuntimeConfig.precision must be one of {list(PRECISIONS)}, got {requested!r}")
    if requested != "auto":
        name = requested + (" + channels-last" if channels_last else "")
        return PrecisionChoice(requested, requested, channels_last, name)
    if probe is None:
        raise ValueError("resolve_precision('auto') needs a probe that times a candidate")
    info = info or machine_info()
    cache_key = (info, device, torch.get_num_threads(), key)
    if cache_key in _CACHE:
        log.debug("precision auto: %s (cached)", _CACHE[cache_key].name)
        return _CACHE[cache_key]
    cands = candidates(info, device)
    times = {FP32_EAGER.name: probe(FP32_EAGER, None)}
    for c in cands[1:]:
        times[c.name] = probe(c, give_up_factor * times[FP32_EAGER.name])
    best = FP32_EAGER
    for c in cands[1:]:
        # Picked only with its margin over fp32 eager, and only if faster than the best so far.
        if times[c.name] * c.min_speedup <= times[FP32_EAGER.name] and times[c.name] < times[best.name]:
            best = c
    skipped = "" if len(cands) == 3 else f"; bf16 not tried (no {' / '.join(BF16_FLAGS)} on this CPU)"
    rates = ", ".join(f"{n} {1e3 * t:.1f} ms ({1 / t:.1f} Hz)" for n, t in times.items())
    margins = ", ".join(f"{c.name} ×{c.min_speedup:g}" for c in cands[1:])
    reason = f"measured {rates}; picked the fastest of those faster than fp32 by their margin ({margins}){skipped}"
    choice = PrecisionChoice("auto", best.precision, best.channels_last, best.name, {n: 1e3 * t for n, t in times.items()}, reason)
    log.info("precision auto → %s on %s, threads %d: %s", best.name, info.summary(), torch.get_num_threads(), reason)
    _CACHE[cache_key] = choice
    return choice
