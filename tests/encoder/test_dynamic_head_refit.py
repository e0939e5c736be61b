"""The dynamic-head follow-up: sqrt weighting, the stage-3 head-only refit, the training-set decision threshold."""

from __future__ import annotations

import json

import pytest
import torch

from creste_lab.encoder.config import TrainConfig
from creste_lab.encoder.evaluate import predict, sample_metrics
from creste_lab.encoder.losses import dynamic_ce_loss, dynamic_class_weights
from creste_lab.encoder.model import CresteEncoder
from creste_lab.encoder.train import (
    best_dynamic_threshold,
    dynamic_label_counts,
    dynamic_probabilities,
    latest_checkpoint,
    load_checkpoint,
    resolve_dynamic_weights,
    set_dynamic_threshold,
    train_dynamic_head,
    train_stage,
)

from .conftest import tiny_encoder_config, tiny_pipeline


def _model(**train):
    torch.manual_seed(0)
    return CresteEncoder(tiny_encoder_config(**train), tiny_pipeline())


def test_sqrt_frequency_is_the_root_of_the_frequency_weights(synthetic):
    want = dynamic_class_weights(dynamic_label_counts(synthetic, synthetic.keys(), 2)).sqrt()
    got = resolve_dynamic_weights(_model(dynamic_weighting="sqrt_frequency"), synthetic, synthetic.keys())
    torch.testing.assert_close(got, want)
    assert 1.0 < got[1] / got[0] < (want[1] / want[0]) ** 2
    with pytest.raises(ValueError, match="dynamic_weighting"):
        TrainConfig(dynamic_weighting="sqrt")


def test_head_refit_changes_only_the_dynamic_head_and_fits_it(tmp_path, synthetic):
    m = _model(dynamic_weighting="sqrt_frequency")
    train_stage(m, synthetic, tmp_path, stage=2, epochs=1, max_steps=1, progress=False)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    samples = [synthetic.load(*k) for k in synthetic.keys()]
    out0 = predict(m, samples)
    res = train_dynamic_head(m, synthetic, tmp_path, epochs=25, lr=1e-2, progress=False)
    after = m.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("bev_net.dynamic_head.") for k in changed)
    out1 = predict(m, samples)
    for a, b in [(out0.rgbd.depth_m, out1.rgbd.depth_m), (out0.bev.static, out1.bev.static), (out0.bev.elevation, out1.bev.elevation)]:
        assert torch.equal(a, b)
    # the head is really fitted: the (sqrt-weighted) dynamic CE on the training samples drops
    w = resolve_dynamic_weights(m, synthetic, synthetic.keys())
    y = torch.stack([s.dynamic_bev for s in samples])
    fov = torch.stack([s.fov_mask for s in samples])
    loss0, loss1 = (float(dynamic_ce_loss(o.bev.dynamic, y, fov, class_weights=w)) for o in (out0, out1))
    assert loss1 < 0.8 * loss0 and 0.0 <= res["train_iou"] <= 1.0
    ck = latest_checkpoint(tmp_path)
    rec = json.loads(ck.read_text())
    assert ck.name == "stage3_epoch025.json" and rec["stage"] == 3 and rec["dynamic_train_iou"] == pytest.approx(res["train_iou"])
    # stage 2 counts as done, and the checkpoint reloads into a fresh model
    assert train_stage(m, synthetic, tmp_path, stage=2, epochs=1, progress=False) == {}
    fresh = _model()
    load_checkpoint(ck, fresh)
    assert all(torch.equal(v, fresh.state_dict()[k]) for k, v in after.items())


def test_head_refit_rejects_a_supcon_head(tmp_path, synthetic):
    import dataclasses

    cfg = tiny_encoder_config()
    cfg = dataclasses.replace(cfg, bev=dataclasses.replace(cfg.bev, dynamic_loss="supcon"))
    with pytest.raises(ValueError, match="cross-entropy"):
        train_dynamic_head(CresteEncoder(cfg, tiny_pipeline()), synthetic, tmp_path, epochs=1, progress=False)


class TestDecisionThreshold:
    def test_best_threshold_maximises_the_per_sample_iou(self):
        rows = [(torch.tensor([0.95, 0.8, 0.7, 0.1]), torch.tensor([True, True, False, False])),
                (torch.tensor([0.9, 0.75]), torch.tensor([True, False])),
                (torch.tensor([0.99]), torch.tensor([False]))]  # fmt: skip  # no positive: not in the mean
        th, iou = best_dynamic_threshold(rows, [0.5, 0.72, 0.78, 0.85])
        assert (th, iou) == (0.78, 1.0)
        assert best_dynamic_threshold(rows, [0.5])[1] == pytest.approx((2 / 3 + 1 / 2) / 2)
        with pytest.raises(ValueError, match="positive"):
            best_dynamic_threshold(rows[2:])

    def test_folded_threshold_equals_thresholding_the_probability(self, synthetic):
        m = _model()
        with torch.no_grad():  # spread the untrained head's nearly constant logits, so thresholds are not ties
            m.bev_net.dynamic_head.proj.weight.normal_(0.0, 3.0, generator=torch.Generator().manual_seed(1))
        samples = [synthetic.load(*k) for k in synthetic.keys()]
        p0 = torch.softmax(predict(m, samples).bev.dynamic, 1)[:, 1]
        v = p0.flatten().sort().values
        k = int(0.9 * v.numel())
        th = float((v[k] + v[k + 1]) / 2)  # between two probabilities: no tie at the boundary
        before = predict(m, samples)
        set_dynamic_threshold(m, th)
        after = predict(m, samples)
        assert torch.equal(after.bev.dynamic.argmax(1) > 0, p0 > th)
        assert torch.equal(before.bev.static, after.bev.static) and torch.equal(before.bev.elevation, after.bev.elevation)
        rows = dynamic_probabilities(m, synthetic, synthetic.keys())
        s, i = samples[0], 0
        got = sample_metrics(after, s, i)
        assert got["dynamic_predicted_cells"] == float(((p0[i] > th) & s.fov_mask).sum()) == float((rows[0][0] > 0.5).sum())
        with pytest.raises(ValueError, match="threshold"):
            set_dynamic_threshold(m, 1.0)
