"""The headless commands end to end on the embedded world (quick settings, a few windows)."""

from __future__ import annotations

import csv
import json
import math

import pytest

from creste_lab.commands.reward import counterfactuals, eval_reward, train_reward
from creste_lab.reward.annotations import AnnotationStore
from creste_lab.reward.train import load_checkpoint


@pytest.mark.slow
def test_train_counterfactuals_retrain_evaluate(tmp_path) -> None:
    common = {"preset": "lab", "areas": ("kamppi",), "max_windows": 8, "quick": True}
    p1 = train_reward(tmp_path / "phase1", epochs=1, progress=False, **common)
    assert (p1 / "reward.safetensors").is_file() and (p1 / "metrics.csv").is_file()
    irl1 = json.loads((p1 / "config.json").read_text())["reward"]["irl"]
    assert irl1["alpha"] == 0.0 and irl1["grad_penalty_weight"] == 1.0  # without labels: Phase I's settings
    load_checkpoint(p1)

    store = counterfactuals(tmp_path / "cf", checkpoint=p1, threshold_m=-1.0, max_samples=2, **common)
    anns = list(AnnotationStore(store))
    assert len(anns) == 2 and all(a.annotator == "simulated" and len(a.trajectories) == 11 for a in anns)

    p3 = train_reward(tmp_path / "phase3", epochs=1, annotations=store, progress=False, **common)
    irl3 = json.loads((p3 / "config.json").read_text())["reward"]["irl"]
    assert irl3["alpha"] == 0.0 and irl3["cf_rank_weight"] == 1.0  # the lab preset's Phase III: the ranking term
    assert irl3["grad_penalty_weight"] == 0.01  # and its gradient-penalty weight
    rank = [float(row["rank_loss"]) for row in csv.DictReader((p3 / "metrics.csv").read_text().splitlines())]
    assert rank and all(math.isfinite(v) and v > 0 for v in rank)  # the ranking term was trained on

    rep = eval_reward(p3, preset="lab", areas=("kaisaniemi",), max_windows=4, quick=True, out=tmp_path / "eval.json")
    assert rep["n_samples"] == 4 and 0.0 <= rep["expert_match_rate"] <= 1.0
    assert rep["cf_pairs"] == 0 or 0.0 <= rep["cf_ranking_accuracy"] <= 1.0
    assert math.isfinite(rep["mean_hausdorff_m"]) and (tmp_path / "eval.json").is_file()
