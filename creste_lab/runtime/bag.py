"""ROS1 / ROS2 bags as a frame source (read) and from a sequence (write), through ``rosbags`` (an extra).

Topics (:class:`BagTopics`, all configurable): a camera image (``sensor_msgs/Image`` in ``rgb8``/``bgr8``,
or ``sensor_msgs/CompressedImage``), its ``sensor_msgs/CameraInfo`` (intrinsics ``K``, rectification
``R``, image size), a ``sensor_msgs/PointCloud2`` sweep (float32 ``x, y, z`` and optional ``intensity``),
``tf2_msgs/TFMessage`` on ``/tf_static`` with the camera ← LiDAR transform, optionally
``nav_msgs/Odometry`` (the LiDAR pose in the world) and ``sensor_msgs/NavSatFix``.

Pairing follows the CREStE runtime node (reference §7.2), by **header stamps only**: an image and a
sweep make a frame when their stamps differ by at most ``max_skew_s``; an image with no sweep that close
is a dropped LiDAR message and comes out as :class:`~creste_lab.runtime.sources.Skipped`. The default is
50 ms, half the 10 Hz period, not the node's 100 ms: at 10 Hz the node pairs an image whose sweep was
dropped with the *neighbouring* sweep, 100 ms away. Receive times only order the messages: a sweep is
published ~100 ms after its stamp, so an image waits until the LiDAR, odometry and GPS streams have
passed its stamp (the nearest sweep, pose and fix are then known), or until an image stamped
``max_wait_s`` later arrives — a bounded wait, so a stream that stops or runs on another clock never
holds images until the bag ends. Within the image and the LiDAR topic, a stamp that is not after the
previous one (a driver that never sets ``header.stamp``) is skipped with a warning rather than paired
with whatever sweep comes first; a difference of the topics' receive latencies above
:data:`CLOCK_OFFSET_WARN_S` is warned about as a clock offset.

A bag that cannot be opened, or whose calibration is invalid, raises :class:`BagError`. A message that
cannot be decoded or holds invalid values — a short image, a cloud field outside its point, a zero
quaternion — is skipped with a warning naming its topic and time (an image as a ``Skipped`` item); a
NavSatFix without a fix (status < 0, NaN latitude/longitude) gives the frames near it no fix; a bag that
ends mid-stream yields a ``Skipped`` item and the frames it holds. :class:`BagStats` counts all of it,
with the pairing statistics (``creste-lab run --source bag`` puts them in ``report.json``).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from creste_lab.geometry import se3_inverse
from creste_lab.runtime.sources import Skipped, SourceItem
from creste_lab.types import Calibration, GpsFix, SensorFrame

__all__ = ["BagError", "BagTopics", "BagStats", "write_bag", "bag_frames", "quat_to_matrix", "matrix_to_quat"]

log = logging.getLogger(__name__)


class BagError(ValueError):
    """A bag that cannot be read, or lacks what the runtime needs."""


@dataclass(frozen=True)
class BagTopics:
    """Topic names of the bag."""

    image: str = "/camera/image_raw"
    camera_info: str = "/camera/camera_info"
    points: str = "/ouster/points"
    tf_static: str = "/tf_static"
    odometry: str = "/odom"
    gps: str = "/gps/fix"
    camera_frame: str = "camera"
    """``frame_id`` of the camera in the images and the transform."""
    lidar_frame: str = "lidar"
    """``frame_id`` of the LiDAR in the clouds and the transform."""


def _require_rosbags():
    try:
        import rosbags  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("ROS bag support needs the 'rosbags' package: pip install 'creste-lab[ros]'") from e


def quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """3×3 rotation of a unit quaternion in ROS order (x, y, z, w)."""
    n = x * x + y * y + z * z + w * w
    if not n > 0:
        raise BagError("quaternion of zero norm in a transform")
    s = 2.0 / n
    return np.array([[1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
                     [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
                     [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)]])  # fmt: skip


def matrix_to_quat(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a 3×3 rotation (Shepperd's method).

    Example:
        >>> np.allclose(quat_to_matrix(*matrix_to_quat(np.diag([1.0, -1.0, -1.0]))), np.diag([1.0, -1.0, -1.0]))
        True
    """
    R = np.asarray(R, np.float64)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = np.zeros(3)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        w = (R[k, j] - R[j, k]) / s
        x, y, z = q
    return float(x), float(y), float(z), float(w)


def _typestore(ros: str):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros == "ros1" else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


def write_bag(frames: Iterable[SensorFrame], path: str | Path, *, ros: str = "ros2", topics: BagTopics = BagTopics(),
              compressed: bool = False, drop_lidar: Iterable[int] = (), time_offset_s: float = 1.0e9) -> Path:  # fmt: skip
    """Write frames into a ROS1 (``.bag`` file) or ROS2 (folder) bag — the same topics :func:`bag_frames` reads.

    Args:
        frames: the frames (one calibration: the first frame's is written to ``camera_info`` and ``/tf_static``).
        path: ``*.bag`` file (ROS1) or a folder that must not exist yet (ROS2).
        ros: ``"ros1"`` or ``"ros2"``.
        topics: topic names.
        compressed: images as JPEG ``CompressedImage`` instead of raw ``rgb8``.
        drop_lidar: frame indices whose sweep is left out (to test dropped messages).
        time_offset_s: added to the frames' timestamps (ROS time is seconds since 1970).

    Returns:
        The bag path.
    """
    _require_rosbags()
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2

    if ros not in ("ros1", "ros2"):
        raise ValueError(f"write_bag: ros must be 'ros1' or 'ros2', got {ros!r}")
    ts = _typestore(ros)
    path = Path(path)
    drop = set(int(i) for i in drop_lidar)
    header = _header_maker(ts.types)
    ser = ts.serialize_ros1 if ros == "ros1" else ts.serialize_cdr
    writer = Writer1(path) if ros == "ros1" else Writer2(path, version=9)
    with writer:
        conns: dict[str, Any] = {}  # topic → connection
        for k, fr in enumerate(frames):
            t = fr.timestamp_s + time_offset_s
            ns = int(round(t * 1e9))
            messages = _frame_messages(ts.types, ros, header, topics, k, fr, t, compressed, fr.frame in drop)
            for topic, msgtype, msg in messages:
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
                writer.write(conns[topic], ns, ser(msg, msgtype))
    return path


def _ros_time(T: Mapping[str, Any], t_s: float) -> Any:
    """``builtin_interfaces/Time`` of ``t_s`` seconds (nanoseconds rounded, a full second carried over)."""
    sec = int(np.floor(t_s))
    nsec = int(round((t_s - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)


def _header_maker(T: Mapping[str, Any]) -> Callable[..., Any]:
    """A ``header(t_s, frame_id, seq=0)`` builder of ``std_msgs/Header`` (``seq`` only where it exists: ROS1)."""
    Header = T["std_msgs/msg/Header"]
    has_seq = "seq" in Header.__dataclass_fields__  # ROS1 headers carry a sequence number

    def header(t_s: float, frame_id: str, seq: int = 0) -> Any:
        return Header(stamp=_ros_time(T, t_s), frame_id=frame_id, **({"seq": seq} if has_seq else {}))

    return header


def _frame_messages(T: Mapping[str, Any], ros: str, header: Callable[..., Any], topics: BagTopics, k: int,
                    fr: SensorFrame, t: float, compressed: bool, drop_sweep: bool) -> Iterator[tuple[str, str, Any]]:
    """``(topic, msgtype, message)`` of the k-th frame at ROS time ``t``, in the order :func:`write_bag` writes them."""
    cam, lidar = topics.camera_frame, topics.lidar_frame
    if k == 0:
        yield topics.tf_static, "tf2_msgs/msg/TFMessage", _tf_static_message(T, header(t, cam), fr.calib, topics)
    yield topics.camera_info, "sensor_msgs/msg/CameraInfo", _camera_info_message(T, ros, header(t, cam, k), fr.calib)
    yield (topics.image, *_image_message(T, header(t, cam, k), fr.image_rgb, compressed))
    if not drop_sweep:
        yield topics.points, "sensor_msgs/msg/PointCloud2", _cloud_message(T, header(t, lidar, k), fr.points_lidar)
    yield topics.odometry, "nav_msgs/msg/Odometry", _odometry_message(T, header(t, "world", k), fr.T_world_lidar, lidar)
    if fr.gps is not None:
        yield topics.gps, "sensor_msgs/msg/NavSatFix", _navsat_message(T, header(t, "gps", k), fr.gps)


def _tf_static_message(T: Mapping[str, Any], hdr: Any, calib: Calibration, topics: BagTopics) -> Any:
    """``tf2_msgs/TFMessage`` holding the camera ← LiDAR transform of ``calib``."""
    Tcl = calib.T_cam_lidar
    qx, qy, qz, qw = matrix_to_quat(Tcl[:3, :3])
    tf = T["geometry_msgs/msg/TransformStamped"](
        header=hdr, child_frame_id=topics.lidar_frame,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=float(Tcl[0, 3]), y=float(Tcl[1, 3]), z=float(Tcl[2, 3])),
            rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)))  # fmt: skip
    return T["tf2_msgs/msg/TFMessage"](transforms=[tf])


def _camera_info_message(T: Mapping[str, Any], ros: str, hdr: Any, c: Calibration) -> Any:
    """``sensor_msgs/CameraInfo`` of a calibration (its matrices are ``D K R P`` in ROS1, ``d k r p`` in ROS2)."""
    P = np.hstack([c.K, np.zeros((3, 1))])
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    kw = dict(header=hdr, height=c.height_px, width=c.width_px, distortion_model="plumb_bob", binning_x=0, binning_y=0,
              roi=roi)  # fmt: skip
    if ros == "ros1":
        kw.update(D=np.asarray(c.distortion, np.float64), K=c.K.ravel(), R=c.R_rect.ravel(), P=P.ravel())
    else:
        kw.update(d=np.asarray(c.distortion, np.float64), k=c.K.ravel(), r=c.R_rect.ravel(), p=P.ravel())
    return T["sensor_msgs/msg/CameraInfo"](**kw)


def _image_message(T: Mapping[str, Any], hdr: Any, image_rgb: np.ndarray, compressed: bool) -> tuple[str, Any]:
    """``(msgtype, message)`` of an image: JPEG ``sensor_msgs/CompressedImage``, or raw ``rgb8`` ``Image``."""
    if compressed:
        import cv2

        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image_rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 95])
        img_t = "sensor_msgs/msg/CompressedImage"
        return img_t, T[img_t](header=hdr, format="rgb8; jpeg compressed bgr8", data=buf.ravel())
    img_t = "sensor_msgs/msg/Image"
    h, w = image_rgb.shape[:2]
    return img_t, T[img_t](header=hdr, height=h, width=w, encoding="rgb8", is_bigendian=0, step=3 * w,
                           data=np.ascontiguousarray(image_rgb).ravel())  # fmt: skip


def _cloud_message(T: Mapping[str, Any], hdr: Any, points_lidar: np.ndarray) -> Any:
    """``sensor_msgs/PointCloud2`` of the sweep as float32 ``x, y, z, intensity`` (16 bytes a point, one row)."""
    PF = T["sensor_msgs/msg/PointField"]
    fields = [PF(name=n, offset=4 * i, datatype=PF.FLOAT32, count=1) for i, n in enumerate(("x", "y", "z", "intensity"))]
    pts = np.ascontiguousarray(points_lidar, np.float32)
    return T["sensor_msgs/msg/PointCloud2"](header=hdr, height=1, width=len(pts), fields=fields, is_bigendian=False,
                                            point_step=16, row_step=16 * len(pts), data=pts.view(np.uint8).ravel(),
                                            is_dense=True)  # fmt: skip


def _odometry_message(T: Mapping[str, Any], hdr: Any, Tw: np.ndarray, child_frame_id: str) -> Any:
    """``nav_msgs/Odometry`` of the LiDAR pose ``Tw`` in the world (zero twist, zero covariances)."""
    qx, qy, qz, qw = matrix_to_quat(Tw[:3, :3])
    position = T["geometry_msgs/msg/Point"](x=float(Tw[0, 3]), y=float(Tw[1, 3]), z=float(Tw[2, 3]))
    orientation = T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)
    pose = T["geometry_msgs/msg/PoseWithCovariance"](
        pose=T["geometry_msgs/msg/Pose"](position=position, orientation=orientation), covariance=np.zeros(36))
    zero3 = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    twist = T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3),
                                                       covariance=np.zeros(36))  # fmt: skip
    return T["nav_msgs/msg/Odometry"](header=hdr, child_frame_id=child_frame_id, pose=pose, twist=twist)


def _navsat_message(T: Mapping[str, Any], hdr: Any, g: GpsFix) -> Any:
    """``sensor_msgs/NavSatFix`` of a fix (status FIX, service GPS, diagonal covariance σ², σ², (2σ)²)."""
    st = T["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
    cov = np.diag([g.sigma_m**2, g.sigma_m**2, (2 * g.sigma_m) ** 2]).ravel()
    nf_t = "sensor_msgs/msg/NavSatFix"
    return T[nf_t](header=hdr, status=st, latitude=g.lat_deg, longitude=g.lon_deg, altitude=g.alt_m,
                   position_covariance=cov, position_covariance_type=2)  # fmt: skip


# ---- reading ------------------------------------------------------------------------------


def _stamp_ns(msg) -> int:
    st = msg.header.stamp
    return int(st.sec) * 1_000_000_000 + int(getattr(st, "nanosec", getattr(st, "nsec", 0)))


def _get(msg, *names):
    for n in names:
        if hasattr(msg, n):
            return getattr(msg, n)
    raise AttributeError(names[0])


def _calibration(info, tf_msg, topics: BagTopics) -> Calibration:
    K = np.asarray(_get(info, "k", "K"), np.float64).reshape(3, 3)
    R = np.asarray(_get(info, "r", "R"), np.float64).reshape(3, 3)
    if not np.any(R):
        R = np.eye(3)
    T = None
    for tr in tf_msg.transforms:
        parent, child = tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/")
        q, p = tr.transform.rotation, tr.transform.translation
        M = np.eye(4)
        M[:3, :3] = quat_to_matrix(q.x, q.y, q.z, q.w)
        M[:3, 3] = (p.x, p.y, p.z)
        if (parent, child) == (topics.camera_frame, topics.lidar_frame):
            T = M
        elif (parent, child) == (topics.lidar_frame, topics.camera_frame):
            T = se3_inverse(M)
    if T is None:
        raise BagError(f"{topics.tf_static}: no transform between {topics.camera_frame!r} and {topics.lidar_frame!r}")
    return Calibration(K, int(info.width), int(info.height), T, R, np.asarray(_get(info, "d", "D"), np.float64)[:5] if len(_get(info, "d", "D")) else np.zeros(5))


def _image(msg) -> np.ndarray:
    if hasattr(msg, "format"):  # CompressedImage
        import cv2

        buf = np.asarray(msg.data, np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None  # OpenCV asserts on an empty buffer
        if img is None:
            raise BagError(f"CompressedImage: could not decode the image ({buf.size} bytes)")
        return np.ascontiguousarray(img[..., ::-1])
    enc = msg.encoding.lower()
    if enc not in ("rgb8", "bgr8"):
        raise BagError(f"Image: encoding {msg.encoding!r} is not supported (rgb8, bgr8, or a CompressedImage)")
    h, w, step, n = int(msg.height), int(msg.width), int(msg.step), len(msg.data)
    if step < 3 * w or n != h * step:
        raise BagError(f"Image: {n} bytes of data for height {h} × step {step} (width {w}, {enc}): a short or malformed message")
    a = np.asarray(msg.data, np.uint8).reshape(h, step)[:, : 3 * w].reshape(h, w, 3)
    return (a if enc == "rgb8" else a[..., ::-1]).copy()  # a writable copy, not a view of the message buffer


def _points(msg) -> np.ndarray:
    names = {f.name: f for f in msg.fields}
    for axis in ("x", "y", "z"):
        if axis not in names or names[axis].datatype != 7:
            raise BagError(f"PointCloud2: field {axis!r} missing or not float32")
    step, n = int(msg.point_step), int(msg.width) * int(msg.height)
    used = [c for c in ("x", "y", "z", "intensity") if c in names]
    for c in used:
        if not 0 <= names[c].offset <= step - 4:
            raise BagError(f"PointCloud2: field {c!r} at offset {names[c].offset} does not fit a {step}-byte point")
    if len(msg.data) < n * step:
        raise BagError(f"PointCloud2: {len(msg.data)} bytes of data for {n} points of {step} bytes: a short or malformed message")
    raw = np.asarray(msg.data, np.uint8)[: n * step].reshape(n, step)
    cols = [raw[:, names[c].offset : names[c].offset + 4].copy().view(np.float32)[:, 0] for c in ("x", "y", "z")]
    inten = raw[:, names["intensity"].offset : names["intensity"].offset + 4].copy().view(np.float32)[:, 0] if "intensity" in names else np.zeros(n, np.float32)
    pts = np.stack([*cols, inten], 1).astype(np.float32)
    return pts[np.isfinite(pts).all(1) & (np.abs(pts[:, :3]).sum(1) > 0)]


def _pose(msg) -> np.ndarray:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    if not np.isfinite([p.x, p.y, p.z, q.x, q.y, q.z, q.w]).all():
        raise BagError("Odometry: NaN or inf in the pose")
    pose = np.eye(4)
    pose[:3, :3] = quat_to_matrix(q.x, q.y, q.z, q.w)
    pose[:3, 3] = (p.x, p.y, p.z)
    return pose


def _fix(msg) -> GpsFix | None:
    """The fix of a NavSatFix, or ``None`` for "no fix" (status < 0, or NaN latitude/longitude as drivers report it)."""
    lat, lon = float(msg.latitude), float(msg.longitude)
    if int(msg.status.status) < 0 or not (np.isfinite(lat) and np.isfinite(lon)):
        return None
    var = float(msg.position_covariance[0])
    if not np.isfinite(var):
        raise BagError(f"NavSatFix: position covariance {var} is not finite")
    try:
        return GpsFix(lat, lon, float(msg.altitude), float(np.sqrt(max(var, 0.0))))
    except ValueError as e:
        raise BagError(f"NavSatFix: {e}") from e


CLOCK_OFFSET_WARN_S = 0.5
"""Difference of the image and LiDAR topics' receive latencies (receive time − header stamp) above which
:func:`bag_frames` warns of a clock offset between the sensors (a sweep is published ~0.1 s after its stamp)."""

_MAX_BUFFER = 64
"""Most images waiting for their sweep, and most sweeps / poses / fixes kept for pairing."""

_CLOCK_CHECK_AFTER = 20
"""Images after which the clock-offset check first runs (again at the end of the bag)."""


@dataclass
class BagStats:
    """What :func:`bag_frames` read and how it paired, filled while the bag is read (pass one in to see it)."""

    images: int = 0
    """Image messages read (decodable or not)."""
    sweeps: int = 0
    """Sweeps decoded."""
    paired: int = 0
    """Images paired with a sweep within ``max_skew_s``."""
    unpaired: int = 0
    """Images with no sweep within ``max_skew_s`` (dropped LiDAR messages, or a clock offset)."""
    skipped_messages: dict[str, int] = field(default_factory=dict)
    """Messages skipped as undecodable or invalid, per topic (such images also come out as ``Skipped`` items)."""
    no_fix: int = 0
    """NavSatFix messages without a fix (status < 0 or NaN latitude/longitude)."""
    out_of_order: dict[str, int] = field(default_factory=dict)
    """Image / sweep messages skipped because their header stamp is not after the topic's previous one."""
    max_pending_images: int = 0
    """Most images that waited for their sweep at once."""
    clock_offset_ms: float | None = None
    """LiDAR header stamps minus image header stamps of data received together (median), ms; ``None`` until known."""
    warnings: list[str] = field(default_factory=list)
    """The warnings logged about the bag."""
    _skew_ns: list[int] = field(default_factory=list, repr=False)
    _latency_ns: dict[str, deque] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict:
        """JSON-serialisable summary (medians and maxima in ms)."""
        sk = np.asarray(self._skew_ns, np.float64) / 1e6
        return {"images": self.images, "sweeps": self.sweeps, "paired": self.paired, "unpaired": self.unpaired,
                "median_skew_ms": float(np.median(sk)) if sk.size else None, "max_skew_ms": float(sk.max()) if sk.size else None,
                "receive_latency_ms": {t: float(np.median(v)) / 1e6 for t, v in self._latency_ns.items()},
                "clock_offset_ms": self.clock_offset_ms, "skipped_messages": dict(self.skipped_messages), "no_fix": self.no_fix,
                "out_of_order": dict(self.out_of_order), "max_pending_images": self.max_pending_images, "warnings": list(self.warnings)}  # fmt: skip

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        log.warning("%s", text)

    def _count(self, topic: str) -> None:
        self.skipped_messages[topic] = self.skipped_messages.get(topic, 0) + 1

    def _skip(self, path: Path, topic: str, t_ns: int, why: str) -> None:
        self._count(topic)
        log.warning("%s: %s message at %.3f s: %s; skipped", path, topic, t_ns * 1e-9, why)

    def _check_clock(self, path: Path, topics: BagTopics) -> None:
        lat = self._latency_ns
        if topics.image not in lat or topics.points not in lat:
            return
        off_ns = float(np.median(lat[topics.image]) - np.median(lat[topics.points]))
        first = self.clock_offset_ms is None or abs(self.clock_offset_ms) <= CLOCK_OFFSET_WARN_S * 1e3
        self.clock_offset_ms = off_ns / 1e6
        if first and abs(off_ns) > CLOCK_OFFSET_WARN_S * 1e9:
            self._warn(f"{path}: the header stamps of {topics.points} are {abs(off_ns) / 1e6:.0f} ms "
                       f"{'behind' if off_ns < 0 else 'ahead of'} those of {topics.image}, judged by the receive times: a clock "
                       "offset between the sensors? Images pair with sweeps by header stamp, so pairs are missing or wrong; "
                       "synchronise the clocks (PTP / chrony) or restamp the bag")  # fmt: skip


def bag_frames(path: str | Path, *, topics: BagTopics = BagTopics(), max_skew_s: float = 0.05, max_wait_s: float = 1.0,
               sequence: str | None = None, calibration: Calibration | None = None,
               stats: BagStats | None = None) -> Iterator[SourceItem]:  # fmt: skip
    """Frames of a ROS1/ROS2 bag (module docstring): :class:`SensorFrame` or :class:`Skipped`, in image order.

    Args:
        path: a ``.bag`` file or a ROS2 bag folder.
        topics: topic names.
        max_skew_s: largest image–sweep header-stamp difference of a frame (module docstring).
        max_wait_s: an image waits for its sweep (and pose, fix) until an image stamped this much later arrives.
        sequence: sequence name of the frames (default: the bag's stem).
        calibration: use this instead of ``camera_info`` + ``/tf_static``.
        stats: filled with the pairing statistics, skipped messages and warnings while reading.

    Raises:
        BagError: the bag cannot be opened, has no image/point topic, or its calibration is invalid.
    """
    _require_rosbags()
    from rosbags.highlevel import AnyReader

    path = Path(path)
    seq = sequence or path.stem.replace("/", "_") or "bag"
    try:
        reader = AnyReader([path])
        reader.open()
    except Exception as e:
        raise BagError(f"{path}: cannot open as a ROS1/ROS2 bag ({type(e).__name__}: {e})") from e
    try:
        by_topic = {c.topic: c for c in reader.connections}
        for need in (topics.image, topics.points):
            if need not in by_topic:
                raise BagError(f"{path}: topic {need!r} not in the bag (has {sorted(by_topic)})")
        if calibration is None and (topics.camera_info not in by_topic or topics.tf_static not in by_topic):
            raise BagError(f"{path}: need {topics.camera_info!r} and {topics.tf_static!r} for the calibration, or pass calibration=")
        pairing = _Pairing(path, seq, topics, max_skew_s, max_wait_s, calibration, BagStats() if stats is None else stats, set(by_topic))
        yield from pairing.read(reader)
    finally:
        reader.close()


class _Pairing:
    """One read of a bag: the buffers that pair each image with its sweep, pose and fix by header stamp."""

    def __init__(self, path: Path, seq: str, topics: BagTopics, skew_s: float, wait_s: float, calib: Calibration | None,
                 stats: BagStats, present: set[str]) -> None:  # fmt: skip
        self.path, self.seq, self.topics, self.calib, self.stats = path, seq, topics, calib, stats
        self.skew_s, self.skew_ns, self.wait_ns = skew_s, int(round(skew_s * 1e9)), int(round(wait_s * 1e9))
        self.waits = [t for t in (topics.points, topics.odometry, topics.gps) if t in present]  # streams an image waits for
        self.mark: dict[str, int] = {}  # newest header stamp per topic
        self.info = self.tf = None
        self.clouds: deque = deque(maxlen=_MAX_BUFFER)  # (stamp, points), increasing stamps
        self.poses: deque = deque(maxlen=_MAX_BUFFER)  # (stamp, T_world_lidar)
        self.fixes: deque = deque(maxlen=_MAX_BUFFER)  # (stamp, GpsFix | None)
        self.pending: deque = deque()  # (index, stamp, image), increasing stamps
        self.n_img = 0

    def read(self, reader) -> Iterator[SourceItem]:
        """Every item of the bag, resolving images as soon as the streams they wait for have passed their stamp."""
        t = self.topics
        conns = [c for c in reader.connections if c.topic in {t.image, t.points, t.camera_info, t.tf_static, t.odometry, t.gps}]
        messages, count = iter(reader.messages(connections=conns)), 0
        while True:
            try:
                conn, t_ns, raw = next(messages)
            except StopIteration:
                break
            except Exception as e:  # a truncated or corrupt bag body (rosbags raises several types)
                why = f"{self.path}: bag ended unexpectedly after {count} messages ({type(e).__name__}: {e})"
                yield Skipped(self.seq, self.n_img, float("nan"), why)
                break
            count += 1
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as e:  # a corrupt record: rosbags raises several types
                yield from self._undecodable(conn.topic, int(t_ns), f"cannot decode ({type(e).__name__}: {e})")
                continue
            yield from self._message(conn.topic, msg, int(t_ns))
            yield from self._ready(final=False)
        yield from self._ready(final=True)
        self._summary()

    def _undecodable(self, topic: str, t_ns: int, why: str) -> Iterator[SourceItem]:
        if topic == self.topics.image:  # a Skipped item, which the runner logs
            self.stats.images += 1
            self.stats._count(topic)
            yield Skipped(self.seq, self.n_img, t_ns * 1e-9, f"{topic} message at {t_ns * 1e-9:.3f} s (receive time): {why}")
            self.n_img += 1
        else:
            self.stats._skip(self.path, topic, t_ns, f"{why} (receive time)")

    def _message(self, topic: str, msg, t_ns: int) -> Iterator[SourceItem]:
        t, st = self.topics, self.stats
        if topic == t.camera_info:
            self.info = msg
            return
        if topic == t.tf_static:
            self.tf = msg
            return
        stamp = _stamp_ns(msg)
        st._latency_ns.setdefault(topic, deque(maxlen=256)).append(t_ns - stamp)
        if topic in (t.image, t.points) and topic in self.mark and stamp <= self.mark[topic]:
            yield from self._out_of_order(topic, stamp)
            return
        self.mark[topic] = max(stamp, self.mark.get(topic, stamp))
        try:
            if topic == t.image:
                k = self.n_img
                self.n_img += 1
                st.images += 1
                try:
                    self.pending.append((k, stamp, _image(msg)))
                except (BagError, ValueError) as e:
                    st._count(topic)
                    yield Skipped(self.seq, k, stamp * 1e-9, f"{topic} message at {stamp * 1e-9:.3f} s: {e}")
                st.max_pending_images = max(st.max_pending_images, len(self.pending))
                if st.images == _CLOCK_CHECK_AFTER:
                    st._check_clock(self.path, t)
            elif topic == t.points:
                self.clouds.append((stamp, _points(msg)))
                st.sweeps += 1
            elif topic == t.odometry:
                self.poses.append((stamp, _pose(msg)))
            elif topic == t.gps:
                fix = _fix(msg)
                st.no_fix += fix is None
                self.fixes.append((stamp, fix))
        except (BagError, ValueError) as e:  # BagError is a ValueError; numpy raises ValueError on malformed buffers
            st._skip(self.path, topic, stamp, str(e))

    def _out_of_order(self, topic: str, stamp: int) -> Iterator[SourceItem]:
        st = self.stats
        if topic not in st.out_of_order:
            st._warn(f"{self.path}: {topic} header stamps do not increase (a stamp of {stamp * 1e-9:.3f} s after "
                     f"{self.mark[topic] * 1e-9:.3f} s): such messages are skipped; does the driver set header.stamp?")  # fmt: skip
        st.out_of_order[topic] = st.out_of_order.get(topic, 0) + 1
        if topic == self.topics.image:
            st.images += 1
            yield Skipped(self.seq, self.n_img, stamp * 1e-9, f"{topic}: header stamp {stamp * 1e-9:.3f} s is not after the previous "
                          f"image's {self.mark[topic] * 1e-9:.3f} s (stamps not set by the driver?)")  # fmt: skip
            self.n_img += 1

    def _ready(self, final: bool) -> Iterator[SourceItem]:
        """Resolve the waiting images whose streams have passed their stamp (all of them at the end of the bag)."""
        while self.pending:
            k, stamp, img = self.pending[0]
            late = self.mark.get(self.topics.image, stamp) - stamp >= self.wait_ns or len(self.pending) > _MAX_BUFFER
            if not (final or late) and any(self.mark.get(w, stamp - 1) < stamp for w in self.waits):
                return
            self.pending.popleft()
            yield self._resolve(k, stamp, img)
            lo = (self.pending[0][1] if self.pending else stamp) - self.skew_ns  # later images cannot use older sweeps
            while self.clouds and self.clouds[0][0] < lo:
                self.clouds.popleft()

    def _resolve(self, k: int, stamp: int, img: np.ndarray) -> SourceItem:
        st, t_s = self.stats, stamp * 1e-9
        cloud = _nearest(self.clouds, stamp)
        if cloud is None or abs(cloud[0] - stamp) > self.skew_ns:
            st.unpaired += 1
            near = "" if cloud is None else f"; nearest sweep {abs(cloud[0] - stamp) * 1e-6:.0f} ms away"
            return Skipped(self.seq, k, t_s, f"no LiDAR sweep within {self.skew_s * 1e3:.0f} ms of the image (dropped LiDAR message{near})")
        st.paired += 1
        st._skew_ns.append(abs(cloud[0] - stamp))
        if self.calib is None:
            if self.info is None or self.tf is None:
                return Skipped(self.seq, k, t_s, f"no {self.topics.camera_info} / {self.topics.tf_static} before this image")
            try:
                self.calib = _calibration(self.info, self.tf, self.topics)
            except (BagError, ValueError) as e:
                raise BagError(f"{self.path}: bad calibration in {self.topics.camera_info} / {self.topics.tf_static}: {e}") from e
        pose, fix = _nearest(self.poses, stamp), _nearest(self.fixes, stamp)
        try:
            return SensorFrame(self.seq, k, t_s, img, cloud[1], self.calib, np.eye(4) if pose is None else pose[1].copy(),
                               None if fix is None else fix[1])  # fmt: skip
        except ValueError as e:
            return Skipped(self.seq, k, t_s, f"{type(e).__name__}: {e}")

    def _summary(self) -> None:
        st = self.stats
        st._check_clock(self.path, self.topics)
        if st.images and st.unpaired > st.images / 2:
            st._warn(f"{self.path}: {st.unpaired} of {st.images} images had no {self.topics.points} sweep within "
                     f"{self.skew_s * 1e3:.0f} ms of their header stamp")  # fmt: skip
        log.info("%s: %d images, %d sweeps, %d paired, %d unpaired, skipped messages %s", self.path, st.images, st.sweeps,
                 st.paired, st.unpaired, st.skipped_messages or "none")  # fmt: skip


def _nearest(buf: deque, stamp: int):
    """The ``(stamp, value)`` entry of ``buf`` nearest ``stamp`` (the earlier one on a tie), or ``None``."""
    return min(buf, key=lambda e: abs(e[0] - stamp)) if buf else None
