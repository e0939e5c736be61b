"""The rare dynamic class (frequency class weights), the label-set cache, combined sources, evaluation details."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from creste_lab.encoder.config import EncoderConfig, TrainConfig
from creste_lab.encoder.evaluate import sample_metrics
from creste_lab.encoder.losses import dynamic_ce_loss, dynamic_class_weights
from creste_lab.encoder.model import CresteEncoder
from creste_lab.encoder.targets import TeacherFrom, collate
from creste_lab.encoder.train import (
    compute_losses,
    dynamic_label_counts,
    latest_checkpoint,
    resolve_dynamic_weights,
    train_stage,
)

from .conftest import SyntheticLabels, tiny_encoder_config, tiny_pipeline


def _model(**train):
    torch.manual_seed(0)
    return CresteEncoder(tiny_encoder_config(**train), tiny_pipeline())


class TestDynamicClassWeights:
    def test_known_values(self):
        w = dynamic_class_weights(torch.tensor([1.0, 0.0]))
        assert float(w[0]) == pytest.approx(1 / np.log(2.02)) and float(w[1]) == pytest.approx(1 / np.log(1.02))
        w = dynamic_class_weights(torch.tensor([500.0, 500.0]))
        assert float(w[0]) == pytest.approx(float(w[1]))

    def test_rarer_class_gets_the_larger_weight(self):
        w = dynamic_class_weights(torch.tensor([9700.0, 300.0]))
        assert w[1] > 10 * w[0]

    def test_exception(self):
        with pytest.raises(ValueError, match="c must be"):
            dynamic_class_weights(torch.tensor([1.0, 1.0]), c=1.0)
        with pytest.raises(ValueError, match="non-negative"):
            dynamic_class_weights(torch.tensor([1.0, -1.0]))
        with pytest.raises(ValueError, match="dynamic_weighting"):
            TrainConfig(dynamic_weighting="balanced")

    def test_weighting_turns_ambiguous_rare_cells_on(self):
        """Cells whose evidence says 'dynamic with probability 0.3' (3 % positives overall): the plain CE optimum
        calls them background (IoU 0); with the frequency weights the optimum calls them dynamic (IoU 0.3)."""
        group = (torch.arange(1000) < 100).long()  # 100 ambiguous cells, 900 clear background
        labels = (torch.arange(1000) < 30).long().view(1, 1, 1000)  # 30 of the ambiguous cells are dynamic
        w = dynamic_class_weights(torch.bincount(labels.flatten(), minlength=2).double())
        ious = {}
        for name, cw in (("plain", None), ("weighted", w)):
            table = torch.zeros(2, 2, requires_grad=True)  # logits per evidence group
            opt = torch.optim.Adam([table], lr=0.1)
            for _ in range(300):
                opt.zero_grad()
                dynamic_ce_loss(table[group].t().reshape(1, 2, 1, 1000), labels, class_weights=cw).backward()
                opt.step()
            pred = table[group].argmax(1) == 1
            truth = labels.flatten() == 1
            ious[name] = float((pred & truth).sum() / (pred | truth).sum())
        assert ious == {"plain": 0.0, "weighted": pytest.approx(0.3)}


class TestDynamicWeightsInTraining:
    def test_counts_are_fov_cells_of_the_training_keys(self, synthetic):
        keys = synthetic.keys()[:2]
        counts = dynamic_label_counts(synthetic, keys, 2)
        want = sum(torch.bincount(synthetic.load(*k).dynamic_bev[synthetic.load(*k).fov_mask], minlength=2) for k in keys)
        assert counts.tolist() == want.double().tolist() and counts[1] > 0

    def test_compute_losses_applies_the_weights(self, synthetic):
        m = _model()
        batch = collate([synthetic.load("s", i) for i in range(2)])
        w = torch.tensor([1.0, 20.0])
        m.eval()  # same BatchNorm statistics in every forward
        weighted = compute_losses(m, batch, 2, torch.Generator().manual_seed(0), w)["dynamic"]
        plain = compute_losses(m, batch, 2, torch.Generator().manual_seed(0))["dynamic"]
        out = m(batch["rgb"], batch["depth_m"], batch["p2p"], teacher=batch["teacher"])
        target = batch["dynamic_bev"].masked_fill(~batch["fov_mask"], -100)
        manual = m.cfg.loss.dynamic * F.cross_entropy(out.bev.dynamic, target, weight=w, ignore_index=-100)
        torch.testing.assert_close(weighted, manual)
        assert not torch.isclose(weighted, plain)

    def test_mover_depth_weight_is_a_weighted_mean_over_labelled_pixels(self, synthetic):
        import dataclasses

        from creste_lab.encoder.losses import depth_ce_loss, depth_l1_loss

        m = _model()
        samples = [synthetic.load("s", i) for i in range(2)]
        batch = collate(samples)
        assert "dynamic_mask" not in batch  # the synthetic source has no mover mask
        m.cfg = dataclasses.replace(m.cfg, loss=dataclasses.replace(m.cfg.loss, mover_depth=5.0))
        with pytest.raises(ValueError, match="dynamic_mask"):
            compute_losses(m, batch, 1)
        with pytest.raises(ValueError, match="mover_depth"):
            dataclasses.replace(m.cfg.loss, mover_depth=-1.0)
        mask = torch.zeros_like(samples[0].depth_label_m, dtype=torch.bool)
        mask[:4] = True
        batch = collate([dataclasses.replace(s, dynamic_mask=mask) for s in samples])
        m.eval()
        out = m.rgbd(batch["rgb"], batch["depth_m"])
        bins = m.cfg.rgbd.depth_bins
        target = bins.bin_of(batch["depth_label_m"])
        valid = target >= 0
        ce = F.cross_entropy(out.depth_logits, target.masked_fill(~valid, -100), ignore_index=-100, reduction="none")
        w = torch.where(batch["dynamic_mask"], 5.0, 1.0)
        want_ce = (ce * w)[valid].sum() / w[valid].sum()
        l1 = F.smooth_l1_loss(out.depth_m, batch["depth_label_m"], beta=0.5, reduction="none")
        want_l1 = (l1 * w)[valid].sum() / w[valid].sum()
        got = compute_losses(m, batch, 1)
        torch.testing.assert_close(got["depth_ce"], m.cfg.loss.depth_ce * want_ce)
        torch.testing.assert_close(got["depth_l1"], m.cfg.loss.depth_l1 * want_l1)
        # uniform weights are the plain mean
        ones = torch.ones_like(batch["depth_label_m"])
        torch.testing.assert_close(depth_ce_loss(out.depth_logits, batch["depth_label_m"], bins, ones),
                                   depth_ce_loss(out.depth_logits, batch["depth_label_m"], bins))  # fmt: skip
        torch.testing.assert_close(depth_l1_loss(out.depth_m, batch["depth_label_m"], bins, pixel_weight=ones),
                                   depth_l1_loss(out.depth_m, batch["depth_label_m"], bins))  # fmt: skip
        assert not torch.isclose(got["depth_ce"], m.cfg.loss.depth_ce * ce[valid].mean())

    def test_train_stage_uses_and_records_frequency_weights(self, tmp_path, synthetic):
        m = _model()
        train_stage(m, synthetic, tmp_path, stage=2, epochs=1, max_steps=1, progress=False)
        rec = json.loads(latest_checkpoint(tmp_path).read_text())
        want = dynamic_class_weights(dynamic_label_counts(synthetic, synthetic.keys(), 2))
        assert rec["dynamic_class_weights"] == pytest.approx(want.tolist()) and rec["dynamic_class_weights"][1] > 5 * rec["dynamic_class_weights"][0]

    def test_none_and_explicit_weights(self, synthetic):
        assert resolve_dynamic_weights(_model(dynamic_weighting="none"), synthetic, synthetic.keys()) is None
        w = resolve_dynamic_weights(_model(dynamic_class_weights=[1.0, 7.0]), synthetic, synthetic.keys())
        assert w.tolist() == [1.0, 7.0]
        with pytest.raises(ValueError, match="entries"):
            resolve_dynamic_weights(_model(dynamic_class_weights=[1.0, 2.0, 3.0]), synthetic, synthetic.keys())

    def test_config_round_trip_keeps_explicit_weights(self):
        cfg = tiny_encoder_config(dynamic_class_weights=[1.0, 3.5])
        back = EncoderConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
        assert back == cfg and back.train.dynamic_class_weights == (1.0, 3.5)


class TestSources:
    def test_teacher_from_replaces_only_the_teacher_and_intersects_keys(self):
        base, other = SyntheticLabels(n=3, seed=0), SyntheticLabels(n=2, seed=1)
        src = TeacherFrom(base, other)
        assert src.keys() == [("s", 0), ("s", 1)]
        s = src.load("s", 1)
        assert torch.equal(s.teacher, other.load("s", 1).teacher) and torch.equal(s.static_bev, base.load("s", 1).static_bev)
        assert not torch.equal(s.teacher, base.load("s", 1).teacher)

    def test_label_set_cache(self, tmp_path):
        from creste_lab.config import get_preset
        from creste_lab.data.samples import sample_root
        from creste_lab.encoder.targets import LabelSetLabels

        pc = get_preset("lab")
        R, C = pc.bev.grid.shape
        (tmp_path / "0" / "labels").mkdir(parents=True)

        def write(depth_mm):
            np.savez(tmp_path / "0" / "labels" / "5.npz", depth_sparse_mm=np.zeros((256, 306), np.uint16), depth_dense_mm=np.full((256, 306), depth_mm, np.uint16),
                     teacher_pca=np.ones((8, 64, 76), np.float16), static_bev=np.ones((R, C), np.uint16), dynamic_bev=np.zeros((3, R, C), np.uint16),
                     elevation=np.zeros((2, R, C), np.float32))  # fmt: skip

        write(5000)
        cached = LabelSetLabels(sample_root(), tmp_path, pc, teacher_channels=8)
        fresh = LabelSetLabels(sample_root(), tmp_path, pc, teacher_channels=8, cache=False)
        assert cached.load("0", 5) is cached.load("0", 5)
        fresh.load("0", 5)
        write(7000)
        assert float(cached.load("0", 5).depth_label_m.mean()) == pytest.approx(5.0)
        assert float(fresh.load("0", 5).depth_label_m.mean()) == pytest.approx(7.0)


def test_depth_absrel_range_and_dynamic_cell_count(synthetic):
    m = _model()
    s = synthetic.load("s", 0)
    far = s.depth_label_m.clone()
    far[:, : far.shape[1] // 2] = 40.0  # beyond the 25.6 m bins
    s = dataclasses.replace(s, depth_label_m=far)
    with torch.no_grad():
        out = m.eval()(s.rgb[None], s.depth_m[None], s.p2p[None])
    d = out.rgbd.depth_m[0]
    near = (far > 0) & (far < 25.6)
    got = sample_metrics(out, s, depth_range_m=(0.3, 25.6))
    assert got["depth_absrel"] == pytest.approx(float(((d - far).abs() / far)[near].mean()), rel=1e-5)
    assert sample_metrics(out, s)["depth_absrel"] != pytest.approx(got["depth_absrel"])
    assert got["dynamic_cells"] == float(((s.dynamic_bev > 0) & s.fov_mask).sum())


def test_dilate_dynamic_is_metric_and_checks_its_input():
    from creste_lab.encoder.targets import dilate_dynamic

    d = torch.zeros(9, 9, dtype=torch.long)
    d[4, 4] = 1
    assert int(dilate_dynamic(d, 0.1).sum()) == 25  # the reference's 5×5 at 0.1 m
    assert int(dilate_dynamic(d, 0.2).sum()) == 9  # the same 0.2 m half-width at 0.2 m cells
    assert dilate_dynamic(d, 0.2, 0.0) is d
    assert dilate_dynamic(d, 0.1).dtype == torch.long
    with pytest.raises(ValueError, match="rows, cols"):
        dilate_dynamic(d[None], 0.1)
    with pytest.raises(ValueError, match="half_width_m"):
        dilate_dynamic(d, 0.1, -1.0)


def test_ground_truth_dynamic_target_is_the_dilated_lidar_cells():
    from creste_lab.config import get_preset
    from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
    from creste_lab.encoder.targets import GroundTruthLabels, dilate_dynamic

    pc = get_preset("lab")
    raw = GroundTruthLabels(sample_root(), pc, teacher_channels=8, dynamic_dilation_m=0.0)
    dil = GroundTruthLabels(sample_root(), pc, teacher_channels=8)
    frames = [k for k in raw.keys() if k[0] == SAMPLE_SEQUENCE]
    k = max(frames[:40], key=lambda k: int(raw.load(*k).dynamic_bev.sum()))
    r, d = raw.load(*k).dynamic_bev, dil.load(*k).dynamic_bev
    assert int(r.sum()) > 0
    assert torch.equal(d, dilate_dynamic(r, pc.bev.resolution_m))
    assert bool((d >= r).all()) and int(d.sum()) > int(r.sum())


def test_evaluate_runs_scores_against_the_dilated_or_the_bare_dynamic_target(tmp_path):
    from creste_lab.config import get_preset
    from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
    from creste_lab.encoder.commands import evaluate_runs

    pc = get_preset("lab")
    R, C = pc.bev.grid.shape
    fov = pc.bev.grid.fov_mask(pc.bev.fov_deg, pc.bev.fov_near_m, pc.bev.fov_far_m)
    assert fov[39:42, 63:66].all()
    dyn = np.zeros((3, R, C), np.uint16)
    dyn[1, 40, 64] = 1  # one mover cell, 4.8 m ahead
    (tmp_path / SAMPLE_SEQUENCE / "labels").mkdir(parents=True)
    np.savez(tmp_path / SAMPLE_SEQUENCE / "labels" / "5.npz", depth_sparse_mm=np.zeros((256, 306), np.uint16),
             depth_dense_mm=np.full((256, 306), 5000, np.uint16), teacher_pca=np.ones((64, 64, 76), np.float16),
             static_bev=np.ones((R, C), np.uint16), dynamic_bev=dyn, elevation=np.zeros((2, R, C), np.float32))  # fmt: skip
    res = {d: evaluate_runs({"untrained": None}, sample_root(), tmp_path, against="labels", dynamic_dilation_m=d)["untrained"] for d in (0.0, 0.2)}
    assert (res[0.0]["dynamic_cells"], res[0.2]["dynamic_cells"]) == (1.0, 9.0)  # the bare cell; its 3×3 at 0.2 m cells
    assert res[0.0]["samples"] == res[0.2]["samples"] == 1
    assert res[0.2]["depth_absrel"] == res[0.0]["depth_absrel"]  # only the dynamic target changes
