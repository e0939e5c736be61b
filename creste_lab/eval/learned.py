"""Plug the reward models of :mod:`creste_lab.reward` into the navigator (the default ``reward_loader``).

:func:`load_reward_model` reads a checkpoint folder written by ``creste-lab reward train``
(``reward.safetensors`` + ``reward.json``, :func:`creste_lab.reward.train.load_checkpoint`) and wraps
the MS-FCN as a :class:`~creste_lab.planning.navigator.RewardModel`:

- ``input_grid`` = ``reward_grid`` = the reward grid of the preset (64×128 @ 0.2 m, the forward
  half, :func:`creste_lab.reward.config.reward_grid`);
- ``valid_mask`` = the training FOV trapezoid (cells outside it read as unknown, cost 1);
- ``make_features(world, agents)`` gives the perception stand-in it was trained on: the 17-channel
  ground-truth structured BEV of :func:`creste_lab.reward.bev_inputs.world_bev_features`, with the
  moving agents as the dynamic channel.

torch and the reward package are imported inside the functions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from creste_lab.eval.costs import AgentObstacles, SimFrame
from creste_lab.geometry import BevGrid
from creste_lab.planning.navigator import TorchRewardModel
from creste_lab.sim.scene import World

if TYPE_CHECKING:  # for annotations only: presets.py pulls in every stage's config (the reward package)
    from creste_lab.presets import PresetConfig

__all__ = ["CheckpointRewardModel", "RewardGtFeatures", "load_reward_model"]


@dataclass(eq=False)
class RewardGtFeatures:
    """The reward package's ground-truth structured BEV (17 channels) as a ``BevFeatureSource``."""

    world: World
    """The world."""
    agents: AgentObstacles | None = None
    """Moving agents (the dynamic channel), or ``None``."""

    def __call__(self, frame: SimFrame, grid: BevGrid) -> np.ndarray:
        """(17, H, W) float32 features at ``frame`` on ``grid``."""
        from creste_lab.reward.bev_inputs import world_bev_features

        dyn = None if self.agents is None else self.agents.lethal(frame, grid).astype(np.float32)
        pose = np.array([frame.x_m, frame.y_m, frame.yaw_rad])
        return world_bev_features(self.world, pose, grid, dynamic=dyn).numpy()


class CheckpointRewardModel(TorchRewardModel):
    """A trained MS-FCN behind the :class:`~creste_lab.planning.navigator.RewardModel` interface (channels-last)."""

    def __init__(self, module: Any, input_grid: BevGrid, reward_grid: BevGrid, valid_mask: np.ndarray | None = None,
                 path: Path | None = None) -> None:  # fmt: skip
        """Wrap ``module`` (eval mode, channels-last); ``path`` is where it was loaded from."""
        super().__init__(module, input_grid, reward_grid, valid_mask=valid_mask, channels_last=True)
        self.path = path

    def make_features(self, world: World, agents: AgentObstacles | None) -> RewardGtFeatures:
        """The feature source this model reads in the embedded world."""
        return RewardGtFeatures(world, agents)


def load_reward_model(path: str | Path, preset: str | PresetConfig = "lab") -> CheckpointRewardModel:
    """Load a ``creste-lab reward train`` checkpoint folder as a navigator reward model.

    Args:
        path: the folder holding ``reward.safetensors`` and ``reward.json``.
        preset: the pipeline preset whose reward grid the model was trained on (a name or a
            :class:`~creste_lab.presets.PresetConfig`).

    Returns:
        The :class:`CheckpointRewardModel`.

    Raises:
        FileNotFoundError / ValueError: from :func:`creste_lab.reward.train.load_checkpoint`.
    """
    from creste_lab.presets import preset_config
    from creste_lab.reward.config import reward_grid
    from creste_lab.reward.train import load_checkpoint

    spec = reward_grid(preset_config(preset).pipeline.bev)
    module = load_checkpoint(Path(path))
    return CheckpointRewardModel(module, spec.grid, spec.grid, spec.fov_mask(), Path(path))
