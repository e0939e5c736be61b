"""Objectworld, the standard benchmark of nonlinear (deep) MaxEnt IRL, learned with the project's MS-FCN and loss.

Objectworld (Levine, Popović & Koltun 2011, "Nonlinear Inverse Reinforcement Learning with Gaussian Processes";
the deep MaxEnt benchmark of Wulfmeier, Ondrúška & Posner 2015, "Maximum Entropy Deep Inverse Reinforcement
Learning") is an N×N grid (here 32×32) with objects on random cells. Each object has an *outer* and an *inner*
colour, each one of C colours (here 2). The settings here, and where they come from:

- actions right, down, left, up, stay (:data:`~creste_lab.reward.tabular.GRID_ACTIONS`); off-grid moves stay;
- action noise ε = 0.3, ``noise_model="uniform"``: with probability ε a uniformly random action of all five
  (the chosen one included) happens instead, so the chosen move has probability ``1 − ε + ε/5 = 0.76`` and
  every other one ``ε/5 = 0.06``. This is the ``wind`` of the python ports (Alger's ``irl-maxent``:
  ``1 − wind + wind/n_actions`` on the intended cell, ``wind/n_actions`` on each neighbour). Levine's MATLAB
  toolkit (``objectworldbuild.m``) instead puts ``determinism`` on the chosen action and
  ``(1 − determinism)/4`` on each *other* one: ``noise_model="others"`` with ``determinism = 1 − ε``;
- discount γ = 0.9; 50 objects on distinct uniformly random cells (Levine places each cell with probability
  0.05, ≈ 51 on 32×32), outer and inner colours uniform;
- true reward (Levine's tree): +1 within distance 3 of an object of outer colour 0 *and* within distance 2 of
  one of outer colour 1; −1 within distance 3 of outer colour 0 only; 0 otherwise. Distances are Euclidean and
  inclusive (``d ≤ 3``) by default, the same distances as the features (so that the discrete features can
  express both tests); ``metric="manhattan"`` gives the ``irl-maxent`` port's ``|dx| + |dy| ≤ 3``. Levine
  multiplies by ``R_SCALE = 5`` (``reward_scale``; 1 here), which scales every EVD by the same factor;
- features: for each outer and each inner colour (2C), the Euclidean distance to the nearest object of that
  colour (the grid diagonal ``N√2`` if there is none, as Levine); "continuous" = those 2C distances (the
  network's input channels, divided by ``feature_scale``), "discrete" = the binary ``[d ≤ k]``, k = 1 … N,
  per colour (2C·N features; the linear MaxEnt baseline);
- demonstrations: trajectories of 8 states from uniformly random starts, following the optimal (hard)
  policy of the true reward under the stochastic dynamics;
- expected value difference: ``EVD = E_{s∼U}[V^{π*}(s) − V^{π̂}(s)]`` with both values under the true reward,
  π* optimal for the true reward and π̂ optimal (hard value iteration) for the learned one, by exact policy
  evaluation with the true transition model; "transfer" EVD applies the learned network to the features of a
  new random world (new object placement) and computes the EVD there.

The MaxEnt gradient (what :func:`train_objectworld` feeds the project's
:func:`~creste_lab.reward.irl.irl_visitation_loss`). The demonstrations are trajectories of T = 8 states. Their
maximum-(causal-)entropy model is the time-varying soft policy of the undiscounted T-state soft backup
(:func:`~creste_lab.reward.tabular.finite_horizon_soft_policy`), and its MaxEnt objective
``g(r) = ⟨μ_E, r⟩ − Σ_s d̂_0(s) V_0(s; r)`` (the demonstrations' log-likelihood up to terms free of r for
deterministic dynamics; Ziebart's dual for stochastic ones) has the gradient ``μ_E − D`` *exactly*, where μ_E are
the empirical state counts (mass T) and D the expected T-state visitation of that policy from the *empirical*
start distribution d̂_0 (:func:`~creste_lab.reward.tabular.state_visitation`), because ``∂V_0(s)/∂r(s')`` is the
expected number of visits of s' from s. The loss ``⟨ρ_π − ρ_E, r⟩`` with both normalised to sum 1 (D and μ_E
as ``policy_visits`` / ``expert_visits``) then has ``∂L/∂r = (D − μ_E)/(T + 10⁻⁵)``: the negative MaxEnt gradient
up to the positive factor 1/T. This is ``visitation="finite"`` + ``start="empirical"``. With the
uniform start, ``D ≥ d_0 = 1/S`` on every cell while μ_E = 0 on the cells no demonstration visits, so the
objective has no maximiser and those rewards are driven down forever (measured: they diverge).
``visitation="stationary"`` is the toolkit practice (Levine / Wulfmeier / ``irl-maxent``): the stationary
γ-discounted soft policy of soft value iteration with the same T-state visitation; it matches the expert's
γ = 0.9 planning horizon better but is not the exact gradient of any likelihood; it is the default, because it
recovers and transfers better (below). ``"discounted"`` weights step t by γ^t in both the expert counts and the
visitation.

Two things limit transfer (``docs/objectworld.md`` has the numbers). (1) The MS-FCN's paper kernels see a ≥ 7×7
neighbourhood of the distance maps, enough to tell the cells of one 32×32 world apart, and it overfits that world;
``kernels="1x1"`` (every convolution 1×1, the layout with its pooled trunk kept) removes most of it. (2) The exact
finite-horizon model explains the expert's γ = 0.9 planning over 8 states only: even with the expert's exact
visitation (infinite demonstrations) a width-one network reaches EVD ≈ 0.7, by a reward graded within each true
class, lower far from all objects. The stationary γ-discounted soft policy (the toolkit practice) matches the
expert's horizon; with it and no reward prior the same infinite-data fit reaches ≈ 0.45. Hence the defaults: 1×1
kernels, ``visitation="stationary"``, AdamW weight decay 1 and a weak reward prior ``λ·mean r²`` (λ = 0.01) instead
of λ = 0.1, plus what made the paper-kernel MS-FCN generalise at all: training on the 8 rotations / reflections of
the world at once (``augment="dihedral"``: the Objectworld MDP and reward are invariant under them, so every copy is
an exact Objectworld) and predicting with the symmetrised model; clipped distances (``feature_transform="clip"``,
``min(d / 4, 1)``: far objects stop identifying cells); fresh input noise every step (``input_noise``).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import torch
from torch import Tensor, nn

from creste_lab.reward.config import MsfcnConfig
from creste_lab.reward.irl import irl_visitation_loss, smoothness_penalty
from creste_lab.reward.msfcn import MultiScaleFCN
from creste_lab.reward.tabular import (
    TabularMDP,
    finite_horizon_soft_policy,
    grid_mdp,
    policy_evaluation,
    soft_value_iteration,
    state_visitation,
    value_iteration,
)

__all__ = [
    "ObjectworldConfig",
    "Objectworld",
    "Demonstrations",
    "ObjectworldTrainConfig",
    "ObjectworldFit",
    "LinearReward",
    "PointwiseReward",
    "make_objectworld",
    "nearest_distances",
    "continuous_features",
    "FEATURE_TRANSFORMS",
    "discrete_features",
    "true_reward",
    "sample_demonstrations",
    "expected_value_difference",
    "train_objectworld",
    "DEFAULT_MSFCN",
    "dihedral_copies",
    "undo_dihedral",
]

logger = logging.getLogger(__name__)

DEFAULT_MSFCN = MsfcnConfig(prepool=(8, 8), skip=(8, 4), trunk=(8, 8), output="linear", norm="none", kernels="1x1")
"""Small MS-FCN for a 32×32 Objectworld: signed reward, no normalisation (wider nets do no better here)."""


# --------------------------------------------------------------------------------------------
# The world
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjectworldConfig:
    """Settings of an Objectworld (module docstring for their sources)."""

    size: int = 32
    """N: the grid is N×N."""
    n_objects: int = 50
    """Objects, on distinct cells."""
    n_colours: int = 2
    """C colours for both the outer and the inner colour (≥ 2: the reward tests outer colours 0 and 1)."""
    noise: float = 0.3
    """Action noise ε."""
    noise_model: str = "uniform"
    """``"uniform"`` (random action of all 5) or ``"others"`` (Levine: one of the other 4)."""
    discount: float = 0.9
    """γ."""
    radius_negative: float = 3.0
    """Distance to outer colour 0 within which the reward is −1 (or +1, see :attr:`radius_positive`)."""
    radius_positive: float = 2.0
    """Distance to outer colour 1 within which a cell near colour 0 gets +1."""
    metric: str = "euclidean"
    """Distance of the reward tests: ``"euclidean"`` or ``"manhattan"`` (``irl-maxent``). Features are Euclidean."""
    reward_scale: float = 1.0
    """Multiplier of the ±1 reward (Levine's toolkit: 5)."""

    def __post_init__(self) -> None:
        if self.size < 2 or self.size % 2:
            raise ValueError(f"ObjectworldConfig.size must be even and >= 2 (MS-FCN pools by 2), got {self.size}")
        if not 1 <= self.n_objects <= self.size**2:
            raise ValueError(f"ObjectworldConfig.n_objects must be in [1, size²], got {self.n_objects}")
        if self.n_colours < 2:
            raise ValueError(f"ObjectworldConfig.n_colours must be >= 2, got {self.n_colours}")
        if self.metric not in ("euclidean", "manhattan"):
            raise ValueError(f"ObjectworldConfig.metric must be 'euclidean' or 'manhattan', got {self.metric!r}")
        if not self.reward_scale > 0:
            raise ValueError(f"ObjectworldConfig.reward_scale must be > 0, got {self.reward_scale}")


@dataclass(frozen=True)
class Objectworld:
    """One Objectworld: the objects, the MDP, the true reward and the features (built by :func:`make_objectworld`)."""

    config: ObjectworldConfig
    cells: np.ndarray
    """(K, 2) int (row, col) of the objects."""
    outer: np.ndarray
    """(K,) int outer colour of each object."""
    inner: np.ndarray
    """(K,) int inner colour of each object."""
    mdp: TabularMDP
    """The grid MDP (γ, noise) shared by all worlds of one config."""

    @property
    def size(self) -> int:
        """N."""
        return self.config.size

    @cached_property
    def distances(self) -> np.ndarray:
        """(2C, N, N) Euclidean distance to the nearest object of outer colour 0…C−1, then inner 0…C−1."""
        return nearest_distances(self)

    @cached_property
    def reward(self) -> np.ndarray:
        """(N, N) true reward."""
        return true_reward(self)

    @cached_property
    def optimal_policy(self) -> np.ndarray:
        """(S, A) one-hot optimal policy of the true reward (hard value iteration)."""
        return value_iteration(self.mdp, self.reward).policy

    @cached_property
    def optimal_value(self) -> np.ndarray:
        """(S,) exact value of :attr:`optimal_policy` under the true reward."""
        return policy_evaluation(self.mdp, self.reward, self.optimal_policy)


_MDP_CACHE: dict[tuple, TabularMDP] = {}


def _world_mdp(cfg: ObjectworldConfig) -> TabularMDP:
    key = (cfg.size, cfg.noise, cfg.noise_model, cfg.discount)
    if key not in _MDP_CACHE:
        if len(_MDP_CACHE) > 4:
            _MDP_CACHE.clear()
        _MDP_CACHE[key] = grid_mdp(cfg.size, noise=cfg.noise, noise_model=cfg.noise_model, discount=cfg.discount)
    return _MDP_CACHE[key]


def make_objectworld(config: ObjectworldConfig, rng: np.random.Generator) -> Objectworld:
    """A random Objectworld: ``n_objects`` distinct cells, outer and inner colours uniform in ``[0, C)``.

    Args:
        config: the world's settings.
        rng: the only source of randomness.

    Returns:
        An :class:`Objectworld`.

    Example:
        >>> w = make_objectworld(ObjectworldConfig(size=8, n_objects=5), np.random.default_rng(0))
        >>> w.cells.shape, w.reward.shape, w.distances.shape, sorted(set(np.unique(w.reward)) - {-1.0, 0.0, 1.0})
        ((5, 2), (8, 8), (4, 8, 8), [])
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    N, K, C = config.size, config.n_objects, config.n_colours
    flat = rng.choice(N * N, size=K, replace=False)
    cells = np.stack(np.divmod(flat, N), axis=1).astype(np.int64)
    outer = rng.integers(0, C, size=K)
    inner = rng.integers(0, C, size=K)
    return Objectworld(config, cells, outer, inner, _world_mdp(config))


def _cell_grid(N: int) -> np.ndarray:
    rr, cc = np.divmod(np.arange(N * N), N)
    return np.stack([rr, cc], axis=1).astype(np.float64)  # (S, 2)


def _nearest(world: Objectworld, colours: np.ndarray, metric: str) -> np.ndarray:
    """(C, N, N) distance to the nearest object of each colour (``N√2`` where there is none)."""
    N, C = world.size, world.config.n_colours
    diff = _cell_grid(N)[:, None, :] - world.cells[None, :, :].astype(np.float64)  # (S, K, 2)
    d = np.hypot(diff[..., 0], diff[..., 1]) if metric == "euclidean" else np.abs(diff).sum(-1)
    out = np.full((C, N * N), N * math.sqrt(2.0))
    for c in range(C):
        sel = colours == c
        if sel.any():
            out[c] = np.minimum(out[c], d[:, sel].min(axis=1))
    return out.reshape(C, N, N)


def nearest_distances(world: Objectworld) -> np.ndarray:
    """(2C, N, N) Euclidean distance to the nearest object of each outer colour, then of each inner colour."""
    return np.concatenate([_nearest(world, world.outer, "euclidean"), _nearest(world, world.inner, "euclidean")])


FEATURE_TRANSFORMS: tuple[str, ...] = ("linear", "exp", "clip")
"""Normalisations of the continuous features: ``d / s``, ``exp(−d / s)`` or ``min(d / s, 1)``."""


def continuous_features(world: Objectworld, scale: float = 1.0, transform: str = "linear") -> np.ndarray:
    """(2C, N, N) the continuous features, normalised: ``d / s`` (``"linear"``), ``exp(−d / s)`` or ``min(d / s, 1)``.

    Args:
        world: the world.
        scale: s > 0, in cells.
        transform: one of :data:`FEATURE_TRANSFORMS`.
    """
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    d = world.distances / scale
    if transform == "linear":
        return d
    if transform == "exp":
        return np.exp(-d)
    if transform == "clip":
        return np.minimum(d, 1.0)
    raise ValueError(f"transform must be one of {FEATURE_TRANSFORMS}, got {transform!r}")


def discrete_features(world: Objectworld) -> np.ndarray:
    """(2C·N, N, N) binary ``[d_c ≤ k]`` for colour channel c of :attr:`Objectworld.distances` and k = 1 … N.

    Channel ``c·N + (k − 1)`` is the test of colour channel c at radius k.
    """
    N = world.size
    ks = np.arange(1, N + 1, dtype=np.float64)
    d = world.distances  # (2C, N, N)
    return (d[:, None] <= ks[None, :, None, None] + 1e-9).reshape(-1, N, N).astype(np.float64)


def true_reward(world: Objectworld) -> np.ndarray:
    """(N, N) Levine's reward: +1 near outer colour 0 (≤ 3) and near outer 1 (≤ 2), −1 near 0 only, else 0."""
    cfg = world.config
    d = _nearest(world, world.outer, cfg.metric)
    near0 = d[0] <= cfg.radius_negative + 1e-9
    near1 = d[1] <= cfg.radius_positive + 1e-9
    return cfg.reward_scale * np.where(near0 & near1, 1.0, np.where(near0, -1.0, 0.0))


# --------------------------------------------------------------------------------------------
# Demonstrations and EVD
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Demonstrations:
    """Sampled trajectories of a fixed number of states."""

    states: np.ndarray
    """(n, T) int states (``row·N + col``)."""
    actions: np.ndarray
    """(n, T − 1) int chosen actions."""
    num_states: int
    """S."""

    @property
    def length(self) -> int:
        """T, states per trajectory."""
        return self.states.shape[1]

    def counts(self, discount: float | None = None) -> np.ndarray:
        """(S,) empirical expected visit counts μ_E, ``(1/n) Σ_i Σ_t w^t [s_t^i = s]`` (mass T for w = 1)."""
        n, T = self.states.shape
        w = np.ones(T) if discount is None else float(discount) ** np.arange(T)
        return np.bincount(self.states.ravel(), weights=np.tile(w, n), minlength=self.num_states) / n

    def start_distribution(self) -> np.ndarray:
        """(S,) empirical distribution of the start states."""
        return np.bincount(self.states[:, 0], minlength=self.num_states) / len(self.states)


def sample_demonstrations(
    world: Objectworld, n: int, rng: np.random.Generator, *, length: int = 8, policy: np.ndarray | None = None
) -> Demonstrations:
    """``n`` trajectories of ``length`` states from uniform random starts under ``policy`` and the noisy dynamics.

    Args:
        world: the world.
        n: number of trajectories (≥ 1).
        rng: randomness (starts, actions of a stochastic policy, transitions).
        length: T states per trajectory (T − 1 transitions).
        policy: (S, A) policy; default the optimal hard policy of the true reward.

    Returns:
        :class:`Demonstrations`.
    """
    if n < 1 or length < 1:
        raise ValueError(f"need n >= 1 and length >= 1, got n={n}, length={length}")
    mdp = world.mdp
    S = mdp.num_states
    pi = world.optimal_policy if policy is None else np.asarray(policy, np.float64)
    if pi.shape != (S, mdp.num_actions):
        raise ValueError(f"policy must have shape {(S, mdp.num_actions)}, got {pi.shape}")
    cum_pi = np.cumsum(pi, axis=1)
    cum_P = np.cumsum(mdp.P, axis=2)
    states = np.empty((n, length), np.int64)
    actions = np.empty((n, max(length - 1, 0)), np.int64)
    s = rng.integers(0, S, size=n)
    states[:, 0] = s
    for t in range(1, length):
        a = np.minimum((cum_pi[s] < rng.random(n)[:, None]).sum(axis=1), mdp.num_actions - 1)
        s = np.minimum((cum_P[s, a] < rng.random(n)[:, None]).sum(axis=1), S - 1)
        actions[:, t - 1] = a
        states[:, t] = s
    return Demonstrations(states, actions, S)


def expected_value_difference(world: Objectworld, learned_reward: np.ndarray) -> float:
    """EVD: ``mean_s [V^{π*}(s) − V^{π̂}(s)]`` under the true reward, π̂ the optimal policy of ``learned_reward``.

    Both values are exact policy evaluations with the true dynamics; the mean is over a uniform start.

    Args:
        world: the world (true reward and dynamics).
        learned_reward: (N, N) or (S,) learned reward.

    Returns:
        The EVD (≥ 0 up to rounding; 0 for the true reward).
    """
    pi_hat = value_iteration(world.mdp, learned_reward).policy
    v_hat = policy_evaluation(world.mdp, world.reward, pi_hat)
    return float((world.optimal_value - v_hat).mean())


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


class LinearReward(nn.Module):
    """``r(s) = w · φ(s)``: a 1×1 convolution without bias over feature channels, initialised to 0."""

    def __init__(self, in_channels: int) -> None:
        """Build the (zero) weights.

        Args:
            in_channels: number of features.
        """
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(in_channels))

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, H, W) features → (B, H, W) reward."""
        return torch.einsum("bchw,c->bhw", x, self.weight)


class PointwiseReward(nn.Module):
    """A width-one FCN, ``r(s) = MLP(φ(s))`` by 1×1 convolutions (the Objectworld network of Wulfmeier et al. 2015).

    Not the project's reward network: the reference point that separates what the MaxEnt machinery achieves from
    what the MS-FCN's spatial receptive field costs on a single training world.
    """

    def __init__(self, in_channels: int, hidden: int = 32) -> None:
        """Build ``C → hidden → hidden → 1`` with ReLUs (PyTorch's default initialisation).

        Args:
            in_channels: number of features.
            hidden: width of both hidden layers.
        """
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 1), nn.ReLU(),
            nn.Conv2d(hidden, hidden, 1), nn.ReLU(),
            nn.Conv2d(hidden, 1, 1),
        )  # fmt: skip

    def forward(self, x: Tensor) -> Tensor:
        """(B, C, H, W) features → (B, H, W) reward."""
        return self.net(x)[:, 0]


@dataclass(frozen=True)
class ObjectworldTrainConfig:
    """How :func:`train_objectworld` learns a reward."""

    model: str = "msfcn"
    """``"msfcn"`` (:class:`MultiScaleFCN` on the continuous features), ``"pointwise"`` (:class:`PointwiseReward`
    on the continuous features, a reference) or ``"linear"`` (:class:`LinearReward` on the discrete features)."""
    msfcn: MsfcnConfig = field(default_factory=lambda: DEFAULT_MSFCN)
    """Widths / head / norm / kernels of the MS-FCN. :data:`DEFAULT_MSFCN` has ``kernels="1x1"`` (every convolution
    1×1; the pooled trunk still mixes a ≈ 4×4 neighbourhood); ``"paper"`` (5/3 kernels, a ≥ 7×7 receptive field)
    tells the training world's cells apart and transfers worse (``docs/objectworld.md``)."""
    iters: int = 200
    """Full-batch Adam steps."""
    lr: float = 1e-2
    """Adam learning rate."""
    weight_decay: float = 1.0
    """Decoupled (AdamW) weight decay (each step shrinks the weights by ``lr·weight_decay``); the linear reward
    and the benchmark's linear row use 0."""
    feature_scale: float = 4.0
    """Scale s (cells) of the continuous features' normalisation."""
    feature_transform: str = "clip"
    """Normalisation of the continuous features (:data:`FEATURE_TRANSFORMS`)."""
    visitation: str = "stationary"
    """``"finite"`` (exact MaxEnt: time-varying undiscounted soft policy over T states), ``"stationary"``
    (γ-discounted soft VI policy, T-state visitation) or ``"discounted"`` (as stationary, step t weighted γ^t in
    both the visitation and the expert counts)."""
    vi_tol: float = 1e-4
    """Relative stopping tolerance of the (warm-started) soft value iteration of ``"stationary"``/``"discounted"``."""
    start: str = "empirical"
    """Start distribution of the visitation: ``"empirical"`` (the demos' starts; exact gradient) or ``"uniform"``."""
    augment: str = "dihedral"
    """MS-FCN only (a pointwise or linear reward of pointwise features gets the same gradient from every copy).
    ``"dihedral"``: train on the 8 rotations / reflections of the world at once (batch of 8: features, expert
    counts and start distribution transformed alike, one visitation each); the dynamics (5 symmetric actions,
    action-independent noise, clamped borders) and the reward's definition are invariant under them, so every
    copy is an exact Objectworld with valid demonstrations. ``"none"``: the world as it is (batch of 1)."""
    input_noise: float = 0.1
    """Standard deviation of fresh Gaussian noise added to the continuous features at every step (networks only, not
    the linear reward; 0: none): blurs the fine neighbourhood patterns by which the MS-FCN can tell cells apart."""
    reward_l2: float = 0.01
    """Weight λ of a Gaussian prior on the reward, ``λ·mean_s r(s)²`` added to the loss (0: none). It keeps the
    rewards of cells the demonstrations never reach from diverging (module docstring)."""
    smooth_weight: float = 0.0
    """Weight of the project's :func:`~creste_lab.reward.irl.smoothness_penalty` (squared 4-neighbour differences)."""
    eval_every: int = 0
    """Record the training-world EVD every this many steps (0: never; costs a VI + solve each)."""

    def __post_init__(self) -> None:
        if self.model not in ("msfcn", "pointwise", "linear"):
            raise ValueError(f"ObjectworldTrainConfig.model: 'msfcn', 'pointwise' or 'linear', got {self.model!r}")
        if self.visitation not in ("finite", "stationary", "discounted"):
            raise ValueError(f"ObjectworldTrainConfig.visitation: unknown {self.visitation!r}")
        if self.start not in ("empirical", "uniform"):
            raise ValueError(f"ObjectworldTrainConfig.start must be 'empirical' or 'uniform', got {self.start!r}")
        if self.iters < 0 or not self.lr > 0 or self.weight_decay < 0 or not self.feature_scale > 0:
            raise ValueError("ObjectworldTrainConfig: need iters >= 0, lr > 0, weight_decay >= 0, feature_scale > 0")
        if self.feature_transform not in FEATURE_TRANSFORMS:
            raise ValueError(f"ObjectworldTrainConfig.feature_transform must be one of {FEATURE_TRANSFORMS}")
        if self.augment not in ("dihedral", "none"):
            raise ValueError(f"ObjectworldTrainConfig.augment must be 'dihedral' or 'none', got {self.augment!r}")
        if self.reward_l2 < 0 or self.smooth_weight < 0 or self.input_noise < 0:
            raise ValueError("ObjectworldTrainConfig: reward_l2, smooth_weight and input_noise must be >= 0")
        if not self.vi_tol > 0:
            raise ValueError(f"ObjectworldTrainConfig.vi_tol must be > 0, got {self.vi_tol}")
        if self.eval_every < 0:
            raise ValueError(f"ObjectworldTrainConfig.eval_every must be >= 0, got {self.eval_every}")


@dataclass
class ObjectworldFit:
    """A learned reward model and its training record."""

    model: nn.Module
    """The trained network (in eval mode)."""
    config: ObjectworldTrainConfig
    reward: np.ndarray
    """(N, N) learned reward on the training world."""
    losses: list[float]
    """Loss ⟨ρ_π − ρ_E, r⟩ per step."""
    evd_history: list[tuple[int, float]]
    """(step, training EVD) every ``eval_every`` steps."""
    wall_s: float
    """Training wall time."""
    inputs: Callable[[Objectworld], np.ndarray] = field(repr=False, default=lambda w: w.distances)
    """World → (C, N, N) network input."""
    symmetric: bool = False
    """Trained with dihedral augmentation (then :meth:`predict` symmetrises by default)."""

    def predict(self, world: Objectworld, *, symmetrise: bool | None = None) -> np.ndarray:
        """(N, N) reward of the learned model on any world of the same size (e.g. a transfer world).

        Args:
            world: the world whose features the model reads.
            symmetrise: average the model over the 8 symmetries of the square (``mean_g g⁻¹ model(g x)``, an
                exactly invariant reward); default: when the model was trained with dihedral augmentation.
        """
        sym = self.symmetric if symmetrise is None else symmetrise
        x = torch.as_tensor(self.inputs(world), dtype=torch.float32)[None]
        self.model.eval()
        with torch.no_grad():
            if sym:
                return undo_dihedral(self.model(dihedral_copies(x))).mean(0).double().numpy()
            return self.model(x)[0].double().numpy()


def dihedral_copies(t: Tensor) -> Tensor:
    """The 8 symmetries of the square applied to the last two dims: (1, …, N, N) → (8, …, N, N), identity first.

    Copy ``2k`` is ``rot90(t, k)``, copy ``2k + 1`` its left-right mirror.
    """
    if t.shape[0] != 1 or t.shape[-1] != t.shape[-2]:
        raise ValueError(f"dihedral_copies: expected (1, ..., N, N), got {tuple(t.shape)}")
    out = []
    for k in range(4):
        r = torch.rot90(t, k, dims=(-2, -1))
        out += [r, torch.flip(r, dims=(-1,))]
    return torch.cat(out)


def undo_dihedral(t: Tensor) -> Tensor:
    """Inverse of :func:`dihedral_copies` copy by copy: (8, …, N, N) → (8, …, N, N), each back in the original frame."""
    if t.shape[0] != 8:
        raise ValueError(f"undo_dihedral: expected 8 copies, got {tuple(t.shape)}")
    out = []
    for k in range(4):
        out.append(torch.rot90(t[2 * k], -k, dims=(-2, -1)))
        out.append(torch.rot90(torch.flip(t[2 * k + 1], dims=(-1,)), -k, dims=(-2, -1)))
    return torch.stack(out)


def _policy_visitation(
    mdp: TabularMDP, r: np.ndarray, start: np.ndarray, T: int, mode: str, V0: np.ndarray | None, tol: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """(S,) expected visitation of the soft policy of reward r (S,) and the soft values (for a warm start)."""
    if mode == "finite":
        return state_visitation(mdp, finite_horizon_soft_policy(mdp, r, T), start, T), None
    soft = soft_value_iteration(mdp, r, tol=tol, V0=V0)
    w = mdp.discount if mode == "discounted" else None
    return state_visitation(mdp, soft.pi, start, T, discount=w), soft.V


def train_objectworld(
    world: Objectworld,
    demos: Demonstrations,
    config: ObjectworldTrainConfig | None = None,
    *,
    rng: np.random.Generator,
) -> ObjectworldFit:
    """Learn a reward from demonstrations by MaxEnt IRL with the project's loss (full batch, Adam).

    Each step: ``r = model(x)`` (x: the world, or its 8 dihedral copies, as a batch); per copy the soft policy of r
    and its T-state visitation D from the start distribution (``config.visitation`` / ``config.start``, NumPy,
    no grad); ``loss = irl_visitation_loss(r, μ_E, D)`` with μ_E the empirical state counts, both (B, N, N), so
    ``∂loss/∂r_b = (D_b/ΣD_b − μ_E,b/Σμ_E,b)/B``; plus the optional reward prior / smoothness; AdamW step.

    Args:
        world: the training world (features; dynamics for the visitation).
        demos: its demonstrations.
        config: model and optimiser settings (default :class:`ObjectworldTrainConfig`).
        rng: seeds the network initialisation (inside a forked torch RNG: the global torch RNG is untouched)
            and the input noise.

    Returns:
        :class:`ObjectworldFit`.
    """
    cfg = config or ObjectworldTrainConfig()
    N, T = world.size, demos.length
    if demos.num_states != world.mdp.num_states:
        raise ValueError(f"demos have {demos.num_states} states, the world {world.mdp.num_states}")
    inputs: Callable[[Objectworld], np.ndarray]
    if cfg.model in ("msfcn", "pointwise"):
        scale, transform = cfg.feature_scale, cfg.feature_transform

        def continuous_inputs(w: Objectworld) -> np.ndarray:
            return continuous_features(w, scale, transform)

        inputs = continuous_inputs
    else:
        inputs = discrete_features
    x = torch.as_tensor(inputs(world), dtype=torch.float32)[None]
    noise_gen = torch.Generator().manual_seed(int(rng.integers(0, 2**31 - 1)))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(rng.integers(0, 2**31 - 1)))
        model: nn.Module
        if cfg.model == "msfcn":
            model = MultiScaleFCN(x.shape[1], cfg.msfcn)
        elif cfg.model == "pointwise":
            model = PointwiseReward(x.shape[1])
        else:
            model = LinearReward(x.shape[1])
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    w_expert = world.mdp.discount if cfg.visitation == "discounted" else None
    S = world.mdp.num_states
    start = demos.start_distribution() if cfg.start == "empirical" else np.full(S, 1.0 / S)
    expert = torch.as_tensor(demos.counts(w_expert).reshape(1, N, N))
    starts = torch.as_tensor(start.reshape(1, N, N))
    xb = x
    augment = cfg.model == "msfcn" and cfg.augment == "dihedral"
    if augment:
        if world.mdp.shape != (N, N):
            raise ValueError("dihedral augmentation needs a square grid MDP")
        xb, expert, starts = dihedral_copies(x), dihedral_copies(expert), dihedral_copies(starts)
    B = xb.shape[0]
    noise = cfg.input_noise if cfg.model != "linear" else 0.0
    start_np = starts.numpy().reshape(B, S)
    losses: list[float] = []
    evd_history: list[tuple[int, float]] = []
    fit = ObjectworldFit(model, cfg, np.zeros((N, N)), losses, evd_history, 0.0, inputs, augment)
    V: list[np.ndarray | None] = [None] * B
    t0 = time.perf_counter()
    model.train()
    for step in range(cfg.iters):
        if noise > 0:
            reward = model(xb + noise * torch.randn(xb.shape, generator=noise_gen))
        else:
            reward = model(xb)
        r = reward.detach().double().numpy().reshape(B, S)
        D = np.empty((B, S))
        for b in range(B):
            D[b], V[b] = _policy_visitation(world.mdp, r[b], start_np[b], T, cfg.visitation, V[b], cfg.vi_tol)
        loss = irl_visitation_loss(reward, expert.to(reward.dtype), torch.as_tensor(D.reshape(B, N, N)))
        total = loss
        if cfg.reward_l2 > 0:
            total = total + cfg.reward_l2 * (reward**2).mean()
        if cfg.smooth_weight > 0:
            total = total + cfg.smooth_weight * smoothness_penalty(reward)
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if cfg.eval_every and (step + 1) % cfg.eval_every == 0:
            evd_history.append((step + 1, expected_value_difference(world, fit.predict(world))))
            model.train()
            logger.debug("objectworld step %d: loss %.4g, EVD %.3f", step + 1, losses[-1], evd_history[-1][1])
    fit.wall_s = time.perf_counter() - t0
    fit.reward = fit.predict(world)
    return fit
