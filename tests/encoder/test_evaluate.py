"""Evaluation metrics: ARI, k-means, and a perfect prediction scoring perfectly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from creste_lab.encoder.bev import BevOutput
from creste_lab.encoder.evaluate import adjusted_rand_index, embedding_to_rgb, kmeans, sample_metrics
from creste_lab.encoder.model import EncoderOutput
from creste_lab.encoder.rgbd import RgbdOutput

from .conftest import SyntheticLabels


def test_ari_known_values():
    a = np.array([0, 0, 1, 1, 2, 2])
    assert adjusted_rand_index(a, a[::-1] + 7) == pytest.approx(1.0)
    assert adjusted_rand_index(np.array([0, 0, 0, 1, 1, 1]), np.array([0, 1, 2, 0, 1, 2])) < 0
    with pytest.raises(ValueError):
        adjusted_rand_index(a, a[:3])


def test_kmeans_separates_blobs():
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.randn(20, 2, generator=g) * 0.1 + c for c in (torch.tensor([0.0, 0.0]), torch.tensor([5.0, 5.0]), torch.tensor([0.0, 5.0]))])
    truth = np.repeat(np.arange(3), 20)
    assert adjusted_rand_index(kmeans(x, 3, g).numpy(), truth) == pytest.approx(1.0)


def test_perfect_prediction_scores_perfectly():
    s = SyntheticLabels(n=1).load("s", 0)
    ids = torch.unique(s.static_bev)
    onehot = (s.static_bev[None] == ids.view(-1, 1, 1)).float() * 5
    elev = torch.stack([s.elevation[0], s.elevation[1] - s.elevation[0]])
    dyn = torch.stack([(s.dynamic_bev == 0).float(), (s.dynamic_bev == 1).float()])
    probs = torch.zeros(1, 128, *s.depth_label_m.shape)
    out = EncoderOutput(RgbdOutput(torch.zeros(1), probs, probs, s.depth_label_m[None], s.teacher[None]), torch.zeros(1), None,
                        BevOutput(onehot[None], dyn[None], elev[None]))
    m = sample_metrics(out, s)
    assert m["depth_absrel"] == pytest.approx(0) and m["teacher_cosine"] == pytest.approx(1) and m["elevation_mae_m"] == pytest.approx(0, abs=1e-6)
    assert m["static_ari"] == pytest.approx(1.0) and m["dynamic_iou"] == pytest.approx(1.0)


def test_embedding_to_rgb_shape():
    img = embedding_to_rgb(torch.randn(8, 5, 7))
    assert img.shape == (5, 7, 3) and img.dtype == np.uint8


def test_pooled_dynamic_iou_counts_false_alarms_in_frames_without_movers(monkeypatch):
    """Two frames: one with movers predicted exactly, one without movers and 3 false-alarm FOV cells.
    The per-frame mean ignores the second frame (IoU 1.0); the pooled IoU is hits / (true ∪ predicted)."""
    import dataclasses

    from creste_lab.encoder import evaluate as ev
    from creste_lab.encoder.model import CresteEncoder

    from .conftest import tiny_encoder_config, tiny_pipeline

    src = SyntheticLabels(n=2)
    a, b = src.load("s", 0), src.load("s", 1)
    src.samples[("s", 1)] = dataclasses.replace(b, dynamic_bev=torch.zeros_like(b.dynamic_bev))
    fov_cells = torch.nonzero(b.fov_mask)[:3]
    alarms = torch.zeros_like(b.dynamic_bev)
    alarms[fov_cells[:, 0], fov_cells[:, 1]] = 1
    masks = {0: (a.dynamic_bev > 0), 1: alarms > 0}

    def fake_predict(model, samples):
        R, C = samples[0].fov_mask.shape
        dyn = torch.stack([torch.stack([(~masks[s.frame]).float(), masks[s.frame].float()]) for s in samples])
        n = len(samples)
        return EncoderOutput(RgbdOutput(torch.zeros(n), None, None, torch.ones(n, *samples[0].depth_label_m.shape[-2:]), None), torch.zeros(n), None,
                             BevOutput(torch.randn(n, 4, R, C), dyn, torch.zeros(n, 2, R, C)))  # fmt: skip

    monkeypatch.setattr(ev, "predict", fake_predict)
    res = ev.evaluate_encoder(CresteEncoder(tiny_encoder_config(), tiny_pipeline()), src)
    true = float(((a.dynamic_bev > 0) & a.fov_mask).sum())
    assert true > 0
    assert res["dynamic_iou"] == pytest.approx(1.0)
    assert (res["dynamic_cells"], res["dynamic_hit_cells"], res["dynamic_predicted_cells"]) == (true, true, true + 3)
    assert res["dynamic_iou_pooled"] == pytest.approx(true / (true + 3))
