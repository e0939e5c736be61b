"""Encoder configuration: one frozen dataclass per part, nested in :class:`EncoderConfig`, with presets.

Sizes that already live in :class:`~creste_lab.config.PipelineConfig` (image size, BEV grid, FOV
trapezoid) are *not* repeated here: the encoder receives the pipeline config beside this one.

Example:
    >>> cfg = encoder_config("lab")
    >>> cfg.rgbd.feature_channels, cfg.splat.channels, cfg.bev.static_dim
    (64, 32, 32)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from creste_lab.encoder.splat import DepthBins

if TYPE_CHECKING:
    from creste_lab.presets import PresetConfig

__all__ = ["RgbdConfig", "SplatConfig", "BevBackboneConfig", "LossWeights", "TrainConfig", "EncoderConfig", "encoder_config", "VARIANTS", "DYNAMIC_WEIGHTINGS"]

VARIANTS = ("rgbd", "rgb", "frozen_teacher")
"""Table II variants: RGB-D (ours), RGB-only, frozen teacher (the teacher's features fed directly)."""


@dataclass(frozen=True)
class RgbdConfig:
    """The RGB-D image encoder ``f_rgbd``."""

    trunk: str = "lite0"
    """``"lite0"`` (ImageNet weights offline) or ``"b0"`` (user weights)."""
    pretrained: bool = True
    """Load the offline Lite0 ImageNet weights into the trunk."""
    trunk_weights: str | None = None
    """Path to other trunk weights (``efficientnet_pytorch`` names), e.g. for B0."""
    feature_downsample: int = 4
    """Stride of the decoder output (the reference's 4): features are (H // 4, W // 4)."""
    feature_channels: int = 256
    """Channels of ``z_rgbd`` (the reference's 256)."""
    decoder_channels: int | None = None
    """Width of the decoder's up-blocks; ``None`` = the concatenation width (the reference's 432/472/496)."""
    depth_hidden: int = 128
    """Hidden channels of the depth head."""
    semantic_hidden: int = 128
    """Hidden channels of the semantic (distillation) head."""
    teacher_channels: int = 128
    """PCA components of the teacher target (the reference's 128; the ``lab`` labels use 64)."""
    depth_bins: DepthBins = field(default_factory=DepthBins)
    """Depth discretisation (128 uniform bins, 0.3–25.6 m)."""
    depth_input_scale_m: float = 10.0
    """The sparse depth channel enters the stem as metres / this (the reference feeds raw mm)."""


LIFT_DEPTHS = ("predicted", "lidar")
"""Valid :attr:`SplatConfig.lift_depth` values."""

SEMANTIC_LIFTS = ("splat", "ground")
"""Valid :attr:`EncoderConfig.semantic_lift` values."""


@dataclass(frozen=True)
class SplatConfig:
    """Lift-splat ``f_splat``."""

    mode: str = "soft"
    """``"soft"`` (the reference's expected-depth bilinear splat) or ``"distribution"`` (the paper's LSS lift)."""
    channels: int = 96
    """BEV feature channels after the fusion 1×1 conv (the reference's 96)."""
    height_embedding: int = 32
    """Channels of the height (z) embedding MLP."""
    z_min_m: float = -2.0
    """Lowest kept ego z, metres."""
    z_max_m: float = 1.0
    """Kept ego z are below this, metres."""
    lift_depth: str = "predicted"
    """Depth the lift places features at: ``"predicted"`` (the depth head's, the paper and the reference) or
    ``"lidar"`` (the LiDAR input where a feature pixel's 4×4 block has a return — its nearest return —
    the predicted depth elsewhere; :func:`~creste_lab.encoder.splat.anchor_lift_depth`). Departure when
    ``"lidar"``; needs a variant with the depth input."""

    def __post_init__(self) -> None:
        if self.mode not in ("soft", "distribution"):
            raise ValueError(f"SplatConfig.mode must be 'soft' or 'distribution', got {self.mode!r}")
        if self.lift_depth not in LIFT_DEPTHS:
            raise ValueError(f"SplatConfig.lift_depth must be one of {LIFT_DEPTHS}, got {self.lift_depth!r}")
        if not self.z_min_m < self.z_max_m:
            raise ValueError("SplatConfig: need z_min_m < z_max_m")


@dataclass(frozen=True)
class BevBackboneConfig:
    """BEV inpainting backbone ``f_bev`` (ResNet18-style U-Net, three decoders)."""

    widths: tuple[int, int, int] = (64, 128, 256)
    """Channels of layer1, layer2, layer3 (the reference's ResNet-18 widths)."""
    decoder_channels: int = 256
    """Channels of the first decoder stage (the reference's 256; features are half of it)."""
    static_dim: int = 32
    """Static panoptic embedding channels."""
    dynamic_classes: int = 2
    """Dynamic classes for cross-entropy (background + dynamic in the embedded world; 6 in the reference)."""
    dynamic_dim: int = 32
    """Dynamic embedding channels when the dynamic head uses SupCon."""
    dynamic_loss: str = "ce"
    """``"ce"`` (the reference and the paper's appendix) or ``"supcon"`` (the paper's table)."""

    def __post_init__(self) -> None:
        if self.dynamic_loss not in ("ce", "supcon"):
            raise ValueError(f"BevBackboneConfig.dynamic_loss must be 'ce' or 'supcon', got {self.dynamic_loss!r}")

    @property
    def dynamic_channels(self) -> int:
        """Channels of the dynamic head's output."""
        return self.dynamic_classes if self.dynamic_loss == "ce" else self.dynamic_dim


@dataclass(frozen=True)
class LossWeights:
    """Loss weights (reference §3.6: stage 2 values; stage 1 uses ``distill_stage1``)."""

    depth_ce: float = 0.5
    """Cross-entropy over depth bins."""
    depth_l1: float = 0.1
    """Smooth-L1 (β 0.5) on *metric* depth (the reference's stage 1 fed integer bins: no gradient)."""
    distill_stage1: float = 1.0
    """Teacher-feature MSE in stage 1."""
    distill: float = 2.0
    """Teacher-feature MSE in stage 2."""
    static: float = 1.0
    """Static supervised contrastive loss."""
    dynamic: float = 2.0
    """Dynamic CE (or SupCon)."""
    elevation: float = 3.0
    """Elevation smooth-L1 (β 0.2)."""
    mover_depth: float = 1.0
    """Factor on the depth CE and smooth-L1 of feature pixels on a mover (the label set's dynamic image
    mask). 1 = the paper (every pixel alike); movers are a few % of the pixels, and a distilled student
    trained with 1 placed them far behind where they are (``docs/encoder.md``). Departure when ≠ 1."""

    def __post_init__(self) -> None:
        if not self.mover_depth >= 0:
            raise ValueError(f"LossWeights.mover_depth must be >= 0, got {self.mover_depth}")


DYNAMIC_WEIGHTINGS = ("frequency", "sqrt_frequency", "none")
"""Valid :attr:`TrainConfig.dynamic_weighting` values."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser and schedule."""

    lr: float = 5e-4
    """AdamW learning rate (the paper says 5e-3 for the RGB-D encoder, the code 5e-4)."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    lr_gamma: float = 0.98
    """Exponential LR decay per epoch (stepped at every epoch end)."""
    batch_size: int = 4
    """Samples per optimiser step (per process)."""
    stage1_epochs: int = 50
    """Distillation + depth epochs."""
    stage2_epochs: int = 50
    """BEV epochs."""
    freeze_epochs: int = 5
    """Stage-2 epochs with the RGB-D backbone frozen (eval mode, no gradients)."""
    supcon_temperature: float = 0.1
    """SupCon temperature."""
    supcon_max_per_instance: int = 1000
    """At most min(median count, this) pixels per instance enter the contrastive loss."""
    seed: int = 0
    """Seed of initialisation and sampling (passed as generators)."""
    dynamic_weighting: str = "frequency"
    """Class weights of the dynamic CE: ``"frequency"`` = ``1 / ln(1.02 + f_k)`` from the training labels'
    class frequencies inside the FOV (the reference reads ``1 / ln(count)`` from a class-weight file),
    ``"sqrt_frequency"`` = the square root of those weights (milder: the frequency weights made the
    lab-scale head mark ~300× too many cells dynamic), ``"none"`` = unweighted. Ignored when
    ``dynamic_class_weights`` is given."""
    dynamic_class_weights: tuple[float, ...] | None = None
    """Explicit dynamic CE class weights (one per dynamic class), e.g. from another run."""

    def __post_init__(self) -> None:
        if self.dynamic_weighting not in DYNAMIC_WEIGHTINGS:
            raise ValueError(f"TrainConfig.dynamic_weighting must be one of {DYNAMIC_WEIGHTINGS}, got {self.dynamic_weighting!r}")
        if self.dynamic_class_weights is not None:
            object.__setattr__(self, "dynamic_class_weights", tuple(float(x) for x in self.dynamic_class_weights))


@dataclass(frozen=True)
class EncoderConfig:
    """The whole perceptual encoder Θ."""

    preset: str = "paper"
    """Pipeline preset this belongs to (image size and grid come from it)."""
    variant: str = "rgbd"
    """One of :data:`VARIANTS`."""
    rgbd: RgbdConfig = field(default_factory=RgbdConfig)
    splat: SplatConfig = field(default_factory=SplatConfig)
    bev: BevBackboneConfig = field(default_factory=BevBackboneConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    train: TrainConfig = field(default_factory=TrainConfig)
    semantic_in_y_bev: bool = False
    """Append the semantic head's teacher-PCA predictions, brought to the grid as :attr:`semantic_lift` says (no fusion
    layer, no ``f_bev``), to ``y_bev`` as ``teacher_channels`` more channels (a departure: the reference's ``y_bev`` holds only
    the static, dynamic and elevation heads). Off by default."""
    semantic_lift: str = "ground"
    """How the appended semantic channels reach the grid: ``"ground"`` (every cell reads the semantic map where its
    ground point is seen, with a visibility test against the lift's depth;
    :func:`~creste_lab.encoder.splat.ground_sample`) or ``"splat"`` (lifted at the lift's depth and splatted, as
    ``z_rgbd`` is; what configs written before this field hold). Used only with :attr:`semantic_in_y_bev`; it has no
    weights, so an export can be written either way (``creste-lab export-encoder``)."""

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"EncoderConfig.variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.variant == "rgb" and self.splat.lift_depth == "lidar":
            raise ValueError("SplatConfig.lift_depth='lidar' needs the depth input, which the 'rgb' variant does not take")
        if self.semantic_lift not in SEMANTIC_LIFTS:
            raise ValueError(f"EncoderConfig.semantic_lift must be one of {SEMANTIC_LIFTS}, got {self.semantic_lift!r}")
        if self.semantic_in_y_bev and self.variant == "frozen_teacher":
            raise ValueError("EncoderConfig.semantic_in_y_bev needs the semantic head, which the frozen_teacher "
                             "variant has not")  # fmt: skip

    def to_dict(self) -> dict:
        """JSON-serialisable dict."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> EncoderConfig:
        """Inverse of :meth:`to_dict`."""
        r = dict(d["rgbd"])
        r["depth_bins"] = DepthBins(**r["depth_bins"])
        b = dict(d["bev"])
        b["widths"] = tuple(b["widths"])
        return cls(d["preset"], d["variant"], RgbdConfig(**r), SplatConfig(**d["splat"]), BevBackboneConfig(**b),
                   LossWeights(**d["loss"]), TrainConfig(**d["train"]),
                   semantic_in_y_bev=bool(d.get("semantic_in_y_bev", False)),
                   semantic_lift=str(d.get("semantic_lift", "splat")))  # fmt: skip

    def replace(self, **changes) -> EncoderConfig:
        """A copy with top-level fields replaced."""
        return dataclasses.replace(self, **changes)


def encoder_config(preset: str | PresetConfig, variant: str = "rgbd") -> EncoderConfig:
    """The encoder settings of a preset (its name or a :class:`~creste_lab.presets.PresetConfig`): the ``encoder``
    branch of :func:`creste_lab.presets.preset_config` (``paper`` = the reference's sizes, ``lab`` = a 2-core CPU
    scale), with ``variant``.

    Raises:
        ValueError: an unknown preset or variant.
    """
    from creste_lab.presets import preset_config

    cfg = preset_config(preset).encoder
    return cfg if variant == cfg.variant else cfg.replace(variant=variant)
