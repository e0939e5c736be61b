"""One configuration tree per preset: the sensors and grid, the labels, the encoder and the reward, in one object.

A preset is a :class:`PresetConfig`: the pipeline's :class:`~creste_lab.config.PipelineConfig` (camera, LiDAR, rig,
BEV grid, simulator) with the settings of every learned stage beside it. This module is the only place where a
preset's values are written down; :func:`creste_lab.config.get_preset`,
:func:`creste_lab.labels.pipeline.label_config`, :func:`creste_lab.encoder.config.encoder_config` and
:func:`creste_lab.reward.config.get_reward_preset` each return their branch of the same tree.

Quantities that two stages must agree on are written once and derived for the other:

- the encoder's feature stride (``encoder.rgbd.feature_downsample``) is the label targets' stride
  (``labels.feature_downsample``), so the teacher targets land on the encoder's feature grid;
- the encoder's teacher channels (``encoder.rgbd.teacher_channels``) are the labels' PCA components;
- the reward grid, its FOV and the robot footprint come from ``pipeline`` (``reward_grid(pipeline.bev)``; the arc
  planner's footprint radius is ``pipeline.rig.footprint_radius_m``,
  :func:`~creste_lab.planning.navigator.navigator_for_rig`).

:class:`PresetConfig` checks these when it is built, so a hand-made tree that breaks one fails at once, naming the
fields, instead of when a checkpoint meets data it does not fit.

Functions that take a ``preset`` accept its name or the tree itself and resolve it once with :func:`preset_config`,
so a hand-made tree is used as given; what they write records ``tree.name``.

Example:
    >>> tree = preset_config("lab")
    >>> tree.name, tree.pipeline.bev.rows, tree.encoder.rgbd.teacher_channels, tree.labels.pca_components
    ('lab', 128, 64, 64)
    >>> sorted(PRESET_NAMES)
    ['lab', 'paper']
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

from creste_lab.config import BevConfig, CameraConfig, LidarConfig, PipelineConfig, SimConfig
from creste_lab.encoder.config import BevBackboneConfig, EncoderConfig, RgbdConfig, SplatConfig, TrainConfig
from creste_lab.labels.depth import DepthConfig
from creste_lab.labels.pipeline import LabelConfig
from creste_lab.reward.config import (
    ActiveConfig,
    AnnotatorConfig,
    CounterfactualConfig,
    DemoConfig,
    IrlConfig,
    MsfcnConfig,
    RewardConfig,
)

__all__ = ["PresetConfig", "preset_config", "PRESET_NAMES"]


@dataclass(frozen=True)
class PresetConfig:
    """Every setting of one preset, nested by stage (module docstring)."""

    pipeline: PipelineConfig
    """Sensors, rig, BEV grid and FOV, simulator."""
    labels: LabelConfig
    """Label generation (depth completion, teacher PCA, instances, elevation)."""
    encoder: EncoderConfig
    """The perceptual encoder (its ``variant`` is the preset's default, ``rgbd``)."""
    reward: RewardConfig
    """Reward learning (network, IRL, demonstrations, counterfactuals, annotator, active learning)."""

    def __post_init__(self) -> None:
        names = {"pipeline.name": self.pipeline.name, "encoder.preset": self.encoder.preset, "reward.preset": self.reward.preset}
        if len(set(names.values())) != 1:
            raise ValueError(f"PresetConfig: the branches name different presets: {names}")
        agree = {
            "encoder.rgbd.feature_downsample = labels.feature_downsample":
                (self.encoder.rgbd.feature_downsample, self.labels.feature_downsample),
            "encoder.rgbd.teacher_channels = labels.pca_components":
                (self.encoder.rgbd.teacher_channels, self.labels.pca_components),
        }  # fmt: skip
        wrong = {k: v for k, v in agree.items() if v[0] != v[1]}
        if wrong:
            raise ValueError(f"PresetConfig {self.name!r}: derived fields disagree: "
                             + "; ".join(f"{k} (got {a} and {b})" for k, (a, b) in wrong.items()))  # fmt: skip

    @property
    def name(self) -> str:
        """The preset's name (recorded in manifests, exports and checkpoints)."""
        return self.pipeline.name

    def to_dict(self) -> dict:
        """A JSON-serialisable dict of the whole tree (what exports and checkpoints record)."""
        return {"pipeline": self.pipeline.to_dict(), "labels": dataclasses.asdict(self.labels),
                "encoder": self.encoder.to_dict(), "reward": self.reward.to_dict()}  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> PresetConfig:
        """The pipeline, encoder and reward branches of :meth:`to_dict` output; the labels branch is rebuilt from the
        named preset (label settings hold objects, such as the instance segmenter, that are not read back).

        Raises:
            ValueError: an unknown preset name or a branch with unknown fields.
        """
        pipeline = PipelineConfig.from_dict(d["pipeline"])
        return cls(pipeline, preset_config(pipeline.name).labels, EncoderConfig.from_dict(d["encoder"]),
                   RewardConfig.from_dict(d["reward"]))  # fmt: skip

    def replace(self, **branches) -> PresetConfig:
        """A copy with whole branches replaced (checked again)."""
        return dataclasses.replace(self, **branches)


def _encoder_for(labels: LabelConfig, **rgbd) -> RgbdConfig:
    """The RGB-D encoder's settings with the fields the labels fix taken from the labels."""
    return RgbdConfig(feature_downsample=labels.feature_downsample, teacher_channels=labels.pca_components, **rgbd)


def _paper() -> PresetConfig:
    """The paper's architecture table (512×612 RGB-D, 128 depth bins, 256×256 BEV at 0.1 m, the reference's labels)."""
    labels = LabelConfig(depth=DepthConfig(accumulate_scans=50), pca_components=128, static_horizon=40, elevation_horizon=10)
    return PresetConfig(
        pipeline=PipelineConfig(name="paper"),
        labels=labels,
        encoder=EncoderConfig(preset="paper", rgbd=_encoder_for(labels)),
        reward=RewardConfig(preset="paper"),
    )


def _lab() -> PresetConfig:
    """The same stages scaled down so that the train → plan loop runs on a 2-core CPU in minutes.

    The reward branch: narrower networks, 25 expert routes per
    training area (about 5,000 windows over the four training areas) for 4 epochs per phase, with wider
    counterfactuals (control points pushed by N(±2 m, 1 m), so they cross the curb into the road; the paper's
    N(±1 m, 0.5 m) mostly stays on the sidewalk and its grass verge), costly detours weighted 0.25 against road and
    lethal mistakes, and the 400 windows whose plan strays farthest annotated per round (not only those straying
    more than 1 m, which were 38–54 of ~820 and too few for Phase III to see the road in every run). Phase III
    learns from the labels through the per-trajectory ranking term (the expert above each rejected candidate, and
    a grass cut above a road crossing; ``cf_rank_weight = cf_rank_between_weight = 1``, τ = 0.3) instead of the
    paper's α·ρ_S (α = 0): on 3 seeds, held-out within-frame ranking 0.931 against 0.843 with α = 0.5. The simulated
    operator also applies the closed-loop operator's grass rule (``offpath_run_m = 5``: a candidate that stays more than
    5 m on grass or dirt beside paving is rejected as ``"offpath"``, as severe as a road crossing), without which Phase
    III was only level with Phase I in closed loop (59 against 57 held-out interventions over 3 seeds). Among the
    rejections, a lethal contact ranks one level above a road crossing or a long grass run (``reason_levels``: costly
    1, offpath and road 2, lethal 3): on 3 seeds that orders held-out candidates 11.9 points better than Phase I
    (``cf_between`` 0.869 against 0.750; 9.5 points with lethal at 2) and needs as many held-out interventions as
    lethal at 2 (43 and 43 against Phase I's 39, intervals including 1) and fewer in distribution (17 against Phase
    I's 25); over five seeds +11.7 points, 144 held-out interventions against Phase I's 149 over two agent seeds and
    33 against 50 in distribution (``docs/reward.md`` §3.1 and §5). Phase III weighs the gradient penalty 0.01 (the
    reference code's value; Phase I keeps the paper's 1): at 1 it holds every cell's sensitivity to its inputs at 1
    and caps the contrast across curbs' soft bands and between the classes the expert avoids, which the labels would
    otherwise order. With the same Phase I and labels, held-out within-frame ranking 0.920 against 0.891 over five
    seeds, and in closed loop 117 held-out interventions against Phase I's 149 (0.80×) and 30 against 50 in
    distribution (0.60×) (``docs/reward.md`` §3.2); measured on ground-truth class inputs only, so a reward on the
    encoder's features keeps Phase I's weight, and ranks by mean reward per cell (§3.3;
    ``RewardConfig.for_encoder_inputs``). The ``paper`` preset keeps α = 0.5, no ranking term, the paper's penalty
    weight in both phases and the cost-only operator.
    """
    labels = LabelConfig(depth=DepthConfig(accumulate_scans=10), pca_components=64, static_horizon=8, elevation_horizon=4)
    rgbd = _encoder_for(labels, feature_channels=64, decoder_channels=96, depth_hidden=64, semantic_hidden=64)
    return PresetConfig(
        pipeline=PipelineConfig(
            name="lab",
            camera=CameraConfig(height_px=256, width_px=306),
            lidar=LidarConfig(beams=32, columns=512),
            bev=BevConfig(rows=128, cols=128, resolution_m=0.2),
            sim=SimConfig(world_resolution_m=0.1),
        ),
        labels=labels,
        encoder=EncoderConfig(
            preset="lab",
            rgbd=rgbd,
            splat=SplatConfig(channels=32, height_embedding=16),
            bev=BevBackboneConfig(widths=(32, 64, 128), decoder_channels=64, static_dim=32),
            train=TrainConfig(batch_size=4, stage1_epochs=6, stage2_epochs=6, freeze_epochs=2, supcon_max_per_instance=200),
        ),
        reward=RewardConfig(
            preset="lab",
            msfcn=MsfcnConfig(prepool=(32, 16), skip=(16, 8), trunk=(16, 16)),
            irl=IrlConfig(epochs=4, lr=2e-3, cf_rank_weight=1.0, cf_rank_between_weight=1.0, cf_rank_temperature=0.3),
            demos=DemoConfig(routes_per_area=25),
            counterfactuals=CounterfactualConfig(offset_mean_m=2.0, offset_std_m=1.0),
            annotator=AnnotatorConfig(offpath_run_m=5.0),
            active=ActiveConfig(phase1_epochs=4, phase3_epochs=4, select_hausdorff_m=0.0, max_selected=400,
                                reason_weights=(("costly", 0.25),), phase3_alpha=0.0, phase3_grad_penalty_weight=0.01,
                                reason_levels=(("costly", 1), ("offpath", 2), ("road", 2), ("lethal", 3))),  # fmt: skip
        ),
    )


_BUILDERS: dict[str, Callable[[], PresetConfig]] = {"paper": _paper, "lab": _lab}
PRESET_NAMES: tuple[str, ...] = tuple(_BUILDERS)
"""The presets: ``paper`` (the paper's sizes) and ``lab`` (a 2-core CPU scale; notebooks and CI)."""
_TREES: dict[str, PresetConfig] = {}


def preset_config(preset: str | PresetConfig) -> PresetConfig:
    """The configuration tree of a preset (a :class:`PresetConfig` is returned as it is).

    Raises:
        ValueError: an unknown name; the message lists the valid ones.
    """
    if isinstance(preset, PresetConfig):
        return preset
    if preset not in _BUILDERS:
        raise ValueError(f"unknown preset {preset!r}; valid presets: {sorted(_BUILDERS)}")
    if preset not in _TREES:
        _TREES[preset] = _BUILDERS[preset]()
    return _TREES[preset]
