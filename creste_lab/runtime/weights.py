"""The small ``lab`` weights the project trains itself and ships, and the functions that reproduce them.

Layout (``creste_lab/weights/lab/``, installed with the package):

- ``encoder/`` — an encoder export (:func:`creste_lab.encoder.export.export_encoder`): ``contract.json``
  and ``model.safetensors`` stored in float16 (:func:`pack_export`; loading casts back to float32);
- ``reward/`` — the MS-FCN trained by counterfactual IRL (Phases I–III) on that encoder's ``y_bev``;
- ``reward_nocf/`` — the same reward after Phase I only (no counterfactuals);
- ``reward_gt/``, ``reward_gt_nocf/`` — the MS-FCN after Phase III and after Phase I, trained on the
  *ground-truth* structured BEV of the training areas (the closed-loop benchmark's learned rows,
  ``creste-lab evaluate``);
- ``provenance.json`` — the commands and the data that produced them, their held-out metrics, and under
  ``sha256`` the digest of every shipped file (:func:`lab_weight_hashes`). :func:`lab_weights` checks a
  part's files against it and refuses a modified or partial copy; after re-training or re-packing,
  :func:`update_lab_hashes` (``python -m creste_lab.runtime.weights``) records the new digests.

:func:`train_runtime_reward` is the reward half of the recipe: expert windows of generated sequences
whose inputs are the *encoder's* structured BEV of each window's first frame (what the robot perceives,
not the ground truth), then the active-learning loop with the simulated operator.
:func:`distill_runtime_reward` is the alternative the measurements favour on the lab encoder: the same windows, with
the reward network fitted to a reward already learned by counterfactual IRL on the structured ground-truth BEV
(:mod:`creste_lab.reward.distill`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from safetensors.torch import save

from creste_lab.data.atomic import atomic_save_json, atomic_write_bytes, file_sha256
from creste_lab.encoder.export import load_safetensors
from creste_lab.runtime.pipeline import CrestePipeline, RuntimeConfig

if TYPE_CHECKING:  # for annotations only; the functions import them where they use them
    from creste_lab.data.groundtruth import WorldCrop
    from creste_lab.presets import PresetConfig
    from creste_lab.reward.config import RewardConfig
    from creste_lab.reward.demos import DemoSet

__all__ = ["WEIGHTS_ROOT", "lab_weights", "lab_weight_hashes", "update_lab_hashes", "pack_export", "encoder_window_features",
           "train_runtime_reward", "distill_runtime_reward", "score_rewards"]

log = logging.getLogger(__name__)

WEIGHTS_ROOT = Path(__file__).resolve().parents[1] / "weights"
"""Where shipped weights live inside the package."""

LAB_PARTS = ("encoder", "reward", "reward_nocf", "reward_gt", "reward_gt_nocf")
"""The shipped parts of the ``lab`` weights."""

_SHIPPED = ("*/*.json", "*/*.safetensors", "*.md")
"""Files of ``weights/lab`` installed with the package (``pyproject.toml``'s package data), ``provenance.json`` aside."""


def lab_weights(part: str = "encoder") -> Path:
    """Folder of a shipped ``lab`` part: ``"encoder"``, ``"reward"``, ``"reward_nocf"``, ``"reward_gt"`` or ``"reward_gt_nocf"``.

    Raises:
        FileNotFoundError: the part is not shipped in this install (with the command that makes it).
    """
    if part not in LAB_PARTS:
        raise ValueError(f"lab_weights: part must be one of {LAB_PARTS}, got {part!r}")
    p = WEIGHTS_ROOT / "lab" / part
    marker = p / ("contract.json" if part == "encoder" else "reward.json")
    if not marker.is_file():
        raise FileNotFoundError(f"no shipped lab {part} weights at {p}; make them with `creste-lab train-runtime-weights` "
                                "(see creste_lab/runtime/weights.py)")  # fmt: skip
    _check_hashes(WEIGHTS_ROOT / "lab", part)
    return p


def lab_weight_hashes(root: str | Path | None = None) -> dict[str, str]:
    """``{path relative to root: sha256}`` of every shipped file of the lab weights (default root ``WEIGHTS_ROOT/lab``)."""
    root = WEIGHTS_ROOT / "lab" if root is None else Path(root)
    files = sorted({f for pattern in _SHIPPED for f in root.glob(pattern) if f.is_file() and f.name != "provenance.json"})
    return {f.relative_to(root).as_posix(): file_sha256(f) for f in files}


def update_lab_hashes(root: str | Path | None = None) -> Path:
    """Record :func:`lab_weight_hashes` as ``provenance.json``'s ``sha256`` (the rest of the file is kept); returns its path."""
    root = WEIGHTS_ROOT / "lab" if root is None else Path(root)
    path = root / "provenance.json"
    rec = json.loads(path.read_text()) if path.is_file() else {}
    rec["sha256"] = lab_weight_hashes(root)
    return atomic_save_json(path, rec, indent=1, sort_keys=False)


def _check_hashes(root: Path, part: str) -> None:
    """Refuse a part whose files differ from the digests in ``root/provenance.json`` (naming the file)."""
    path = root / "provenance.json"
    try:
        recorded = json.loads(path.read_text())["sha256"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: no readable 'sha256' table to check the shipped weights against ({type(e).__name__}: {e}); "
                         "record it with update_lab_hashes()") from e  # fmt: skip
    mine = {rel: d for rel, d in recorded.items() if rel.startswith(f"{part}/")}
    if not mine:
        raise ValueError(f"{path}: lists no sha256 of the {part!r} files; record them with update_lab_hashes()")
    fix = "reinstall creste-lab, or after re-training run `python -m creste_lab.runtime.weights` to record the new digests"
    for rel, want in sorted(mine.items()):
        f = root / rel
        if not f.is_file():
            raise FileNotFoundError(f"{f}: listed in {path} but missing (a partial copy of the shipped weights); {fix}")
        got = _cached_sha256(str(f), f.stat().st_size, f.stat().st_mtime_ns)
        if got != want:
            raise ValueError(f"{f}: sha256 {got[:12]}… differs from {want[:12]}… recorded in {path} (a modified or "
                             f"corrupted copy of the shipped weights); {fix}")  # fmt: skip


@functools.lru_cache(maxsize=64)
def _cached_sha256(path: str, size: int, mtime_ns: int) -> str:
    """:func:`file_sha256`, once per (file, size, modification time): loading a part twice hashes it once."""
    return file_sha256(path)


def pack_export(src: str | Path, dst: str | Path, *, dtype: torch.dtype = torch.float16) -> Path:
    """Copy an encoder export with its floating-point tensors stored as ``dtype`` (half the size for fp16).

    ``load_exported`` reads either: ``load_state_dict`` casts into the float32 parameters.
    """
    src, dst = Path(src), Path(dst)
    sd = load_safetensors(src / "model.safetensors")
    packed = {k: (v.to(dtype) if v.is_floating_point() else v).contiguous() for k, v in sd.items()}
    dst.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(dst / "model.safetensors", save(packed))
    shutil.copyfile(src / "contract.json", dst / "contract.json")
    return dst


def encoder_window_features(pipeline, root: str | Path, sequence: str):
    """``window → (C, H, W)`` float16 reward input from the runtime's encoder on the window's first frame.

    Half precision halves the memory of a large runtime set (5,000 windows of a 100-channel ``y_bev`` on the
    64 × 128 reward grid: 8 GB instead of 16 GB); the reward casts each batch back to float32.
    """
    from creste_lab.data.coda import CodaDataset
    from creste_lab.reward.bev_inputs import reward_input_from_bev

    ds = CodaDataset(root)

    def features(window) -> torch.Tensor:
        frame = ds.frame(sequence, int(window.frame))
        y = pipeline.perceive(*pipeline.preprocess(frame))
        return reward_input_from_bev(y, pipeline.spec)[0].cpu().half()

    return features


def train_runtime_reward(encoder_dir: str | Path, sequences: Sequence[tuple[str | Path, str]], out_dir: str | Path, *,
                         preset: str | PresetConfig = "lab", every: int = 2, seed: int = 0, quick: bool | None = None,
                         rounds: int | None = None,
                         heldout: Sequence[tuple[str | Path, str]] = (), annotations: str | Path | None = None,
                         config: RewardConfig | None = None, progress: bool = True) -> dict:  # fmt: skip
    """Train the runtime's reward on the encoder's output: Phase I (→ ``reward_nocf/``) and Phases II–III (→ ``reward/``).

    The expert of every window is the recorded drive (the sequence's poses), its input the encoder's ``y_bev`` of the
    window's first frame: nothing here needs ground truth. Who labels Phase II's counterfactuals depends on the data:

    - every sequence has ground truth (generated by ``creste-lab sim generate``): the simulated operator, against
      each sequence's world crop (:class:`~creste_lab.reward.annotator.WorldAnnotator`);
    - otherwise (your own drives): a person. Phase III trains on the labels in ``annotations`` (the viewer's store,
      ``creste-lab view --data DIR``), and the windows Phase II would have asked about are listed in the report's
      ``to_label`` for the next labelling session. Windows start at every ``every``-th frame and at every frame the
      store annotates, so each label is used.

    Phase III trains with Phase I's gradient-penalty weight here and ranks by mean reward per cell
    (:meth:`RewardConfig.for_encoder_inputs <creste_lab.reward.config.RewardConfig.for_encoder_inputs>`): the
    preset's own Phase III weight was measured on ground-truth class inputs only, and returns per expert cell let a
    longer drawn detour be ranked below the expert by lowering the whole map.

    Args:
        encoder_dir: an encoder export (the one the runtime will run).
        sequences: ``(root, sequence)`` CODa-layout sequences to train on (recorded or generated).
        out_dir: writes ``reward/``, ``reward_nocf/``, ``annotations/`` (the simulated operator's; or a copy of
            ``annotations``' labels it trained on) and ``report.json``.
        preset: reward preset (a name or a :class:`~creste_lab.presets.PresetConfig`: its reward branch, and its
            pipeline's reward grid for the windows); the checkpoints record its name.
        every: a window starts at every ``every``-th frame.
        seed: seed of initialisation, shuffling and counterfactual sampling.
        quick: the preset's quick settings (default: follow ``CRESTE_LAB_FAST``).
        rounds: Phase II–III rounds (default: the preset's).
        heldout: ``(root, sequence)`` generated pairs scored after training (expert match, ranking accuracy, regret).
        annotations: an annotation store to read first (a person's labels; default: ``out_dir/annotations`` only).
        config: a :class:`~creste_lab.reward.config.RewardConfig` used as it is (``rounds`` still applies); default:
            the preset's (``quick`` per ``quick``), :meth:`~creste_lab.reward.config.RewardConfig.for_encoder_inputs`.
        progress: tqdm bars.

    Returns:
        The report (also written to ``report.json``).
    """
    from creste_lab.presets import preset_config
    from creste_lab.reward.active import run_active_learning
    from creste_lab.reward.annotations import AnnotationStore
    from creste_lab.reward.annotator import WorldAnnotator
    from creste_lab.reward.config import get_reward_preset
    from creste_lab.reward.train import save_checkpoint

    tree = preset_config(preset)
    out = Path(out_dir)
    # Perception only, in fp32 on every machine: the reward's training features do not depend on the CPU.
    pipe = CrestePipeline.from_exports(encoder_dir, None, RuntimeConfig(precision="fp32"))
    cfg = get_reward_preset(tree, quick=quick).for_encoder_inputs() if config is None else config
    if rounds is not None:
        cfg = dataclasses.replace(cfg, active=dataclasses.replace(cfg.active, rounds=rounds))
    store = AnnotationStore(out / "annotations")
    if annotations is not None:
        given = AnnotationStore(annotations)
        for key in given.keys():
            if key not in store:
                store.save(given.load(*key))
    demos, worlds = _encoder_demos(pipe, sequences, tree, every, store=store)
    simulated = len(worlds) == len(sequences)
    annotator = WorldAnnotator(worlds.__getitem__, cfg.annotator) if simulated else None
    log.info("runtime reward: %d windows, %d input channels, %d labelled; counterfactuals labelled by %s", len(demos),
             demos.features.shape[1], len(store), "the simulated operator" if simulated else "a person (the store)")  # fmt: skip
    res = run_active_learning(demos, cfg, store, generator=torch.Generator().manual_seed(seed), rng=np.random.default_rng(seed),
                              out_dir=out / "phases", annotator=annotator, progress=progress)  # fmt: skip
    enc_rec = json.loads((Path(encoder_dir) / "contract.json").read_text())
    extra = {"input": "encoder y_bev", "encoder_outputs": enc_rec["contract"]["outputs"]["y_bev"], "preset": tree.name,
             "sequences": [f"{r}:{s}" for r, s in sequences],
             "annotator": "simulated" if simulated else "the annotation store (a person)"}  # fmt: skip
    final = res.rounds[-1].train.model if res.rounds else res.phase1.model
    save_checkpoint(res.phase1.model, out / "reward_nocf", extra={**extra, "phase": "I (no counterfactuals)"}, config=cfg)
    save_checkpoint(final, out / "reward", extra={**extra, "phase": "III (counterfactuals)"}, config=cfg)
    report: dict = {"windows": len(demos), "annotated_windows": sum(demos.key(k) in store for k in range(len(demos))),
                    "bad_counterfactuals": res.rounds[-1].num_bad if res.rounds else 0,
                    "to_label": [f"{s}:{f}" for s, f in sorted({k for r in res.rounds for k in r.selected if k not in store})]}
    if heldout:
        report.update(score_rewards(encoder_dir, {"nocf": out / "reward_nocf", "cf": out / "reward"}, heldout,
                                    out / "heldout_annotations", preset=tree, every=every, seed=seed))  # fmt: skip
    atomic_save_json(out / "report.json", report)
    return report


def distill_runtime_reward(encoder_dir: str | Path, sequences: Sequence[tuple[str | Path, str]], out_dir: str | Path,
                           teachers: Mapping[str, str | Path], *, preset: str | PresetConfig = "lab", every: int = 2,
                           seed: int = 0,
                           config=None, heldout: Sequence[tuple[str | Path, str]] = (), progress: bool = True) -> dict:  # fmt: skip
    """Distil teacher rewards (trained on the structured ground-truth BEV) into rewards on the encoder's output.

    Every window of ``sequences`` is seen twice: through the encoder (the student's input, what the runtime
    perceives) and through the sequence's ground-truth structured BEV (the teacher's input). Each teacher's reward
    of the window, standardised over the FOV, is the student's regression target (:func:`~creste_lab.reward.distill.distill_reward`).

    Args:
        encoder_dir: an encoder export (the one the runtime will run).
        sequences: ``(root, sequence)`` generated sequences (with ``sim_gt``) to train on.
        out_dir: writes one checkpoint folder per teacher (``out_dir / name``) and ``report.json``.
        teachers: ``{name: reward checkpoint folder}`` trained on the ground-truth BEV (e.g. ``{"reward":
            lab_weights("reward_gt"), "reward_nocf": lab_weights("reward_gt_nocf")}``).
        preset: reward preset, a name or a :class:`~creste_lab.presets.PresetConfig` (grid, demonstrations and the
            student's widths); the checkpoints record its name.
        every: a window starts at every ``every``-th frame.
        seed: seed of initialisation and shuffling.
        config: a :class:`~creste_lab.reward.config.DistillConfig` (default: its defaults).
        heldout: ``(root, sequence)`` pairs scored after training (:func:`score_rewards`), the teachers beside.
        progress: tqdm bars.

    Returns:
        The report (also written to ``report.json``).
    """
    from creste_lab.presets import preset_config
    from creste_lab.reward.config import DistillConfig, get_reward_preset, y_bev_channels
    from creste_lab.reward.distill import distill_reward
    from creste_lab.reward.train import load_checkpoint, predict_reward, save_checkpoint

    tree = preset_config(preset)
    out = Path(out_dir)
    cfg = config or DistillConfig()
    pipe = CrestePipeline.from_exports(encoder_dir, None, RuntimeConfig(precision="fp32"))
    student, worlds = _encoder_demos(pipe, sequences, tree, every, require_ground_truth="distill_runtime_reward")
    teacher_in = _ground_truth_twin(student, worlds)
    log.info("distilling %s into %d encoder windows (%d channels)", list(teachers), len(student), student.features.shape[1])
    enc_rec = json.loads((Path(encoder_dir) / "contract.json").read_text())
    names = enc_rec["contract"]["outputs"]["y_bev"]
    channels = None if cfg.input_groups is None else y_bev_channels(names, cfg.input_groups)
    report: dict = {"windows": len(student), "method": "distilled", "config": dataclasses.asdict(cfg)}
    reward_cfg = get_reward_preset(tree)
    for k, (name, tdir) in enumerate(teachers.items()):
        target = predict_reward(load_checkpoint(Path(tdir)), teacher_in.features)
        res = distill_reward(student, target, reward_cfg.msfcn, cfg, channels=channels,
                             generator=torch.Generator().manual_seed(seed + k), progress=progress)  # fmt: skip
        extra = {"input": "encoder y_bev", "encoder_outputs": enc_rec["contract"]["outputs"]["y_bev"],
                 "preset": tree.name, "method": "distilled", "teacher": str(tdir),
                 "teacher_sha256": file_sha256(Path(tdir) / "reward.safetensors"), "distill": dataclasses.asdict(cfg),
                 "seed": seed + k, "sequences": [f"{r}:{s}" for r, s in sequences]}  # fmt: skip
        save_checkpoint(res.model, out / name, extra=extra, config=reward_cfg)
        report[f"history_{name}"] = res.history
    if heldout:
        report.update(score_rewards(encoder_dir, {n: out / n for n in teachers}, heldout, out / "heldout_annotations",
                                    preset=tree, every=every, seed=seed, teachers=teachers))  # fmt: skip
    atomic_save_json(out / "report.json", report)
    return report


def _encoder_demos(pipe, pairs, preset: PresetConfig, every: int, *, store=None,
                   require_ground_truth: str | None = None) -> tuple[DemoSet, dict[str, WorldCrop]]:  # fmt: skip
    """Windows of ``(root, sequence)`` pairs with encoder features, and ``{window.area: world crop}`` of the pairs
    that have ground truth (each window's ``area`` becomes ``"{root name}:{sequence}"``).

    Windows start at every ``every``-th frame and at every frame of the sequence that ``store`` annotates.
    ``require_ground_truth`` names the caller when every pair must have ground truth (``ValueError`` otherwise).
    """
    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.groundtruth import has_ground_truth, load_ground_truth
    from creste_lab.reward.demos import concat_demo_sets, sequence_demo_set

    worlds: dict[str, WorldCrop] = {}
    sets = []
    labelled = set() if store is None else set(store.keys())
    for root, seq in pairs:
        key = f"{Path(root).name}:{seq}"
        if has_ground_truth(root, seq):
            worlds[key] = load_ground_truth(root, seq).world
        elif require_ground_truth:
            raise ValueError(f"{require_ground_truth}: {root}/{seq} has no ground truth (sim_gt/{seq}); it needs "
                             "generated sequences (creste-lab sim generate)")  # fmt: skip
        n = len(CodaDataset(root).poses(seq).xyz_m)
        frames = sorted(set(range(0, n, every)) | {f for s, f in labelled if s == seq and 0 <= f < n})
        d = sequence_demo_set(root, seq, preset=preset, frames=frames, features=encoder_window_features(pipe, root, seq))
        sets.append(dataclasses.replace(d, windows=tuple(dataclasses.replace(w, area=key) for w in d.windows)))
    if worlds and len(worlds) < len(pairs):
        sets = [dataclasses.replace(d, cost=None) for d in sets]  # a mixed set has no hidden cost to score by
    return concat_demo_sets(sets), worlds


def _ground_truth_twin(demos, worlds: dict[str, WorldCrop]):
    """The same windows with their world crop's ground-truth structured BEV as features (a teacher's input)."""
    from creste_lab.reward.bev_inputs import world_bev_features

    feats = [torch.as_tensor(world_bev_features(worlds[w.area], w.pose_xyyaw, demos.grid)).float() for w in demos.windows]
    return dataclasses.replace(demos, features=torch.stack(feats))


def score_rewards(encoder_dir: str | Path, rewards: Mapping[str, str | Path], pairs: Sequence[tuple[str | Path, str]],
                  store_dir: str | Path, *, preset: str | PresetConfig = "lab", every: int = 2, seed: int = 0,
                  teachers: Mapping[str, str | Path] | None = None) -> dict:  # fmt: skip
    """Held-out metrics of reward checkpoints on the encoder's output, with counterfactuals to rank.

    Every held-out window gets counterfactual candidates labelled by the simulated operator (stored in
    ``store_dir``, never trained on), so the report has the ranking accuracy besides expert match and regret, and
    the cost ranking of FOV cells (:func:`~creste_lab.reward.evaluate.cost_ranking`: ``cost_within_frame``, and
    ``cost_within_6m`` for the arc planner's reach).

    Args:
        encoder_dir: the encoder export whose ``y_bev`` the rewards read.
        rewards: ``{name: reward checkpoint folder}``.
        pairs: ``(root, sequence)`` generated sequences to score on (they need ground truth).
        store_dir: where the held-out candidates' labels are written.
        preset: reward preset (a name or a :class:`~creste_lab.presets.PresetConfig`).
        every: a window starts at every ``every``-th frame.
        seed: seed of the candidates.
        teachers: reward checkpoints on the ground-truth BEV, scored on the same windows' ground truth
            (``heldout_teacher_{name}``), for comparison.

    Returns:
        ``{f"heldout_{name}": metrics}``.
    """
    from creste_lab.presets import preset_config
    from creste_lab.reward.active import annotate_windows
    from creste_lab.reward.annotations import AnnotationStore
    from creste_lab.reward.annotator import WorldAnnotator
    from creste_lab.reward.config import get_reward_preset
    from creste_lab.reward.evaluate import cost_ranking, evaluate_reward
    from creste_lab.reward.train import load_checkpoint, predict_reward

    tree = preset_config(preset)
    cfg = get_reward_preset(tree)
    pipe = CrestePipeline.from_exports(encoder_dir, None, RuntimeConfig(precision="fp32"))
    test, worlds = _encoder_demos(pipe, pairs, tree, every, require_ground_truth="score_rewards")
    store = AnnotationStore(store_dir)
    annotate_windows(test, np.arange(len(test)), cfg, store, np.random.default_rng([seed, 99]),
                     annotator=WorldAnnotator(worlds.__getitem__, cfg.annotator))  # fmt: skip
    anns = store.load_many([test.key(k) for k in range(len(test))])
    ann_list = [anns.get(test.key(k)) for k in range(len(test))]
    runs = [(f"heldout_{n}", p, test) for n, p in rewards.items()]
    if teachers:
        gt = _ground_truth_twin(test, worlds)
        runs += [(f"heldout_teacher_{n}", p, gt) for n, p in teachers.items()]
    out = {}
    for key, path, d in runs:
        r = predict_reward(load_checkpoint(Path(path)), d.features)
        m = dataclasses.asdict(evaluate_reward(r, d, cfg.irl, worlds.__getitem__, annotations=ann_list))
        m["cost_within_frame"] = cost_ranking(r, d, worlds.__getitem__).within_frame
        m["cost_within_6m"] = cost_ranking(r, d, worlds.__getitem__, max_range_m=6.0).within_frame
        out[key] = {k: (float(v) if np.isfinite(v) else None) for k, v in m.items()}
    return out


if __name__ == "__main__":  # python -m creste_lab.runtime.weights: record the digests after re-training
    logging.basicConfig(level=logging.INFO)
    log.info("recorded the sha256 of the lab weights in %s", update_lab_hashes())
