"""Read and write datasets in the CODa on-disk layout (the layout the CREStE reference code reads).

Every file of a frame is found by the ``(sequence, frame)`` numbers parsed from its *name*, never
by its position in a directory listing, so a missing file cannot shift later frames (the
reference zips lists by position; reference §2.7). Everything is written through
:mod:`creste_lab.data.atomic`, so an interrupted writer leaves either the old or the new file.

Layout under ``root`` (``{cam}`` = ``cam0``, ``{lidar}`` = ``os1`` by default)::

    2d_rect/{cam}/{seq}/2d_rect_{cam}_{seq}_{frame}.jpg|png   rectified RGB (BGR on disk, OpenCV)
    3d_raw/{lidar}/{seq}/3d_raw_{lidar}_{seq}_{frame}.bin      float32 rows (x, y, z, intensity[, ...])
    calibrations/{seq}/calib_{cam}_intrinsics.yaml            camera_matrix, distortion_coefficients,
                                                              rectification_matrix, projection_matrix,
                                                              image_height, image_width
    calibrations/{seq}/calib_{lidar}_to_{cam}.yaml            extrinsic_matrix (4×4 LiDAR → camera),
                                                              projection_matrix (3×4 LiDAR → pixels)
    poses/dense/{seq}.txt                                     "ts x y z qw qx qy qz", row i = frame i,
                                                              LiDAR → world; poses/dense_global/{seq}.txt
                                                              is preferred when it exists (as the reference)
    timestamps/{seq}.txt                                      one time (s) per line, row i = frame i

Additions to CODa (``creste_lab`` extensions; CODa tools ignore them):

- ``gps/{seq}.txt`` (optional): rows ``ts lat lon alt sigma`` — time (s), WGS84 latitude and
  longitude (degrees), ellipsoidal altitude (m) and 1-σ horizontal accuracy (m), in increasing
  time. A frame gets the fix nearest its timestamp if it is within ``gps_tolerance_s``.
- ``meta/{seq}.json`` (optional): a free-form JSON object about the sequence, e.g. the preset
  name, the geo-reference of the world frame and ``points_per_sweep``. The reader uses
  ``points_per_sweep`` (an int) to check every scan's size and to infer its column count.

Details:

- Matrices in the YAML files are OpenCV/ROS style ``{rows: R, cols: C, data: [...]}`` (row-major).
  OpenCV ``FileStorage`` files (``%YAML:1.0`` header, ``!!opencv-matrix`` tags) are read too.
  :class:`~creste_lab.types.Calibration` takes ``K`` from the intrinsics' ``projection_matrix``
  (the rectified camera, which is what the reference projects with), ``R_rect`` from
  ``rectification_matrix``, ``distortion`` from ``distortion_coefficients`` and ``T_cam_lidar`` from
  ``extrinsic_matrix``. The writer stores ``camera_matrix = K`` and ``projection_matrix = [K | 0]``
  (its images are already rectified) and the LiDAR projection ``K · R_rect · T_cam_lidar[:3]``.
- A sweep holds a fixed number of slots (beams × columns, see ``LidarConfig.points_per_sweep``);
  slots without a return are all-zero rows, as in Ouster/CODa files. Readers drop rows whose
  first four values are all zero. The reference code disagrees with itself about the number of
  float32 columns (5 in the dataset class, 4 elsewhere), so the reader infers it from the file
  size when the points per sweep are known, and otherwise assumes 4 (or the ``scan_columns`` it is
  given).
- Floats in text files are written with ``repr``, so they read back bit-exactly.

Example:
    >>> import tempfile
    >>> ds = CodaDataset(tempfile.mkdtemp())
    >>> ds.sequences()
    []
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from creste_lab.data.atomic import atomic_save_image, atomic_save_json, atomic_write_bytes, atomic_write_text
from creste_lab.geometry import quat_to_rot, rot_to_quat
from creste_lab.types import Calibration, GpsFix, SensorFrame, Trajectory

__all__ = [
    "CodaFormatError",
    "CodaLayout",
    "CodaWriter",
    "CodaDataset",
    "read_scan",
    "valid_returns",
    "read_calibration",
    "read_poses",
    "read_timestamps",
    "read_gps",
]

logger = logging.getLogger(__name__)

ImageFormat = Literal["jpg", "png"]
PoseKind = Literal["dense", "dense_global"]

_IMAGE_EXTS = ("jpg", "png")
_SEQ_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_INTRINSICS_KEYS = (
    "camera_matrix",
    "distortion_coefficients",
    "rectification_matrix",
    "projection_matrix",
    "image_height",
    "image_width",
)
_POSE_COLUMNS = "ts x y z qw qx qy qz"
_GPS_COLUMNS = "ts lat lon alt sigma"
_INFERRED_SCAN_COLUMNS = (4, 5)
"""Column counts :func:`read_scan` infers from a file's size (CODa's 5, the rest of the reference's 4)."""


class CodaFormatError(ValueError):
    """A file of a CODa-layout dataset exists but its content is malformed. The message names the file."""


# --------------------------------------------------------------------------------------------
# Layout
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CodaLayout:
    """Where each file of a CODa-layout dataset lives. The only place that builds file names."""

    root: Path
    """Dataset root folder."""
    camera: str = "cam0"
    """Camera name in folder and file names."""
    lidar: str = "os1"
    """LiDAR name in folder and file names."""

    def image_dir(self, seq: str) -> Path:
        """Folder of a sequence's rectified images."""
        return self.root / "2d_rect" / self.camera / seq

    def image(self, seq: str, frame: int, ext: str = "jpg") -> Path:
        """Image file of one frame (``ext`` is ``jpg`` or ``png``)."""
        return self.image_dir(seq) / f"2d_rect_{self.camera}_{seq}_{frame}.{ext}"

    def scan_dir(self, seq: str) -> Path:
        """Folder of a sequence's LiDAR sweeps."""
        return self.root / "3d_raw" / self.lidar / seq

    def scan(self, seq: str, frame: int) -> Path:
        """LiDAR sweep of one frame."""
        return self.scan_dir(seq) / f"3d_raw_{self.lidar}_{seq}_{frame}.bin"

    def intrinsics(self, seq: str) -> Path:
        """Camera intrinsics YAML."""
        return self.root / "calibrations" / seq / f"calib_{self.camera}_intrinsics.yaml"

    def extrinsics(self, seq: str) -> Path:
        """LiDAR → camera YAML."""
        return self.root / "calibrations" / seq / f"calib_{self.lidar}_to_{self.camera}.yaml"

    def poses(self, seq: str, kind: PoseKind = "dense") -> Path:
        """Pose table (``dense`` or ``dense_global``)."""
        return self.root / "poses" / kind / f"{seq}.txt"

    def timestamps(self, seq: str) -> Path:
        """Per-frame timestamps."""
        return self.root / "timestamps" / f"{seq}.txt"

    def gps(self, seq: str) -> Path:
        """GPS fixes (creste_lab extension)."""
        return self.root / "gps" / f"{seq}.txt"

    def meta(self, seq: str) -> Path:
        """Sequence metadata JSON (creste_lab extension)."""
        return self.root / "meta" / f"{seq}.json"

    def image_pattern(self, seq: str) -> re.Pattern[str]:
        """Regex matching the image names of ``seq``; group 1 is the frame, group 2 the extension."""
        return re.compile(rf"^2d_rect_{re.escape(self.camera)}_{re.escape(seq)}_(\d+)\.({'|'.join(_IMAGE_EXTS)})$")

    def scan_pattern(self, seq: str) -> re.Pattern[str]:
        """Regex matching the sweep names of ``seq``; group 1 is the frame."""
        return re.compile(rf"^3d_raw_{re.escape(self.lidar)}_{re.escape(seq)}_(\d+)\.bin$")


def _check_seq(seq: str) -> str:
    if not isinstance(seq, str) or not _SEQ_RE.match(seq):
        raise ValueError(f"sequence name must match {_SEQ_RE.pattern} (no '/', no leading dot), got {seq!r}")
    return seq


def _seq_sort_key(seq: str) -> tuple[int, int, str]:
    # CODa names sequences by integers: sort "2" before "10"; other names after, alphabetically.
    return (0, int(seq), "") if seq.isdigit() else (1, 0, seq)


def _require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    return path


def _float_text(values: Sequence[float] | np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in values)


# --------------------------------------------------------------------------------------------
# Scans
# --------------------------------------------------------------------------------------------


def _scan_columns(path: Path, nbytes: int, points_per_sweep: int | None, columns: int | None) -> int:
    """Number of float32 columns of a sweep file, from its size; raises on sizes that don't fit."""
    if columns is not None:
        if columns < 4:
            raise ValueError(f"scan columns must be >= 4 (x, y, z, intensity), got {columns}")
        row = 4 * columns
        if points_per_sweep is not None and nbytes != points_per_sweep * row:
            raise CodaFormatError(
                f"{path}: {nbytes} bytes, expected {points_per_sweep} points × {columns} float32 columns "
                f"= {points_per_sweep * row} bytes (truncated?)"
            )
        if nbytes % row:
            raise CodaFormatError(
                f"{path}: {nbytes} bytes is not a whole number of {columns}-column float32 rows "
                f"({row} bytes each; truncated?)"
            )
        return columns
    if points_per_sweep is not None:
        if points_per_sweep < 1:
            raise ValueError(f"points_per_sweep must be >= 1, got {points_per_sweep}")
        per_column = 4 * points_per_sweep
        if nbytes % per_column == 0 and nbytes // per_column in _INFERRED_SCAN_COLUMNS:
            return nbytes // per_column
        hint = "truncated?"
        if nbytes in (points_per_sweep * 32, points_per_sweep * 40):
            hint = f"float64 x, y, z, intensity{'' if nbytes == points_per_sweep * 32 else ', ring'}? store float32"
        elif nbytes % per_column == 0:
            hint = f"{nbytes // per_column} float32 columns? pass columns= (CodaDataset(scan_columns=...))"
        raise CodaFormatError(
            f"{path}: {nbytes} bytes, expected {points_per_sweep} points × 4 or 5 float32 columns "
            f"= {points_per_sweep * 16} or {points_per_sweep * 20} bytes ({hint})"
        )
    if nbytes % 16:
        raise CodaFormatError(
            f"{path}: {nbytes} bytes is not a whole number of 4-column float32 rows (16 bytes each; truncated?)"
        )
    return 4


def valid_returns(sweep: np.ndarray, source: str | os.PathLike[str] = "<array>") -> np.ndarray:
    """Drop no-return slots (rows whose x, y, z, intensity are all zero) from a raw sweep.

    Args:
        sweep: (P, C >= 4) float32 raw sweep.
        source: name used in error messages.

    Returns:
        (N, 4) float32 contiguous (x, y, z, intensity) of the real returns, in file order.

    Raises:
        CodaFormatError: if a kept row contains NaN or infinity.
    """
    sweep = np.asarray(sweep)
    if sweep.ndim != 2 or sweep.shape[1] < 4:
        raise ValueError(f"valid_returns: expected a (P, >=4) sweep, got {sweep.shape}")
    xyzi = sweep[:, :4]
    pts = np.ascontiguousarray(xyzi[np.any(xyzi != 0, axis=1)], dtype=np.float32)
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise CodaFormatError(f"{source}: {int(bad.sum())} point rows contain NaN or inf (no-return slots must be all zeros)")
    return pts


def read_scan(
    path: str | os.PathLike[str],
    *,
    points_per_sweep: int | None = None,
    columns: int | None = None,
    raw: bool = False,
) -> np.ndarray:
    """Read one ``3d_raw`` sweep.

    Args:
        path: the ``.bin`` file.
        points_per_sweep: slots per sweep, if known: the size must be exactly that many rows and
            the column count is inferred from it (4 or 5).
        columns: float32 values per row, if known; otherwise inferred (or 4 when the point count
            is unknown, too).
        raw: return every slot and column instead of the valid returns.

    Returns:
        ``raw=False``: (N, 4) float32 valid returns (x, y, z, intensity), LiDAR frame, metres.
        ``raw=True``: (P, C) float32, every slot including the all-zero no-return rows.

    Raises:
        FileNotFoundError: if the file does not exist.
        CodaFormatError: if the size does not fit the expected rows (naming file, size and expectation).
    """
    p = _require_file(Path(path), "LiDAR sweep")
    nbytes = p.stat().st_size
    ncols = _scan_columns(p, nbytes, points_per_sweep, columns)
    data = np.fromfile(p, dtype="<f4")
    if data.size * 4 != nbytes:  # changed underneath us
        raise CodaFormatError(f"{p}: read {data.size * 4} bytes but the file has {nbytes}")
    sweep = data.astype(np.float32, copy=False).reshape(-1, ncols)
    return sweep if raw else valid_returns(sweep, p)


def _sweep_to_write(points: np.ndarray, points_per_sweep: int | None, raw_points: np.ndarray | None, name: str) -> np.ndarray:
    """The raw sweep array that stores ``points`` (padding with zero rows or checking ``raw_points``)."""
    pts = np.asarray(points)
    zero_rows = ~np.any(pts != 0, axis=1)
    if zero_rows.any():
        raise ValueError(
            f"{name}: {int(zero_rows.sum())} valid points are all zeros and would read back as no-return slots"
        )
    if raw_points is not None:
        raw = np.asarray(raw_points)
        if raw.ndim != 2 or raw.shape[1] < 4 or raw.dtype != np.float32:
            raise ValueError(f"{name}: raw_points must be (P, >=4) float32, got {raw.shape} {raw.dtype}")
        if points_per_sweep is not None and len(raw) != points_per_sweep:
            raise ValueError(f"{name}: raw_points has {len(raw)} rows, points_per_sweep is {points_per_sweep}")
        kept = raw[np.any(raw[:, :4] != 0, axis=1), :4]
        if kept.shape != pts.shape or not np.array_equal(kept.view(np.uint32), np.ascontiguousarray(pts).view(np.uint32)):
            raise ValueError(f"{name}: the non-zero rows of raw_points are not frame.points_lidar")
        return raw
    if points_per_sweep is None:
        return pts
    if len(pts) > points_per_sweep:
        raise ValueError(f"{name}: {len(pts)} points do not fit a sweep of {points_per_sweep} slots")
    sweep = np.zeros((points_per_sweep, 4), dtype=np.float32)
    sweep[: len(pts)] = pts
    return sweep


# --------------------------------------------------------------------------------------------
# Calibration YAML
# --------------------------------------------------------------------------------------------


def _load_yaml(path: Path, what: str) -> dict[str, Any]:
    text = _require_file(path, what).read_text(encoding="utf-8")
    # OpenCV FileStorage writes a "%YAML:1.0" directive and "!!opencv-matrix" tags that PyYAML rejects.
    if text.startswith("%YAML:"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    text = text.replace("!!opencv-matrix", "")
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CodaFormatError(f"{path}: not valid YAML: {e}") from e
    if not isinstance(doc, dict):
        raise CodaFormatError(f"{path}: expected a YAML mapping at the top level, got {type(doc).__name__}")
    return doc


def _matrix(doc: Mapping[str, Any], key: str, path: Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    if key not in doc:
        raise CodaFormatError(f"{path}: missing key {key!r}")
    m = doc[key]
    if not isinstance(m, Mapping) or not {"rows", "cols", "data"} <= set(m):
        raise CodaFormatError(f"{path}: {key!r} must be a mapping with 'rows', 'cols' and 'data'")
    try:
        rows, cols = int(m["rows"]), int(m["cols"])
        data = np.asarray(m["data"], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise CodaFormatError(f"{path}: {key!r} has non-numeric rows/cols/data: {e}") from e
    if data.size != rows * cols:
        raise CodaFormatError(
            f"{path}: {key!r} has {data.size} values in data, but rows × cols = {rows} × {cols} = {rows * cols}"
        )
    if shape is not None and (rows, cols) != shape:
        raise CodaFormatError(f"{path}: {key!r} must be {shape[0]}×{shape[1]}, got {rows}×{cols}")
    return data.reshape(rows, cols)


def _int(doc: Mapping[str, Any], key: str, path: Path) -> int:
    if key not in doc:
        raise CodaFormatError(f"{path}: missing key {key!r}")
    value = doc[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value):
        raise CodaFormatError(f"{path}: {key!r} must be an integer, got {value!r}")
    return int(value)


def _yaml_matrix(a: np.ndarray) -> dict[str, Any]:
    a = np.atleast_2d(np.asarray(a, dtype=np.float64))
    return {"rows": int(a.shape[0]), "cols": int(a.shape[1]), "data": [float(v) for v in a.reshape(-1)]}


def read_calibration(intrinsics_path: str | os.PathLike[str], extrinsics_path: str | os.PathLike[str]) -> Calibration:
    """Build a :class:`Calibration` from CODa's two YAML files (see the module docstring for the mapping).

    Raises:
        FileNotFoundError: a file is missing.
        CodaFormatError: a key is missing, a matrix's data length is not rows × cols, a matrix has
            the wrong size, or the values do not form a valid calibration.
    """
    ipath, epath = Path(intrinsics_path), Path(extrinsics_path)
    intr = _load_yaml(ipath, "camera intrinsics")
    for key in _INTRINSICS_KEYS:
        if key not in intr:
            raise CodaFormatError(f"{ipath}: missing key {key!r}")
    _matrix(intr, "camera_matrix", ipath, (3, 3))
    P = _matrix(intr, "projection_matrix", ipath, (3, 4))
    R_rect = _matrix(intr, "rectification_matrix", ipath, (3, 3))
    dist = _matrix(intr, "distortion_coefficients", ipath).reshape(-1)
    height, width = _int(intr, "image_height", ipath), _int(intr, "image_width", ipath)
    extr = _load_yaml(epath, "LiDAR → camera extrinsics")
    T_cam_lidar = _matrix(extr, "extrinsic_matrix", epath, (4, 4))
    P_lidar = _matrix(extr, "projection_matrix", epath, (3, 4))
    try:
        calib = Calibration(
            K=P[:, :3].copy(), width_px=width, height_px=height, T_cam_lidar=T_cam_lidar, R_rect=R_rect, distortion=dist
        )
    except ValueError as e:
        raise CodaFormatError(f"{ipath} / {epath}: {e}") from e
    expected = calib.K @ calib.R_rect @ calib.T_cam_lidar[:3]
    if not np.allclose(P_lidar, expected, rtol=1e-5, atol=1e-6 * max(1.0, float(np.abs(expected).max()))):
        logger.warning(
            "%s: projection_matrix differs from K · R_rect · extrinsic_matrix[:3] (max abs diff %.3g); using the latter",
            epath,
            float(np.abs(P_lidar - expected).max()),
        )
    return calib


# --------------------------------------------------------------------------------------------
# Text tables: poses, timestamps, GPS
# --------------------------------------------------------------------------------------------


def _read_table(path: Path, ncols: int, what: str, columns: str) -> np.ndarray:
    lines = _require_file(path, what).read_text(encoding="utf-8").splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    rows: list[list[float]] = []
    for lineno, line in enumerate(lines, start=1):
        fields = line.replace(",", " ").split()
        if len(fields) != ncols:
            raise CodaFormatError(f"{path}, line {lineno}: expected {ncols} columns ({columns}), found {len(fields)}")
        try:
            rows.append([float(x) for x in fields])
        except ValueError as e:
            raise CodaFormatError(f"{path}, line {lineno}: not a number in {line.strip()!r}") from e
    return np.array(rows, dtype=np.float64).reshape(len(rows), ncols)


def read_poses(path: str | os.PathLike[str]) -> Trajectory:
    """Read a ``poses/dense*/{seq}.txt`` table (``ts x y z qw qx qy qz``; row i = frame i) as LiDAR → world.

    Raises:
        FileNotFoundError: the file is missing.
        CodaFormatError: a row with the wrong column count (file, line number and count found),
            a zero quaternion, non-finite values or times that do not increase.
    """
    p = Path(path)
    table = _read_table(p, 8, "pose file", _POSE_COLUMNS)
    if not np.isfinite(table).all():
        line = int(np.flatnonzero(~np.isfinite(table).all(axis=1))[0]) + 1
        raise CodaFormatError(f"{p}, line {line}: NaN or inf")
    norms = np.linalg.norm(table[:, 4:8], axis=1)
    if np.any(norms < 1e-9):
        raise CodaFormatError(f"{p}, line {int(np.flatnonzero(norms < 1e-9)[0]) + 1}: zero quaternion")
    T = np.tile(np.eye(4), (len(table), 1, 1))
    T[:, :3, :3] = quat_to_rot(table[:, 4:8])
    T[:, :3, 3] = table[:, 1:4]
    try:
        return Trajectory(timestamps_s=table[:, 0].copy(), T_world_body=T)
    except ValueError as e:
        raise CodaFormatError(f"{p}: {e}") from e


def read_timestamps(path: str | os.PathLike[str]) -> np.ndarray:
    """Read ``timestamps/{seq}.txt``: (T,) float64 seconds, row i = frame i.

    Raises:
        FileNotFoundError: the file is missing.
        CodaFormatError: a row that is not one number, NaN or inf, or a time not after the previous
            row's (file and line number).
    """
    p = Path(path)
    ts = _read_table(p, 1, "timestamp file", "ts")[:, 0].copy()
    bad = ~np.isfinite(ts)
    if bad.any():
        raise CodaFormatError(f"{p}, line {int(np.flatnonzero(bad)[0]) + 1}: NaN or inf")
    back = np.flatnonzero(np.diff(ts) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise CodaFormatError(f"{p}, line {i + 1}: time {ts[i]!r} s is not after line {i}'s {ts[i - 1]!r} s (frames in time order)")
    return ts


def read_gps(path: str | os.PathLike[str]) -> tuple[np.ndarray, list[GpsFix]]:
    """Read ``gps/{seq}.txt`` (``ts lat lon alt sigma``): (K,) times and K fixes.

    Raises:
        FileNotFoundError: the file is missing.
        CodaFormatError: a wrong column count, an invalid fix or times that do not increase.
    """
    p = Path(path)
    table = _read_table(p, 5, "GPS file", _GPS_COLUMNS)
    fixes = []
    for lineno, (_, lat, lon, alt, sigma) in enumerate(table, start=1):
        try:
            fixes.append(GpsFix(lat_deg=float(lat), lon_deg=float(lon), alt_m=float(alt), sigma_m=float(sigma)))
        except ValueError as e:
            raise CodaFormatError(f"{p}, line {lineno}: {e}") from e
    ts = table[:, 0].copy()
    if len(ts) > 1 and not np.all(np.diff(ts) > 0):
        raise CodaFormatError(f"{p}: GPS times must be strictly increasing")
    return ts, fixes


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


class CodaWriter:
    """Write sensor frames, calibration, poses, timestamps, GPS and metadata in the CODa layout.

    Every file is written atomically (a frame's image and sweep are two files, each complete or
    absent; readers list only frames that have both). Re-writing a frame replaces its files and
    removes the frame's image in the other format, so a frame never has both a ``.jpg`` and a ``.png``.

    Args:
        root: dataset root (created on first write).
        image_format: ``"jpg"`` (lossy, as CODa) or ``"png"`` (lossless).
        jpeg_quality: JPEG quality 0–100.
        points_per_sweep: default slot count of a sweep (pad with all-zero no-return rows); ``None``
            writes just the valid points. ``write_frame`` can override it.
        camera: camera name in paths.
        lidar: LiDAR name in paths.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        image_format: ImageFormat = "jpg",
        jpeg_quality: int = 92,
        points_per_sweep: int | None = None,
        camera: str = "cam0",
        lidar: str = "os1",
    ) -> None:
        if image_format not in _IMAGE_EXTS:
            raise ValueError(f"CodaWriter: image_format must be one of {_IMAGE_EXTS}, got {image_format!r}")
        if not 0 <= jpeg_quality <= 100:
            raise ValueError(f"CodaWriter: jpeg_quality must be in 0..100, got {jpeg_quality}")
        if points_per_sweep is not None and points_per_sweep < 1:
            raise ValueError(f"CodaWriter: points_per_sweep must be >= 1, got {points_per_sweep}")
        self.layout = CodaLayout(Path(root), camera, lidar)
        self.image_format: ImageFormat = image_format
        self.jpeg_quality = jpeg_quality
        self.points_per_sweep = points_per_sweep

    @property
    def root(self) -> Path:
        """Dataset root."""
        return self.layout.root

    def write_calibration(self, seq: str, calib: Calibration) -> tuple[Path, Path]:
        """Write ``calib_{cam}_intrinsics.yaml`` and ``calib_{lidar}_to_{cam}.yaml``; return both paths."""
        _check_seq(seq)
        intr = {
            "image_width": int(calib.width_px),
            "image_height": int(calib.height_px),
            "camera_name": self.layout.camera,
            "camera_matrix": _yaml_matrix(calib.K),
            "distortion_model": "plumb_bob",
            "distortion_coefficients": _yaml_matrix(np.asarray(calib.distortion).reshape(1, -1)),
            "rectification_matrix": _yaml_matrix(calib.R_rect),
            "projection_matrix": _yaml_matrix(calib.P),
        }
        extr = {
            "extrinsic_matrix": _yaml_matrix(calib.T_cam_lidar),
            "projection_matrix": _yaml_matrix(calib.K @ calib.R_rect @ calib.T_cam_lidar[:3]),
        }
        dump = lambda d: yaml.safe_dump(d, sort_keys=False, default_flow_style=None)  # noqa: E731
        ipath, epath = self.layout.intrinsics(seq), self.layout.extrinsics(seq)
        atomic_write_text(ipath, dump(intr))
        atomic_write_text(epath, dump(extr))
        return ipath, epath

    def write_frame(
        self,
        frame: SensorFrame,
        *,
        points_per_sweep: int | None = None,
        raw_points: np.ndarray | None = None,
        image_format: ImageFormat | None = None,
        jpeg_quality: int | None = None,
    ) -> tuple[Path, Path]:
        """Write a frame's image and LiDAR sweep; return (image path, sweep path).

        Poses, timestamps, GPS and calibration are per sequence: write them with the other methods.

        Args:
            frame: the frame; ``frame.sequence`` and ``frame.frame`` name the files.
            points_per_sweep: slots of the stored sweep (default: the writer's). ``points_lidar`` is
                padded with all-zero rows to this size.
            raw_points: (P, C >= 4) float32 raw sweep to store verbatim instead (e.g. the
                simulator's range image in slot order); its non-zero rows must equal
                ``frame.points_lidar``.
            image_format: ``"jpg"`` or ``"png"`` for this frame (default: the writer's).
            jpeg_quality: JPEG quality for this frame (default: the writer's).

        Raises:
            ValueError: a valid point is all zeros (it would read back as a no-return slot), the
                points exceed ``points_per_sweep``, or ``raw_points`` does not match the frame.
        """
        seq = _check_seq(frame.sequence)
        name = f"frame ({seq}, {frame.frame})"
        fmt = self.image_format if image_format is None else image_format
        if fmt not in _IMAGE_EXTS:
            raise ValueError(f"write_frame: image_format must be one of {_IMAGE_EXTS}, got {fmt!r}")
        quality = self.jpeg_quality if jpeg_quality is None else jpeg_quality
        pps = points_per_sweep if points_per_sweep is not None else self.points_per_sweep
        sweep = _sweep_to_write(frame.points_lidar, pps, raw_points, name)
        scan_path = atomic_write_bytes(self.layout.scan(seq, frame.frame), np.ascontiguousarray(sweep, dtype="<f4").tobytes())
        image_path = self.layout.image(seq, frame.frame, fmt)
        atomic_save_image(image_path, frame.image_rgb, rgb=True, jpeg_quality=quality)
        for ext in _IMAGE_EXTS:
            if ext != fmt:
                try:
                    self.layout.image(seq, frame.frame, ext).unlink()
                except FileNotFoundError:
                    pass
        return image_path, scan_path

    def write_poses(self, seq: str, trajectory: Trajectory, *, kind: PoseKind = "dense") -> Path:
        """Write ``poses/{kind}/{seq}.txt``: one ``ts x y z qw qx qy qz`` row per frame (LiDAR → world).

        Note that readers prefer ``dense_global`` over ``dense`` when both exist.
        """
        _check_seq(seq)
        if kind not in ("dense", "dense_global"):
            raise ValueError(f"write_poses: kind must be 'dense' or 'dense_global', got {kind!r}")
        lines = []
        for t, T in zip(trajectory.timestamps_s, trajectory.T_world_body):
            lines.append(_float_text([t, *T[:3, 3], *rot_to_quat(T[:3, :3])]) + "\n")
        return atomic_write_text(self.layout.poses(seq, kind), "".join(lines))

    def write_timestamps(self, seq: str, timestamps_s: np.ndarray | Sequence[float]) -> Path:
        """Write ``timestamps/{seq}.txt``: one time (s) per line, row i = frame i."""
        _check_seq(seq)
        ts = np.asarray(timestamps_s, dtype=np.float64)
        if ts.ndim != 1 or not np.isfinite(ts).all():
            raise ValueError(f"write_timestamps: expected finite (T,) times, got shape {ts.shape}")
        return atomic_write_text(self.layout.timestamps(seq), "".join(f"{float(t)!r}\n" for t in ts))

    def write_gps(self, seq: str, timestamps_s: np.ndarray | Sequence[float], fixes: Sequence[GpsFix]) -> Path:
        """Write ``gps/{seq}.txt`` (extension): one ``ts lat lon alt sigma`` row per fix, times increasing."""
        _check_seq(seq)
        ts = np.asarray(timestamps_s, dtype=np.float64)
        if ts.ndim != 1 or len(ts) != len(fixes):
            raise ValueError(f"write_gps: {ts.shape} times for {len(fixes)} fixes")
        if not np.isfinite(ts).all() or (len(ts) > 1 and not np.all(np.diff(ts) > 0)):
            raise ValueError("write_gps: times must be finite and strictly increasing")
        lines = [_float_text([t, f.lat_deg, f.lon_deg, f.alt_m, f.sigma_m]) + "\n" for t, f in zip(ts, fixes)]
        return atomic_write_text(self.layout.gps(seq), "".join(lines))

    def write_meta(self, seq: str, meta: Mapping[str, Any]) -> Path:
        """Write ``meta/{seq}.json`` (extension). ``points_per_sweep`` (int), if present, is used by readers."""
        _check_seq(seq)
        if not isinstance(meta, Mapping):
            raise TypeError(f"write_meta: meta must be a mapping, got {type(meta).__name__}")
        pps = meta.get("points_per_sweep")
        if pps is not None and (isinstance(pps, bool) or not isinstance(pps, (int, np.integer)) or pps < 1):
            raise ValueError(f"write_meta: points_per_sweep must be a positive int, got {pps!r}")
        return atomic_save_json(self.layout.meta(seq), dict(meta))


# --------------------------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------------------------


class CodaDataset:
    """Read a CODa-layout dataset, frame by frame, keyed by the (sequence, frame) in file names.

    File listings, calibrations, poses, timestamps, GPS and metadata are read once per sequence
    and cached; call :meth:`refresh` after more files were written.

    Args:
        root: dataset root.
        points_per_sweep: slots per sweep for every sequence; ``None`` uses each sequence's
            ``meta/{seq}.json`` ``points_per_sweep`` if present, else no size check.
        scan_columns: float32 values per sweep row; ``None`` infers it (see :func:`read_scan`).
        gps_tolerance_s: a frame gets the GPS fix nearest its time if it is at most this far.
        camera: camera name in paths.
        lidar: LiDAR name in paths.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        *,
        points_per_sweep: int | None = None,
        scan_columns: int | None = None,
        gps_tolerance_s: float = 0.05,
        camera: str = "cam0",
        lidar: str = "os1",
    ) -> None:
        if gps_tolerance_s < 0:
            raise ValueError(f"CodaDataset: gps_tolerance_s must be >= 0, got {gps_tolerance_s}")
        self.layout = CodaLayout(Path(root), camera, lidar)
        self.points_per_sweep = points_per_sweep
        self.scan_columns = scan_columns
        self.gps_tolerance_s = gps_tolerance_s
        self._cache: dict[tuple[str, str], Any] = {}

    @property
    def root(self) -> Path:
        """Dataset root."""
        return self.layout.root

    def __repr__(self) -> str:
        return f"CodaDataset({str(self.root)!r})"

    def refresh(self) -> None:
        """Forget cached listings and per-sequence files."""
        self._cache.clear()

    def _cached(self, kind: str, seq: str, load: Any) -> Any:
        key = (kind, seq)
        if key not in self._cache:
            self._cache[key] = load()
        return self._cache[key]

    # ---- listing ---------------------------------------------------------------------------

    def sequences(self) -> list[str]:
        """Sequences that have both an image folder and a sweep folder, in CODa order ("2" < "10")."""

        def subdirs(d: Path) -> set[str]:
            if not d.is_dir():
                return set()
            with os.scandir(d) as entries:
                return {e.name for e in entries if e.is_dir() and not e.name.startswith(".")}

        both = subdirs(self.root / "2d_rect" / self.layout.camera) & subdirs(self.root / "3d_raw" / self.layout.lidar)
        return sorted(both, key=_seq_sort_key)

    def _scan_names(self, folder: Path, pattern: re.Pattern[str]) -> dict[int, Path]:
        found: dict[int, Path] = {}
        with os.scandir(folder) as entries:
            for entry in entries:
                m = pattern.match(entry.name)
                if not m:
                    continue
                frame = int(m.group(1))
                if frame in found:
                    raise CodaFormatError(f"two files for frame {frame}: {found[frame]} and {entry.path}")
                found[frame] = Path(entry.path)
        return found

    def _index(self, seq: str) -> dict[int, tuple[Path, Path]]:
        def load() -> dict[int, tuple[Path, Path]]:
            img_dir, scan_dir = self.layout.image_dir(seq), self.layout.scan_dir(seq)
            for d in (img_dir, scan_dir):
                if not d.is_dir():
                    raise FileNotFoundError(f"sequence {seq!r}: folder not found: {d}")
            images = self._scan_names(img_dir, self.layout.image_pattern(seq))
            scans = self._scan_names(scan_dir, self.layout.scan_pattern(seq))
            unpaired = sorted(set(images) ^ set(scans))
            if unpaired:
                logger.warning(
                    "sequence %r: %d frame(s) have an image or a sweep but not both, skipped (first: %s)",
                    seq,
                    len(unpaired),
                    unpaired[:5],
                )
            return {f: (images[f], scans[f]) for f in sorted(set(images) & set(scans))}

        return self._cached("index", seq, load)

    def frames(self, seq: str) -> list[int]:
        """Sorted frame numbers of ``seq`` that have both an image and a sweep.

        Raises:
            FileNotFoundError: the sequence's image or sweep folder is missing.
            CodaFormatError: two files claim the same frame (e.g. ``_7.jpg`` and ``_7.png``).
        """
        return list(self._index(seq))

    def unpaired_frames(self, seq: str) -> dict[int, str]:
        """Frames of ``seq`` that have only one of their two files: ``{frame: "image" | "sweep"}`` (the one missing)."""
        images = self._scan_names(self.layout.image_dir(seq), self.layout.image_pattern(seq))
        scans = self._scan_names(self.layout.scan_dir(seq), self.layout.scan_pattern(seq))
        return {f: ("sweep" if f in images else "image") for f in sorted(set(images) ^ set(scans))}

    def index(self) -> list[tuple[str, int]]:
        """Every (sequence, frame) of the dataset, in iteration order."""
        return [(seq, f) for seq in self.sequences() for f in self.frames(seq)]

    def _paths(self, seq: str, frame: int) -> tuple[Path, Path]:
        index = self._index(seq)
        if frame not in index:
            raise FileNotFoundError(
                f"frame {frame} of sequence {seq!r} not found: need {self.layout.image(seq, frame, 'jpg|png')} "
                f"and {self.layout.scan(seq, frame)}"
            )
        return index[frame]

    # ---- per-sequence files ----------------------------------------------------------------

    def calibration(self, seq: str) -> Calibration:
        """The sequence's camera calibration (see :func:`read_calibration`)."""
        return self._cached("calib", seq, lambda: read_calibration(self.layout.intrinsics(seq), self.layout.extrinsics(seq)))

    def poses_path(self, seq: str) -> Path:
        """The pose file read for ``seq``: ``poses/dense_global`` if it exists, else ``poses/dense``."""
        glob = self.layout.poses(seq, "dense_global")
        return glob if glob.is_file() else self.layout.poses(seq, "dense")

    def poses(self, seq: str) -> Trajectory:
        """LiDAR → world poses, row i = frame i (see :func:`read_poses`).

        Raises:
            FileNotFoundError: neither ``poses/dense_global/{seq}.txt`` nor ``poses/dense/{seq}.txt`` exists.
        """

        def load() -> Trajectory:
            path = self.poses_path(seq)
            if not path.is_file():
                raise FileNotFoundError(
                    f"pose file not found: {self.layout.poses(seq, 'dense')} (nor {self.layout.poses(seq, 'dense_global')})"
                )
            return read_poses(path)

        return self._cached("poses", seq, load)

    def timestamps(self, seq: str) -> np.ndarray | None:
        """(T,) frame times from ``timestamps/{seq}.txt``, or ``None`` if the file does not exist."""
        path = self.layout.timestamps(seq)
        return self._cached("ts", seq, lambda: read_timestamps(path) if path.is_file() else None)

    def meta(self, seq: str) -> dict[str, Any]:
        """The ``meta/{seq}.json`` object, or ``{}`` if the file does not exist."""

        def load() -> dict[str, Any]:
            path = self.layout.meta(seq)
            if not path.is_file():
                return {}
            try:
                obj = json.loads(path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as e:
                raise CodaFormatError(f"{path}: not valid JSON: {e}") from e
            if not isinstance(obj, dict):
                raise CodaFormatError(f"{path}: expected a JSON object, got {type(obj).__name__}")
            return obj

        return dict(self._cached("meta", seq, load))

    def gps(self, seq: str) -> tuple[np.ndarray, list[GpsFix]] | None:
        """(K,) times and K fixes from ``gps/{seq}.txt``, or ``None`` if the file does not exist."""
        path = self.layout.gps(seq)
        return self._cached("gps", seq, lambda: read_gps(path) if path.is_file() else None)

    def expected_points_per_sweep(self, seq: str) -> int | None:
        """Slots per sweep used to check ``seq``'s scans: the constructor's value, else the metadata's."""
        if self.points_per_sweep is not None:
            return self.points_per_sweep
        pps = self.meta(seq).get("points_per_sweep")
        if pps is None:
            return None
        if isinstance(pps, bool) or not isinstance(pps, int) or pps < 1:
            raise CodaFormatError(f"{self.layout.meta(seq)}: points_per_sweep must be a positive integer, got {pps!r}")
        return pps

    # ---- per-frame files -------------------------------------------------------------------

    def image(self, seq: str, frame: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of a frame."""
        import cv2  # local: only images need OpenCV

        path = self._paths(seq, frame)[0]
        buf = np.fromfile(path, dtype=np.uint8)
        if buf.size == 0:  # OpenCV asserts on an empty buffer instead of returning None
            raise CodaFormatError(f"{path}: the image file is empty (0 bytes)")
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if img is None:
            raise CodaFormatError(f"{path}: OpenCV could not decode the image")
        return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))

    def scan(self, seq: str, frame: int, *, raw: bool = False) -> np.ndarray:
        """A frame's sweep: (N, 4) float32 valid returns, or with ``raw=True`` the (P, C) slots."""
        path = self._paths(seq, frame)[1]
        return read_scan(path, points_per_sweep=self.expected_points_per_sweep(seq), columns=self.scan_columns, raw=raw)

    def frame_time(self, seq: str, frame: int) -> float:
        """A frame's time: ``timestamps/{seq}.txt`` row ``frame`` if that file exists, else the pose row's."""
        ts = self.timestamps(seq)
        if ts is None:
            traj = self.poses(seq)
            return float(traj.timestamps_s[self._pose_row(seq, frame, len(traj))])
        if frame >= len(ts):
            raise CodaFormatError(f"{self.layout.timestamps(seq)}: {len(ts)} rows, frame {frame} needs row {frame}")
        return float(ts[frame])

    def _pose_row(self, seq: str, frame: int, n: int) -> int:
        if frame >= n:
            raise CodaFormatError(f"{self.poses_path(seq)}: {n} pose rows, frame {frame} needs row {frame}")
        return frame

    def frame(self, seq: str, frame: int) -> SensorFrame:
        """Assemble one frame: image, valid LiDAR returns, calibration, pose row ``frame`` and GPS fix.

        Raises:
            FileNotFoundError: the frame's image or sweep, the calibration or the poses are missing.
            CodaFormatError: a malformed file, an image whose size differs from the calibration,
                or a pose table too short for ``frame``.
        """
        image_path, _ = self._paths(seq, frame)
        calib = self.calibration(seq)
        image = self.image(seq, frame)
        if image.shape[:2] != (calib.height_px, calib.width_px):
            raise CodaFormatError(
                f"{image_path}: image is {image.shape[1]}×{image.shape[0]} px but "
                f"{self.layout.intrinsics(seq)} says {calib.width_px}×{calib.height_px}"
            )
        points = self.scan(seq, frame)
        traj = self.poses(seq)
        T = traj.T_world_body[self._pose_row(seq, frame, len(traj))].copy()
        t = self.frame_time(seq, frame)
        return SensorFrame(
            sequence=seq,
            frame=frame,
            timestamp_s=t,
            image_rgb=image,
            points_lidar=points,
            calib=calib,
            T_world_lidar=T,
            gps=self._gps_at(seq, t),
        )

    def _gps_at(self, seq: str, t: float) -> GpsFix | None:
        gps = self.gps(seq)
        if gps is None or len(gps[0]) == 0:
            return None
        ts, fixes = gps
        i = int(np.searchsorted(ts, t))
        best = min((j for j in (i - 1, i) if 0 <= j < len(ts)), key=lambda j: abs(ts[j] - t))
        return fixes[best] if abs(ts[best] - t) <= self.gps_tolerance_s else None

    def __iter__(self) -> Iterator[SensorFrame]:
        """Every frame, sequence by sequence, in frame order."""
        for seq in self.sequences():
            for f in self.frames(seq):
                yield self.frame(seq, f)
