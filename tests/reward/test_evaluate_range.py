"""cost_by_range: a reward that prices range shows it, one that prices terrain does not."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from creste_lab.reward.evaluate import cost_by_range, cost_ranking


def test_cost_by_range_tells_range_from_terrain(street_demos, street_crop):
    d = street_demos
    xy = d.grid.cell_centres()
    rng_m = torch.from_numpy(np.hypot(xy[..., 0], xy[..., 1])).float()
    by_range = cost_by_range(-rng_m.expand(len(d), -1, -1), d, lambda _: street_crop, bins_m=(0.0, 1.0, 2.0, 3.0, 4.0))
    alls = [row["all"] for row in by_range.values()]
    assert len(alls) == 4 and all(b > a + 0.1 for a, b in zip(alls, alls[1:]))  # dearer with range
    # the hidden cost itself: within a bin the classes differ, across bins "all" barely moves for paving
    c = d.cost.clone()
    c[~torch.isfinite(c)] = 50.0
    by_terrain = cost_by_range(-c, d, lambda _: street_crop, bins_m=(0.0, 1.0, 2.0, 3.0, 4.0))
    rows = [r for r in by_terrain.values() if "paved" in r and len(r) > 2]
    assert rows and all(max(v for k, v in r.items() if k != "all") - r["paved"] > 0.2 for r in rows)
    with pytest.raises(ValueError, match="must match"):
        cost_by_range(torch.zeros(1, 2, 2), d, lambda _: street_crop)


def test_cost_ranking_within_reach_scores_only_near_cells(street_demos, street_crop):
    d = street_demos
    xy = d.grid.cell_centres()
    near = torch.from_numpy(np.hypot(xy[..., 0], xy[..., 1]) < 2.5)
    c = d.cost.clone()
    c[~torch.isfinite(c)] = 50.0
    reward = torch.where(near, -c, c)  # right within 2.5 m, inverted beyond
    full = cost_ranking(reward, d, lambda _: street_crop)
    reach = cost_ranking(reward, d, lambda _: street_crop, max_range_m=2.5)
    assert reach.within_frame == pytest.approx(1.0)
    assert full.within_frame < 0.8 and reach.cells < full.cells
    with pytest.raises(ValueError, match="no FOV cell"):
        cost_ranking(reward, d, lambda _: street_crop, max_range_m=0.0)
