"""Counterfactual MaxEnt IRL: the loss of CREStE (paper Eq. L_IRL; reference §4.6) and one training step.

With ρ_E the expert's visitation, ρ_π the expected visitation of the soft-optimal policy under the
current reward r_φ, and ρ_S the visitation of the counterfactuals an operator marked bad, the
paper's objective raises the reward on expert cells and lowers it on the mixture::

    L_IRL(φ) = ⟨ α·ρ_S + (1 − α)·ρ_π  −  ρ_E ,  r_φ ⟩                         (paper, Eq. L_IRL)

Its gradient with respect to the reward is ``α ρ_S + (1 − α) ρ_π − ρ_E`` because ρ_π is held fixed
(it is computed under ``no_grad``); for α = 0 that is exactly Ziebart's MaxEnt gradient
``D_π(s) − D_E(s)`` (Ziebart 2008, eq. 6 / imitation's "π(s) − D(s)"): the autograd trick is that
the visitation enters as a constant weight on a linear function of r. Samples without any bad
counterfactual use ρ_π alone (the reference does the same). Visitations are masked by the FOV
trapezoid and normalised to sum 1 per sample (``normalize`` = divide by sum + 1e−5, as the
reference). Unlike the reference, ρ_S is masked too (the reference leaves it unmasked so that its
mass outside the FOV is silently wasted, §4.6).

Regularisers, weights from the paper (``IrlConfig``):

- gradient penalty (α_reg = 1.0): ``mean_{b,cells} (‖∂(Σ r̃)/∂x‖₂ − 1)²``, the two-sided
  SMODICE/WGAN-style penalty of the reference, ‖·‖ over input channels;
- smoothness (4.0): ``mean (r(i+1, j) − r(i, j))² + mean (r(i, j+1) − r(i, j))²`` over the masked
  reward — the paper's "reward smoothness penalty", which the reference code does not implement.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from creste_lab.reward.config import IrlConfig
from creste_lab.reward.mdp import (
    NUM_ACTIONS,
    SoftPolicy,
    cells_to_distribution,
    cells_to_mask,
    soft_value_iteration,
    state_visitation,
)

__all__ = [
    "counterfactual_ranking_loss",
    "normalize_visits",
    "mix_visitation",
    "irl_visitation_loss",
    "maxent_loss",
    "gradient_penalty",
    "smoothness_penalty",
    "IrlStep",
    "shifted_goal_value",
    "solve_policy",
    "irl_step",
]

_EPS = 1e-5


def normalize_visits(visits: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mask (optionally) and normalise visitations to sum 1 per sample: ``v / (Σv + 1e−5)``.

    Args:
        visits: (B, H, W) non-negative visitation.
        mask: optional (H, W) or (B, H, W) 0/1 mask.

    Returns:
        (B, H, W) tensor.
    """
    if visits.ndim != 3:
        raise ValueError(f"normalize_visits: expected (B, H, W), got {tuple(visits.shape)}")
    v = visits if mask is None else visits * mask
    return v / (v.sum(dim=(1, 2), keepdim=True) + _EPS)


def mix_visitation(policy_visits: Tensor, cf_visits: Tensor | None, alpha: float, has_cf: Tensor | None = None) -> Tensor:
    """The negative term's visitation: ``α·ρ_S + (1 − α)·ρ_π`` where a sample has counterfactuals, else ρ_π.

    Args:
        policy_visits: (B, H, W) normalised ρ_π.
        cf_visits: (B, H, W) normalised ρ_S, or None (no counterfactuals at all).
        alpha: α in [0, 1]; 0 returns ρ_π unchanged (MaxEnt).
        has_cf: (B,) bool, which samples have at least one bad counterfactual; None = those whose
            ρ_S has mass.

    Returns:
        (B, H, W) tensor.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"mix_visitation: alpha must be in [0, 1], got {alpha}")
    if cf_visits is None or alpha == 0.0:
        return policy_visits
    if cf_visits.shape != policy_visits.shape:
        raise ValueError(f"mix_visitation: cf_visits {tuple(cf_visits.shape)} != policy {tuple(policy_visits.shape)}")
    if has_cf is None:
        has_cf = cf_visits.sum(dim=(1, 2)) > 0
    mixed = alpha * cf_visits + (1.0 - alpha) * policy_visits
    return torch.where(has_cf[:, None, None], mixed, policy_visits)


def irl_visitation_loss(
    reward: Tensor,
    expert_visits: Tensor,
    policy_visits: Tensor,
    cf_visits: Tensor | None = None,
    *,
    alpha: float = 0.0,
    mask: Tensor | None = None,
    has_cf: Tensor | None = None,
    normalize: bool = True,
) -> Tensor:
    """L_IRL = mean_b ⟨α ρ_S + (1−α) ρ_π − ρ_E, M ⊙ r⟩ (paper Eq. L_IRL), visitations masked and normalised.

    Args:
        reward: (B, H, W) reward r_φ (with grad).
        expert_visits: (B, H, W) expert visitation ρ_E (binary or time-weighted; normalised here).
        policy_visits: (B, H, W) expected policy visitation ρ_π (normalised here; treated as constant).
        cf_visits: (B, H, W) counterfactual visitation ρ_S, or None.
        alpha: α; 0 is plain MaxEnt IRL.
        mask: (H, W) FOV mask M, or None for the whole grid.
        has_cf: (B,) bool samples with counterfactuals (None: those with ρ_S mass).
        normalize: True (the reference): every visitation is normalised to sum 1. False (Ziebart's
            expected counts): ρ_E and ρ_π are used as counts and ρ_S is scaled to ρ_π's total, so the
            mixture keeps ρ_π's mass and the gradient on a constant reward is Σρ_π − Σρ_E (path length).

    Returns:
        Scalar loss.

    Raises:
        ValueError: on mismatched shapes.
    """
    if reward.ndim != 3:
        raise ValueError(f"irl_visitation_loss: reward must be (B, H, W), got {tuple(reward.shape)}")
    for name, v in (("expert_visits", expert_visits), ("policy_visits", policy_visits)):
        if v.shape != reward.shape:
            raise ValueError(f"irl_visitation_loss: {name} {tuple(v.shape)} must match reward {tuple(reward.shape)}")
    m = None if mask is None else mask.to(reward.dtype)
    if cf_visits is not None and has_cf is None:
        has_cf = cf_visits.sum(dim=(1, 2)) > 0
    if normalize:
        rho_e = normalize_visits(expert_visits.detach().to(reward.dtype), m)
        rho_pi = normalize_visits(policy_visits.detach().to(reward.dtype), m)
        rho_s = normalize_visits(cf_visits.detach().to(reward.dtype), m) if cf_visits is not None else None
    else:
        def _masked(v: Tensor) -> Tensor:
            v = v.detach().to(reward.dtype)
            return v if m is None else v * m

        rho_e, rho_pi = _masked(expert_visits), _masked(policy_visits)
        rho_s = None
        if cf_visits is not None:
            rho_s = normalize_visits(_masked(cf_visits)) * rho_pi.sum(dim=(1, 2), keepdim=True)
    rho_mix = mix_visitation(rho_pi, rho_s, alpha, has_cf)
    r = reward if m is None else reward * m
    return ((rho_mix - rho_e) * r).sum(dim=(1, 2)).mean()


def maxent_loss(reward: Tensor, expert_visits: Tensor, policy_visits: Tensor, *, mask: Tensor | None = None) -> Tensor:
    """Plain MaxEnt IRL, ``mean_b ⟨ρ_π − ρ_E, M ⊙ r⟩`` — :func:`irl_visitation_loss` with α = 0."""
    return irl_visitation_loss(reward, expert_visits, policy_visits, None, alpha=0.0, mask=mask)


BETWEEN_PUSH = ("both", "worse", "exclusive")
"""How the between-candidate pairs of :func:`counterfactual_ranking_loss` push (its ``between_push``)."""


def counterfactual_ranking_loss(
    reward: Tensor,
    expert_visits: Tensor,
    cf_paths: Tensor,
    cf_weights: Tensor,
    *,
    mask: Tensor | None = None,
    temperature: float = 0.1,
    cf_levels: Tensor | None = None,
    between_weight: float = 0.0,
    between_push: str = "both",
    between_raise: float = 0.0,
    margin: float = 0.0,
    shift: bool = False,
    per_cell: bool = False,
) -> Tensor:
    """Per-trajectory ranking of the expert over its rejected counterfactuals (Bradley–Terry).

    For window b with expert cells E and rejected rasters S_k (binary, masked), the returns per expert cell
    ``R_E = ⟨E, r⟩ / |E|`` and ``R_k = ⟨S_k, r⟩ / |E|`` are compared:
    ``loss_b = Σ_k w_k · softplus((R_k − R_E) / τ) / Σ_k [w_k > 0]``, averaged over the batch (windows
    without a rejected candidate add 0). Cells a candidate shares with the expert cancel exactly, and a
    pair that is already ordered by a few τ stops pushing, unlike the summed ρ_S of
    :func:`irl_visitation_loss`, which pushes down every cell any rejected candidate crosses for as long as
    training lasts.

    With ``cf_levels`` (the operator's severity of each rejection, e.g. 1 for a costly detour, 2 for a road
    crossing) and ``between_weight > 0``, every pair of rejected candidates of one window with different
    severities adds ``between_weight · softplus((R_worse − R_better) / τ)``, averaged over those pairs:
    the operator's reasons order the candidates among themselves, which the expert comparison cannot
    (every candidate is worse than the expert, a road crossing more so than a grass cut).

    Args:
        reward: (B, H, W) reward (with grad).
        expert_visits: (B, H, W) expert visitation (its support is the expert's cells).
        cf_paths: (B, K, H, W) binary rasters of up to K rejected candidates (zeros as padding).
        cf_weights: (B, K) weight of each (0 for padding).
        mask: (H, W) FOV mask, or None for the whole grid.
        temperature: τ, reward per expert cell.
        cf_levels: (B, K) severity of each rejected candidate (higher is worse), or None.
        between_weight: weight of the between-candidate pairs (0: expert pairs only).
        between_push: ``"both"`` (Bradley–Terry: the better candidate is raised as the worse is lowered),
            ``"worse"`` (the better candidate's return is held constant, so every cell of the worse one is
            lowered, the cells the two share included) or ``"exclusive"`` (the better candidate is held
            constant and the gradient reaches only the cells the worse candidate crosses and the better one
            does not: a road crossing is pushed below a grass cut without raising the grass or lowering the
            paving they share). The loss's value is the same in all three.
        between_raise: β ∈ [0, 1], with ``between_push="exclusive"`` only: the cells the better candidate crosses
            alone are raised with weight β (the worse one's are lowered with weight 1; shared cells stay untouched).
            β = 0 is plain "exclusive"; β = 1 has the gradient of "both".
        margin: μ ≥ 0, reward per expert cell: the expert pairs ask for ``R_E − R_k ≥ μ · level_k`` (level 1
            without ``cf_levels``), i.e. ``softplus((R_k − R_E + μ·level_k) / τ)``: a rejected candidate must
            lose to the expert by a gap that grows with its severity, so a road crossing is ordered below a
            grass cut through the expert alone, without raising the grass cut.
        shift: compare returns of ``r − max r`` (the maximum over the mask, per window, held constant), the
            reward soft value iteration and the planner's calibrated cost see: every cell then costs, so a
            candidate longer than the expert loses by its length and a shortcut has to be paid for by its
            cells. Without it the returns use ``r`` as it is: where the reward is positive a detour gains by its
            length and a shortcut loses by its shortness whatever it crosses.
        per_cell: compare mean rewards per cell, ``R_k = ⟨S_k, r⟩ / |S_k|`` (the expert's over its own cells),
            instead of returns per expert cell: a candidate's length no longer counts, only the cells it crosses
            (the held-out metrics score mean cost per metre). Cells shared with the expert then no longer cancel.

    Returns:
        Scalar loss.

    Raises:
        ValueError: on mismatched shapes or a non-positive temperature.

    Example:
        >>> r = torch.tensor([[[0.0, -1.0]]])
        >>> e = torch.tensor([[[1.0, 0.0]]])
        >>> s = torch.tensor([[[[0.0, 1.0]]]])
        >>> round(float(counterfactual_ranking_loss(r, e, s, torch.ones(1, 1), temperature=1.0)), 4)  # softplus(-1)
        0.3133
    """
    if not temperature > 0:
        raise ValueError(f"counterfactual_ranking_loss: temperature must be > 0, got {temperature}")
    if not margin >= 0:
        raise ValueError(f"counterfactual_ranking_loss: margin must be >= 0, got {margin}")
    if not 0.0 <= between_raise <= 1.0:
        raise ValueError(f"counterfactual_ranking_loss: between_raise must be in [0, 1], got {between_raise}")
    if between_raise > 0 and between_push != "exclusive":
        raise ValueError("counterfactual_ranking_loss: between_raise weighs the better candidate's own cells of "
                         "between_push='exclusive'; 'both' raises them fully and 'worse' not at all")
    if per_cell and between_push == "exclusive":
        raise ValueError("counterfactual_ranking_loss: per_cell compares means over each trajectory's own cells, "
                         "which the shared cells of between_push='exclusive' do not split; use 'both' or 'worse'")
    if reward.ndim != 3 or expert_visits.shape != reward.shape:
        raise ValueError(f"counterfactual_ranking_loss: reward {tuple(reward.shape)} and expert_visits "
                         f"{tuple(expert_visits.shape)} must be the same (B, H, W)")  # fmt: skip
    B, H, W = reward.shape
    if cf_paths.ndim != 4 or tuple(cf_paths.shape[0:1]) + tuple(cf_paths.shape[2:]) != (B, H, W):
        raise ValueError(f"counterfactual_ranking_loss: cf_paths must be (B, K, H, W) = ({B}, K, {H}, {W}), "
                         f"got {tuple(cf_paths.shape)}")  # fmt: skip
    if tuple(cf_weights.shape) != tuple(cf_paths.shape[:2]):
        raise ValueError(f"counterfactual_ranking_loss: cf_weights {tuple(cf_weights.shape)} must be "
                         f"{tuple(cf_paths.shape[:2])}")  # fmt: skip
    m = torch.ones(H, W, dtype=reward.dtype) if mask is None else mask.to(reward.dtype)
    e = (expert_visits.detach() > 0).to(reward.dtype) * m
    if shift:
        inside = m > 0
        top = torch.where(inside, reward.detach(), torch.full_like(reward, -math.inf)).amax(dim=(1, 2), keepdim=True)
        reward = reward - torch.where(torch.isfinite(top), top, torch.zeros_like(top))
    n_e = e.sum(dim=(1, 2)).clamp(min=1.0)
    r_e = (e * reward).sum(dim=(1, 2)) / n_e
    s = cf_paths.detach().to(reward.dtype) * m
    n_k = s.sum(dim=(2, 3)).clamp(min=1.0) if per_cell else n_e[:, None]
    r_k = torch.einsum("bkhw,bhw->bk", s, reward) / n_k
    w = cf_weights.detach().to(reward.dtype)
    if cf_levels is not None and tuple(cf_levels.shape) != tuple(w.shape):
        raise ValueError(f"counterfactual_ranking_loss: cf_levels {tuple(cf_levels.shape)} must be {tuple(w.shape)}")
    gap: float | Tensor = 0.0
    if margin > 0:
        gap = margin * (torch.ones_like(w) if cf_levels is None else cf_levels.detach().to(reward.dtype))
    per = (w * torch.nn.functional.softplus((r_k - r_e[:, None] + gap) / temperature)).sum(1)
    count = (w > 0).sum(1).clamp(min=1).to(reward.dtype)
    loss = per / count
    if cf_levels is not None and between_weight > 0:
        lv = cf_levels.detach().to(reward.dtype)
        real = w > 0
        # pair (i, j): i better (lower severity) than j, both real candidates of the window
        ordered = (lv[:, :, None] < lv[:, None, :]) & real[:, :, None] & real[:, None, :]
        if between_push not in BETWEEN_PUSH:
            raise ValueError(f"counterfactual_ranking_loss: between_push must be one of {BETWEEN_PUSH}, got {between_push!r}")
        if between_push == "exclusive":
            # [b, i, j]: the return of the cells i and j both cross; R_j − R_i is the same without them
            shared = torch.einsum("bihw,bjhw,bhw->bij", s, s, reward) / n_e[:, None, None]
            worse_only = r_k[:, None, :] - shared
            better_only = r_k[:, :, None] - shared
            better_only = between_raise * better_only + (1.0 - between_raise) * better_only.detach()
            diff = (worse_only - better_only) / temperature
        else:
            better = r_k.detach() if between_push == "worse" else r_k
            diff = (r_k[:, None, :] - better[:, :, None]) / temperature  # R_j − R_i
        pairs = ordered.to(reward.dtype)
        between = (pairs * torch.nn.functional.softplus(diff)).sum(dim=(1, 2)) / pairs.sum(dim=(1, 2)).clamp(min=1.0)
        loss = loss + between_weight * between
    return loss.mean()


def gradient_penalty(reward: Tensor, inputs: Tensor, *, mask: Tensor | None = None) -> Tensor:
    """Two-sided gradient penalty ``mean_{b, cells in M} (‖∂(Σ M⊙r)/∂x‖₂ − 1)²`` (reference §4.6).

    The mean runs over the masked cells only. (The reference averages over the whole grid, where
    every cell outside the mask has a zero gradient and adds a constant 1 that no parameter can
    change: its logged penalty is mostly that constant, ~0.65 of it on the lab FOV.)

    Args:
        reward: (B, H, W) reward computed from ``inputs`` (graph kept).
        inputs: (B, C, H, W) inputs with ``requires_grad``.
        mask: optional (H, W) mask applied to the reward before summing, and the cells averaged over.

    Returns:
        Scalar penalty (differentiable: uses ``create_graph``).
    """
    if not inputs.requires_grad:
        raise ValueError("gradient_penalty: inputs must require grad (call inputs.requires_grad_(True))")
    m = None if mask is None else mask.to(reward.dtype)
    r = reward if m is None else reward * m
    (g,) = torch.autograd.grad(r.sum(), inputs, create_graph=True)
    norm = torch.sqrt((g * g).sum(dim=1) + 1e-12)
    pen = (norm - 1.0) ** 2
    if m is None:
        return pen.mean()
    return (pen * m).sum() / (m.sum() * pen.shape[0]).clamp_min(1.0)


def smoothness_penalty(reward: Tensor, *, mask: Tensor | None = None) -> Tensor:
    """Squared finite differences of the reward between 4-neighbours (paper's smoothness penalty).

    Args:
        reward: (B, H, W).
        mask: optional (H, W) mask; only pairs with both cells inside count.

    Returns:
        Scalar ``mean (Δ_row r)² + mean (Δ_col r)²``.
    """
    dr = reward[:, 1:, :] - reward[:, :-1, :]
    dc = reward[:, :, 1:] - reward[:, :, :-1]
    if mask is None:
        return (dr**2).mean() + (dc**2).mean()
    m = mask.to(reward.dtype)
    mr = m[1:, :] * m[:-1, :]
    mc = m[:, 1:] * m[:, :-1]
    return (dr**2 * mr).sum() / (mr.sum() * reward.shape[0] + _EPS) + (dc**2 * mc).sum() / (mc.sum() * reward.shape[0] + _EPS)


def shifted_goal_value(cfg: IrlConfig) -> float:
    """Goal value for a reward shifted to ``max r = 0``: ``(T·log 8 + goal_bonus) / (1 − γ)``.

    Example:
        >>> round(shifted_goal_value(IrlConfig(discount=0.9, temperature=1.0, goal_bonus=0.0)), 3)  # 10·log 8
        20.794
    """
    return (cfg.temperature * math.log(NUM_ACTIONS) + cfg.goal_bonus) / (1.0 - cfg.discount)


def solve_policy(
    reward: Tensor, start_cells: Tensor, goal_cells: Tensor, cfg: IrlConfig, *, mask: Tensor | None = None
) -> tuple[SoftPolicy, Tensor]:
    """Soft VI with the absorbing goal and the policy's expected visitation, under ``no_grad``.

    The goal's value is ``(max r + T·log 8 + goal_bonus)/(1 − γ)`` (see :attr:`IrlConfig.goal_bonus`):
    strictly better than wandering forever on the best cell, so the soft policy is goal-directed.
    The returned policy's values are those of the reward shifted to ``max r = 0`` (same π).

    Args:
        reward: (B, H, W) reward (detached internally).
        start_cells: (B, 2) long (row, col) start states.
        goal_cells: (B, 2) long (row, col) goal states.
        cfg: discount, slip, temperature, VI cap / tolerance, horizon, ``visitation`` and ``fov_walls``.
        mask: (H, W) FOV mask for ``cfg.fov_walls`` (ignored otherwise).

    Returns:
        ``(policy, visits)`` with visits (B, H, W) = :attr:`Visitation.total`.

    With ``cfg.visitation == "counts"`` the reward is not shifted: the goal is worth
    ``(T·log 8 + goal_bonus)/(1 − γ)`` in absolute terms, so the reward's level sets how much each
    step costs against reaching the goal, and the counts loss learns it.
    """
    with torch.no_grad():
        r = reward.detach().float()
        if cfg.fov_walls and mask is not None:
            inside = mask.to(torch.bool)
            worst = torch.where(inside, r, torch.full_like(r, math.inf)).amin(dim=(1, 2), keepdim=True) - 1.0
            r = torch.where(inside, r, worst)
        if cfg.visitation == "distribution":
            # The policy is invariant to a per-sample shift of the reward; shifting so that max r = 0 lets
            # one goal value (T·log 8 + goal_bonus) / (1 − γ) serve every sample of the batch.
            r = r - r.amax(dim=(1, 2), keepdim=True)
        _, H, W = r.shape
        goal = cells_to_mask(goal_cells, H, W)
        policy = soft_value_iteration(
            r, goal, discount=cfg.discount, slip=cfg.slip, temperature=cfg.temperature,
            max_iters=cfg.vi_iters, tol=cfg.vi_tol, goal_value=shifted_goal_value(cfg),
        )  # fmt: skip
        start = cells_to_distribution(start_cells, H, W, dtype=r.dtype)
        visits = state_visitation(policy, start, horizon=cfg.horizon).total
    return policy, visits


@dataclass(frozen=True)
class IrlStep:
    """Everything one IRL step computed (returned for logging, notebooks and tests)."""

    loss: Tensor
    """Scalar total loss (with grad)."""
    vis_loss: Tensor
    """Scalar L_IRL term (detached)."""
    grad_penalty: Tensor
    """Scalar gradient penalty (detached)."""
    smooth_penalty: Tensor
    """Scalar smoothness penalty (detached)."""
    reward: Tensor
    """(B, H, W) reward (detached)."""
    policy: SoftPolicy
    """The soft policy under the reward."""
    policy_visits: Tensor
    """(B, H, W) expected policy visitation (unnormalised totals)."""
    expert_visits: Tensor
    """(B, H, W) expert visitation as given."""
    cf_visits: Tensor | None
    """(B, H, W) counterfactual visitation as given, or None."""
    rank_loss: Tensor | None = None
    """Scalar counterfactual ranking term (detached; None when not computed)."""


def irl_step(
    model: nn.Module,
    features: Tensor,
    expert_visits: Tensor,
    start_cells: Tensor,
    goal_cells: Tensor,
    cfg: IrlConfig,
    *,
    cf_visits: Tensor | None = None,
    cf_paths: Tensor | None = None,
    cf_weights: Tensor | None = None,
    cf_levels: Tensor | None = None,
    mask: Tensor | None = None,
) -> IrlStep:
    """Forward one batch: reward, soft VI + visitation (no grad), loss with both penalties.

    The caller does ``step.loss.backward()`` and the optimiser step. Inputs are detached and marked
    ``requires_grad`` for the gradient penalty, so no gradient reaches an upstream encoder.

    Args:
        model: r_φ, (B, C, H, W) → (B, H, W).
        features: (B, C, H, W) structured BEV inputs.
        expert_visits: (B, H, W) ρ_E.
        start_cells: (B, 2) start states.
        goal_cells: (B, 2) goal states.
        cfg: loss weights, α and MDP settings.
        cf_visits: (B, H, W) ρ_S (zeros for samples without counterfactuals) or None.
        cf_paths: (B, K, H, W) rasters of the rejected candidates for the ranking term
            (:func:`counterfactual_ranking_loss`, weight ``cfg.cf_rank_weight``), or None.
        cf_weights: (B, K) their weights (0 = padding); required with ``cf_paths``.
        cf_levels: (B, K) their severities for the between-candidate pairs (``cfg.cf_rank_between_weight``), or None.
        mask: (H, W) FOV mask, or None.

    Returns:
        An :class:`IrlStep`.
    """
    x = features.detach().clone().requires_grad_(True)
    reward = model(x)
    policy, visits = solve_policy(reward, start_cells, goal_cells, cfg, mask=mask)
    vis = irl_visitation_loss(reward, expert_visits, visits, cf_visits, alpha=cfg.alpha, mask=mask,
                              normalize=cfg.visitation == "distribution")  # fmt: skip
    zero = reward.new_zeros(())
    gp = gradient_penalty(reward, x, mask=mask) if cfg.grad_penalty_weight > 0 else zero
    sm = smoothness_penalty(reward, mask=mask) if cfg.smooth_weight > 0 else zero
    loss = cfg.maxent_weight * vis + cfg.grad_penalty_weight * gp + cfg.smooth_weight * sm
    rank = None
    if cf_paths is not None and cfg.cf_rank_weight > 0:
        if cf_weights is None:
            raise ValueError("irl_step: cf_paths needs cf_weights")
        rank = counterfactual_ranking_loss(reward, expert_visits, cf_paths, cf_weights, mask=mask,
                                           temperature=cfg.cf_rank_temperature, cf_levels=cf_levels,
                                           between_weight=cfg.cf_rank_between_weight,
                                           between_push=cfg.cf_rank_between_push,
                                           between_raise=cfg.cf_rank_between_raise,
                                           margin=cfg.cf_rank_margin, shift=cfg.cf_rank_shift,
                                           per_cell=cfg.cf_rank_per_cell)  # fmt: skip
        loss = loss + cfg.cf_rank_weight * rank
        rank = rank.detach()
    return IrlStep(loss, vis.detach(), gp.detach(), sm.detach(), reward.detach(), policy, visits, expert_visits, cf_visits,
                   rank)  # fmt: skip
