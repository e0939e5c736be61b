"""The BEV policy-arrow and arc-fan figures used by the concepts notebook."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest

from creste_lab.geometry import BevGrid
from creste_lab.planning.arcs import ArcPlannerConfig, ArcScores, make_arcs, score_arcs
from creste_lab.viz import mpl as vmpl


@pytest.fixture
def grid() -> BevGrid:
    return BevGrid(rows=8, cols=10, resolution_m=0.5, x_max_m=4.0, y_max_m=2.5)


class TestPlotBevPolicy:
    def test_smoke_returns_axes(self, grid):
        fig, ax = plt.subplots()
        assert vmpl.plot_bev_policy(ax, np.zeros((2,) + grid.shape), grid) is ax
        plt.close(fig)

    def test_known_values_forward_and_right(self, grid):
        # Δrow = −1 is forward (+x, up on screen); Δcol = +1 is the robot's right (−y, right on screen).
        move = np.zeros((2,) + grid.shape)
        move[0] = -1.0
        move[1, :, 5:] = 1.0
        move[0, :, 5:] = 0.0
        fig, ax = plt.subplots()
        vmpl.plot_bev_policy(ax, move, grid, every=1)
        q = ax.collections[-1]
        assert len(q.U) == grid.rows * grid.cols
        offsets = q.get_offsets()  # display (−y, x) of the cell centres
        left = offsets[:, 0] < 0.0  # columns 0..4 (y > 0) sit left of the origin
        np.testing.assert_allclose(q.U[left], 0.0)
        np.testing.assert_allclose(q.V[left], grid.resolution_m)
        np.testing.assert_allclose(q.U[~left], grid.resolution_m)
        np.testing.assert_allclose(q.V[~left], 0.0)
        centres = grid.cell_centres().reshape(-1, 2)
        np.testing.assert_allclose(np.sort(offsets[:, 1]), np.sort(centres[:, 0]))
        plt.close(fig)

    def test_every_and_mask_thin_the_arrows(self, grid):
        fig, ax = plt.subplots()
        vmpl.plot_bev_policy(ax, np.ones((2,) + grid.shape), grid, every=2)
        assert len(ax.collections[-1].U) == 4 * 5
        mask = np.zeros(grid.shape, bool)
        mask[0, 0] = mask[2, 4] = True
        vmpl.plot_bev_policy(ax, np.ones((2,) + grid.shape), grid, every=2, mask=mask)
        assert len(ax.collections[-1].U) == 2
        plt.close(fig)

    def test_exception(self, grid):
        fig, ax = plt.subplots()
        with pytest.raises(ValueError, match="must be"):
            vmpl.plot_bev_policy(ax, np.zeros(grid.shape), grid)
        with pytest.raises(ValueError, match="every"):
            vmpl.plot_bev_policy(ax, np.zeros((2,) + grid.shape), grid, every=0)
        with pytest.raises(ValueError, match="mask"):
            vmpl.plot_bev_policy(ax, np.zeros((2,) + grid.shape), grid, mask=np.ones((2, 2), bool))
        plt.close(fig)


class TestPlotBevArcs:
    def _scores(self):
        g = BevGrid.centred(40, 40, 0.2)
        arcs = make_arcs(ArcPlannerConfig(num_arcs=5, length_m=3.0))
        lethal = np.zeros(g.shape, bool)
        lethal[:5, :] = True  # 3 m ahead: the straight arcs hit it
        cost = np.full(g.shape, 0.2)
        return g, arcs, score_arcs(cost, arcs, g, np.array([3.0, 0.0]), lethal=lethal, footprint_radius_m=0.1)

    def test_smoke_and_colour_bar(self):
        g, arcs, scores = self._scores()
        fig, ax = plt.subplots()
        vmpl.plot_bev_cost(ax, np.full(g.shape, 0.2), g, label="cost")
        assert vmpl.plot_bev_arcs(ax, arcs, scores, chosen=scores.best, carrot_xy=np.array([3.0, 0.0])) is ax
        assert len(fig.axes) == 3  # the map, its colour bar, the arcs' colour bar
        assert fig.axes[-1].get_ylabel() == "arc score (path + goal cost)"
        plt.close(fig)

    def test_infeasible_arcs_are_dotted_and_chosen_is_outlined(self):
        g, arcs, scores = self._scores()
        assert not scores.feasible.all() and scores.feasible.any()
        fig, ax = plt.subplots()
        vmpl.plot_bev_arcs(ax, arcs, scores, chosen=scores.best)
        dotted = [ln for ln in ax.lines if ln.get_linestyle() == ":"]
        assert len(dotted) == int((~scores.feasible).sum())
        # Feasible arcs once each, plus the black outline of the chosen one.
        solid = [ln for ln in ax.lines if ln.get_linestyle() == "-"]
        assert len(solid) == int(scores.feasible.sum()) + 1
        x0, y0 = solid[0].get_xdata()[0], solid[0].get_ydata()[0]
        assert (x0, y0) == (0.0, 0.0)  # arcs start at the robot
        plt.close(fig)

    def test_exception(self):
        g, arcs, scores = self._scores()
        short = ArcScores(scores.total[:2], scores.path_cost[:2], scores.goal_cost[:2], scores.feasible[:2])
        fig, ax = plt.subplots()
        with pytest.raises(ValueError, match="scores for 5 arcs"):
            vmpl.plot_bev_arcs(ax, arcs, short)
        plt.close(fig)


class TestPlotBevRgb:
    def test_smoke_and_extent_in_metres(self, grid):
        fig, ax = plt.subplots()
        rgb = np.zeros(grid.shape + (3,))
        rgb[0, 0] = (1.0, 0.0, 0.0)
        assert vmpl.plot_bev_rgb(ax, rgb, grid, title="t") is ax
        im = ax.images[-1]
        assert im.get_extent() == [-grid.y_max_m, -grid.y_min_m, grid.x_min_m, grid.x_max_m]
        np.testing.assert_allclose(im.get_array()[0, 0], (1.0, 0.0, 0.0))  # row 0 = farthest forward, drawn on top
        assert ax.get_xlabel() == "−y (right) [m]" and ax.get_ylabel() == "x (forward) [m]"
        plt.close(fig)

    def test_mask_greys_the_rest(self, grid):
        fig, ax = plt.subplots()
        mask = np.zeros(grid.shape, bool)
        mask[1, 1] = True
        vmpl.plot_bev_rgb(ax, np.ones(grid.shape + (3,)), grid, mask=mask, background=0.25)
        a = np.asarray(ax.images[-1].get_array())
        np.testing.assert_allclose(a[1, 1], 1.0)
        np.testing.assert_allclose(a[0, 0], 0.25)
        plt.close(fig)

    def test_exception(self, grid):
        fig, ax = plt.subplots()
        with pytest.raises(ValueError, match="must be"):
            vmpl.plot_bev_rgb(ax, np.zeros(grid.shape), grid)
        with pytest.raises(ValueError, match="mask"):
            vmpl.plot_bev_rgb(ax, np.zeros(grid.shape + (3,)), grid, mask=np.ones((2, 2), bool))
        plt.close(fig)
