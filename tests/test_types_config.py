"""Artefact validation and presets."""

import dataclasses
import json
import math

import numpy as np
import pytest

from creste_lab.config import LidarConfig, PipelineConfig, RigConfig, fast_mode, get_preset
from creste_lab.geometry import intrinsics_from_fov, rot_z, se3
from creste_lab.presets import PRESET_NAMES, PresetConfig, preset_config
from creste_lab.types import Calibration, GpsFix, SensorFrame, Trajectory, check_array


def calib(w=16, h=8):
    return Calibration(intrinsics_from_fov(w, h, 90.0), w, h, np.eye(4))


class TestCalibration:
    def test_scaled_to_feature_grid(self):
        c = Calibration(intrinsics_from_fov(612, 512, 110.0), 612, 512, np.eye(4)).scaled(0.25)
        assert (c.width_px, c.height_px) == (153, 128)
        assert c.K[0, 2] == pytest.approx(76.5) and c.P.shape == (3, 4)

    def test_exceptions(self):
        with pytest.raises(ValueError, match="Calibration.K: expected shape"):
            Calibration(np.eye(2), 4, 4, np.eye(4))
        bad = np.eye(4)
        bad[0, 0] = 2.0
        with pytest.raises(ValueError, match="T_cam_lidar: not a rigid"):
            Calibration(intrinsics_from_fov(4, 4, 90.0), 4, 4, bad)


class TestSensorFrame:
    def test_smoke(self):
        f = SensorFrame("s0", 3, 0.3, np.zeros((8, 16, 3), np.uint8), np.zeros((5, 4), np.float32), calib(), np.eye(4))
        assert f.frame == 3

    @pytest.mark.parametrize(
        "kw, msg",
        [
            ({"image_rgb": np.zeros((8, 15, 3), np.uint8)}, "image_rgb: expected shape"),
            ({"image_rgb": np.zeros((8, 16, 3), np.float32)}, "image_rgb: expected dtype"),
            ({"points_lidar": np.zeros((5, 3), np.float32)}, "points_lidar: expected shape"),
            ({"points_lidar": np.full((2, 4), np.nan, np.float32)}, "NaN"),
            ({"sequence": "a/b"}, "without '/'"),
            ({"frame": -1}, "frame must be"),
        ],
    )
    def test_exceptions(self, kw, msg):
        args = dict(sequence="s0", frame=0, timestamp_s=0.0, image_rgb=np.zeros((8, 16, 3), np.uint8),
                    points_lidar=np.zeros((5, 4), np.float32), calib=calib(), T_world_lidar=np.eye(4))  # fmt: skip
        args.update(kw)
        with pytest.raises((ValueError, TypeError), match=msg):
            SensorFrame(**args)


class TestTrajectory:
    def test_window_clamps_and_relative(self):
        T = np.stack([se3(rot_z(0.1 * k), (k, 0.0, 0.0)) for k in range(5)])
        tr = Trajectory(np.arange(5) * 0.1, T)
        w = tr.window(3, 4)
        assert len(w) == 4 and np.allclose(w.xyz_m[:, 0], [3, 4, 4, 4])
        assert np.all(np.diff(w.timestamps_s) > 0)
        rel = tr.relative_to(2)
        assert np.allclose(rel[2], np.eye(4)) and tr.length_m() == pytest.approx(4.0)

    def test_exceptions(self):
        with pytest.raises(ValueError, match="strictly increasing"):
            Trajectory(np.array([0.0, 0.0]), np.stack([np.eye(4)] * 2))
        with pytest.raises(ValueError, match="T_world_body: expected shape"):
            Trajectory(np.array([0.0, 1.0]), np.stack([np.eye(4)] * 3))


def test_gps_fix_range():
    with pytest.raises(ValueError, match="out of range"):
        GpsFix(95.0, 0.0, 0.0, 1.0)


def test_check_array_names_the_field():
    with pytest.raises(ValueError, match=r"foo: expected shape \(N, 3\), got \(2, 2\)"):
        check_array(np.zeros((2, 2)), "foo", (None, 3))


class TestPresets:
    def test_paper_and_lab(self):
        p, lab = get_preset("paper"), get_preset("lab")
        assert (p.camera.height_px, p.camera.width_px, p.lidar.beams) == (512, 612, 128)
        assert p.bev.grid.shape == (256, 256) and lab.bev.grid.shape == (128, 128)
        assert p.bev.grid.x_max_m == lab.bev.grid.x_max_m == 12.8  # same extent

    def test_round_trip_through_json(self):
        for cfg in (get_preset(n) for n in PRESET_NAMES):
            assert PipelineConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg

    def test_unknown(self):
        with pytest.raises(ValueError, match="valid presets"):
            get_preset("huge")
        with pytest.raises(ValueError, match="unknown fields"):
            PipelineConfig.from_dict({"camera": {"fov": 1}})

    def test_fast_mode(self, monkeypatch):
        monkeypatch.setenv("CRESTE_LAB_FAST", "0")
        assert not fast_mode()
        monkeypatch.setenv("CRESTE_LAB_FAST", "1")
        assert fast_mode()


def test_rectification_is_folded_into_the_projection_transform():
    R = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    c = Calibration(intrinsics_from_fov(16, 8, 90.0), 16, 8, se3(rot_z(0.2), (1.0, 0.0, 0.0)), R_rect=R)
    p = np.array([0.3, -0.2, 2.0, 1.0])
    assert np.allclose(c.T_rect_lidar @ p, np.r_[R @ (c.T_cam_lidar @ p)[:3], 1.0])
    assert np.allclose(Calibration(c.K, 16, 8, c.T_cam_lidar).T_rect_lidar, c.T_cam_lidar)


class TestPresetTree:
    """One configuration tree per preset: every stage's settings come from it, and its derived fields agree."""

    def test_every_stage_reads_its_branch(self):
        from creste_lab.encoder.config import encoder_config
        from creste_lab.labels.pipeline import label_config
        from creste_lab.reward.config import get_reward_preset

        for name in PRESET_NAMES:
            tree = preset_config(name)
            assert get_preset(name) is tree.pipeline
            assert label_config(name) is tree.labels and label_config(tree.pipeline) is tree.labels
            assert encoder_config(name) is tree.encoder and encoder_config(tree) is tree.encoder
            assert get_reward_preset(name, quick=False) is tree.reward
            assert encoder_config(name, "rgb").variant == "rgb" and encoder_config(name, "rgb").rgbd == tree.encoder.rgbd

    def test_derived_fields_come_from_the_labels(self):
        for name, (pca, stride) in {"paper": (128, 4), "lab": (64, 4)}.items():
            tree = preset_config(name)
            assert (tree.labels.pca_components, tree.labels.feature_downsample) == (pca, stride)
            assert (tree.encoder.rgbd.teacher_channels, tree.encoder.rgbd.feature_downsample) == (pca, stride)

    def test_a_tree_that_breaks_a_derived_field_fails_naming_it(self):
        lab = preset_config("lab")
        labels = dataclasses.replace(lab.labels, pca_components=32)
        with pytest.raises(ValueError, match=r"teacher_channels = labels.pca_components \(got 64 and 32\)"):
            lab.replace(labels=labels)
        with pytest.raises(ValueError, match="different presets"):
            lab.replace(reward=preset_config("paper").reward)

    def test_round_trip_through_json(self):
        for name in PRESET_NAMES:
            tree = preset_config(name)
            assert PresetConfig.from_dict(json.loads(json.dumps(tree.to_dict()))) == tree

    def test_unknown_preset(self):
        with pytest.raises(ValueError, match=r"unknown preset 'huge'; valid presets: \['lab', 'paper'\]"):
            preset_config("huge")


def test_lidar_ground_near_m_follows_the_rig():
    """Where the lowest beam meets flat ground: h / tan(down angle); 0 when no beam points down."""
    cfg = PipelineConfig(rig=RigConfig(lidar_height_m=1.0), lidar=LidarConfig(vfov_min_deg=-45.0, vfov_max_deg=10.0))
    assert cfg.lidar_ground_near_m == pytest.approx(1.0)
    flat = dataclasses.replace(cfg, lidar=LidarConfig(vfov_min_deg=0.0, vfov_max_deg=10.0))
    assert flat.lidar_ground_near_m == 0.0
    assert PipelineConfig().lidar_ground_near_m == pytest.approx(0.75 / math.tan(math.radians(22.5)))
