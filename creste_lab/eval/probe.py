"""Linear probes: does a BEV feature map tell terrain classes apart on areas its encoder never saw?

The probe protocol (``docs/encoder.md``):

1. Cells: every FOV cell of the reward grid (the forward 12.8 m, :meth:`RewardGridSpec.fov_mask`) of windows
   of generated sequences; its label is the class group of the world's terrain at the cell centre
   (:data:`~creste_lab.reward.evaluate.CLASS_GROUPS`), its features the C channels of the map there.
2. A task is a binary split of groups (:data:`PROBE_TASKS`, e.g. paved against road). The probe is an
   L2-regularised logistic regression on standardised features, balanced by class, fitted on cells of the
   **training areas only**.
3. The score is the probe's ROC AUC on the held-out areas' cells (the Mann–Whitney statistic,
   :func:`~creste_lab.reward.evaluate.pairwise_auc`).

:func:`range_features` gives a baseline that sees only where a cell is (forward and lateral distance): if it
scores well, the classes are told apart by layout, not by what the encoder perceives.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from creste_lab.reward.evaluate import CLASS_GROUPS, class_group_index, pairwise_auc

__all__ = ["PROBE_TASKS", "ProbeCells", "LinearProbe", "fit_linear_probe", "probe_cells", "range_features",
           "probe_report", "pooled", "subset", "teacher_bev",
           "sequence_probe_cells", "sequence_teacher_cells", "sequence_return_cells", "student_semantic_bev",
           "lidar_lift", "ground_lift"]  # fmt: skip

log = logging.getLogger(__name__)

PROBE_TASKS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "paved vs road": (("paved",), ("road",)),
    "paved vs grass/dirt": (("paved",), ("grass", "dirt")),
    "grass vs dirt": (("grass",), ("dirt",)),
}
"""Task name → (negative groups, positive groups) of :data:`CLASS_GROUPS`."""


@dataclass(frozen=True)
class ProbeCells:
    """FOV cells of many windows: features, class group, where the cell is."""

    features: np.ndarray
    """(N, C) float32 feature vector per cell."""
    group: np.ndarray
    """(N,) int64 index into ``list(CLASS_GROUPS)`` (-1: a class of no group)."""
    xy_m: np.ndarray
    """(N, 2) float32 cell centre in the robot's frame (x forward, y left), metres."""

    def __post_init__(self) -> None:
        n = len(self.group)
        if self.features.ndim != 2 or len(self.features) != n or self.xy_m.shape != (n, 2):
            raise ValueError(f"ProbeCells: features {self.features.shape}, group {self.group.shape} and xy_m "
                             f"{self.xy_m.shape} must describe the same N cells")  # fmt: skip


def probe_cells(features: Tensor | np.ndarray, terrain: np.ndarray, fov: np.ndarray,
                cell_xy_m: np.ndarray) -> ProbeCells:  # fmt: skip
    """Collect the FOV cells of a stack of maps.

    Args:
        features: (N, C, H, W) maps on the reward grid.
        terrain: (N, H, W) terrain class (:class:`~creste_lab.sim.scene.Terrain` values) per cell.
        fov: (H, W) bool cells to keep.
        cell_xy_m: (H, W, 2) cell centres in the robot's frame.

    Returns:
        The :class:`ProbeCells`.

    Raises:
        ValueError: on mismatched shapes.
    """
    f = features.detach().cpu().numpy() if isinstance(features, Tensor) else np.asarray(features)
    t = np.asarray(terrain)
    fits = t.shape == (f.shape[0], *f.shape[2:]) and fov.shape == f.shape[2:] and cell_xy_m.shape == (*fov.shape, 2)
    if f.ndim != 4 or not fits:
        raise ValueError(f"probe_cells: features (N, C, H, W) {f.shape}, terrain (N, H, W) {t.shape}, fov (H, W) "
                         f"{fov.shape} and cell_xy_m (H, W, 2) {cell_xy_m.shape} do not fit together")  # fmt: skip
    group_of = class_group_index()
    feats = np.moveaxis(f, 1, -1)[:, fov].reshape(-1, f.shape[1]).astype(np.float32)
    groups = group_of[t[:, fov].reshape(-1).astype(np.int64)]
    xy = np.broadcast_to(cell_xy_m[fov], (f.shape[0], int(fov.sum()), 2)).reshape(-1, 2).astype(np.float32)
    return ProbeCells(feats, groups, xy)


def subset(cells: ProbeCells, mask: np.ndarray) -> ProbeCells:
    """The cells where ``mask`` (N,) is true."""
    return ProbeCells(cells.features[mask], cells.group[mask], cells.xy_m[mask])


def range_features(cells: ProbeCells) -> ProbeCells:
    """The same cells with only their position as features: forward, |lateral|, range (metres)."""
    x, y = cells.xy_m[:, 0], cells.xy_m[:, 1]
    pos = np.stack([x, np.abs(y), np.hypot(x, y)], 1).astype(np.float32)
    return ProbeCells(pos, cells.group, cells.xy_m)


@dataclass(frozen=True)
class LinearProbe:
    """``p(positive | x) = σ(w · (x − mean) / std + b)``."""

    mean: np.ndarray
    std: np.ndarray
    weight: np.ndarray
    bias: float

    def score(self, x: np.ndarray) -> np.ndarray:
        """(N,) logit of the positive class."""
        return ((np.asarray(x, np.float64) - self.mean) / self.std) @ self.weight + self.bias


def fit_linear_probe(x: np.ndarray, y: np.ndarray, *, l2: float = 1e-3, max_iter: int = 200) -> LinearProbe:
    """Balanced, L2-regularised logistic regression (full-batch L-BFGS, float64).

    Args:
        x: (N, C) features.
        y: (N,) bool / {0, 1} labels; both classes must occur.
        l2: weight of ``½‖w‖²`` (on standardised features; the bias is not penalised).
        max_iter: L-BFGS iterations.

    Returns:
        The fitted :class:`LinearProbe`.

    Raises:
        ValueError: on mismatched shapes or a missing class.

    Example:
        >>> rng = np.random.default_rng(0)
        >>> y = rng.random(400) < 0.3
        >>> x = np.c_[y + 0.3 * rng.standard_normal(400), rng.standard_normal(400)]
        >>> p = fit_linear_probe(x, y)
        >>> bool(p.weight[0] > 5 * abs(p.weight[1]))
        True
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y).astype(bool)
    if x.ndim != 2 or y.shape != (len(x),):
        raise ValueError(f"fit_linear_probe: x must be (N, C) and y (N,), got {x.shape} and {y.shape}")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"fit_linear_probe: both classes must occur (positives {n_pos}, negatives {n_neg})")
    mean = x.mean(0)
    std = x.std(0)
    std = np.where(std > 1e-8, std, 1.0)
    xs = torch.from_numpy((x - mean) / std)
    yt = torch.from_numpy(y.astype(np.float64))
    sw = torch.from_numpy(np.where(y, 0.5 / n_pos, 0.5 / n_neg))  # each class weighs one half
    w = torch.zeros(x.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=max_iter, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        logit = xs @ w + b
        loss = (sw * torch.nn.functional.binary_cross_entropy_with_logits(logit, yt, reduction="none")).sum()
        loss = loss + 0.5 * l2 * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return LinearProbe(mean, std, w.detach().numpy().copy(), float(b.detach()))


def _split(cells: ProbeCells, neg: Sequence[str], pos: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    names = list(CLASS_GROUPS)
    is_neg = np.isin(cells.group, [names.index(g) for g in neg])
    is_pos = np.isin(cells.group, [names.index(g) for g in pos])
    keep = is_neg | is_pos
    return keep, is_pos[keep]


def probe_report(train: ProbeCells, test: Mapping[str, ProbeCells], *,
                 tasks: Mapping[str, tuple[Sequence[str], Sequence[str]]] = PROBE_TASKS, max_train_cells: int = 200_000,
                 seed: int = 0, near_far_m: float | None = 6.0) -> dict[str, dict[str, float]]:  # fmt: skip
    """Fit one probe per task on ``train`` and score it on the training cells and on every test set.

    Args:
        train: cells of the training areas.
        test: name → cells of a held-out set.
        tasks: task name → (negative groups, positive groups).
        max_train_cells: subsample the training cells of a task to at most this many (seeded).
        seed: subsample seed.
        near_far_m: also score the test cells nearer and farther than this range (``"<name> near"`` /
            ``"<name> far"``); None skips it.

    Returns:
        ``{task: {"train": auc, name: auc, ..., "cells <name>": positives/negatives counts}}``; NaN where a test
        set lacks one of the task's classes.
    """
    rng = np.random.default_rng(seed)
    out: dict[str, dict[str, float]] = {}
    for task, (neg, pos) in tasks.items():
        keep, y = _split(train, neg, pos)
        x = train.features[keep]
        if len(x) > max_train_cells:
            sub = rng.choice(len(x), size=max_train_cells, replace=False)
            x, y = x[sub], y[sub]
        if y.all() or not y.any():
            log.warning("probe_report: the training cells lack a class of task %r; skipped", task)
            continue
        probe = fit_linear_probe(x, y)
        s = probe.score(x)
        row = {"train": pairwise_auc(s[~y], s[y])}
        for name, cells in test.items():
            k, yt = _split(cells, neg, pos)
            st = probe.score(cells.features[k])
            row[name] = pairwise_auc(st[~yt], st[yt])
            row[f"cells {name}"] = float(len(yt))
            if near_far_m is not None:
                near = np.hypot(*cells.xy_m[k].T) < near_far_m
                for part, m in (("near", near), ("far", ~near)):
                    row[f"{name} {part}"] = pairwise_auc(st[m & ~yt], st[m & yt])
        out[task] = row
    return out


def pooled(cells: Sequence[ProbeCells]) -> ProbeCells:
    """Concatenate cell sets."""
    return ProbeCells(np.concatenate([c.features for c in cells]), np.concatenate([c.group for c in cells]),
                      np.concatenate([c.xy_m for c in cells]))  # fmt: skip


def _sequence_cells(root, sequence: str, spec, maps, *, every: int, desc: str, progress: bool) -> ProbeCells:
    """Cells of every ``every``-th frame of a generated sequence: ``maps(frame)`` → (C, H, W) on the reward grid
    ``spec``, labelled by the sequence world's terrain."""
    from tqdm.auto import tqdm

    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.groundtruth import load_ground_truth
    from creste_lab.reward.bev_inputs import world_bev_terrain

    ds = CodaDataset(root)
    world = load_ground_truth(root, sequence).world
    traj = ds.poses(sequence)
    poses = np.c_[traj.xyz_m[:, :2], traj.yaw_rad]
    feats, terr = [], []
    for k in tqdm(range(0, len(poses), every), desc=f"{desc} {sequence}", disable=not progress):
        feats.append(maps(ds.frame(sequence, k)))
        terr.append(world_bev_terrain(world, poses[k], spec.grid))
    return probe_cells(np.stack(feats), np.stack(terr), spec.fov_mask(), spec.grid.cell_centres())


def sequence_probe_cells(pipeline, root, sequence: str, *, every: int = 2, progress: bool = False,
                         semantic_model=None, semantic_lift: str = "depth") -> ProbeCells:  # fmt: skip
    """The FOV cells of a generated sequence's frames as the runtime's encoder maps them.

    Args:
        pipeline: a :class:`~creste_lab.runtime.pipeline.CrestePipeline` (its encoder and reward grid are used).
        root: a generated dataset (with ``sim_gt``).
        sequence: sequence name.
        every: use every ``every``-th frame.
        progress: a tqdm bar.
        semantic_model: probe :func:`student_semantic_bev` of this model (on the pipeline's inputs) instead of
            the pipeline's ``y_bev``.
        semantic_lift: ``"depth"`` (the model's own lift) or ``"lidar"`` (:func:`lidar_lift` of the head's output:
            the head without the depth's errors).

    Returns:
        The cells, labelled by the sequence world's terrain.
    """
    from creste_lab.reward.bev_inputs import reward_input_from_bev

    def maps(frame) -> np.ndarray:
        inputs = pipeline.preprocess(frame)
        if semantic_model is None:
            y = pipeline.perceive(*inputs)
        elif semantic_lift == "depth":
            y = student_semantic_bev(semantic_model, *inputs)
        else:
            with torch.inference_mode():
                sem = semantic_model.rgbd(inputs[0], inputs[1]).semantic[0].permute(1, 2, 0).float().numpy()
            y = torch.from_numpy(lidar_lift(frame, sem, pipeline.pipeline.bev.grid))[None]
        return reward_input_from_bev(y, pipeline.spec)[0].float().cpu().numpy()

    return _sequence_cells(root, sequence, pipeline.spec, maps, every=every, desc="probe cells", progress=progress)


def teacher_bev(frame, teacher, grid, basis: np.ndarray | None = None, *, stride: int = 14,
                scale: float = 1.0, ground_z_m: float | None = None) -> np.ndarray:  # fmt: skip
    """The foundation model's view in BEV: each LiDAR return carries the ViT patch feature of its pixel.

    The upper reference of the probe benchmark: what a linear probe reads from the teacher's features placed
    on the grid by the LiDAR (no learned depth, no student). Every cell holds the mean feature of the returns
    that land in it (0 where none). With ``ground_z_m`` every cell instead reads the patch where its ground point
    is seen (:func:`ground_lift`): what a student that samples its semantic map at the ground
    (``EncoderConfig.semantic_lift = "ground"``) could read at best from this teacher.

    Args:
        frame: a :class:`~creste_lab.types.SensorFrame`.
        teacher: a :class:`~creste_lab.labels.teacher.DinoTeacher`.
        grid: the BEV grid (LiDAR frame, x forward).
        basis: optional (D, K) projection of the ViT's D-dimensional tokens (e.g. a PCA basis).
        stride: the ViT's patch stride.
        scale: the image is scaled by this before the ViT (:meth:`~creste_lab.labels.teacher.DinoTeacher.input_size`).
        ground_z_m: None: lift by the LiDAR; else the flat ground's z in the LiDAR frame (``-lidar_height_m``).

    Returns:
        (K or D, rows, cols) float32.
    """
    cal = frame.calib
    hw = teacher.input_size(cal.height_px, cal.width_px, scale=scale, stride=stride)
    tf = teacher.features(frame.image_rgb, input_hw=hw, stride=stride)
    feats = tf.features if basis is None else tf.features @ basis
    return lidar_lift(frame, feats, grid) if ground_z_m is None else ground_lift(frame, feats, grid, ground_z_m)


def _feature_cell(uv: np.ndarray, cal, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of the feature-grid cell (an h × w grid over the whole image) holding each pixel (u, v)."""
    row = np.clip((uv[:, 1] / cal.height_px * h).astype(np.int64), 0, h - 1)
    col = np.clip((uv[:, 0] / cal.width_px * w).astype(np.int64), 0, w - 1)
    return row, col


def ground_lift(frame, features: np.ndarray, grid, ground_z_m: float) -> np.ndarray:
    """Place an image-aligned feature grid in BEV by a flat ground: each cell takes the feature where its centre on
    the plane ``z = ground_z_m`` (LiDAR frame) is seen, from the feature cell of that pixel (0 where it is outside
    the image or behind the camera; no visibility test).

    Args:
        frame: a :class:`~creste_lab.types.SensorFrame` (its calibration and image size).
        features: (h, w, C) features on a regular grid over the whole image.
        grid: the BEV grid (LiDAR frame).
        ground_z_m: the ground's z in the LiDAR frame.

    Returns:
        (C, rows, cols) float32.
    """
    from creste_lab.geometry import project_points, transform_points

    cal = frame.calib
    h, w = features.shape[:2]
    xy = grid.cell_centres().reshape(-1, 2)
    pts = np.concatenate([xy, np.full((len(xy), 1), float(ground_z_m))], 1)
    uv, z = project_points(cal.K, transform_points(np.asarray(cal.T_rect_lidar, np.float64), pts))
    with np.errstate(invalid="ignore"):  # every cell: no z-buffer, many far cells share a pixel
        k = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cal.width_px) & (uv[:, 1] >= 0) & (uv[:, 1] < cal.height_px)
    uv = uv[k]
    row, col = _feature_cell(uv, cal, h, w)
    out = np.zeros((grid.rows * grid.cols, features.shape[2]), np.float32)
    out[np.flatnonzero(k)] = features[row, col]
    return out.T.reshape(-1, grid.rows, grid.cols)


def lidar_lift(frame, features: np.ndarray, grid) -> np.ndarray:
    """Place an image-aligned feature grid in BEV by the LiDAR: each return takes the feature of its pixel's cell.

    Args:
        frame: a :class:`~creste_lab.types.SensorFrame` (its points, calibration and image size).
        features: (h, w, C) features on a regular grid over the whole image (ViT patches, a head's output).
        grid: the BEV grid (LiDAR frame).

    Returns:
        (C, rows, cols) float32: the mean feature of the returns in each cell, 0 where none.
    """
    from creste_lab.geometry import project_lidar_to_image

    cal = frame.calib
    h, w = features.shape[:2]
    proj = project_lidar_to_image(frame.points_lidar, cal.K, cal.T_rect_lidar, cal.height_px, cal.width_px)
    k = proj.kept
    uv = proj.uv[k]
    row, col = _feature_cell(uv, cal, h, w)
    f = features[row, col]
    rc, inside = grid.world_to_index(frame.points_lidar[k, :2].astype(np.float64))
    rc, f = rc[inside], f[inside]
    flat = rc[:, 0] * grid.cols + rc[:, 1]
    out = np.zeros((grid.rows * grid.cols, f.shape[1]), np.float64)
    np.add.at(out, flat, f)
    n = np.bincount(flat, minlength=grid.rows * grid.cols)
    out /= np.maximum(n, 1)[:, None]
    return out.T.reshape(-1, grid.rows, grid.cols).astype(np.float32)


def sequence_teacher_cells(teacher, root, sequence: str, spec, basis: np.ndarray | None = None, *, every: int = 2,
                           scale: float = 1.0, ground_z_m: float | None = None,
                           progress: bool = False) -> ProbeCells:  # fmt: skip
    """:func:`sequence_probe_cells` for :func:`teacher_bev` maps on the reward grid ``spec`` (LiDAR-lifted, or read
    at each cell's ground point with ``ground_z_m``)."""
    return _sequence_cells(root, sequence, spec,
                           lambda f: teacher_bev(f, teacher, spec.grid, basis, scale=scale, ground_z_m=ground_z_m),
                           every=every, desc="teacher cells", progress=progress)  # fmt: skip


def sequence_return_cells(root, sequence: str, spec, *, every: int = 2, progress: bool = False) -> ProbeCells:
    """:func:`sequence_probe_cells`'s cells with one feature: 1 where a LiDAR return that the camera sees lands in
    the cell, else 0 (the probe's "cells with a LiDAR return" view, the cells where a LiDAR-lifted map has a value)."""

    def maps(frame) -> np.ndarray:
        return lidar_lift(frame, np.ones((1, 1, 1), np.float32), spec.grid)  # one patch covering the whole image

    return _sequence_cells(root, sequence, spec, maps, every=every, desc="return cells", progress=progress)


def student_semantic_bev(model, rgb: Tensor, depth_m: Tensor, p2p: Tensor) -> Tensor:
    """The student's distilled teacher features in BEV: its semantic head lifted by its own depth.

    The semantic head predicts the teacher's PCA features per feature pixel (the distillation target); here
    they are lifted and splatted as ``z_rgbd`` is, without the fusion layer or ``f_bev``
    (:meth:`~creste_lab.encoder.model.CresteEncoder.splat_raw`, what ``EncoderConfig.semantic_in_y_bev`` appends to
    ``y_bev`` with ``semantic_lift="splat"``), to show what of the foundation prior the student holds before the BEV decoders.

    Args:
        model: a :class:`~creste_lab.encoder.model.CresteEncoder` with its semantic head (a training run, not an
            export, which drops the head).
        rgb: the model's image input (``CrestePipeline.preprocess``).
        depth_m: its sparse depth input.
        p2p: its feature pixel to LiDAR-frame ray table.

    Returns:
        (B, K, rows, cols) mean semantic feature per cell (0 where no point lands).

    Raises:
        ValueError: the model has no semantic head (the frozen-teacher variant).
    """
    with torch.inference_mode():
        out = model.rgbd(rgb, depth_m)
        if out.semantic is None:
            raise ValueError("student_semantic_bev: the model has no semantic head (frozen-teacher variant)")
        return model.splat_raw(out, out.semantic, p2p.to(out.semantic.dtype), depth_m)
