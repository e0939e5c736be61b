"""The linear-probe protocol: the fit, the cell collection, the report, the teacher's LiDAR lift."""

from __future__ import annotations

import numpy as np
import pytest

from creste_lab.eval.probe import (
    PROBE_TASKS,
    ProbeCells,
    fit_linear_probe,
    pooled,
    probe_cells,
    probe_report,
    range_features,
    subset,
    teacher_bev,
)
from creste_lab.geometry import BevGrid
from creste_lab.reward.evaluate import CLASS_GROUPS, pairwise_auc
from creste_lab.sim.scene import Terrain

PAVED, GRASS, ROAD = (list(CLASS_GROUPS).index(g) for g in ("paved", "grass", "road"))


def _cells(n: int, sep: float, seed: int) -> ProbeCells:
    """Cells whose feature 0 moves with the class (paved 0, grass +sep, road -sep) plus two noise channels."""
    rng = np.random.default_rng(seed)
    g = rng.choice([PAVED, GRASS, ROAD], size=n)
    f0 = np.where(g == GRASS, sep, np.where(g == ROAD, -sep, 0.0))
    x = np.c_[f0 + rng.standard_normal(n), rng.standard_normal((n, 2))].astype(np.float32)
    return ProbeCells(x, g.astype(np.int64), rng.uniform(0, 12, (n, 2)).astype(np.float32))


def test_probe_finds_the_informative_channel_and_scores_like_the_bayes_rule():
    tr, te = _cells(4000, 2.0, 0), _cells(4000, 2.0, 1)
    rep = probe_report(tr, {"test": te})
    # the Bayes-optimal score for paved vs road is -x0; its AUC on the test cells
    k = np.isin(te.group, [PAVED, ROAD])
    bayes = pairwise_auc(-(-te.features[k, 0])[te.group[k] == PAVED], (-te.features[k, 0])[te.group[k] == ROAD])
    assert rep["paved vs road"]["test"] == pytest.approx(bayes, abs=0.01) and bayes > 0.9
    assert rep["paved vs grass/dirt"]["test"] > 0.9
    assert rep["paved vs road"]["cells test"] == k.sum()
    assert "grass vs dirt" not in rep  # no dirt cells to fit it on


def test_probe_on_noise_is_at_chance_and_position_only_sees_position():
    tr, te = _cells(3000, 0.0, 2), _cells(3000, 0.0, 3)
    rep = probe_report(tr, {"test": te})
    assert abs(rep["paved vs road"]["test"] - 0.5) < 0.05
    pos = range_features(tr)
    assert pos.features.shape == (len(tr.group), 3)
    np.testing.assert_allclose(pos.features[:, 2], np.hypot(*tr.xy_m.T), rtol=1e-6)


def test_fit_is_balanced_and_rejects_one_class():
    rng = np.random.default_rng(0)
    y = rng.random(2000) < 0.05  # rare positives
    x = (y + 0.8 * rng.standard_normal(2000))[:, None]
    p = fit_linear_probe(x, y)
    # balanced: the decision threshold sits half-way between the class means (0 and 1), not near the positives
    threshold = p.mean[0] - p.bias * p.std[0] / p.weight[0]
    assert threshold == pytest.approx(0.5, abs=0.15)
    with pytest.raises(ValueError, match="both classes"):
        fit_linear_probe(x, np.zeros(2000, bool))
    with pytest.raises(ValueError, match=r"\(N, C\)"):
        fit_linear_probe(x[:, 0], y)


def test_probe_cells_keeps_fov_cells_in_order():
    f = np.arange(2 * 3 * 2 * 2, dtype=np.float32).reshape(2, 3, 2, 2)
    terr = np.array([[[Terrain.SIDEWALK, Terrain.ROAD], [Terrain.GRASS, Terrain.UNKNOWN]]] * 2, np.uint8)
    fov = np.array([[True, False], [True, True]])
    xy = np.arange(8, dtype=np.float64).reshape(2, 2, 2)
    c = probe_cells(f, terr, fov, xy)
    assert c.features.shape == (6, 3)
    np.testing.assert_array_equal(c.features[0], f[0, :, 0, 0])
    np.testing.assert_array_equal(c.features[5], f[1, :, 1, 1])
    assert c.group.tolist() == [PAVED, GRASS, -1] * 2
    np.testing.assert_array_equal(c.xy_m[3], xy[0, 0])
    both = pooled([c, subset(c, c.group >= 0)])
    assert len(both.group) == 10
    with pytest.raises(ValueError, match="do not fit"):
        probe_cells(f, terr[:1], fov, xy)


class _ConstTeacher:
    """Stands in for the ViT: every patch of an 4×5 grid carries (row, col)."""

    def input_size(self, height_px, width_px, *, scale=1.0, stride=14):
        return 56, 70

    def features(self, image_rgb, input_hw=None, stride=14):
        from creste_lab.labels.teacher import TeacherFeatures

        r, c = np.meshgrid(np.arange(4), np.arange(5), indexing="ij")
        return TeacherFeatures(np.stack([r, c], -1).astype(np.float32), (56, 70))


def test_teacher_bev_puts_each_return_in_its_cell_with_its_patch():
    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
    from creste_lab.geometry import project_lidar_to_image

    frame = CodaDataset(sample_root()).frame(SAMPLE_SEQUENCE, 0)
    grid = BevGrid(rows=64, cols=128, resolution_m=0.2, x_max_m=12.8, y_max_m=12.8)
    m = teacher_bev(frame, _ConstTeacher(), grid)
    assert m.shape == (2, 64, 128)
    cal = frame.calib
    proj = project_lidar_to_image(frame.points_lidar, cal.K, cal.T_rect_lidar, cal.height_px, cal.width_px)
    rc, inside = grid.world_to_index(frame.points_lidar[proj.kept, :2].astype(np.float64))
    cells = {tuple(v) for v in rc[inside]}
    assert len(cells) > 50
    observed = np.zeros((64, 128), bool)
    observed[tuple(np.array(sorted(cells)).T)] = True
    # returns high in the image (far) come from upper patch rows: the mean patch row falls with the range
    near, far = observed & (grid.cell_centres()[..., 0] < 4), observed & (grid.cell_centres()[..., 0] > 8)
    assert m[0][near].mean() > m[0][far].mean()
    assert np.all(m[:, ~observed] == 0)
    assert np.all((m[0][observed] >= 0) & (m[0][observed] <= 3)) and np.all(m[1][observed] <= 4)


def test_tasks_name_known_groups():
    for neg, pos in PROBE_TASKS.values():
        assert set(neg) | set(pos) <= set(CLASS_GROUPS) and not set(neg) & set(pos)


def test_student_semantic_bev_lifts_the_semantic_head():
    import torch

    from creste_lab.config import get_preset
    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
    from creste_lab.encoder.commands import load_run
    from creste_lab.encoder.model import feature_p2p
    from creste_lab.encoder.targets import sparse_depth_image
    from creste_lab.eval.probe import student_semantic_bev

    model = load_run(None, preset="lab")
    # the untrained depth head puts every pixel ~13 m away, mostly off the grid: lift at 6 m instead
    model.lift_depth = lambda out, depth_m: (torch.full_like(out.depth_m, 6.0), out.depth_probs)
    frame = CodaDataset(sample_root()).frame(SAMPLE_SEQUENCE, 0)
    rgb = torch.from_numpy(frame.image_rgb).permute(2, 0, 1)[None].float() / 255
    depth = torch.from_numpy(sparse_depth_image(frame))[None, None]
    p2p = torch.from_numpy(feature_p2p(frame.calib, model.cfg.rgbd.feature_downsample))[None].float()
    m = student_semantic_bev(model, rgb, depth, p2p)
    grid = get_preset("lab").bev.grid
    assert m.shape == (1, model.cfg.rgbd.teacher_channels, grid.rows, grid.cols)
    filled = (m.abs().sum(1) > 0)[0]
    assert 0 < filled.float().mean() < 1  # the lift covers part of the grid, the rest stays 0
    with torch.inference_mode():
        sem = model.rgbd(rgb, depth).semantic
    # a cell's value is the head's outputs' weighted sum over max(1, total weight) (the reference's "mean"
    # splat): inside their range widened to 0, channel by channel
    lo, hi = sem.amin(dim=(0, 2, 3)).clamp(max=0), sem.amax(dim=(0, 2, 3)).clamp(min=0)
    v = m[0][:, filled]
    assert torch.all(v >= lo[:, None] - 1e-5) and torch.all(v <= hi[:, None] + 1e-5)


class _PositiveTeacher(_ConstTeacher):
    """Patch features 1 + row, never 0, so a LiDAR-lifted map is non-zero exactly where a return lands."""

    def features(self, image_rgb, input_hw=None, stride=14):
        from creste_lab.labels.teacher import TeacherFeatures

        f = super().features(image_rgb, input_hw, stride)
        return TeacherFeatures(1.0 + f.features[..., :1], f.input_hw)


def test_return_cells_mark_exactly_the_cells_a_lidar_lifted_map_fills():
    from creste_lab.config import get_preset
    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
    from creste_lab.eval.probe import sequence_return_cells
    from creste_lab.reward.config import reward_grid

    spec = reward_grid(get_preset("lab").bev)
    cells = sequence_return_cells(sample_root(), SAMPLE_SEQUENCE, spec, every=40)
    fov = spec.fov_mask()
    frames = [CodaDataset(sample_root()).frame(SAMPLE_SEQUENCE, k) for k in (0, 40)]
    filled = np.concatenate([(teacher_bev(f, _PositiveTeacher(), spec.grid)[0] > 0)[fov] for f in frames])
    assert cells.features.shape == (2 * int(fov.sum()), 1)
    np.testing.assert_array_equal(cells.features[:, 0] > 0, filled)
    assert 0.02 < filled.mean() < 0.5  # a 32-beam LiDAR sees a minority of the FOV cells


def test_ground_lift_agrees_with_the_lidar_lift_of_returns_on_the_ground_and_fills_every_seen_cell():
    import dataclasses

    from creste_lab.config import get_preset
    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
    from creste_lab.eval.probe import ground_lift, lidar_lift

    frame = CodaDataset(sample_root()).frame(SAMPLE_SEQUENCE, 0)
    grid = BevGrid(rows=64, cols=128, resolution_m=0.2, x_max_m=12.8, y_max_m=12.8)
    z = -get_preset("lab").rig.lidar_height_m
    centres = grid.cell_centres()
    # one synthetic return at every cell's ground point: the LiDAR lift keeps only the z-buffer's winners
    xy = centres.reshape(-1, 2)
    on_ground = dataclasses.replace(frame, points_lidar=np.c_[xy, np.full(len(xy), z), np.zeros(len(xy))].astype(np.float32))
    r, c = np.meshgrid(np.arange(16), np.arange(19), indexing="ij")
    feats = np.stack([r + 1, c + 1], -1).astype(np.float32)  # (feature row + 1, feature column + 1): never 0
    lifted, sampled = lidar_lift(on_ground, feats, grid), ground_lift(frame, feats, grid, z)
    assert sampled.shape == (2, 64, 128)
    by_lidar, seen = lifted[0] > 0, sampled[0] > 0
    np.testing.assert_array_equal(sampled[:, by_lidar], lifted[:, by_lidar])
    assert np.all(by_lidar <= seen) and seen.sum() > 1.5 * by_lidar.sum()  # far cells share pixels: sampling fills them
    assert not seen[centres[..., 0] < 0].any() and np.all(sampled[:, ~seen] == 0)  # nothing behind the camera
    ahead = (np.abs(centres[..., 1]) < 0.15) & (centres[..., 0] > 2) & (centres[..., 0] < 12)
    assert seen[ahead].all()
    order = np.argsort(centres[..., 0][ahead])
    rows = sampled[0][ahead][order]
    assert np.all(np.diff(rows) <= 0) and rows[0] > rows[-1]  # farther ground is seen higher in the image
