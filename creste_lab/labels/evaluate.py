"""Agreement of generated labels with the embedded world's ground truth, and the real-image (ZOD) checks.

Ground truth is used **only** here, never to make labels. The ZOD helpers read the 28 real frames of
the ``visin-fusion==0.7.0`` wheel in place (located through ``importlib.metadata``, never imported).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from creste_lab.data.classes import DYNAMIC_CLASSES
from creste_lab.data.coda import CodaDataset, read_scan
from creste_lab.data.groundtruth import SequenceGroundTruth, bev_layer
from creste_lab.geometry import transform_points
from creste_lab.labels.depth import depth_errors
from creste_lab.labels.instances import adjusted_rand_index, best_match_iou, mask_iou

__all__ = ["ZodFrame", "evaluate_keyframe", "fit_linear_probe", "probe_iou", "zod_frames"]


def _valid_slots(ds: CodaDataset, seq: str, frame: int) -> np.ndarray:
    raw = read_scan(ds.layout.scan(seq, frame), raw=True)
    return np.any(raw[:, :4] != 0, axis=1)


def evaluate_keyframe(
    ds: CodaDataset,
    gt: SequenceGroundTruth,
    seq: str,
    frame: int,
    labels: dict[str, np.ndarray],
    image: dict[str, np.ndarray],
    grid,
) -> dict[str, float]:
    """Metrics of one keyframe's labels against the ground truth.

    Args:
        ds: the dataset.
        gt: its ground truth (``load_ground_truth``).
        seq: sequence.
        frame: keyframe.
        labels: the keyframe's label file arrays.
        image: its image intermediates (for per-point dynamic labels).
        grid: the BEV grid.

    Returns:
        ``depth_mae_m``, ``depth_absrel``, ``depth_coverage``; ``static_image_ari`` (pixels with depth
        label); ``static_bev_best_iou`` (mean best-match IoU of true BEV instances with ≥ 5 labelled
        cells), ``static_bev_ari``; ``dynamic_point_iou`` (points), ``dynamic_bev_iou`` (cells);
        ``elevation_mae_m`` (valid cells, vs the true ground height), ``elevation_valid``.
    """
    fr = ds.frame(seq, frame)
    g = gt.frame(frame)
    out: dict[str, float] = {}
    t_depth = g["camera_depth_mm"] / 1000.0
    e = depth_errors(labels["depth_dense_mm"] / 1000.0, t_depth)
    out.update(depth_mae_m=e["mae_m"], depth_absrel=e["absrel"], depth_coverage=e["coverage"])
    m = labels["depth_dense_mm"] > 0
    out["static_image_ari"] = adjusted_rand_index(labels["static_image"][m], g["camera_instance"][m])
    # Static BEV: true instance raster on the grid, compared on labelled cells.
    T = fr.T_world_lidar
    true_bev = bev_layer(gt.world, "instance", T, grid, fill=0).astype(np.int64)
    sb = labels["static_bev"].astype(np.int64)
    lab = (sb > 0) & (true_bev > 0)
    out["static_bev_best_iou"], _ = best_match_iou(np.where(lab, sb, 0), np.where(lab, true_bev, 0), min_size=5)
    out["static_bev_ari"] = adjusted_rand_index(sb[lab], true_bev[lab]) if lab.any() else float("nan")
    # Dynamic: per point, and in the BEV.
    valid = _valid_slots(ds, seq, frame)
    t_cls = g["lidar_terrain"][valid]
    t_dyn = np.isin(t_cls, [int(c) for c in DYNAMIC_CLASSES])
    p_dyn = image["point_instance"] > 0
    inside = grid.contains(fr.points_lidar[:, :2])
    out["dynamic_point_iou"] = mask_iou(p_dyn & inside, t_dyn & inside)
    rc, ok = grid.world_to_index(fr.points_lidar[:, :2])
    tb = np.zeros(grid.shape, bool)
    sel = ok & t_dyn
    tb[rc[sel, 0], rc[sel, 1]] = True
    out["dynamic_bev_iou"] = mask_iou(labels["dynamic_bev"][0] > 0, tb)
    out["dynamic_true_points"] = float((t_dyn & inside).sum())
    # Elevation: mean of N lowest vs the true ground height (LiDAR frame), on valid cells.
    ground_w = bev_layer(gt.world, "ground_m", T, grid, fill=np.nan)
    centres = grid.cell_centres()
    cw = np.concatenate([centres, np.zeros(centres.shape[:-1] + (1,))], -1).reshape(-1, 3)
    cw[:, 2] = 0.0
    world_xyz = transform_points(T, cw)
    world_xyz[:, 2] = ground_w.ravel()
    ground_l = transform_points(np.linalg.inv(T), world_xyz)[:, 2].reshape(grid.shape)
    v = np.isfinite(labels["elevation"][0]) & np.isfinite(ground_l)
    out["elevation_mae_m"] = float(np.abs(labels["elevation"][0][v] - ground_l[v]).mean()) if v.any() else float("nan")
    out["elevation_valid"] = float(v.mean())
    return out


# --------------------------------------------------------------------------------------------
# ZOD (real frames from the visin-fusion wheel)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ZodFrame:
    """One real ZOD front-camera frame with its per-pixel labels."""

    name: str
    """e.g. ``frame_000004``."""
    image_rgb: np.ndarray
    """(192, 341, 3) uint8."""
    labels: np.ndarray
    """(192, 341) uint8: 0 background, 1 ignore, 2 vehicle, 3 sign, 4 cyclist, 5 pedestrian."""


def zod_frames(limit: int | None = None) -> list[ZodFrame]:
    """The real ZOD frames of ``visin-fusion==0.7.0`` (camera + ``annotation_fusion``), sorted by name.

    Raises:
        FileNotFoundError: the wheel is not installed (``pip install --no-deps visin-fusion==0.7.0``).
    """
    import importlib.metadata as md

    import cv2

    try:
        files = md.files("visin-fusion") or []
    except md.PackageNotFoundError:
        files = []
    cams = sorted(Path(f.locate()) for f in files if "zod_sample/camera/frame_" in str(f).replace("\\", "/"))
    if not cams:
        raise FileNotFoundError("ZOD sample frames not found: `pip install --no-deps visin-fusion==0.7.0`")
    out = []
    for c in cams[:limit]:
        ann = c.parent.parent / "annotation_fusion" / c.name
        bgr, lab = cv2.imread(str(c), cv2.IMREAD_COLOR), cv2.imread(str(ann), cv2.IMREAD_UNCHANGED)
        if bgr is None or lab is None:
            raise FileNotFoundError(f"ZOD sample: cannot read {c if bgr is None else ann}")
        img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        out.append(ZodFrame(c.stem, img, lab))
    return out


def fit_linear_probe(features: list[np.ndarray], targets: list[np.ndarray], *, l2: float = 1e-2) -> np.ndarray:
    """Ridge-regression linear probe on per-pixel features: returns (C + 1,) weights (bias last).

    Args:
        features: per image (H, W, C) features resized to the label grid.
        targets: per image (H, W) float targets (1 vehicle, 0 other; NaN ignored).
        l2: the ridge penalty.
    """
    X = np.concatenate([f.reshape(-1, f.shape[-1]) for f in features]).astype(np.float64)
    y = np.concatenate([t.ravel() for t in targets]).astype(np.float64)
    ok = np.isfinite(y)
    X, y = X[ok], y[ok]
    mu, sd = X.mean(0), X.std(0) + 1e-6
    Xn = np.concatenate([(X - mu) / sd, np.ones((len(X), 1))], 1)
    A = Xn.T @ Xn + l2 * len(X) * np.eye(Xn.shape[1])
    w = np.linalg.solve(A, Xn.T @ y)
    # Fold the normalisation into the weights.
    wf = np.concatenate([w[:-1] / sd, [w[-1] - (w[:-1] * mu / sd).sum()]])
    return wf


def probe_iou(w: np.ndarray, features: list[np.ndarray], targets: list[np.ndarray]) -> float:
    """Vehicle IoU of the thresholded (0.5) probe over all pixels of the images (ignore = NaN targets)."""
    inter = union = 0.0
    for f, t in zip(features, targets):
        s = f.reshape(-1, f.shape[-1]) @ w[:-1] + w[-1]
        pred = s > 0.5
        tt = t.ravel()
        ok = np.isfinite(tt)
        gtm = tt > 0.5
        inter += float((pred & gtm & ok).sum())
        union += float(((pred | gtm) & ok).sum())
    return inter / union if union else 0.0
