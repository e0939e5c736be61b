"""Trainer: stages, the really-frozen backbone, LR schedule, checkpoints and resume, 2-process DDP."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from creste_lab.encoder.model import CresteEncoder
from creste_lab.encoder.targets import collate
from creste_lab.encoder.train import compute_losses, latest_checkpoint, train_stage

from .conftest import SyntheticLabels, tiny_encoder_config, tiny_pipeline


def _model(variant="rgbd", seed=0, **train):
    torch.manual_seed(seed)
    return CresteEncoder(tiny_encoder_config(variant, **train), tiny_pipeline())


def _rgbd_state(m):
    return {k: v.clone() for k, v in m.rgbd.state_dict().items()}


class TestTrainStage:
    def test_stage1_trains_only_rgbd_writes_checkpoint_metrics_and_steps_lr(self, tmp_path, synthetic):
        m = _model()
        bev0 = {k: v.clone() for k, v in m.bev_net.state_dict().items()}
        rgbd0 = _rgbd_state(m)
        means = train_stage(m, synthetic, tmp_path, stage=1, epochs=2, progress=False)
        assert set(means) >= {"depth_ce", "depth_l1", "distill", "total"} and all(torch.isfinite(torch.tensor(v)) for v in means.values())
        assert any(not torch.equal(rgbd0[k], v) for k, v in m.rgbd.state_dict().items())
        assert all(torch.equal(bev0[k], v) for k, v in m.bev_net.state_dict().items())
        ck = latest_checkpoint(tmp_path)
        rec = json.loads(ck.read_text())
        assert rec["stage"] == 1 and rec["epoch"] == 2 and rec["global_step"] == 4
        assert rec["lr"] == pytest.approx(1e-3 * 0.98**2)  # the exponential schedule stepped twice
        rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
        assert len(rows) == 4 and float(rows[-1]["lr"]) == pytest.approx(1e-3 * 0.98)

    def test_stage2_backbone_really_frozen_then_released(self, tmp_path, synthetic):
        m = _model(freeze_epochs=1)
        before = _rgbd_state(m)
        bev_before = {k: v.clone() for k, v in m.bev_net.state_dict().items()}
        train_stage(m, synthetic, tmp_path, stage=2, epochs=1, progress=False)
        after = m.rgbd.state_dict()
        for k, v in before.items():  # parameters *and* BatchNorm running statistics
            assert torch.equal(v, after[k]), k
        assert any(not torch.equal(bev_before[k], v) for k, v in m.bev_net.state_dict().items())
        # the second epoch is joint: the backbone moves
        train_stage(m, synthetic, tmp_path, stage=2, epochs=2, progress=False)
        assert any(not torch.equal(before[k], v) for k, v in m.rgbd.state_dict().items())
        rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
        assert [int(r["frozen"]) for r in rows] == [1, 1, 0, 0]

    def test_resume_equals_uninterrupted(self, tmp_path, synthetic):
        a = _model(seed=3)
        train_stage(a, synthetic, tmp_path / "a", stage=1, epochs=2, progress=False)
        b = _model(seed=3)
        train_stage(b, synthetic, tmp_path / "b", stage=1, epochs=1, progress=False)
        c = _model(seed=99)  # a fresh process: weights come from the checkpoint
        train_stage(c, synthetic, tmp_path / "b", stage=1, epochs=2, progress=False)
        for k, v in a.state_dict().items():
            torch.testing.assert_close(c.state_dict()[k], v, rtol=1e-5, atol=1e-6, msg=k)
        # a finished stage is not re-run
        assert train_stage(c, synthetic, tmp_path / "b", stage=1, epochs=2, progress=False) == {}

    @pytest.mark.parametrize("variant", ["rgb", "frozen_teacher"])
    def test_variants_train(self, tmp_path, synthetic, variant):
        m = _model(variant)
        means = train_stage(m, synthetic, tmp_path, stage=2, epochs=1, max_steps=1, progress=False)
        assert ("distill" in means) == (variant != "frozen_teacher")
        assert torch.isfinite(torch.tensor(means["total"]))

    def test_dynamic_supcon_selectable(self, synthetic):
        import dataclasses

        cfg = tiny_encoder_config()
        cfg = dataclasses.replace(cfg, bev=dataclasses.replace(cfg.bev, dynamic_loss="supcon", dynamic_dim=4))
        m = CresteEncoder(cfg, tiny_pipeline())
        terms = compute_losses(m, collate([synthetic.load("s", i) for i in range(2)]), 2)
        assert m.bev_net.dynamic_head.proj.out_channels == 4 and torch.isfinite(terms["dynamic"])

    def test_exception(self, tmp_path, synthetic):
        with pytest.raises(ValueError, match="stage"):
            train_stage(_model(), synthetic, tmp_path, stage=3, epochs=1)
        empty = SyntheticLabels(n=0)
        with pytest.raises(ValueError, match="no samples"):
            train_stage(_model(), empty, tmp_path, stage=1, epochs=1)


@pytest.mark.slow
def test_torchrun_two_processes_hold_the_same_weights(tmp_path):
    worker = Path(__file__).with_name("ddp_worker.py")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).parents[2]))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=0", "--rdzv_backend=c10d", "--rdzv_endpoint=127.0.0.1:0", str(worker), str(tmp_path)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    s0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    s1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert s0["steps"] == s1["steps"] == 2
    assert s0["changed"]  # training moved the weights
    for k in s0["state"]:
        assert torch.equal(s0["state"][k], s1["state"][k]), k
