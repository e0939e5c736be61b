"""``SplatConfig.lift_depth="lidar"``: the lift places features at the LiDAR return where a feature pixel has one."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from creste_lab.encoder.config import EncoderConfig, SplatConfig
from creste_lab.encoder.model import CresteEncoder
from creste_lab.encoder.rgbd import InputError
from creste_lab.encoder.splat import DepthBins, anchor_lift_depth, block_nearest_depth, expected_points
from creste_lab.encoder.targets import collate
from creste_lab.encoder.train import compute_losses

from .conftest import SyntheticLabels, tiny_encoder_config, tiny_pipeline


def _lidar_config(variant: str = "rgbd", mode: str = "soft") -> EncoderConfig:
    cfg = tiny_encoder_config(variant)
    return dataclasses.replace(cfg, splat=dataclasses.replace(cfg.splat, lift_depth="lidar", mode=mode))


def test_block_nearest_depth_takes_the_smallest_return_and_ignores_empty_pixels():
    d = torch.zeros(2, 1, 9, 9)  # 9 = two 4-px blocks + one cropped row/column
    d[0, 0, 0, 0], d[0, 0, 3, 3], d[0, 0, 1, 2] = 8.0, 2.5, 4.0  # block (0, 0): nearest 2.5
    d[0, 0, 5, 6] = 11.0  # block (1, 1)
    d[0, 0, 8, 8] = 1.0  # the cropped 9th row / column: belongs to no block
    d[1, 0, 4, 0] = 3.0  # the second batch element, block (1, 0)
    near = block_nearest_depth(d, 4, 2, 2)
    assert near.shape == (2, 2, 2)
    assert near[0].tolist() == [[2.5, 0.0], [0.0, 11.0]]
    assert near[1].tolist() == [[0.0, 0.0], [3.0, 0.0]]


def test_block_nearest_depth_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(B, 1, H, W\)"):
        block_nearest_depth(torch.zeros(1, 8, 8), 4, 2, 2)
    with pytest.raises(ValueError, match="cannot cover"):
        block_nearest_depth(torch.zeros(1, 1, 7, 8), 4, 2, 2)


def test_anchor_keeps_the_prediction_where_there_is_no_return_in_range():
    bins = DepthBins(0.3, 25.6, 16)
    torch.manual_seed(0)
    probs = torch.softmax(torch.randn(1, 16, 2, 3), 1)
    pred = bins.expected_depth(probs)
    lidar = torch.tensor([[[0.0, 5.0, 30.0], [0.2, 12.7, 0.0]]])  # none, in range, too far, too near, in range, none
    depth, p = anchor_lift_depth(pred, probs, lidar, bins)
    anchored = torch.tensor([[[False, True, False], [False, True, False]]])
    assert torch.equal(depth[anchored], lidar[anchored])
    assert torch.equal(depth[~anchored], pred[~anchored])
    b = bins.bin_of(lidar)
    for r, c in [(0, 1), (1, 1)]:
        assert p[0, :, r, c].sum() == 1 and p[0, int(b[0, r, c]), r, c] == 1  # a one-hot on the return's bin
    for r, c in [(0, 0), (0, 2), (1, 0), (1, 2)]:
        assert torch.equal(p[0, :, r, c], probs[0, :, r, c])
    with pytest.raises(ValueError, match="does not match"):
        anchor_lift_depth(pred, probs, lidar[:, :1], bins)


def test_lidar_lift_puts_a_pixel_with_a_return_at_the_return_and_passes_no_gradient_through_it():
    pc = tiny_pipeline()
    torch.manual_seed(0)
    model = CresteEncoder(_lidar_config(mode="distribution"), pc).eval()
    s = SyntheticLabels(n=1).load("s", 0)
    b = collate([s])
    depth_in = torch.zeros_like(b["depth_m"])
    depth_in[0, 0, 21, 42] = 6.0  # feature pixel (5, 10)
    out = model.rgbd(b["rgb"], depth_in)
    depth, probs = model.lift_depth(out, depth_in)
    assert depth[0, 5, 10] == 6.0
    mask = torch.ones_like(depth, dtype=torch.bool)
    mask[0, 5, 10] = False
    assert torch.equal(depth[mask], out.depth_m[mask])
    # the lifted point of that pixel is the return's 3D point
    p2p = b["p2p"]
    pts = expected_points(depth, p2p).reshape(1, *depth.shape[1:], 3)
    hom = torch.tensor([10.5 * 6.0, 5.5 * 6.0, 6.0])
    assert torch.allclose(pts[0, 5, 10], p2p[0, :3, :3] @ hom + p2p[0, :3, 3], atol=1e-5)
    # the lift sends no gradient into the depth head's probabilities of the anchored pixel
    probs_leaf = out.depth_probs.detach().requires_grad_(True)
    lifted = dataclasses.replace(out, depth_probs=probs_leaf)
    bev, _ = model.splat(lifted, out.features.detach(), p2p, depth_in)
    bev.sum().backward()
    g = probs_leaf.grad
    assert g[0, :, 5, 10].abs().max() == 0
    assert g[0].abs().sum() > 0


def test_predicted_and_lidar_lift_agree_without_returns():
    pc = tiny_pipeline()
    torch.manual_seed(0)
    m_pred = CresteEncoder(tiny_encoder_config(), pc).eval()
    m_lidar = CresteEncoder(_lidar_config(), pc).eval()
    m_lidar.load_state_dict(m_pred.state_dict())
    b = collate([SyntheticLabels(n=1).load("s", 0)])
    zero = torch.zeros_like(b["depth_m"])
    with torch.no_grad():
        a = m_pred(b["rgb"], zero, b["p2p"]).bev_features
        c = m_lidar(b["rgb"], zero, b["p2p"]).bev_features
        d = m_lidar(b["rgb"], b["depth_m"], b["p2p"]).bev_features
        e = m_pred(b["rgb"], b["depth_m"], b["p2p"]).bev_features
    assert torch.equal(a, c)
    assert not torch.allclose(d, e)  # with returns the lift moves features


def test_lidar_lift_trains_and_errors_are_clear():
    torch.manual_seed(0)
    cfg = _lidar_config()
    model = CresteEncoder(cfg, tiny_pipeline())
    src = SyntheticLabels(n=2)
    terms = compute_losses(model, collate([src.load("s", i) for i in range(2)]), 2)
    assert torch.isfinite(terms["total"])
    terms["total"].backward()
    assert model.rgbd.depth_head[-1].weight.grad.abs().sum() > 0
    b = collate([src.load("s", 0)])
    with pytest.raises(InputError, match="lift_depth='lidar' needs the sparse depth"):
        model.eval()(b["rgb"], None, b["p2p"])
    with pytest.raises(ValueError, match="lift_depth must be one of"):
        SplatConfig(lift_depth="measured")
    with pytest.raises(ValueError, match="'rgb' variant"):
        _lidar_config("rgb")
    _lidar_config("frozen_teacher")  # takes the depth input: allowed


def test_configs_written_before_lift_depth_load_as_predicted():
    d = tiny_encoder_config().to_dict()
    del d["splat"]["lift_depth"]
    assert EncoderConfig.from_dict(d).splat.lift_depth == "predicted"


def test_an_exported_lidar_lift_model_reloads_with_its_lift(tmp_path):
    from creste_lab.encoder.export import export_encoder, load_exported

    from .conftest import tiny_calibration

    torch.manual_seed(0)
    m = CresteEncoder(_lidar_config(), tiny_pipeline()).eval()
    export_encoder(m, tiny_pipeline(), tmp_path, tiny_calibration())
    m2, _ = load_exported(tmp_path)
    assert m2.cfg.splat.lift_depth == "lidar"
    b = collate([SyntheticLabels(n=1).load("s", 0)])
    with torch.no_grad():
        assert torch.equal(m(b["rgb"], b["depth_m"], b["p2p"]).y_bev, m2(b["rgb"], b["depth_m"], b["p2p"]).y_bev)
