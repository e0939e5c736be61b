"""Bags as real streams deliver them: corrupt messages, no GPS fix, bad odometry, latency, clock offsets, equal stamps.

Each bag is the sample written by :func:`write_bag` (every message received at its header stamp) and then
copied message by message by :func:`_rewrite`, which edits messages and delays their receive time.
"""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
from creste_lab.runtime import CrestePipeline, Skipped, coda_frames, run_stream
from creste_lab.runtime.bag import BagStats, BagTopics, _typestore, bag_frames, write_bag
from creste_lab.types import SensorFrame

TOPICS = BagTopics()
N = 10


@pytest.fixture(scope="module")
def frames():
    return list(coda_frames(sample_root(), frames=range(20)))


@pytest.fixture(scope="module")
def base_bag(frames, tmp_path_factory):
    return write_bag(frames[:N], tmp_path_factory.mktemp("bags") / "base")


def _rewrite(src, dst, *, edit=None, delay_s=None):
    """Copy a ROS2 bag: ``edit(topic, k, msg)`` may change the k-th message of a topic in place or return raw bytes to
    write instead; ``delay_s[topic]`` is added to that topic's receive times (messages are written in the new order)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Writer

    ts = _typestore("ros2")
    out, seen = [], {}
    with AnyReader([src]) as r:
        for c, t, raw in r.messages():
            k = seen[c.topic] = seen.get(c.topic, -1) + 1
            msg = r.deserialize(raw, c.msgtype)
            got = edit(c.topic, k, msg) if edit else None
            data = got if isinstance(got, bytes) else ts.serialize_cdr(msg, c.msgtype)
            out.append((t + int(round((delay_s or {}).get(c.topic, 0.0) * 1e9)), c.topic, c.msgtype, data))
    out.sort(key=lambda m: m[0])  # stable: equal receive times keep their order
    with Writer(dst, version=9) as w:
        conns = {}
        for t, topic, msgtype, data in out:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], t, data)
    return dst


def _shift(msg, dt_s: float) -> None:
    ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec + int(round(dt_s * 1e9))
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)


def _kinds(items) -> str:
    return "".join("F" if isinstance(i, SensorFrame) else "S" for i in items)


# ---- undecodable records --------------------------------------------------------------------


def test_undecodable_messages_are_skipped_and_the_bag_goes_on(base_bag, frames, tmp_path, caplog):
    """A short image, a cloud with a bad field offset, a garbage odometry record: each skipped, frames 2-9 kept."""

    def edit(topic, k, msg):
        if topic == TOPICS.image and k == 1:
            msg.data = msg.data[:100]
        elif topic == TOPICS.points and k == 4:
            msg.fields[0].offset = 1000
        elif topic == TOPICS.odometry and k == 6:
            return b"\x00\x01\x02"
        return None

    bag = _rewrite(base_bag, tmp_path / "bad", edit=edit)
    stats = BagStats()
    with caplog.at_level(logging.WARNING, logger="creste_lab.runtime.bag"):
        items = list(bag_frames(bag, sequence=SAMPLE_SEQUENCE, stats=stats))
    assert _kinds(items) == "FSFFSFFFFF"
    assert [i.frame for i in items] == list(range(N))
    assert TOPICS.image in items[1].reason and "1000000000.100" in items[1].reason
    assert "no LiDAR sweep" in items[4].reason
    for k in (0, 2, 3, 5, 9):
        np.testing.assert_array_equal(items[k].points_lidar, frames[k].points_lidar)
    assert stats.skipped_messages == {TOPICS.image: 1, TOPICS.points: 1, TOPICS.odometry: 1}
    logged = " ".join(r.getMessage() for r in caplog.records)
    assert f"{TOPICS.points} message at 1000000000.400" in logged and f"{TOPICS.odometry} message at 1000000000.600" in logged


def test_gps_without_fix_is_no_fix(base_bag, tmp_path):
    """NaN latitude/longitude (a driver's 'no fix'): that message gives no fix, it is counted, the bag goes on."""

    def edit(topic, k, msg):
        if topic == TOPICS.gps and k in (3, 6):
            msg.latitude = msg.longitude = float("nan")
            msg.status.status = -1 if k == 3 else 0  # STATUS_NO_FIX, or a NaN fix the status does not admit
        return None

    stats = BagStats()
    items = list(bag_frames(_rewrite(base_bag, tmp_path / "gps", edit=edit), stats=stats))
    assert _kinds(items) == "F" * N
    assert [i.gps is None for i in items] == [k in (3, 6) for k in range(N)]
    assert stats.no_fix == 2 and not stats.skipped_messages


def test_zero_quaternion_odometry_is_skipped(base_bag, frames, tmp_path, caplog):
    def edit(topic, k, msg):
        if topic == TOPICS.odometry and k == 2:
            q = msg.pose.pose.orientation
            q.x = q.y = q.z = q.w = 0.0
        return None

    stats = BagStats()
    with caplog.at_level(logging.WARNING, logger="creste_lab.runtime.bag"):
        items = list(bag_frames(_rewrite(base_bag, tmp_path / "odom", edit=edit), stats=stats))
    assert _kinds(items) == "F" * N
    assert stats.skipped_messages == {TOPICS.odometry: 1}
    np.testing.assert_allclose(items[3].T_world_lidar, frames[3].T_world_lidar, atol=1e-9)
    near = [np.abs(items[2].T_world_lidar - frames[j].T_world_lidar).max() for j in (1, 3)]
    assert min(near) < 1e-9  # frame 2 takes the nearest valid pose
    assert any(TOPICS.odometry in r.getMessage() and "1000000000.200" in r.getMessage() and "quaternion" in r.getMessage()
               for r in caplog.records)  # fmt: skip


# ---- pairing by header stamps -----------------------------------------------------------------


@pytest.mark.parametrize("sweep_delay_s", [0.1, 0.35])
def test_sweeps_received_after_their_stamp_pair(base_bag, frames, tmp_path, sweep_delay_s):
    """Realistic latency (sweeps published 100-350 ms after their stamp, images 20 ms): every frame pairs."""
    bag = _rewrite(base_bag, tmp_path / "late", delay_s={TOPICS.points: sweep_delay_s, TOPICS.image: 0.02, TOPICS.gps: 0.05})
    stats = BagStats()
    items = list(bag_frames(bag, stats=stats))
    assert _kinds(items) == "F" * N
    for k in range(N):
        np.testing.assert_array_equal(items[k].points_lidar, frames[k].points_lidar)
        assert items[k].timestamp_s == pytest.approx(frames[k].timestamp_s + 1e9)
    d = stats.to_dict()
    assert d["images"] == d["paired"] == N and d["unpaired"] == 0 and d["max_skew_ms"] < 1e-3
    assert d["receive_latency_ms"][TOPICS.points] == pytest.approx(sweep_delay_s * 1e3, abs=1.0)
    assert not stats.warnings


def test_latency_with_a_dropped_sweep(frames, tmp_path):
    base = write_bag(frames[:N], tmp_path / "drop", drop_lidar=[2, 9])
    items = list(bag_frames(_rewrite(base, tmp_path / "late", delay_s={TOPICS.points: 0.1})))
    assert _kinds(items) == "FFSFFFFFFS"
    assert "dropped LiDAR" in items[2].reason


def test_clock_offset_warns_and_buffers_stay_bounded(frames, tmp_path, caplog):
    """LiDAR stamps from a clock 5 s behind: no pairs, a clear warning, images released as the stream goes on."""
    n = 20
    base = write_bag(frames[:n], tmp_path / "base20")

    def edit(topic, k, msg):
        if topic == TOPICS.points:
            _shift(msg, -5.0)
        return None

    stats = BagStats()
    with caplog.at_level(logging.WARNING, logger="creste_lab.runtime.bag"):
        items = list(bag_frames(_rewrite(base, tmp_path / "offset", edit=edit), stats=stats))
    assert _kinds(items) == "S" * n
    assert stats.max_pending_images <= 12  # about max_wait_s of images, not the whole bag
    assert stats.to_dict()["clock_offset_ms"] == pytest.approx(-5000, abs=5)
    assert all("no LiDAR sweep" in i.reason for i in items)
    assert any("clock" in w and TOPICS.points in w for w in stats.warnings)
    assert any("clock" in r.getMessage() for r in caplog.records)


def test_clock_offset_of_whole_periods_is_not_silent(base_bag, tmp_path):
    """An 800 ms offset pairs images with sweeps eight frames away: the stamps look fine, the warning says why not."""

    def edit(topic, k, msg):
        if topic == TOPICS.points:
            _shift(msg, 0.8)
        return None

    stats = BagStats()
    items = list(bag_frames(_rewrite(base_bag, tmp_path / "offset", edit=edit), stats=stats))
    assert _kinds(items) == "S" * 8 + "FF"  # images 8, 9 took sweeps 0, 1
    assert any("800 ms ahead of" in w for w in stats.warnings)


def test_equal_header_stamps_are_not_paired_silently(base_bag, frames, tmp_path, caplog):
    """Every message stamped alike (a driver that never sets header.stamp): one frame, the rest skipped with why."""

    def edit(topic, k, msg):
        if topic in (TOPICS.image, TOPICS.points):
            msg.header.stamp.sec, msg.header.stamp.nanosec = 1_000_000_000, 0
        return None

    stats = BagStats()
    with caplog.at_level(logging.WARNING, logger="creste_lab.runtime.bag"):
        items = list(bag_frames(_rewrite(base_bag, tmp_path / "equal", edit=edit), stats=stats))
    assert _kinds(items) == "F" + "S" * (N - 1)
    np.testing.assert_array_equal(items[0].points_lidar, frames[0].points_lidar)
    assert all("header stamp" in i.reason for i in items[1:])
    assert stats.out_of_order == {TOPICS.image: N - 1, TOPICS.points: N - 1}
    assert any("header stamp" in r.getMessage() for r in caplog.records)


def test_pairing_statistics_in_the_run_report(exports, base_bag, tmp_path):
    pipe = CrestePipeline.from_exports(*exports)
    stats = BagStats()
    rep = run_stream(bag_frames(base_bag, stats=stats), pipe, tmp_path, progress=False, source_stats=stats.to_dict)
    report = json.loads((tmp_path / "report.json").read_text())
    assert rep.processed == N and report["source"]["paired"] == N and report["source"]["images"] == N
    json.dumps(stats.to_dict(), allow_nan=False)  # plain JSON


def test_skipped_items_carry_the_image_stamp(base_bag, tmp_path):
    def edit(topic, k, msg):
        if topic == TOPICS.image and k == 3:
            msg.encoding = "mono16"
        return None

    items = list(bag_frames(_rewrite(base_bag, tmp_path / "enc", edit=edit)))
    assert isinstance(items[3], Skipped) and items[3].timestamp_s == pytest.approx(1e9 + 0.3)
