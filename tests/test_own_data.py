"""Your own robot data through the stages: a sequence without ground truth is trained on, labelled by a person,
retrained and driven by the runtime, and the stage packages never import the simulator."""

from __future__ import annotations

import ast
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from creste_lab.data.coda import CodaDataset
from creste_lab.data.groundtruth import has_ground_truth
from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
from creste_lab.reward.counterfactuals import lateral_detour

CORE = ("labels", "encoder", "reward", "planning", "runtime", "data")
PACKAGE = Path(__file__).resolve().parents[1] / "creste_lab"


def _imported_modules(path: Path) -> set[str]:
    """Every module an ``import`` or ``from … import`` names in a file, lazy imports inside functions included."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the file's package
                base = path.relative_to(PACKAGE.parent).with_suffix("").parts[: -node.level]
                mod = ".".join(base + ((node.module,) if node.module else ()))
            else:
                mod = node.module or ""
            names.add(mod)
            names.update(f"{mod}.{a.name}" for a in node.names)
    return names


def _stage_files_importing(packages: tuple[str, ...]) -> dict[str, list[str]]:
    """Core-stage files that import any of ``packages`` (or their sub-modules): file → the modules it names."""
    offenders = {}
    for stage in CORE:
        for f in sorted((PACKAGE / stage).rglob("*.py")):
            bad = sorted(m for m in _imported_modules(f) if any(m == p or m.startswith(p + ".") for p in packages))
            if bad:
                offenders[f.relative_to(PACKAGE).as_posix()] = bad
    return offenders


def test_core_stages_never_import_the_simulator():
    offenders = _stage_files_importing(("creste_lab.sim",))
    assert not offenders, f"core stages import the simulator: {offenders}"
    # and the text, as a reader greps it
    text = [f for s in CORE for f in (PACKAGE / s).rglob("*.py") if "creste_lab.sim" in f.read_text()]
    assert not text, text


def test_core_stages_never_import_the_layers_above_them():
    """Nor the benchmark, the figures, the demo or the commands (docs/conventions.md, "How the package is layered")."""
    above = ("creste_lab.eval", "creste_lab.viz", "creste_lab.demo", "creste_lab.cli", "creste_lab.commands")
    offenders = _stage_files_importing(above)
    assert not offenders, f"core stages import the layers above them: {offenders}"
    assert "creste_lab.sim.generate" in _imported_modules(PACKAGE / "demo.py")  # the scan sees lazy imports


def test_core_stages_import_with_the_simulator_blocked():
    modules = sorted(".".join(f.relative_to(PACKAGE.parent).with_suffix("").parts)
                     for s in CORE for f in (PACKAGE / s).rglob("*.py") if f.name != "__init__.py")  # fmt: skip
    code = (
        "import importlib, sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'creste_lab.sim' or name.startswith('creste_lab.sim.'):\n"
        "            raise ImportError('blocked ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "print(len([m for m in sys.modules if m.startswith('creste_lab.sim')]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "0"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """The bundled sample without its ground truth and generator metadata: what a user's CODa folder holds."""
    root = tmp_path_factory.mktemp("own") / "coda"
    shutil.copytree(sample_root(), root, ignore=shutil.ignore_patterns("sim_gt", "meta", "manifest.json"))
    assert not has_ground_truth(root, SAMPLE_SEQUENCE) and CodaDataset(root).sequences() == [SAMPLE_SEQUENCE]
    return root


@pytest.mark.slow
def test_train_label_retrain_and_run_without_ground_truth(recorded, tmp_path):
    from creste_lab.commands.runtime import run
    from creste_lab.reward.annotations import AnnotationStore
    from creste_lab.reward.demos import rasterise_path, sequence_demo_set
    from creste_lab.reward.train import load_checkpoint, predict_reward
    from creste_lab.runtime import CrestePipeline, RuntimeConfig
    from creste_lab.runtime.weights import (
        distill_runtime_reward,
        encoder_window_features,
        lab_weights,
        train_runtime_reward,
    )
    from creste_lab.viz.drawing import save_drawn_counterfactual

    pairs = [(recorded, SAMPLE_SEQUENCE)]
    with pytest.raises(ValueError, match="no ground truth.*features="):
        sequence_demo_set(recorded, SAMPLE_SEQUENCE)
    with pytest.raises(ValueError, match="distill_runtime_reward: .* has no ground truth"):
        distill_runtime_reward(lab_weights("encoder"), pairs, tmp_path / "d", {"reward": lab_weights("reward_gt")})

    # 1. train on the recorded drive, inputs = the encoder's y_bev: Phase I, and Phase III with no labels yet
    rep1 = train_runtime_reward(lab_weights("encoder"), pairs, tmp_path / "first", every=4, rounds=1, quick=True,
                                progress=False)  # fmt: skip
    assert rep1["windows"] >= 15 and rep1["annotated_windows"] == 0 and rep1["bad_counterfactuals"] == 0
    assert rep1["to_label"] and all(k.startswith(f"{SAMPLE_SEQUENCE}:") for k in rep1["to_label"])  # for the person

    # 2. label: a person draws a detour on four frames, through the viewer's own saving function
    store = AnnotationStore(tmp_path / "labels")
    pipe = CrestePipeline.from_exports(lab_weights("encoder"), None, RuntimeConfig(precision="fp32"))
    demos = sequence_demo_set(recorded, SAMPLE_SEQUENCE, frames=[0, 8, 16, 24],
                              features=encoder_window_features(pipe, recorded, SAMPLE_SEQUENCE))  # fmt: skip
    assert demos.cost is None
    drawn = {}
    for w in demos.windows:
        drawn[w.frame] = lateral_detour(w.path_ego, 2.5, leave_after_m=1.0)
        save_drawn_counterfactual(store, w.sequence, w.frame, w.path_ego, drawn[w.frame], annotator="tester",
                                  pose_xyyaw=w.pose_xyyaw)  # fmt: skip
    assert len(store) == 4

    # 3. retrain: Phase I again, then Phase III on the person's labels (no simulated operator anywhere)
    rep2 = train_runtime_reward(lab_weights("encoder"), pairs, tmp_path / "second", every=4, rounds=1, quick=True,
                                annotations=store.root, progress=False)  # fmt: skip
    assert rep2["annotated_windows"] == 4 and rep2["windows"] == rep1["windows"]
    rec = json.loads((tmp_path / "second" / "reward" / "reward.json").read_text())
    assert rec["extra"]["annotator"] == "the annotation store (a person)"
    # on the encoder's y_bev Phase III keeps Phase I's gradient-penalty weight (the preset's 0.01 was measured on
    # ground-truth classes; with it these four detours moved the reward by 0.06 on average, below the 0.1 asked below)
    # and ranks by mean reward per cell (with returns per expert cell a longer detour can be ordered below the expert
    # by lowering the whole map: on two of eight seed × encoder runs the detours then moved the wrong way)
    stored = rec["config"]
    assert stored["active"]["phase3_grad_penalty_weight"] is None and stored["irl"]["grad_penalty_weight"] == 1.0
    assert stored["irl"]["cf_rank_per_cell"] is True
    assert len(rep2["to_label"]) < len(rep1["to_label"])  # the labelled windows are no longer asked about
    phase1 = load_checkpoint(tmp_path / "second" / "reward_nocf")
    torch.testing.assert_close(phase1.state_dict(), load_checkpoint(tmp_path / "first" / "reward_nocf").state_dict())

    # the counterfactuals' effect: Phase III with the person's labels against the same Phase III without any (the first
    # run: same windows, seed and settings, an empty store), along the drawn detour relative to the expert
    r0 = predict_reward(load_checkpoint(tmp_path / "first" / "reward"), demos.features)
    r3 = predict_reward(load_checkpoint(tmp_path / "second" / "reward"), demos.features)
    gaps = []
    for k, w in enumerate(demos.windows):
        on_expert = rasterise_path(w.path_ego, demos.grid) > 0
        on_drawn = (rasterise_path(drawn[w.frame], demos.grid) > 0) & ~on_expert
        z0, z3 = ((r[k] - r[k].mean()) / r[k].std() for r in (r0, r3))
        gaps.append(float((z3[on_expert].mean() - z3[on_drawn].mean()) - (z0[on_expert].mean() - z0[on_drawn].mean())))
    assert np.mean(gaps) > 0.1 and sum(g > 0 for g in gaps) >= 3, gaps

    # 4. run: the deployed chain on the recorded folder with the retrained reward, guided by the recorded drive
    run(source="coda", data=recorded, out=tmp_path / "run", reward=tmp_path / "second" / "reward", precision="fp32",
        max_frames=6, progress=False)  # fmt: skip
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["processed"] == 6 and not report["skipped"]


@pytest.mark.slow
def test_the_viewer_labels_and_retrains_a_sequence_without_ground_truth(recorded, tmp_path):
    from creste_lab.reward.annotations import BAD
    from creste_lab.viz.inspector import Inspector

    ins = Inspector(recorded, store_root=tmp_path / "store", background=False)
    try:
        assert ins.gt is None and "terrain (ground truth)" not in ins.layers and ins.learned is not None
        assert ins.retrain_button.visible  # the recorded drive is the expert, the encoder's y_bev the input
        frame = 30
        ins.show_frame(frame)
        T, z = ins.T_world_lidar(frame), ins._ground_z(frame)
        for x, y in ((2.5, 1.0), (5.0, 2.5), (7.0, 1.0)):  # a click on the ground, seen from behind the robot
            target = np.r_[T[:2, 3] + x * T[:2, 0] + y * T[:2, 1], z]
            origin = np.r_[T[:2, 3] - 4.0 * T[:2, 0], z + 6.0]
            assert "waypoint" in ins.click(origin, (target - origin) / np.linalg.norm(target - origin))
        assert "saved" in ins.save_drawing()
        assert ins.store.load(SAMPLE_SEQUENCE, frame).labels.tolist()[-1] == BAD
        assert "retrained" in ins.retrain()
        rgb, grid = ins.layers["reward (retrained)"](frame)
        assert grid.shape == ins.learned.reward_grid.shape and rgb.std() > 0
    finally:
        ins.stop()
