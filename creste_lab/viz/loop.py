"""Close the loop from the UI: retrain the reward on a sequence with the counterfactuals a person drew.

:func:`~creste_lab.reward.demos.sequence_demo_set` (re-exported here) turns a generated sequence (CODa layout + ``sim_gt``) into reward-training windows
keyed exactly as the inspector stores annotations — ``(sequence, frame)``. :func:`make_retrain` returns the
function the inspector's "retrain" button calls: it trains the MS-FCN (Phase III α where the store has bad
counterfactuals, plain MaxEnt where it has none) on the windows of every ``every``-th frame and of every frame
the store annotates, and returns a reward layer to show. Its inputs are the ground-truth structured BEV of the
world crop by default, or any per-window features — the inspector's default passes the shipped encoder's
``y_bev`` and continues training the shipped reward.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from creste_lab.data.coda import CodaDataset
from creste_lab.geometry import BevGrid
from creste_lab.reward.demos import DemoSet, sequence_demo_set

if TYPE_CHECKING:  # for annotations only; the training code is imported on the first retrain
    from creste_lab.presets import PresetConfig
    from creste_lab.reward.annotations import AnnotationStore
    from creste_lab.reward.msfcn import MultiScaleFCN
    from creste_lab.viz.layers import BevProvider

__all__ = ["sequence_demo_set", "make_retrain", "RetrainedRewardLayer", "reward_rgb"]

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


def make_retrain(root: str | Path, sequence: str, *, preset: str | PresetConfig = "lab", epochs: int | None = None,
                 seed: int = 0, every: int = 5, name: str = "reward (retrained)", features: Callable | None = None,
                 frame_features: Callable[[int], torch.Tensor] | None = None,
                 init: Callable[[], MultiScaleFCN] | None = None,
                 ) -> Callable[[AnnotationStore], dict[str, BevProvider]]:  # fmt: skip
    """The inspector's retrain hook: ``store → {name: BevProvider}``.

    Each call trains on the expert windows starting at every ``every``-th frame and at every frame of
    ``sequence`` the store annotates (so a drawing on any frame is trained on), as Phase III (α) where the
    store has bad counterfactuals and plain MaxEnt where it has none. The windows are built on the first
    call that needs them (and kept), so making the hook is cheap.

    Args:
        root: a generated CODa-layout folder (with ``sim_gt``: the expert windows and their costs).
        sequence: the sequence.
        preset: reward preset, a name or a :class:`~creste_lab.presets.PresetConfig` (its reward branch and its
            pipeline's reward grid).
        epochs: training epochs (default: the preset's).
        seed: initialisation and shuffling seed (the same for every call, so two calls differ only by the store).
        every: a window starts at every ``every``-th frame.
        name: the returned layer's name.
        features: ``window → (C, H, W)`` reward input of a training window (default: the ground-truth
            structured BEV of the world crop), e.g. the encoder's ``y_bev`` cut to the reward grid. With other
            inputs than the ground truth, the retrain uses ``RewardConfig.for_encoder_inputs()`` (Phase III keeps
            Phase I's gradient-penalty weight and ranks by mean reward per cell), as
            ``runtime.weights.train_runtime_reward`` does.
        frame_features: ``frame → (C, H, W)`` the same input for any frame, for the returned layer; needed with ``features``.
        init: ``() → reward network`` to continue training (e.g. the shipped reward); default: a fresh MS-FCN.

    Returns:
        ``retrain(store) -> {name: provider}``, the provider a :class:`RetrainedRewardLayer` (its ``model`` is the
        trained network).
    """
    from creste_lab.presets import preset_config
    from creste_lab.reward.active import counterfactual_inputs, phase3_irl
    from creste_lab.reward.config import get_reward_preset, reward_grid
    from creste_lab.reward.train import train_reward_model

    if (features is None) != (frame_features is None):
        raise ValueError("make_retrain: give features and frame_features together (training and display inputs)")
    tree = preset_config(preset)
    cfg = get_reward_preset(tree) if features is None else get_reward_preset(tree).for_encoder_inputs()
    spec = reward_grid(tree.pipeline.bev)
    every_frames = range(0, len(CodaDataset(root).poses(sequence).T_world_body), every)
    demo_sets: dict[tuple[int, ...], DemoSet] = {}  # the last window set built

    def windows(frames: tuple[int, ...]) -> DemoSet:
        if frames not in demo_sets:
            demo_sets.clear()
            demo_sets[frames] = sequence_demo_set(root, sequence, preset=tree, frames=frames, features=features)
        return demo_sets[frames]

    @functools.cache
    def world_features() -> Callable[[int], torch.Tensor]:
        """``frame → (C, H, W)`` ground-truth structured BEV at the frame's pose (the default display input)."""
        from creste_lab.data.groundtruth import load_ground_truth
        from creste_lab.reward.bev_inputs import world_bev_features

        gt, traj = load_ground_truth(root, sequence), CodaDataset(root).poses(sequence)
        return lambda frame: torch.as_tensor(world_bev_features(gt.world, np.r_[traj.xyz_m[frame, :2], traj.yaw_rad[frame]], spec.grid))

    def retrain(store: AnnotationStore) -> dict[str, BevProvider]:
        annotated = {f for s, f in store.keys() if s == sequence}
        demos = windows(tuple(sorted(set(every_frames) | annotated)))
        irl = phase3_irl(cfg, epochs=cfg.irl.epochs if epochs is None else epochs)
        cf = counterfactual_inputs(demos, store, cfg, irl=irl)
        if not bool(cf.has_cf.any()):
            irl = dataclasses.replace(irl, alpha=0.0)
        log.info("retrain: %d windows, %d with counterfactuals, alpha %.2f, ranking weight %.2f", len(demos),
                 int(cf.has_cf.sum()), irl.alpha, irl.cf_rank_weight)  # fmt: skip
        # cf.train_kwargs() spelled out: mypy cannot match its dict[str, Tensor | None] to the other keywords
        model = train_reward_model(demos, irl, cfg.msfcn, generator=torch.Generator().manual_seed(seed),
                                   cf_visits=cf.visits, cf_paths=cf.paths, cf_weights=cf.weights, cf_levels=cf.levels,
                                   model=None if init is None else init()).model  # fmt: skip
        fov = demos.spec.fov_mask()  # the reward grid's own FOV, as training masks it
        show = frame_features if frame_features is not None else world_features()
        return {name: RetrainedRewardLayer(model, show, fov, demos.grid)}

    return retrain


@dataclass(frozen=True, eq=False)
class RetrainedRewardLayer:
    """The provider :func:`make_retrain`'s hook returns: ``frame → (reward colours, reward grid)``."""

    model: MultiScaleFCN
    """The trained network (for notebooks and tests)."""
    features: Callable[[int], torch.Tensor]
    """``frame → (C, H, W)`` the network's input."""
    fov: np.ndarray
    """(H, W) bool cells shown in colour (grey elsewhere)."""
    grid: BevGrid
    """The reward grid."""

    def __call__(self, frame: int) -> tuple[np.ndarray, BevGrid]:
        """The reward of a frame, coloured (:func:`reward_rgb`)."""
        from creste_lab.reward.train import predict_reward

        r = predict_reward(self.model, torch.as_tensor(self.features(frame), dtype=torch.float32)[None])[0].numpy()
        return reward_rgb(r, self.fov), self.grid
