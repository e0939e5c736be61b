"""planner_class_cost: class costs in the arc planner's calibrated units (the grass premium)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from creste_lab.reward.bev_inputs import world_bev_terrain
from creste_lab.reward.evaluate import CLASS_GROUPS, class_group_index, planner_class_cost


def _groups(d, crop) -> np.ndarray:
    """(N, H, W) class-group index of every window's cells."""
    return np.stack([class_group_index()[world_bev_terrain(crop, w.pose_xyyaw, d.grid)] for w in d.windows])


def _by_class(d, crop, paved: float, grass: float, other: float) -> torch.Tensor:
    """A reward that is ``paved`` on paving, ``grass`` on grass and ``other`` everywhere else."""
    g = _groups(d, crop)
    names = list(CLASS_GROUPS)
    r = np.full(g.shape, other, np.float32)
    r[g == names.index("paved")] = paved
    r[g == names.index("grass")] = grass
    return torch.from_numpy(r)


def test_hand_worked_costs_and_premium(street_demos, street_crop):
    d = street_demos
    reward = _by_class(d, street_crop, 1.0, 0.0, -1.0)
    cost = planner_class_cost(reward, d, lambda _: street_crop, (-1.0, 1.0))
    assert {"paved", "grass", "road"} <= set(cost)  # the street has all three in view
    # cost = (r_hi − r) / (r_hi − r_lo): paving 0, grass 0.5, the road (and everything else) 1
    assert cost["paved"] == pytest.approx(0.0) and cost["grass"] == pytest.approx(0.5)
    assert cost["road"] == pytest.approx(1.0)
    assert cost["grass"] - cost["paved"] == pytest.approx(0.5)  # the grass premium


def test_affine_reward_with_its_calibration_gives_the_same_costs(street_demos, street_crop):
    d = street_demos
    c = d.cost.clone()
    c[~torch.isfinite(c)] = 60.0
    reward = -c + 0.1 * torch.randn(c.shape, generator=torch.Generator().manual_seed(0))
    base = planner_class_cost(reward, d, lambda _: street_crop, (-55.0, 0.0))
    moved = planner_class_cost(3.0 * reward + 7.0, d, lambda _: street_crop, (3.0 * -55.0 + 7.0, 7.0))
    assert moved.keys() == base.keys()
    assert all(moved[k] == pytest.approx(base[k], abs=1e-6) for k in base)
    assert base["road"] > base["grass"] > base["paved"]


def test_costs_are_clamped_to_the_calibrated_range(street_demos, street_crop):
    d = street_demos
    reward = _by_class(d, street_crop, 1.0, 0.0, -1.0)
    cost = planner_class_cost(reward, d, lambda _: street_crop, (0.0, 0.5))
    # paving lies above r_hi (cost 0 after the clamp), grass at r_lo (1), the road below it (clamped to 1)
    assert cost["paved"] == pytest.approx(0.0) and cost["grass"] == pytest.approx(1.0)
    assert cost["road"] == pytest.approx(1.0)


def test_range_limit_and_bad_input(street_demos, street_crop):
    d = street_demos
    reward = _by_class(d, street_crop, 1.0, 0.0, -1.0)
    near = planner_class_cost(reward, d, lambda _: street_crop, (-1.0, 1.0), max_range_m=1.0)
    assert set(near) <= set(planner_class_cost(reward, d, lambda _: street_crop, (-1.0, 1.0)))
    assert near["paved"] == pytest.approx(0.0)  # the robot drives on the sidewalk
    with pytest.raises(ValueError, match="no FOV cell"):
        planner_class_cost(reward, d, lambda _: street_crop, (-1.0, 1.0), max_range_m=0.0)
    with pytest.raises(ValueError, match="must match"):
        planner_class_cost(torch.zeros(1, 2, 2), d, lambda _: street_crop, (-1.0, 1.0))
    with pytest.raises(ValueError, match="calibration"):
        planner_class_cost(reward, d, lambda _: street_crop, (1.0, 1.0))
