"""The runtime on broken inputs: non-finite model output stops the robot, an empty run still reports, bad files are named."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest
import torch

from creste_lab.data.samples import sample_root
from creste_lab.encoder.export import load_exported
from creste_lab.runtime import ContractError, CrestePipeline, Skipped, coda_frames, run_stream


@pytest.fixture(scope="module")
def frames():
    return list(coda_frames(sample_root(), frames=[0, 1]))


def _poisoned(exports, part: str) -> CrestePipeline:
    pipe = CrestePipeline.from_exports(*exports)
    net = pipe.encoder if part == "encoder" else pipe.reward_net
    with torch.no_grad():
        for p in net.parameters():
            p.fill_(float("nan"))
    return pipe


@pytest.mark.parametrize("part", ["encoder", "reward"])
def test_non_finite_model_output_stops(exports, frames, tmp_path, caplog, part):
    """All-NaN weights: a stop command (v = ω = 0) with the reason logged and reported, not a drive command."""
    pipe = _poisoned(exports, part)
    with caplog.at_level(logging.WARNING, logger="creste_lab.runtime.pipeline"):
        res = pipe.step(frames[0])
    c = res.command
    assert (c.mode, c.v_mps, c.omega_rps, c.arc_index) == ("stop", 0.0, 0.0, None)
    assert res.fault is not None and "non-finite model output" in res.fault and "reward cells" in res.fault
    assert any("non-finite" in r.getMessage() and "stop" in r.getMessage() for r in caplog.records)
    pipe._rotating = True  # a turn in place under way ends with the stop command
    assert pipe.step(frames[0]).command.mode == "stop" and not pipe._rotating
    rep = run_stream(iter(frames), pipe, tmp_path, progress=False)
    report = json.loads((tmp_path / "report.json").read_text())
    assert rep.processed == 2 and [f["frame"] for f in report["faults"]] == [0, 1]
    assert "non-finite" in report["faults"][0]["reason"]


def test_finite_output_has_no_fault(exports, frames):
    res = CrestePipeline.from_exports(*exports).step(frames[0])
    assert res.fault is None and res.command.mode != "stop"


def test_run_without_processed_frames_still_reports(exports, frames, tmp_path):
    """Every item skipped: report.json is written, the rate is null with the reason (not a NaN crash)."""
    pipe = CrestePipeline.from_exports(*exports)
    items = [Skipped("s", 0, float("nan"), "dropped"), Skipped("s", 1, float("nan"), "dropped")]
    rep = run_stream(iter(items), pipe, tmp_path, progress=False)
    report = json.loads((tmp_path / "report.json").read_text())
    assert rep.processed == 0 and report["processed"] == 0 and len(report["skipped"]) == 2
    assert report["frame_rate_hz"] is None and "no frame" in report["frame_rate_note"]
    run_stream(iter([]), pipe, tmp_path / "empty", progress=False)
    assert json.loads((tmp_path / "empty" / "report.json").read_text())["frame_rate_hz"] is None


# ---- files named in loading errors --------------------------------------------------------


@pytest.fixture
def export_copy(exports, tmp_path):
    enc, rew = tmp_path / "encoder", tmp_path / "reward"
    shutil.copytree(exports[0], enc)
    shutil.copytree(exports[1], rew)
    return enc, rew


def _corrupt(f, how: str) -> None:
    data = f.read_bytes()
    f.write_bytes({"truncate": data[: len(data) // 2], "garbage": b"\x07" * 64, "empty": b""}[how])


@pytest.mark.parametrize("how", ["truncate", "garbage", "empty"])
def test_exception_corrupt_safetensors_names_the_file(exports, export_copy, how):
    enc, rew = export_copy
    _corrupt(enc / "model.safetensors", how)
    with pytest.raises(ValueError, match=str(enc / "model.safetensors")):
        load_exported(enc)
    _corrupt(rew / "reward.safetensors", how)
    with pytest.raises(ValueError, match=str(rew / "reward.safetensors")):
        CrestePipeline.from_exports(exports[0], rew)


@pytest.mark.parametrize("how", ["not json", "no contract", "no config"])
def test_exception_bad_contract_json_names_the_file(export_copy, how):
    enc, _ = export_copy
    p = enc / "contract.json"
    rec = json.loads(p.read_text())
    if how == "not json":
        p.write_text(p.read_text()[:100])
    else:
        rec.pop("contract" if how == "no contract" else "encoder_config")
        p.write_text(json.dumps(rec))
    with pytest.raises(ValueError, match="contract.json"):
        CrestePipeline.from_exports(enc, None)


def test_exception_contract_error_names_the_contract_file(export_copy, frames):
    enc, rew = export_copy
    pipe = CrestePipeline.from_exports(enc, rew)
    fr = frames[0]
    small = type(fr)(fr.sequence, fr.frame, fr.timestamp_s, np.ascontiguousarray(fr.image_rgb[::2, ::2]), fr.points_lidar,
                     fr.calib.scaled(0.5), fr.T_world_lidar, fr.gps)  # fmt: skip
    with pytest.raises(ContractError, match=rf"expects 306×256 px.*{enc / 'contract.json'}"):
        pipe.step(small)
