"""The cost-map memory: fusion rules cell by cell, what it forgets, and the warp it rests on."""

import math

import numpy as np
import pytest

from creste_lab.geometry import BevGrid
from creste_lab.planning.memory import CostMapMemory, warp_ego
from creste_lab.planning.navigator import CostMap

G = BevGrid.centred(8, 8, 0.5)


def _cm(cost, lethal=None):
    return CostMap(np.asarray(cost, np.float32), np.zeros(G.shape, bool) if lethal is None else lethal, G)


def test_fusion_rules_by_cell():
    """Both known: blend; only new: new; only remembered: remembered; neither: 1 (standing still)."""
    mem = CostMapMemory(blend=0.25)
    k1 = np.zeros(G.shape, bool)
    k1[:, :4] = True
    k2 = np.zeros(G.shape, bool)
    k2[:4, :] = True
    mem.update(_cm(np.full(G.shape, 0.8)), np.zeros(3), known=k1)
    out = mem.update(_cm(np.full(G.shape, 0.4)), np.zeros(3), known=k2)
    both, new_only, old_only, none = k1 & k2, k2 & ~k1, k1 & ~k2, ~k1 & ~k2
    np.testing.assert_allclose(out.cost[both], 0.25 * 0.4 + 0.75 * 0.8, atol=1e-6)
    np.testing.assert_allclose(out.cost[new_only], 0.4)
    np.testing.assert_allclose(out.cost[old_only], 0.8)
    np.testing.assert_array_equal(out.cost[none], 1.0)
    np.testing.assert_array_equal(mem.known, k1 | k2)


def test_a_cell_that_left_the_view_is_carried_along_by_the_motion():
    """A cell seen 2 m ahead is, after driving 1 m, the cell 1 m ahead, although the new frame sees nothing."""
    mem = CostMapMemory()
    seen = np.zeros(G.shape, bool)
    r, c = G.world_to_index(np.array([[1.75, 0.25]]))[0][0]
    seen[r, c] = True
    mem.update(_cm(np.where(seen, 0.1, 1.0)), np.array([5.0, 5.0, math.pi / 2]), known=seen)
    out = mem.update(_cm(np.ones(G.shape)), np.array([5.0, 6.0, math.pi / 2]), known=np.zeros(G.shape, bool))
    r2, c2 = G.world_to_index(np.array([[0.75, 0.25]]))[0][0]
    assert out.cost[r2, c2] == pytest.approx(0.1)
    assert int(mem.known.sum()) == 1
    between = mem.at(np.array([5.0, 6.5, math.pi / 2]))  # between perceptions: warped, still known
    r3, c3 = G.world_to_index(np.array([[0.25, 0.25]]))[0][0]
    assert between.cost[r3, c3] == pytest.approx(0.1)


def test_lethal_is_the_latest_perceptions_and_a_jump_forgets():
    mem = CostMapMemory(reset_jump_m=2.0)
    lethal = np.zeros(G.shape, bool)
    lethal[1, 1] = True
    known = np.ones(G.shape, bool)
    mem.update(_cm(np.full(G.shape, 0.3), lethal), np.zeros(3), known=known)
    out = mem.update(_cm(np.full(G.shape, 0.5)), np.zeros(3), known=np.zeros(G.shape, bool))
    assert not out.lethal.any()  # the new perception saw no obstacle: none is remembered
    np.testing.assert_allclose(out.cost, 0.3)  # its cost, unseen, is the memory's
    out = mem.update(_cm(np.full(G.shape, 0.5)), np.array([3.0, 0.0, 0.0]), known=np.zeros(G.shape, bool))
    np.testing.assert_array_equal(out.cost, 1.0)  # 3 m away: reset, nothing known


def test_blend_one_with_everything_seen_is_the_latest_map():
    rng = np.random.default_rng(0)
    mem = CostMapMemory(blend=1.0)
    for k in range(3):
        c = rng.random(G.shape).astype(np.float32) * 0.99
        out = mem.update(_cm(c), np.array([0.1 * k, 0.0, 0.05 * k]))
        np.testing.assert_array_equal(out.cost, c)


def test_warp_round_trip_and_bad_input():
    rng = np.random.default_rng(1)
    v = rng.random(G.shape)
    p0, p1 = np.array([1.0, 2.0, 0.3]), np.array([1.0 + 0.5 * math.cos(0.3), 2.0 + 0.5 * math.sin(0.3), 0.3])
    back = warp_ego(warp_ego(v, G, p0, p1, -1.0), G, p1, p0, -1.0)
    seen = back >= 0
    assert seen.mean() > 0.8
    np.testing.assert_array_equal(back[seen], v[seen])
    with pytest.raises(ValueError, match="grid's shape"):
        warp_ego(v[:3], G, p0, p1, 0.0)
    with pytest.raises(ValueError, match="blend"):
        CostMapMemory(blend=0.0)
    with pytest.raises(ValueError, match="reset_jump_m"):
        CostMapMemory(reset_jump_m=0.0)
    mem = CostMapMemory()
    with pytest.raises(RuntimeError, match="update first"):
        mem.at(np.zeros(3))
    with pytest.raises(ValueError, match="known"):
        mem.update(_cm(v), np.zeros(3), known=np.ones((2, 2), bool))


def test_no_drift_over_many_small_moves():
    """A remembered value stays where it was seen in the world over 60 sub-cell steps (an ego-frame memory re-warped
    on every update would creep with the robot)."""
    mem = CostMapMemory(margin_m=1.0)  # small margin: the raster is re-centred on the way too
    seen = np.zeros(G.shape, bool)
    (r, c), = G.world_to_index(np.array([[1.75, 0.25]]))[0]
    seen[r, c] = True
    mem.update(_cm(np.where(seen, 0.1, 1.0)), np.zeros(3), known=seen)
    nothing = np.zeros(G.shape, bool)
    x = 0.0
    for _ in range(60):
        x += 0.03
        mem.update(_cm(np.ones(G.shape)), np.array([x, 0.0, 0.0]), known=nothing)
    out = mem.at(np.array([x, 0.0, 0.0]))
    (r2, c2), = G.world_to_index(np.array([[1.75 - x, 0.25]]))[0]
    assert out.cost[r2, c2] == pytest.approx(0.1)
    assert int((out.cost < 1).sum()) == 1


def test_a_turned_view_leaves_no_holes():
    """A map seen at 45° is read back at the same pose without unknown cells inside what was seen."""
    mem = CostMapMemory()
    pose = np.array([0.3, -0.7, math.pi / 4])
    mem.update(_cm(np.full(G.shape, 0.4)), pose, known=np.ones(G.shape, bool))
    back = mem.at(pose)
    interior = np.zeros(G.shape, bool)
    interior[1:-1, 1:-1] = True
    np.testing.assert_allclose(back.cost[interior], 0.4)


def test_keep_unseen_off_averages_only_what_is_in_view():
    mem = CostMapMemory(blend=0.5, keep_unseen=False)
    k1 = np.zeros(G.shape, bool)
    k1[:, :4] = True
    mem.update(_cm(np.full(G.shape, 0.8)), np.zeros(3), known=k1)
    k2 = np.zeros(G.shape, bool)
    k2[:, 2:6] = True
    out = mem.update(_cm(np.full(G.shape, 0.4)), np.zeros(3), known=k2)
    np.testing.assert_allclose(out.cost[:, 2:4], 0.6)  # seen twice: averaged
    np.testing.assert_allclose(out.cost[:, 4:6], 0.4)
    np.testing.assert_array_equal(out.cost[:, :2], 1.0)  # remembered but out of view: not shown
    np.testing.assert_array_equal(mem.at(np.zeros(3)).cost, out.cost)


def _one_cell(xy):
    r, c = G.world_to_index(np.array([xy]))[0][0]
    seen = np.zeros(G.shape, bool)
    seen[r, c] = True
    return seen, (r, c)


def test_a_near_reading_barely_moves_a_cell_seen_from_afar():
    """Seen 1.75 m ahead at 0.8, then from 0.25 m at 0.2; near readings (< 1 m) weigh 0.25: hand-worked share."""
    mem = CostMapMemory(blend=0.5, near_m=1.0, near_weight=0.25)
    far, _ = _one_cell((1.75, 0.25))
    mem.update(_cm(np.where(far, 0.8, 1.0)), np.zeros(3), known=far)
    near, rc = _one_cell((0.25, 0.25))  # the same world cell after driving 1.5 m
    out = mem.update(_cm(np.where(near, 0.2, 1.0)), np.array([1.5, 0.0, 0.0]), known=near)
    share = 0.5 * 0.25 / max(0.25, 1.0)
    assert out.cost[rc] == pytest.approx(share * 0.2 + (1 - share) * 0.8)  # 0.725; the plain blend gives 0.5
    # a cell seen only up close takes its reading, and two near readings blend as usual
    mem2 = CostMapMemory(blend=0.5, near_m=1.0, near_weight=0.25)
    assert mem2.update(_cm(np.where(near, 0.2, 1.0)), np.zeros(3), known=near).cost[rc] == pytest.approx(0.2)
    assert mem2.update(_cm(np.where(near, 0.6, 1.0)), np.zeros(3), known=near).cost[rc] == pytest.approx(0.4)
    # and a far reading of it then counts fully again (trust 0.25 < its weight 1)
    back, rc_back = _one_cell((1.75, 0.25))
    out = mem2.update(_cm(np.where(back, 1.0 - 1e-3, 1.0)), np.array([-1.5, 0.0, 0.0]), known=back)
    assert out.cost[rc_back] == pytest.approx(0.5 * (1.0 - 1e-3) + 0.5 * 0.4, abs=1e-5)


def test_near_weights_are_checked():
    for kw in ({"near_weight": 0.0}, {"near_weight": 1.5}, {"near_m": -1.0}):
        with pytest.raises(ValueError, match="near_"):
            CostMapMemory(**kw)
