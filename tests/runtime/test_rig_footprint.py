"""The runtime plans with the footprint of the rig its encoder was exported for (``RigConfig.footprint_radius_m``)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from creste_lab.planning.arcs import ArcPlannerConfig
from creste_lab.planning.navigator import CostMap, NavigatorConfig
from creste_lab.runtime import CrestePipeline, RuntimeConfig

FP32 = RuntimeConfig(precision="fp32")


def _export_with_rig(src: Path, dst: Path, **rig) -> Path:
    """A copy of an encoder export whose recorded pipeline has these rig fields."""
    shutil.copytree(src, dst)
    path = dst / "contract.json"
    rec = json.loads(path.read_text())
    rec["pipeline"]["rig"].update(rig)
    path.write_text(json.dumps(rec))
    return dst


@pytest.fixture(scope="module")
def pipes(exports, tmp_path_factory) -> tuple[CrestePipeline, CrestePipeline]:
    """The lab rig's pipeline and the same encoder exported for a robot with a 1 m footprint circle."""
    big = _export_with_rig(exports[0], tmp_path_factory.mktemp("big") / "encoder", footprint_radius_m=1.0)
    return CrestePipeline.from_exports(*exports, FP32), CrestePipeline.from_exports(big, exports[1], FP32)


def test_the_pipeline_holds_the_rigs_footprint(pipes):
    lab, big = pipes
    assert lab.pipeline.rig.footprint_radius_m == ArcPlannerConfig().footprint_radius_m == 0.36
    assert lab.navigator == NavigatorConfig()  # the lab rig plans exactly as before
    assert big.pipeline.rig.footprint_radius_m == 1.0 and big.navigator.arcs.footprint_radius_m == 1.0
    # an explicit navigator keeps its other settings and gets the rig's footprint
    enc, rew = lab.encoder, lab.reward_net
    nav = CrestePipeline(enc, lab.contract, rew, big.pipeline, FP32, NavigatorConfig(max_angular_speed_rps=0.5)).navigator
    assert nav.arcs.footprint_radius_m == 1.0 and nav.max_angular_speed_rps == 0.5


def test_a_larger_footprint_blocks_the_arcs_near_an_obstacle(pipes):
    lab, big = pipes
    grid = lab.spec.grid
    lethal = np.zeros(grid.shape, bool)
    ij, inside = grid.world_to_index(np.array([[0.9, 0.7]]))  # 0.6 m from the straight arc's path
    assert inside.all()
    lethal[ij[0, 0], ij[0, 1]] = True
    cm = CostMap(np.zeros(grid.shape, np.float32), lethal, grid)
    carrot = np.array([6.0, 0.0])
    free, blocked = lab.plan(cm, carrot, 0.5), big.plan(cm, carrot, 0.5)
    straight = lab.arcs.straight_index
    assert free.mode == "arc" and free.arc_index == straight and free.scores is not None
    assert free.scores.free_length_m is not None and free.scores.free_length_m[straight] == lab.arcs.length_m[straight]
    # within 1 m of the cell from the first sample on: every arc is cut before it starts
    assert blocked.mode == "blocked" and blocked.scores is not None and not blocked.scores.feasible.any()
