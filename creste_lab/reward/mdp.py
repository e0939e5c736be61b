"""The grid MDP under the CREStE reward: soft value iteration and expected state visitation.

The reward r_φ lives on a BEV grid ``(B, H, W)`` (batch-first; the forward half of the BEV,
64×128 in the reference). Every cell is a state, the reward is per state, and the agent moves
between 8-connected neighbours. This module solves that MDP in the maximum-entropy sense
(:func:`soft_value_iteration`) and propagates the resulting stochastic policy forward to get the
expected state-visitation frequencies (:func:`state_visitation`) that MaxEnt IRL compares with
the expert's. Each fast, vectorised kernel has a slow, loop-over-states twin
(:func:`soft_value_iteration_reference`, :func:`state_visitation_reference`) used by the tests.

Actions (``docs/conventions.md``): index ``a`` moves by ``ACTION_DELTAS[a] = (Δrow, Δcol)``::

    a:     0    1     2    3     4    5     6    7
    name:  N    NE    E    SE    S    SW    W    NW
    Δrow: -1   -1     0   +1    +1   +1     0   -1
    Δcol:  0   +1    +1   +1     0   -1    -1   -1

N is row − 1, i.e. forward (+x in the ego frame, up on screen); E is col + 1, i.e. to the
robot's right (−y) and to the right on screen. The order is clockwise, so actions ``a ± 1 (mod 8)``
are the ±45° neighbours of ``a``. Straight moves cover 1 cell, diagonal moves √2 cells
(``ACTION_STEP_LENGTHS``); as in the paper and the reference code the reward is collected once per
state visited, whatever the step length.

Transition model (shared by value iteration and visitation): action ``a`` moves along ``a`` with
probability ``1 − slip`` and along each of ``a − 1`` and ``a + 1`` with probability ``slip / 2``
(the reference's 0.8 / 0.1 / 0.1 is ``slip = 0.2``; ``slip = 0`` is deterministic).

Leaving the grid: a move whose target cell is outside the grid takes the agent into an absorbing
*exit* state. Its value is ``exit_value``, by default ``min(r) / (1 − γ)``: the return of sitting
forever on the worst cell of the map, a lower bound on every in-grid value, so the policy never
prefers to leave (``exit_value=0`` reproduces the reference's zero padding, which for its r ≥ 0
reward is the same thing). In :func:`state_visitation` the mass that exits is lost and reported
in :attr:`Visitation.lost`.

Goal: cells of ``goal_mask`` are absorbing with a fixed value ``goal_value``, by default
``(max(r) + T·log 8) / (1 − γ)``, an upper bound on every non-goal soft value, so reaching the
goal sooner never hurts and the soft policy is goal-directed. (The reference passes the goal but
ignores it, reference §8.3 item 11; without a goal the policy drifts towards high reward.) Mass
that reaches a goal cell stays there.

With both defaults, adding a constant ``c`` to the reward shifts every value by ``c / (1 − γ)``
and leaves Q − V, hence the policy, unchanged, with or without a goal.

Numerically the iteration runs on ``U = V − V_exit`` with reward ``r − (1 − γ)·V_exit``, so that the
exit contributes 0 and plain zero padding implements it; the values returned are ``V = U + V_exit``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "NUM_ACTIONS",
    "ACTION_NAMES",
    "ACTION_DELTAS",
    "ACTION_STEP_LENGTHS",
    "SoftPolicy",
    "Visitation",
    "transition_kernel",
    "default_exit_value",
    "default_goal_value",
    "soft_value_iteration",
    "soft_value_iteration_reference",
    "state_visitation",
    "state_visitation_reference",
    "greedy_path",
    "expected_move",
    "cells_to_mask",
    "cells_to_distribution",
]

NUM_ACTIONS = 8
"""Number of actions (8-connected moves; no 'stay')."""
ACTION_NAMES: tuple[str, ...] = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
"""Compass names in (row, col) terms: N = row − 1 = forward, E = col + 1 = the robot's right."""
ACTION_DELTAS: tuple[tuple[int, int], ...] = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))
"""``(Δrow, Δcol)`` of each action, clockwise from N, so ``a ± 1 (mod 8)`` are the ±45° neighbours."""
ACTION_STEP_LENGTHS: tuple[float, ...] = tuple(math.hypot(dr, dc) for dr, dc in ACTION_DELTAS)
"""Length of each move in cells: 1 for N/E/S/W, √2 for the diagonals."""

_LOG_A = math.log(NUM_ACTIONS)


# --------------------------------------------------------------------------------------------
# Artefacts
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SoftPolicy:
    """The soft-optimal (maximum-entropy) solution of the grid MDP for one batch of rewards.

    The identities ``V = T·logsumexp_a(Q / T)`` and ``log_pi = (Q − V) / T`` hold in every cell,
    goal cells included (there ``Q = goal_value − T·log 8`` so that ``π`` is uniform; it is never
    used, because mass at a goal does not move).
    """

    V: Tensor
    """(B, H, W) soft state values V(s), reward units (discounted return plus T × entropy)."""
    Q: Tensor
    """(B, 8, H, W) soft action values Q(s, a), action order ``ACTION_NAMES``."""
    log_pi: Tensor
    """(B, 8, H, W) log π(a | s); ``log_pi.exp()`` sums to 1 over dim 1."""
    iters: int
    """Bellman backups performed (≤ ``max_iters``)."""
    residual: Tensor
    """(B,) max |V_k − V_{k−1}| over the map at the last backup (convergence diagnostic)."""
    discount: float
    """γ used by the backup."""
    slip: float
    """Probability of slipping to each ±45° neighbour, split evenly (total ``slip``)."""
    temperature: float
    """Boltzmann temperature T of the soft maximum."""
    exit_value: Tensor
    """(B,) value of the absorbing exit state reached by moving off the grid."""
    goal_value: Tensor | None
    """(B,) value of the absorbing goal cells, or None without a goal."""
    goal_mask: Tensor | None
    """(B, H, W) bool absorbing goal cells, or None."""

    def __post_init__(self) -> None:
        if self.V.ndim != 3:
            raise ValueError(f"SoftPolicy.V: expected (B, H, W), got {tuple(self.V.shape)}")
        B, H, W = self.V.shape
        for name, t in (("Q", self.Q), ("log_pi", self.log_pi)):
            if tuple(t.shape) != (B, NUM_ACTIONS, H, W):
                raise ValueError(f"SoftPolicy.{name}: expected {(B, NUM_ACTIONS, H, W)}, got {tuple(t.shape)}")
        if tuple(self.residual.shape) != (B,) or tuple(self.exit_value.shape) != (B,):
            raise ValueError("SoftPolicy.residual and .exit_value must have shape (B,)")
        if (self.goal_mask is None) != (self.goal_value is None):
            raise ValueError("SoftPolicy: goal_mask and goal_value must both be set or both be None")
        if self.goal_mask is not None and tuple(self.goal_mask.shape) != (B, H, W):
            raise ValueError(f"SoftPolicy.goal_mask: expected {(B, H, W)}, got {tuple(self.goal_mask.shape)}")

    @property
    def pi(self) -> Tensor:
        """(B, 8, H, W) action probabilities π(a | s)."""
        return self.log_pi.exp()

    @property
    def shape(self) -> tuple[int, int, int]:
        """(B, H, W)."""
        B, H, W = self.V.shape
        return (B, H, W)


@dataclass(frozen=True)
class Visitation:
    """Expected state visitation of a policy over a finite horizon of T moves.

    Per step, ``per_step[t].sum((1, 2)) == 1 − lost[t]`` (absorbed goal mass included).
    ``total`` counts expected *visits*: every step spent in a non-goal cell counts, while a goal
    cell counts once on arrival (so ``total`` at a goal cell is the probability of having reached
    it, the terminal-state convention of Ziebart's visitation frequencies; lingering in the
    absorbing goal is not a visit). Hence ``total.sum((1, 2)) == Σ_t (1 − lost[t] − absorbed[t])
    + absorbed[T]``.
    """

    total: Tensor
    """(B, H, W) expected number of visits of each cell over steps 0…T (see above)."""
    lost: Tensor
    """(T+1, B) cumulative mass that has left the grid by step t (``lost[0] == 0``)."""
    absorbed: Tensor
    """(T+1, B) mass sitting in goal cells at step t (zeros without a goal)."""
    per_step: Tensor | None
    """(T+1, B, H, W) state distribution μ_t, or None unless ``return_per_step`` was set."""

    def __post_init__(self) -> None:
        if self.total.ndim != 3:
            raise ValueError(f"Visitation.total: expected (B, H, W), got {tuple(self.total.shape)}")
        B, H, W = self.total.shape
        if self.lost.ndim != 2 or self.lost.shape[1] != B or tuple(self.absorbed.shape) != tuple(self.lost.shape):
            raise ValueError(
                f"Visitation.lost / .absorbed: expected (T+1, {B}), "
                f"got {tuple(self.lost.shape)}, {tuple(self.absorbed.shape)}"
            )
        if self.per_step is not None and tuple(self.per_step.shape) != (self.lost.shape[0], B, H, W):
            want = (self.lost.shape[0], B, H, W)
            raise ValueError(f"Visitation.per_step: expected {want}, got {tuple(self.per_step.shape)}")

    @property
    def horizon(self) -> int:
        """Number of moves T."""
        return self.lost.shape[0] - 1


# --------------------------------------------------------------------------------------------
# Validation and small helpers
# --------------------------------------------------------------------------------------------


def _check_reward(reward: Tensor, name: str = "reward") -> None:
    if not isinstance(reward, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(reward).__name__}")
    if reward.ndim != 3:
        hint = " (drop the channel dim: reward[:, 0])" if reward.ndim == 4 and reward.shape[1] == 1 else ""
        raise ValueError(f"{name} must have shape (B, H, W), got {tuple(reward.shape)}{hint}")
    if not reward.is_floating_point():
        raise TypeError(f"{name} must be a floating tensor, got {reward.dtype}")
    if min(reward.shape) < 1:
        raise ValueError(f"{name} must be non-empty, got {tuple(reward.shape)}")
    if not bool(torch.isfinite(reward).all()):
        raise ValueError(f"{name} contains NaN or inf")


def _check_goal_mask(goal_mask: Tensor | None, shape: tuple[int, ...], device: torch.device) -> Tensor | None:
    if goal_mask is None:
        return None
    if not isinstance(goal_mask, Tensor) or goal_mask.dtype != torch.bool:
        got = goal_mask.dtype if isinstance(goal_mask, Tensor) else type(goal_mask).__name__
        raise TypeError(f"goal_mask must be a bool tensor, got {got} (build one with cells_to_mask)")
    if tuple(goal_mask.shape) != tuple(shape):
        raise ValueError(f"goal_mask must have shape {tuple(shape)} like the reward, got {tuple(goal_mask.shape)}")
    empty = ~goal_mask.flatten(1).any(1)
    if bool(empty.any()):
        which = empty.nonzero().flatten().tolist()
        raise ValueError(f"goal_mask is empty for batch element(s) {which}; pass None for no goal")
    return goal_mask.to(device)


def _check_params(discount: float, slip: float, temperature: float) -> None:
    if not 0.0 < discount < 1.0:
        raise ValueError(f"discount must be in (0, 1), got {discount}")
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must be in [0, 1], got {slip}")
    if not temperature > 0.0:
        raise ValueError(f"temperature must be > 0, got {temperature}")


def _check_iteration(max_iters: int, tol: float | None, check_every: int) -> None:
    if max_iters < 1:
        raise ValueError(f"max_iters must be >= 1, got {max_iters}")
    if tol is not None and not tol >= 0.0:
        raise ValueError(f"tol must be >= 0 or None, got {tol}")
    if check_every < 1:
        raise ValueError(f"check_every must be >= 1, got {check_every}")


def default_exit_value(reward: Tensor, discount: float) -> Tensor:
    """Value of leaving the grid: ``min_s r(s) / (1 − γ)`` per batch element, shape (B,).

    It is the return of staying forever on the map's worst cell, a lower bound on every in-grid
    soft value, so moving off the grid is never preferred.
    """
    return reward.amin(dim=(1, 2)) / (1.0 - discount)


def default_goal_value(reward: Tensor, discount: float, temperature: float) -> Tensor:
    """Value of the absorbing goal: ``(max_s r(s) + T·log 8) / (1 − γ)`` per batch element, (B,).

    Any soft value satisfies ``V ≤ max r + T·log 8 + γ·max V``, so this fixed point bounds every
    non-goal value from above: the goal is at least as good as any way of never reaching it.
    """
    return (reward.amax(dim=(1, 2)) + temperature * _LOG_A) / (1.0 - discount)


def _values(
    reward: Tensor, discount: float, temperature: float, goal_mask: Tensor | None,
    goal_value: float | None, exit_value: float | None,
) -> tuple[Tensor, Tensor | None]:
    B = reward.shape[0]
    if exit_value is None:
        v_exit = default_exit_value(reward, discount)
    else:
        v_exit = torch.full((B,), float(exit_value), dtype=reward.dtype, device=reward.device)
    v_goal = None
    if goal_mask is not None:
        if goal_value is None:
            v_goal = default_goal_value(reward, discount, temperature)
        else:
            v_goal = torch.full((B,), float(goal_value), dtype=reward.dtype, device=reward.device)
    return v_exit, v_goal


def transition_kernel(
    slip: float, *, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> Tensor:
    """The transition model as an (8, 1, 3, 3) filter bank: ``K[a, 0, 1 + Δrow, 1 + Δcol] = P(move | a)``.

    ``F.conv2d(V[:, None], K, padding=1)[:, a]`` is ``Σ_s' P(s' | s, a)·V(s')`` with exits worth 0,
    and ``F.conv_transpose2d`` with the same filters is its adjoint, the forward propagation of mass.

    Example:
        >>> K = transition_kernel(0.2)
        >>> (10 * K[0, 0]).round().int().tolist()  # action N: 0.8 straight up, 0.1 up-left, 0.1 up-right
        [[1, 8, 1], [0, 0, 0], [0, 0, 0]]
    """
    K = torch.zeros(NUM_ACTIONS, 1, 3, 3, dtype=torch.float64)
    for a in range(NUM_ACTIONS):
        for k, p in ((0, 1.0 - slip), (-1, slip / 2.0), (1, slip / 2.0)):
            dr, dc = ACTION_DELTAS[(a + k) % NUM_ACTIONS]
            K[a, 0, 1 + dr, 1 + dc] += p
    return K.to(dtype=dtype, device=device)


def cells_to_mask(cells: Tensor, height: int, width: int) -> Tensor:
    """Mark (row, col) cells in a (B, H, W) bool mask, e.g. to build a goal mask.

    Args:
        cells: (B, 2) or (B, K, 2) integer (row, col) cells; every one must lie inside the grid.
        height: H.
        width: W.

    Returns:
        (B, H, W) bool mask, True at the given cells.

    Raises:
        ValueError: if the shape is wrong or a cell lies outside the grid.

    Example:
        >>> cells_to_mask(torch.tensor([[0, 2]]), 2, 3).int().tolist()
        [[[0, 0, 1], [0, 0, 0]]]
    """
    cells = torch.as_tensor(cells)
    if cells.ndim == 2:
        cells = cells[:, None]
    if cells.ndim != 3 or cells.shape[-1] != 2 or cells.dtype.is_floating_point:
        got = f"{tuple(cells.shape)} {cells.dtype}"
        raise ValueError(f"cells must be integer (B, 2) or (B, K, 2) (row, col), got {got}")
    rows, cols = cells[..., 0].long(), cells[..., 1].long()
    outside = (rows < 0) | (rows >= height) | (cols < 0) | (cols >= width)
    if bool(outside.any()):
        bad = cells[outside].tolist()
        raise ValueError(
            f"cell(s) {bad} lie outside the {height}x{width} grid (rows 0..{height - 1}, cols 0..{width - 1})"
        )
    B = cells.shape[0]
    mask = torch.zeros(B, height * width, dtype=torch.bool, device=cells.device)
    mask.scatter_(1, rows * width + cols, True)
    return mask.view(B, height, width)


def cells_to_distribution(cells: Tensor, height: int, width: int, *, dtype: torch.dtype = torch.float32) -> Tensor:
    """One-hot start distributions δ_{s0}, shape (B, H, W), from (B, 2) integer (row, col) cells.

    Raises:
        ValueError: if a cell lies outside the grid.

    Example:
        >>> cells_to_distribution(torch.tensor([[1, 0]]), 2, 2).tolist()
        [[[0.0, 0.0], [1.0, 0.0]]]
    """
    cells = torch.as_tensor(cells)
    if cells.ndim != 2 or cells.shape[-1] != 2:
        raise ValueError(f"cells must be (B, 2) (row, col), got {tuple(cells.shape)}")
    return cells_to_mask(cells, height, width).to(dtype)


# --------------------------------------------------------------------------------------------
# Soft value iteration
# --------------------------------------------------------------------------------------------


def soft_value_iteration(
    reward: Tensor,
    goal_mask: Tensor | None = None,
    *,
    discount: float = 0.99,
    slip: float = 0.2,
    temperature: float = 1.0,
    max_iters: int = 1000,
    tol: float | None = 1e-3,
    check_every: int = 10,
    goal_value: float | None = None,
    exit_value: float | None = None,
) -> SoftPolicy:
    """Solve the grid MDP in the maximum-entropy sense by soft value iteration.

    Repeats the discounted soft Bellman backup of Ziebart (2010, PhD thesis, eqs. (9.1)–(9.3),
    here with a discount γ and a temperature T)::

        Q(s, a) = r(s) + γ · Σ_s' P(s' | s, a) · V(s')            (9.1)
        V(s)    = T · log Σ_a exp(Q(s, a) / T)                    (9.2)
        π(a|s)  = exp((Q(s, a) − V(s)) / T)                       (9.3)

    from V₀ = ``exit_value`` (a lower bound with the default), with goal cells held at
    ``goal_value`` and exits worth ``exit_value`` (see the module docstring for the defaults and
    why they make the policy goal-directed and shift-invariant). The backup is a contraction with
    modulus γ, so the error after k backups is at most γᵏ times the initial one.

    Stopping: after backup k, if ``tol`` is set and ``k % check_every == 0`` and the max residual
    ``max|V_k − V_{k−1}|`` over the whole batch is ≤ ``tol``, stop; always stop at ``max_iters``.
    The residual is read on the host only at those checks, not every backup (the reference syncs
    with ``.item()`` on every sweep and has no cap). ``tol=None`` runs exactly ``max_iters``.
    At γ = 0.99 reaching ``tol = 1e-3`` takes roughly 600–900 backups on the 64×128 reward grid
    (``benchmarks/bench_mdp.py``); ``tol`` must exceed the dtype's resolution of the values, about
    ``finfo.eps · (max r − min r + T·log 8) / (1 − γ)`` (≈ 6e-4 in float32 for a reward range of
    50 at γ = 0.99), or the loop runs to ``max_iters``.

    With ``reward.requires_grad`` (and grad mode on) the iteration is built from out-of-place ops
    and is differentiable end to end (gradcheck-able in float64); otherwise it runs in
    preallocated buffers with in-place ops. Both compute the same backups.

    Args:
        reward: (B, H, W) per-state reward r(s), any sign, finite.
        goal_mask: optional (B, H, W) bool absorbing goal cells, at least one per batch element.
        discount: γ in (0, 1).
        slip: probability of slipping to a ±45° neighbour (half each way); 0 is deterministic.
        temperature: T > 0 of the soft maximum (T → 0 approaches hard value iteration).
        max_iters: cap on the number of backups.
        tol: early-stop threshold on the max residual, reward units; None disables early stop.
        check_every: backups between convergence checks (each check is one host sync).
        goal_value: fixed value of goal cells; None uses :func:`default_goal_value`.
        exit_value: value of moving off the grid; None uses :func:`default_exit_value`.

    Returns:
        A :class:`SoftPolicy` with V (B, H, W), Q and log π (B, 8, H, W).

    Raises:
        TypeError: if the reward is not a floating tensor or the goal mask not bool.
        ValueError: on a wrong shape, NaN/inf reward, empty goal mask or out-of-range parameter.
    """
    _check_reward(reward)
    _check_params(discount, slip, temperature)
    _check_iteration(max_iters, tol, check_every)
    goal_mask = _check_goal_mask(goal_mask, tuple(reward.shape), reward.device)
    v_exit, v_goal = _values(reward, discount, temperature, goal_mask, goal_value, exit_value)

    # Shifted frame U = V − V_exit: the exit is worth 0 and the reward becomes r − (1 − γ)·V_exit.
    r_u = reward - (1.0 - discount) * v_exit[:, None, None]
    u_goal = None if v_goal is None else v_goal - v_exit
    args = (r_u, goal_mask, u_goal, discount, slip, temperature, max_iters, tol, check_every)
    if torch.is_grad_enabled() and reward.requires_grad:
        Q_u, U, iters, residual = _svi_autograd(*args)
    else:
        with torch.no_grad():
            Q_u, U, iters, residual = _svi_buffered(*args)
    if goal_mask is not None:
        assert u_goal is not None
        # Uniform π at goal cells, consistent with V = T·logsumexp(Q / T) there.
        Q_u = torch.where(goal_mask[:, None], (u_goal - temperature * _LOG_A)[:, None, None, None], Q_u)
    Q = Q_u + v_exit[:, None, None, None]
    V = U + v_exit[:, None, None]
    log_pi = torch.log_softmax(Q_u / temperature, dim=1)
    return SoftPolicy(
        V=V, Q=Q, log_pi=log_pi, iters=iters, residual=residual, discount=float(discount), slip=float(slip),
        temperature=float(temperature), exit_value=v_exit, goal_value=v_goal, goal_mask=goal_mask,
    )


def _svi_autograd(
    r_u: Tensor, goal_mask: Tensor | None, u_goal: Tensor | None, discount: float, slip: float,
    temperature: float, max_iters: int, tol: float | None, check_every: int,
) -> tuple[Tensor, Tensor, int, Tensor]:
    """Out-of-place backups (autograd-friendly): one conv with the γ-scaled transition bank each."""
    K = discount * transition_kernel(slip, dtype=r_u.dtype, device=r_u.device)
    U = torch.zeros_like(r_u)
    goal_u = None if u_goal is None else u_goal[:, None, None].expand_as(r_u)
    for k in range(1, max_iters + 1):
        Q = F.conv2d(U[:, None], K, padding=1) + r_u[:, None]  # zero padding = exit worth U = 0
        U_new = temperature * torch.logsumexp(Q / temperature, dim=1)
        if goal_mask is not None:
            assert goal_u is not None  # soft_value_iteration passes the goal value with a goal mask
            U_new = torch.where(goal_mask, goal_u, U_new)
        residual = (U_new - U).detach().abs().amax(dim=(1, 2))
        U = U_new
        if tol is not None and k % check_every == 0 and bool((residual <= tol).all()):
            break
    return Q, U, k, residual


def _svi_buffered(
    r_u: Tensor, goal_mask: Tensor | None, u_goal: Tensor | None, discount: float, slip: float,
    temperature: float, max_iters: int, tol: float | None, check_every: int,
) -> tuple[Tensor, Tensor, int, Tensor]:
    """In-place backups in preallocated buffers (no autograd): shifted views of a zero-padded U.

    Two zero-bordered buffers alternate as U_{k−1} and U_k; the 8 neighbour values of every cell
    are strided views into the padded buffer, so a backup is 8 fused multiply-adds (24 with
    slip), a max, an exp and a sum over the action axis, with no allocation.
    """
    B, H, W = r_u.shape
    pads = [torch.zeros(B, H + 2, W + 2, dtype=r_u.dtype, device=r_u.device) for _ in range(2)]
    inner = [p[:, 1:-1, 1:-1] for p in pads]
    views = [[p[:, 1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W] for dr, dc in ACTION_DELTAS] for p in pads]
    Q = torch.empty(B, NUM_ACTIONS, H, W, dtype=r_u.dtype, device=r_u.device)
    E = torch.empty_like(Q)
    m = torch.empty_like(r_u)
    s = torch.empty_like(r_u)
    c0, c1 = discount * (1.0 - slip), discount * slip / 2.0
    inv_t = 1.0 / temperature
    exp_floor = math.log(torch.finfo(r_u.dtype).tiny) + 1.0
    goal_u = None if u_goal is None else u_goal[:, None, None].expand_as(r_u)
    residual = torch.zeros(B, dtype=r_u.dtype, device=r_u.device)
    cur = 0  # pads[cur] holds U_{k-1}
    for k in range(1, max_iters + 1):
        N = views[cur]
        for a in range(NUM_ACTIONS):
            q = Q[:, a]
            torch.add(r_u, N[a], alpha=c0, out=q)
            if c1 != 0.0:
                q.add_(N[(a - 1) % NUM_ACTIONS], alpha=c1).add_(N[(a + 1) % NUM_ACTIONS], alpha=c1)
        # U = T·log Σ_a exp(Q/T), computed stably around the max; E is scratch so Q survives.
        torch.amax(Q, dim=1, out=m)
        torch.sub(Q, m[:, None], out=E)
        if inv_t != 1.0:
            E.mul_(inv_t)
        # Clamping the exponent keeps exp() out of the subnormal range, whose arithmetic is ~100×
        # slower on x86; it changes the sum by < 8·tiny relative to its largest term (which is 1).
        E.clamp_(min=exp_floor).exp_()
        torch.sum(E, dim=1, out=s)
        s.log_()
        if temperature != 1.0:
            s.mul_(temperature)
        s.add_(m)
        if goal_u is not None:
            assert goal_mask is not None
            torch.where(goal_mask, goal_u, s, out=inner[1 - cur])
        else:
            inner[1 - cur].copy_(s)
        check = tol is not None and k % check_every == 0
        if check or k == max_iters:
            residual = (inner[1 - cur] - inner[cur]).abs().amax(dim=(1, 2))
        cur = 1 - cur
        if check and tol is not None and bool((residual <= tol).all()):  # (check implies a tol)
            break
    return Q, inner[cur].clone(), k, residual


def soft_value_iteration_reference(
    reward: Tensor,
    goal_mask: Tensor | None = None,
    *,
    discount: float = 0.99,
    slip: float = 0.2,
    temperature: float = 1.0,
    max_iters: int = 1000,
    tol: float | None = 1e-3,
    check_every: int = 10,
    goal_value: float | None = None,
    exit_value: float | None = None,
) -> SoftPolicy:
    """Slow, obviously-correct twin of :func:`soft_value_iteration`: explicit loops over states and actions.

    Same arguments, same stopping rule and the same result, written cell by cell on 0-d tensors
    (so autograd works) directly from (9.1)–(9.3): for each batch element, cell and action, sum
    the three possible outcomes of the move (intended, −45°, +45°) with their probabilities,
    using the exit value for targets off the grid. For tiny grids in tests only.
    """
    _check_reward(reward)
    _check_params(discount, slip, temperature)
    _check_iteration(max_iters, tol, check_every)
    goal_mask = _check_goal_mask(goal_mask, tuple(reward.shape), reward.device)
    v_exit, v_goal = _values(reward, discount, temperature, goal_mask, goal_value, exit_value)
    B, H, W = reward.shape
    outcomes = ((0, 1.0 - slip), (-1, slip / 2.0), (1, slip / 2.0))
    is_goal = [[[False] * W for _ in range(H)] for _ in range(B)] if goal_mask is None else goal_mask.tolist()

    V = [[[v_exit[b] for _ in range(W)] for _ in range(H)] for b in range(B)]
    Q: list = []
    residual = [0.0] * B
    k = 0
    for k in range(1, max_iters + 1):
        Q = [[[[None] * W for _ in range(H)] for _ in range(NUM_ACTIONS)] for _ in range(B)]
        V_new: list[list[list[Tensor | None]]] = [[[None] * W for _ in range(H)] for _ in range(B)]
        for b in range(B):
            for i in range(H):
                for j in range(W):
                    if is_goal[b][i][j]:
                        assert v_goal is not None
                        V_new[b][i][j] = v_goal[b]
                        for a in range(NUM_ACTIONS):
                            Q[b][a][i][j] = v_goal[b] - temperature * _LOG_A
                        continue
                    for a in range(NUM_ACTIONS):
                        expected: float | Tensor = 0.0
                        for turn, p in outcomes:
                            dr, dc = ACTION_DELTAS[(a + turn) % NUM_ACTIONS]
                            ii, jj = i + dr, j + dc
                            inside = 0 <= ii < H and 0 <= jj < W
                            expected = expected + p * (V[b][ii][jj] if inside else v_exit[b])
                        Q[b][a][i][j] = reward[b, i, j] + discount * expected
                    q = torch.stack([Q[b][a][i][j] for a in range(NUM_ACTIONS)])
                    V_new[b][i][j] = temperature * torch.logsumexp(q / temperature, dim=0)
        # The sweep above set every cell (goal or backup), so no None placeholder is left.
        V_filled = cast(list[list[list[Tensor]]], V_new)
        residual = [
            max(abs(float(V_filled[b][i][j].detach()) - float(V[b][i][j].detach())) for i in range(H) for j in range(W))
            for b in range(B)
        ]
        V = V_filled
        if tol is not None and k % check_every == 0 and max(residual) <= tol:
            break

    V_t = torch.stack([torch.stack([torch.stack(row) for row in V[b]]) for b in range(B)])
    Q_t = torch.stack(
        [
            torch.stack([torch.stack([torch.stack(row) for row in Q[b][a]]) for a in range(NUM_ACTIONS)])
            for b in range(B)
        ]
    )
    log_pi = Q_t / temperature - (V_t / temperature)[:, None]
    return SoftPolicy(
        V=V_t, Q=Q_t, log_pi=log_pi, iters=k, residual=torch.tensor(residual, dtype=reward.dtype, device=reward.device),
        discount=float(discount), slip=float(slip), temperature=float(temperature),
        exit_value=v_exit, goal_value=v_goal, goal_mask=goal_mask,
    )


# --------------------------------------------------------------------------------------------
# State visitation
# --------------------------------------------------------------------------------------------


def _check_visitation_inputs(
    policy: SoftPolicy, start_dist: Tensor, horizon: int, goal_mask: Tensor | None
) -> Tensor | None:
    if not isinstance(policy, SoftPolicy):
        raise TypeError(f"policy must be a SoftPolicy, got {type(policy).__name__}")
    B, H, W = policy.shape
    if not isinstance(start_dist, Tensor) or not start_dist.is_floating_point():
        raise TypeError("start_dist must be a floating torch.Tensor (build one with cells_to_distribution)")
    if tuple(start_dist.shape) != (B, H, W):
        raise ValueError(f"start_dist must have shape {(B, H, W)} like the policy, got {tuple(start_dist.shape)}")
    if horizon < 0:
        raise ValueError(f"horizon must be >= 0, got {horizon}")
    if not bool(torch.isfinite(start_dist).all()) or bool((start_dist < 0).any()):
        raise ValueError("start_dist must be finite and non-negative")
    total = start_dist.detach().sum(dim=(1, 2), dtype=torch.float64)
    atol = max(1e-6, 10.0 * torch.finfo(start_dist.dtype).eps * math.sqrt(H * W))
    if bool(((total - 1.0).abs() > atol).any()):
        raise ValueError(
            f"start_dist must sum to 1 per batch element (tolerance {atol:.1e}), got sums {total.tolist()}"
        )
    if goal_mask is None:
        return policy.goal_mask
    return _check_goal_mask(goal_mask, (B, H, W), start_dist.device)


def _move_fractions(policy: SoftPolicy, goal_mask: Tensor | None, dtype: torch.dtype) -> Tensor:
    """φ_d(s) = Σ_a π(a|s)·P(move d | a) = (1 − slip)·π_d + slip/2·(π_{d−1} + π_{d+1}), 0 at goals."""
    pi = policy.log_pi.to(dtype).exp()
    p = policy.slip
    phi = (1.0 - p) * pi
    if p != 0.0:
        phi = phi + (p / 2.0) * (pi.roll(1, dims=1) + pi.roll(-1, dims=1))
    if goal_mask is not None:
        phi = phi * (~goal_mask)[:, None].to(dtype)
    return phi


def _ring_sum(padded: Tensor) -> Tensor:
    """(B,) total of the one-cell border of a (B, H+2, W+2) buffer: mass that left the grid."""
    return (
        padded[:, 0, :].sum(1) + padded[:, -1, :].sum(1) + padded[:, 1:-1, 0].sum(1) + padded[:, 1:-1, -1].sum(1)
    )


def state_visitation(
    policy: SoftPolicy,
    start_dist: Tensor,
    *,
    horizon: int = 50,
    goal_mask: Tensor | None = None,
    return_per_step: bool = False,
) -> Visitation:
    """Propagate a start distribution through the policy for ``horizon`` moves (expected visitation).

    The forward pass of MaxEnt IRL (Ziebart et al. 2008, Algorithm 1; Ziebart 2010 §9)::

        μ₀ = start_dist
        μ_{t+1}(s') = Σ_s Σ_a μ_t(s) · π(a|s) · P(s' | s, a)      (s not a goal)
                    + μ_t(s')                                     (s' a goal: absorbed mass stays)

    with the *same* stochastic transition model (``policy.slip``) that value iteration used. (The
    reference solves VI with the 0.8/0.1/0.1 kernel but propagates deterministically with a
    sharpened policy; that mixes two MDPs, so the visitation is not the one the soft policy
    induces and the MaxEnt gradient identity fails. Here it holds.) Mass moving off the grid is
    lost (``Visitation.lost``). Per step ``μ_t.sum() == 1 − lost[t]``; see :class:`Visitation` for
    how ``total`` counts goal cells (once, on arrival). There is no discounting or time weighting:
    ``total`` is the plain sum over steps 0…T, as in the reference.

    Args:
        policy: the soft policy from :func:`soft_value_iteration` (its slip and goal are used).
        start_dist: (B, H, W) non-negative start distribution, summing to 1 per batch element.
        horizon: number of moves T ≥ 0 (the reference's ``action_horizon`` is 50).
        goal_mask: absorbing cells for the propagation; None uses ``policy.goal_mask``. (Passing
            a mask to a goal-free policy gives the reference's ``zero_terminal_state`` sink.)
        return_per_step: also return μ_t for every step, (T+1, B, H, W) (memory heavy).

    Returns:
        A :class:`Visitation`.

    Raises:
        TypeError: on a wrong argument type.
        ValueError: on a shape mismatch, negative / non-finite mass, a start distribution not
            summing to 1, a negative horizon or an empty goal mask.
    """
    goal_mask = _check_visitation_inputs(policy, start_dist, horizon, goal_mask)
    dtype = start_dist.dtype
    phi = _move_fractions(policy, goal_mask, dtype)
    goal_f = None if goal_mask is None else goal_mask.to(dtype)
    if torch.is_grad_enabled() and (start_dist.requires_grad or policy.log_pi.requires_grad):
        return _visit_autograd(phi, start_dist, horizon, goal_f, return_per_step)
    with torch.no_grad():
        return _visit_buffered(phi, start_dist, horizon, goal_f, return_per_step)


def _visitation_result(
    mu_sum: Tensor,
    mu_last: Tensor,
    goal_f: Tensor | None,
    lost_steps: Tensor,
    absorbed: Tensor,
    per_step: Tensor | None,
) -> Visitation:
    # Goal cells count once: total(g) = μ_T(g), the mass that has arrived by the end.
    total = mu_sum if goal_f is None else mu_sum * (1.0 - goal_f) + mu_last * goal_f
    return Visitation(total=total, lost=torch.cumsum(lost_steps, dim=0), absorbed=absorbed, per_step=per_step)


def _visit_buffered(phi: Tensor, mu0: Tensor, horizon: int, goal_f: Tensor | None, return_per_step: bool) -> Visitation:
    """In-place propagation: each move is 8 strided multiply-adds into a zero-bordered buffer.

    Masses and move fractions below ``16·sqrt(finfo.tiny)`` (≈2e-18 in float32) are flushed to 0
    so that no product is subnormal: subnormal arithmetic is ~20× slower on x86 and spreading
    mass reaches that range within a few dozen steps. The mass dropped (< H·W·2e-18 per step)
    is far below the dtype's resolution of the totals and is not tracked.
    """
    B, H, W = mu0.shape
    floor = 16.0 * math.sqrt(torch.finfo(mu0.dtype).tiny)
    phi = F.threshold(phi, floor, 0.0)
    pads = [torch.zeros(B, H + 2, W + 2, dtype=mu0.dtype, device=mu0.device) for _ in range(2)]
    inner = [p[:, 1:-1, 1:-1] for p in pads]
    targets = [[p[:, 1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W] for dr, dc in ACTION_DELTAS] for p in pads]
    lost_steps = torch.zeros(horizon + 1, B, dtype=mu0.dtype, device=mu0.device)
    absorbed = torch.zeros(horizon + 1, B, dtype=mu0.dtype, device=mu0.device)
    per_step = torch.empty(horizon + 1, B, H, W, dtype=mu0.dtype, device=mu0.device) if return_per_step else None
    inner[0].copy_(mu0)
    mu_sum = mu0.clone()
    if per_step is not None:
        per_step[0].copy_(mu0)
    if goal_f is not None:
        absorbed[0] = (mu0 * goal_f).sum(dim=(1, 2))
    cur = 0
    for t in range(1, horizon + 1):
        mu, nxt = inner[cur], pads[1 - cur]
        nxt.zero_()
        for d in range(NUM_ACTIONS):
            targets[1 - cur][d].addcmul_(mu, phi[:, d])
        if goal_f is not None:
            inner[1 - cur].addcmul_(mu, goal_f)
            absorbed[t] = (inner[1 - cur] * goal_f).sum(dim=(1, 2))
        lost_steps[t] = _ring_sum(nxt)
        cur = 1 - cur
        torch.threshold_(inner[cur], floor, 0.0)
        mu_sum.add_(inner[cur])
        if per_step is not None:
            per_step[t].copy_(inner[cur])
    return _visitation_result(mu_sum, inner[cur].clone(), goal_f, lost_steps, absorbed, per_step)


def _visit_autograd(phi: Tensor, mu0: Tensor, horizon: int, goal_f: Tensor | None, return_per_step: bool) -> Visitation:
    """Out-of-place propagation (differentiable): each direction's mass is padded into place."""
    mu = mu0
    steps, lost, absorbed = [mu0], [torch.zeros_like(mu0[:, 0, 0])], []
    absorbed.append(torch.zeros_like(lost[0]) if goal_f is None else (mu0 * goal_f).sum(dim=(1, 2)))
    mu_sum = mu0
    for _ in range(horizon):
        moved = phi * mu[:, None]
        # Cell (i, j) moving by (dr, dc) lands at (1 + i + dr, 1 + j + dc) of the padded map.
        padded = sum(
            F.pad(moved[:, d], (1 + dc, 1 - dc, 1 + dr, 1 - dr)) for d, (dr, dc) in enumerate(ACTION_DELTAS)
        )
        assert isinstance(padded, Tensor)
        lost.append(_ring_sum(padded))
        mu = padded[:, 1:-1, 1:-1]
        if goal_f is not None:
            mu = mu + steps[-1] * goal_f  # absorbed mass stays
            absorbed.append((mu * goal_f).sum(dim=(1, 2)))
        else:
            absorbed.append(torch.zeros_like(lost[0]))
        steps.append(mu)
        mu_sum = mu_sum + mu
    per_step = torch.stack(steps) if return_per_step else None
    return _visitation_result(mu_sum, mu, goal_f, torch.stack(lost), torch.stack(absorbed), per_step)


def state_visitation_reference(
    policy: SoftPolicy,
    start_dist: Tensor,
    *,
    horizon: int = 50,
    goal_mask: Tensor | None = None,
    return_per_step: bool = False,
) -> Visitation:
    """Slow, obviously-correct twin of :func:`state_visitation`: loops over steps, states, actions, outcomes.

    For each step, batch element and cell, push the cell's mass along every action and each of its
    three outcomes (intended, −45°, +45°) with probability π(a|s)·P(outcome); mass whose target is
    off the grid is added to ``lost``; mass in a goal cell stays. Python floats, tiny grids only.
    """
    goal_mask = _check_visitation_inputs(policy, start_dist, horizon, goal_mask)
    B, H, W = policy.shape
    pi = policy.log_pi.detach().to(torch.float64).exp().tolist()
    is_goal = [[[False] * W for _ in range(H)] for _ in range(B)] if goal_mask is None else goal_mask.tolist()
    outcomes = ((0, 1.0 - policy.slip), (-1, policy.slip / 2.0), (1, policy.slip / 2.0))
    mu = start_dist.detach().to(torch.float64).tolist()
    steps = [mu]
    lost = [[0.0] * B]
    for _ in range(horizon):
        nxt = [[[0.0] * W for _ in range(H)] for _ in range(B)]
        lost_t = list(lost[-1])
        for b in range(B):
            for i in range(H):
                for j in range(W):
                    mass = mu[b][i][j]
                    if is_goal[b][i][j]:
                        nxt[b][i][j] += mass
                        continue
                    for a in range(NUM_ACTIONS):
                        for turn, p in outcomes:
                            dr, dc = ACTION_DELTAS[(a + turn) % NUM_ACTIONS]
                            ii, jj = i + dr, j + dc
                            flow = mass * pi[b][a][i][j] * p
                            if 0 <= ii < H and 0 <= jj < W:
                                nxt[b][ii][jj] += flow
                            else:
                                lost_t[b] += flow
        mu = nxt
        steps.append(mu)
        lost.append(lost_t)
    total = [[[0.0] * W for _ in range(H)] for _ in range(B)]
    absorbed = [[0.0] * B for _ in steps]
    for t, m in enumerate(steps):
        for b in range(B):
            for i in range(H):
                for j in range(W):
                    if is_goal[b][i][j]:
                        absorbed[t][b] += m[b][i][j]
                        if t == len(steps) - 1:
                            total[b][i][j] = m[b][i][j]  # arrivals, counted once
                    else:
                        total[b][i][j] += m[b][i][j]
    as_t = lambda x: torch.tensor(x, dtype=start_dist.dtype, device=start_dist.device)
    return Visitation(
        total=as_t(total), lost=as_t(lost), absorbed=as_t(absorbed), per_step=as_t(steps) if return_per_step else None,
    )


# --------------------------------------------------------------------------------------------
# Greedy rollout
# --------------------------------------------------------------------------------------------


def greedy_path(policy: SoftPolicy, start_cells: Tensor, steps: int) -> Tensor:
    """Follow argmax_a π(a|s) from each start cell with the intended (no-slip) move.

    The agent stops (repeats its cell) on reaching a goal cell or when the greedy move would
    leave the grid. The reference returns the same rollout for visualisation (``state_preds``).

    Args:
        policy: a :class:`SoftPolicy`.
        start_cells: (B, 2) integer (row, col) start cells, inside the grid.
        steps: number of moves.

    Returns:
        (B, steps + 1, 2) long tensor of (row, col) cells, the start first.

    Raises:
        ValueError: if a start cell lies outside the grid or ``steps < 0``.
    """
    B, H, W = policy.shape
    cells = torch.as_tensor(start_cells, device=policy.V.device)
    if tuple(cells.shape) != (B, 2):
        raise ValueError(f"start_cells must be (B, 2) = {(B, 2)}, got {tuple(cells.shape)}")
    cells_to_mask(cells, H, W)  # raises for cells outside the grid
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    best = policy.log_pi.argmax(dim=1).flatten(1)  # (B, H·W)
    deltas = torch.tensor(ACTION_DELTAS, device=cells.device)
    goal = None if policy.goal_mask is None else policy.goal_mask.flatten(1)
    rc = cells.long()
    path = [rc]
    batch = torch.arange(B, device=cells.device)
    for _ in range(steps):
        flat = rc[:, 0] * W + rc[:, 1]
        nxt = rc + deltas[best[batch, flat]]
        inside = (nxt[:, 0] >= 0) & (nxt[:, 0] < H) & (nxt[:, 1] >= 0) & (nxt[:, 1] < W)
        stay = ~inside if goal is None else ~inside | goal[batch, flat]
        rc = torch.where(stay[:, None], rc, nxt)
        path.append(rc)
    return torch.stack(path, dim=1)


def expected_move(policy: SoftPolicy) -> Tensor:
    """(B, 2, H, W) expected intended move ``Σ_a π(a|s)·(Δrow_a, Δcol_a)`` per cell, in cells (for policy arrows).

    Example:
        >>> p = soft_value_iteration(torch.zeros(1, 3, 3), cells_to_mask(torch.tensor([[0, 1]]), 3, 3), max_iters=50)
        >>> bool(expected_move(p)[0, 0, 2, 1] < 0)  # below the goal the policy points up (row − 1)
        True
    """
    deltas = torch.tensor(ACTION_DELTAS, dtype=policy.log_pi.dtype, device=policy.log_pi.device)  # (8, 2)
    return torch.einsum("bahw,ak->bkhw", policy.pi, deltas)
