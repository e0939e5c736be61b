"""Reward distillation: a reward on the runtime's input, regressed onto a reward learned on a richer one.

CREStE learns its reward by IRL on the perceptual encoder's ``y_bev``. Where that input is weak — a lab encoder whose
features tell a cell's range better than its terrain — IRL on it explains the expert by range (``docs/reward.md`` §7,
"The reward on the encoder's features"). Distillation splits the two jobs: the reward is learned by
counterfactual IRL on a structured BEV that shows terrain (the embedded world's ground truth, or, on one's own
data, the label set's accumulated BEV), then a second network that reads the runtime's input is fitted to reproduce
it window by window. The target of a window is the teacher's reward standardised over the window's FOV cells (mean
0, standard deviation 1): the planner reads a cost map's order within a frame, not its offset, and curbs the
teacher prices at −20 would otherwise dominate the squared error.

The loss is the mean squared error over FOV cells; cells outside the FOV are unconstrained, as in IRL.
"""

from __future__ import annotations

import logging
import time

import torch
from torch import Tensor
from tqdm.auto import tqdm

from creste_lab.reward.config import DistillConfig, MsfcnConfig
from creste_lab.reward.demos import DemoSet
from creste_lab.reward.msfcn import MultiScaleFCN
from creste_lab.reward.train import TrainResult, calibrate_cost

__all__ = ["standardise_over_fov", "distill_reward"]

logger = logging.getLogger(__name__)


def standardise_over_fov(reward: Tensor, fov: Tensor) -> Tensor:
    """(N, H, W) rewards shifted and scaled per window to mean 0 and standard deviation 1 over the ``fov`` cells.

    A window whose FOV reward is constant becomes 0 there (its standard deviation is clamped at 1e-6).

    Example:
        >>> r = torch.tensor([[[1.0, 3.0], [5.0, 100.0]]])
        >>> standardise_over_fov(r, torch.tensor([[True, True], [True, False]]))[0, 0]
        tensor([-1.,  0.])
    """
    if reward.ndim != 3 or tuple(fov.shape) != tuple(reward.shape[1:]) or fov.dtype != torch.bool:
        raise ValueError(f"standardise_over_fov: reward (N, H, W) and a bool (H, W) fov, got {tuple(reward.shape)} "
                         f"and {tuple(fov.shape)} {fov.dtype}")  # fmt: skip
    v = reward[:, fov].double()
    mu, sd = v.mean(1), v.std(1).clamp_min(1e-6)
    return ((reward.double() - mu[:, None, None]) / sd[:, None, None]).to(reward.dtype)


def distill_reward(student: DemoSet, target: Tensor, msfcn: MsfcnConfig, cfg: DistillConfig = DistillConfig(), *,
                   generator: torch.Generator, channels: tuple[int, ...] | None = None,
                   progress: bool = False) -> TrainResult:  # fmt: skip
    """Fit a fresh reward network on ``student.features`` to the standardised teacher reward ``target``.

    Args:
        student: the windows with the student's inputs (e.g. the encoder's ``y_bev``; float16 or float32).
        target: (N, H, W) the teacher's reward of the same windows, in the same order (standardised here).
        msfcn: the student network's widths.
        cfg: epochs and optimiser; ``cfg.frame_norm`` standardises each channel the student reads per frame over the
            FOV (:class:`~creste_lab.reward.msfcn.InputAdapter`).
        channels: the input channels the student reads (e.g. :func:`~creste_lab.reward.config.y_bev_channels` of
            ``cfg.input_groups``); None: all. The network still takes the whole input, so its readers need not know.
        generator: initialisation and shuffling randomness.
        progress: a tqdm bar.

    Returns:
        A :class:`~creste_lab.reward.train.TrainResult`; the model has the fixed cost range of
        :func:`~creste_lab.reward.train.calibrate_cost` on ``student``, and the history one ``{epoch, mse, lr,
        seconds}`` per epoch.

    Raises:
        ValueError: ``target`` does not match the windows, or is not finite on the FOV.
    """
    N = len(student)
    if tuple(target.shape) != tuple(student.expert_visits.shape):
        raise ValueError(f"distill_reward: target must be {tuple(student.expert_visits.shape)}, got {tuple(target.shape)}")
    fov = torch.from_numpy(student.spec.fov_mask())
    if not torch.isfinite(target[:, fov]).all():
        raise ValueError("distill_reward: the teacher's reward is not finite on the FOV")
    y = standardise_over_fov(target.float(), fov)
    with torch.random.fork_rng(devices=[]):  # the initialisation comes from the caller's generator
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=generator)))
        model = MultiScaleFCN(student.features.shape[1], msfcn, channels=channels,
                              frame_norm_mask=fov if cfg.frame_norm else None)  # fmt: skip
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, cfg.lr_gamma)
    history = []
    bar = tqdm(total=cfg.epochs * -(-N // cfg.batch_size), disable=not progress, desc="distill-reward")
    for epoch in range(cfg.epochs):
        model.train()
        t0, total = time.perf_counter(), 0.0
        for idx in torch.randperm(N, generator=generator).split(cfg.batch_size):
            r = model(student.features[idx].float())
            loss = (r - y[idx])[:, fov].square().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            bar.update()
        history.append({"epoch": epoch, "mse": total / N, "lr": opt.param_groups[0]["lr"], "seconds": time.perf_counter() - t0})
        sched.step()
        logger.info("distill epoch %d: mse %.4f (%.0f s)", epoch, total / N, history[-1]["seconds"])
    bar.close()
    model.eval()
    model.cost_calibration = calibrate_cost(model, student)
    model.grid = student.grid
    return TrainResult(model, history)
