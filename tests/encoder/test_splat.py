"""Lift-splat: fast kernels against the loop references (values and gradients), the outside rule, batches."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from creste_lab.encoder.splat import (
    DepthBins,
    build_depth_lift_plan,
    depth_lift_cells,
    depth_lift_splat,
    depth_lift_splat_cumsum,
    depth_lift_splat_index_add,
    depth_lift_splat_reference,
    expected_points,
    frustum_to_ego,
    make_frustum,
    soft_splat,
    soft_splat_reference,
)
from creste_lab.geometry import T_CAM_FROM_ROBOT_AXES, BevGrid, intrinsics_from_fov, pixel_to_lidar_matrix, rot_y, se3

GRID = BevGrid.centred(8, 8, 0.5)  # x, y in [-2, 2) m
BINS = DepthBins(0.3, 3.5, 6)
H, W = 4, 5


def _p2p(batch: int = 1, pitch_deg: float = 10.0) -> torch.Tensor:
    """Cameras 0.2 m above the ego origin looking forward (tilted down), at a 4×5 feature grid.

    Shifted 3.7 cm sideways so that no lifted point sits exactly on a cell edge (where the float
    rounding of two different matrix products may legitimately floor to different cells).
    """
    K = intrinsics_from_fov(W * 4, H * 4, 100.0)
    mats = []
    for b in range(batch):
        T_lidar_cam = se3(rot_y(math.radians(pitch_deg + 7 * b)), (0.1 * b, 0.037, 0.2)) @ np.linalg.inv(T_CAM_FROM_ROBOT_AXES)
        mats.append(pixel_to_lidar_matrix(K, np.linalg.inv(T_lidar_cam), 4.0))
    return torch.tensor(np.stack(mats))


def _inputs(batch: int, channels: int, dtype=torch.float32, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    probs = torch.softmax(torch.randn(batch, BINS.num, H, W, generator=g, dtype=dtype), 1)
    feats = torch.randn(batch, channels, H, W, generator=g, dtype=dtype)
    return probs, feats


class TestDepthLiftSplat:
    def test_smoke_and_shapes(self):
        for batch in (1, 3):
            p2p = _p2p(batch)
            probs, feats = _inputs(batch, 7)
            out = depth_lift_splat(probs, feats, build_depth_lift_plan(p2p, H, W, BINS, GRID))
            assert out.shape == (batch, 7, GRID.rows, GRID.cols)

    @pytest.mark.parametrize("batch", [1, 2])
    def test_fast_equals_reference_values_and_gradients(self, batch):
        p2p = _p2p(batch)
        plan = build_depth_lift_plan(p2p, H, W, BINS, GRID)
        assert 0 < plan.src.numel() < batch * H * W * BINS.num  # some pairs kept, some dropped
        probs, feats = _inputs(batch, 3)
        go = torch.randn(batch, 3, GRID.rows, GRID.cols, generator=torch.Generator().manual_seed(5))
        results = {}
        for name, fn in {
            "fast": lambda p, f: depth_lift_splat(p, f, plan),
            "reference": lambda p, f: depth_lift_splat_reference(p, f, p2p, BINS, GRID),
            "index_add": lambda p, f: depth_lift_splat_index_add(p, f, depth_lift_cells(p2p, H, W, BINS, GRID), GRID),
            "cumsum": lambda p, f: depth_lift_splat_cumsum(p, f, depth_lift_cells(p2p, H, W, BINS, GRID), GRID),
        }.items():
            p, f = probs.clone().requires_grad_(), feats.clone().requires_grad_()
            out = fn(p, f)
            (out * go).sum().backward()
            results[name] = (out.detach(), p.grad, f.grad)
        ref = results["reference"]
        assert ref[0].abs().sum() > 0
        for name, (out, gp, gf) in results.items():
            torch.testing.assert_close(out, ref[0], rtol=1e-5, atol=1e-6, msg=name)
            torch.testing.assert_close(gp, ref[1], rtol=1e-5, atol=1e-6, msg=name)
            torch.testing.assert_close(gf, ref[2], rtol=1e-5, atol=1e-6, msg=name)

    def test_gradcheck_float64(self):
        p2p = _p2p(1)
        plan = build_depth_lift_plan(p2p, H, W, BINS, GRID)
        probs, feats = _inputs(1, 2, torch.float64)
        assert torch.autograd.gradcheck(lambda p, f: depth_lift_splat(p, f, plan), (probs.requires_grad_(), feats.requires_grad_()))

    def test_known_value_one_pixel_one_bin(self):
        p2p = _p2p(1)
        probs = torch.zeros(1, BINS.num, H, W)
        feats = torch.zeros(1, 2, H, W)
        v, u, d = 3, 2, 2  # bottom-centre pixel, third bin
        probs[0, d, v, u] = 1.0
        feats[0, :, v, u] = torch.tensor([2.0, -1.0])
        out = depth_lift_splat(probs, feats, build_depth_lift_plan(p2p, H, W, BINS, GRID))
        dd = float(BINS.centres(torch.float64)[d])
        xyz = p2p[0].numpy() @ np.array([(u + 0.5) * dd, (v + 0.5) * dd, dd, 1.0])
        rc, inside = GRID.world_to_index(xyz[None, :2])
        assert inside[0]
        expected = torch.zeros_like(out)
        expected[0, :, rc[0, 0], rc[0, 1]] = torch.tensor([2.0, -1.0])
        torch.testing.assert_close(out, expected)

    def test_outside_rule_drops_far_bins_and_z_out_of_range(self):
        p2p = _p2p(1)
        probs, _ = _inputs(1, 1)
        feats = torch.ones(1, 1, H, W)
        _, keep = depth_lift_cells(p2p, H, W, BINS, GRID)
        out = depth_lift_splat(probs, feats, build_depth_lift_plan(p2p, H, W, BINS, GRID))
        kept_mass = (probs.permute(0, 2, 3, 1).reshape(1, -1) * keep).sum()
        torch.testing.assert_close(out.sum(), kept_mass)
        assert kept_mass < probs.sum() - 1e-3  # far bins fall beyond 2 m and are dropped
        # a tight z window drops everything
        empty = depth_lift_splat(probs, feats, build_depth_lift_plan(p2p, H, W, BINS, GRID, z_range_m=(5.0, 6.0)))
        assert empty.abs().sum() == 0

    def test_no_cross_batch_leakage(self):
        p2p = _p2p(2)
        plan = build_depth_lift_plan(p2p, H, W, BINS, GRID)
        probs, feats = _inputs(2, 3)
        p = probs.clone().requires_grad_()
        out = depth_lift_splat(p, feats, plan)
        out[0].sum().backward()
        assert p.grad[1].abs().sum() == 0 and p.grad[0].abs().sum() > 0
        probs2, feats2 = probs.clone(), feats.clone()
        probs2[1], feats2[1] = probs2[1].flip(0), -feats2[1]
        out2 = depth_lift_splat(probs2, feats2, plan)
        torch.testing.assert_close(out2[0], out[0].detach())

    def test_exception(self):
        plan = build_depth_lift_plan(_p2p(1), H, W, BINS, GRID)
        probs, feats = _inputs(2, 3)
        with pytest.raises(ValueError, match="plan is for"):
            depth_lift_splat(probs, feats, plan)
        with pytest.raises(ValueError, match="do not match"):
            depth_lift_splat(probs, feats[:, :, :2], plan)
        with pytest.raises(ValueError, match="p2p"):
            frustum_to_ego(make_frustum(H, W, BINS.centres()), torch.eye(4))


class TestSoftSplat:
    def _points(self, batch: int, n: int, dtype=torch.float32, seed: int = 1):
        g = torch.Generator().manual_seed(seed)
        xy = (torch.rand(batch, n, 2, generator=g, dtype=dtype) - 0.5) * 4.6  # some beyond ±2 m
        z = (torch.rand(batch, n, 1, generator=g, dtype=dtype) - 0.6) * 4.0  # some outside [-2, 1)
        return torch.cat([xy, z], -1)

    @pytest.mark.parametrize("batch", [1, 2])
    def test_fast_equals_reference_values_and_gradients(self, batch):
        pts = self._points(batch, 40)
        feats = torch.randn(batch, 3, 40, generator=torch.Generator().manual_seed(2))
        go = torch.randn(batch, 3, GRID.rows, GRID.cols, generator=torch.Generator().manual_seed(3))
        res = []
        for fn in (soft_splat, soft_splat_reference):
            p, f = pts.clone().requires_grad_(), feats.clone().requires_grad_()
            r = fn(p, f, GRID)
            ((r.features * go).sum() + r.density.sum()).backward()
            res.append((r.features.detach(), r.density.detach(), p.grad, f.grad))
        assert res[1][0].abs().sum() > 0
        for a, b in zip(res[0], res[1]):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)

    def test_gradcheck_float64(self):
        pts = self._points(2, 12, torch.float64)
        feats = torch.randn(2, 2, 12, dtype=torch.float64)
        assert torch.autograd.gradcheck(lambda p, f: soft_splat(p, f, GRID).features, (pts.requires_grad_(), feats.requires_grad_()))

    def test_known_values(self):
        # a point exactly on a cell centre puts its whole weight (and feature) on that cell
        centre = GRID.cell_to_world(np.array([[2, 5]]))[0]
        pts = torch.tensor([[[centre[0], centre[1], 0.0]]], dtype=torch.float64)
        r = soft_splat(pts, torch.tensor([[[3.0]]], dtype=torch.float64), GRID)
        assert r.density[0, 0, 2, 5] == pytest.approx(1.0) and r.density.sum() == pytest.approx(1.0)
        assert r.features[0, 0, 2, 5] == pytest.approx(3.0)
        # a point on the grid's top edge: the two votes above the grid are dropped, not renormalised
        edge = GRID.cell_to_world(np.array([[0.0, 5.5]]))[0]  # row 0.0 = top edge, between cols 5 and 6... centre col 5
        pts = torch.tensor([[[edge[0], edge[1], 0.0]]], dtype=torch.float64)
        r = soft_splat(pts, torch.tensor([[[1.0]]], dtype=torch.float64), GRID)
        assert r.density.sum() == pytest.approx(0.5)
        # z outside [z_min, z_max) is dropped
        pts = torch.tensor([[[centre[0], centre[1], 1.0]]], dtype=torch.float64)
        assert soft_splat(pts, torch.ones(1, 1, 1, dtype=torch.float64), GRID).density.sum() == 0

    def test_no_cross_batch_leakage(self):
        pts = self._points(2, 30)
        feats = torch.randn(2, 2, 30)
        r = soft_splat(pts, feats, GRID)
        pts2, feats2 = pts.clone(), feats.clone()
        pts2[1] += 0.3
        feats2[1] *= -2
        r2 = soft_splat(pts2, feats2, GRID)
        torch.testing.assert_close(r2.features[0], r.features[0])
        torch.testing.assert_close(r2.density[0], r.density[0])

    def test_expected_points_match_numpy_geometry(self):
        p2p = _p2p(1)
        depth = torch.full((1, H, W), 2.0, dtype=torch.float64)
        pts = expected_points(depth, p2p)
        fr = make_frustum(H, W, torch.tensor([2.0], dtype=torch.float64))
        torch.testing.assert_close(pts, frustum_to_ego(fr, p2p).reshape(1, -1, 3))
        # the bottom-centre ray hits the ground ahead of the robot
        assert pts[0, -3, 0] > 0

    def test_exception(self):
        with pytest.raises(ValueError, match="soft_splat"):
            soft_splat(torch.zeros(1, 3, 2), torch.zeros(1, 1, 3), GRID)


class TestDepthBins:
    def test_expected_depth_of_one_hot_is_the_bin_centre(self):
        probs = torch.zeros(1, BINS.num, 1, 1)
        probs[0, 4] = 1
        assert float(BINS.expected_depth(probs)) == pytest.approx(float(BINS.centres()[4]))

    def test_bin_of_round_trips_centres(self):
        assert BINS.bin_of(BINS.centres()).tolist() == list(range(BINS.num))
        assert BINS.bin_of(torch.tensor([float("nan"), -1.0, 0.0, 100.0])).tolist() == [-1, -1, -1, -1]

    def test_exception(self):
        with pytest.raises(ValueError):
            DepthBins(2.0, 1.0, 8)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-1.7, 1.7), st.floats(-1.7, 1.7), st.floats(-1.9, 0.9)), min_size=1, max_size=20))
def test_soft_splat_conserves_weight_of_interior_points(xyz):
    """Points whose four corner cells are all inside keep their whole unit weight; the mean of equal features is that feature."""
    pts = torch.tensor([xyz], dtype=torch.float64)
    r = soft_splat(pts, torch.full((1, 1, len(xyz)), 2.5, dtype=torch.float64), GRID)
    assert r.density.sum().item() == pytest.approx(len(xyz))
    occupied = r.density[0, 0] >= 1.0
    assert torch.allclose(r.features[0, 0][occupied], torch.tensor(2.5, dtype=torch.float64))


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_depth_lift_mass_equals_kept_probability(seed):
    p2p = _p2p(1)
    probs, _ = _inputs(1, 1, seed=seed)
    _, keep = depth_lift_cells(p2p, H, W, BINS, GRID)
    out = depth_lift_splat(probs, torch.ones(1, 1, H, W), build_depth_lift_plan(p2p, H, W, BINS, GRID))
    assert out.sum().item() == pytest.approx((probs.permute(0, 2, 3, 1).reshape(1, -1) * keep).sum().item(), rel=1e-5)
