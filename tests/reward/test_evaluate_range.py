"""cost_by_range: a reward that prices range shows it, one that prices terrain does not."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from creste_lab.reward.evaluate import cost_by_range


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
