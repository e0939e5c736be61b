"""The pipeline's sizes: every size, extent and rate of the sensors, rig and BEV grid lives in one field here.

Two presets share one code path; their values are written in :mod:`creste_lab.presets`, one configuration tree per
preset with the label, encoder and reward settings beside these:

- ``paper``: the paper's sizes (512×612 RGB-D, 128-beam LiDAR, 256×256 BEV at 0.1 m).
- ``lab``: the same stages scaled down so that the train → plan loop runs on a 2-core CPU
  (256×306 camera, 32-beam LiDAR, 128×128 BEV at 0.2 m covering the same ±12.8 m).

Example:
    >>> cfg = get_preset("lab")
    >>> cfg.camera.height_px, cfg.bev.grid.rows
    (256, 128)
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from creste_lab.geometry import BevGrid

if TYPE_CHECKING:  # presets.py imports this module
    from creste_lab.presets import PresetConfig

__all__ = [
    "CameraConfig",
    "LidarConfig",
    "RigConfig",
    "BevConfig",
    "SimConfig",
    "PipelineConfig",
    "get_preset",
    "fast_mode",
]


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera (rectified, no distortion)."""

    height_px: int = 512
    """Image height in pixels."""
    width_px: int = 612
    """Image width in pixels."""
    hfov_deg: float = 110.0
    """Horizontal field of view in degrees; fx = fy = (W/2) / tan(hfov/2)."""

    def __post_init__(self) -> None:
        if self.height_px < 8 or self.width_px < 8:
            raise ValueError(f"CameraConfig: image must be at least 8x8 px, got {self.height_px}x{self.width_px}")
        if not 10.0 < self.hfov_deg < 170.0:
            raise ValueError(f"CameraConfig.hfov_deg must be in (10, 170) degrees, got {self.hfov_deg}")


@dataclass(frozen=True)
class LidarConfig:
    """Spinning multi-beam LiDAR (Ouster-like: beams × columns returns per sweep)."""

    beams: int = 128
    """Number of laser beams (rows of the range image)."""
    columns: int = 1024
    """Azimuth samples per revolution."""
    vfov_min_deg: float = -22.5
    """Lowest beam elevation in degrees (negative = below horizontal)."""
    vfov_max_deg: float = 22.5
    """Highest beam elevation in degrees."""
    min_range_m: float = 0.3
    """Returns closer than this are dropped (the robot's own body)."""
    max_range_m: float = 40.0
    """Returns farther than this are dropped."""
    range_noise_m: float = 0.01
    """Standard deviation of the Gaussian range noise, metres."""

    def __post_init__(self) -> None:
        if self.beams < 1 or self.columns < 4:
            raise ValueError(f"LidarConfig: need beams >= 1 and columns >= 4, got {self.beams}, {self.columns}")
        if not self.vfov_min_deg < self.vfov_max_deg:
            raise ValueError("LidarConfig: vfov_min_deg must be below vfov_max_deg")
        if not 0.0 <= self.min_range_m < self.max_range_m:
            raise ValueError("LidarConfig: need 0 <= min_range_m < max_range_m")

    @property
    def points_per_sweep(self) -> int:
        """Points in one sweep, including no-return slots (written as zeros)."""
        return self.beams * self.columns


@dataclass(frozen=True)
class RigConfig:
    """Sensor mounting on the robot (Jackal-like), in the robot base frame (x fwd, y left, z up)."""

    lidar_height_m: float = 0.75
    """Height of the LiDAR origin above the ground under the robot."""
    camera_offset_m: tuple[float, float, float] = (0.10, 0.0, -0.15)
    """Camera optical centre relative to the LiDAR origin, in the LiDAR frame (metres)."""
    camera_pitch_deg: float = 10.0
    """Downward tilt of the camera's optical axis, degrees."""
    robot_length_m: float = 0.55
    """Footprint length (for collision checks)."""
    robot_width_m: float = 0.45
    """Footprint width."""
    footprint_radius_m: float = 0.36
    """Radius of the circle the arc planner's lethal check uses, metres: every planner built for a pipeline takes its
    :attr:`~creste_lab.planning.arcs.ArcPlannerConfig.footprint_radius_m` from here
    (:func:`~creste_lab.planning.navigator.navigator_for_rig`). It must cover the ``robot_length_m`` ×
    ``robot_width_m`` box: at least its half-diagonal ``hypot(L/2, W/2)`` (0.3553 m for 0.55 × 0.45 m)."""

    @property
    def camera_height_m(self) -> float:
        """Height of the camera's optical centre above the ground under the robot (LiDAR height + offset z).

        Example:
            >>> round(RigConfig().camera_height_m, 2)
            0.6
        """
        return self.lidar_height_m + self.camera_offset_m[2]

    def with_camera_height(self, height_m: float) -> RigConfig:
        """This rig with the camera raised or lowered to ``height_m`` above the ground (its x, y offset and pitch kept).

        Example:
            >>> RigConfig().with_camera_height(1.5).camera_offset_m
            (0.1, 0.0, 0.75)
        """
        if not (math.isfinite(height_m) and height_m > 0):
            raise ValueError(f"RigConfig.with_camera_height: height_m must be a finite height > 0 m, got {height_m}")
        x, y, _ = self.camera_offset_m
        return dataclasses.replace(self, camera_offset_m=(x, y, round(height_m - self.lidar_height_m, 9)))

    def __post_init__(self) -> None:
        if not (self.robot_length_m > 0 and self.robot_width_m > 0):
            raise ValueError(f"RigConfig: robot_length_m and robot_width_m must be > 0, got {self.robot_length_m} and "
                             f"{self.robot_width_m}")  # fmt: skip
        half_diagonal = math.hypot(self.robot_length_m / 2, self.robot_width_m / 2)
        if not self.footprint_radius_m >= half_diagonal - 1e-9:
            raise ValueError(
                f"RigConfig.footprint_radius_m ({self.footprint_radius_m} m) must be at least the half-diagonal "
                f"hypot(robot_length_m / 2, robot_width_m / 2) = {half_diagonal:.4f} m of the robot_length_m x "
                f"robot_width_m = {self.robot_length_m} x {self.robot_width_m} m box, so that the planner's circle "
                "covers the robot"
            )


@dataclass(frozen=True)
class BevConfig:
    """The bird's-eye-view grid and its field-of-view trapezoid."""

    rows: int = 256
    """Cells along x (forward is up: row 0 is the farthest ahead)."""
    cols: int = 256
    """Cells along y (left is towards column 0)."""
    resolution_m: float = 0.1
    """Edge length of a cell in metres."""
    fov_deg: float = 70.0
    """Total opening angle of the camera FOV trapezoid in the BEV (the reference trains with 70°)."""
    fov_near_m: float = 0.7
    """Near edge of the trapezoid, metres ahead of the robot (the reference's 7 px at 0.1 m)."""
    fov_far_m: float = 20.0
    """Far edge of the trapezoid, metres ahead (the reference's 200 px at 0.1 m)."""

    @property
    def grid(self) -> BevGrid:
        """The grid centred on the robot."""
        return BevGrid.centred(self.rows, self.cols, self.resolution_m)


@dataclass(frozen=True)
class SimConfig:
    """The embedded world's simulation rates, resolutions and noise."""

    frame_rate_hz: float = 10.0
    """Sensor and pose rate."""
    robot_speed_mps: float = 1.0
    """Cruise speed of the robot along its route."""
    world_resolution_m: float = 0.1
    """Cell size of the world raster (terrain, height, cost)."""
    gps_sigma_m: float = 1.5
    """Stationary standard deviation of the horizontal GPS error (per axis), metres."""
    gps_correlation_s: float = 5.0
    """Correlation time of the GPS error (first-order Gauss–Markov), seconds."""
    gps_vertical_sigma_m: float = 3.0
    """Stationary standard deviation of the GPS altitude error, metres."""
    num_pedestrians: int = 30
    """Moving pedestrians per area."""
    num_cars: int = 10
    """Moving cars per area."""


@dataclass(frozen=True)
class PipelineConfig:
    """Everything a pipeline run needs, nested by stage."""

    name: str = "paper"
    """Preset name, recorded in manifests."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    lidar: LidarConfig = field(default_factory=LidarConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    bev: BevConfig = field(default_factory=BevConfig)
    sim: SimConfig = field(default_factory=SimConfig)

    def to_dict(self) -> dict:
        """A JSON-serialisable dict of every field."""
        return dataclasses.asdict(self)

    @property
    def lidar_ground_near_m(self) -> float:
        """The nearest flat ground the LiDAR's lowest beam reaches, metres from the sensor (0 if no beam points down):
        closer ground has no return, so camera features there are lifted by predicted depth alone.

        Example:
            >>> round(PipelineConfig().lidar_ground_near_m, 2)  # 0.75 m high, lowest beam 22.5° down
            1.81
        """
        down = -math.radians(self.lidar.vfov_min_deg)
        return self.rig.lidar_height_m / math.tan(down) if down > 0 else 0.0

    @classmethod
    def from_dict(cls, d: dict) -> PipelineConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        sub = {"camera": CameraConfig, "lidar": LidarConfig, "rig": RigConfig, "bev": BevConfig, "sim": SimConfig}
        kwargs = {}
        for key, value in d.items():
            if key == "name":
                kwargs[key] = value
            elif key in sub:
                names = {f.name for f in dataclasses.fields(sub[key])}
                unknown = set(value) - names
                if unknown:
                    raise ValueError(f"PipelineConfig.{key}: unknown fields {sorted(unknown)}")
                value = {k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}
                kwargs[key] = sub[key](**value)
            else:
                raise ValueError(f"PipelineConfig: unknown section {key!r}")
        return cls(**kwargs)


def get_preset(name: str | PresetConfig) -> PipelineConfig:
    """The sensors, rig and grid of the preset called ``name`` (the ``pipeline`` branch of
    :func:`creste_lab.presets.preset_config`, where every preset's values are written; a
    :class:`~creste_lab.presets.PresetConfig` gives its own ``pipeline``).

    Raises:
        ValueError: if ``name`` is not a preset; the message lists the valid names.
    """
    from creste_lab.presets import preset_config

    return preset_config(name).pipeline


def fast_mode() -> bool:
    """Whether ``CRESTE_LAB_FAST=1`` asks notebooks and CLIs for their quick settings."""
    return os.environ.get("CRESTE_LAB_FAST", "0") not in ("", "0", "false", "False")
