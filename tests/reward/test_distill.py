"""Reward distillation: the standardised target, and a student on other inputs that learns the teacher's order."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from creste_lab.reward.config import DistillConfig, MsfcnConfig
from creste_lab.reward.distill import distill_reward, standardise_over_fov
from creste_lab.reward.evaluate import _concordance
from creste_lab.reward.train import predict_reward

TINY = MsfcnConfig(prepool=(8, 8), skip=(8, 4), trunk=(8, 8), kernels="1x1")


def test_standardise_over_fov_hand_values():
    r = torch.tensor([[[1.0, 3.0], [5.0, 100.0]], [[2.0, 2.0], [2.0, -7.0]]])
    fov = torch.tensor([[True, True], [True, False]])
    z = standardise_over_fov(r, fov)
    torch.testing.assert_close(z[0][fov], torch.tensor([-1.0, 0.0, 1.0]))  # mean 3, std 2 over the FOV
    assert z[0, 1, 1] == pytest.approx((100 - 3) / 2)  # outside the FOV: the same shift and scale
    torch.testing.assert_close(z[1][fov], torch.zeros(3))  # constant over the FOV
    with pytest.raises(ValueError, match="bool"):
        standardise_over_fov(r, fov.float())


def _order_agreement(pred: torch.Tensor, true: torch.Tensor, fov: np.ndarray) -> float:
    conc = pairs = 0.0
    for p, t in zip(pred.numpy(), true.numpy()):
        lv = np.round(t[fov], 3)
        c, n = _concordance(lv, p[fov].astype(np.float64), np.unique(lv))
        conc, pairs = conc + c, pairs + n
    return conc / pairs


def test_student_on_other_inputs_learns_the_teachers_order(street_demos):
    d = street_demos
    fov = d.spec.fov_mask()
    cost = d.cost.clone()
    cost[~torch.isfinite(cost)] = 20.0
    teacher = -cost  # a teacher that prices terrain exactly
    # the student reads the same terrain through a different, mixed basis of channels plus noise
    g = torch.Generator().manual_seed(0)
    mix = torch.randn(d.features.shape[1], 6, generator=g)
    x = torch.einsum("nchw,cd->ndhw", d.features, mix) + 0.05 * torch.randn(len(d), 6, *d.features.shape[2:], generator=g)
    student = dataclasses.replace(d, features=x.half())
    res = distill_reward(student, teacher, TINY, DistillConfig(epochs=60, lr=1e-2, batch_size=3, lr_gamma=0.97),
                         generator=torch.Generator().manual_seed(0))  # fmt: skip
    assert res.history[-1]["mse"] < 0.5 * res.history[0]["mse"]
    learned = _order_agreement(-predict_reward(res.model, student.features), cost, fov)
    untrained = distill_reward(student, teacher, TINY, DistillConfig(epochs=0), generator=torch.Generator().manual_seed(0))
    before = _order_agreement(-predict_reward(untrained.model, student.features), cost, fov)
    assert learned > 0.98 and learned > before + 0.05  # measured: 0.996 against 0.892 untrained
    lo, hi = res.model.cost_calibration
    assert hi > lo
    with pytest.raises(ValueError, match="target must be"):
        distill_reward(student, teacher[:2], TINY, generator=torch.Generator())
    bad = teacher.clone()
    bad[0][torch.from_numpy(fov)] = float("-inf")
    with pytest.raises(ValueError, match="not finite"):
        distill_reward(student, bad, TINY, generator=torch.Generator())


def test_frame_norm_student_ignores_a_per_frame_shift_that_breaks_a_plain_one(street_demos):
    """A held-out "lighting" change — every channel of a frame scaled and shifted alike — leaves a student with
    per-frame standardisation exactly where it was, and costs a plain student its order."""
    d = street_demos
    fov = d.spec.fov_mask()
    cost = d.cost.clone()
    cost[~torch.isfinite(cost)] = 20.0
    cfg = DistillConfig(epochs=60, lr=1e-2, batch_size=3, lr_gamma=0.97)
    plain = distill_reward(d, -cost, TINY, cfg, generator=torch.Generator().manual_seed(0)).model
    normed = distill_reward(d, -cost, TINY, dataclasses.replace(cfg, frame_norm=True), generator=torch.Generator().manual_seed(0)).model
    g = torch.Generator().manual_seed(1)
    scale = 0.3 + 2.0 * torch.rand(len(d), d.features.shape[1], 1, 1, generator=g)
    shifted = d.features.float() * scale + 3.0 * torch.randn(len(d), d.features.shape[1], 1, 1, generator=g)
    r_same, r_shift = predict_reward(normed, d.features.float()), predict_reward(normed, shifted)
    torch.testing.assert_close(r_shift, r_same, atol=1e-4, rtol=1e-4)
    before, after = (_order_agreement(-predict_reward(plain, x), cost, fov) for x in (d.features.float(), shifted))
    normed_order = _order_agreement(-r_same, cost, fov)
    assert normed_order > 0.95 and after < before - 0.2  # measured: 1.00 for both on the frames as they are; plain 0.36 shifted


def test_student_reads_only_its_channels(street_demos):
    d = street_demos
    cost = d.cost.clone()
    cost[~torch.isfinite(cost)] = 20.0
    C = d.features.shape[1]
    noise = torch.randn(len(d), 3, *d.features.shape[2:], generator=torch.Generator().manual_seed(2))
    student = dataclasses.replace(d, features=torch.cat([noise, d.features.float()], 1))  # 3 noise channels first
    keep = tuple(range(3, 3 + C))
    res = distill_reward(student, -cost, TINY, DistillConfig(epochs=2), channels=keep, generator=torch.Generator().manual_seed(0))
    assert res.model.in_channels == C + 3 and res.model.prepool[0][0].in_channels == C
    other = student.features.clone()
    other[:, :3] = 100.0  # the channels it does not read
    torch.testing.assert_close(predict_reward(res.model, other), predict_reward(res.model, student.features))
