"""Hand-made worlds and demonstration sets for the reward tests (no OSM, no world builder).

``street_crop()`` is a 20 × 10 m :class:`WorldCrop` at 0.1 m (x east, y north)::

    y=10 ┌──────────────────────────────────────────┐
         │ sidewalk (1.0)                           │  y ∈ [8, 10)
    y=8  ├─────────────────────┬────┬───────────────┤
         │ road (cost 50)      │ CW │  road         │  y ∈ [6, 8), crosswalk x ∈ [10, 12) (cost 1)
    y=6  ├─────────────────────┴────┴───────────────┤
         │ sidewalk (1.0)                  (pole)   │  y ∈ [4, 6), lethal pole disc r = 0.3 m at (15, 5)
    y=4  ├──────────────────────────────────────────┤
         │ grass (2.5)                              │  y ∈ [0, 4)
    y=0  └──────────────────────────────────────────┘

The road has a *finite* cost here so that the annotator's "road" rule is tested apart from "lethal".
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from creste_lab.data.groundtruth import WorldCrop
from creste_lab.geometry import BevGrid, RasterGrid
from creste_lab.reward.bev_inputs import world_bev_cost, world_bev_features
from creste_lab.reward.config import RewardGridSpec
from creste_lab.reward.demos import DemoSet, DemoWindow, in_grid_prefix, path_cells, rasterise_path
from creste_lab.sim.scene import Terrain


def make_street_crop() -> WorldCrop:
    res = 0.1
    g = RasterGrid(0.0, 0.0, res, 200, 100)
    yy, xx = np.mgrid[0:100, 0:200]
    x, y = (xx + 0.5) * res, (yy + 0.5) * res
    terrain = np.full(g.shape, int(Terrain.GRASS), np.uint8)
    cost = np.full(g.shape, 2.5, np.float32)
    for lo, hi in ((4, 6), (8, 10)):
        m = (y >= lo) & (y < hi)
        terrain[m], cost[m] = int(Terrain.SIDEWALK), 1.0
    road = (y >= 6) & (y < 8)
    terrain[road], cost[road] = int(Terrain.ROAD), 50.0
    cw = road & (x >= 10) & (x < 12)
    terrain[cw], cost[cw] = int(Terrain.CROSSWALK), 1.0
    pole = np.hypot(x - 15, y - 5) < 0.3
    terrain[pole], cost[pole] = int(Terrain.POLE), math.inf
    ground = np.zeros(g.shape, np.float32)
    height = ground.copy()
    height[pole] = 3.0
    inf = np.full(g.shape, np.inf, np.float32)
    return WorldCrop(g, terrain, np.zeros(g.shape, np.int32), ground, height, inf, inf.copy(), cost)


@pytest.fixture(scope="session")
def street_crop() -> WorldCrop:
    return make_street_crop()


def small_spec(rows: int = 32, cols: int = 32, res: float = 0.2) -> RewardGridSpec:
    """A small reward grid: the forward half of a rows × cols BEV (no pooling)."""
    full = BevGrid.centred(rows, cols, res)
    return RewardGridSpec(full, 1, full, full.forward_half(), 70.0, 0.0, 100.0)


def make_demo_set(world: WorldCrop, spec: RewardGridSpec, paths: list[np.ndarray], poses: list[np.ndarray],
                  area: str = "street") -> DemoSet:  # fmt: skip
    """A DemoSet of hand-made ego paths at world poses (features and cost from ``world``)."""
    grid = spec.grid
    wins, feats, visits, cost = [], [], [], []
    for k, (xy, pose) in enumerate(zip(paths, poses)):
        n = in_grid_prefix(xy, grid)
        rc = path_cells(xy[:n], grid)
        s = grid.world_to_cell(np.zeros(2))
        s_cell = (min(int(s[0]), grid.rows - 1), int(s[1]))
        g_cell = (int(rc[-1, 0]), int(rc[-1, 1]))
        wins.append(DemoWindow(f"{area}_r000", 10 * k, area, np.asarray(pose, float), xy, n, s_cell, g_cell, 0.0))
        feats.append(world_bev_features(world, pose, grid))
        visits.append(rasterise_path(xy, grid))
        cost.append(torch.from_numpy(world_bev_cost(world, pose, grid)))
    return DemoSet(spec, tuple(wins), torch.stack(feats), torch.stack(visits),
                   torch.tensor([w.start_cell for w in wins]), torch.tensor([w.goal_cell for w in wins]),
                   torch.stack(cost))  # fmt: skip


@pytest.fixture()
def street_demos(street_crop: WorldCrop) -> DemoSet:
    """Six windows driving east along the south sidewalk (y = 5), 2.8 m each, on a 16 × 32 grid."""
    spec = small_spec()
    xy = np.stack([np.linspace(0.0, 2.8, 50), np.zeros(50)], -1)
    poses = [np.array([1.0 + 1.5 * k, 5.0, 0.0]) for k in range(6)]
    return make_demo_set(street_crop, spec, [xy] * 6, poses)
