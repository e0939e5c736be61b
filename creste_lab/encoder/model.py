"""The perceptual encoder Θ = f_bev ∘ f_splat ∘ f_rgbd, and the per-calibration geometry it needs.

``CresteEncoder.forward(rgb, depth_m, p2p)`` runs the named steps: ``f_rgbd`` (features, depth),
lift (points at the expected depth — or, with ``SplatConfig.lift_depth="lidar"``, at the LiDAR return where
a feature pixel has one — height embedding, fusion 1×1 conv to the BEV channels), splat
(expected-depth bilinear soft splat, or the depth-distribution lift), ``f_bev`` (three decoders).
Variants (Table II): ``rgbd``; ``rgb`` (no depth channel); ``frozen_teacher`` (the teacher's PCA features,
given as ``teacher``, replace ``z_rgbd`` in the lift; depth still comes from the trained depth head).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from creste_lab.config import PipelineConfig
from creste_lab.encoder.bev import BevBackbone, BevOutput
from creste_lab.encoder.config import EncoderConfig
from creste_lab.encoder.rgbd import InputError, RgbdEncoder, RgbdOutput
from creste_lab.encoder.splat import (
    DepthLiftPlan,
    anchor_lift_depth,
    block_nearest_depth,
    build_depth_lift_plan,
    depth_lift_splat,
    expected_points,
    ground_sample,
    soft_splat,
)
from creste_lab.geometry import BevGrid, pixel_to_lidar_matrix
from creste_lab.types import Calibration

__all__ = ["EncoderOutput", "CresteEncoder", "feature_p2p"]


def feature_p2p(calib: Calibration, downsample: int = 4) -> np.ndarray:
    """The reference's ``p2p`` for the feature grid: ``[u·d, v·d, d, 1]`` at 1/``downsample`` → LiDAR xyz."""
    return pixel_to_lidar_matrix(calib.K, calib.T_rect_lidar, float(downsample))


@dataclass(frozen=True)
class EncoderOutput:
    """Everything Θ predicts for a batch."""

    rgbd: RgbdOutput
    """Image-space predictions (features, depth, teacher features)."""
    bev_features: Tensor
    """(B, splat channels, rows, cols) splatted features."""
    bev_density: Tensor | None
    """(B, 1, rows, cols) splat weight per cell (soft splat only)."""
    bev: BevOutput
    """The three decoders."""
    semantic_bev: Tensor | None = None
    """(B, K, rows, cols) the semantic head lifted into the grid (``EncoderConfig.semantic_in_y_bev``), else None."""

    @property
    def y_bev(self) -> Tensor:
        """(B, C, rows, cols) structured map ``[static | dynamic | elevation]`` (``| semantic`` when configured)."""
        if self.semantic_bev is None:
            return self.bev.y_bev
        return torch.cat([self.bev.y_bev, self.semantic_bev.to(self.bev.y_bev.dtype)], 1)


class CresteEncoder(nn.Module):
    """The full encoder at one preset.

    Args:
        cfg: encoder settings.
        pipeline: the pipeline preset (camera size, BEV grid).
    """

    def __init__(self, cfg: EncoderConfig, pipeline: PipelineConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.grid: BevGrid = pipeline.bev.grid
        self.rgbd = RgbdEncoder(cfg, pipeline.camera.height_px, pipeline.camera.width_px)
        r, s = cfg.rgbd, cfg.splat
        c_img = r.teacher_channels if cfg.variant == "frozen_teacher" else r.feature_channels
        self.height_mlp = nn.Sequential(nn.Linear(1, 64), nn.ReLU(inplace=True), nn.Linear(64, s.height_embedding), nn.ReLU(inplace=True))
        self.fuse = nn.Sequential(nn.Conv1d(c_img + s.height_embedding, s.channels, 1, bias=False), nn.BatchNorm1d(s.channels), nn.ReLU(inplace=True))
        self.bev_net = BevBackbone(s.channels, cfg.bev)
        self.ground_z_m = -float(pipeline.rig.lidar_height_m)
        """The rig's flat ground in the LiDAR frame (``semantic_lift = "ground"``)."""
        self._plans: dict[bytes, DepthLiftPlan] = {}

    def lift(self, img_feats: Tensor, depth_m: Tensor, p2p: Tensor) -> tuple[Tensor, Tensor]:
        """Points at the expected depth and their fused features.

        Returns:
            points (B, N, 3) ego metres and features (B, splat channels, N).
        """
        B, C, h, w = img_feats.shape
        pts = expected_points(depth_m, p2p)
        emb = self.height_mlp(pts[..., 2:3]).transpose(1, 2)  # (B, E, N)
        return pts, self.fuse(torch.cat([img_feats.reshape(B, C, h * w), emb], 1))

    def _plan(self, p2p: Tensor, h: int, w: int) -> DepthLiftPlan:
        key = p2p.detach().cpu().to(torch.float64).numpy().tobytes() + bytes([h % 256, w % 256])
        if key not in self._plans:
            if len(self._plans) > 8:
                self._plans.clear()
            s = self.cfg.splat
            self._plans[key] = build_depth_lift_plan(p2p, h, w, self.cfg.rgbd.depth_bins, self.grid, (s.z_min_m, s.z_max_m))
        return self._plans[key]

    def lift_depth(self, rgbd: RgbdOutput, depth_m: Tensor | None) -> tuple[Tensor, Tensor]:
        """(depth (B, h, w), bin probabilities (B, D, h, w)) the lift uses: the prediction, or with
        ``SplatConfig.lift_depth == "lidar"`` the LiDAR input where a feature pixel has a return."""
        if self.cfg.splat.lift_depth == "predicted":
            return rgbd.depth_m, rgbd.depth_probs
        if depth_m is None:
            raise InputError("SplatConfig.lift_depth='lidar' needs the sparse depth input depth_m, got None")
        _, h, w = rgbd.depth_m.shape
        near = block_nearest_depth(depth_m.to(rgbd.depth_m.dtype), self.cfg.rgbd.feature_downsample, h, w)
        return anchor_lift_depth(rgbd.depth_m, rgbd.depth_probs, near, self.cfg.rgbd.depth_bins)

    def _pool(self, values: Tensor, pts: Tensor, probs: Tensor, p2p: Tensor, h: int,
              w: int) -> tuple[Tensor, Tensor | None]:  # fmt: skip
        """Pool (B, C, h·w) per-pixel values into the grid in the configured splat mode: (features, density | None)."""
        s = self.cfg.splat
        if s.mode == "soft":
            res = soft_splat(pts, values, self.grid, (s.z_min_m, s.z_max_m))
            return res.features, res.density
        bev = depth_lift_splat(probs, values.reshape(values.shape[0], -1, h, w), self._plan(p2p, h, w))
        return bev.contiguous(), None

    def splat_raw(self, rgbd: RgbdOutput, img_feats: Tensor, p2p: Tensor, depth_m: Tensor | None = None) -> Tensor:
        """Lift and pool per-pixel values into the grid as :meth:`splat` does, but without the height embedding and
        the fusion layer: (B, C, rows, cols), a cell's weighted mean of what lands in it (0 where nothing does)."""
        depth, probs = self.lift_depth(rgbd, depth_m)
        B, C, h, w = img_feats.shape
        return self._pool(img_feats.reshape(B, C, h * w), expected_points(depth, p2p), probs, p2p, h, w)[0]

    def splat(self, rgbd: RgbdOutput, img_feats: Tensor, p2p: Tensor, depth_m: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """Lift and pool into the grid (the configured splat mode); ``depth_m`` is the (B, 1, H, W) LiDAR
        input, used when ``SplatConfig.lift_depth == "lidar"``."""
        depth, probs = self.lift_depth(rgbd, depth_m)
        pts, fused = self.lift(img_feats, depth, p2p)
        return self._pool(fused, pts, probs, p2p, *img_feats.shape[-2:])

    def forward(self, rgb: Tensor, depth_m: Tensor | None, p2p: Tensor, teacher: Tensor | None = None) -> EncoderOutput:
        """Run Θ.

        Args:
            rgb: (B, 3, H, W) RGB in [0, 1].
            depth_m: (B, 1, H, W) sparse depth in metres (0 = none); ignored by the ``rgb`` variant.
            p2p: (B, 4, 4) feature-grid pixel → ego matrices (:func:`feature_p2p`).
            teacher: (B, K, h, w) teacher PCA features, required by the ``frozen_teacher`` variant.

        Raises:
            InputError: wrong sizes, NaN depth, a missing teacher input.
        """
        if p2p.ndim != 3 or p2p.shape[1:] != (4, 4) or p2p.shape[0] != rgb.shape[0]:
            raise InputError(f"p2p must be (B, 4, 4) with B = {rgb.shape[0]}, got {tuple(p2p.shape)}")
        out = self.rgbd(rgb, depth_m)
        feats = out.features
        if self.cfg.variant == "frozen_teacher":
            if teacher is None or teacher.shape != (rgb.shape[0], self.cfg.rgbd.teacher_channels) + tuple(feats.shape[-2:]):
                raise InputError(f"the frozen_teacher variant needs teacher features (B, {self.cfg.rgbd.teacher_channels}, h, w), got {None if teacher is None else tuple(teacher.shape)}")
            feats = teacher
        p2p = p2p.to(feats.dtype)
        # as self.splat, keeping the lift's depth and points for the semantic channels (one lift for both)
        depth, probs = self.lift_depth(out, depth_m)
        pts, fused = self.lift(feats, depth, p2p)
        h, w = feats.shape[-2:]
        bev_feats, dens = self._pool(fused, pts, probs, p2p, h, w)
        sem = None
        if self.cfg.semantic_in_y_bev and self.cfg.semantic_lift == "ground":
            sem = ground_sample(out.semantic, p2p, self.grid, self.ground_z_m, depth)
        elif self.cfg.semantic_in_y_bev:
            sem = self._pool(out.semantic.reshape(*out.semantic.shape[:2], h * w), pts, probs, p2p, h, w)[0]
        return EncoderOutput(out, bev_feats, dens, self.bev_net(bev_feats), sem)
