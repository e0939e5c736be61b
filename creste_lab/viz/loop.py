"""Close the loop from the UI: retrain the reward on a sequence with the counterfactuals a person drew.

:func:`~creste_lab.reward.demos.sequence_demo_set` (re-exported here) turns a generated sequence (CODa layout + ``sim_gt``) into reward-training windows
keyed exactly as the inspector stores annotations — ``(sequence, frame)`` — with ground-truth structured BEV
inputs from the sequence's world crop. :func:`make_retrain` returns the function the inspector's "retrain"
button calls: it trains the MS-FCN (Phase III α where the store has bad counterfactuals, plain MaxEnt where it
has none) and returns a reward layer to show.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from creste_lab.config import get_preset
from creste_lab.data.coda import CodaDataset
from creste_lab.geometry import BevGrid
from creste_lab.reward.demos import sequence_demo_set

__all__ = ["sequence_demo_set", "make_retrain", "reward_rgb"]

log = logging.getLogger(__name__)


def reward_rgb(reward: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) reward to (H, W, 3) uint8 (viridis, min–max over valid cells; invalid cells grey)."""
    import matplotlib

    r = np.asarray(reward, dtype=np.float64)
    m = np.isfinite(r) if valid is None else (np.asarray(valid, bool) & np.isfinite(r))
    lo, hi = (np.min(r[m]), np.max(r[m])) if m.any() else (0.0, 1.0)
    t = np.clip((r - lo) / max(hi - lo, 1e-9), 0, 1)
    rgb = (matplotlib.colormaps["viridis"](t)[..., :3] * 255).astype(np.uint8)
    rgb[~m] = 110
    return rgb


def make_retrain(root: str | Path, sequence: str, *, preset: str = "lab", epochs: int | None = None, seed: int = 0,
                 every: int = 5, name: str = "reward (retrained)") -> Callable:  # fmt: skip
    """The inspector's retrain hook: ``store → {name: BevProvider}`` (trains on every ``every``-th frame's window)."""
    from creste_lab.reward.active import counterfactual_visits
    from creste_lab.reward.bev_inputs import world_bev_features
    from creste_lab.reward.config import get_reward_preset
    from creste_lab.reward.train import predict_reward, train_reward_model
    from creste_lab.sim.groundtruth import load_ground_truth

    demos = sequence_demo_set(root, sequence, preset=preset, every=every)
    gt = load_ground_truth(root, sequence)
    traj = CodaDataset(root).poses(sequence)
    cfg = get_reward_preset(preset)
    grid: BevGrid = demos.grid
    fov = grid_fov(preset, grid)

    def retrain(store) -> dict:
        cf, has = counterfactual_visits(demos, store)
        alpha = cfg.active.phase3_alpha if bool(has.any()) else 0.0
        irl = dataclasses.replace(cfg.irl, alpha=alpha, epochs=cfg.irl.epochs if epochs is None else epochs)
        log.info("retrain: %d windows, %d with counterfactuals, alpha %.2f", len(demos), int(has.sum()), alpha)
        model = train_reward_model(demos, irl, cfg.msfcn, generator=torch.Generator().manual_seed(seed), cf_visits=cf).model

        def provider(frame: int) -> tuple[np.ndarray, BevGrid]:
            pose = np.r_[traj.xyz_m[frame, :2], traj.yaw_rad[frame]]
            r = predict_reward(model, world_bev_features(gt.world, pose, grid)[None])[0].numpy()
            return reward_rgb(r, fov), grid

        provider.model = model  # for notebooks and tests
        return {name: provider}

    return retrain


def grid_fov(preset: str, grid: BevGrid) -> np.ndarray:
    """The preset's FOV trapezoid on a (reward) grid."""
    b = get_preset(preset).bev
    return grid.fov_mask(b.fov_deg, b.fov_near_m, b.fov_far_m)
