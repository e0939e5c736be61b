"""ranking_by_cell_kind: the within-frame pairs split by what their two cells are."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from creste_lab.data.classes import Terrain
from creste_lab.reward.bev_inputs import world_bev_terrain
from creste_lab.reward.evaluate import cost_ranking, ranking_by_cell_kind


def _finite(cost: torch.Tensor, lethal: float = 60.0) -> torch.Tensor:
    c = cost.clone()
    c[~torch.isfinite(c)] = lethal  # dearer than anything finite (the crop's road costs 50)
    return c


def _terrain(d, crop) -> torch.Tensor:
    return torch.from_numpy(np.stack([world_bev_terrain(crop, w.pose_xyyaw, d.grid) for w in d.windows]))


def test_kinds_add_up_to_the_within_frame_score(street_demos, street_crop):
    d = street_demos
    for reward in (-_finite(d.cost), torch.randn(d.cost.shape, generator=torch.Generator().manual_seed(0))):
        kinds = ranking_by_cell_kind(reward, d, lambda _: street_crop)
        within = cost_ranking(reward, d, lambda _: street_crop).within_frame
        assert 1.0 - sum(k.lost for k in kinds.values()) == pytest.approx(within, abs=1e-12)
        assert sum(k.share for k in kinds.values()) == pytest.approx(1.0)
    assert set(kinds) == {"paved < grass", "paved < road", "grass < road"}


def test_a_misordered_class_loses_exactly_its_pairs(street_demos, street_crop):
    d = street_demos
    terr = _terrain(d, street_crop)
    reward = -_finite(d.cost)
    reward[terr == int(Terrain.GRASS)] = -55.0  # grass priced above the road (50)
    kinds = ranking_by_cell_kind(reward, d, lambda _: street_crop)
    assert kinds["grass < road"].concordance == 0.0
    assert kinds["paved < grass"].concordance == kinds["paved < road"].concordance == 1.0
    assert next(iter(kinds)) == "grass < road"  # the kind that loses most comes first
    assert kinds["grass < road"].lost == pytest.approx(kinds["grass < road"].share)


def test_soft_band_and_inflated_cells_are_named_apart(street_demos, street_crop):
    d = street_demos
    terr = _terrain(d, street_crop)
    paved = terr == int(Terrain.SIDEWALK)
    cost = d.cost.clone()
    rows = torch.arange(cost.shape[1])[None, :, None].expand_as(cost)
    soft = paved & (rows % 3 == 1)
    inflated = paved & (rows % 3 == 2)
    cost[soft] += 0.5
    cost[inflated] = torch.inf
    dd = dataclasses.replace(d, cost=cost)
    kinds = ranking_by_cell_kind(-_finite(cost), dd, lambda _: street_crop)
    assert {"paved < paved+soft", "paved < paved:inflated", "paved+soft < paved:inflated"} <= set(kinds)
    assert all(k.concordance == 1.0 for k in kinds.values())
    flat = torch.zeros_like(cost)  # every pair a tie: each kind scores 1/2
    assert all(k.concordance == 0.5 for k in ranking_by_cell_kind(flat, dd, lambda _: street_crop).values())
    with pytest.raises(ValueError, match="no FOV cell"):
        ranking_by_cell_kind(flat, dd, lambda _: street_crop, max_range_m=0.0)
