"""Presets passed as objects: a hand-made tree reaches the functions that take a preset, and is used as given.

Each test changes one field of the ``lab`` tree and checks that the function read it (not the named preset's value),
and that the name and the named tree give the same result. The robot's footprint is one field of the rig.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
import torch

from creste_lab.config import CameraConfig, PipelineConfig, RigConfig, get_preset
from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
from creste_lab.planning.arcs import ArcPlannerConfig
from creste_lab.planning.navigator import NavigatorConfig, navigator_for_rig
from creste_lab.presets import PresetConfig, preset_config
from creste_lab.reward.config import reward_grid

LAB = preset_config("lab")


def _with_pipeline(tree: PresetConfig, **fields) -> PresetConfig:
    return tree.replace(pipeline=dataclasses.replace(tree.pipeline, **fields))


def _with_rig(tree: PresetConfig, **fields) -> PresetConfig:
    return _with_pipeline(tree, rig=dataclasses.replace(tree.pipeline.rig, **fields))


def test_get_preset_takes_the_tree():
    wide = _with_pipeline(LAB, bev=dataclasses.replace(LAB.pipeline.bev, fov_deg=90.0))
    assert get_preset(wide) is wide.pipeline and get_preset("lab") is get_preset(LAB) is LAB.pipeline


def test_sequence_demo_set_reads_the_trees_reward_branch():
    from creste_lab.reward.demos import sequence_demo_set

    demos = dataclasses.replace(LAB.reward.demos, horizon_poses=20)
    short = LAB.replace(reward=dataclasses.replace(LAB.reward, demos=demos))
    by_name = sequence_demo_set(sample_root(), SAMPLE_SEQUENCE, preset="lab", frames=[0, 8])
    by_tree = sequence_demo_set(sample_root(), SAMPLE_SEQUENCE, preset=LAB, frames=[0, 8])
    custom = sequence_demo_set(sample_root(), SAMPLE_SEQUENCE, preset=short, frames=[0, 8])
    assert [len(w.xy_ego) for w in by_name.windows] == [LAB.reward.demos.horizon_poses] * 2 == [50, 50]
    assert [len(w.xy_ego) for w in custom.windows] == [20, 20]  # the tree's horizon, not the lab preset's
    # the name and the named tree: the same windows, inputs and expert visits
    assert torch.equal(by_name.features, by_tree.features) and torch.equal(by_name.expert_visits, by_tree.expert_visits)
    assert [(w.frame, w.start_cell, w.goal_cell) for w in by_name.windows] == \
        [(w.frame, w.start_cell, w.goal_cell) for w in by_tree.windows]  # fmt: skip


def test_load_reward_model_reads_the_trees_fov():
    from creste_lab.eval.learned import load_reward_model
    from creste_lab.runtime.weights import lab_weights

    path = lab_weights("reward_gt")
    wide = _with_pipeline(LAB, bev=dataclasses.replace(LAB.pipeline.bev, fov_deg=90.0))
    named, tree, custom = (load_reward_model(path, p) for p in ("lab", LAB, wide))
    np.testing.assert_array_equal(named.valid_mask, tree.valid_mask)
    assert named.input_grid == tree.input_grid and named.reward_grid == tree.reward_grid
    np.testing.assert_array_equal(custom.valid_mask, reward_grid(wide.pipeline.bev).fov_mask())
    assert custom.valid_mask.sum() > named.valid_mask.sum()  # 90° instead of the lab preset's 70°


@pytest.mark.slow
def test_live_frames_render_the_trees_camera():
    from creste_lab.sim.generate import live_frames

    small = _with_pipeline(LAB, camera=CameraConfig(height_px=48, width_px=64))
    frame = next(live_frames(preset=small, num_frames=1))
    assert frame.image_rgb.shape == (48, 64, 3) and (frame.calib.width_px, frame.calib.height_px) == (64, 48)


class _Stop(Exception):
    pass


def _planned(monkeypatch, tmp_path, **kw):
    """The plan :func:`run_comparison` drives (its runs are not driven)."""
    import creste_lab.eval.commands as commands

    seen = {}

    def capture(plan, *args, **kwargs):
        seen["plan"] = plan
        raise _Stop

    monkeypatch.setattr(commands, "_drive_runs", capture)
    with pytest.raises(_Stop):
        commands.run_comparison(tmp_path, areas=("kamppi",), methods=("geometric",), long_mission=False, **kw)
    return seen["plan"]


def test_run_comparison_plans_on_the_trees_grid_and_footprint(monkeypatch, tmp_path):
    from creste_lab.eval.mission import MissionConfig

    named = _planned(monkeypatch, tmp_path, preset="lab")
    assert named.setup.pipeline is LAB.pipeline and named.setup.sensor.preset == "lab"
    assert named.setup.mission.navigator == NavigatorConfig()  # the lab rig's footprint is the planner's default
    big = _with_rig(_with_pipeline(LAB, bev=dataclasses.replace(LAB.pipeline.bev, rows=64, cols=64)),
                    footprint_radius_m=1.0)  # fmt: skip
    plan = _planned(monkeypatch, tmp_path, preset=big, goal_weight=0.05)
    assert plan.setup.pipeline.bev.grid.shape == (64, 64)
    assert plan.setup.mission.navigator.arcs.footprint_radius_m == 1.0
    assert plan.setup.mission.navigator.arcs.goal_weight == 0.05  # the rest of the planner as asked
    given = MissionConfig(navigator=NavigatorConfig(max_angular_speed_rps=0.5))
    plan = _planned(monkeypatch, tmp_path, preset=big, mission_config=given)
    assert plan.setup.mission.navigator.arcs.footprint_radius_m == 1.0
    assert plan.setup.mission.navigator.max_angular_speed_rps == 0.5


class TestRigFootprint:
    """The robot's size lives in the rig; the arc planner's default is the rig's."""

    def test_the_planner_default_is_the_rigs(self):
        assert ArcPlannerConfig().footprint_radius_m == RigConfig().footprint_radius_m == 0.36
        for name in ("lab", "paper"):
            assert preset_config(name).pipeline.rig.footprint_radius_m == ArcPlannerConfig().footprint_radius_m
        assert navigator_for_rig(RigConfig()) == NavigatorConfig()

    def test_the_footprint_must_cover_the_robot(self):
        RigConfig(footprint_radius_m=0.356)  # hypot(0.275, 0.225) = 0.3553
        with pytest.raises(ValueError, match=r"footprint_radius_m \(0.355 m\).*hypot\(robot_length_m / 2, "
                                             r"robot_width_m / 2\) = 0.3553 m"):  # fmt: skip
            RigConfig(footprint_radius_m=0.355)
        with pytest.raises(ValueError, match="0.6403 m"):
            RigConfig(robot_length_m=1.0, robot_width_m=0.8)  # a bigger robot needs a bigger circle
        RigConfig(robot_length_m=1.0, robot_width_m=0.8, footprint_radius_m=0.65)
        with pytest.raises(ValueError, match="robot_length_m and robot_width_m must be > 0"):
            RigConfig(robot_width_m=0.0)

    def test_records_without_the_field_read_the_default(self):
        d = get_preset("lab").to_dict()
        assert d["rig"]["footprint_radius_m"] == 0.36
        del d["rig"]["footprint_radius_m"]  # what the shipped exports record
        assert PipelineConfig.from_dict(d) == get_preset("lab")

    def test_navigator_for_rig(self, caplog):
        big = RigConfig(footprint_radius_m=1.0)
        nav = navigator_for_rig(big, NavigatorConfig(max_angular_speed_rps=0.5))
        assert nav.arcs.footprint_radius_m == 1.0 and nav.max_angular_speed_rps == 0.5
        assert nav.arcs == dataclasses.replace(ArcPlannerConfig(), footprint_radius_m=1.0)
        other = NavigatorConfig(arcs=ArcPlannerConfig(footprint_radius_m=0.5))
        with caplog.at_level(logging.WARNING, logger="creste_lab.planning.navigator"):
            assert navigator_for_rig(big, other).arcs.footprint_radius_m == 1.0
        assert "replaced by the rig's footprint_radius_m = 1.0" in caplog.text
