"""The simulated operator on hand-made paths across the street crop (see conftest)."""

from __future__ import annotations

import numpy as np
import pytest

from creste_lab.reward.annotations import BAD, GOOD
from creste_lab.reward.annotator import SimulatedAnnotator
from creste_lab.reward.config import AnnotatorConfig
from creste_lab.reward.counterfactuals import CandidateSet

EXPERT = np.array([[1.0, 5.0], [9.0, 5.0]])  # along the south sidewalk


@pytest.fixture()
def op(street_crop):
    return SimulatedAnnotator(street_crop, AnnotatorConfig(cost_ratio=1.3))


def test_same_as_expert_is_good(op) -> None:
    d = op.judge(np.array([[1.0, 5.2], [9.0, 5.2]]), EXPERT)
    assert not d.bad and d.reasons == () and d.cost == pytest.approx(8.0) and d.expert_cost == pytest.approx(8.0)


def test_road_outside_a_crosswalk_is_bad(op) -> None:
    d = op.judge(np.array([[1.0, 5.0], [5.0, 5.0], [5.0, 9.0]]), np.array([[1.0, 5.0], [11.0, 5.0], [11.0, 9.0]]))
    assert d.bad and "road" in d.reasons


def test_crossing_on_the_crosswalk_is_good(op) -> None:
    path = np.array([[1.0, 5.0], [11.0, 5.0], [11.0, 9.0]])
    d = op.judge(path, path)
    assert not d.bad


def test_lethal_pole_is_bad(op) -> None:
    d = op.judge(np.array([[12.0, 5.0], [18.0, 5.0]]), np.array([[12.0, 4.5], [18.0, 4.5]]))
    assert d.bad and d.reasons == ("lethal",) and d.cost == np.inf


def test_costly_detour_on_grass_is_bad(op) -> None:
    d = op.judge(np.array([[1.0, 5.0], [1.0, 2.0], [9.0, 2.0], [9.0, 5.0]]), EXPERT)
    assert d.bad and d.reasons == ("costly",) and d.cost > 1.3 * d.expert_cost
    # a short hop onto the grass stays under the ratio
    d2 = op.judge(np.array([[1.0, 5.0], [5.0, 3.9], [9.0, 5.0]]), EXPERT)
    assert not d2.bad


def test_a_long_stretch_on_grass_beside_paving_is_offpath(street_crop) -> None:
    rule = SimulatedAnnotator(street_crop, AnnotatorConfig(cost_ratio=1.3, offpath_run_m=5.0))
    long_cut = np.array([[1.0, 5.0], [1.0, 2.0], [9.0, 2.0], [9.0, 5.0]])  # 8 m on grass, the sidewalk 2 m away
    assert rule.judge(long_cut, EXPERT).reasons == ("costly", "offpath")
    short_cut = np.array([[1.0, 5.0], [3.0, 3.5], [5.0, 3.5], [7.0, 5.0], [9.0, 5.0]])  # 3.7 m on grass: costly only
    assert rule.judge(short_cut, EXPERT).reasons == ("costly",)
    # 8 m on grass 3.5 m from the sidewalk: no paving within 3 m of the stretch (a park path is allowed)
    far = np.array([[1.0, 0.5], [9.0, 0.5]])
    assert "offpath" not in rule.judge(far, far).reasons
    assert SimulatedAnnotator(street_crop, AnnotatorConfig(cost_ratio=1.3)).judge(long_cut, EXPERT).reasons == ("costly",)


def test_leaving_the_raster_is_lethal(op) -> None:
    assert op.judge(np.array([[1.0, 5.0], [1.0, -3.0]]), EXPERT).reasons == ("lethal",)


def test_annotate_in_the_ego_frame(op) -> None:
    pose = np.array([1.0, 5.0, 0.0])  # facing east on the sidewalk; ego +y = north = towards the road
    expert = np.array([[0.0, 0.0], [8.0, 0.0]])
    cands = CandidateSet(expert, np.stack([[[0.0, 0.0], [4.0, 0.1], [8.0, 0.0]], [[0.0, 0.0], [4.0, 2.0], [8.0, 0.0]]]), "paper")
    ann = op.annotate("street_r000", 3, pose, cands)
    assert ann.labels.tolist() == [GOOD, GOOD, BAD]
    assert "road" in ann.reasons[2] and ann.reasons[1] == () and ann.key == ("street_r000", 3)


def test_config_validation(street_crop) -> None:
    with pytest.raises(ValueError, match="cost_ratio"):
        SimulatedAnnotator(street_crop, AnnotatorConfig(cost_ratio=0.5))
