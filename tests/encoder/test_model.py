"""Trunk weights, the 4-channel stem, heads, the BEV backbone, losses, targets and export."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from creste_lab.config import get_preset
from creste_lab.encoder.bev import BevBackbone
from creste_lab.encoder.config import BevBackboneConfig, EncoderConfig, encoder_config
from creste_lab.encoder.efficientnet import efficientnet, lite0_weights_path, load_trunk_weights, preprocess_rgb
from creste_lab.encoder.export import export_encoder, load_exported
from creste_lab.encoder.losses import depth_ce_loss, elevation_loss, sample_instance_pixels, supcon_loss
from creste_lab.encoder.model import CresteEncoder
from creste_lab.encoder.rgbd import InputError, RgbdEncoder
from creste_lab.encoder.splat import DepthBins

from .conftest import tiny_calibration, tiny_encoder_config, tiny_pipeline

lite0 = pytest.mark.skipif(not __import__("creste_lab.encoder.rgbd", fromlist=["x"]).lite0_available(), reason="Lite0 wheel not installed")


class TestTrunk:
    @lite0
    def test_loaded_weights_match_the_file(self):
        net = load_trunk_weights(efficientnet("lite0"))
        sd = torch.load(lite0_weights_path(), map_location="cpu", weights_only=True)
        own = net.state_dict()
        assert set(own) == set(sd)
        for k, v in sd.items():
            assert torch.equal(own[k], v), k
        assert sum(p.numel() for p in net.parameters()) == 4_652_008

    @lite0
    def test_four_channel_stem_reproduces_rgb_when_depth_is_zero(self):
        rgb_net = load_trunk_weights(efficientnet("lite0")).eval()
        rgbd_net = load_trunk_weights(efficientnet("lite0", in_channels=4)).eval()
        with torch.no_grad():
            rgbd_net._conv_stem.weight[:, 3].normal_()  # any depth filter: zero depth contributes nothing
        x = preprocess_rgb(torch.rand(1, 3, 64, 80, generator=torch.Generator().manual_seed(0)))
        a = rgb_net.endpoints(x)
        b = rgbd_net.endpoints(torch.cat([x, torch.zeros_like(x[:, :1])], 1))
        for ea, eb in zip(a, b):
            # equal up to fp32 summation order (3- vs 4-channel convolution kernels); fp64 convs are too slow here
            torch.testing.assert_close(ea, eb, rtol=1e-4, atol=1e-4)
        # …and a nonzero depth changes the output
        c = rgbd_net.endpoints(torch.cat([x, torch.ones_like(x[:, :1])], 1))
        assert not torch.allclose(c[-1], a[-1])

    def test_b0_architecture_for_user_weights(self, tmp_path):
        b0 = efficientnet("b0")
        assert sum(p.numel() for p in b0.parameters()) == 5_288_548  # the published B0 size
        torch.save(b0.state_dict(), tmp_path / "b0.pth")
        other = load_trunk_weights(efficientnet("b0", in_channels=4), tmp_path / "b0.pth")
        assert torch.equal(other._conv_stem.weight[:, :3], b0._conv_stem.weight)
        with pytest.raises(ValueError, match="only Lite0"):
            load_trunk_weights(efficientnet("b0"))
        with pytest.raises(ValueError, match="variant"):
            efficientnet("b7")

    def test_endpoint_strides(self):
        e = efficientnet("lite0").endpoints(torch.zeros(1, 3, 64, 80))
        assert [t.shape[1:] for t in e] == [(16, 32, 40), (24, 16, 20), (40, 8, 10), (112, 4, 5), (320, 2, 3)]


class TestRgbdEncoder:
    def test_shapes_heads_and_signed_semantic_output(self):
        torch.manual_seed(0)
        cfg = tiny_encoder_config()
        enc = RgbdEncoder(cfg, 64, 80)
        out = enc(torch.rand(2, 3, 64, 80), torch.rand(2, 1, 64, 80) * 5)
        assert out.features.shape == (2, 16, 16, 20) and out.depth_logits.shape == (2, 128, 16, 20)
        torch.testing.assert_close(out.depth_probs.sum(1), torch.ones(2, 16, 20))
        b = cfg.rgbd.depth_bins
        assert (out.depth_m >= b.centres()[0] - 1e-5).all() and (out.depth_m <= b.centres()[-1] + 1e-5).all()
        assert out.semantic.shape == (2, 8, 16, 20) and (out.semantic < 0).any()  # no output activation
        assert (out.depth_logits < 0).any()  # no ReLU on the logits

    def test_odd_sizes_are_cropped_to_the_feature_grid(self):
        enc = RgbdEncoder(tiny_encoder_config(), 66, 82)
        assert enc(torch.rand(1, 3, 66, 82), torch.zeros(1, 1, 66, 82)).features.shape[-2:] == (16, 20)

    def test_exception(self):
        enc = RgbdEncoder(tiny_encoder_config(), 64, 80)
        with pytest.raises(InputError, match="64x80"):
            enc(torch.rand(1, 3, 60, 80), torch.zeros(1, 1, 60, 80))
        d = torch.zeros(1, 1, 64, 80)
        d[0, 0, 3, 3] = float("nan")
        with pytest.raises(InputError, match="NaN"):
            enc(torch.rand(1, 3, 64, 80), d)
        with pytest.raises(InputError, match="float"):
            enc(torch.zeros(1, 3, 64, 80, dtype=torch.uint8), torch.zeros(1, 1, 64, 80))


class TestBevBackbone:
    @pytest.mark.parametrize("loss,ch", [("ce", 2), ("supcon", 5)])
    def test_shapes(self, loss, ch):
        net = BevBackbone(8, BevBackboneConfig(widths=(8, 16, 16), decoder_channels=16, static_dim=6, dynamic_loss=loss, dynamic_dim=5))
        out = net(torch.rand(2, 8, 32, 32))
        assert out.static.shape == (2, 6, 32, 32) and out.dynamic.shape == (2, ch, 32, 32) and out.elevation.shape == (2, 2, 32, 32)
        assert out.y_bev.shape == (2, 6 + ch + 2, 32, 32)

    def test_full_model_both_splat_modes(self):
        p2p = torch.tensor(__import__("creste_lab.encoder.model", fromlist=["x"]).feature_p2p(tiny_calibration())).float()[None]
        for mode in ("soft", "distribution"):
            cfg = tiny_encoder_config()
            cfg = dataclasses.replace(cfg, splat=dataclasses.replace(cfg.splat, mode=mode))
            torch.manual_seed(0)
            m = CresteEncoder(cfg, tiny_pipeline()).eval()
            out = m(torch.rand(1, 3, 64, 80), torch.zeros(1, 1, 64, 80), p2p)
            assert out.y_bev.shape == (1, 8 + 2 + 2, 32, 32)
            assert out.bev_features.abs().sum() > 0  # something lands in the grid


class TestLosses:
    def test_supcon_prefers_separated_embeddings(self):
        labels = torch.tensor([[1, 1, 2, 2], [3, 3, 0, 0]]).view(1, 2, 4)
        good = torch.zeros(1, 3, 2, 4)
        good[0, 0, 0, :2] = 1
        good[0, 1, 0, 2:] = 1
        good[0, 2, 1, :] = 1
        bad = torch.ones(1, 3, 2, 4)
        g = torch.Generator().manual_seed(0)
        assert supcon_loss(good, labels, temperature=0.1, generator=g) < supcon_loss(bad, labels, temperature=0.1, generator=g)
        # instances of different batch elements are negatives: same id in two scenes does not attract
        assert supcon_loss(torch.zeros(2, 3, 2, 2), torch.zeros(2, 2, 2, dtype=torch.long)) == 0  # nothing valid

    def test_sampling_caps_pixels_per_instance_at_the_median(self):
        lab = torch.tensor([1] * 10 + [2] * 3 + [3] * 4 + [0] * 5)
        idx = sample_instance_pixels(lab, 1000, torch.Generator().manual_seed(0))
        assert torch.bincount(lab[idx]).tolist() == [0, 4, 3, 4]

    def test_depth_ce_ignores_invalid_and_elevation_uses_height(self):
        bins = DepthBins(0.3, 25.6, 8)
        logits = torch.zeros(1, 8, 1, 2, requires_grad=True)
        assert depth_ce_loss(logits, torch.tensor([[[0.0, 100.0]]]), bins) == 0  # no valid pixel
        pred = torch.tensor([[[[1.0]], [[0.5]]]])
        lab = torch.tensor([[[[1.0]], [[1.5]]]])  # min 1.0, max 1.5 → height 0.5
        assert elevation_loss(pred, lab) == 0
        assert elevation_loss(pred, torch.full_like(lab, float("inf"))) == 0


class TestTargetsAndExport:
    def test_ground_truth_source_on_the_sample_sequence(self):
        from creste_lab.data.samples import sample_root
        from creste_lab.encoder.targets import GroundTruthLabels, MissingLabelError

        src = GroundTruthLabels(sample_root(), get_preset("lab"), teacher_channels=8)
        s = src.load("0", 10)
        assert s.rgb.shape == (3, 256, 306) and s.depth_label_m.shape == (64, 76) and s.teacher.shape == (8, 64, 76)
        assert 0.02 < (s.depth_m > 0).float().mean() < 0.5 and (s.depth_label_m > 0).float().mean() > 0.5
        assert s.static_bev.unique().numel() > 3 and torch.isfinite(s.elevation).any()
        # the top channel stops where the label set's elevation does (z < 2 m above the LiDAR)
        import inspect

        from creste_lab.encoder.targets import ELEVATION_TOP_M
        from creste_lab.labels.bev import elevation_map

        assert ELEVATION_TOP_M == inspect.signature(elevation_map).parameters["z_max_m"].default
        assert s.dynamic_mask.shape == (64, 76) and s.dynamic_mask.dtype == torch.bool
        top = s.elevation[1][torch.isfinite(s.elevation[1])]
        assert float(top.max()) <= ELEVATION_TOP_M and (s.elevation[1] >= s.elevation[0]).all()
        # the sparse LiDAR depth agrees with the true camera depth where both exist
        from creste_lab.data.groundtruth import load_ground_truth

        true = torch.from_numpy(load_ground_truth(sample_root(), "0").frame(10)["camera_depth_mm"].astype(np.float32) / 1000)
        m = (s.depth_m[0] > 0) & (true > 0)
        assert ((s.depth_m[0][m] - true[m]).abs() / true[m]).median() < 0.05
        with pytest.raises(MissingLabelError):
            GroundTruthLabels(sample_root(), get_preset("lab"), teacher_channels=8).load("nope", 0)

    def test_export_drops_the_distillation_head_and_records_the_contract(self, tmp_path):
        torch.manual_seed(0)
        m = CresteEncoder(tiny_encoder_config(), tiny_pipeline()).eval()
        export_encoder(m, tiny_pipeline(), tmp_path, tiny_calibration())
        m2, contract = load_exported(tmp_path)
        assert m2.rgbd.semantic_head is None
        assert contract["image"]["height_px"] == 64 and contract["depth"]["units"] == "metres" and contract["image"]["channel_order"] == "RGB"
        assert np.array(contract["p2p"]["matrix"]).shape == (4, 4) and contract["p2p"]["feature_downsample"] == 4
        p2p = torch.tensor(contract["p2p"]["matrix"]).float()[None]
        x, d = torch.rand(1, 3, 64, 80), torch.zeros(1, 1, 64, 80)
        with torch.no_grad():
            torch.testing.assert_close(m2(x, d, p2p).y_bev, m(x, d, p2p).y_bev)

    def test_export_records_the_rig_its_calibration_implies(self, tmp_path, caplog):
        from creste_lab.config import PipelineConfig
        from creste_lab.geometry import rot_x, se3
        from creste_lab.sim.generate import rig_calibration

        def contract_pipeline(name: str) -> PipelineConfig:
            return PipelineConfig.from_dict(json.loads((tmp_path / name / "contract.json").read_text())["pipeline"])

        pc = tiny_pipeline()
        m = CresteEncoder(tiny_encoder_config(), pc).eval()
        export_encoder(m, pc, tmp_path / "low", tiny_calibration())  # the preset's own camera: its rig as it is
        assert contract_pipeline("low").rig == pc.rig
        high_pc = dataclasses.replace(pc, rig=pc.rig.with_camera_height(1.5))
        high_cal = rig_calibration(high_pc)  # a camera generated 1.5 m up, exported with the 0.6 m preset
        export_encoder(m, pc, tmp_path / "high", high_cal)
        high = contract_pipeline("high")
        assert high.rig.camera_offset_m == (0.1, 0.0, 0.75) and high.rig.camera_pitch_deg == pytest.approx(10.0)
        # what a simulator builds from the contract is the camera the encoder was exported with
        np.testing.assert_allclose(rig_calibration(high).T_cam_lidar, high_cal.T_cam_lidar, atol=1e-9)
        rolled = dataclasses.replace(high_cal, T_cam_lidar=high_cal.T_cam_lidar @ se3(rot_x(0.1), (0.0, 0.0, 0.0)))
        with caplog.at_level("WARNING", logger="creste_lab.encoder.export"):
            export_encoder(m, pc, tmp_path / "rolled", rolled)
        assert "not a pitched mount" in caplog.text
        assert contract_pipeline("rolled").rig == pc.rig

    def test_semantic_in_y_bev_appends_the_lifted_head_and_survives_export(self, tmp_path):
        torch.manual_seed(0)
        cfg = dataclasses.replace(tiny_encoder_config(), semantic_in_y_bev=True, semantic_lift="splat")
        assert EncoderConfig.from_dict(cfg.to_dict()) == cfg
        assert EncoderConfig.from_dict({k: v for k, v in cfg.to_dict().items() if k != "semantic_in_y_bev"}) == \
            dataclasses.replace(cfg, semantic_in_y_bev=False)  # configs written before the field read as before
        m = CresteEncoder(cfg, tiny_pipeline()).eval()
        plain = CresteEncoder(dataclasses.replace(cfg, semantic_in_y_bev=False), tiny_pipeline()).eval()
        plain.load_state_dict(m.state_dict())
        export_encoder(m, tiny_pipeline(), tmp_path, tiny_calibration())
        m2, contract = load_exported(tmp_path)
        assert m2.rgbd.semantic_head is not None and contract["outputs"]["y_bev"][-8:] == ["semantic"] * 8
        p2p = torch.tensor(contract["p2p"]["matrix"]).float()[None]
        x, d = torch.rand(1, 3, 64, 80), torch.zeros(1, 1, 64, 80)
        with torch.no_grad():
            y, y0 = m(x, d, p2p).y_bev, plain(x, d, p2p).y_bev
            torch.testing.assert_close(m2(x, d, p2p).y_bev, y)
            out = m.rgbd(x, d)
            torch.testing.assert_close(y[:, : y0.shape[1]], y0)  # the heads' channels are unchanged
            torch.testing.assert_close(y[:, y0.shape[1] :], m.splat_raw(out, out.semantic, p2p, d))
        assert len(contract["outputs"]["y_bev"]) == y.shape[1]
        with pytest.raises(ValueError, match="semantic head"):
            dataclasses.replace(tiny_encoder_config("frozen_teacher"), semantic_in_y_bev=True)

    def test_config_round_trip_and_presets(self):
        for preset in ("lab", "paper"):
            cfg = encoder_config(preset, "rgb")
            assert EncoderConfig.from_dict(cfg.to_dict()) == cfg
        with pytest.raises(ValueError, match="variant"):
            encoder_config("lab", "lidar")
        with pytest.raises(ValueError, match="preset"):
            encoder_config("huge")


def test_label_set_source_reads_the_writer_layout(tmp_path):
    from creste_lab.data.samples import sample_root
    from creste_lab.encoder.targets import LabelSetLabels, MissingLabelError

    pc = get_preset("lab")
    (tmp_path / "0" / "labels").mkdir(parents=True)
    R, C = pc.bev.grid.shape
    arrays = {"depth_sparse_mm": np.zeros((256, 306), np.uint16), "depth_dense_mm": np.full((256, 306), 5000, np.uint16),
              "teacher_pca": np.ones((8, 64, 76), np.float16), "static_bev": np.ones((R, C), np.uint16),
              "dynamic_bev": np.zeros((3, R, C), np.uint16), "elevation": np.zeros((2, R, C), np.float32)}  # fmt: skip
    np.savez(tmp_path / "0" / "labels" / "5.npz", **arrays)
    src = LabelSetLabels(sample_root(), tmp_path, pc, teacher_channels=8, cache=False)  # the file is rewritten below
    assert src.keys() == [("0", 5)]  # keyframes with a label file only
    s = src.load("0", 5)
    assert float(s.depth_label_m.mean()) == pytest.approx(5.0) and s.teacher.dtype == torch.float32
    assert s.dynamic_mask is None  # no dynamic_image in this file
    # the dynamic image mask, sampled at the feature-pixel centres (rows 4i + 2, cols 4j + 2)
    arrays["dynamic_image"] = np.zeros((256, 306), np.uint16)
    arrays["dynamic_image"][10, 6] = 3  # feature pixel (2, 1)
    arrays["dynamic_image"][11, 6] = 3  # not a centre: ignored
    np.savez(tmp_path / "0" / "labels" / "5.npz", **arrays)
    m = src.load("0", 5).dynamic_mask
    assert m.shape == (64, 76) and m.dtype == torch.bool and torch.nonzero(m).tolist() == [[2, 1]]
    # the dynamic BEV target is the label's class channel, max-pool dilated by 0.2 m (3×3 at lab's 0.2 m)
    arrays["dynamic_bev"][1, 40, 50] = 1
    arrays["dynamic_bev"][1, 0, 0] = 2  # a corner cell: the dilation stays inside the grid
    np.savez(tmp_path / "0" / "labels" / "5.npz", **arrays)
    d = src.load("0", 5).dynamic_bev
    want = torch.zeros(R, C, dtype=torch.long)
    want[39:42, 49:52] = 1
    want[0:2, 0:2] = 1
    assert torch.equal(d, want)
    raw = LabelSetLabels(sample_root(), tmp_path, pc, teacher_channels=8, cache=False, dynamic_dilation_m=0.0).load("0", 5).dynamic_bev
    assert int(raw.sum()) == 2
    del arrays["teacher_pca"]
    np.savez(tmp_path / "0" / "labels" / "5.npz", **arrays)
    with pytest.raises(MissingLabelError, match="teacher_pca"):
        src.load("0", 5)
    with pytest.raises(MissingLabelError, match="no label file"):
        src.load("0", 6)
