"""Training samples and the one small interface that supplies their labels (:class:`LabelSource`).

Two sources implement it:

- :class:`GroundTruthLabels` builds targets from the embedded world's ground truth (``sim_gt/``):
  dense depth from the true camera depth, BEV static instances / dynamic occupancy / elevation from
  the world crop and the LiDAR's per-point classes (the elevation's top channel capped at
  :data:`ELEVATION_TOP_M` above the LiDAR, where the label set's elevation stops looking: a building's
  roof 19 m up is not what a label or a prediction of the cell's top means), and a **pseudo-teacher**: a fixed random signed
  embedding of the true camera class, averaged over each feature cell. It stands in for the DINOv2
  PCA target where no teacher has run (tests, notebooks) and is documented as such; it is *not* the
  distillation target of the paper.
- :class:`LabelSetLabels` reads the label sets written by :mod:`creste_lab.labels.writer`
  (``{seq}/labels/{frame}.npz``: dense depth, teacher PCA, static/dynamic BEV, elevation).

Both return :class:`EncoderSample`, so the trainer does not know which one it has. Both dilate the
dynamic BEV target the same way (:func:`dilate_dynamic`, the reference's loader-time max-pool, 0.2 m
each way), so training labels and ground truth mean the same thing by "dynamic cell".
:class:`TeacherFrom` combines two sources (ground-truth geometry + the real teacher target of a label
set), to evaluate against ground truth where the generated labels are imperfect.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from creste_lab.config import PipelineConfig
from creste_lab.data.classes import Terrain
from creste_lab.data.coda import CodaDataset
from creste_lab.encoder.config import RgbdConfig
from creste_lab.encoder.model import feature_p2p
from creste_lab.geometry import project_lidar_to_image
from creste_lab.types import SensorFrame

__all__ = [
    "EncoderSample",
    "LabelSource",
    "MissingLabelError",
    "GroundTruthLabels",
    "LabelSetLabels",
    "TeacherFrom",
    "collate",
    "sparse_depth_image",
    "dilate_dynamic",
    "DYNAMIC_DILATION_M",
]

log = logging.getLogger(__name__)

_NUM_TERRAIN = len(Terrain)
"""Classes of the ground truth's terrain rasters (:class:`~creste_lab.data.classes.Terrain`)."""


class MissingLabelError(FileNotFoundError):
    """A label the trainer needs does not exist; the message names the sequence, frame and file."""


@dataclass(frozen=True)
class EncoderSample:
    """One training sample (h, w = feature grid; rows, cols = BEV grid)."""

    sequence: str
    frame: int
    rgb: Tensor
    """(3, H, W) float32 RGB in [0, 1]."""
    depth_m: Tensor
    """(1, H, W) float32 sparse single-scan LiDAR depth, metres, 0 = none."""
    p2p: Tensor
    """(4, 4) float32 feature-grid pixel → ego."""
    depth_label_m: Tensor
    """(h, w) float32 dense depth label, metres, 0 = none."""
    teacher: Tensor
    """(K, h, w) float32 teacher PCA target (or the pseudo-teacher)."""
    static_bev: Tensor
    """(rows, cols) int64 static instance ids, 0 = empty."""
    dynamic_bev: Tensor
    """(rows, cols) int64 dynamic class (0 background, 1 dynamic)."""
    elevation: Tensor
    """(2, rows, cols) float32 (min z, max z) in the ego frame, metres, +inf unknown."""
    fov_mask: Tensor
    """(rows, cols) bool camera FOV trapezoid."""
    dynamic_mask: Tensor | None = None
    """(h, w) bool feature pixels on a mover (the label set's dynamic image mask; the true classes for
    :class:`GroundTruthLabels`); ``None`` where the source has none."""


class LabelSource(Protocol):
    """Where samples and their labels come from."""

    def keys(self) -> list[tuple[str, int]]:
        """(sequence, frame) pairs available."""
        ...

    def load(self, sequence: str, frame: int) -> EncoderSample:
        """One sample; raises :class:`MissingLabelError` when a label is missing."""
        ...


def collate(samples: list[EncoderSample]) -> dict[str, Tensor]:
    """Stack samples into a batch dict of tensors (keys = the tensor fields)."""
    names = ("rgb", "depth_m", "p2p", "depth_label_m", "teacher", "static_bev", "dynamic_bev", "elevation", "fov_mask")
    batch = {n: torch.stack([getattr(s, n) for s in samples]) for n in names}
    masks = [s.dynamic_mask for s in samples if s.dynamic_mask is not None]
    if len(masks) == len(samples):  # only when every sample has one
        batch["dynamic_mask"] = torch.stack(masks)
    return batch


def sparse_depth_image(frame: SensorFrame) -> np.ndarray:
    """(H, W) float32 single-scan LiDAR depth (m): nearest visible return per pixel, 0 elsewhere."""
    c = frame.calib
    return project_lidar_to_image(frame.points_lidar[:, :3], c.K, c.T_rect_lidar, c.height_px, c.width_px, occlusion_window_px=2).depth_m


def _feature_sample(img: np.ndarray, ds: int, h: int, w: int) -> np.ndarray:
    """Nearest sample of an (H, W) image at feature-pixel centres (rows 4i + 2, cols 4j + 2)."""
    r = np.minimum(np.arange(h) * ds + ds // 2, img.shape[0] - 1)
    c = np.minimum(np.arange(w) * ds + ds // 2, img.shape[1] - 1)
    return img[np.ix_(r, c)]


DYNAMIC_DILATION_M = 0.2
"""Half-width of the loader-time max-pool dilation of the dynamic BEV target (reference §2.9: a 5×5
max-pool at 0.1 m cells). In metres, so every preset covers the same ground: 5×5 at ``paper``, 3×3 at
``lab``'s 0.2 m. A LiDAR samples a mover's near surface only (an arc one cell thick); the dilation makes
the target the mover's footprint, which the head can be asked to find."""


def dilate_dynamic(dynamic: Tensor, resolution_m: float, half_width_m: float = DYNAMIC_DILATION_M) -> Tensor:
    """Max-pool dilation of a (rows, cols) dynamic class map by ``round(half_width / resolution)`` cells each way.

    Example:
        >>> d = torch.zeros(4, 4, dtype=torch.long); d[1, 1] = 1
        >>> dilate_dynamic(d, 0.2).tolist()
        [[1, 1, 1, 0], [1, 1, 1, 0], [1, 1, 1, 0], [0, 0, 0, 0]]
    """
    if dynamic.ndim != 2:
        raise ValueError(f"dilate_dynamic: expected a (rows, cols) map, got {tuple(dynamic.shape)}")
    if not half_width_m >= 0 or not resolution_m > 0:
        raise ValueError(f"dilate_dynamic: need half_width_m >= 0 and resolution_m > 0, got {half_width_m}, {resolution_m}")
    r = int(round(half_width_m / resolution_m))
    if r == 0:
        return dynamic
    pooled = torch.nn.functional.max_pool2d(dynamic[None, None].double(), 2 * r + 1, stride=1, padding=r)
    return pooled[0, 0].to(dynamic.dtype)


class _Base:
    def __init__(self, root: str | Path, pipeline: PipelineConfig, *, teacher_channels: int, feature_downsample: int = RgbdConfig.feature_downsample,
                 sequences: list[str] | None = None, frame_stride: int = 1, dynamic_dilation_m: float = DYNAMIC_DILATION_M) -> None:  # fmt: skip
        self.root = Path(root)
        self.dynamic_dilation_m = dynamic_dilation_m
        self.ds = CodaDataset(self.root)
        self.pipeline = pipeline
        self.K = teacher_channels
        self.down = feature_downsample  # the encoder's feature stride (its config's, passed by the encoder commands)
        seqs = sequences if sequences is not None else self.ds.sequences()
        self._keys = [(s, f) for s in seqs for f in self.ds.frames(s)[::frame_stride]]
        cam = pipeline.camera
        self.h, self.w = cam.height_px // self.down, cam.width_px // self.down
        b = pipeline.bev
        self.fov = torch.from_numpy(b.grid.fov_mask(b.fov_deg, b.fov_near_m, b.fov_far_m))

    def keys(self) -> list[tuple[str, int]]:
        return list(self._keys)

    def _sensor(self, frame: SensorFrame) -> tuple[Tensor, Tensor, Tensor]:
        cam = self.pipeline.camera
        if frame.image_rgb.shape[:2] != (cam.height_px, cam.width_px):
            raise ValueError(f"{frame.sequence}/{frame.frame}: image is {frame.image_rgb.shape[:2]}, preset {self.pipeline.name} expects {(cam.height_px, cam.width_px)}")
        rgb = torch.from_numpy(np.ascontiguousarray(frame.image_rgb)).permute(2, 0, 1).float() / 255.0
        depth = torch.from_numpy(sparse_depth_image(frame))[None]
        p2p = torch.from_numpy(feature_p2p(frame.calib, self.down)).float()
        return rgb, depth, p2p

    def _dynamic_target(self, dynamic: np.ndarray) -> Tensor:
        """The (rows, cols) int64 dynamic cells of a source, dilated as every source's are (:func:`dilate_dynamic`)."""
        return dilate_dynamic(torch.from_numpy(dynamic), self.pipeline.bev.grid.resolution_m, self.dynamic_dilation_m)


ELEVATION_TOP_M = 2.0
"""Cap of the true elevation's top channel, metres above the LiDAR (the labels keep points with z < 2 m:
``labels.bev.elevation_map``'s ``z_max_m``)."""


class GroundTruthLabels(_Base):
    """Targets from the embedded world's ground truth (see the module docstring). Samples are cached."""

    def __init__(self, root: str | Path, pipeline: PipelineConfig, *, teacher_channels: int, feature_downsample: int = RgbdConfig.feature_downsample,
                 sequences: list[str] | None = None, frame_stride: int = 1, seed: int = 0, dynamic_dilation_m: float = DYNAMIC_DILATION_M) -> None:  # fmt: skip
        super().__init__(root, pipeline, teacher_channels=teacher_channels, feature_downsample=feature_downsample, sequences=sequences,
                         frame_stride=frame_stride, dynamic_dilation_m=dynamic_dilation_m)  # fmt: skip
        rng = np.random.default_rng(seed)
        self.class_embedding = rng.standard_normal((_NUM_TERRAIN, teacher_channels)).astype(np.float32)
        self._gt: dict[str, object] = {}
        self._cache: dict[tuple[str, int], EncoderSample] = {}

    def _world(self, seq: str):
        from creste_lab.data.groundtruth import load_ground_truth

        if seq not in self._gt:
            try:
                self._gt[seq] = load_ground_truth(self.root, seq)
            except FileNotFoundError as e:
                raise MissingLabelError(f"sequence {seq}: no embedded-world ground truth under {self.root / 'sim_gt' / seq} ({e})") from e
        return self._gt[seq]

    def load(self, sequence: str, frame: int) -> EncoderSample:
        """Build (and cache) one sample."""
        key = (sequence, frame)
        if key in self._cache:
            return self._cache[key]
        from creste_lab.data.classes import DYNAMIC_CLASSES
        from creste_lab.data.groundtruth import bev_layer

        gt = self._world(sequence)
        fr = self.ds.frame(sequence, frame)
        try:
            g = gt.frame(frame)
        except FileNotFoundError as e:
            raise MissingLabelError(f"{sequence}/{frame}: missing ground-truth frame file ({e})") from e
        rgb, depth, p2p = self._sensor(fr)
        dense = _feature_sample(g["camera_depth_mm"].astype(np.float32) / 1000.0, self.down, self.h, self.w)
        terr = g["camera_terrain"].astype(np.int64)
        dyn_ids = [int(c) for c in DYNAMIC_CLASSES]
        hh, ww = self.h * self.down, self.w * self.down
        blocks = terr[:hh, :ww].reshape(self.h, self.down, self.w, self.down).transpose(0, 2, 1, 3).reshape(self.h, self.w, -1)
        onehot = (blocks[..., None] == np.arange(_NUM_TERRAIN)).mean(2).astype(np.float32)
        teacher = torch.from_numpy(onehot @ self.class_embedding).permute(2, 0, 1).contiguous()
        grid = self.pipeline.bev.grid
        T = fr.T_world_lidar
        inst = bev_layer(gt.world, "instance", T, grid, fill=0).astype(np.int64)
        z0 = T[2, 3]
        lo = bev_layer(gt.world, "ground_m", T, grid, fill=np.nan, reduce="min") - z0
        hi = np.minimum(bev_layer(gt.world, "height_m", T, grid, fill=np.nan, reduce="max") - z0, ELEVATION_TOP_M)
        elev = np.stack([lo, np.maximum(hi, lo)]).astype(np.float32)
        elev[~np.isfinite(elev)] = np.inf
        raw = self.ds.scan(sequence, frame, raw=True)
        valid = ~np.all(raw[:, :4] == 0, axis=1)  # the no-return rule of valid_returns, kept as a mask to align labels
        pts = raw[valid, :3]
        cls = g["lidar_terrain"][valid] if len(g["lidar_terrain"]) == len(raw) else g["lidar_terrain"][: len(pts)]
        dyn = np.isin(cls, dyn_ids)
        dyn_map = np.zeros(grid.shape, np.int64)
        rc, inside = grid.world_to_index(pts[dyn, :2])
        dyn_map[rc[inside, 0], rc[inside, 1]] = 1
        dyn_bev = self._dynamic_target(dyn_map)
        movers = _feature_sample(np.isin(terr, dyn_ids), self.down, self.h, self.w)
        s = EncoderSample(sequence, frame, rgb, depth, p2p, torch.from_numpy(dense), teacher, torch.from_numpy(inst),
                          dyn_bev, torch.from_numpy(elev), self.fov, torch.from_numpy(movers))  # fmt: skip
        self._cache[key] = s
        return s


class LabelSetLabels(_Base):
    """Targets from a label set written by :func:`creste_lab.labels.writer.write_labels` (keyframes only)."""

    def __init__(self, root: str | Path, labels_root: str | Path, pipeline: PipelineConfig, *, teacher_channels: int,
                 feature_downsample: int = RgbdConfig.feature_downsample, sequences: list[str] | None = None, cache: bool = True,
                 dynamic_dilation_m: float = DYNAMIC_DILATION_M) -> None:  # fmt: skip
        super().__init__(root, pipeline, teacher_channels=teacher_channels, feature_downsample=feature_downsample, sequences=sequences,
                         dynamic_dilation_m=dynamic_dilation_m)  # fmt: skip
        self.labels_root = Path(labels_root)
        self._keys = [(s, f) for (s, f) in self._keys if (self.labels_root / s / "labels" / f"{f}.npz").is_file()]
        self._cache: dict[tuple[str, int], EncoderSample] | None = {} if cache else None

    def load(self, sequence: str, frame: int) -> EncoderSample:
        """Read one keyframe's label file (cached in memory unless ``cache=False``: epochs re-read nothing)."""
        if self._cache is not None and (sequence, frame) in self._cache:
            return self._cache[(sequence, frame)]
        s = self._read(sequence, frame)
        if self._cache is not None:
            self._cache[(sequence, frame)] = s
        return s

    def _read(self, sequence: str, frame: int) -> EncoderSample:
        path = self.labels_root / sequence / "labels" / f"{frame}.npz"
        if not path.is_file():
            raise MissingLabelError(f"{sequence}/{frame}: no label file {path}")
        with np.load(path) as z:
            lab = {k: z[k] for k in z.files}
        need = ("depth_dense_mm", "teacher_pca", "static_bev", "dynamic_bev", "elevation")
        missing = [k for k in need if k not in lab]
        if missing:
            raise MissingLabelError(f"{sequence}/{frame}: {path} lacks {missing}")
        fr = self.ds.frame(sequence, frame)
        rgb, _, p2p = self._sensor(fr)
        depth = torch.from_numpy(lab["depth_sparse_mm"].astype(np.float32) / 1000.0)[None] if "depth_sparse_mm" in lab else torch.from_numpy(sparse_depth_image(fr))[None]
        dense = _feature_sample(lab["depth_dense_mm"].astype(np.float32) / 1000.0, self.down, self.h, self.w)
        teacher = torch.from_numpy(lab["teacher_pca"].astype(np.float32))
        if teacher.shape != (self.K, self.h, self.w):
            raise ValueError(f"{path}: teacher_pca is {tuple(teacher.shape)}, the encoder expects {(self.K, self.h, self.w)}")
        dyn = self._dynamic_target((lab["dynamic_bev"][1] > 0).astype(np.int64))
        movers = torch.from_numpy(_feature_sample(lab["dynamic_image"] > 0, self.down, self.h, self.w)) if "dynamic_image" in lab else None
        return EncoderSample(sequence, frame, rgb, depth, p2p, torch.from_numpy(dense), teacher, torch.from_numpy(lab["static_bev"].astype(np.int64)),
                             dyn, torch.from_numpy(lab["elevation"].astype(np.float32)), self.fov, movers)  # fmt: skip


class TeacherFrom:
    """A :class:`LabelSource` with ``base``'s samples and ``teacher``'s teacher target (keys = both have them).

    E.g. ``TeacherFrom(GroundTruthLabels(...), LabelSetLabels(...))``: ground-truth depth, instances,
    dynamic cells and elevation, with the real DINOv2 PCA target (which has no ground truth).
    """

    def __init__(self, base: LabelSource, teacher: LabelSource) -> None:
        have = set(teacher.keys())
        self.base, self.teacher = base, teacher
        self._keys = [k for k in base.keys() if k in have]
        self.ds = getattr(base, "ds", None)

    def keys(self) -> list[tuple[str, int]]:
        """The (sequence, frame) samples both sources have."""
        return list(self._keys)

    def load(self, sequence: str, frame: int) -> EncoderSample:
        """``base``'s sample with the teacher target replaced."""
        import dataclasses

        s = self.base.load(sequence, frame)
        t = self.teacher.load(sequence, frame).teacher
        if t.shape[1:] != s.teacher.shape[1:]:
            raise ValueError(f"{sequence}/{frame}: teacher grids differ {tuple(t.shape)} vs {tuple(s.teacher.shape)}")
        return dataclasses.replace(s, teacher=t)
