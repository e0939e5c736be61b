"""A small, general tabular MDP: explicit ``P[s, a, s']``, (soft) value iteration, policy evaluation, occupancies.

The CREStE grid MDP (:mod:`creste_lab.reward.mdp`) is specialised: 8 moves as convolutions, an absorbing goal
and an exit state. This module is the textbook counterpart for *small* problems and benchmarks such as
Objectworld (:mod:`creste_lab.reward.objectworld`): any finite MDP given by an explicit transition tensor, no
goal, discount γ ∈ (0, 1). Everything is float64 NumPy and vectorised; the dense ``P`` (S, A, S) is kept for
inspection and a CSR copy of its (S·A, S) reshape does the products, so a 32×32 grid (1024 states) costs
microseconds per backup.

Notation (``r`` a state reward (S,) or a state-action reward (S, A), collected in the state left):

- soft value iteration (temperature τ, default 1)::

      Q(s, a) = r(s, a) + γ Σ_s' P(s' | s, a) V(s')
      V(s)    = τ log Σ_a exp(Q(s, a) / τ)
      π(a | s) = exp((Q(s, a) − V(s)) / τ)                       (the MaxEnt policy)

- hard value iteration: ``V(s) = max_a Q(s, a)``, greedy policy ``argmax_a Q`` (first index on ties);
- policy evaluation of π (S, A): ``V = (I − γ P_π)^{-1} r_π`` with ``P_π[s, s'] = Σ_a π(a|s) P(s'|s, a)`` and
  ``r_π(s) = Σ_a π(a|s) r(s, a)``, an exact sparse direct solve;
- state visitation over a horizon of T states (the MaxEnt IRL forward pass)::

      μ_0 = d_0,   μ_{t+1}(s') = Σ_{s, a} μ_t(s) π_t(a | s) P(s' | s, a),   D = Σ_{t=0}^{T-1} w^t μ_t

  with ``w = 1`` (``Σ_s D(s) = T``, expected visit counts of a trajectory of T states) or a discount
  ``w = γ``; and the infinite-horizon discounted occupancy ``ρ = Σ_t γ^t μ_t = (I − γ P_π^T)^{-1} d_0``
  (mass ``1 / (1 − γ)``).
- finite-horizon soft policy (the maximum-causal-entropy model of trajectories of T states)::

      V_{T-1}(s) = r(s),  Q_t(s, a) = r(s, a) + w Σ_s' P(s'|s, a) V_{t+1}(s'),  V_t = τ log Σ_a exp(Q_t / τ)

  giving the time-varying ``π_t``, t = 0 … T − 2 (the last state takes no action).

:func:`grid_mdp` builds ``P`` for an H×W grid with a given action set (by default right, down, left, up, stay)
and a noise model; off-grid moves leave the agent in place.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property
from typing import Literal, overload

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = [
    "GRID_ACTIONS",
    "GRID_ACTION_NAMES",
    "NOISE_MODELS",
    "TabularMDP",
    "SoftValues",
    "HardValues",
    "grid_mdp",
    "soft_value_iteration",
    "maxent_policy",
    "value_iteration",
    "greedy_policy",
    "policy_evaluation",
    "finite_horizon_soft_policy",
    "state_visitation",
    "discounted_occupancy",
]

logger = logging.getLogger(__name__)

GRID_ACTIONS: tuple[tuple[int, int], ...] = ((0, 1), (1, 0), (0, -1), (-1, 0), (0, 0))
"""``(Δrow, Δcol)`` of the 5 Objectworld actions: right, down, left, up, stay."""
GRID_ACTION_NAMES: tuple[str, ...] = ("right", "down", "left", "up", "stay")
"""Names of :data:`GRID_ACTIONS`."""
NOISE_MODELS: tuple[str, ...] = ("uniform", "others")
"""``"uniform"``: with probability ``noise`` a uniformly random action of *all* A actions (the chosen one
included) happens instead, so ``P(chosen) = 1 − noise + noise / A`` (the python ports, e.g. ``irl-maxent``'s
``wind``). ``"others"``: with probability ``noise`` one of the *other* A − 1 actions, ``P(chosen) = 1 − noise``
(Levine's MATLAB IRL toolkit, ``determinism = 1 − noise``)."""

_ROW_TOL = 1e-9


def _as_float64(x: object, name: str) -> np.ndarray:
    """A float64 NumPy copy of a NumPy array, a torch tensor or a nested sequence."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # torch.Tensor, without importing torch here
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _check_discount(discount: float) -> float:
    if not 0.0 < float(discount) < 1.0:
        raise ValueError(f"discount must be in (0, 1), got {discount}")
    return float(discount)


def _check_temperature(temperature: float) -> float:
    if not float(temperature) > 0.0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    return float(temperature)


@dataclass(frozen=True)
class TabularMDP:
    """A finite MDP with an explicit transition tensor and a discount.

    Example:
        >>> mdp = grid_mdp(2, 2, noise=0.0)
        >>> mdp.num_states, mdp.num_actions, float(mdp.P[0, 0, 1])  # from (0, 0), "right" reaches (0, 1)
        (4, 5, 1.0)
    """

    P: np.ndarray
    """(S, A, S) float64, ``P[s, a, s'] = P(s' | s, a)``; every ``P[s, a]`` sums to 1."""
    discount: float
    """γ ∈ (0, 1)."""
    shape: tuple[int, int] | None = None
    """(H, W) when the states are the cells of a grid in row-major order (``s = row·W + col``), else None."""

    def __post_init__(self) -> None:
        P = _as_float64(self.P, "P")
        if P.ndim != 3 or P.shape[0] != P.shape[2] or min(P.shape) < 1:
            raise ValueError(f"P must have shape (S, A, S), got {P.shape}")
        if (P < 0).any():
            raise ValueError("P has negative entries")
        bad = np.abs(P.sum(axis=2) - 1.0) > _ROW_TOL
        if bad.any():
            s, a = np.argwhere(bad)[0]
            raise ValueError(f"P[s, a] must sum to 1 over s'; P[{s}, {a}] sums to {P[s, a].sum()!r}")
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "discount", _check_discount(self.discount))
        if self.shape is not None:
            shape = tuple(int(v) for v in self.shape)
            if len(shape) != 2 or shape[0] * shape[1] != P.shape[0]:
                raise ValueError(f"shape {self.shape} does not match {P.shape[0]} states")
            object.__setattr__(self, "shape", shape)

    @property
    def num_states(self) -> int:
        """S."""
        return self.P.shape[0]

    @property
    def num_actions(self) -> int:
        """A."""
        return self.P.shape[1]

    @cached_property
    def P_flat(self) -> sp.csr_matrix:
        """(S·A, S) CSR copy of ``P`` (row ``s·A + a``), so ``(P_flat @ V).reshape(S, A) = Σ_s' P(s'|s, a) V(s')``."""
        return sp.csr_matrix(self.P.reshape(-1, self.num_states))

    def expected_next(self, V: np.ndarray) -> np.ndarray:
        """(S, A) ``Σ_s' P(s' | s, a) V(s')``."""
        return (self.P_flat @ V).reshape(self.num_states, self.num_actions)

    def policy_matrix(self, policy: np.ndarray) -> sp.csr_matrix:
        """(S, S) sparse ``P_π[s, s'] = Σ_a π(a|s) P(s'|s, a)`` of a stationary policy (S, A)."""
        S, A = self.num_states, self.num_actions
        pi = _check_policy(policy, S, A, "policy")
        weights = sp.csr_matrix((pi.ravel(), (np.repeat(np.arange(S), A), np.arange(S * A))), shape=(S, S * A))
        return (weights @ self.P_flat).tocsr()

    def state_reward(self, reward: np.ndarray) -> np.ndarray:
        """Validate a reward and return it as (S, A) (a state reward (S,) is repeated over actions)."""
        r = _as_float64(reward, "reward")
        S, A = self.num_states, self.num_actions
        if self.shape is not None and r.shape == self.shape:
            r = r.reshape(-1)
        if r.shape == (S,):
            return np.repeat(r[:, None], A, axis=1)
        if r.shape == (S, A):
            return r
        grid = f" or {self.shape}" if self.shape is not None else ""
        raise ValueError(f"reward must have shape ({S},){grid} or ({S}, {A}), got {r.shape}")


def _check_policy(policy: object, S: int, A: int, name: str, *, time_varying: bool = False) -> np.ndarray:
    """Validate a stationary (S, A) policy, or with ``time_varying`` also a (T', S, A) one."""
    pi = _as_float64(policy, name)
    ok = pi.shape == (S, A) or (time_varying and pi.ndim == 3 and pi.shape[1:] == (S, A))
    if not ok:
        want = f"({S}, {A})" + (f" or (T', {S}, {A})" if time_varying else "")
        raise ValueError(f"{name} must have shape {want}, got {pi.shape}")
    if (pi < 0).any() or (np.abs(pi.sum(axis=-1) - 1.0) > 1e-8).any():
        raise ValueError(f"{name} must be non-negative and sum to 1 over actions")
    return pi


def _check_start(start: object, S: int) -> np.ndarray:
    d0 = _as_float64(start, "start").reshape(-1)
    if d0.shape != (S,):
        raise ValueError(f"start must be a distribution over the {S} states, got {d0.size} entries")
    if (d0 < 0).any() or abs(d0.sum() - 1.0) > 1e-8:
        raise ValueError(f"start must be non-negative and sum to 1, got sum {d0.sum()!r}")
    return d0


def _check_iteration(tol: float, max_iters: int) -> None:
    if not tol > 0.0:
        raise ValueError(f"tol must be > 0, got {tol}")
    if max_iters < 1:
        raise ValueError(f"max_iters must be >= 1, got {max_iters}")


# --------------------------------------------------------------------------------------------
# Grid
# --------------------------------------------------------------------------------------------


def grid_mdp(
    height: int,
    width: int | None = None,
    *,
    actions: tuple[tuple[int, int], ...] = GRID_ACTIONS,
    noise: float = 0.3,
    noise_model: str = "uniform",
    discount: float = 0.9,
) -> TabularMDP:
    """The H×W grid MDP with moves ``actions`` and action noise; off-grid moves stay in place.

    State ``s = row·W + col``. The *effective* action ``b`` is drawn from the chosen ``a`` by the noise model
    (:data:`NOISE_MODELS`): ``"uniform"`` ``P(b|a) = (1 − ε)[b = a] + ε / A``; ``"others"``
    ``P(b|a) = (1 − ε)[b = a] + ε / (A − 1)[b ≠ a]``. The agent then moves by ``actions[b]``, or stays
    where it is if that would leave the grid (Levine's clamping). Hence ``P(s' | s, a) = Σ_b P(b|a)
    [s' = move(s, b)]``.

    Args:
        height: H ≥ 1.
        width: W ≥ 1 (default H).
        actions: (Δrow, Δcol) per action; default right, down, left, up, stay (:data:`GRID_ACTIONS`).
        noise: ε ∈ [0, 1].
        noise_model: ``"uniform"`` or ``"others"``.
        discount: γ.

    Returns:
        A :class:`TabularMDP` with ``shape = (H, W)``.

    Raises:
        ValueError: on a bad size, noise, noise model or empty action set.

    Example:
        >>> mdp = grid_mdp(3, noise=0.3)
        >>> round(float(mdp.P[4, 4, 4]), 2), round(float(mdp.P[4, 4, 5]), 2)  # centre, "stay": 0.7 + 0.06, 0.06
        (0.76, 0.06)
    """
    W = height if width is None else width
    if height < 1 or W < 1:
        raise ValueError(f"grid size must be >= 1, got {height}x{W}")
    if not 0.0 <= noise <= 1.0:
        raise ValueError(f"noise must be in [0, 1], got {noise}")
    if noise_model not in NOISE_MODELS:
        raise ValueError(f"noise_model must be one of {NOISE_MODELS}, got {noise_model!r}")
    deltas = np.asarray(actions, dtype=np.int64)
    if deltas.ndim != 2 or deltas.shape[1] != 2 or len(deltas) < 1:
        raise ValueError(f"actions must be a non-empty sequence of (Δrow, Δcol), got {actions!r}")
    A = len(deltas)
    if noise_model == "uniform":
        mix = (1.0 - noise) * np.eye(A) + noise / A
    else:
        if A < 2 and noise > 0:
            raise ValueError("noise_model 'others' needs at least 2 actions")
        mix = (1.0 - noise) * np.eye(A) + (noise / (A - 1) if A > 1 else 0.0) * (1.0 - np.eye(A))
    S = height * W
    rows, cols = np.divmod(np.arange(S), W)
    nr = rows[:, None] + deltas[None, :, 0]
    nc = cols[:, None] + deltas[None, :, 1]
    inside = (nr >= 0) & (nr < height) & (nc >= 0) & (nc < W)
    target = np.where(inside, nr * W + nc, np.arange(S)[:, None])  # (S, B): cell reached by effective action b
    P = np.zeros((S, A, S))
    for b in range(A):
        P[np.arange(S)[:, None], np.arange(A)[None, :], target[:, b : b + 1]] += mix[None, :, b]
    return TabularMDP(P, discount, (height, W))


# --------------------------------------------------------------------------------------------
# Value iteration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SoftValues:
    """The soft-optimal (MaxEnt) solution: ``V = τ logsumexp_a(Q / τ)``, ``log π = (Q − V) / τ``."""

    V: np.ndarray
    """(S,) soft state values."""
    Q: np.ndarray
    """(S, A) soft action values."""
    temperature: float
    """τ."""
    iters: int
    """Backups performed."""
    residual: float
    """``max_s |V_k(s) − V_{k−1}(s)|`` at the last backup."""

    @property
    def log_pi(self) -> np.ndarray:
        """(S, A) ``log π(a | s) = (Q − V) / τ``."""
        return (self.Q - self.V[:, None]) / self.temperature

    @property
    def pi(self) -> np.ndarray:
        """(S, A) the MaxEnt policy (rows sum to 1)."""
        return np.exp(self.log_pi)


@dataclass(frozen=True)
class HardValues:
    """The optimal solution: ``V = max_a Q``, greedy policy ``argmax_a Q``."""

    V: np.ndarray
    """(S,) optimal state values."""
    Q: np.ndarray
    """(S, A) optimal action values."""
    iters: int
    """Backups performed."""
    residual: float
    """``max_s |V_k(s) − V_{k−1}(s)|`` at the last backup."""

    @property
    def policy(self) -> np.ndarray:
        """(S, A) one-hot greedy policy (first maximising action)."""
        return greedy_policy(self.Q)


def _logsumexp(Q: np.ndarray, temperature: float) -> np.ndarray:
    m = Q.max(axis=1)
    return m + temperature * np.log(np.exp((Q - m[:, None]) / temperature).sum(axis=1))


def soft_value_iteration(
    mdp: TabularMDP,
    reward: np.ndarray,
    *,
    temperature: float = 1.0,
    tol: float = 1e-12,
    max_iters: int = 100_000,
    V0: np.ndarray | None = None,
) -> SoftValues:
    """Soft (MaxEnt) value iteration ``V ← τ log Σ_a exp((r + γ P V) / τ)`` to a fixed point.

    The backup is a γ-contraction in the sup norm, so stopping at ``δ = max|V_k − V_{k−1}| < tol·max(1, ‖V_k‖∞)``
    (absolute below unit values, relative above, where float64 rounding would stall an absolute test) leaves
    ``‖V_k − V*‖ ≤ γ δ / (1 − γ)``; the returned Q is recomputed from the final V, so ``V = τ logsumexp(Q / τ)``
    holds to rounding and the soft Bellman residual ``|V − τ logsumexp((r + γ P V)/τ)|`` is at most ``γ·δ``.

    Args:
        mdp: the MDP.
        reward: (S,), (H, W) for a grid, or (S, A).
        temperature: τ > 0.
        tol: stopping threshold on the sup-norm change of V (relative to ``max(1, ‖V‖∞)``).
        max_iters: cap on backups (a warning is logged if reached).
        V0: optional (S,) warm start (e.g. the previous solution during training).

    Returns:
        :class:`SoftValues`.

    Raises:
        ValueError: on bad shapes or parameters.
    """
    temperature = _check_temperature(temperature)
    _check_iteration(tol, max_iters)
    r = mdp.state_reward(reward)
    V = np.zeros(mdp.num_states) if V0 is None else _as_float64(V0, "V0").reshape(-1)
    if V.shape != (mdp.num_states,):
        raise ValueError(f"V0 must have {mdp.num_states} entries, got {V.size}")
    residual = np.inf
    it = 0
    while it < max_iters:
        it += 1
        V_new = _logsumexp(r + mdp.discount * mdp.expected_next(V), temperature)
        residual = float(np.abs(V_new - V).max())
        V = V_new
        if residual < tol * max(1.0, float(np.abs(V).max())):
            break
    else:
        logger.warning("soft_value_iteration: no convergence in %d backups (residual %.3g)", max_iters, residual)
    Q = r + mdp.discount * mdp.expected_next(V)
    return SoftValues(_logsumexp(Q, temperature), Q, temperature, it, residual)


def maxent_policy(Q: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """(S, A) Boltzmann policy ``π(a|s) = exp(Q(s, a)/τ) / Σ_b exp(Q(s, b)/τ)`` of action values Q (S, A).

    Example:
        >>> maxent_policy(np.log(np.array([[1.0, 3.0]]))).round(2).tolist()
        [[0.25, 0.75]]
    """
    temperature = _check_temperature(temperature)
    Q = _as_float64(Q, "Q")
    if Q.ndim != 2:
        raise ValueError(f"Q must have shape (S, A), got {Q.shape}")
    return np.exp((Q - _logsumexp(Q, temperature)[:, None]) / temperature)


def value_iteration(
    mdp: TabularMDP, reward: np.ndarray, *, tol: float = 1e-12, max_iters: int = 100_000, V0: np.ndarray | None = None
) -> HardValues:
    """Optimal value iteration ``V ← max_a (r + γ P V)`` to a fixed point (stopping as :func:`soft_value_iteration`).

    Args:
        mdp: the MDP.
        reward: (S,), (H, W) for a grid, or (S, A).
        tol: stopping threshold on the sup-norm change of V (relative to ``max(1, ‖V‖∞)``).
        max_iters: cap on backups.
        V0: optional (S,) warm start.

    Returns:
        :class:`HardValues`.
    """
    _check_iteration(tol, max_iters)
    r = mdp.state_reward(reward)
    V = np.zeros(mdp.num_states) if V0 is None else _as_float64(V0, "V0").reshape(-1)
    if V.shape != (mdp.num_states,):
        raise ValueError(f"V0 must have {mdp.num_states} entries, got {V.size}")
    residual = np.inf
    it = 0
    while it < max_iters:
        it += 1
        V_new = (r + mdp.discount * mdp.expected_next(V)).max(axis=1)
        residual = float(np.abs(V_new - V).max())
        V = V_new
        if residual < tol * max(1.0, float(np.abs(V).max())):
            break
    else:
        logger.warning("value_iteration: no convergence in %d backups (residual %.3g)", max_iters, residual)
    Q = r + mdp.discount * mdp.expected_next(V)
    return HardValues(Q.max(axis=1), Q, it, residual)


def greedy_policy(Q: np.ndarray) -> np.ndarray:
    """(S, A) one-hot policy on ``argmax_a Q(s, a)`` (the first maximiser on ties).

    Example:
        >>> greedy_policy(np.array([[0.0, 2.0, 2.0]])).tolist()
        [[0.0, 1.0, 0.0]]
    """
    Q = _as_float64(Q, "Q")
    if Q.ndim != 2:
        raise ValueError(f"Q must have shape (S, A), got {Q.shape}")
    pi = np.zeros_like(Q)
    pi[np.arange(len(Q)), Q.argmax(axis=1)] = 1.0
    return pi


def policy_evaluation(mdp: TabularMDP, reward: np.ndarray, policy: np.ndarray) -> np.ndarray:
    """Exact value of a stationary policy: solve ``(I − γ P_π) V = r_π`` (sparse direct solve).

    Args:
        mdp: the MDP.
        reward: (S,), (H, W) for a grid, or (S, A).
        policy: (S, A) π(a | s), rows summing to 1 (one-hot for a deterministic policy).

    Returns:
        (S,) V^π.
    """
    r = mdp.state_reward(reward)
    pi = _check_policy(policy, mdp.num_states, mdp.num_actions, "policy")
    r_pi = (pi * r).sum(axis=1)
    M = sp.identity(mdp.num_states, format="csc") - mdp.discount * mdp.policy_matrix(pi).tocsc()
    return np.asarray(spla.spsolve(M, r_pi), dtype=np.float64)


def finite_horizon_soft_policy(
    mdp: TabularMDP,
    reward: np.ndarray,
    horizon: int,
    *,
    discount: float | None = 1.0,
    temperature: float = 1.0,
) -> np.ndarray:
    """Time-varying MaxEnt policy for trajectories of ``horizon`` states (the exact MaxEnt trajectory model).

    ``V_{T−1} = r``, ``Q_t = r + w P V_{t+1}``, ``V_t = τ logsumexp(Q_t / τ)`` for t = T − 2 … 0 with
    ``w = discount`` (1: undiscounted, None: the MDP's γ), and ``π_t(a|s) = exp((Q_t(s, a) − V_t(s)) / τ)``: the
    maximum-causal-entropy policy of trajectories of T states (Ziebart 2010), whose expected visitation from d_0 is
    ``∂/∂r Σ_s d_0(s) V_0(s)``.

    Args:
        mdp: the MDP.
        reward: state reward (S,) or (H, W) (the last state takes no action, so no (S, A) reward).
        horizon: T ≥ 2 states.
        discount: w, or None for ``mdp.discount``.
        temperature: τ.

    Returns:
        (T − 1, S, A) policies π_t(a | s), t = 0 … T − 2.

    Raises:
        ValueError: on a state-action reward, T < 2 or a bad discount.
    """
    if horizon < 2:
        raise ValueError(f"horizon must be >= 2 states for a policy, got {horizon}")
    temperature = _check_temperature(temperature)
    w = mdp.discount if discount is None else float(discount)
    if not 0.0 < w <= 1.0:
        raise ValueError(f"discount must be in (0, 1] or None, got {discount}")
    if _as_float64(reward, "reward").shape == (mdp.num_states, mdp.num_actions) and mdp.num_actions > 1:
        raise ValueError("finite_horizon_soft_policy needs a state reward (S,), not a state-action reward")
    r = mdp.state_reward(reward)
    V = r[:, 0]
    out = np.empty((horizon - 1, mdp.num_states, mdp.num_actions))
    for t in range(horizon - 2, -1, -1):
        Q = r + w * mdp.expected_next(V)
        V = _logsumexp(Q, temperature)
        pi = np.exp((Q - V[:, None]) / temperature)
        out[t] = pi / pi.sum(axis=1, keepdims=True)
    return out


# --------------------------------------------------------------------------------------------
# Visitation
# --------------------------------------------------------------------------------------------


@overload
def state_visitation(
    mdp: TabularMDP, policy: np.ndarray, start: np.ndarray, horizon: int, *, discount: float | None = ...,
    return_per_step: Literal[False] = ...,
) -> np.ndarray: ...


@overload
def state_visitation(
    mdp: TabularMDP, policy: np.ndarray, start: np.ndarray, horizon: int, *, discount: float | None = ...,
    return_per_step: Literal[True],
) -> tuple[np.ndarray, np.ndarray]: ...


@overload
def state_visitation(
    mdp: TabularMDP, policy: np.ndarray, start: np.ndarray, horizon: int, *, discount: float | None = ...,
    return_per_step: bool,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]: ...


def state_visitation(
    mdp: TabularMDP,
    policy: np.ndarray,
    start: np.ndarray,
    horizon: int,
    *,
    discount: float | None = None,
    return_per_step: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Expected state visitation ``D = Σ_{t=0}^{T−1} w^t μ_t`` of trajectories of T states (MaxEnt IRL forward pass).

    ``μ_0 = d_0`` and ``μ_{t+1}(s') = Σ_{s, a} μ_t(s) π_t(a|s) P(s'|s, a)``; with ``discount=None`` (w = 1),
    ``D(s)`` is the expected number of visits of s and ``Σ_s D(s) = T``; otherwise ``Σ_s D = (1 − w^T)/(1 − w)``.

    Args:
        mdp: the MDP.
        policy: (S, A) stationary, or (T', S, A) time-varying with T' ≥ T − 1 (π_t used at step t).
        start: (S,) or (H, W) start distribution d_0 (sums to 1).
        horizon: T ≥ 1 states per trajectory.
        discount: weight w ∈ (0, 1] of step t (w^t), or None for 1.
        return_per_step: also return the (T, S) distributions μ_t.

    Returns:
        (S,) D, or ``(D, per_step)``.

    Raises:
        ValueError: on bad shapes, a non-distribution, or a time-varying policy shorter than T − 1.
    """
    S, A = mdp.num_states, mdp.num_actions
    pi = _check_policy(policy, S, A, "policy", time_varying=True)
    d0 = _check_start(start, S)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if pi.ndim == 3 and pi.shape[0] < horizon - 1:
        raise ValueError(f"a time-varying policy needs >= {horizon - 1} steps for horizon {horizon}, got {pi.shape[0]}")
    w = 1.0 if discount is None else float(discount)
    if not 0.0 < w <= 1.0:
        raise ValueError(f"discount must be in (0, 1] or None, got {discount}")
    PT = mdp.P_flat.T.tocsr()  # (S, S·A): μ' = PT @ (μ ⊙ π).ravel()
    mu = d0
    D = d0.copy()
    steps = [d0] if return_per_step else None
    for t in range(1, horizon):
        p = pi if pi.ndim == 2 else pi[t - 1]
        mu = PT @ (mu[:, None] * p).ravel()
        D += w**t * mu
        if steps is not None:
            steps.append(mu)
    if steps is not None:
        return D, np.stack(steps)
    return D


def discounted_occupancy(mdp: TabularMDP, policy: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Infinite-horizon discounted occupancy ``ρ = Σ_t γ^t μ_t = (I − γ P_π^T)^{-1} d_0`` (exact solve).

    Args:
        mdp: the MDP (its γ).
        policy: (S, A) stationary policy.
        start: (S,) or (H, W) start distribution.

    Returns:
        (S,) ρ, with ``Σ_s ρ(s) = 1 / (1 − γ)``.
    """
    pi = _check_policy(policy, mdp.num_states, mdp.num_actions, "policy")
    d0 = _check_start(start, mdp.num_states)
    M = sp.identity(mdp.num_states, format="csc") - mdp.discount * mdp.policy_matrix(pi).T.tocsc()
    return np.asarray(spla.spsolve(M, d0), dtype=np.float64)
