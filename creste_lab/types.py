"""Frozen, validated artefacts that flow between stages.

Every field documents its shape, dtype, units and frame. ``__post_init__`` checks them so a
wrong array fails where it enters, with the field's name in the message.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from creste_lab.geometry import se3_inverse
from creste_lab.polyline import polyline_length_m

__all__ = ["Calibration", "GpsFix", "SensorFrame", "Trajectory", "check_array"]


def check_array(
    value: np.ndarray,
    name: str,
    shape: tuple[int | None, ...],
    dtype: type | tuple[type, ...] | None = None,
    *,
    finite: bool = False,
) -> np.ndarray:
    """Check an array's shape (``None`` = any size) and dtype kind; return it as an ndarray.

    Raises:
        TypeError: if ``value`` is not array-like or has the wrong dtype.
        ValueError: if the shape differs or ``finite`` is asked and there are NaN/inf values.

    Example:
        >>> check_array(np.zeros((2, 3)), "x", (None, 3)).shape
        (2, 3)
    """
    arr = np.asarray(value)
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if dtype is not None and not np.issubdtype(arr.dtype, dtype if not isinstance(dtype, tuple) else dtype[0]):
        if not (isinstance(dtype, tuple) and any(np.issubdtype(arr.dtype, d) for d in dtype)):
            raise TypeError(f"{name}: expected dtype {dtype}, got {arr.dtype}")
    if finite and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or inf")
    return arr


def _check_rigid(T: np.ndarray, name: str) -> None:
    check_array(T, name, (4, 4), np.floating, finite=True)
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{name}: not a rigid transform (rotation must be orthonormal, last row [0 0 0 1])")


@dataclass(frozen=True)
class Calibration:
    """A rectified pinhole camera and its pose relative to the LiDAR (CODa's two YAML files)."""

    K: np.ndarray
    """(3, 3) float64 intrinsics of the rectified image, pixels."""
    width_px: int
    """Image width."""
    height_px: int
    """Image height."""
    T_cam_lidar: np.ndarray
    """(4, 4) float64: LiDAR frame → camera (OpenCV) frame."""
    R_rect: np.ndarray = field(default_factory=lambda: np.eye(3))
    """(3, 3) rectification rotation (identity for an already rectified camera)."""
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))
    """(5,) plumb-bob distortion of the raw camera (zeros: images are rectified)."""

    def __post_init__(self) -> None:
        K = check_array(self.K, "Calibration.K", (3, 3), np.floating, finite=True)
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1.0:
            raise ValueError(f"Calibration.K: focal lengths must be > 0 and K[2,2] == 1, got\n{K}")
        if self.width_px < 1 or self.height_px < 1:
            raise ValueError(f"Calibration: image size must be positive, got {self.width_px}x{self.height_px}")
        _check_rigid(self.T_cam_lidar, "Calibration.T_cam_lidar")
        check_array(self.R_rect, "Calibration.R_rect", (3, 3), np.floating, finite=True)
        check_array(self.distortion, "Calibration.distortion", (None,), np.floating)

    @property
    def P(self) -> np.ndarray:
        """(3, 4) projection matrix of the rectified camera, ``[K | 0]``."""
        return np.hstack([self.K, np.zeros((3, 1))])

    @property
    def T_rect_lidar(self) -> np.ndarray:
        """(4, 4) LiDAR → *rectified* camera frame, ``[R_rect ⊕ 1] · T_cam_lidar``: project with this and ``K``.

        For already-rectified cameras (the embedded world) ``R_rect`` is the identity and this equals
        ``T_cam_lidar``; for real CODa calibrations it is what the reference's ``pts2pix`` applies.
        """
        T = np.eye(4)
        T[:3, :3] = self.R_rect
        return T @ self.T_cam_lidar

    @property
    def T_lidar_cam(self) -> np.ndarray:
        """(4, 4) camera → LiDAR."""
        return se3_inverse(self.T_cam_lidar)

    def scaled(self, factor: float) -> Calibration:
        """The calibration of the image resized by ``factor`` (e.g. 0.25 for the feature grid)."""
        K = self.K.copy()
        K[:2] *= factor
        return Calibration(K, round(self.width_px * factor), round(self.height_px * factor), self.T_cam_lidar, self.R_rect, self.distortion)


@dataclass(frozen=True)
class GpsFix:
    """A GNSS fix in WGS84."""

    lat_deg: float
    """Latitude, degrees north."""
    lon_deg: float
    """Longitude, degrees east."""
    alt_m: float
    """Ellipsoidal altitude, metres."""
    sigma_m: float
    """Reported 1-σ horizontal accuracy, metres."""

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat_deg <= 90.0 and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"GpsFix: latitude/longitude out of range: {self.lat_deg}, {self.lon_deg}")
        if not self.sigma_m >= 0:
            raise ValueError(f"GpsFix.sigma_m must be >= 0, got {self.sigma_m}")


@dataclass(frozen=True)
class SensorFrame:
    """Synchronised sensor data of one frame."""

    sequence: str
    """Sequence name (CODa uses integers; any string without '/' works)."""
    frame: int
    """Frame index within the sequence (the row of the pose file)."""
    timestamp_s: float
    """Capture time, seconds."""
    image_rgb: np.ndarray
    """(H, W, 3) uint8 rectified RGB image."""
    points_lidar: np.ndarray
    """(N, 4) float32 LiDAR returns (x, y, z, intensity) in the LiDAR frame, metres; no-return slots removed."""
    calib: Calibration
    """Camera intrinsics and LiDAR → camera extrinsics."""
    T_world_lidar: np.ndarray
    """(4, 4) float64 pose of the LiDAR in the world (local metric) frame."""
    gps: GpsFix | None = None
    """The GNSS fix taken with this frame, if any."""

    def __post_init__(self) -> None:
        if "/" in self.sequence or not self.sequence:
            raise ValueError(f"SensorFrame.sequence must be a non-empty name without '/', got {self.sequence!r}")
        if self.frame < 0:
            raise ValueError(f"SensorFrame.frame must be >= 0, got {self.frame}")
        img = check_array(self.image_rgb, "SensorFrame.image_rgb", (self.calib.height_px, self.calib.width_px, 3), np.uint8)
        del img
        check_array(self.points_lidar, "SensorFrame.points_lidar", (None, 4), np.float32, finite=True)
        _check_rigid(self.T_world_lidar, "SensorFrame.T_world_lidar")


@dataclass(frozen=True)
class Trajectory:
    """Timed SE(3) poses of one body (e.g. the LiDAR) in the world frame."""

    timestamps_s: np.ndarray
    """(T,) float64 strictly increasing times, seconds."""
    T_world_body: np.ndarray
    """(T, 4, 4) float64 poses."""

    def __post_init__(self) -> None:
        t = check_array(self.timestamps_s, "Trajectory.timestamps_s", (None,), np.floating, finite=True)
        check_array(self.T_world_body, "Trajectory.T_world_body", (len(t), 4, 4), np.floating, finite=True)
        if len(t) > 1 and not np.all(np.diff(t) > 0):
            raise ValueError("Trajectory.timestamps_s must be strictly increasing")

    def __len__(self) -> int:
        return len(self.timestamps_s)

    @property
    def xyz_m(self) -> np.ndarray:
        """(T, 3) positions."""
        return self.T_world_body[:, :3, 3]

    @property
    def yaw_rad(self) -> np.ndarray:
        """(T,) headings of the body x axis, CCW from world +x."""
        return np.arctan2(self.T_world_body[:, 1, 0], self.T_world_body[:, 0, 0])

    def length_m(self) -> float:
        """Horizontal path length."""
        return polyline_length_m(self.xyz_m[:, :2])

    def window(self, start: int, count: int) -> Trajectory:
        """``count`` poses from ``start``; indices past the end are clamped to the last pose (as the reference)."""
        if not 0 <= start < len(self):
            raise IndexError(f"Trajectory.window: start {start} outside 0..{len(self) - 1}")
        idx = np.minimum(np.arange(start, start + count), len(self) - 1)
        t = self.timestamps_s[idx].copy()
        # Clamped tail repeats a pose; keep times increasing by extrapolating the step.
        dt = float(np.median(np.diff(self.timestamps_s))) if len(self) > 1 else 0.1
        for k in range(1, len(t)):
            if t[k] <= t[k - 1]:
                t[k] = t[k - 1] + dt
        return Trajectory(t, self.T_world_body[idx].copy())

    def relative_to(self, index: int) -> np.ndarray:
        """(T, 4, 4) poses expressed in the body frame at ``index``: ``T_0⁻¹ T_i``."""
        return se3_inverse(self.T_world_body[index])[None] @ self.T_world_body
