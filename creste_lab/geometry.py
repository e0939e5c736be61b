"""Frames, transforms, the BEV grid and pinhole projection: the one place for conventions.

Conventions (see ``docs/conventions.md``):

- LiDAR / ego frame: x forward, y left, z up, metres. Camera: OpenCV (x right, y down, z forward).
- ``T_a_b`` is a 4×4 homogeneous matrix mapping points from frame ``b`` into frame ``a``:
  ``p_a = T_a_b @ p_b``, so ``T_a_c = T_a_b @ T_b_c``.
- Quaternions are ``(w, x, y, z)``.
- BEV: :class:`BevGrid` is the only code that converts metres to cells and back. Forward is up:
  ``row = (x_max − x) / res``, ``col = (y_max − y) / res`` (the reference code's convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BevGrid",
    "se3",
    "se3_inverse",
    "transform_points",
    "quat_to_rot",
    "rot_to_quat",
    "rot_z",
    "rot_y",
    "rot_x",
    "yaw_of",
    "se2",
    "se2_inverse",
    "se2_params",
    "se3_to_se2",
    "ego_to_world",
    "world_to_ego",
    "intrinsics_from_fov",
    "project_points",
    "backproject",
    "pixel_rays",
    "project_lidar_to_image",
    "LidarProjection",
    "lidar_to_pixel_matrix",
    "pixel_to_lidar_matrix",
    "T_CAM_FROM_ROBOT_AXES",
    "pitched_camera_mount",
]

# Rotation taking ego axes (x fwd, y left, z up) to OpenCV camera axes (x right, y down, z fwd).
T_CAM_FROM_ROBOT_AXES = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def pitched_camera_mount(T_cam_lidar: np.ndarray, *, atol: float = 1e-6) -> tuple[tuple[float, float, float], float] | None:
    """``(offset_m, pitch_deg)`` of a camera pitched down about the LiDAR's y axis, from its LiDAR → camera extrinsic.

    ``offset_m`` is the optical centre in the LiDAR frame and ``pitch_deg`` the downward tilt, the two numbers of
    :class:`~creste_lab.config.RigConfig`'s camera mount; ``None`` if the extrinsic is not such a mount (a camera
    rolled or turned on it). An encoder export records the rig its calibration implies with it, so that a simulator
    renders the camera the encoder was trained on.

    Example:
        >>> T_lidar_cam = se3(rot_y(math.radians(10.0)), (0.1, 0.0, 0.75)) @ se3_inverse(T_CAM_FROM_ROBOT_AXES)
        >>> pitched_camera_mount(se3_inverse(T_lidar_cam))
        ((0.1, 0.0, 0.75), 10.0)
    """
    T = se3_inverse(np.asarray(T_cam_lidar, dtype=np.float64))
    R = T[:3, :3] @ T_CAM_FROM_ROBOT_AXES[:3, :3]  # the pitch rotation, if this is a pitched camera
    pitch = math.atan2(R[0, 2], R[0, 0])
    if not np.allclose(R, rot_y(pitch), atol=atol):
        return None
    x, y, z = (round(float(v), 9) + 0.0 for v in T[:3, 3])  # + 0.0: no -0.0 in a contract
    return (x, y, z), round(math.degrees(pitch), 9)


# --------------------------------------------------------------------------------------------
# SE(3)
# --------------------------------------------------------------------------------------------


def se3(R: np.ndarray, t: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """Build a 4×4 transform from a 3×3 rotation and a translation (metres)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"se3: rotation must be 3x3, got {R.shape}")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def _check_se3(T: np.ndarray, name: str = "T") -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {T.shape}")
    return T


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Invert rigid transforms of shape (..., 4, 4) in closed form (Rᵀ, −Rᵀt)."""
    T = _check_se3(T)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) points from frame b to frame a. Extra columns (e.g. intensity) are kept."""
    T_a_b = _check_se3(T_a_b, "T_a_b")
    points_b = np.asarray(points_b)
    if points_b.ndim != 2 or points_b.shape[1] < 3:
        raise ValueError(f"transform_points: points must be (N, >=3), got {points_b.shape}")
    xyz = points_b[:, :3].astype(np.float64) @ T_a_b[:3, :3].T + T_a_b[:3, 3]
    if points_b.shape[1] == 3:
        return xyz.astype(points_b.dtype if np.issubdtype(points_b.dtype, np.floating) else np.float64)
    out = points_b.astype(np.float64, copy=True)
    out[:, :3] = xyz
    return out.astype(points_b.dtype if np.issubdtype(points_b.dtype, np.floating) else np.float64)


def rot_z(yaw_rad: float) -> np.ndarray:
    """Rotation about +z by ``yaw_rad`` (counter-clockwise seen from above)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(pitch_rad: float) -> np.ndarray:
    """Rotation about +y (positive pitches the x axis down towards −z)."""
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(roll_rad: float) -> np.ndarray:
    """Rotation about +x."""
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def yaw_of(T_or_R: np.ndarray) -> float:
    """Heading (rad, CCW from +x) of the x axis of a rotation or transform."""
    R = np.asarray(T_or_R)[..., :3, :3]
    return float(math.atan2(R[1, 0], R[0, 0]))


def quat_to_rot(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (..., 4) in (w, x, y, z) order to rotation matrices (..., 3, 3).

    Raises:
        ValueError: if the last axis is not 4 or a quaternion has (near) zero norm.
    """
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quat_to_rot: expected (..., 4) quaternions (w, x, y, z), got {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-9):
        raise ValueError("quat_to_rot: zero-norm quaternion")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )  # fmt: skip
    return R.reshape(q.shape[:-1] + (3, 3))


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) to a unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"rot_to_quat: expected a 3x3 rotation, got {R.shape}")
    tr = np.trace(R)
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    qa = np.asarray(q)
    qa /= np.linalg.norm(qa)
    return qa if qa[0] >= 0 else -qa


# --------------------------------------------------------------------------------------------
# SE(2)
# --------------------------------------------------------------------------------------------


def se2(x_m: float, y_m: float, theta_rad: float) -> np.ndarray:
    """3×3 homogeneous SE(2) matrix of a planar pose."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, -s, x_m], [s, c, y_m], [0.0, 0.0, 1.0]])


def se2_inverse(T: np.ndarray) -> np.ndarray:
    """Invert SE(2) matrices (..., 3, 3)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape[-2:] != (3, 3):
        raise ValueError(f"se2_inverse: expected (..., 3, 3), got {T.shape}")
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :2, :2], -1, -2)
    out[..., :2, :2] = Rt
    out[..., :2, 2] = -np.einsum("...ij,...j->...i", Rt, T[..., :2, 2])
    out[..., 2, 2] = 1.0
    return out


def se2_params(T: np.ndarray) -> np.ndarray:
    """(..., 3, 3) SE(2) matrices to (..., 3) arrays of (x_m, y_m, theta_rad)."""
    T = np.asarray(T, dtype=np.float64)
    return np.stack([T[..., 0, 2], T[..., 1, 2], np.arctan2(T[..., 1, 0], T[..., 0, 0])], axis=-1)


def ego_to_world(pose_xyyaw: np.ndarray, xy_ego: np.ndarray) -> np.ndarray:
    """(..., 2) ego-frame points of the planar pose ``(x, y, yaw)`` to world (x, y).

    Example:
        >>> ego_to_world(np.array([1.0, 2.0, math.pi / 2]), np.array([1.0, 0.0])).round(6).tolist()
        [1.0, 3.0]
    """
    x0, y0, th = np.asarray(pose_xyyaw, dtype=np.float64)
    p = np.asarray(xy_ego, dtype=np.float64)
    c, s = math.cos(th), math.sin(th)
    return np.stack([x0 + c * p[..., 0] - s * p[..., 1], y0 + s * p[..., 0] + c * p[..., 1]], -1)


def world_to_ego(pose_xyyaw: np.ndarray, xy_world: np.ndarray) -> np.ndarray:
    """(..., 2) world (x, y) points in the ego frame of the planar pose ``(x, y, yaw)`` (inverse of
    :func:`ego_to_world`)."""
    x0, y0, th = np.asarray(pose_xyyaw, dtype=np.float64)
    d = np.asarray(xy_world, dtype=np.float64) - (x0, y0)
    c, s = math.cos(th), math.sin(th)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def se3_to_se2(T: np.ndarray) -> np.ndarray:
    """Drop z, roll and pitch: (..., 4, 4) → (..., 3, 3), keeping x, y and the heading of the x axis."""
    T = _check_se3(T)
    yaw = np.arctan2(T[..., 1, 0], T[..., 0, 0])
    out = np.zeros(T.shape[:-2] + (3, 3))
    out[..., 0, 0] = np.cos(yaw)
    out[..., 0, 1] = -np.sin(yaw)
    out[..., 1, 0] = np.sin(yaw)
    out[..., 1, 1] = np.cos(yaw)
    out[..., :2, 2] = T[..., :2, 3]
    out[..., 2, 2] = 1.0
    return out


# --------------------------------------------------------------------------------------------
# BEV grid
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BevGrid:
    """A regular bird's-eye-view grid in the ego frame; the only metres ↔ cells converter.

    Cell ``(row, col)`` covers ``x ∈ (x_max − (row+1)·res, x_max − row·res]`` and
    ``y ∈ (y_max − (col+1)·res, y_max − col·res]``. Continuous cell coordinates are
    ``row = (x_max − x)/res`` and ``col = (y_max − y)/res``; the integer index is their floor.

    Example:
        >>> g = BevGrid.centred(256, 256, 0.1)
        >>> g.world_to_index(np.array([[0.0, 0.0], [12.75, -12.75]]))[0].tolist()
        [[128, 128], [0, 255]]
    """

    rows: int
    """Number of rows (cells along x)."""
    cols: int
    """Number of columns (cells along y)."""
    resolution_m: float
    """Cell edge, metres."""
    x_max_m: float
    """x of the top edge of row 0 (the farthest forward), metres."""
    y_max_m: float
    """y of the left edge of column 0, metres."""

    def __post_init__(self) -> None:
        if self.rows < 1 or self.cols < 1:
            raise ValueError(f"BevGrid: rows and cols must be positive, got {self.rows}x{self.cols}")
        if not self.resolution_m > 0:
            raise ValueError(f"BevGrid.resolution_m must be > 0, got {self.resolution_m}")

    @classmethod
    def centred(cls, rows: int, cols: int, resolution_m: float) -> BevGrid:
        """A grid with the robot at its centre (the reference's x, y ∈ [−12.8, 12.8) for 256 × 0.1 m)."""
        return cls(rows, cols, resolution_m, rows * resolution_m / 2.0, cols * resolution_m / 2.0)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return (self.rows, self.cols)

    @property
    def x_min_m(self) -> float:
        """X of the bottom edge of the last row."""
        return self.x_max_m - self.rows * self.resolution_m

    @property
    def y_min_m(self) -> float:
        """Y of the right edge of the last column."""
        return self.y_max_m - self.cols * self.resolution_m

    @property
    def origin_cell(self) -> tuple[float, float]:
        """Continuous (row, col) of the ego origin (x = y = 0)."""
        return (self.x_max_m / self.resolution_m, self.y_max_m / self.resolution_m)

    def world_to_cell(self, xy_m: np.ndarray) -> np.ndarray:
        """(..., 2) metric (x, y) to continuous (row, col) cell coordinates."""
        xy = np.asarray(xy_m, dtype=np.float64)
        if xy.shape[-1] != 2:
            raise ValueError(f"BevGrid.world_to_cell: expected (..., 2) points, got {xy.shape}")
        return np.stack([(self.x_max_m - xy[..., 0]) / self.resolution_m, (self.y_max_m - xy[..., 1]) / self.resolution_m], -1)

    def cell_to_world(self, ij: np.ndarray) -> np.ndarray:
        """(..., 2) (row, col) to metric (x, y). Integer indices give cell centres."""
        ij = np.asarray(ij)
        if ij.shape[-1] != 2:
            raise ValueError(f"BevGrid.cell_to_world: expected (..., 2) cells, got {ij.shape}")
        rc = ij.astype(np.float64) + (0.5 if np.issubdtype(ij.dtype, np.integer) else 0.0)
        return np.stack([self.x_max_m - rc[..., 0] * self.resolution_m, self.y_max_m - rc[..., 1] * self.resolution_m], -1)

    def world_to_index(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) metric points to integer (row, col) and a mask of those inside the grid."""
        rc = np.floor(self.world_to_cell(xy_m)).astype(np.int64)
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < self.rows) & (rc[..., 1] >= 0) & (rc[..., 1] < self.cols)
        return rc, inside

    def contains(self, xy_m: np.ndarray) -> np.ndarray:
        """Mask of metric points that fall inside the grid."""
        return self.world_to_index(xy_m)[1]

    def cell_centres(self) -> np.ndarray:
        """(rows, cols, 2) metric (x, y) of every cell centre."""
        r, c = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        return self.cell_to_world(np.stack([r, c], -1))

    def fov_mask(self, fov_deg: float, near_m: float, far_m: float) -> np.ndarray:
        """Boolean (rows, cols) trapezoid facing +x with its apex at the ego origin.

        A cell is inside when its centre (x, y) has ``near_m <= x <= far_m`` and
        ``|y| <= x · tan(fov/2)``. For the paper grid this is the reference's 70° / 7 px / 200 px mask.
        """
        if not 0 < fov_deg < 180:
            raise ValueError(f"fov_mask: fov_deg must be in (0, 180), got {fov_deg}")
        if not 0 <= near_m < far_m:
            raise ValueError(f"fov_mask: need 0 <= near_m < far_m, got {near_m}, {far_m}")
        xy = self.cell_centres()
        x, y = xy[..., 0], xy[..., 1]
        eps = 1e-9 * self.resolution_m  # cells exactly on an edge count as inside despite rounding in tan()
        return (x >= near_m - eps) & (x <= far_m + eps) & (np.abs(y) <= x * math.tan(math.radians(fov_deg) / 2.0) + eps)

    def pooled(self, factor: int) -> BevGrid:
        """The grid after ``factor``×``factor`` pooling (same extent, coarser cells)."""
        if factor < 1 or self.rows % factor or self.cols % factor:
            raise ValueError(f"BevGrid.pooled: factor {factor} must divide {self.rows}x{self.cols}")
        return BevGrid(self.rows // factor, self.cols // factor, self.resolution_m * factor, self.x_max_m, self.y_max_m)

    def crop_rows(self, start: int, stop: int) -> BevGrid:
        """The sub-grid of rows ``[start, stop)`` (e.g. the forward half used by the reward)."""
        if not 0 <= start < stop <= self.rows:
            raise ValueError(f"BevGrid.crop_rows: need 0 <= start < stop <= {self.rows}, got {start}, {stop}")
        return BevGrid(stop - start, self.cols, self.resolution_m, self.x_max_m - start * self.resolution_m, self.y_max_m)

    def forward_half(self) -> BevGrid:
        """Rows in front of the robot: the reward crop of the reference (64×128 at 0.2 m)."""
        return self.crop_rows(0, self.rows // 2)

    def lidar_to_map_matrix(self) -> np.ndarray:
        """The reference's 3×4 ``lidar2map``: its first output is the column, its second the row."""
        r = 1.0 / self.resolution_m
        return np.array([[0.0, -r, 0.0, self.y_max_m * r], [-r, 0.0, 0.0, self.x_max_m * r], [0.0, 0.0, -1.0, 0.0]])


# --------------------------------------------------------------------------------------------
# Pinhole camera
# --------------------------------------------------------------------------------------------


def intrinsics_from_fov(width_px: int, height_px: int, hfov_deg: float) -> np.ndarray:
    """3×3 K with square pixels, principal point at the image centre and the given horizontal FOV."""
    f = (width_px / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, width_px / 2.0], [0.0, f, height_px / 2.0], [0.0, 0.0, 1.0]])


def _check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics K must be 3x3, got {K.shape}")
    return K


def project_points(K: np.ndarray, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) camera-frame points to (N, 2) pixel (u, v) and depth z (m).

    Pixel (u, v) = (0, 0) is the top-left corner of the top-left pixel, so pixel centres are at
    half-integers; points with z <= 0 get NaN pixels.
    """
    K = _check_K(K)
    p = np.asarray(points_cam, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"project_points: points must be (N, 3), got {p.shape}")
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], -1)
    uv[z <= 0] = np.nan
    return uv, z


def backproject(K: np.ndarray, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`project_points`: (N, 2) pixels with (N,) depths z to (N, 3) camera points."""
    K = _check_K(K)
    uv = np.asarray(uv, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or d.shape != uv.shape[:1]:
        raise ValueError(f"backproject: need uv (N, 2) and depth (N,), got {uv.shape} and {d.shape}")
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * d
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * d
    return np.stack([x, y, d], -1)


def pixel_rays(K: np.ndarray, height_px: int, width_px: int) -> np.ndarray:
    """(H, W, 3) camera-frame directions through pixel centres, scaled so that z = 1."""
    K = _check_K(K)
    u = np.arange(width_px, dtype=np.float64) + 0.5
    v = np.arange(height_px, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)


@dataclass(frozen=True)
class LidarProjection:
    """LiDAR points projected into an image, with the z-buffered sparse depth."""

    depth_m: np.ndarray
    """(H, W) float32 depth of the nearest surviving point per pixel, 0 where none."""
    uv: np.ndarray
    """(N, 2) pixel coordinates of every input point (NaN behind the camera)."""
    depth_of_point_m: np.ndarray
    """(N,) camera z of every input point."""
    kept: np.ndarray
    """(N,) bool: in the image, in front of the camera, nearest on its pixel and not occluded."""


def project_lidar_to_image(
    points_lidar: np.ndarray,
    K: np.ndarray,
    T_cam_lidar: np.ndarray,
    height_px: int,
    width_px: int,
    *,
    occlusion_window_px: int = 0,
    occlusion_rel_tol: float = 0.1,
) -> LidarProjection:
    """Project LiDAR points into a camera, keeping the nearest return on each pixel.

    Because the LiDAR and the camera sit at different places, background points can show
    through gaps between foreground points. With ``occlusion_window_px = k > 0`` a point is
    also dropped when another point within a (2k+1)² window is nearer by more than
    ``occlusion_rel_tol`` of its depth. (The reference keeps the *farthest* point per pixel;
    the paper's sparse input wants the visible surface, so the nearest wins here.)

    Args:
        points_lidar: (N, >=3) points in the LiDAR frame, metres.
        K: 3×3 intrinsics of the image.
        T_cam_lidar: 4×4 LiDAR → camera transform.
        height_px: image height.
        width_px: image width.
        occlusion_window_px: half-size of the occlusion window; 0 keeps the plain z-buffer.
        occlusion_rel_tol: relative depth tolerance of the occlusion test.

    Returns:
        A :class:`LidarProjection`.
    """
    pts = np.asarray(points_lidar)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"project_lidar_to_image: points must be (N, >=3), got {pts.shape}")
    cam = transform_points(_check_se3(T_cam_lidar, "T_cam_lidar"), pts[:, :3].astype(np.float64))
    uv, z = project_points(K, cam)
    with np.errstate(invalid="ignore"):
        ui = np.floor(uv[:, 0])
        vi = np.floor(uv[:, 1])
        ok = (z > 0) & (ui >= 0) & (ui < width_px) & (vi >= 0) & (vi < height_px)
    idx = np.flatnonzero(ok)
    pix = vi[idx].astype(np.int64) * width_px + ui[idx].astype(np.int64)
    order = np.lexsort((z[idx], pix))  # by pixel, then nearest first
    pix_sorted = pix[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = pix_sorted[1:] != pix_sorted[:-1]
    winners = idx[order[first]]
    flat = np.zeros(height_px * width_px, dtype=np.float32)
    flat[pix_sorted[first]] = z[winners]
    depth = flat.reshape(height_px, width_px)
    kept = np.zeros(len(pts), dtype=bool)
    kept[winners] = True
    if occlusion_window_px > 0 and len(winners):
        import cv2  # local: only this option needs it

        big = np.where(depth > 0, depth, np.float32(np.inf)).astype(np.float32)
        k = 2 * occlusion_window_px + 1
        local_min = cv2.erode(big, np.ones((k, k), np.uint8), borderType=cv2.BORDER_REPLICATE)
        wv, wu = vi[winners].astype(np.int64), ui[winners].astype(np.int64)
        occluded = z[winners] > local_min[wv, wu] * (1.0 + occlusion_rel_tol)
        kept[winners[occluded]] = False
        depth[wv[occluded], wu[occluded]] = 0.0
    return LidarProjection(depth_m=depth, uv=uv, depth_of_point_m=z, kept=kept)


def lidar_to_pixel_matrix(K: np.ndarray, T_cam_lidar: np.ndarray, downsample: float = 1.0) -> np.ndarray:
    """4×4 ``pts2pix`` of the reference: maps homogeneous LiDAR xyz to ``[u·d, v·d, d, 1]``.

    ``downsample`` divides the intrinsics (the reference uses 4 for its 1/4-resolution feature grid).
    """
    K = _check_K(K).copy()
    K[:2] /= downsample
    K4 = np.eye(4)
    K4[:3, :3] = K
    return K4 @ _check_se3(T_cam_lidar, "T_cam_lidar")


def pixel_to_lidar_matrix(K: np.ndarray, T_cam_lidar: np.ndarray, downsample: float = 1.0) -> np.ndarray:
    """4×4 ``p2p`` of the reference: maps ``[u·d, v·d, d, 1]`` to homogeneous LiDAR xyz."""
    return np.linalg.inv(lidar_to_pixel_matrix(K, T_cam_lidar, downsample))


# --------------------------------------------------------------------------------------------
# World rasters (north-up maps of the embedded world)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RasterGrid:
    """A north-up raster in the world frame (x east, y north): the world-map twin of :class:`BevGrid`.

    Arrays are indexed ``[iy, ix]`` with ``ix = floor((x − x0)/res)`` and ``iy = floor((y − y0)/res)``,
    so row 0 is the southern edge (flip vertically to display north up).

    Example:
        >>> g = RasterGrid(x0_m=0.0, y0_m=0.0, resolution_m=0.5, nx=4, ny=2)
        >>> g.world_to_index(np.array([[1.2, 0.7]]))[0].tolist()
        [[1, 2]]
    """

    x0_m: float
    """x of the western edge of column 0."""
    y0_m: float
    """y of the southern edge of row 0."""
    resolution_m: float
    """Cell edge, metres."""
    nx: int
    """Number of columns (east)."""
    ny: int
    """Number of rows (north)."""

    def __post_init__(self) -> None:
        if self.nx < 1 or self.ny < 1 or not self.resolution_m > 0:
            raise ValueError(f"RasterGrid: need nx, ny >= 1 and resolution > 0, got {self}")

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx), the array shape."""
        return (self.ny, self.nx)

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max)."""
        return (self.x0_m, self.x0_m + self.nx * self.resolution_m, self.y0_m, self.y0_m + self.ny * self.resolution_m)

    def world_to_cell(self, xy_m: np.ndarray) -> np.ndarray:
        """(..., 2) metric (x, y) to continuous (iy, ix)."""
        xy = np.asarray(xy_m, dtype=np.float64)
        if xy.shape[-1] != 2:
            raise ValueError(f"RasterGrid.world_to_cell: expected (..., 2) points, got {xy.shape}")
        return np.stack([(xy[..., 1] - self.y0_m) / self.resolution_m, (xy[..., 0] - self.x0_m) / self.resolution_m], -1)

    def world_to_index(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) metric points to integer (iy, ix) and a mask of those inside."""
        ij = np.floor(self.world_to_cell(xy_m)).astype(np.int64)
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < self.ny) & (ij[..., 1] >= 0) & (ij[..., 1] < self.nx)
        return ij, inside

    def cell_to_world(self, ij: np.ndarray) -> np.ndarray:
        """(..., 2) (iy, ix) to metric (x, y); integer indices give cell centres."""
        ij = np.asarray(ij)
        if ij.shape[-1] != 2:
            raise ValueError(f"RasterGrid.cell_to_world: expected (..., 2) cells, got {ij.shape}")
        rc = ij.astype(np.float64) + (0.5 if np.issubdtype(ij.dtype, np.integer) else 0.0)
        return np.stack([self.x0_m + rc[..., 1] * self.resolution_m, self.y0_m + rc[..., 0] * self.resolution_m], -1)
