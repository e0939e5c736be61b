"""Per-keyframe label products: pure functions from sensor frames (+ the teacher) to label arrays.

Two levels, so that multi-frame BEV labels reuse per-image work:

- :func:`image_labels` → :class:`ImageLabels` for one keyframe: sparse and dense depth, raw teacher
  patch features, static image instances, dynamic instances (points and image mask).
- :func:`bev_labels` → :class:`BevLabels` for a reference keyframe from the :class:`ImageLabels` of its
  window: the static instance map (future window, as the reference), the dynamic map (current scan) and
  the elevation (static points of the window around it).

:class:`LabelConfig` holds every constant; :func:`label_config` gives the preset's values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from creste_lab.config import PipelineConfig
from creste_lab.geometry import BevGrid, se3_inverse, transform_points
from creste_lab.labels.bev import ElevationMaps, dynamic_bev_map, elevation_map, static_bev_map
from creste_lab.labels.depth import DepthConfig, accumulate_points, complete_depth, sparse_depth
from creste_lab.labels.instances import DynamicConfig, FeatureGeometrySegmenter, InstanceSource, dynamic_instances
from creste_lab.labels.teacher import DinoTeacher, PcaBasis
from creste_lab.types import SensorFrame

if TYPE_CHECKING:
    from creste_lab.presets import PresetConfig

__all__ = [
    "BevLabels",
    "ImageLabels",
    "LabelConfig",
    "LabelError",
    "bev_labels",
    "frame_rng",
    "image_labels",
    "label_config",
]


class LabelError(ValueError):
    """A frame cannot be labelled; the message names the sequence and frame."""


@dataclass(frozen=True)
class LabelConfig:
    """Every constant of label generation (one preset's values; see :func:`label_config`)."""

    keyframe_stride: int = 5
    """Every ``keyframe_stride``-th frame is a keyframe (the reference's 5, ≈2 Hz)."""
    depth: DepthConfig = field(default_factory=DepthConfig)
    """Depth completion."""
    dynamic: DynamicConfig = field(default_factory=DynamicConfig)
    """Dynamic instances."""
    segmenter: FeatureGeometrySegmenter = field(default_factory=FeatureGeometrySegmenter)
    """Default static instance source."""
    teacher_stride: int = 14
    """Patch stride of the teacher (14, or the reference's overlapping 7)."""
    teacher_facet: str = "token"
    """``"token"`` or the reference's ``"key"``."""
    teacher_scale: float = 1.0
    """The image is scaled by this before the ViT (then rounded to the patch lattice)."""
    pca_components: int = 64
    """PCA target channels (the reference: 128)."""
    pca_fit_frames: int = 500
    """At most this many keyframes (and at most 10 %, at least 1) fit the PCA, as the reference."""
    feature_downsample: int = 4
    """PCA targets are resized to (H // this, W // this), the encoder's feature grid."""
    static_horizon: int = 40
    """Keyframes k … k + horizon − 1 are merged into the static BEV map (the reference's 40)."""
    elevation_horizon: int = 10
    """Keyframes within ± this many of k contribute static points to the elevation."""
    elevation_n_lowest: int = 3
    """Mean of this many lowest points per cell."""
    elevation_min_points: int = 3
    """Cells with fewer points are invalid."""
    static_max_depth_m: float = 12.8
    """Depth cut of the static back-projection."""
    static_pixel_stride: int = 2
    """Back-projection lattice stride."""
    static_merge_overlap_only: bool = True
    """Merge IoU on the cells labelled in both maps (``False``: the paper's plain IoU)."""
    seed: int = 0
    """Master seed (RANSAC, PCA token sampling)."""

    def __post_init__(self) -> None:
        if self.keyframe_stride < 1 or self.static_horizon < 1 or self.elevation_horizon < 0:
            raise ValueError("LabelConfig: keyframe_stride >= 1, static_horizon >= 1, elevation_horizon >= 0")
        if self.teacher_facet not in ("token", "key"):
            raise ValueError(f"LabelConfig.teacher_facet must be 'token' or 'key', got {self.teacher_facet!r}")
        if not self.teacher_scale > 0:
            raise ValueError(f"LabelConfig.teacher_scale must be > 0, got {self.teacher_scale}")

    def to_dict(self) -> dict:
        """JSON-serialisable dict."""
        return dataclasses.asdict(self)


def label_config(preset: str | PipelineConfig | PresetConfig) -> LabelConfig:
    """The label settings of a preset (its name, its :class:`~creste_lab.config.PipelineConfig` or its
    :class:`~creste_lab.presets.PresetConfig`): the ``labels`` branch of :func:`creste_lab.presets.preset_config`
    (``paper`` uses the reference's sizes, ``lab`` scaled-down windows).

    Raises:
        ValueError: an unknown preset (a new preset needs its own tree; it does not inherit another's).
    """
    from creste_lab.presets import preset_config

    return preset_config(preset.name if isinstance(preset, PipelineConfig) else preset).labels


def frame_rng(seed: int, sequence: str, frame: int) -> np.random.Generator:
    """The random stream of one frame: independent of which other frames are processed."""
    return np.random.default_rng([seed, int.from_bytes(sequence.encode()[:8].ljust(8, b"\0"), "little"), frame])


@dataclass(frozen=True)
class ImageLabels:
    """Per-image label products of one keyframe (camera resolution H×W)."""

    sparse_depth_m: np.ndarray
    """(H, W) float32 single-scan LiDAR depth, 0 = none."""
    dense_depth_m: np.ndarray
    """(H, W) float32 completed depth, 0 = no label."""
    teacher_features: np.ndarray
    """(h, w, C) float16 raw teacher patch features."""
    static_ids: np.ndarray
    """(H, W) int32 static image instances (≥ 1)."""
    dynamic_ids: np.ndarray
    """(H, W) int32 dynamic image mask ids (0 = none)."""
    point_instance: np.ndarray
    """(N,) int32 dynamic instance per LiDAR point of the frame (0 = static)."""
    point_class: np.ndarray
    """(N,) uint8 dynamic class per point."""
    nonground: np.ndarray
    """(N,) bool non-ground points."""

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Field name → array (for storage)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> ImageLabels:
        """Inverse of :meth:`to_arrays`."""
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls)})


@dataclass(frozen=True)
class BevLabels:
    """BEV label maps of one reference keyframe."""

    static: np.ndarray
    """(rows, cols) uint16 static instance ids (0 = empty)."""
    dynamic: np.ndarray
    """(3, rows, cols) uint16 (instance, class, occupancy)."""
    elevation: ElevationMaps
    """Min/max elevation and point counts."""


def _check_frame(frame: SensorFrame) -> None:
    H, W = frame.calib.height_px, frame.calib.width_px
    if frame.image_rgb.shape[:2] != (H, W):
        raise LabelError(
            f"{frame.sequence}/{frame.frame}: image is {frame.image_rgb.shape[1]}x{frame.image_rgb.shape[0]} px but the calibration says {W}x{H}"
        )
    if len(frame.points_lidar) == 0:
        raise LabelError(
            f"{frame.sequence}/{frame.frame}: the LiDAR sweep has no points; cannot make depth or instance labels"
        )


def image_labels(
    frame: SensorFrame,
    teacher: DinoTeacher,
    cfg: LabelConfig,
    *,
    previous: Sequence[SensorFrame] = (),
    motion: Sequence[SensorFrame] = (),
    grid: BevGrid | None = None,
    source: InstanceSource | None = None,
) -> ImageLabels:
    """All per-image labels of one keyframe.

    Args:
        frame: the keyframe.
        teacher: the DINOv2 teacher.
        cfg: label settings.
        previous: earlier frames whose scans fill the bottom third of the depth (multi-scan).
        motion: frames ``motion_offset`` before/after, for the motion prompts.
        grid: BEV grid (dynamic instances outside it are ignored).
        source: static/box instance source (default ``cfg.segmenter``).

    Raises:
        LabelError: an image whose size differs from the calibration, or a sweep without points.
    """
    _check_frame(frame)
    calib = frame.calib
    try:
        sparse = sparse_depth(
            frame.points_lidar,
            calib,
            max_depth_m=cfg.depth.max_depth_m,
            occlusion_window_px=cfg.depth.occlusion_window_px,
        )
        acc = None
        if previous:
            pts = accumulate_points(
                [f.points_lidar for f in previous], [f.T_world_lidar for f in previous], frame.T_world_lidar
            )
            if len(pts):
                acc = sparse_depth(
                    pts, calib, max_depth_m=cfg.depth.max_depth_m, occlusion_window_px=cfg.depth.occlusion_window_px
                )
        dense = complete_depth(sparse, frame.image_rgb, acc, cfg.depth)
    except ValueError as e:
        raise LabelError(f"{frame.sequence}/{frame.frame}: {e}") from e
    hw = teacher.input_size(calib.height_px, calib.width_px, scale=cfg.teacher_scale, stride=cfg.teacher_stride)
    feats = teacher.features(frame.image_rgb, input_hw=hw, stride=cfg.teacher_stride, facet=cfg.teacher_facet).features
    src = source if source is not None else cfg.segmenter
    static = src.static_masks(frame.image_rgb, features=feats, depth_m=dense, calib=calib)
    T_lw = se3_inverse(frame.T_world_lidar)
    rel = [T_lw @ f.T_world_lidar for f in motion]
    others = [transform_points(T, f.points_lidar[:, :3].astype(np.float64)) for T, f in zip(rel, motion)]
    dyn = dynamic_instances(frame.points_lidar, calib, frame.image_rgb, frame_rng(cfg.seed, frame.sequence, frame.frame), others_ref=others,
                            others_origin_ref=[T[:3, 3] for T in rel], grid=grid, source=None if src is cfg.segmenter else src, cfg=cfg.dynamic)  # fmt: skip
    return ImageLabels(sparse.astype(np.float32), dense.astype(np.float32), feats.astype(np.float16), static.astype(np.int32), dyn.image_ids.astype(np.int32),
                       dyn.point_instance, dyn.point_class, dyn.nonground)  # fmt: skip


def bev_labels(
    ref: SensorFrame,
    grid: BevGrid,
    cfg: LabelConfig,
    get: Callable[[int], tuple[SensorFrame, ImageLabels]],
    static_window: Sequence[int],
    elevation_window: Sequence[int],
) -> BevLabels:
    """BEV labels of the reference keyframe ``ref`` from its windows' image labels.

    Args:
        ref: the reference keyframe.
        grid: the BEV grid.
        cfg: label settings.
        get: frame index → (its sensor frame, its image labels).
        static_window: keyframes merged into the static map, anchor (``ref.frame``) first.
        elevation_window: keyframes whose static points build the elevation.
    """
    fr0, il0 = get(ref.frame)
    items = []
    for k in static_window:
        f, il = get(k)
        items.append((il.static_ids, il.dense_depth_m, il.dynamic_ids > 0, f.T_world_lidar))
    static = static_bev_map(grid, items, ref.calib, ref.T_world_lidar, max_depth_m=cfg.static_max_depth_m, pixel_stride=cfg.static_pixel_stride,
                            iou_threshold=cfg.dynamic.iou_threshold, overlap_only=cfg.static_merge_overlap_only)  # fmt: skip
    dynamic = dynamic_bev_map(grid, fr0.points_lidar, il0.point_instance, il0.point_class, il0.nonground)
    T_rw = se3_inverse(ref.T_world_lidar)
    pts = []
    for k in elevation_window:
        f, il = get(k)
        keep = il.point_instance == 0
        pts.append(transform_points(T_rw @ f.T_world_lidar, f.points_lidar[keep, :3].astype(np.float64)))
    elev = elevation_map(
        grid,
        np.concatenate(pts) if pts else np.zeros((0, 3)),
        n_lowest=cfg.elevation_n_lowest,
        min_points=cfg.elevation_min_points,
    )
    return BevLabels(static.astype(np.uint16), dynamic, elev)


def pca_target(il: ImageLabels, basis: PcaBasis, height_px: int, width_px: int, downsample: int) -> np.ndarray:
    """(K, H // ds, W // ds) float32 PCA teacher target of an image."""
    return basis.target(il.teacher_features.astype(np.float32), (height_px // downsample, width_px // downsample))
