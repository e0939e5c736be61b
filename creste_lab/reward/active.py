"""The active-learning loop of CREStE: Phase I warm start, Phase II annotation, Phase III retraining.

- **Phase I** — train r_φ with α = 0 on expert demonstrations only (plain MaxEnt IRL; paper: 25 epochs).
- **Phase II** — roll the goal-directed policy out on every training window; windows whose planned
  path is farther than ``select_hausdorff_m`` (symmetric Hausdorff) from the expert are selected,
  farthest first, at most ``max_selected``; for each, counterfactual candidates are generated
  (:mod:`~creste_lab.reward.counterfactuals`) and labelled by an
  :class:`~creste_lab.reward.annotator.Annotator` (the simulated operator), or left to labels already in the
  store (a person's, from the viewer; ``annotator=None``), and saved in the
  :class:`~creste_lab.reward.annotations.AnnotationStore`.
- **Phase III** — retrain r_φ **from scratch** (fresh Xavier init) with α > 0 (0.5) on the experts and
  every bad counterfactual in the store (paper: 50 epochs). Phases II–III repeat ``rounds`` times,
  each round selecting with the latest reward.

A frozen perceptual encoder, when given, stays in eval mode throughout (:func:`train_reward_model`).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from creste_lab.reward.annotations import BAD, GOOD, AnnotationStore, severity_levels
from creste_lab.reward.annotator import Annotator
from creste_lab.reward.config import IrlConfig, RewardConfig
from creste_lab.reward.counterfactuals import generate_counterfactuals
from creste_lab.reward.demos import DemoSet, rasterise_path
from creste_lab.reward.evaluate import path_deviation, planned_paths
from creste_lab.reward.train import TrainResult, predict_reward, train_reward_model

__all__ = [
    "RoundResult",
    "ActiveResult",
    "select_for_annotation",
    "annotate_windows",
    "annotate_policy_paths",
    "CounterfactualInputs",
    "counterfactual_inputs",
    "counterfactual_paths",
    "counterfactual_visits",
    "phase1_irl",
    "phase3_irl",
    "run_active_learning",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RoundResult:
    """One Phase II + III round."""

    selected: tuple[tuple[str, int], ...]
    """(sequence, frame) keys selected in Phase II."""
    deviation_m: np.ndarray
    """(N,) rollout-to-expert Hausdorff of every training window before the round."""
    num_bad: int
    """Bad counterfactuals in the store after annotation."""
    train: TrainResult
    """The Phase III reward."""


@dataclass(frozen=True)
class ActiveResult:
    """Outcome of the loop."""

    phase1: TrainResult
    """The Phase I (α = 0) reward."""
    rounds: list[RoundResult] = field(default_factory=list)
    """Phase II + III rounds."""

    @property
    def final(self) -> TrainResult:
        """The latest reward (Phase I's if there were no rounds)."""
        return self.rounds[-1].train if self.rounds else self.phase1


def select_for_annotation(deviation_m: np.ndarray, threshold_m: float, max_selected: int) -> np.ndarray:
    """Indices with deviation > threshold, farthest first, at most ``max_selected``.

    Example:
        >>> select_for_annotation(np.array([0.5, 3.0, 1.5, 2.0]), 1.0, 2).tolist()
        [1, 3]
    """
    d = np.asarray(deviation_m, dtype=np.float64)
    idx = np.flatnonzero(d > threshold_m)
    return idx[np.argsort(-d[idx], kind="stable")][:max_selected]


def annotate_windows(
    demos: DemoSet,
    indices: np.ndarray,
    cfg: RewardConfig,
    store: AnnotationStore,
    rng: np.random.Generator,
    *,
    annotator: Annotator | None,
    overwrite: bool = False,
) -> int:
    """Generate and label counterfactuals for the windows at ``indices``; save them in the store.

    Windows already in the store are kept (their labels may be a person's) unless ``overwrite``. With
    ``annotator=None`` nothing is labelled here: the selected windows without labels are logged, for a person to
    label in the viewer (:class:`~creste_lab.viz.inspector.Inspector`), and Phase III uses what the store holds.

    Returns:
        Number of annotations written.
    """
    written, waiting = 0, []
    for k in np.asarray(indices, dtype=np.int64).tolist():
        w = demos.windows[k]
        if (w.sequence, w.frame) in store and not overwrite:
            continue
        if annotator is None:
            waiting.append((w.sequence, w.frame))
            continue
        cands = generate_counterfactuals(w.path_ego, rng, cfg.counterfactuals)
        store.save(annotator.annotate(w, cands))
        written += 1
    if waiting:
        logger.info("annotate_windows: %d selected windows have no labels and no annotator; label them in the viewer "
                    "(first: %s)", len(waiting), waiting[:3])  # fmt: skip
    return written


def annotate_policy_paths(
    demos: DemoSet,
    indices: np.ndarray,
    paths: list[np.ndarray],
    store: AnnotationStore,
    *,
    annotator: Annotator,
) -> int:
    """Add the current policy's own path to the annotation of each window at ``indices`` (on-policy candidates).

    ``paths[k]`` is window k's planned path (:func:`~creste_lab.reward.evaluate.planned_paths` under the reward
    of the round): where the robot would go, which is what Phase II selected the window for. The simulated
    operator labels it against the expert like any candidate, so Phase III is told what is wrong with the
    robot's own choice, not only with random perturbations of the expert's (the paper's operator labels the
    robot's deviations). Windows with no annotation, annotations by someone other than ``annotator`` (a person),
    and paths already in the annotation are left alone.

    Returns:
        Number of annotations extended.
    """
    added = 0
    for k in np.asarray(indices, dtype=np.int64).tolist():
        w = demos.windows[k]
        path = np.asarray(paths[k], dtype=np.float64)
        if (w.sequence, w.frame) not in store or len(path) < 2:
            continue
        ann = store.load(w.sequence, w.frame)
        if ann.annotator != annotator.name or not ann.reasons or any(np.array_equal(path, t) for t in ann.trajectories):
            continue
        d = annotator.judge(w, path, ann.expert)
        store.save(dataclasses.replace(ann, trajectories=(*ann.trajectories, path),
                                       labels=np.append(ann.labels, BAD if d.bad else GOOD),
                                       reasons=(*ann.reasons, d.reasons)))  # fmt: skip
        added += 1
    return added


def _rejected(ann, reason_weights: Mapping[str, float] | None, reason_levels: Mapping[str, int] | None):
    """``(trajectory, weight, level)`` of each rejected trajectory of an annotation: the weight is the largest
    reason weight among its reasons (1 for an unlisted reason, none, or ``reason_weights=None``), the level the
    largest severity (at least 1)."""
    levels = severity_levels(ann, reason_levels)
    for t, lab, why, level in zip(ann.trajectories, ann.labels, ann.trajectory_reasons, levels, strict=True):
        if lab != BAD:
            continue
        w = 1.0 if reason_weights is None or not why else max(float(reason_weights.get(r, 1.0)) for r in why)
        yield t, w, float(level)


def counterfactual_visits(
    demos: DemoSet,
    store: AnnotationStore,
    *,
    reason_weights: Mapping[str, float] | None = None,
    expert_margin_cells: int | None = None,
) -> tuple[Tensor, Tensor]:
    """ρ_S of every window: the sum of the binary rasters of its bad counterfactuals (reference §4.5).

    Args:
        demos: the windows.
        store: their annotations.
        reason_weights: optional weight per rejection reason (``"road"``, ``"lethal"``, ``"costly"``, …);
            a bad trajectory's raster is weighted by the largest weight among its reasons (1 for a
            reason not listed, or for a person's label without reasons). None: every bad one weighs 1,
            as the reference.
        expert_margin_cells: zero ρ_S on the expert's cells dilated by this many cells (the stem a
            candidate shares with the expert); None keeps them, as the reference.

    Returns:
        ``(visits, has_cf)``: (N, H, W) float32 (zeros where none) and (N,) bool.
    """
    N = len(demos)
    H, W = demos.grid.shape
    visits = torch.zeros(N, H, W)
    has = torch.zeros(N, dtype=torch.bool)
    if expert_margin_cells is not None and expert_margin_cells < 0:
        raise ValueError(f"counterfactual_visits: expert_margin_cells must be >= 0 or None, got {expert_margin_cells}")
    anns = store.load_many([demos.key(k) for k in range(N)])
    for k in range(N):
        ann = anns.get(demos.key(k))
        if ann is None or not ann.bad:
            continue
        keep = None
        if expert_margin_cells is not None:
            on = (demos.expert_visits[k] > 0).float()[None, None]
            m = int(expert_margin_cells)
            keep = 1.0 - (torch.nn.functional.max_pool2d(on, 2 * m + 1, stride=1, padding=m)[0, 0] if m else on[0, 0])
        for t, w, _ in _rejected(ann, reason_weights, None):
            raster = rasterise_path(t, demos.grid, weighting="binary")
            visits[k] += w * (raster if keep is None else raster * keep)
        has[k] = bool(visits[k].sum() > 0)
    return visits, has


def counterfactual_paths(
    demos: DemoSet,
    store: AnnotationStore,
    *,
    reason_weights: Mapping[str, float] | None = None,
    reason_levels: Mapping[str, int] | None = None,
    max_paths: int | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Each window's rejected candidates one by one, for the ranking term
    (:func:`~creste_lab.reward.irl.counterfactual_ranking_loss`).

    Args:
        demos: the windows.
        store: their annotations.
        reason_weights: weight per rejection reason, as :func:`counterfactual_visits`.
        reason_levels: severity per rejection reason (a trajectory's is the largest among its reasons; 1 for
            an unlisted reason or none); None: every rejection has level 1.
        max_paths: K, the most candidates kept per window (the first ones); None: the largest count.

    Returns:
        ``(paths, weights, levels)``: (N, K, H, W) bool binary rasters (zeros as padding), (N, K) float32
        weights (0 for padding) and (N, K) float32 severities.
    """
    N = len(demos)
    H, W = demos.grid.shape
    anns = store.load_many([demos.key(k) for k in range(N)])
    per: list[list[tuple[np.ndarray, float, float]]] = []
    for k in range(N):
        ann = anns.get(demos.key(k))
        rows = [] if ann is None else [row for row in _rejected(ann, reason_weights, reason_levels) if row[1] > 0]
        per.append(rows if max_paths is None else rows[:max_paths])
    K = max([len(r) for r in per] + [1])
    paths = torch.zeros(N, K, H, W, dtype=torch.bool)
    weights = torch.zeros(N, K)
    levels = torch.ones(N, K)
    for k, rows in enumerate(per):
        for j, (t, w, level) in enumerate(rows):
            paths[k, j] = rasterise_path(t, demos.grid, weighting="binary") > 0
            weights[k, j] = w
            levels[k, j] = level
    return paths, weights, levels


@dataclass(frozen=True)
class CounterfactualInputs:
    """What Phase III trains on from an annotation store (:func:`counterfactual_inputs`)."""

    visits: Tensor
    """(N, H, W) ρ_S, the weighted sum of each window's rejected rasters (:func:`counterfactual_visits`)."""
    has_cf: Tensor
    """(N,) bool, windows with at least one rejected candidate."""
    paths: Tensor | None = None
    """(N, K, H, W) each rejected raster for the ranking term (:func:`counterfactual_paths`), or None when off."""
    weights: Tensor | None = None
    """(N, K) their weights, or None."""
    levels: Tensor | None = None
    """(N, K) their severities, or None."""

    def train_kwargs(self) -> dict[str, Tensor | None]:
        """Keyword arguments of :func:`~creste_lab.reward.train.train_reward_model`."""
        return {"cf_visits": self.visits, "cf_paths": self.paths, "cf_weights": self.weights, "cf_levels": self.levels}


def counterfactual_inputs(demos: DemoSet, store: AnnotationStore, cfg: RewardConfig, *,
                          irl: IrlConfig | None = None) -> CounterfactualInputs:  # fmt: skip
    """ρ_S and (when ``irl.cf_rank_weight > 0``) the per-candidate rasters of every window, with the preset's
    reason weights, severities and expert margin: the one place Phase III, ``train-reward`` and the viewer's
    retrain read an annotation store.

    Args:
        demos: the windows.
        store: their annotations.
        cfg: reward settings (``active`` for reasons and margin).
        irl: the IRL settings Phase III trains with (default ``cfg.irl``): the ranking term is built only
            when its weight is positive.

    Returns:
        A :class:`CounterfactualInputs`.
    """
    a = cfg.active
    irl = cfg.irl if irl is None else irl
    weights = dict(a.reason_weights) or None
    visits, has = counterfactual_visits(demos, store, reason_weights=weights, expert_margin_cells=a.cf_expert_margin_cells)
    if irl.cf_rank_weight <= 0:
        return CounterfactualInputs(visits, has)
    paths, w, levels = counterfactual_paths(demos, store, reason_weights=weights, reason_levels=dict(a.reason_levels))
    return CounterfactualInputs(visits, has, paths, w, levels)


def phase1_irl(cfg: RewardConfig) -> IrlConfig:
    """Phase I's training settings: ``cfg.irl`` with α = 0 (MaxEnt on the demonstrations alone) for
    ``cfg.active.phase1_epochs`` epochs."""
    return dataclasses.replace(cfg.irl, alpha=0.0, epochs=cfg.active.phase1_epochs)


def phase3_irl(cfg: RewardConfig, *, epochs: int | None = None) -> IrlConfig:
    """Phase III's training settings: ``cfg.irl`` with ``cfg.active``'s Phase III α, its gradient-penalty weight
    (when set) and ``epochs`` (default ``cfg.active.phase3_epochs``). Every retraining with counterfactual labels
    uses it: the loop, ``train-reward --annotations``, the viewer's retrain."""
    a = cfg.active
    gp = cfg.irl.grad_penalty_weight if a.phase3_grad_penalty_weight is None else a.phase3_grad_penalty_weight
    return dataclasses.replace(cfg.irl, alpha=a.phase3_alpha, epochs=a.phase3_epochs if epochs is None else epochs,
                               grad_penalty_weight=gp)  # fmt: skip


def run_active_learning(
    demos: DemoSet,
    cfg: RewardConfig,
    store: AnnotationStore,
    *,
    generator: torch.Generator,
    rng: np.random.Generator,
    encoder: nn.Module | None = None,
    out_dir: Path | None = None,
    annotator: Annotator | None,
    progress: bool = False,
) -> ActiveResult:
    """Phases I, then ``cfg.active.rounds`` × (II, III).

    Args:
        demos: training windows.
        cfg: reward settings (``irl`` for the optimiser/MDP, ``active`` for the phases).
        store: where counterfactual labels live (read and written).
        generator: torch randomness (init, shuffling).
        rng: numpy randomness (counterfactual sampling).
        encoder: optional frozen encoder (eval mode, no grad).
        out_dir: checkpoints per phase under ``phase1/``, ``round{i}/`` (None: nothing written).
        annotator: labels Phase II's candidates (e.g. :class:`~creste_lab.reward.annotator.WorldAnnotator`, the
            simulated operator); ``None``: only the labels already in ``store`` (a person's) are used.
        progress: tqdm bars.

    Returns:
        An :class:`ActiveResult`.
    """
    a = cfg.active
    sub = (lambda name: None if out_dir is None else Path(out_dir) / name)
    phase1 = train_reward_model(demos, phase1_irl(cfg), cfg.msfcn, generator=generator, encoder=encoder,
                                out_dir=sub("phase1"), config=cfg, progress=progress)  # fmt: skip
    result = ActiveResult(phase1)
    current = phase1.model
    for i in range(a.rounds):
        reward = predict_reward(current, demos.features, encoder=encoder)
        paths, _ = planned_paths(reward, demos, cfg.irl)
        dev = path_deviation(paths, demos)
        idx = select_for_annotation(dev, a.select_hausdorff_m, a.max_selected)
        n_new = annotate_windows(demos, idx, cfg, store, rng, annotator=annotator)
        if a.policy_candidates and annotator is not None:
            n_pol = annotate_policy_paths(demos, idx, paths, store, annotator=annotator)
            logger.info("round %d: the policy's own path added to %d annotations", i, n_pol)
        irl3 = phase3_irl(cfg)
        cf = counterfactual_inputs(demos, store, cfg, irl=irl3)
        logger.info("round %d: %d selected (%d new), %d windows with bad counterfactuals", i, len(idx), n_new,
                    int(cf.has_cf.sum()))  # fmt: skip
        init = copy.deepcopy(current).train() if a.phase3_init == "warm" else None
        train = train_reward_model(demos, irl3, cfg.msfcn, generator=generator, **cf.train_kwargs(), encoder=encoder,
                                   model=init, out_dir=sub(f"round{i}"), config=cfg, progress=progress)  # fmt: skip
        num_bad = sum(len(ann.bad) for ann in store.load_many([demos.key(k) for k in range(len(demos))]).values())
        result.rounds.append(RoundResult(tuple(demos.key(k) for k in idx.tolist()), dev, num_bad, train))
        current = train.model
    return result
