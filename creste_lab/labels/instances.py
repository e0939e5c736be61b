"""Instance labels: one protocol for image-mask sources, static segments, dynamic LiDAR instances, IoU merge.

Static image instances (reference §2.4)
    No SAM/SAM2 weights install offline, so the default source is :class:`FeatureGeometrySegmenter`:
    a Felzenszwalb–Huttenlocher graph segmentation of the DINOv2 patch grid where the edge weight
    between neighbouring patches is the feature cosine distance plus a geometric term (the 3-D
    distance of the patches' back-projected dense-depth points relative to their depth). Segments are
    then refined to pixels by giving every pixel the most similar segment (by bilinearly upsampled
    features) among those in its 3×3 patch neighbourhood. Every pixel gets an id ≥ 1: the reference's
    "mask #0 and no mask both become 0 → BEV instance 1" catch-all (§2.7) does not arise.
    :class:`Sam2Source` wraps SAM2 (point grid for static masks, boxes for dynamic ones) when the
    ``sam2`` package and a checkpoint are supplied; it is a thin adapter behind the same protocol.

Dynamic instances (§2.5–2.6)
    Ground removed by RANSAC (0.2 m, 1000 hypotheses) and z > −0.5 m, as the reference. Multi-threshold
    DBSCAN (eps 0.1/0.2/0.3 m, min points 5/3/5) on the remaining points. Masks come from two prompts:

    - **box prompts** from the OpenCV HOG people detector (class pedestrian); the mask is the box itself
      (or SAM2's mask of the box when :class:`Sam2Source` is given). The reference uses Grounding-DINO
      + SAM2.1, which have no offline weights; no offline vehicle detector exists;
    - **motion** (a departure, because the HOG detector alone finds few of the small, synthetic people
      and no vehicles): a non-ground point is *moving* when no point of the scans ``motion_offset``
      frames before and after (mapped into this frame with the poses) lies within ``motion_radius_m``
      and at least one of those scans saw through it (its rays in a 3° cone around the point all
      reach ≥ 0.5 m farther: the space was free then; without this check 60–80 % of the motion points of
      the Kluuvi training sequence were tree canopies sampled at other heights from another pose);
      moving points are grouped (DBSCAN 0.5 m) into motion masks, classed vehicle when their footprint
      exceeds 1.5 m, else pedestrian.

    Each mask's LiDAR points are matched to the DBSCAN clusters of all runs by point-count IoU; the
    best cluster with IoU ≥ 0.2 becomes the instance (the reference's rule); unmatched masks keep their
    raw points. Ids are per frame (no SAM2 video tracking across keyframes: departure).

Static BEV merge (§2.7)
    :func:`merge_instance_maps` is the paper's greedy IoU matching with threshold 0.2 (the reference
    code has no threshold and matches by largest intersection): pairs are taken in decreasing IoU,
    one-to-one, unmatched labels become new instances, the anchor is written only where it is empty.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from creste_lab.geometry import BevGrid, LidarProjection, project_lidar_to_image
from creste_lab.labels.dbscan import dbscan, multi_dbscan, ransac_plane
from creste_lab.types import Calibration

__all__ = [
    "DYNAMIC_CLASS_NAMES",
    "DynamicConfig",
    "DynamicInstances",
    "FeatureGeometrySegmenter",
    "InstanceSource",
    "Sam2Source",
    "adjusted_rand_index",
    "best_match_iou",
    "detect_people",
    "dynamic_instances",
    "instance_colors",
    "make_contiguous",
    "mask_iou",
    "merge_instance_maps",
    "moving_points",
    "point_iou_matrix",
    "seen_through",
]

log = logging.getLogger(__name__)

DYNAMIC_CLASS_NAMES = ("unlabeled", "pedestrian", "vehicle", "bicycle", "motorcycle", "scooter")
"""The reference's dynamic class ids (index = id)."""


# --------------------------------------------------------------------------------------------
# Protocol and static sources
# --------------------------------------------------------------------------------------------


@runtime_checkable
class InstanceSource(Protocol):
    """Anything that turns an image (plus optional cues) into class-agnostic instance masks."""

    def static_masks(
        self,
        image_rgb: np.ndarray,
        *,
        features: np.ndarray | None = None,
        depth_m: np.ndarray | None = None,
        calib: Calibration | None = None,
    ) -> np.ndarray:
        """(H, W) int32 instance ids of the image (0 = no instance)."""
        ...

    def box_masks(self, image_rgb: np.ndarray, boxes_xyxy: np.ndarray) -> list[np.ndarray]:
        """One (H, W) bool mask per (x0, y0, x1, y1) pixel box prompt."""
        ...


def _felzenszwalb(n: int, edges: np.ndarray, weights: np.ndarray, k: float, min_size: int) -> np.ndarray:
    """Felzenszwalb–Huttenlocher graph segmentation; returns (n,) component ids 0.."""
    parent = np.arange(n)
    size = np.ones(n, np.int64)
    internal = np.zeros(n)

    def find(a: int) -> int:
        r = a
        while parent[r] != r:
            r = parent[r]
        while parent[a] != r:
            parent[a], a = r, parent[a]
        return r

    order = np.argsort(weights, kind="stable")
    for e in order:
        a, b = find(int(edges[e, 0])), find(int(edges[e, 1]))
        if a == b:
            continue
        w = weights[e]
        if w <= min(internal[a] + k / size[a], internal[b] + k / size[b]):
            if size[a] < size[b]:
                a, b = b, a
            parent[b] = a
            size[a] += size[b]
            internal[a] = max(internal[a], internal[b], w)
    for e in order:  # absorb small components into their cheapest neighbour
        a, b = find(int(edges[e, 0])), find(int(edges[e, 1]))
        if a != b and (size[a] < min_size or size[b] < min_size):
            if size[a] < size[b]:
                a, b = b, a
            parent[b] = a
            size[a] += size[b]
    roots = np.array([find(i) for i in range(n)])
    _, comp = np.unique(roots, return_inverse=True)
    return comp


def _grid_edges(h: int, w: int) -> np.ndarray:
    idx = np.arange(h * w).reshape(h, w)
    e = [np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], 1), np.stack([idx[:-1].ravel(), idx[1:].ravel()], 1),
         np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel()], 1), np.stack([idx[:-1, 1:].ravel(), idx[1:, :-1].ravel()], 1)]  # fmt: skip
    return np.concatenate(e)


@dataclass(frozen=True)
class FeatureGeometrySegmenter:
    """Static instances by clustering DINOv2 patch features jointly with LiDAR geometry (default source).

    Call :meth:`static_masks` with the teacher's (h, w, C) patch features of the image and,
    optionally, the dense depth and calibration (the geometric term); without depth it clusters
    features alone (e.g. on images without metric LiDAR).
    """

    k: float = 0.6
    """Felzenszwalb scale: larger → larger segments."""
    geometry_weight: float = 1.0
    """Weight of the relative 3-D distance term (‖Δp‖ / depth) in the edge weight."""
    min_size_patches: int = 3
    """Segments smaller than this many patches are merged into a neighbour."""
    upsample: int = 2
    """The patch grid is bilinearly upsampled by this factor before segmenting."""
    feature_dims: int = 32
    """Per-image PCA dimensions used for the pixel refinement."""
    ground_exempt_m: float = 0.15
    """Edges between two patches within this distance of the RANSAC ground plane get no geometric term (0 = off)."""

    def static_masks(
        self,
        image_rgb: np.ndarray,
        *,
        features: np.ndarray | None = None,
        depth_m: np.ndarray | None = None,
        calib: Calibration | None = None,
    ) -> np.ndarray:
        """(H, W) int32 segment ids ≥ 1.

        Raises:
            ValueError: no features given, or depth of another size than the image.
        """
        import cv2

        img = np.asarray(image_rgb)
        H, W = img.shape[:2]
        if features is None:
            raise ValueError("FeatureGeometrySegmenter.static_masks: needs the teacher's patch features (h, w, C)")
        f = np.asarray(features, np.float32)
        if f.ndim != 3:
            raise ValueError(f"FeatureGeometrySegmenter: features must be (h, w, C), got {f.shape}")
        # Per-image PCA keeps the dominant directions and makes the refinement cheap.
        X = f.reshape(-1, f.shape[-1])
        Xc = X - X.mean(0)
        _, _, Vt = np.linalg.svd(Xc, full_matrices=False)
        Z = (Xc @ Vt[: self.feature_dims].T).reshape(f.shape[0], f.shape[1], -1).astype(np.float32)
        gh, gw = f.shape[0] * self.upsample, f.shape[1] * self.upsample
        Zg = cv2.resize(Z, (gw, gh), interpolation=cv2.INTER_LINEAR).reshape(gh, gw, -1)
        Zn = Zg / (np.linalg.norm(Zg, axis=-1, keepdims=True) + 1e-6)
        edges = _grid_edges(gh, gw)
        flat = Zn.reshape(-1, Zn.shape[-1])
        wgt = 1.0 - (flat[edges[:, 0]] * flat[edges[:, 1]]).sum(1)
        if depth_m is not None and calib is not None:
            d = np.asarray(depth_m, np.float32)
            if d.shape != (H, W):
                raise ValueError(f"FeatureGeometrySegmenter: depth {d.shape} differs from the image {(H, W)}")
            valid = (d > 0).astype(np.float32)
            s_d = cv2.resize(d * valid, (gw, gh), interpolation=cv2.INTER_AREA)
            s_v = cv2.resize(valid, (gw, gh), interpolation=cv2.INTER_AREA)
            dg = np.where(s_v > 0.2, s_d / np.maximum(s_v, 1e-6), 0.0)
            v, u = np.mgrid[0:gh, 0:gw]
            uu, vv = (u + 0.5) * W / gw, (v + 0.5) * H / gh
            K = calib.K
            P = np.stack([(uu - K[0, 2]) / K[0, 0] * dg, (vv - K[1, 2]) / K[1, 1] * dg, dg], -1).reshape(-1, 3)
            dflat = dg.ravel()
            both = (dflat[edges[:, 0]] > 0) & (dflat[edges[:, 1]] > 0)
            if self.ground_exempt_m > 0 and (dflat > 0).sum() >= 10:
                # Ground patches are stretched at grazing angles: no geometric penalty between two ground points.
                T_lr = np.linalg.inv(calib.T_rect_lidar)
                pl = P @ T_lr[:3, :3].T + T_lr[:3, 3]  # patch points in the LiDAR frame
                plane, _ = ransac_plane(
                    pl[dflat > 0], np.random.default_rng(0), threshold_m=self.ground_exempt_m, iterations=200
                )
                on = np.zeros(len(dflat), bool)
                on[dflat > 0] = (np.abs(pl[dflat > 0] @ plane[:3] + plane[3]) <= self.ground_exempt_m) & (
                    np.abs(plane[2]) > 0.8
                )
                both &= ~(on[edges[:, 0]] & on[edges[:, 1]])
            rel = np.linalg.norm(P[edges[:, 0]] - P[edges[:, 1]], axis=1) / np.maximum(
                np.minimum(dflat[edges[:, 0]], dflat[edges[:, 1]]), 0.5
            )
            wgt = wgt + self.geometry_weight * np.where(both, np.minimum(rel, 1.0), 0.0)
        comp = _felzenszwalb(gh * gw, edges, wgt, self.k, self.min_size_patches * self.upsample**2).reshape(gh, gw)
        # Pixel refinement: each pixel takes the most similar segment among its 3×3 cell neighbourhood.
        ncomp = int(comp.max()) + 1
        means = np.zeros((ncomp, Zn.shape[-1]))
        np.add.at(means, comp.ravel(), flat)
        means /= np.linalg.norm(means, axis=1, keepdims=True) + 1e-6
        Zp = cv2.resize(Z, (W, H), interpolation=cv2.INTER_LINEAR).reshape(H, W, -1)
        Zp /= np.linalg.norm(Zp, axis=-1, keepdims=True) + 1e-6
        cy = np.minimum((np.arange(H) + 0.5) * gh / H, gh - 1).astype(int)
        cx = np.minimum((np.arange(W) + 0.5) * gw / W, gw - 1).astype(int)
        best = np.full((H, W), -np.inf, np.float32)
        out = np.zeros((H, W), np.int64)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                cand = comp[np.clip(cy + dy, 0, gh - 1)][:, np.clip(cx + dx, 0, gw - 1)]
                sim = (Zp * means[cand]).sum(-1) - (
                    0.0 if dy == dx == 0 else 0.02
                )  # slight preference for the own cell
                upd = sim > best
                best[upd] = sim[upd]
                out[upd] = cand[upd]
        return make_contiguous(out + 1).astype(np.int32)

    def box_masks(self, image_rgb: np.ndarray, boxes_xyxy: np.ndarray) -> list[np.ndarray]:
        """The boxes themselves as masks (no promptable segmenter offline)."""
        H, W = np.asarray(image_rgb).shape[:2]
        return [_box_mask(b, H, W) for b in np.asarray(boxes_xyxy).reshape(-1, 4)]


def _box_mask(box: np.ndarray, H: int, W: int) -> np.ndarray:
    x0, y0, x1, y1 = (round(float(v)) for v in box)
    m = np.zeros((H, W), bool)
    m[max(y0, 0) : min(y1, H), max(x0, 0) : min(x1, W)] = True
    return m


class Sam2Source:
    """SAM2 behind the :class:`InstanceSource` protocol (used only when ``sam2`` and a checkpoint exist).

    Args:
        checkpoint: path of a SAM2 checkpoint (e.g. ``sam2.1_hiera_large.pt``).
        config: the matching model config name (e.g. ``"configs/sam2.1/sam2.1_hiera_l.yaml"``).
        points_per_side: point grid of the automatic (static) mask generator.

    Raises:
        ImportError: the ``sam2`` package is not installed (nothing is downloaded).
        FileNotFoundError: the checkpoint does not exist.
    """

    def __init__(self, checkpoint: str, config: str, *, points_per_side: int = 32, device: str = "cpu") -> None:
        from pathlib import Path

        try:
            from sam2.automatic_mask_generator import SAM2AutomaticMaskGenerator  # type: ignore[import-not-found]
            from sam2.build_sam import build_sam2  # type: ignore[import-not-found]
            from sam2.sam2_image_predictor import SAM2ImagePredictor  # type: ignore[import-not-found]
        except ImportError as e:
            raise ImportError(
                "Sam2Source needs the `sam2` package (pip install sam2) and a checkpoint; the default source is FeatureGeometrySegmenter"
            ) from e
        if not Path(checkpoint).is_file():
            raise FileNotFoundError(f"SAM2 checkpoint not found: {checkpoint}")
        model = build_sam2(config, checkpoint, device=device)
        self._auto = SAM2AutomaticMaskGenerator(model, points_per_side=points_per_side)
        self._pred = SAM2ImagePredictor(model)

    def static_masks(
        self,
        image_rgb: np.ndarray,
        *,
        features: np.ndarray | None = None,
        depth_m: np.ndarray | None = None,
        calib: Calibration | None = None,
    ) -> np.ndarray:
        """Automatic masks; each pixel gets the smallest mask covering it (ids ≥ 1, 0 = none)."""
        masks = sorted(self._auto.generate(np.asarray(image_rgb)), key=lambda m: -m["area"])
        out = np.zeros(np.asarray(image_rgb).shape[:2], np.int32)
        for i, m in enumerate(masks, start=1):
            out[m["segmentation"]] = i
        return make_contiguous(out).astype(np.int32)

    def box_masks(self, image_rgb: np.ndarray, boxes_xyxy: np.ndarray) -> list[np.ndarray]:
        """One SAM2 mask per box prompt (``multimask_output=False``, as the reference)."""
        self._pred.set_image(np.asarray(image_rgb))
        out = []
        for b in np.asarray(boxes_xyxy).reshape(-1, 4):
            m, _, _ = self._pred.predict(box=b[None], multimask_output=False)
            out.append(np.asarray(m[0], bool))
        return out


# --------------------------------------------------------------------------------------------
# Dynamic instances
# --------------------------------------------------------------------------------------------


def detect_people(image_rgb: np.ndarray, *, upscale: float = 2.0, hit_threshold: float = 0.0) -> np.ndarray:
    """OpenCV HOG people detector boxes (M, 4) ``(x0, y0, x1, y1)`` in pixels of the input image.

    The default 64×128 HOG window misses small people, so the image is upscaled first.

    Raises:
        RuntimeError: OpenCV without the HOG detector (opencv-python-headless ≥ 5 removed it).
    """
    import cv2

    if not hasattr(cv2, "HOGDescriptor_getDefaultPeopleDetector"):
        raise RuntimeError("this OpenCV has no HOG people detector (pin opencv-python-headless<5)")
    img = np.asarray(image_rgb)
    big = cv2.resize(img, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_LINEAR) if upscale != 1 else img
    hog = cv2.HOGDescriptor()
    hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
    rects, _ = hog.detectMultiScale(
        cv2.cvtColor(big, cv2.COLOR_RGB2GRAY), hitThreshold=hit_threshold, winStride=(8, 8), padding=(8, 8), scale=1.05
    )
    if len(rects) == 0:
        return np.zeros((0, 4), np.float64)
    r = np.asarray(rects, np.float64) / upscale
    return np.stack([r[:, 0], r[:, 1], r[:, 0] + r[:, 2], r[:, 1] + r[:, 3]], 1)


@dataclass(frozen=True)
class DynamicConfig:
    """Dynamic-instance settings (the reference's constants unless noted)."""

    eps_m: tuple[float, ...] = (0.1, 0.2, 0.3)
    """DBSCAN radii of the three runs."""
    min_samples: tuple[int, ...] = (5, 3, 5)
    """DBSCAN minimum points of the three runs."""
    iou_threshold: float = 0.2
    """A cluster becomes a mask's instance at point IoU ≥ this."""
    ground_threshold_m: float = 0.2
    """RANSAC plane inlier distance."""
    ransac_iterations: int = 1000
    """RANSAC hypotheses."""
    min_z_m: float = -0.5
    """Points at or below this LiDAR-frame z count as ground/low clutter."""
    use_people_detector: bool = True
    """Use HOG box prompts."""
    use_motion: bool = True
    """Use the motion prompts (departure, see the module docstring)."""
    motion_offset: int = 10
    """Frames between this scan and the scans it is compared with (before and after)."""
    motion_radius_m: float = 0.3
    """A point is explained by another scan when one of its points lies this close."""
    motion_min_points: int = 5
    """Smallest motion mask."""
    motion_free_space: bool = True
    """A motion point must also have been seen through by another scan (:func:`seen_through`; departure)."""
    free_space_cone_deg: float = 3.0
    """Half-angle of the ray cone of the free-space check (about twice the ``lab`` beam spacing)."""
    free_space_margin_m: float = 0.5
    """Every ray of the cone must reach this much farther than the point."""
    vehicle_extent_m: float = 1.5
    """Motion masks with a larger horizontal extent are classed vehicle."""


@dataclass(frozen=True)
class DynamicInstances:
    """Dynamic instances of one LiDAR scan."""

    point_instance: np.ndarray
    """(N,) int32 instance id per input point (0 = none)."""
    point_class: np.ndarray
    """(N,) uint8 class id per point (:data:`DYNAMIC_CLASS_NAMES`)."""
    nonground: np.ndarray
    """(N,) bool: above the RANSAC ground and z > ``min_z_m`` (the occupancy points)."""
    image_ids: np.ndarray
    """(H, W) int32 image mask of the instances (their masks and their points' pixels)."""
    boxes_xyxy: np.ndarray
    """(M, 4) people-detector boxes used as prompts."""


def moving_points(
    points_ref: np.ndarray,
    others_ref: Sequence[np.ndarray],
    radius_m: float,
    *,
    origins_ref: Sequence[np.ndarray] | None = None,
    cone_deg: float = DynamicConfig.free_space_cone_deg,
    margin_m: float = DynamicConfig.free_space_margin_m,
) -> np.ndarray:
    """(N,) bool: points no other scan explains, and (with ``origins_ref``) that another scan saw through.

    A point is *unexplained* when no point of *any* of ``others_ref`` (scans mapped into this frame) lies
    within ``radius_m``. Unexplained alone also flags static surfaces that a sparse LiDAR samples at other
    places from another pose (tree canopies, far walls: 60–80 % of the motion points in the Kluuvi
    sequence). With ``origins_ref`` (each other scan's sensor origin in this frame) a point is moving only
    when, in addition, at least one other scan *saw through* it (:func:`seen_through`): space that was
    observed free and is now occupied. With no other scans nothing is moving.

    Raises:
        ValueError: ``origins_ref`` given with another length than ``others_ref``.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points_ref)[:, :3]
    if not others_ref or len(p) == 0:
        return np.zeros(len(p), bool)
    if origins_ref is not None and len(origins_ref) != len(others_ref):
        raise ValueError(f"moving_points: {len(origins_ref)} origins for {len(others_ref)} other scans")
    moving = np.ones(len(p), bool)
    for o in others_ref:
        o = np.asarray(o)[:, :3]
        if len(o) == 0:
            return np.zeros(len(p), bool)
        d, _ = cKDTree(o).query(p, k=1, distance_upper_bound=radius_m)
        moving &= ~np.isfinite(d)
    if origins_ref is None or not moving.any():
        return moving
    idx = np.flatnonzero(moving)
    seen = np.zeros(len(idx), bool)
    for o, c in zip(others_ref, origins_ref):
        seen |= seen_through(p[idx], o, c, cone_deg=cone_deg, margin_m=margin_m)
    moving[idx[~seen]] = False
    return moving


def seen_through(points_ref: np.ndarray, other_ref: np.ndarray, origin_ref: np.ndarray, *, cone_deg: float = DynamicConfig.free_space_cone_deg,
                 margin_m: float = DynamicConfig.free_space_margin_m, neighbours: int = 16) -> np.ndarray:  # fmt: skip
    """(N,) bool: the other scan observed the space of each point as free.

    The other scan's returns are looked at from its own origin: those whose direction lies within
    ``cone_deg`` of the direction to the point (at most ``neighbours`` of them). The point was seen through
    when there is at least one such return and *all* of them are more than ``margin_m`` farther than the
    point. A return in front (an occluder), at the point (the same surface) or no return at all (sky,
    out of range) is no evidence. The cone should span the LiDAR's beam spacing (1.45° for the ``lab``
    preset's 32 beams over 45°, 0.35° for ``paper``'s 128).

    Args:
        points_ref: (N, ≥3) query points in the reference frame.
        other_ref: (M, ≥3) the other scan's points mapped into the reference frame.
        origin_ref: (3,) the other scan's sensor origin in the reference frame.
        cone_deg: half-angle of the cone of rays compared with each point.
        margin_m: how much farther every ray must reach.
        neighbours: most rays compared per point.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points_ref, np.float64)[:, :3]
    o = np.asarray(other_ref, np.float64)[:, :3]
    c = np.asarray(origin_ref, np.float64).reshape(3)
    if len(p) == 0 or len(o) == 0:
        return np.zeros(len(p), bool)
    vo = o - c
    ro = np.linalg.norm(vo, axis=1)
    keep = ro > 1e-6
    vo, ro = vo[keep], ro[keep]
    vp = p - c
    rp = np.linalg.norm(vp, axis=1)
    chord = 2.0 * np.sin(np.deg2rad(cone_deg) / 2.0)
    k = min(neighbours, len(ro))
    d, i = cKDTree(vo / ro[:, None]).query(vp / np.maximum(rp, 1e-9)[:, None], k=k, distance_upper_bound=chord)
    d, i = d.reshape(len(p), k), i.reshape(len(p), k)
    hit = np.isfinite(d)
    reach = np.where(hit, ro[np.minimum(i, len(ro) - 1)], np.inf)
    return hit.any(1) & (reach.min(1) > rp + margin_m)


def point_iou_matrix(labels_a: np.ndarray, labels_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IoU between the ids of two labelings of the same points/cells (id ≤ 0 = none).

    Returns:
        ``(ids_a, ids_b, iou)`` with ``iou[i, j]`` = |a_i ∩ b_j| / |a_i ∪ b_j|.
    """
    a = np.asarray(labels_a).ravel()
    b = np.asarray(labels_b).ravel()
    ia, ib = np.unique(a[a > 0]), np.unique(b[b > 0])
    if len(ia) == 0 or len(ib) == 0:
        return ia, ib, np.zeros((len(ia), len(ib)))
    sa = (
        np.array([(a == i).sum() for i in ia])
        if len(ia) < 64
        else np.bincount(np.searchsorted(ia, a[a > 0]), minlength=len(ia))
    )
    sb = np.bincount(np.searchsorted(ib, b[b > 0]), minlength=len(ib))
    both = (a > 0) & (b > 0)
    inter = np.zeros((len(ia), len(ib)))
    np.add.at(inter, (np.searchsorted(ia, a[both]), np.searchsorted(ib, b[both])), 1)
    return ia, ib, inter / (sa[:, None] + sb[None, :] - inter)


def dynamic_instances(
    points_lidar: np.ndarray,
    calib: Calibration,
    image_rgb: np.ndarray,
    rng: np.random.Generator,
    *,
    others_ref: Sequence[np.ndarray] = (),
    others_origin_ref: Sequence[np.ndarray] | None = None,
    grid: BevGrid | None = None,
    source: InstanceSource | None = None,
    cfg: DynamicConfig = DynamicConfig(),
) -> DynamicInstances:
    """Dynamic instances of one scan: ground removal, multi-threshold DBSCAN, mask prompts, IoU matching.

    Args:
        points_lidar: (N, ≥3) current scan, LiDAR frame.
        calib: the camera calibration (to project points into the masks).
        image_rgb: (H, W, 3) uint8 image of the same instant.
        rng: random generator (RANSAC).
        others_ref: scans ``motion_offset`` frames before/after, already in this LiDAR frame (motion prompts).
        others_origin_ref: (3,) sensor origin of each of ``others_ref`` in this LiDAR frame (the free-space
            check of ``cfg.motion_free_space``).
        grid: points outside this BEV grid are ignored (``None``: all points).
        source: box-prompt segmenter (default: boxes are the masks).
        cfg: settings.

    Raises:
        ValueError: an empty scan, an image of another size than the calibration, or other scans without
            their origins while ``cfg.motion_free_space`` is on.
    """
    if cfg.use_motion and cfg.motion_free_space and others_ref and others_origin_ref is None:
        raise ValueError("dynamic_instances: the free-space motion check needs others_origin_ref (the other scans' "
                         "sensor origins in this frame); pass them or set DynamicConfig(motion_free_space=False)")  # fmt: skip
    p = np.asarray(points_lidar)
    if p.ndim != 2 or p.shape[1] < 3 or len(p) == 0:
        raise ValueError(f"dynamic_instances: the scan has no points (shape {p.shape})")
    img = np.asarray(image_rgb)
    H, W = calib.height_px, calib.width_px
    if img.shape[:2] != (H, W):
        raise ValueError(f"dynamic_instances: image is {img.shape[:2]}, the calibration says {(H, W)}")
    xyz = p[:, :3].astype(np.float64)
    ng = _nonground(xyz, grid, rng, cfg)
    idx = np.flatnonzero(ng)
    q = xyz[idx]
    runs = multi_dbscan(q, cfg.eps_m, cfg.min_samples) if len(q) else []
    proj = project_lidar_to_image(q, calib.K, calib.T_rect_lidar, H, W, occlusion_window_px=2) if len(q) else None
    masks: list[tuple[np.ndarray, int]] = []  # (bool over q, class)
    boxes = np.zeros((0, 4))
    if cfg.use_people_detector and proj is not None:
        boxes, masks = _box_prompt_masks(img, proj, len(q), source)
    if cfg.use_motion and len(q) and others_ref:
        masks += _motion_masks(q, others_ref, others_origin_ref, cfg)
    inst_q, cls_q = _match_masks(masks, runs, len(q), cfg.iou_threshold)
    point_instance = np.zeros(len(p), np.int32)
    point_class = np.zeros(len(p), np.uint8)
    point_instance[idx] = inst_q
    point_class[idx] = cls_q
    image_ids = _instance_image(proj, inst_q, H, W)
    return DynamicInstances(point_instance, point_class, ng, image_ids, boxes)


def _nonground(xyz: np.ndarray, grid: BevGrid | None, rng: np.random.Generator, cfg: DynamicConfig) -> np.ndarray:
    """(N,) bool: inside ``grid``, off the RANSAC ground plane and above ``cfg.min_z_m``."""
    inside = grid.contains(xyz[:, :2]) if grid is not None else np.ones(len(xyz), bool)
    _, ground = (
        ransac_plane(xyz[inside], rng, threshold_m=cfg.ground_threshold_m, iterations=cfg.ransac_iterations)
        if inside.sum() >= 3
        else (None, np.zeros(inside.sum(), bool))
    )
    ng = np.zeros(len(xyz), bool)
    ng[inside] = ~ground
    ng &= xyz[:, 2] > cfg.min_z_m
    return ng


def _box_prompt_masks(img: np.ndarray, proj: LidarProjection, n: int,
                      source: InstanceSource | None) -> tuple[np.ndarray, list[tuple[np.ndarray, int]]]:  # fmt: skip
    """People-detector boxes of the image and, per box with ≥ 3 of the ``n`` points, its pedestrian point mask."""
    H, W = img.shape[:2]
    boxes = detect_people(img)
    masks: list[tuple[np.ndarray, int]] = []
    if len(boxes):
        seg = source.box_masks(img, boxes) if source is not None else [_box_mask(b, H, W) for b in boxes]
        for m in seg:
            sel = np.zeros(n, bool)
            k = proj.kept
            sel[k] = m[np.floor(proj.uv[k, 1]).astype(int), np.floor(proj.uv[k, 0]).astype(int)]
            if sel.sum() >= 3:
                masks.append((sel, 1))
    return boxes, masks


def _motion_masks(q: np.ndarray, others_ref: Sequence[np.ndarray], others_origin_ref: Sequence[np.ndarray] | None,
                  cfg: DynamicConfig) -> list[tuple[np.ndarray, int]]:  # fmt: skip
    """Point masks of the DBSCAN groups of moving points, classed vehicle (2) when wide, else pedestrian (1)."""
    origins = others_origin_ref if cfg.motion_free_space else None
    mov = moving_points(q, others_ref, cfg.motion_radius_m, origins_ref=origins, cone_deg=cfg.free_space_cone_deg,
                        margin_m=cfg.free_space_margin_m)  # fmt: skip
    masks: list[tuple[np.ndarray, int]] = []
    if mov.sum() >= cfg.motion_min_points:
        lab = dbscan(q[mov], 0.5, 3)
        mi = np.flatnonzero(mov)
        for c in range(lab.max() + 1):
            members = mi[lab == c]
            if len(members) < cfg.motion_min_points:
                continue
            sel = np.zeros(len(q), bool)
            sel[members] = True
            ext = np.ptp(q[members, :2], axis=0).max()
            masks.append((sel, 2 if ext > cfg.vehicle_extent_m else 1))
    return masks


def _match_masks(masks: list[tuple[np.ndarray, int]], runs: list[np.ndarray], n: int,
                 iou_threshold: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(n,) instance ids and classes: each mask takes its best-IoU DBSCAN cluster (else its points), in order."""
    inst_q = np.zeros(n, np.int32)
    cls_q = np.zeros(n, np.uint8)
    next_id = 1
    for sel, cls in masks:
        best_iou, best = 0.0, sel
        for lab in runs:
            ids = lab[sel]
            ids = ids[ids >= 0]
            if len(ids) == 0:
                continue
            for c in np.unique(ids):
                cm = lab == c
                iou = float((cm & sel).sum() / (cm | sel).sum())
                if iou > best_iou:
                    best_iou, best = iou, cm
        pts = best if best_iou >= iou_threshold else sel
        free = pts & (inst_q == 0)
        if free.sum() < 3:
            continue
        inst_q[free] = next_id
        cls_q[free] = cls
        next_id += 1
    return inst_q, cls_q


def _instance_image(proj: LidarProjection | None, inst_q: np.ndarray, H: int, W: int) -> np.ndarray:
    """(H, W) int32 instance ids at the points' pixels, dilated 7 × 7 (zeros without instances)."""
    image_ids = np.zeros((H, W), np.int32)
    if proj is not None and inst_q.any():
        import cv2

        k = proj.kept & (inst_q > 0)
        image_ids[np.floor(proj.uv[k, 1]).astype(int), np.floor(proj.uv[k, 0]).astype(int)] = inst_q[k]
        image_ids = cv2.dilate(image_ids.astype(np.float32), np.ones((7, 7), np.uint8)).astype(np.int32)
    return image_ids


# --------------------------------------------------------------------------------------------
# Maps: contiguity, greedy IoU merge, agreement metrics
# --------------------------------------------------------------------------------------------


def make_contiguous(ids: np.ndarray) -> np.ndarray:
    """Renumber the positive ids 1..K in order of value; 0 stays 0.

    Example:
        >>> make_contiguous(np.array([0, 7, 7, 3])).tolist()
        [0, 2, 2, 1]
    """
    a = np.asarray(ids)
    out = np.zeros(a.shape, np.int64)
    pos = a > 0
    if pos.any():
        _, inv = np.unique(a[pos], return_inverse=True)
        out[pos] = inv + 1
    return out


def merge_instance_maps(
    anchor: np.ndarray, new: np.ndarray, *, iou_threshold: float = 0.2, overlap_only: bool = False
) -> np.ndarray:
    """Merge ``new`` into ``anchor`` (same-shape id maps, 0 = empty) by greedy one-to-one IoU matching.

    Pairs (anchor id, new id) are taken in decreasing IoU; a pair with IoU ≥ ``iou_threshold`` whose
    ids are both still free maps the new id onto the anchor id. Unmatched new ids get fresh ids above
    the anchor's maximum. The result keeps the anchor where it is non-zero and takes the (mapped) new
    map elsewhere; ids are then made contiguous. With ``overlap_only`` the IoU is computed on the
    cells labelled in both maps (so that a surface seen further in one map than in the other still matches).

    Example:
        >>> a = np.array([[1, 1, 0, 0]]); b = np.array([[5, 5, 5, 6]])
        >>> merge_instance_maps(a, b).tolist()
        [[1, 1, 1, 2]]
    """
    A = np.asarray(anchor).astype(np.int64)
    B = np.asarray(new).astype(np.int64)
    if A.shape != B.shape:
        raise ValueError(f"merge_instance_maps: shapes differ: {A.shape} vs {B.shape}")
    both = (A > 0) & (B > 0)
    ia, ib, iou = (
        point_iou_matrix(np.where(both, A, 0), np.where(both, B, 0)) if overlap_only else point_iou_matrix(A, B)
    )
    ib = np.unique(B[B > 0])
    if overlap_only and iou.size:
        full = np.zeros((len(ia), len(ib)))
        full[:, np.searchsorted(ib, np.unique(B[both]))] = iou
        iou = full
    mapping: dict[int, int] = {}
    if iou.size:
        order = np.argsort(-iou, axis=None, kind="stable")
        used_a: set[int] = set()
        for flat in order:
            i, j = divmod(int(flat), len(ib))
            if iou[i, j] < iou_threshold:
                break
            if int(ia[i]) in used_a or int(ib[j]) in mapping:
                continue
            mapping[int(ib[j])] = int(ia[i])
            used_a.add(int(ia[i]))
    nxt = int(A.max()) + 1 if A.size else 1
    for j in ib:
        if int(j) not in mapping:
            mapping[int(j)] = nxt
            nxt += 1
    mapped = np.zeros_like(B)
    for j, t in mapping.items():
        mapped[B == j] = t
    out = np.where(A > 0, A, mapped)
    return make_contiguous(out)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two boolean masks (0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    u = (a | b).sum()
    return float((a & b).sum() / u) if u else 0.0


def best_match_iou(pred_ids: np.ndarray, true_ids: np.ndarray, *, min_size: int = 1) -> tuple[float, np.ndarray]:
    """For every true instance (≥ ``min_size`` cells), the best IoU with any predicted instance.

    Returns:
        (mean over true instances, the (T,) per-instance best IoUs).
    """
    ia, _, iou = point_iou_matrix(true_ids, pred_ids)
    if len(ia) == 0:
        return float("nan"), np.zeros(0)
    t = np.asarray(true_ids).ravel()
    sizes = np.array([(t == i).sum() for i in ia])
    best = iou.max(1) if iou.shape[1] else np.zeros(len(ia))
    best = best[sizes >= min_size]
    return (float(best.mean()) if len(best) else float("nan")), best


def adjusted_rand_index(a: np.ndarray, b: np.ndarray) -> float:
    """Adjusted Rand index of two labelings of the same elements (all ids, 0 included, count)."""
    from scipy.special import comb

    a = np.asarray(a).ravel()
    b = np.asarray(b).ravel()
    _, ai = np.unique(a, return_inverse=True)
    _, bi = np.unique(b, return_inverse=True)
    n = len(a)
    cont = np.zeros((ai.max() + 1, bi.max() + 1))
    np.add.at(cont, (ai, bi), 1)
    sum_ij = comb(cont, 2).sum()
    sa = comb(cont.sum(1), 2).sum()
    sb = comb(cont.sum(0), 2).sum()
    exp = sa * sb / comb(n, 2) if n > 1 else 0.0
    mx = 0.5 * (sa + sb)
    return float((sum_ij - exp) / (mx - exp)) if mx != exp else 1.0


def instance_colors(ids: np.ndarray, *, seed: int = 0) -> np.ndarray:
    """(..., ) ids → (..., 3) uint8 colours, a fixed random colour per id, black for 0 (for display)."""
    a = np.asarray(ids).astype(np.int64)
    n = int(a.max()) + 1 if a.size else 1
    lut = np.random.default_rng(seed).integers(40, 256, size=(max(n, 1), 3)).astype(np.uint8)
    lut[0] = 0
    return lut[np.clip(a, 0, None)]
