"""``EncoderConfig.semantic_lift="ground"``: every BEV cell reads the semantic map where its ground point is seen."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from creste_lab.encoder.config import EncoderConfig
from creste_lab.encoder.export import export_encoder, load_exported
from creste_lab.encoder.model import CresteEncoder, feature_p2p
from creste_lab.encoder.splat import ground_sample, ground_sample_reference
from creste_lab.geometry import BevGrid

from .conftest import tiny_calibration, tiny_encoder_config, tiny_pipeline


def _p2p(batch: int = 1) -> torch.Tensor:
    return torch.as_tensor(feature_p2p(tiny_calibration(), 4), dtype=torch.float64)[None].repeat(batch, 1, 1)


def _ground_config() -> EncoderConfig:
    cfg = dataclasses.replace(tiny_encoder_config(), semantic_in_y_bev=True)
    assert cfg.semantic_lift == "ground"  # the default
    return cfg


def test_fast_kernel_matches_the_loop_reference_in_values_and_gradients():
    torch.manual_seed(0)
    grid = BevGrid.centred(12, 12, 2.0)
    feats = torch.randn(2, 3, 16, 20, dtype=torch.float64, requires_grad=True)
    seen_depth = torch.rand(2, 16, 20, dtype=torch.float64) * 15
    for depth in (None, seen_depth):
        fast = ground_sample(feats, _p2p(2), grid, -0.75, depth)
        ref = ground_sample_reference(feats, _p2p(2), grid, -0.75, depth)
        assert (fast != 0).any(dim=1).float().mean() > 0.1  # some cells are seen at all
        torch.testing.assert_close(fast, ref, atol=1e-10, rtol=0)
        w = torch.randn_like(ref)
        (g_fast,) = torch.autograd.grad((fast * w).sum(), feats)
        (g_ref,) = torch.autograd.grad((ref * w).sum(), feats)
        torch.testing.assert_close(g_fast, g_ref, atol=1e-10, rtol=0)


def test_a_cell_reads_the_pixel_its_ground_point_projects_to():
    grid = BevGrid.centred(32, 32, 0.8)
    p2p = _p2p()
    x, y, z = 6.0, -1.2, -0.75  # a ground point 6 m ahead, 1.2 m to the right
    ud, vd, d, _ = np.linalg.inv(p2p[0].numpy()) @ np.array([x, y, z, 1.0])
    u, v = ud / d, vd / d
    feats = torch.zeros(1, 1, 16, 20, dtype=torch.float64)
    feats[0, 0, int(v), int(u)] = 1.0
    out = ground_sample(feats, p2p, grid, z)[0, 0]
    r, c = (int(i) for i in grid.world_to_cell(np.array([x, y])))
    assert out[r, c] > 0.2  # bilinear weight of the marked pixel at the cell's centre
    xy = grid.cell_centres()
    hom = np.c_[xy.reshape(-1, 2), np.full(xy.shape[0] * xy.shape[1], z), np.ones(xy.shape[0] * xy.shape[1])]
    uvd = hom @ np.linalg.inv(p2p[0].numpy()).T
    near = ((uvd[:, 2] > 0) & (np.abs(uvd[:, 0] / uvd[:, 2] - (int(u) + 0.5)) < 1)
            & (np.abs(uvd[:, 1] / uvd[:, 2] - (int(v) + 0.5)) < 1)).reshape(grid.shape)  # fmt: skip
    assert (out.numpy() > 0).sum() > 1 and not (out.numpy() > 0)[~near].any()  # only the pixel's bilinear support
    assert (out[grid.rows // 2 + 1 :] == 0).all()  # the ground behind the robot is never in view


def test_cells_behind_something_nearer_are_left_empty():
    grid = BevGrid.centred(32, 32, 0.8)
    feats = torch.ones(1, 2, 16, 20, dtype=torch.float64)
    seen = ground_sample(feats, _p2p(), grid, -0.75)
    wall = torch.full((1, 16, 20), 3.0, dtype=torch.float64)  # a wall 3 m away across the whole image
    hidden = ground_sample(feats, _p2p(), grid, -0.75, wall, occlusion_ratio=0.7)
    d = torch.linalg.inv(_p2p()[0]).numpy()[2]  # a cell's camera depth is the third row of the inverse
    xy = grid.cell_centres()
    depth = d[0] * xy[..., 0] + d[1] * xy[..., 1] + d[2] * -0.75 + d[3]
    on = seen[0, 0].numpy() > 0
    assert on.sum() > 20
    np.testing.assert_array_equal(hidden[0, 0].numpy() > 0, on & (3.0 >= 0.7 * depth))


def test_ground_sample_rejects_mismatched_inputs():
    grid = BevGrid.centred(8, 8, 1.0)
    feats = torch.zeros(1, 2, 16, 20)
    with pytest.raises(ValueError, match="p2p"):
        ground_sample(feats, torch.eye(4)[None].repeat(2, 1, 1), grid, -0.75)
    with pytest.raises(ValueError, match="ground_z_m"):
        ground_sample(feats, torch.eye(4)[None], grid, torch.zeros(1, 4, 4))
    with pytest.raises(ValueError, match="lift_depth_m"):
        ground_sample(feats, torch.eye(4)[None], grid, -0.75, torch.zeros(1, 8, 8))


def test_config_validates_and_reads_older_configs_as_splat():
    with pytest.raises(ValueError, match="semantic_lift"):
        dataclasses.replace(tiny_encoder_config(), semantic_lift="nearest")
    cfg = _ground_config()
    assert EncoderConfig.from_dict(cfg.to_dict()) == cfg
    old = {k: v for k, v in cfg.to_dict().items() if k != "semantic_lift"}
    assert EncoderConfig.from_dict(old).semantic_lift == "splat"


def test_the_model_fills_the_view_with_ground_sampled_channels_and_keeps_the_heads():
    torch.manual_seed(0)
    m = CresteEncoder(_ground_config(), tiny_pipeline()).eval()
    splat = CresteEncoder(dataclasses.replace(_ground_config(), semantic_lift="splat"), tiny_pipeline()).eval()
    splat.load_state_dict(m.state_dict())
    p2p = _p2p().float()
    x, d = torch.rand(1, 3, 64, 80), torch.zeros(1, 1, 64, 80)
    with torch.no_grad():
        y, y_splat = m(x, d, p2p).y_bev, splat(x, d, p2p).y_bev
        out = m.rgbd(x, d)
        depth, _ = m.lift_depth(out, d)
        expected = ground_sample(out.semantic, p2p, m.grid, m.ground_z_m, depth)
    k = m.cfg.rgbd.teacher_channels
    torch.testing.assert_close(y[:, :-k], y_splat[:, :-k])  # the heads do not depend on the semantic lift
    torch.testing.assert_close(y[:, -k:], expected)
    fov = torch.as_tensor(tiny_pipeline().bev.grid.fov_mask(70.0, 0.7, 12.0))
    filled = (y[0, -k:].abs().sum(0) > 0)[fov].float().mean()
    filled_splat = (y_splat[0, -k:].abs().sum(0) > 0)[fov].float().mean()
    assert filled > filled_splat


def test_export_encoder_settings_keeps_the_weights_and_changes_the_lift(tmp_path):
    from creste_lab.encoder.commands import export_encoder_settings

    torch.manual_seed(0)
    cfg = dataclasses.replace(_ground_config(), semantic_lift="splat")
    export_encoder(CresteEncoder(cfg, tiny_pipeline()).eval(), tiny_pipeline(), tmp_path / "a", tiny_calibration())
    out = export_encoder_settings(tmp_path / "a", tmp_path / "b", semantic_lift="ground")
    assert (out / "model.safetensors").read_bytes() == (tmp_path / "a" / "model.safetensors").read_bytes()
    model, _ = load_exported(out)
    assert model.cfg.semantic_lift == "ground"
    a, b = (json.loads((tmp_path / n / "contract.json").read_text()) for n in "ab")
    a["encoder_config"]["semantic_lift"] = "ground"
    assert a == b  # nothing else changed
    with pytest.raises(ValueError, match="export itself"):
        export_encoder_settings(tmp_path / "a", tmp_path / "a")
    export_encoder(CresteEncoder(tiny_encoder_config(), tiny_pipeline()).eval(), tiny_pipeline(), tmp_path / "c",
                   tiny_calibration())  # fmt: skip
    with pytest.raises(ValueError, match="no semantic channels"):
        export_encoder_settings(tmp_path / "c", tmp_path / "d")
    assert not (tmp_path / "d").exists()
