"""Depth labels: sparse LiDAR depth in the camera and two dense completions.

- :func:`sparse_depth`: the current scan projected into the camera; the **nearest** return wins on a
  pixel and points hidden behind nearer ones in a small window are dropped (the reference keeps the
  *farthest* return, reference §1.2, which lets background points show through foreground).
- :func:`idw_fill`: the reference's inverse-distance infill (``dense_map(grid=3)``: a 7×7 window
  weighted by 1/distance). Departure: offsets are measured between pixel centres (the reference uses
  the sub-pixel LiDAR positions, which the z-buffered image no longer has). Measured pixels are kept.
- :func:`reference_completion` ("``idw``", the reference's ``LAIDW``): IDW of the current scan, then
  pixels still empty in the bottom third are filled from the accumulated multi-scan depth, then IDW
  again (§2.2).
- :func:`bilateral_completion` ("``bilateral``", the paper's "bilateral filtering"; default): a joint
  (cross) bilateral filter guided by the image, run à-trous (window offsets × 1, 2, 4 …) so that
  larger holes fill from coarse to fine; each pass fills only empty pixels, with weights
  ``exp(−d²/2σs²) · exp(−|ΔI|²/2σc²)`` over valid neighbours, and measured pixels are kept. With
  ``accumulated`` depth (multi-scan) the bottom-third fill of the reference happens first. A pixel is
  filled only if its weight mass reaches ``min_weight``, so the sky and large unobserved regions stay
  empty (0 = no label), never extrapolated.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from creste_lab.geometry import project_lidar_to_image, se3_inverse, transform_points
from creste_lab.types import Calibration

__all__ = [
    "DepthConfig",
    "accumulate_points",
    "bilateral_completion",
    "complete_depth",
    "depth_errors",
    "idw_fill",
    "joint_bilateral_fill",
    "reference_completion",
    "sparse_depth",
]


@dataclass(frozen=True)
class DepthConfig:
    """Dense-depth label settings."""

    method: str = "bilateral"
    """``"bilateral"`` (paper, image-guided) or ``"idw"`` (reference: accumulation + inverse distance)."""
    accumulate_scans: int = 10
    """Previous scans added for the bottom-third fill (the reference uses 50 at 10 Hz LiDAR)."""
    max_depth_m: float = 50.0
    """Returns farther than this are ignored (the reference's 50 m)."""
    occlusion_window_px: int = 2
    """Half window of the occlusion test in the sparse projection (0 = plain nearest z-buffer)."""
    idw_radius_px: int = 3
    """IDW window half-size (3 → 7×7, the reference)."""
    bilateral_radius_px: int = 2
    """Half-size of the bilateral window at dilation 1."""
    bilateral_dilations: tuple[int, ...] = (1, 2, 4)
    """À-trous dilations, fine to coarse; each pass fills only what is still empty."""
    sigma_space_px: float = 1.5
    """Spatial σ in window steps."""
    sigma_color: float = 6.0
    """Colour σ in 0–255 RGB units (Euclidean)."""
    min_weight: float = 0.3
    """A pixel is filled only when its total neighbour weight reaches this."""

    def __post_init__(self) -> None:
        if self.method not in ("bilateral", "idw"):
            raise ValueError(f"DepthConfig.method must be 'bilateral' or 'idw', got {self.method!r}")
        if self.accumulate_scans < 0 or self.idw_radius_px < 1 or self.bilateral_radius_px < 1:
            raise ValueError("DepthConfig: accumulate_scans >= 0, idw_radius_px >= 1, bilateral_radius_px >= 1")


def _check_points(points: np.ndarray, what: str) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"{what}: points must be (N, >=3), got {p.shape}")
    if len(p) == 0:
        raise ValueError(f"{what}: the frame has no LiDAR points (empty sweep); cannot make depth labels")
    return p


def sparse_depth(
    points_lidar: np.ndarray, calib: Calibration, *, max_depth_m: float = 50.0, occlusion_window_px: int = 2
) -> np.ndarray:
    """Project LiDAR points into the camera: (H, W) float32 depth (m), 0 where no return.

    Raises:
        ValueError: an empty or malformed point array.
    """
    p = _check_points(points_lidar, "sparse_depth")
    proj = project_lidar_to_image(
        p[:, :3], calib.K, calib.T_rect_lidar, calib.height_px, calib.width_px, occlusion_window_px=occlusion_window_px
    )
    d = proj.depth_m
    d[d > max_depth_m] = 0.0
    return d


def accumulate_points(
    scans: Sequence[np.ndarray], T_world_lidar: Sequence[np.ndarray], T_world_ref: np.ndarray
) -> np.ndarray:
    """Stack scans (each (N_i, ≥3), its own LiDAR frame) into the reference LiDAR frame: (ΣN_i, 3) float32."""
    if len(scans) != len(T_world_lidar):
        raise ValueError(f"accumulate_points: {len(scans)} scans but {len(T_world_lidar)} poses")
    T_ref_world = se3_inverse(np.asarray(T_world_ref))
    out = [
        transform_points(T_ref_world @ np.asarray(T), np.asarray(s)[:, :3].astype(np.float64))
        for s, T in zip(scans, T_world_lidar)
    ]
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, 3), np.float32)


def _shift(a: np.ndarray, dy: int, dx: int, fill: float = 0.0) -> np.ndarray:
    """``out[y, x] = a[y + dy, x + dx]`` with ``fill`` outside."""
    H, W = a.shape[:2]
    out = np.full_like(a, fill)
    ys, yd = (slice(dy, H), slice(0, H - dy)) if dy >= 0 else (slice(0, H + dy), slice(-dy, H))
    xs, xd = (slice(dx, W), slice(0, W - dx)) if dx >= 0 else (slice(0, W + dx), slice(-dx, W))
    out[yd, xd] = a[ys, xs]
    return out


def idw_fill(depth_m: np.ndarray, radius_px: int = 3, *, max_depth_m: float = 50.0) -> np.ndarray:
    """Fill empty pixels by inverse-distance weighting of valid pixels in a (2r+1)² window.

    Example:
        >>> d = np.zeros((3, 3), np.float32); d[1, 0] = 2.0; d[1, 2] = 4.0
        >>> float(idw_fill(d, 1)[1, 1])
        3.0
    """
    d = np.asarray(depth_m, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"idw_fill: depth must be (H, W), got {d.shape}")
    valid = (d > 0) & (d < max_depth_m)
    v = np.where(valid, d, 0).astype(np.float64)
    m = valid.astype(np.float64)
    num = np.zeros_like(v)
    den = np.zeros_like(v)
    for dy in range(-radius_px, radius_px + 1):
        for dx in range(-radius_px, radius_px + 1):
            if dy == 0 and dx == 0:
                continue
            w = 1.0 / np.hypot(dy, dx)
            num += w * _shift(v, dy, dx)
            den += w * _shift(m, dy, dx)
    out = np.where(valid, d, 0).astype(np.float32)
    fill = ~valid & (den > 0)
    out[fill] = (num[fill] / den[fill]).astype(np.float32)
    return out


def joint_bilateral_fill(
    depth_m: np.ndarray,
    image_rgb: np.ndarray,
    *,
    radius_px: int = 2,
    dilation: int = 1,
    sigma_space: float = 1.5,
    sigma_color: float = 6.0,
    min_weight: float = 0.3,
) -> np.ndarray:
    """One pass of image-guided (joint) bilateral infill of the empty pixels of ``depth_m``.

    Window offsets are ``dilation × (−r..r)``; the spatial weight uses the offset in window steps.

    Example:
        >>> img = np.zeros((1, 3, 3), np.uint8); img[0, 2] = 255          # pixel 2 has another colour
        >>> d = np.array([[2.0, 0.0, 5.0]], np.float32)
        >>> round(float(joint_bilateral_fill(d, img, radius_px=1)[0, 1]), 3)   # follows the similar pixel
        2.0
    """
    d = np.asarray(depth_m, dtype=np.float32)
    img = np.asarray(image_rgb)
    if d.ndim != 2 or img.shape[:2] != d.shape or img.ndim != 3:
        raise ValueError(
            f"joint_bilateral_fill: need depth (H, W) and image (H, W, 3) of the same size, got {d.shape} and {img.shape}"
        )
    im = img.astype(np.float32)
    valid = d > 0
    num = np.zeros(d.shape, np.float64)
    den = np.zeros(d.shape, np.float64)
    for dy in range(-radius_px, radius_px + 1):
        for dx in range(-radius_px, radius_px + 1):
            if dy == 0 and dx == 0:
                continue
            ws = np.exp(-(dy * dy + dx * dx) / (2 * sigma_space**2))
            oy, ox = dy * dilation, dx * dilation
            dn = _shift(d, oy, ox)
            In = _shift(im, oy, ox, fill=-1e4)
            wc = np.exp(-((In - im) ** 2).sum(-1) / (2 * sigma_color**2))
            w = ws * wc * (dn > 0)
            num += w * dn
            den += w
    out = d.copy()
    fill = ~valid & (den >= min_weight)
    out[fill] = (num[fill] / den[fill]).astype(np.float32)
    return out


def _bottom_fill(d: np.ndarray, accumulated: np.ndarray | None) -> np.ndarray:
    if accumulated is None:
        return d
    a = np.asarray(accumulated, dtype=np.float32)
    if a.shape != d.shape:
        raise ValueError(f"accumulated depth {a.shape} differs from the image {d.shape}")
    out = d.copy()
    H = d.shape[0]
    rows = np.arange(H)[:, None] >= (2 * H) // 3
    m = rows & (out <= 0) & (a > 0)
    out[m] = a[m]
    return out


def reference_completion(
    sparse_m: np.ndarray, accumulated_m: np.ndarray | None = None, *, radius_px: int = 3, max_depth_m: float = 50.0
) -> np.ndarray:
    """The reference's ``LAIDW``: IDW(current) → fill the bottom third from the accumulation → IDW (m)."""
    d = idw_fill(sparse_m, radius_px, max_depth_m=max_depth_m)
    d = _bottom_fill(d, accumulated_m)
    return idw_fill(d, radius_px, max_depth_m=max_depth_m)


def bilateral_completion(
    sparse_m: np.ndarray,
    image_rgb: np.ndarray,
    accumulated_m: np.ndarray | None = None,
    cfg: DepthConfig = DepthConfig(),
) -> np.ndarray:
    """Image-guided dense depth (m): optional bottom-third multi-scan fill, then à-trous joint bilateral passes."""
    d = _bottom_fill(np.asarray(sparse_m, np.float32), accumulated_m)
    for s in cfg.bilateral_dilations:
        d = joint_bilateral_fill(
            d,
            image_rgb,
            radius_px=cfg.bilateral_radius_px,
            dilation=s,
            sigma_space=cfg.sigma_space_px,
            sigma_color=cfg.sigma_color,
            min_weight=cfg.min_weight,
        )
    return d


def complete_depth(
    sparse_m: np.ndarray,
    image_rgb: np.ndarray,
    accumulated_m: np.ndarray | None = None,
    cfg: DepthConfig = DepthConfig(),
) -> np.ndarray:
    """Dense depth label (H, W) float32 metres (0 = no label) by ``cfg.method``.

    Raises:
        ValueError: the image and the depth differ in size, or no pixel has a return.
    """
    s = np.asarray(sparse_m, np.float32)
    img = np.asarray(image_rgb)
    if img.shape[:2] != s.shape:
        raise ValueError(f"complete_depth: image {img.shape[:2]} and sparse depth {s.shape} differ in size")
    if not (s > 0).any():
        raise ValueError("complete_depth: the sparse depth has no valid pixel (no LiDAR return in the camera)")
    if cfg.method == "idw":
        return reference_completion(s, accumulated_m, radius_px=cfg.idw_radius_px, max_depth_m=cfg.max_depth_m)
    return bilateral_completion(s, img, accumulated_m, cfg)


def depth_errors(pred_m: np.ndarray, true_m: np.ndarray, *, max_depth_m: float = 50.0) -> dict[str, float]:
    """MAE (m), AbsRel and coverage of a depth label against ground truth, on pixels where both are valid."""
    p = np.asarray(pred_m, np.float64)
    t = np.asarray(true_m, np.float64)
    m = (p > 0) & (t > 0) & (t < max_depth_m)
    if not m.any():
        return {"mae_m": float("nan"), "absrel": float("nan"), "coverage": 0.0}
    e = np.abs(p[m] - t[m])
    return {
        "mae_m": float(e.mean()),
        "absrel": float((e / t[m]).mean()),
        "coverage": float(m.sum() / max(((t > 0) & (t < max_depth_m)).sum(), 1)),
    }
