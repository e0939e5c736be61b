"""Counterfactual generation: shared endpoints, sides, Hausdorff acceptance, turn-backs, errors."""

from __future__ import annotations

import numpy as np
import pytest

from creste_lab.polyline import hausdorff_m
from creste_lab.reward.config import CounterfactualConfig
from creste_lab.reward.counterfactuals import (
    generate_counterfactuals,
    lateral_detour,
    paper_counterfactuals,
    reference_counterfactuals,
    resample_n,
)

STRAIGHT = np.stack([np.linspace(0.0, 5.0, 50), np.zeros(50)], -1)
t = np.linspace(0.0, 1.5 * np.pi, 50)
TURN_BACK = np.stack([2.0 * np.sin(t), 2.0 - 2.0 * np.cos(t)], -1)  # x is not monotone


@pytest.mark.parametrize("fn", [paper_counterfactuals, reference_counterfactuals])
@pytest.mark.parametrize("path", [STRAIGHT, TURN_BACK], ids=["straight", "turn_back"])
def test_shapes_and_shared_endpoints(fn, path) -> None:
    cs = fn(path, np.random.default_rng(0))
    assert cs.candidates.shape == (10, 50, 2)
    np.testing.assert_allclose(cs.candidates[:, 0], np.repeat(path[:1], 10, 0))
    np.testing.assert_allclose(cs.candidates[:, -1], np.repeat(path[-1:], 10, 0))
    assert np.all(np.isfinite(cs.candidates))
    # points are evenly spaced in arc length
    steps = np.linalg.norm(np.diff(cs.candidates, axis=1), axis=2)
    assert np.allclose(steps, steps.mean(axis=1, keepdims=True), rtol=0.05)


def test_paper_offsets_alternate_sides() -> None:
    cs = paper_counterfactuals(STRAIGHT, np.random.default_rng(1), CounterfactualConfig(num=40))
    mid_y = cs.candidates[:, 25, 1]  # ego y: left is positive
    assert np.mean(mid_y[0::2] > 0) > 0.9 and np.mean(mid_y[1::2] < 0) > 0.9
    assert 0.5 < np.median(np.abs(mid_y)) < 1.6  # control points ~ N(1, 0.5) m off the path


def test_paper_default_draws_are_the_papers() -> None:
    # the default (no offset_per_m) draws N(1, 0.5) per control point from the same stream as before
    rng = np.random.default_rng(3)
    cs = paper_counterfactuals(STRAIGHT, np.random.default_rng(3), CounterfactualConfig(num=2, num_control=1))
    d0, d1 = rng.normal(1.0, 0.5, size=1), -rng.normal(1.0, 0.5, size=1)
    # one control point at mid-length: the spline through (0, 0), (2.5, d), (5, 0) passes through it
    np.testing.assert_allclose([cs.candidates[0, 25, 1], cs.candidates[1, 25, 1]], [d0[0], d1[0]], atol=0.02)


def test_offsets_grow_with_distance_when_offset_per_m_is_set() -> None:
    path = np.stack([np.linspace(0.0, 10.0, 50), np.zeros(50)], -1)
    cfg = CounterfactualConfig(num=200, offset_mean_m=2.0, offset_std_m=1.0, offset_per_m=0.4)
    cs = paper_counterfactuals(path, np.random.default_rng(4), cfg)
    y = np.abs(cs.candidates[:, :, 1])
    x = cs.candidates[:, :, 0]
    near = np.median([np.interp(2.5, xi, yi) for xi, yi in zip(x, y)])
    far = np.median([np.interp(7.5, xi, yi) for xi, yi in zip(x, y)])
    assert 0.7 < near < 1.3 and 2.4 < far < 3.6  # ~ 0.4 * 2.5 m and 0.4 * 7.5 m
    # a straight expert's candidates stay inside a 70 degree cone (tan 35 = 0.70) for most of their length
    inside = np.abs(cs.candidates[:, 1:, 1]) <= np.tan(np.radians(35)) * np.maximum(cs.candidates[:, 1:, 0], 1e-9)
    assert inside.mean() > 0.8
    with pytest.raises(ValueError, match="offset_per_m"):
        paper_counterfactuals(path, np.random.default_rng(0), CounterfactualConfig(offset_per_m=-1.0))


def test_reference_bands_and_acceptance() -> None:
    cfg = CounterfactualConfig(method="reference")
    cs = reference_counterfactuals(STRAIGHT, np.random.default_rng(2), cfg)
    d = np.array([hausdorff_m(c, STRAIGHT) for c in cs.candidates])
    assert np.all(d < cfg.epsilon_m + 0.05)
    # band k (pairs 2k, 2k+1) pushes further than band k−1
    band = d.reshape(5, 2).mean(1)
    assert np.all(np.diff(band) > 0)
    # left first, then right
    assert cs.candidates[8, 25, 1] > 0 > cs.candidates[9, 25, 1]


def test_deterministic_given_rng() -> None:
    a = generate_counterfactuals(STRAIGHT, np.random.default_rng(5), CounterfactualConfig())
    b = generate_counterfactuals(STRAIGHT, np.random.default_rng(5), CounterfactualConfig())
    np.testing.assert_array_equal(a.candidates, b.candidates)


def test_resample_n() -> None:
    out = resample_n(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), 5)
    np.testing.assert_allclose(out, [[0, 0], [0.5, 0], [1, 0], [1, 0.5], [1, 1]])


def test_lateral_detour_keeps_the_start_swings_left_and_returns() -> None:
    d = lateral_detour(TURN_BACK, 1.5, leave_after_m=1.0)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(TURN_BACK, axis=0), axis=1))]
    np.testing.assert_array_equal(d[s <= 1.0], TURN_BACK[s <= 1.0])
    np.testing.assert_array_equal(d[-1], TURN_BACK[-1])
    off = d - TURN_BACK
    tangent = np.gradient(TURN_BACK, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = tangent[:, 0] * off[:, 1] - tangent[:, 1] * off[:, 0]  # the offset's component along the left normal
    assert np.all(left >= -1e-12)  # every point moved to the path's left (the turn's inside here)
    np.testing.assert_allclose(left, np.linalg.norm(off, axis=1), atol=1e-12)  # along the normal only
    assert np.linalg.norm(off, axis=1).max() == pytest.approx(1.5, abs=0.02)
    right = lateral_detour(STRAIGHT, -2.0)
    assert right[:, 1].min() == pytest.approx(-2.0, abs=0.01) and right[:, 1].max() == 0.0


def test_exceptions() -> None:
    with pytest.raises(ValueError, match=r"lateral_detour: path_xy must be \(T >= 2, 2\)"):
        lateral_detour(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="leave_after_m"):
        lateral_detour(STRAIGHT, leave_after_m=-1.0)
    with pytest.raises(ValueError, match="too short"):
        paper_counterfactuals(np.zeros((10, 2)), np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"\(T >= 2, 2\)"):
        paper_counterfactuals(np.zeros((10, 3)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown counterfactual method"):
        generate_counterfactuals(STRAIGHT, np.random.default_rng(0), CounterfactualConfig(method="hybrid_astar"))
