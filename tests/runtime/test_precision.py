"""``precision="auto"``: the machine read, the candidates, the choice (never slower than fp32 eager), the cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from creste_lab.data.samples import sample_root
from creste_lab.runtime import CrestePipeline, RuntimeConfig, coda_frames
from creste_lab.runtime import precision as P

AMD = P.MachineInfo("AMD EPYC", frozenset({"avx", "avx2", "fma"}), "AVX2")
AMX = P.MachineInfo("Intel Xeon Platinum 8480+", frozenset({"avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16"}), "AVX512")
AVX512_BF16 = P.MachineInfo("AMD EPYC 9654", frozenset({"avx2", "avx512f", "avx512_bf16"}), "AVX512")


@pytest.fixture(autouse=True)
def _fresh_cache():
    P.clear_cache()
    yield
    P.clear_cache()


class FakeProbe:
    """Seconds per frame from a table; records what was timed and the give-up limits it was given."""

    def __init__(self, times: dict[str, float]) -> None:
        self.times, self.calls, self.limits = times, [], {}

    def __call__(self, cand: P.Candidate, give_up_s: float | None) -> float:
        self.calls.append(cand.name)
        self.limits[cand.name] = give_up_s
        return self.times[cand.name]


T3 = ("fp32", "fp32 + channels-last", "bf16 + channels-last")


class TestMachineInfo:
    def test_known_values(self):
        text = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2 fma\n\nprocessor\t: 1\nmodel name\t: other\nflags\t: sse\n"
        assert P.parse_cpuinfo(text) == ("AMD EPYC", frozenset({"fpu", "avx2", "fma"}))
        assert P.parse_cpuinfo("") == ("unknown", frozenset())

    def test_this_machine(self):
        info = P.machine_info()
        assert info.capability == torch.backends.cpu.get_cpu_capability()
        assert (info.cuda_device is not None) == torch.cuda.is_available()
        assert info.cpu_model in info.summary() and info.capability in info.summary()

    def test_bf16_hardware_needs_the_flags(self):
        assert not AMD.bf16_hardware and AMX.bf16_hardware and AVX512_BF16.bf16_hardware
        assert AMD.shown_flags == "avx2" and "amx_bf16" in AMX.shown_flags


class TestCandidates:
    def test_bf16_only_with_bf16_units_or_cuda(self):
        assert [c.name for c in P.candidates(AMD)] == list(T3[:2])
        assert [c.name for c in P.candidates(AMX)] == list(T3)
        assert [c.name for c in P.candidates(AVX512_BF16)] == list(T3)
        assert [c.name for c in P.candidates(AMD, "cuda:0")] == list(T3)

    def test_fp32_eager_first_and_margins(self):
        cs = P.candidates(AMX)
        assert cs[0] == P.FP32_EAGER and cs[0].min_speedup == 1.0
        assert all(c.min_speedup >= 1.0 for c in cs)


class TestResolve:
    def test_picks_the_fastest(self):
        probe = FakeProbe({"fp32": 1.0, "fp32 + channels-last": 0.8, "bf16 + channels-last": 0.25})
        c = P.resolve_precision("auto", probe=probe, info=AMX)
        assert (c.requested, c.precision, c.channels_last, c.name) == ("auto", "bf16", True, "bf16 + channels-last")
        assert c.frame_ms == pytest.approx({"fp32": 1000.0, "fp32 + channels-last": 800.0, "bf16 + channels-last": 250.0})

    def test_never_slower_than_fp32_eager(self):
        probe = FakeProbe({"fp32": 1.0, "fp32 + channels-last": 1.3, "bf16 + channels-last": 2.5})  # emulated bf16
        c = P.resolve_precision("auto", probe=probe, info=AMX)
        assert (c.precision, c.channels_last) == ("fp32", False)

    def test_a_gain_within_the_margin_keeps_fp32_eager(self):
        probe = FakeProbe({"fp32": 1.0, "fp32 + channels-last": 0.98, "bf16 + channels-last": 0.9})
        assert P.resolve_precision("auto", probe=probe, info=AMX).name == "fp32"
        P.clear_cache()
        probe = FakeProbe({"fp32": 1.0, "fp32 + channels-last": 0.9, "bf16 + channels-last": 0.87})  # bf16 needs 1.2×
        assert P.resolve_precision("auto", probe=probe, info=AMX).name == "fp32 + channels-last"

    def test_bf16_not_timed_without_the_flags(self):
        probe = FakeProbe({"fp32": 1.0, "fp32 + channels-last": 0.9})
        c = P.resolve_precision("auto", probe=probe, info=AMD)
        assert probe.calls == ["fp32", "fp32 + channels-last"] and c.name == "fp32 + channels-last"
        assert "bf16 not tried" in c.reason

    def test_give_up_limit_is_relative_to_fp32(self):
        probe = FakeProbe({"fp32": 0.2, "fp32 + channels-last": 0.3, "bf16 + channels-last": 0.4})
        P.resolve_precision("auto", probe=probe, info=AMX, give_up_factor=3.0)
        assert probe.limits == {"fp32": None, "fp32 + channels-last": pytest.approx(0.6), "bf16 + channels-last": pytest.approx(0.6)}

    @settings(max_examples=50, deadline=None)
    @given(st.lists(st.floats(1e-3, 10.0), min_size=3, max_size=3), st.sampled_from([AMD, AMX]))
    def test_invariant_chosen_time_at_most_fp32(self, t, info):
        P.clear_cache()
        c = P.resolve_precision("auto", probe=FakeProbe(dict(zip(T3, t))), info=info)
        assert c.frame_ms[c.name] <= c.frame_ms["fp32"]
        assert c.name in [k.name for k in P.candidates(info)]

    def test_cached_by_key(self):
        probe = FakeProbe({"fp32": 1.0, "fp32 + channels-last": 0.5, "bf16 + channels-last": 0.4})
        a = P.resolve_precision("auto", probe=probe, info=AMD, key="model A")
        b = P.resolve_precision("auto", probe=probe, info=AMD, key="model A")
        assert a is b and len(probe.calls) == 2
        P.resolve_precision("auto", probe=probe, info=AMD, key="model B")
        assert len(probe.calls) == 4
        assert P.resolve_precision("auto", probe=probe, info=AMD, device="cuda", key="model A").name == "bf16 + channels-last"  # another device
        P.clear_cache()
        P.resolve_precision("auto", probe=probe, info=AMD, key="model A")
        assert len(probe.calls) == 4 + 3 + 2

    def test_explicit_values_pass_through(self):
        probe = FakeProbe({})
        for prec in ("fp32", "bf16"):
            for cl in (False, True):
                c = P.resolve_precision(prec, cl, probe=probe, info=AMD)
                assert (c.requested, c.precision, c.channels_last, c.frame_ms) == (prec, prec, cl, {})
        assert probe.calls == []

    def test_exception(self):
        with pytest.raises(ValueError, match=r"one of \['auto', 'fp32', 'bf16'\], got 'fp16'"):
            P.resolve_precision("fp16")
        with pytest.raises(ValueError, match=r"one of \['auto', 'fp32', 'bf16'\], got 'int8'"):
            RuntimeConfig(precision="int8")
        with pytest.raises(ValueError, match="needs a probe"):
            P.resolve_precision("auto")

    def test_default_is_auto(self):
        assert RuntimeConfig().precision == "auto"


def test_time_per_call_gives_up_after_a_slow_warm_up():
    n = []
    assert P.time_per_call(lambda: n.append(1), warmup=1, iters=2) >= 0 and len(n) == 3
    n.clear()
    P.time_per_call(lambda: n.append(1), warmup=1, iters=2, give_up_s=-1.0)  # any warm-up is "too slow"
    assert len(n) == 1


@pytest.fixture(scope="module")
def frame():
    return next(coda_frames(sample_root(), frames=[0]))


class TestPipelineAuto:
    def test_auto_equals_fp32_on_this_machine(self, exports, frame):
        auto = CrestePipeline.from_exports(*exports)
        ref = CrestePipeline.from_exports(*exports, config=RuntimeConfig(precision="fp32"))
        c = auto.precision
        assert c.requested == "auto" and "fp32" in c.frame_ms and c.frame_ms[c.name] <= c.frame_ms["fp32"]
        assert (auto.config.precision, auto.config.channels_last) == (c.precision, c.channels_last)
        if not P.machine_info().bf16_hardware:
            assert c.precision == "fp32" and "bf16 + channels-last" not in c.frame_ms
        a, b = ref.step(frame), auto.step(frame)
        if c.precision == "fp32":
            np.testing.assert_allclose(b.reward, a.reward, rtol=1e-4, atol=1e-5)
        else:  # bf16 tolerance, as test_bf16_and_channels_last_close_to_fp32
            assert float(np.abs(a.reward - b.reward).max()) / float(np.abs(a.reward).max()) < 0.1
        assert a.command.mode == b.command.mode

    def test_second_pipeline_does_not_probe(self, exports, monkeypatch):
        CrestePipeline.from_exports(*exports)
        monkeypatch.setattr(CrestePipeline, "_probe", lambda *a: pytest.fail("probed again"))
        assert CrestePipeline.from_exports(*exports).precision.requested == "auto"

    def test_wiring_of_a_bf16_choice(self, exports, monkeypatch):
        """With AMX flags and bf16 timed fastest, the pipeline runs bf16 in channels-last."""
        monkeypatch.setattr(P, "machine_info", lambda: AMX)
        times = {"fp32": 1.0, "fp32 + channels-last": 0.9, "bf16 + channels-last": 0.3}
        monkeypatch.setattr(CrestePipeline, "_probe", lambda self, cand, give_up: times[cand.name])
        pipe = CrestePipeline.from_exports(*exports)
        assert (pipe.config.precision, pipe.config.channels_last) == ("bf16", True)
        conv = next(m for m in pipe.encoder.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1))
        assert conv.weight.is_contiguous(memory_format=torch.channels_last)

    def test_models_end_in_the_chosen_format(self, exports, frame):
        """The probe converts the models back and forth; a fp32 eager choice then runs contiguous fp32."""
        pipe = CrestePipeline.from_exports(*exports)
        if pipe.precision.name == "fp32":
            conv = next(m for m in pipe.encoder.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1))
            assert conv.weight.is_contiguous()
        assert np.isfinite(pipe.step(frame).reward).all()
