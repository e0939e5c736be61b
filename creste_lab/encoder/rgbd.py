"""RGB-D image encoder ``f_rgbd``: EfficientNet trunk with a 4-channel stem, a decoder to stride 4, two heads.

Input contract (recorded in exported artefacts, see :mod:`creste_lab.encoder.export`):

- ``rgb``: (B, 3, H, W) float32, RGB order, values in [0, 1] (rectified image);
- ``depth_m``: (B, 1, H, W) float32 sparse LiDAR depth in **metres**, 0 = no return (the reference feeds
  raw millimetres; here it enters the stem as metres / ``depth_input_scale_m``);
- H × W = the preset's camera size; features come out at (H // 4, W // 4) (odd sizes are cropped, so
  feature pixel ``j`` always covers image pixels ``[4j, 4j + 4)`` and ``p2p`` at downsample 4 applies).

The stem keeps the ImageNet RGB filters and adds a depth filter initialised to zero, so at
initialisation — and for any depth filter whenever depth is 0 — the RGB-D trunk computes exactly what
the RGB trunk does (tested). Departures from the reference (§3.1–3.3): the RGB stem weights are kept
(the reference re-initialises the stem); the depth head ends in a plain 1×1 conv (no ReLU on the logits)
and has two layers as the paper says; the semantic head has no output activation (its targets are
signed PCA coordinates); the decoder upsamples to each skip's exact size (any input size works).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from creste_lab.encoder.config import EncoderConfig
from creste_lab.encoder.efficientnet import EfficientNet, lite0_weights_path, load_trunk_weights, preprocess_rgb

__all__ = ["RgbdOutput", "RgbdEncoder", "InputError", "check_rgbd_inputs"]

log = logging.getLogger(__name__)


class InputError(ValueError):
    """An encoder input has the wrong size, dtype or values; the message names it and what was expected."""


@dataclass(frozen=True)
class RgbdOutput:
    """What ``f_rgbd`` predicts for a batch (h, w = H // 4, W // 4)."""

    features: Tensor
    """(B, C, h, w) ``z_rgbd`` features."""
    depth_logits: Tensor
    """(B, D, h, w) depth-bin logits."""
    depth_probs: Tensor
    """(B, D, h, w) softmax over the bins."""
    depth_m: Tensor
    """(B, h, w) metric depth: probability-weighted bin centres, metres."""
    semantic: Tensor | None
    """(B, K, h, w) predicted teacher PCA features (``None`` for the frozen-teacher variant)."""


def check_rgbd_inputs(rgb: Tensor, depth_m: Tensor | None, height_px: int, width_px: int) -> None:
    """Validate the input contract; raise :class:`InputError` naming the problem."""
    if rgb.ndim != 4 or rgb.shape[1] != 3:
        raise InputError(f"rgb must be (B, 3, H, W), got {tuple(rgb.shape)}")
    if tuple(rgb.shape[-2:]) != (height_px, width_px):
        raise InputError(f"rgb is {rgb.shape[-2]}x{rgb.shape[-1]} but the preset expects {height_px}x{width_px} (H x W)")
    if not rgb.is_floating_point():
        raise InputError(f"rgb must be float in [0, 1], got dtype {rgb.dtype}")
    if depth_m is not None:
        if depth_m.shape != (rgb.shape[0], 1, height_px, width_px):
            raise InputError(f"depth_m must be (B, 1, H, W) = {(rgb.shape[0], 1, height_px, width_px)}, got {tuple(depth_m.shape)}")
        if not torch.isfinite(depth_m).all():
            raise InputError("depth_m contains NaN or inf; use 0 for pixels without a LiDAR return")
        if (depth_m < 0).any():
            raise InputError("depth_m must be >= 0 metres (0 = no return)")


def _conv_bn_relu(c_in: int, c_out: int, k: int) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, k, padding=k // 2, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)]


class UpBlock(nn.Module):
    """Upsample the deeper map to the skip's size (bilinear), concatenate ``[skip, up]``, two 3×3 conv-BN-ReLU."""

    def __init__(self, c_skip: int, c_deep: int, c_out: int | None) -> None:
        super().__init__()
        c_cat = c_skip + c_deep
        c_out = c_cat if c_out is None else c_out
        self.out_channels = c_out
        self.conv = nn.Sequential(*_conv_bn_relu(c_cat, c_out, 3), *_conv_bn_relu(c_out, c_out, 3))

    def forward(self, skip: Tensor, deep: Tensor) -> Tensor:  # noqa: D102
        up = F.interpolate(deep, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([skip, up], 1))


class RgbdEncoder(nn.Module):
    """``f_rgbd``: trunk → decoder (stride 4) → ``z_rgbd``, depth head, semantic head.

    Args:
        cfg: encoder config (``cfg.variant`` ``"rgb"`` drops the depth channel; ``"frozen_teacher"``
            drops the semantic head — its features come from the teacher, see :class:`CresteEncoder`).
        height_px: image rows the model accepts.
        width_px: image columns.
    """

    def __init__(self, cfg: EncoderConfig, height_px: int, width_px: int) -> None:
        super().__init__()
        self.cfg = cfg
        r = cfg.rgbd
        self.height_px, self.width_px = height_px, width_px
        self.use_depth = cfg.variant != "rgb"
        self.trunk = EfficientNet(r.trunk, in_channels=4 if self.use_depth else 3)
        if r.trunk_weights is not None or (r.pretrained and r.trunk == "lite0"):
            load_trunk_weights(self.trunk, r.trunk_weights)
        if self.use_depth:
            with torch.no_grad():
                self.trunk._conv_stem.weight[:, 3:] = 0.0  # depth filter starts at zero: RGB behaviour kept
        ch = [c for _, c in self.trunk.endpoint_channels()]  # r1..r5
        self.up1 = UpBlock(ch[3], ch[4], r.decoder_channels)
        self.up2 = UpBlock(ch[2], self.up1.out_channels, r.decoder_channels)
        self.up3 = UpBlock(ch[1], self.up2.out_channels, r.decoder_channels)
        self.out = nn.Conv2d(self.up3.out_channels, r.feature_channels, 1)
        D = r.depth_bins.num
        self.depth_head = nn.Sequential(*_conv_bn_relu(r.feature_channels, r.depth_hidden, 3), nn.Conv2d(r.depth_hidden, D, 1))
        self.semantic_head = None
        if cfg.variant != "frozen_teacher":
            h = r.semantic_hidden
            self.semantic_head = nn.Sequential(*_conv_bn_relu(r.feature_channels, h, 1), *_conv_bn_relu(h, h, 1), nn.Conv2d(h, r.teacher_channels, 1))

    @property
    def feature_hw(self) -> tuple[int, int]:
        """(h, w) of the feature grid."""
        ds = self.cfg.rgbd.feature_downsample
        return (self.height_px // ds, self.width_px // ds)

    def stem_input(self, rgb: Tensor, depth_m: Tensor | None) -> Tensor:
        """Normalised trunk input: ``(x_uint8 − 127)/128`` RGB (+ depth / scale)."""
        x = preprocess_rgb(rgb)
        if self.use_depth:
            d = depth_m if depth_m is not None else torch.zeros_like(rgb[:, :1])
            x = torch.cat([x, d / self.cfg.rgbd.depth_input_scale_m], 1)
        return x

    def forward(self, rgb: Tensor, depth_m: Tensor | None = None) -> RgbdOutput:
        """Encode a batch.

        Args:
            rgb: (B, 3, H, W) RGB in [0, 1].
            depth_m: (B, 1, H, W) sparse depth, metres, 0 = none (ignored by the RGB-only variant).

        Returns:
            :class:`RgbdOutput` at (H // 4, W // 4).

        Raises:
            InputError: on a wrong size or NaN depth.
        """
        check_rgbd_inputs(rgb, depth_m if self.use_depth else None, self.height_px, self.width_px)
        r1, r2, r3, r4, r5 = self.trunk.endpoints(self.stem_input(rgb, depth_m))
        x = self.up3(r2, self.up2(r3, self.up1(r4, r5)))
        h, w = self.feature_hw
        feats = self.out(x)[..., :h, :w]
        logits = self.depth_head(feats)
        probs = torch.softmax(logits, 1)
        depth = self.cfg.rgbd.depth_bins.expected_depth(probs)
        sem = self.semantic_head(feats) if self.semantic_head is not None else None
        return RgbdOutput(feats, logits, probs, depth, sem)


def lite0_available() -> bool:
    """Whether the offline Lite0 weights are installed."""
    try:
        lite0_weights_path()
        return True
    except FileNotFoundError:
        return False
