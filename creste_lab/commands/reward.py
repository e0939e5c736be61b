"""Headless commands of the reward stage on the embedded world (registered in ``creste_lab/cli.py``).

``creste-lab train-reward`` → :func:`train_reward`, ``creste-lab counterfactuals`` → :func:`counterfactuals`,
``creste-lab active-learning`` → :func:`active_learning`, ``creste-lab eval-reward`` → :func:`eval_reward`.
Each is a plain typed function with defaults; quick settings follow ``CRESTE_LAB_FAST`` unless
``quick`` is given. They read and write only the paths passed in.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import torch

from creste_lab.data.atomic import atomic_save_json
from creste_lab.presets import PresetConfig, preset_config
from creste_lab.reward.active import (
    annotate_windows,
    counterfactual_inputs,
    phase3_irl,
    run_active_learning,
    select_for_annotation,
)
from creste_lab.reward.annotations import AnnotationStore
from creste_lab.reward.annotator import WorldAnnotator
from creste_lab.reward.config import RewardConfig, get_reward_preset, reward_grid
from creste_lab.reward.counterfactuals import generate_counterfactuals
from creste_lab.reward.demos import DemoSet
from creste_lab.reward.evaluate import evaluate_reward, rollout_deviation
from creste_lab.reward.train import load_checkpoint, predict_reward, train_reward_model
from creste_lab.sim.areas import area_names
from creste_lab.sim.demos import build_demo_set, cached_world

__all__ = ["train_reward", "counterfactuals", "active_learning", "eval_reward", "load_demos"]

logger = logging.getLogger(__name__)


def _config(preset: str | PresetConfig, quick: bool | None) -> RewardConfig:
    return get_reward_preset(preset, quick=quick)


def load_demos(preset: str | PresetConfig, areas: tuple[str, ...], cfg: RewardConfig, *, seed: int,
               max_windows: int | None) -> DemoSet:  # fmt: skip
    """Expert windows of ``areas`` on the preset's reward grid (a random subset of ``max_windows``); ``preset`` is a
    name or a :class:`~creste_lab.presets.PresetConfig` (its ``pipeline.bev``)."""
    spec = reward_grid(preset_config(preset).pipeline.bev)
    return build_demo_set(areas, spec, cfg.demos, seed=seed, max_windows=max_windows, rng=np.random.default_rng(seed))


def train_reward(
    out: Path = Path("creste_lab_outputs/reward"),
    preset: str = "lab",
    areas: tuple[str, ...] = (),
    alpha: float | None = None,
    epochs: int | None = None,
    annotations: Path | None = None,
    max_windows: int | None = None,
    seed: int = 0,
    quick: bool | None = None,
    progress: bool = True,
) -> Path:
    """Train the MS-FCN reward by (counterfactual) MaxEnt IRL on expert windows of the embedded world.

    Without ``annotations`` this is Phase I; with an annotation store it is Phase III (fresh weights; the
    rejected candidates enter through α·ρ_S and, where the preset's ``irl.cf_rank_weight`` is positive, the
    per-trajectory ranking term).

    Args:
        out: Folder for ``reward.safetensors``, ``reward.json``, ``metrics.csv`` and ``config.json``.
        preset: Pipeline preset, 'lab' or 'paper' (reward grid and network widths).
        areas: Training areas (default: every 'train' area).
        alpha: Counterfactual weight α (default: 0 without annotations, the preset's Phase III α with; with
            annotations the other settings are Phase III's too, its gradient-penalty weight included).
        epochs: Training epochs (default: the preset's).
        annotations: An annotation store folder (`creste-lab counterfactuals` output).
        max_windows: Use at most this many windows (a seeded random subset).
        seed: Seed of routes, subsets, initialisation and shuffling.
        quick: Quick settings (default: follow CRESTE_LAB_FAST).
        progress: Show a progress bar.

    Returns:
        The output folder.
    """
    tree = preset_config(preset)
    cfg = _config(tree, quick)
    if alpha is None:
        alpha = cfg.active.phase3_alpha if annotations is not None else 0.0
    base = cfg.irl if annotations is None else phase3_irl(cfg)  # with labels: Phase III's settings (penalty weight)
    irl = dataclasses.replace(base, alpha=alpha, epochs=cfg.irl.epochs if epochs is None else epochs)
    demos = load_demos(tree, tuple(areas) or tuple(area_names("train")), cfg, seed=seed, max_windows=max_windows)
    cf_kwargs: dict = {}
    if annotations is not None:
        cf = counterfactual_inputs(demos, AnnotationStore(annotations), cfg, irl=irl)
        cf_kwargs = cf.train_kwargs()
        logger.info("train_reward: %d of %d windows have bad counterfactuals", int(cf.has_cf.sum()), len(demos))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_save_json(out / "config.json", {"reward": dataclasses.replace(cfg, irl=irl).to_dict(), "preset": tree.name,
                                           "areas": list(areas), "seed": seed, "windows": len(demos)})  # fmt: skip
    train_reward_model(demos, irl, cfg.msfcn, generator=torch.Generator().manual_seed(seed), **cf_kwargs,
                       out_dir=out, config=dataclasses.replace(cfg, irl=irl), progress=progress)  # fmt: skip
    return out


def counterfactuals(
    out: Path = Path("creste_lab_outputs/counterfactuals"),
    checkpoint: Path | None = None,
    preset: str = "lab",
    areas: tuple[str, ...] = (),
    method: str = "paper",
    threshold_m: float | None = None,
    max_samples: int | None = None,
    max_windows: int | None = None,
    seed: int = 0,
    quick: bool | None = None,
) -> Path:
    """Phase II: select windows where the reward's plan strays from the expert, generate and label counterfactuals.

    With a ``checkpoint``, windows whose planned path is farther than ``threshold_m`` from the expert
    are selected (farthest first); without one, every window is. Candidates are labelled by the
    simulated operator and written to the annotation store at ``out`` (existing labels are kept).

    Args:
        out: Annotation store folder.
        checkpoint: A `train-reward` output folder (Phase I reward), or none to annotate every window.
        preset: Pipeline preset.
        areas: Areas (default: every 'train' area).
        method: 'paper' or 'reference' candidate generator.
        threshold_m: Selection threshold on the rollout Hausdorff distance (default: the preset's).
        max_samples: Annotate at most this many windows (default: the preset's).
        max_windows: Consider at most this many windows (a seeded random subset).
        seed: Seed of routes, subsets and candidate sampling.
        quick: Quick settings (default: follow CRESTE_LAB_FAST).

    Returns:
        The store folder.
    """
    tree = preset_config(preset)
    cfg = _config(tree, quick)
    cfg = dataclasses.replace(cfg, counterfactuals=dataclasses.replace(cfg.counterfactuals, method=method))
    demos = load_demos(tree, tuple(areas) or tuple(area_names("train")), cfg, seed=seed, max_windows=max_windows)
    limit = cfg.active.max_selected if max_samples is None else max_samples
    if checkpoint is not None:
        model = load_checkpoint(Path(checkpoint))
        dev = rollout_deviation(predict_reward(model, demos.features), demos, cfg.irl)
        idx = select_for_annotation(dev, cfg.active.select_hausdorff_m if threshold_m is None else threshold_m, limit)
    else:
        idx = np.arange(min(limit, len(demos)))
    store = AnnotationStore(out)
    n = annotate_windows(demos, idx, cfg, store, np.random.default_rng(seed), annotator=WorldAnnotator(cached_world, cfg.annotator))
    logger.info("counterfactuals: %d selected, %d written to %s", len(idx), n, out)
    return Path(out)


def _heldout_annotations(demos: DemoSet, cfg: RewardConfig, seed: int) -> list:
    rng = np.random.default_rng([seed, 7])
    operator = WorldAnnotator(cached_world, cfg.annotator)
    return [operator.annotate(w, generate_counterfactuals(w.path_ego, rng, cfg.counterfactuals)) for w in demos.windows]


def eval_reward(
    checkpoint: Path,
    preset: str = "lab",
    areas: tuple[str, ...] = (),
    max_windows: int | None = None,
    seed: int = 0,
    out: Path | None = None,
    quick: bool | None = None,
) -> dict:
    """Held-out metrics of a trained reward: expert-match rate, counterfactual ranking accuracy, regret.

    Args:
        checkpoint: A `train-reward` output folder.
        preset: Pipeline preset.
        areas: Evaluation areas (default: every 'heldout' area).
        max_windows: Evaluate at most this many windows.
        seed: Seed of routes and of the evaluation counterfactuals.
        out: Optional JSON file for the report.
        quick: Quick settings (default: follow CRESTE_LAB_FAST).

    Returns:
        The report as a dict (:class:`~creste_lab.reward.evaluate.RewardReport` fields).
    """
    tree = preset_config(preset)
    cfg = _config(tree, quick)
    demos = load_demos(tree, tuple(areas) or tuple(area_names("heldout")), cfg, seed=seed + 1000,
                       max_windows=max_windows)
    model = load_checkpoint(Path(checkpoint))
    rep = evaluate_reward(predict_reward(model, demos.features), demos, cfg.irl, cached_world,
                          annotations=_heldout_annotations(demos, cfg, seed)).to_dict()  # fmt: skip
    if out is not None:
        atomic_save_json(out, json.loads(json.dumps(rep, allow_nan=True).replace("NaN", "null")))
    return rep


def active_learning(
    out: Path = Path("creste_lab_outputs/active"),
    preset: str = "lab",
    areas: tuple[str, ...] = (),
    rounds: int | None = None,
    max_windows: int | None = None,
    seed: int = 0,
    quick: bool | None = None,
    progress: bool = True,
) -> Path:
    """Phases I–III end to end with the simulated operator; writes checkpoints, the store and ``report.json``.

    Args:
        out: Output folder (``phase1/``, ``round{i}/``, ``annotations/``, ``report.json``).
        preset: Pipeline preset.
        areas: Training areas (default: every 'train' area); held-out metrics use every 'heldout' area.
        rounds: Phase II–III rounds (default: the preset's).
        max_windows: Use at most this many training and held-out windows each.
        seed: Seed of everything.
        quick: Quick settings (default: follow CRESTE_LAB_FAST).
        progress: Show progress bars.

    Returns:
        The output folder.
    """
    tree = preset_config(preset)
    cfg = _config(tree, quick)
    if rounds is not None:
        cfg = dataclasses.replace(cfg, active=dataclasses.replace(cfg.active, rounds=rounds))
    out = Path(out)
    train = load_demos(tree, tuple(areas) or tuple(area_names("train")), cfg, seed=seed, max_windows=max_windows)
    res = run_active_learning(train, cfg, AnnotationStore(out / "annotations"), generator=torch.Generator().manual_seed(seed),
                              rng=np.random.default_rng(seed), out_dir=out, annotator=WorldAnnotator(cached_world, cfg.annotator),
                              progress=progress)  # fmt: skip
    held = load_demos(tree, tuple(area_names("heldout")), cfg, seed=seed + 1000, max_windows=max_windows)
    anns = _heldout_annotations(held, cfg, seed)
    report = {"phase1": evaluate_reward(predict_reward(res.phase1.model, held.features), held, cfg.irl, cached_world,
                                        annotations=anns).to_dict()}  # fmt: skip
    for i, r in enumerate(res.rounds):
        report[f"round{i}"] = evaluate_reward(predict_reward(r.train.model, held.features), held, cfg.irl, cached_world,
                                              annotations=anns).to_dict()  # fmt: skip
        report[f"round{i}"]["selected"] = len(r.selected)
        report[f"round{i}"]["num_bad"] = r.num_bad
    atomic_save_json(out / "report.json", json.loads(json.dumps(report).replace("NaN", "null")))
    return out
