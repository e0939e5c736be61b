"""The shipped lab weights carry the sha256 of every file in provenance.json, checked when they are loaded."""

from __future__ import annotations

import json
import shutil

import pytest

from creste_lab.data.atomic import file_sha256
from creste_lab.runtime import weights

PARTS = ("encoder", "reward", "reward_nocf", "reward_gt", "reward_gt_nocf")


def test_committed_hashes_match_the_committed_files():
    """Every shipped file is listed, and each listed sha256 is the file's (regenerate: update_lab_hashes())."""
    lab = weights.WEIGHTS_ROOT / "lab"
    recorded = json.loads((lab / "provenance.json").read_text())["sha256"]
    assert recorded == weights.lab_weight_hashes(lab)
    assert {k.split("/")[0] for k in recorded} >= set(PARTS)
    for rel, digest in recorded.items():
        assert file_sha256(lab / rel) == digest, rel
    for part in PARTS:
        assert weights.lab_weights(part).is_dir()


@pytest.fixture
def lab_copy(monkeypatch, tmp_path):
    shutil.copytree(weights.WEIGHTS_ROOT / "lab", tmp_path / "lab")
    monkeypatch.setattr(weights, "WEIGHTS_ROOT", tmp_path)
    return tmp_path / "lab"


@pytest.mark.parametrize(("part", "rel"), [("reward", "reward/reward.safetensors"), ("encoder", "encoder/contract.json")])
def test_exception_tampered_copy_is_refused(lab_copy, part, rel):
    f = lab_copy / rel
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=rf"{f}.*sha256.*provenance.json"):
        weights.lab_weights(part)
    assert weights.lab_weights("reward_gt").is_dir()  # the other parts still load


def test_exception_missing_listed_file(lab_copy):
    (lab_copy / "reward_nocf" / "reward.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="reward.safetensors"):
        weights.lab_weights("reward_nocf")


def test_update_lab_hashes_regenerates(lab_copy):
    f = lab_copy / "reward" / "reward.json"
    f.write_text(f.read_text().replace("{", "{ ", 1))  # a re-trained part
    with pytest.raises(ValueError, match="sha256"):
        weights.lab_weights("reward")
    weights.update_lab_hashes(lab_copy)
    assert weights.lab_weights("reward") == lab_copy / "reward"
    rec = json.loads((lab_copy / "provenance.json").read_text())
    assert rec["sha256"]["reward/reward.json"] == file_sha256(f) and "encoder" in rec  # the rest kept
