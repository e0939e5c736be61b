"""Metrics of a learned reward on held-out demonstrations (expert match, counterfactual ranking, regret).

- **Planned path**: the greedy rollout of the goal-directed soft policy under the reward (soft VI with
  the expert's goal absorbing, then argmax moves from the start cell, at most ``2·horizon`` moves,
  :func:`~creste_lab.reward.mdp.greedy_path`) — the reference's ``state_preds``. In metres: the
  expert's start point, the visited cell centres, and the expert's goal point if the goal was reached.
- **Expert-match rate**: fraction of samples whose planned path lies within 1 m (symmetric Hausdorff)
  of the expert's in-grid path.
- **Counterfactual ranking accuracy**: over every (sample, bad candidate) pair, the fraction where the
  expert path *scores* strictly above the candidate. A path's score is minus its integral of the
  runtime costmap ``minmax(−r)`` (reference §7: the deployed cost is min-max normalised negative
  reward), so longer paths and low-reward cells both cost.
- **Between-candidate accuracy**: over pairs of two candidates of one window whose hidden cost per metre
  differs by more than 10 %, the fraction the learned mean cost per metre orders alike (the expert apart).
- **Operator ranking accuracy**: the same over pairs of two candidates the operator judged with different
  severities (accepted, a costly detour, a road crossing or long grass run), the judgement the closed loop's
  interventions follow.
- **True-cost regret**: ``path_cost(planned) − path_cost(expert)`` in the world's hidden
  cost units (cost/m × m); planned paths touching a lethal cell have infinite cost and are counted
  in ``lethal_rate`` instead of the regret mean. The planned path is a staircase of 0.2 m cells, so a
  perfect reward still pays a few per cent of length over the smooth expert.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np
import torch
from torch import Tensor

from creste_lab.data.classes import Terrain
from creste_lab.data.groundtruth import RasterLayers
from creste_lab.geometry import BevGrid
from creste_lab.polyline import hausdorff_m, path_cost, polyline_length_m
from creste_lab.reward.annotations import BAD, Annotation, severity_levels
from creste_lab.reward.config import IrlConfig
from creste_lab.reward.demos import DemoSet, _densify, ego_to_world, path_cells
from creste_lab.reward.irl import solve_policy
from creste_lab.reward.mdp import greedy_path

__all__ = [
    "RewardReport",
    "RankingReport",
    "CostRasters",
    "CLASS_GROUPS",
    "OPERATOR_LEVELS",
    "planned_paths",
    "path_score",
    "path_mean_cost",
    "path_deviation",
    "rollout_deviation",
    "evaluate_reward",
    "oracle_reward",
    "pairwise_auc",
    "cost_ranking",
    "ranking_by_cell_kind",
    "PairKindScore",
    "CELL_KINDS",
    "cost_by_range",
    "planner_class_cost",
    "RANGE_BINS_M",
    "class_group_index",
]


@dataclass(frozen=True)
class RewardReport:
    """Held-out metrics of one reward."""

    n_samples: int
    """Windows evaluated."""
    expert_match_rate: float
    """Fraction of planned paths within ``match_m`` Hausdorff of the expert."""
    mean_hausdorff_m: float
    """Mean Hausdorff distance planned ↔ expert, metres."""
    goal_reached_rate: float
    """Fraction of greedy rollouts that reach the goal cell."""
    mean_regret: float
    """Mean true-cost regret over planned paths of finite cost (cost units)."""
    median_regret: float
    """Median true-cost regret over planned paths of finite cost."""
    relative_regret: float
    """Mean of regret / expert cost over finite paths."""
    lethal_rate: float
    """Fraction of planned paths touching a lethal cell (infinite true cost)."""
    cf_pairs: int
    """(sample, bad candidate) pairs ranked."""
    cf_ranking_accuracy: float
    """Fraction of pairs where the expert scores above the bad candidate (NaN without pairs)."""
    cf_surface_pairs: int = 0
    """Pairs whose bad candidate costs more per metre of hidden cost than the expert (> 10 %, or lethal)."""
    cf_surface_accuracy: float = math.nan
    """Over those, the fraction whose expert has the lower mean learned cost per metre (ties: 1/2)."""
    cf_between_pairs: int = 0
    """Pairs of two candidates of one window (the expert left out) whose hidden cost per metre differs by > 10 %
    (one of them lethal included, both lethal excluded)."""
    cf_between_accuracy: float = math.nan
    """Over those, the fraction where the candidate of lower hidden cost per metre also has the lower mean learned
    cost per metre (ties: 1/2): how the reward orders two departures from the expert (a grass cut against a road
    detour), which demonstrations alone do not teach."""
    cf_operator_pairs: int = 0
    """Pairs of two candidates of one window (the expert left out) that the operator judged with different
    severities (:func:`~creste_lab.reward.annotations.severity_levels`: 0 accepted, then the level of the worst
    reason, e.g. 1 for a costly detour, 2 for a road crossing or a long grass run beside paving)."""
    cf_operator_accuracy: float = math.nan
    """Over those, the fraction where the candidate the operator judged less severely has the lower mean learned
    cost per metre (ties: 1/2): :attr:`cf_between_accuracy` with the operator's judgement, the one the closed
    loop's interventions follow, in place of the hidden cost."""

    def to_dict(self) -> dict:
        """Plain dict."""
        return asdict(self)


def planned_paths(reward: Tensor, demos: DemoSet, cfg: IrlConfig, *, batch_size: int = 16) -> tuple[list[np.ndarray], np.ndarray]:
    """Greedy goal-directed rollouts under a reward, in ego metres (see the module docstring).

    Args:
        reward: (N, H, W) rewards of the demos.
        demos: the windows (start and goal cells, expert paths).
        cfg: MDP settings.
        batch_size: VI batch.

    Returns:
        ``(paths, reached)``: N (K_i, 2) ego-frame paths and an (N,) bool array.
    """
    grid = demos.grid
    paths, reached = [], []
    fov = torch.from_numpy(demos.spec.fov_mask())
    for b in range(0, len(demos), batch_size):
        sl = slice(b, b + batch_size)
        policy, _ = solve_policy(reward[sl], demos.start_cells[sl], demos.goal_cells[sl], cfg, mask=fov)
        cells = greedy_path(policy, demos.start_cells[sl], 2 * cfg.horizon).numpy()
        for k, c in enumerate(cells):
            w = demos.windows[b + k]
            goal = np.asarray(w.goal_cell)
            hit = np.flatnonzero((c == goal).all(1))
            stop = hit[0] + 1 if len(hit) else len(c)
            c = c[:stop]
            # drop repeats (a rollout that stalls at the border)
            keep = np.concatenate([[True], (np.diff(c, axis=0) != 0).any(1)])
            xy = grid.cell_to_world(c[keep])
            pts = [w.path_ego[:1], xy] + ([w.path_ego[-1:]] if len(hit) else [])
            paths.append(np.concatenate(pts))
            reached.append(bool(len(hit)))
    return paths, np.asarray(reached)


def _minmax_cost(reward: Tensor | np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """The costmap ``minmax(−r)`` (min and max over ``mask`` when given)."""
    r = reward.detach().cpu().numpy() if isinstance(reward, Tensor) else np.asarray(reward)
    sel = r if mask is None else r[mask]
    lo, hi = float(sel.min()), float(sel.max())
    return (hi - r) / max(hi - lo, 1e-9)


def _path_cost_integral(cost: np.ndarray, xy_ego: np.ndarray, grid: BevGrid) -> tuple[float, float]:
    """(∫ cost ds, length) along the in-grid part of a path (metres × cost, metres)."""
    rc = path_cells(xy_ego, grid)
    pts, _ = _densify(rc, 0.25)
    inside = (pts[:, 0] >= 0) & (pts[:, 0] < grid.rows) & (pts[:, 1] >= 0) & (pts[:, 1] < grid.cols)
    if not inside.all():
        pts = pts[: int(np.argmin(inside))]
    if len(pts) < 2:
        return 0.0, 0.0
    ds = np.linalg.norm(np.diff(pts, axis=0), axis=1) * grid.resolution_m
    mid = np.floor(0.5 * (pts[1:] + pts[:-1])).astype(np.int64)
    return float(np.sum(cost[mid[:, 0], mid[:, 1]] * ds)), float(ds.sum())


def path_score(reward: Tensor | np.ndarray, xy_ego: np.ndarray, grid: BevGrid, *, mask: np.ndarray | None = None) -> float:
    """Minus the integral of the costmap ``minmax(−r)`` along a path (higher is better).

    Args:
        reward: (H, W) reward.
        xy_ego: (K, 2) ego path, metres (cut where it leaves the grid).
        grid: the reward grid.
        mask: optional (H, W) bool region over which min and max are taken.

    Returns:
        The score (≤ 0), in metres × normalised cost.
    """
    return -_path_cost_integral(_minmax_cost(reward, mask), xy_ego, grid)[0]


def path_mean_cost(reward: Tensor | np.ndarray, xy_ego: np.ndarray, grid: BevGrid, *, mask: np.ndarray | None = None) -> float:
    """Mean of the costmap ``minmax(−r)`` per metre along a path's in-grid part (0 for a path shorter than a cell)."""
    return _mean(*_path_cost_integral(_minmax_cost(reward, mask), xy_ego, grid))


def _mean(integral: float, length: float) -> float:
    return integral / length if length > 0 else 0.0


class CostRasters(RasterLayers, Protocol):
    """Ground-truth rasters with the hidden cost: what ``world_of`` gives (the embedded world, a ``WorldCrop``)."""

    @property
    def cost(self) -> np.ndarray:
        """(ny, nx) hidden operator cost per metre on ``grid`` (+inf lethal)."""
        ...


def _true_cost_per_m(world: CostRasters, pose_xyyaw: np.ndarray, xy_ego: np.ndarray) -> float:
    xy = ego_to_world(pose_xyyaw, xy_ego)
    length = polyline_length_m(xy)
    return _mean(path_cost(world.grid, world.cost, xy), length)


def _ordered(cheaper: float, dearer: float) -> float:
    """1 when the learned cost orders two paths as ``cheaper < dearer``, 1/2 on a tie (within 1e-9), else 0."""
    d = dearer - cheaper
    return 1.0 if d > 1e-9 else 0.5 if abs(d) <= 1e-9 else 0.0


def _between_pairs(true: Sequence[float], learned: Sequence[float]) -> tuple[int, float]:
    """(pairs, correct) of :attr:`RewardReport.cf_between_accuracy` over one window's candidates.

    Args:
        true: hidden cost per metre of each candidate (inf: lethal).
        learned: mean learned cost per metre of each candidate.
    """
    pairs, correct = 0, 0.0
    for i in range(len(true)):
        for j in range(i + 1, len(true)):
            lo, hi = (i, j) if true[i] <= true[j] else (j, i)
            if math.isinf(true[lo]) or not true[hi] > 1.1 * true[lo]:
                continue
            pairs += 1
            correct += _ordered(learned[lo], learned[hi])
    return pairs, correct


def _level_pairs(levels: Sequence[float], learned: Sequence[float]) -> tuple[int, float]:
    """(pairs, correct) of :attr:`RewardReport.cf_operator_accuracy` over one window's candidates.

    Args:
        levels: the operator's severity of each candidate (0: accepted).
        learned: mean learned cost per metre of each candidate.
    """
    pairs, correct = 0, 0.0
    for i in range(len(levels)):
        for j in range(i + 1, len(levels)):
            if levels[i] == levels[j]:
                continue
            lo, hi = (i, j) if levels[i] < levels[j] else (j, i)
            pairs += 1
            correct += _ordered(learned[lo], learned[hi])
    return pairs, correct


def path_deviation(paths: list[np.ndarray], demos: DemoSet) -> np.ndarray:
    """(N,) Hausdorff distance (m) between each of ``paths`` (ego frame) and its window's expert path."""
    return np.asarray([hausdorff_m(p, w.path_ego, resolution_m=0.05) for p, w in zip(paths, demos.windows, strict=True)])


def rollout_deviation(reward: Tensor, demos: DemoSet, cfg: IrlConfig) -> np.ndarray:
    """(N,) Hausdorff distance (m) between each planned path and its expert (Phase II selection)."""
    return path_deviation(planned_paths(reward, demos, cfg)[0], demos)


def oracle_reward(demos: DemoSet, *, lethal_reward: float = -20.0) -> Tensor:
    """(N, H, W) reward = −hidden cost (lethal cells at ``lethal_reward``): an upper-bound baseline."""
    c = demos.require_cost("oracle_reward").clone()
    return torch.where(torch.isfinite(c), -c, torch.full_like(c, lethal_reward))


OPERATOR_LEVELS: dict[str, int] = {"costly": 1, "offpath": 2, "road": 2, "lethal": 2}
"""Severity of each rejection reason as the closed-loop operator acts on it, for
:attr:`RewardReport.cf_operator_accuracy`: a costly detour is tolerated, while a road crossing, a lethal contact
and a long grass run beside paving each make it take over. Fixed, so the score does not move with the levels a
recipe trains on (:attr:`~creste_lab.reward.config.ActiveConfig.reason_levels`)."""

CLASS_GROUPS: dict[str, tuple[Terrain, ...]] = {
    "paved": (Terrain.SIDEWALK, Terrain.FOOTWAY, Terrain.CROSSWALK, Terrain.RAMP),
    "grass": (Terrain.GRASS,),
    "dirt": (Terrain.DIRT,),
    "road": (Terrain.ROAD,),
    "curb": (Terrain.CURB,),
    "obstacle": (Terrain.BUILDING, Terrain.POLE, Terrain.TREE, Terrain.BENCH, Terrain.PARKED_CAR),
}
"""Terrain groups of the per-class-pair ranking, in the operator's order of preference (cost per metre:
paved 1, grass 2.5, dirt 3, then the lethal road, curbs and obstacles)."""


def class_group_index() -> np.ndarray:
    """(256,) int64 terrain class value → index into ``list(CLASS_GROUPS)`` (-1 for a class of no group)."""
    group_of = np.full(256, -1, np.int64)
    for g, classes in enumerate(CLASS_GROUPS.values()):
        for c in classes:
            group_of[int(c)] = g
    return group_of


_GROUP_PAIRS = (
    ("paved", "grass"), ("paved", "dirt"), ("grass", "dirt"), ("paved", "road"), ("grass", "road"),
    ("dirt", "road"), ("paved", "curb"), ("paved", "obstacle"), ("grass", "curb"),
)  # fmt: skip


def pairwise_auc(low: np.ndarray, high: np.ndarray) -> float:
    """``P(low_i < high_j) + ½ P(low_i == high_j)`` over all pairs (the Mann–Whitney AUC); NaN if either is empty.

    Example:
        >>> pairwise_auc(np.array([0.0, 1.0]), np.array([1.0, 2.0]))
        0.875
    """
    a = np.sort(np.asarray(low, np.float64).ravel())
    b = np.asarray(high, np.float64).ravel()
    if len(a) == 0 or len(b) == 0:
        return math.nan
    left = np.searchsorted(a, b, side="left").astype(np.float64)
    right = np.searchsorted(a, b, side="right").astype(np.float64)
    return float((left + 0.5 * (right - left)).sum() / (len(a) * len(b)))


def _cost_levels(cost: np.ndarray, level_step: float) -> np.ndarray:
    """True costs as levels of ``level_step`` (lethal = +inf, the top level)."""
    return np.where(np.isfinite(cost), np.round(cost / level_step), np.inf)


def _concordance(level_a: np.ndarray, pred_a: np.ndarray, level_b: np.ndarray | None = None,
                 pred_b: np.ndarray | None = None) -> tuple[float, float]:  # fmt: skip
    """(concordant pairs, pairs) over the pairs of a cell of ``a`` and a cell of ``b`` of a higher true-cost level:
    concordant when the predicted cost of the ``a`` cell is the lower (a tie counts ½). ``b`` defaults to ``a``:
    every pair of cells of different level."""
    if level_b is None or pred_b is None:
        level_b, pred_b = level_a, pred_a
    conc = pairs = 0.0
    for level in np.unique(level_b):
        cheaper = np.sort(pred_a[level_a < level])
        if not len(cheaper):
            continue
        dearer = pred_b[level_b == level]
        left = np.searchsorted(cheaper, dearer, side="left").astype(np.float64)
        right = np.searchsorted(cheaper, dearer, side="right").astype(np.float64)
        conc += float((left + 0.5 * (right - left)).sum())
        pairs += float(len(cheaper) * len(dearer))
    return conc, pairs


@dataclass(frozen=True)
class RankingReport:
    """How well a learned cost orders cells as the hidden operator cost does (:func:`cost_ranking`)."""

    within_frame: float
    """Pairs of FOV cells of one frame with different true cost, ordered alike by −r (pooled over frames)."""
    pooled: float
    """The same over pairs drawn from all frames' cells (a fixed normalisation's view)."""
    per_pair: dict[str, float]
    """``"a<b"`` → AUC of the learned cost of class group a below that of b (pooled), :data:`CLASS_GROUPS`."""
    group_mean_cost: dict[str, float]
    """Mean learned cost (−r) per class group, pooled (NaN for an absent group)."""
    cells: int
    """FOV cells scored."""

    def to_dict(self) -> dict:
        """Plain dict."""
        return asdict(self)


def _reward_and_fov(reward: Tensor | np.ndarray, demos: DemoSet, name: str,
                    max_range_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """``reward`` as an array checked against the windows, and the FOV mask (within ``max_range_m`` when given);
    errors name the calling metric ``name``."""
    r = reward.detach().cpu().numpy() if isinstance(reward, Tensor) else np.asarray(reward)
    cost = demos.require_cost(name)
    if r.shape != tuple(cost.shape):
        raise ValueError(f"{name}: reward {r.shape} must match the demos' cost {tuple(cost.shape)}")
    fov = demos.spec.fov_mask()
    if max_range_m is not None:
        xy = demos.grid.cell_centres()
        fov = fov & (np.hypot(xy[..., 0], xy[..., 1]) < max_range_m)
        if not fov.any():
            raise ValueError(f"{name}: no FOV cell is closer than max_range_m={max_range_m}")
    return r, fov


def cost_ranking(
    reward: Tensor | np.ndarray,
    demos: DemoSet,
    world_of: Callable[[str], RasterLayers],
    *,
    level_step: float = 0.25,
    pooled_cells: int = 200_000,
    seed: int = 0,
    max_range_m: float | None = None,
) -> RankingReport:
    """Pairwise ranking agreement of the learned cost −r with the hidden operator cost over FOV cells.

    True costs are grouped into levels of ``level_step`` cost per metre (lethal = +inf is the top
    level) so that soft-margin cells near a curb rank above plain paving; pairs within one level are
    not scored. Class groups use the terrain class at the cell centre.

    Args:
        reward: (N, H, W) learned reward of every window of ``demos``.
        demos: the windows (their hidden ``cost``) on the reward grid.
        world_of: area name → world (for the terrain classes).
        level_step: width of a true-cost level, cost per metre.
        pooled_cells: subsample this many cells for the pooled score (seeded).
        seed: subsample seed.
        max_range_m: score only FOV cells closer to the robot than this (e.g. the arc planner's 6 m reach, the part of
            the cost map a plan reads); None: the whole FOV.

    Returns:
        A :class:`RankingReport`.

    Raises:
        ValueError: ``reward`` does not match the windows, or ``max_range_m`` leaves no FOV cell.
    """
    from creste_lab.reward.bev_inputs import world_bev_terrain

    r, fov = _reward_and_fov(reward, demos, "cost_ranking", max_range_m)
    cost = demos.require_cost("cost_ranking")
    conc = pairs = 0.0
    all_true, all_pred, all_group = [], [], []
    group_of = class_group_index()
    names = list(CLASS_GROUPS)
    for k, w in enumerate(demos.windows):
        lv = _cost_levels(cost[k].numpy()[fov].astype(np.float64), level_step)
        p = -r[k][fov].astype(np.float64)
        dc, dp = _concordance(lv, p)
        conc, pairs = conc + dc, pairs + dp
        terr = world_bev_terrain(world_of(w.area), w.pose_xyyaw, demos.grid)[fov]
        all_true.append(lv)
        all_pred.append(p)
        all_group.append(group_of[terr])
    lv_all, p_all, g_all = np.concatenate(all_true), np.concatenate(all_pred), np.concatenate(all_group)
    rng = np.random.default_rng(seed)
    sub = rng.choice(len(lv_all), size=min(pooled_cells, len(lv_all)), replace=False)
    pc, pp = _concordance(lv_all[sub], p_all[sub])
    per_pair = {}
    for a, b in _GROUP_PAIRS:
        per_pair[f"{a}<{b}"] = pairwise_auc(p_all[g_all == names.index(a)], p_all[g_all == names.index(b)])
    means = {n: float(p_all[g_all == i].mean()) if (g_all == i).any() else math.nan for i, n in enumerate(names)}
    return RankingReport(
        within_frame=conc / pairs if pairs else math.nan, pooled=pc / pp if pp else math.nan, per_pair=per_pair,
        group_mean_cost=means, cells=int(len(lv_all)),
    )  # fmt: skip


CELL_KINDS: tuple[str, ...] = ("", "+soft", ":inflated")
"""Suffixes of a cell's group name in :func:`ranking_by_cell_kind`: plain (at most its class's own cost level, the
most common one among the class's cells), ``+soft`` (dearer than that: in the soft band beside a lethal cell),
``:inflated`` (a class with free cells, lethal here: inside the robot's inflation of an obstacle or curb)."""


@dataclass(frozen=True)
class PairKindScore:
    """The within-frame pairs of one kind of cell pair (:func:`ranking_by_cell_kind`)."""

    share: float
    """Fraction of all scored pairs that are of this kind."""
    concordance: float
    """Fraction of them the learned cost orders as the hidden cost does (ties ½)."""
    lost: float
    """Misordered pairs of this kind as a fraction of all pairs: the kinds' ``lost`` add up to ``1 − within_frame``."""


def ranking_by_cell_kind(
    reward: Tensor | np.ndarray,
    demos: DemoSet,
    world_of: Callable[[str], RasterLayers],
    *,
    level_step: float = 0.25,
    max_range_m: float | None = None,
) -> dict[str, PairKindScore]:
    """Where :func:`cost_ranking`'s within-frame pairs are won and lost, by what the two cells of a pair are.

    Each FOV cell is named by its class group (:data:`CLASS_GROUPS`, ``"other"`` for unknown ground) and a suffix of
    :data:`CELL_KINDS`, so ``"paved < paved+soft"`` holds the pairs of plain paving against paving in a curb's soft
    band and ``"grass < dirt"`` those of plain grass against plain dirt. A pair is keyed cheaper cell first by the
    hidden cost and scored exactly as :attr:`RankingReport.within_frame` scores it, so
    ``1 − Σ lost == within_frame``.

    Args:
        reward: (N, H, W) learned reward of every window of ``demos``.
        demos: the windows (their hidden ``cost``).
        world_of: area name → world (for the terrain classes).
        level_step: width of a true-cost level, cost per metre (as :func:`cost_ranking`).
        max_range_m: only FOV cells closer to the robot than this; None: the whole FOV.

    Returns:
        ``{"a < b": PairKindScore}``, the kinds that lose most first.

    Raises:
        ValueError: ``reward`` does not match the windows, or ``max_range_m`` leaves no FOV cell.
    """
    from creste_lab.reward.bev_inputs import world_bev_terrain

    r, fov = _reward_and_fov(reward, demos, "ranking_by_cell_kind", max_range_m)
    cost = demos.require_cost("ranking_by_cell_kind")
    names = [*CLASS_GROUPS, "other"]
    group_of = class_group_index()
    frames = []
    for k, w in enumerate(demos.windows):
        lv = _cost_levels(cost[k].numpy()[fov].astype(np.float64), level_step)
        terr = world_bev_terrain(world_of(w.area), w.pose_xyyaw, demos.grid)[fov]
        frames.append((lv, terr, -r[k][fov].astype(np.float64)))
    all_lv, all_t = np.concatenate([f[0] for f in frames]), np.concatenate([f[1] for f in frames])
    base = np.full(256, np.inf)  # a class's own level: the most common finite one among its cells
    for t in np.unique(all_t):
        finite = all_lv[(all_t == t) & np.isfinite(all_lv)]
        if len(finite):
            values, counts = np.unique(finite, return_counts=True)
            base[t] = values[np.argmax(counts)]
    conc: dict[tuple[int, int], float] = {}
    pairs: dict[tuple[int, int], float] = {}
    for lv, terr, p in frames:
        g = group_of[terr]
        b_t = base[terr]
        kind = np.where(np.isfinite(b_t) & ~np.isfinite(lv), 2, np.where(lv > b_t, 1, 0))
        code = np.where(g >= 0, g, len(names) - 1) * len(CELL_KINDS) + kind
        cells = {int(c): (lv[code == c], p[code == c]) for c in np.unique(code)}
        for a, (la, pa) in cells.items():
            for b, (lb, pb) in cells.items():
                dc, dp = _concordance(la, pa, lb, pb)
                if dp:
                    conc[a, b] = conc.get((a, b), 0.0) + dc
                    pairs[a, b] = pairs.get((a, b), 0.0) + dp
    total = sum(pairs.values())
    if not total:
        return {}

    def name(code: int) -> str:
        return names[code // len(CELL_KINDS)] + CELL_KINDS[code % len(CELL_KINDS)]

    out = {f"{name(a)} < {name(b)}": PairKindScore(n / total, conc[(a, b)] / n, (n - conc[(a, b)]) / total)
           for (a, b), n in pairs.items()}  # fmt: skip
    return dict(sorted(out.items(), key=lambda kv: -kv[1].lost))


RANGE_BINS_M: tuple[float, ...] = (0.0, 3.0, 6.0, 9.0, 12.0, 20.0)
"""Edges of the range bins of :func:`cost_by_range`, metres from the robot."""


def cost_by_range(reward: Tensor | np.ndarray, demos: DemoSet, world_of: Callable[[str], RasterLayers], *,
                  bins_m: Sequence[float] = RANGE_BINS_M) -> dict[str, dict[str, float]]:  # fmt: skip
    """Mean learned cost by distance from the robot and class group: does a reward price terrain or range?

    The cost of a frame is −r min–max normalised over its FOV cells (0 = the frame's cheapest, 1 = its dearest), as
    the planner sees it. A reward that prices terrain has class differences within each range bin and a flat "all"
    column; one that prices range has the reverse (measured on the encoder's ``y_bev``: ``docs/results.md``).

    Args:
        reward: (N, H, W) learned reward of every window of ``demos``.
        demos: the windows.
        world_of: area name → world (for the terrain classes).
        bins_m: range bin edges, metres.

    Returns:
        ``{"lo-hi m": {"all": mean, group: mean, ...}}`` (groups of :data:`CLASS_GROUPS` present in the bin).

    Raises:
        ValueError: ``reward`` does not match the windows.
    """
    from creste_lab.reward.bev_inputs import world_bev_terrain

    r, fov = _reward_and_fov(reward, demos, "cost_by_range")
    xy = demos.grid.cell_centres()[fov]
    rng_m = np.hypot(xy[:, 0], xy[:, 1])
    group_of = class_group_index()
    cost = np.stack([_minmax_cost(rk, fov)[fov] for rk in r.astype(np.float64)])
    groups = np.stack([group_of[world_bev_terrain(world_of(w.area), w.pose_xyyaw, demos.grid)[fov]]
                       for w in demos.windows])  # fmt: skip
    out: dict[str, dict[str, float]] = {}
    for a, b in zip(bins_m[:-1], bins_m[1:]):
        m = (rng_m >= a) & (rng_m < b)
        if not m.any():
            continue
        row = {"all": float(cost[:, m].mean())}
        for g, name in enumerate(CLASS_GROUPS):
            sel = groups[:, m] == g
            if sel.any():
                row[name] = float(cost[:, m][sel].mean())
        out[f"{a:g}-{b:g} m"] = row
    return out


def planner_class_cost(
    reward: Tensor | np.ndarray,
    demos: DemoSet,
    world_of: Callable[[str], RasterLayers],
    calibration: tuple[float, float],
    *,
    max_range_m: float | None = None,
) -> dict[str, float]:
    """Mean cost per class group of the FOV cells, in the arc planner's units: how far above paving a reward puts grass.

    The cost is the deployed one with a fixed calibration, ``clip((r_hi − r) / (r_hi − r_lo), 0, 1)``
    (:func:`~creste_lab.planning.navigator.reward_to_cost`; the checkpoint's ``cost_calibration``), so a difference of
    0.3 is 30 % of the whole range the planner's arcs are priced on. The *grass premium* ``grass − paved`` predicts
    how often a reward's robot cuts across grass in closed loop better than the paved < grass ranking AUC does: over
    sixteen ground-truth-BEV rewards, Spearman −0.87 against the held-out grass interventions (over the first twelve,
    AUC −0.66); below 0.2 they cut grass 11–20 times in 20 missions (``docs/reward.md`` §5).

    Args:
        reward: (N, H, W) learned reward of every window of ``demos``.
        demos: the windows.
        world_of: area name → world (for the terrain classes).
        calibration: ``(r_lo, r_hi)`` mapped to cost (1, 0), ``r_hi > r_lo``.
        max_range_m: only FOV cells closer to the robot than this (the arcs' reach); None: the whole FOV.

    Returns:
        ``{group: mean cost}`` for the groups of :data:`CLASS_GROUPS` present.

    Raises:
        ValueError: ``reward`` does not match the windows, the calibration is not finite with ``r_hi > r_lo``, or
            ``max_range_m`` leaves no FOV cell.
    """
    from creste_lab.planning.navigator import reward_to_cost
    from creste_lab.reward.bev_inputs import world_bev_terrain

    r, fov = _reward_and_fov(reward, demos, "planner_class_cost", max_range_m)
    group_of = class_group_index()
    sums = np.zeros(len(CLASS_GROUPS))
    counts = np.zeros(len(CLASS_GROUPS))
    for k, w in enumerate(demos.windows):
        cost = reward_to_cost(r[k], fov, calibration=calibration)[fov]
        g = group_of[world_bev_terrain(world_of(w.area), w.pose_xyyaw, demos.grid)[fov]]
        ok = g >= 0
        sums += np.bincount(g[ok], weights=cost[ok], minlength=len(CLASS_GROUPS))
        counts += np.bincount(g[ok], minlength=len(CLASS_GROUPS))
    return {name: float(sums[i] / counts[i]) for i, name in enumerate(CLASS_GROUPS) if counts[i] > 0}


def evaluate_reward(
    reward: Tensor,
    demos: DemoSet,
    cfg: IrlConfig,
    world_of: Callable[[str], CostRasters],
    *,
    annotations: Sequence[Annotation | None] | None = None,
    match_m: float = 1.0,
    reason_levels: Mapping[str, float] | None = None,
) -> RewardReport:
    """All held-out metrics of a reward (see the module docstring).

    Args:
        reward: (N, H, W) reward of every window of ``demos``.
        demos: held-out windows.
        cfg: MDP settings of the planner.
        world_of: area name → world (for the true cost), e.g. ``lambda a: cached_world(a)``.
        annotations: per window, labelled candidates (ground truth of the simulated annotator) or None.
        match_m: expert-match threshold, metres.
        reason_levels: severity of each rejection reason for :attr:`RewardReport.cf_operator_accuracy`, e.g.
            :data:`OPERATOR_LEVELS` (None: every rejection is level 1).

    Returns:
        A :class:`RewardReport`.
    """
    paths, reached = planned_paths(reward, demos, cfg)
    haus, regrets, rel, lethal = [], [], [], 0
    for p, w in zip(paths, demos.windows):
        haus.append(hausdorff_m(p, w.path_ego, resolution_m=0.05))
        world = world_of(w.area)
        c_plan = path_cost(world.grid, world.cost, ego_to_world(w.pose_xyyaw, p))
        c_exp = path_cost(world.grid, world.cost, ego_to_world(w.pose_xyyaw, w.path_ego))
        if not math.isfinite(c_plan):
            lethal += 1
            continue
        regrets.append(c_plan - c_exp)
        rel.append((c_plan - c_exp) / max(c_exp, 1e-9))
    pairs = correct = surf_pairs = between_pairs = operator_pairs = 0
    surf_correct = between_correct = operator_correct = 0.0
    if annotations is not None:
        fov = demos.spec.fov_mask()
        for k, ann in enumerate(annotations):
            if ann is None:
                continue
            cost = _minmax_cost(reward[k], fov)  # one costmap per window, each path integrated once
            w = demos.windows[k]
            world = world_of(w.area)
            trajs = ann.trajectories  # the expert first
            integral = [_path_cost_integral(cost, t, demos.grid) for t in trajs]
            learned = [_mean(*x) for x in integral]
            true = [_true_cost_per_m(world, w.pose_xyyaw, t) for t in trajs]
            n_pairs, n_correct = _between_pairs(true[1:], learned[1:])
            between_pairs += n_pairs
            between_correct += n_correct
            n_pairs, n_correct = _level_pairs(severity_levels(ann, reason_levels)[1:].tolist(), learned[1:])
            operator_pairs += n_pairs
            operator_correct += n_correct
            for i in np.flatnonzero(np.asarray(ann.labels) == BAD).tolist():
                pairs += 1
                correct += int(integral[0][0] < integral[i][0])  # the expert scores strictly above the candidate
                if true[i] > 1.1 * true[0]:  # inf (lethal) included
                    surf_pairs += 1
                    surf_correct += _ordered(learned[0], learned[i])
    n = len(demos)
    haus_a = np.asarray(haus)
    return RewardReport(
        n_samples=n, expert_match_rate=float(np.mean(haus_a <= match_m)), mean_hausdorff_m=float(haus_a.mean()),
        goal_reached_rate=float(reached.mean()), mean_regret=float(np.mean(regrets)) if regrets else math.nan,
        median_regret=float(np.median(regrets)) if regrets else math.nan,
        relative_regret=float(np.mean(rel)) if rel else math.nan, lethal_rate=lethal / n,
        cf_pairs=pairs, cf_ranking_accuracy=correct / pairs if pairs else math.nan,
        cf_surface_pairs=surf_pairs, cf_surface_accuracy=surf_correct / surf_pairs if surf_pairs else math.nan,
        cf_between_pairs=between_pairs,
        cf_between_accuracy=between_correct / between_pairs if between_pairs else math.nan,
        cf_operator_pairs=operator_pairs,
        cf_operator_accuracy=operator_correct / operator_pairs if operator_pairs else math.nan,
    )  # fmt: skip
