"""Configuration of reward learning: the reward grid, the MS-FCN widths, IRL and counterfactual settings.

Every constant of the reward stage lives in exactly one frozen dataclass field here, with its
source (paper or reference code, reference §4–§5). :func:`get_reward_preset` gives each pipeline preset's
(``paper``, ``lab``) reward settings, written in :mod:`creste_lab.presets`; :func:`reward_grid` is the single
derivation of the reward/IRL grid from a preset's BEV grid.

Example:
    >>> from creste_lab.config import get_preset
    >>> spec = reward_grid(get_preset("paper").bev)
    >>> spec.pool, spec.grid.shape, spec.grid.resolution_m
    (2, (64, 128), 0.2)
    >>> spec = reward_grid(get_preset("lab").bev)
    >>> spec.pool, spec.grid.shape, spec.grid.resolution_m
    (1, (64, 128), 0.2)
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from creste_lab.config import BevConfig, fast_mode
from creste_lab.geometry import BevGrid

if TYPE_CHECKING:
    from creste_lab.presets import PresetConfig

__all__ = [
    "REWARD_RESOLUTION_M",
    "RewardGridSpec",
    "reward_grid",
    "MsfcnConfig",
    "IrlConfig",
    "DemoConfig",
    "CounterfactualConfig",
    "AnnotatorConfig",
    "ActiveConfig",
    "RewardConfig",
    "DistillConfig",
    "Y_BEV_GROUPS",
    "y_bev_channels",
    "get_reward_preset",
]

REWARD_RESOLUTION_M = 0.2
"""Cell size of the reward grid, metres: the reference's 256 × 0.1 m BEV max-pooled by 2 (§4.1)."""


@dataclass(frozen=True)
class RewardGridSpec:
    """How the reward grid is cut out of a preset's BEV grid (pool, then keep the forward half)."""

    bev: BevGrid
    """The preset's full ego BEV grid (robot at the centre)."""
    pool: int
    """Max-pool factor applied to the BEV (2 for ``paper``: 0.1 m → 0.2 m; 1 for ``lab``)."""
    pooled: BevGrid
    """The BEV after pooling (128×128 @ 0.2 m for both presets)."""
    grid: BevGrid
    """The reward grid: rows ``[0, pooled.rows // 2)`` of :attr:`pooled`, the forward half (64×128 @ 0.2 m)."""
    fov_deg: float
    """Opening angle of the training FOV mask (reference §4.6: 70°)."""
    fov_near_m: float
    """Near edge of the FOV trapezoid, metres."""
    fov_far_m: float
    """Far edge of the FOV trapezoid, metres."""

    def fov_mask(self) -> np.ndarray:
        """(H, W) bool FOV trapezoid on the reward grid (the reference's dataset mask, §4.6)."""
        return self.grid.fov_mask(self.fov_deg, self.fov_near_m, self.fov_far_m)


def reward_grid(bev: BevConfig) -> RewardGridSpec:
    """Derive the reward/IRL grid from a BEV config: pool to 0.2 m cells, keep the forward half.

    The reference max-pools its 256² @ 0.1 m BEV by 2 to 128² @ 0.2 m and keeps rows 0..63, i.e.
    the 12.8 m in front of the robot, 25.6 m wide (reference §4.1). The pool factor here is
    ``round(0.2 / resolution)``, so ``paper`` (256² @ 0.1 m) pools by 2 exactly as the reference and
    ``lab`` (128² @ 0.2 m) does not pool at all: both presets share the paper's 64×128 @ 0.2 m reward
    grid, so rewards, trajectories and counterfactuals are interchangeable between them. A BEV finer
    or coarser than 0.2 m pools by the nearest integer factor (at least 1).

    Args:
        bev: the preset's BEV config.

    Returns:
        The :class:`RewardGridSpec`.

    Raises:
        ValueError: if the pool factor does not divide the BEV or the pooled grid has an odd row count.
    """
    full = bev.grid
    pool = max(1, round(REWARD_RESOLUTION_M / full.resolution_m))
    if full.rows % pool or full.cols % pool:
        raise ValueError(f"reward_grid: pool factor {pool} does not divide the {full.rows}x{full.cols} BEV")
    pooled = full.pooled(pool)
    if pooled.rows % 2:
        raise ValueError(f"reward_grid: pooled BEV has an odd number of rows ({pooled.rows}); no forward half")
    return RewardGridSpec(
        bev=full, pool=pool, pooled=pooled, grid=pooled.forward_half(),
        fov_deg=bev.fov_deg, fov_near_m=0.0, fov_far_m=bev.fov_far_m,
    )


@dataclass(frozen=True)
class MsfcnConfig:
    """Widths and layers of the multi-scale FCN reward r_φ (paper table; reference §4.2; the defaults depart from
    the reference's BatchNorm + ReLU reward, see :attr:`norm`)."""

    prepool: tuple[int, int] = (64, 32)
    """Output channels of the two prepool ConvLayers (k5, then k3)."""
    skip: tuple[int, int] = (32, 16)
    """Output channels of the skip branch (k3, then k1)."""
    trunk: tuple[int, int] = (32, 32)
    """Output channels of the pooled trunk (k3, then k1), at half resolution."""
    output: str = "linear"
    """Output head: ``"linear"`` (signed reward, the default) or ``"relu"`` (the reference: r ≥ 0; with BatchNorm
    it is BN + ReLU on the reward itself, which zeroes a quarter to a half of the cells)."""
    norm: str = "none"
    """Normalisation after each convolution: ``"batch"`` (reference BatchNorm), ``"group"`` (GroupNorm,
    batch-independent) or ``"none"`` (convolutions with a bias). With ``"group"``/``"none"`` the output
    head is a plain 1×1 convolution with a bias (no normalisation of the reward itself). Default ``"none"``:
    on held-out areas the reference's BatchNorm + ReLU network ranked paving above road less often than
    chance (``docs/reward.md``); ``MsfcnConfig(norm="batch", output="relu")`` is the reference."""
    kernels: str = "paper"
    """Convolution kernels: ``"paper"`` (5 and 3 in the prepool, 3 in the skip branch and trunk) or ``"1x1"`` (every
    convolution 1×1, the layout kept; the pooled trunk still mixes a ≈ 4×4 neighbourhood). Recorded in checkpoints;
    checkpoints written before the field existed load as ``"paper"``."""

    def __post_init__(self) -> None:
        for name in ("prepool", "skip", "trunk"):
            v = getattr(self, name)
            if len(v) != 2 or min(v) < 1:
                raise ValueError(f"MsfcnConfig.{name} must be two positive widths, got {v}")
        if self.output not in ("relu", "linear"):
            raise ValueError(f"MsfcnConfig.output must be 'relu' or 'linear', got {self.output!r}")
        if self.norm not in ("batch", "group", "none"):
            raise ValueError(f"MsfcnConfig.norm must be 'batch', 'group' or 'none', got {self.norm!r}")
        if self.kernels not in ("paper", "1x1"):
            raise ValueError(f"MsfcnConfig.kernels must be 'paper' or '1x1', got {self.kernels!r}")


@dataclass(frozen=True)
class IrlConfig:
    """Counterfactual MaxEnt IRL: the MDP, the loss weights and the optimiser (reference §4.3–§4.7)."""

    discount: float = 0.99
    """γ of soft value iteration (reference ``qvalue_cfg.discount``)."""
    slip: float = 0.2
    """Slip to each ±45° neighbour, total (reference 0.8 / 0.1 / 0.1)."""
    temperature: float = 1.0
    """Soft-max temperature of VI (reference 1)."""
    goal_bonus: float = 3.0
    """Extra reward per step (reward units) of sitting in the absorbing goal: goal value
    ``(max r + T·log 8 + goal_bonus) / (1 − γ)``. With 0 the goal is only as good as wandering forever
    on the best cell, so on a uniform sidewalk the soft policy feels no pull (oracle reward, 16 windows:
    20 % of the mass reaches the goal in 50 moves; with 1 or 3, 100 %; visitation overlap with the
    expert 0.18 → 0.31 → 0.35)."""
    vi_iters: int = 100
    """Cap on soft-VI backups (the goal is ≤ 127 moves away on 64×128; the reference iterates to 1e-3)."""
    vi_tol: float | None = 1e-3
    """Early-stop residual of VI (reward units), checked every 10 backups."""
    horizon: int = 50
    """Visitation horizon T (reference ``action_horizon``)."""
    alpha: float = 0.0
    """Weight of the counterfactual visitation in the negative term (0 = MaxEnt; 0.5 in Phase III)."""
    maxent_weight: float = 1.0
    """Weight of the visitation term (reference ``maxent_weight``)."""
    cf_rank_weight: float = 0.0
    """Weight of the per-trajectory counterfactual ranking term
    (:func:`~creste_lab.reward.irl.counterfactual_ranking_loss`) where rejected candidates are given; 0 = off
    (the paper: counterfactuals enter only through ρ_S and α)."""
    cf_rank_temperature: float = 0.1
    """τ of the ranking term, reward per expert cell."""
    cf_rank_between_weight: float = 0.0
    """Weight of the ranking term's pairs of rejected candidates of different severity
    (:attr:`ActiveConfig.reason_levels`); 0 = off."""
    cf_rank_between_push: str = "both"
    """``"both"``: a between pair raises the better candidate as it lowers the worse; ``"worse"``: it only lowers
    the worse, the cells it shares with the better one included; ``"exclusive"``: it only lowers the cells the
    worse one crosses alone (see :func:`~creste_lab.reward.irl.counterfactual_ranking_loss`). Measured on
    held-out windows (seed 1, ``docs/experiments/2026-12-17-ranking-term.md``): "worse" lowers the paving every
    candidate starts on and ranks cells 0.438 against 0.933 for "both"; kept for the comparison."""
    cf_rank_between_raise: float = 0.0
    """β ∈ [0, 1] of ``cf_rank_between_push="exclusive"``: the weight with which a between pair raises the cells
    only the better candidate crosses (0: not at all; 1: as "both" does). Measured at β = 0.5 on 3 seeds
    (``docs/reward.md`` §3.1): grass priced higher (premium 0.35 against 0.27) and held-out interventions level with
    "both" (43 against 43), with 3.8 points less counterfactual ranking; kept for the comparison."""
    cf_rank_margin: float = 0.0
    """μ of the ranking term's expert pairs, reward per expert cell: a rejected candidate of severity ℓ must lose
    to the expert by μ·ℓ before its pair stops pushing (0 = plain Bradley–Terry)."""
    cf_rank_shift: bool = False
    """Rank returns of the reward shifted to max 0 over the FOV (what VI and the planner see: a longer candidate
    costs more) instead of the raw reward."""
    cf_rank_per_cell: bool = False
    """Rank each trajectory by its mean reward per cell (the expert over its own cells, a candidate over its own)
    instead of returns per expert cell: length-neutral, as the held-out ranking metrics score, so a pair is
    decided by what a candidate crosses, not by how long it is."""
    grad_penalty_weight: float = 1.0
    """α_reg of the two-sided gradient penalty (paper 1.0; reference configs 0.01 or 1e−4)."""
    smooth_weight: float = 4.0
    """Weight of the reward smoothness penalty (paper 4.0; absent in the reference code)."""
    use_fov_mask: bool = True
    """Mask rewards and visitations by the FOV trapezoid (the reference's counterfactual config)."""
    visitation: str = "distribution"
    """How the loss compares visitations: ``"distribution"`` (the reference: ρ_E and ρ_π each normalised to
    sum 1, the reward shifted to max 0 before VI) or ``"counts"`` (Ziebart's expected visit counts, the
    reward used as it is, so its level — the price of every step — is learned from the path lengths)."""
    fov_walls: bool = False
    """Cells outside the FOV are worth the worst in-FOV reward − 1 in value iteration (unknown ground is
    avoided rather than exploited; the loss never constrains the reward there)."""
    lr: float = 5e-4
    """Learning rate (reference Adam 5e−4)."""
    weight_decay: float = 1e-4
    """AdamW weight decay (0 gives Adam)."""
    lr_gamma: float = 0.96
    """Exponential LR decay per epoch; it is actually stepped here (the reference never steps it)."""
    epochs: int = 25
    """Training epochs (paper: 25 for Phase I, 50 for Phase III)."""
    batch_size: int = 8
    """Samples per step (reference 10)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.discount < 1.0:
            raise ValueError(f"IrlConfig.discount must be in (0, 1), got {self.discount}")
        if self.visitation not in ("distribution", "counts"):
            raise ValueError(f"IrlConfig.visitation must be 'distribution' or 'counts', got {self.visitation!r}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"IrlConfig.alpha must be in [0, 1], got {self.alpha}")
        if self.vi_iters < 1 or self.horizon < 1 or self.epochs < 0 or self.batch_size < 1:
            raise ValueError("IrlConfig: vi_iters, horizon and batch_size must be >= 1 and epochs >= 0")
        if self.cf_rank_between_push not in ("both", "worse", "exclusive"):
            raise ValueError("IrlConfig.cf_rank_between_push must be 'both', 'worse' or 'exclusive', "
                             f"got {self.cf_rank_between_push!r}")  # fmt: skip
        if not 0.0 <= self.cf_rank_between_raise <= 1.0:
            raise ValueError(f"IrlConfig.cf_rank_between_raise must be in [0, 1], got {self.cf_rank_between_raise}")
        if self.cf_rank_between_raise > 0 and self.cf_rank_between_push != "exclusive":
            raise ValueError("IrlConfig.cf_rank_between_raise applies to cf_rank_between_push='exclusive' only, "
                             f"got {self.cf_rank_between_push!r}")  # fmt: skip
        if self.cf_rank_per_cell and self.cf_rank_between_push == "exclusive":
            raise ValueError("IrlConfig.cf_rank_per_cell cannot be combined with cf_rank_between_push='exclusive'")
        if not self.cf_rank_temperature > 0:
            raise ValueError(f"IrlConfig.cf_rank_temperature must be > 0, got {self.cf_rank_temperature}")
        for name in ("maxent_weight", "cf_rank_weight", "cf_rank_between_weight", "cf_rank_margin", "grad_penalty_weight", "smooth_weight", "lr", "weight_decay"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"IrlConfig.{name} must be >= 0, got {getattr(self, name)}")


Y_BEV_GROUPS: tuple[str, ...] = ("static", "dynamic", "elevation", "semantic")
"""Channel groups of the encoder's ``y_bev`` (an export's contract names every channel; ``elevation_min_m`` and
``elevation_height_m`` are the ``elevation`` group)."""


def y_bev_channels(names: list[str], groups: tuple[str, ...]) -> tuple[int, ...]:
    """Indices of the ``y_bev`` channels (named as in an encoder export's contract) that belong to ``groups``.

    Example:
        >>> y_bev_channels(["static", "static", "dynamic", "elevation_min_m", "elevation_height_m", "semantic"],
        ...                ("semantic", "elevation"))
        (3, 4, 5)

    Raises:
        ValueError: a group has no channel in ``names``.
    """
    group_of = [n.split("_")[0] for n in names]
    missing = [g for g in groups if g not in group_of]
    if missing:
        raise ValueError(f"y_bev_channels: the encoder's y_bev has no {missing} channels (it has {sorted(set(group_of))})")
    return tuple(i for i, g in enumerate(group_of) if g in groups)


@dataclass(frozen=True)
class DistillConfig:
    """Reward distillation (:mod:`~creste_lab.reward.distill`): regress a reward on one input onto a teacher reward
    on another, cell by cell over the FOV."""

    epochs: int = 4
    """Passes over the windows (4 take about 3.5 min for 3,000 lab windows on one core)."""
    lr: float = 1e-3
    """AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    lr_gamma: float = 0.8
    """Exponential LR decay per epoch."""
    batch_size: int = 8
    """Windows per step."""
    input_groups: tuple[str, ...] | None = None
    """The student reads only the input channels of these groups of the encoder's ``y_bev`` (``static``, ``dynamic``,
    ``elevation``, ``semantic``; the export's contract names each channel); None: every channel."""
    frame_norm: bool = False
    """The student standardises each channel it reads per frame over the FOV cells
    (:class:`~creste_lab.reward.msfcn.InputAdapter`)."""

    def __post_init__(self) -> None:
        if self.input_groups is not None:
            object.__setattr__(self, "input_groups", tuple(self.input_groups))
            bad = set(self.input_groups) - set(Y_BEV_GROUPS)
            if bad or not self.input_groups:
                raise ValueError(f"DistillConfig.input_groups must be a non-empty subset of {Y_BEV_GROUPS}, got {self.input_groups}")
        if self.epochs < 0 or self.batch_size < 1 or not self.lr > 0 or self.weight_decay < 0 or not 0 < self.lr_gamma <= 1:
            raise ValueError(f"DistillConfig: need epochs >= 0, batch_size >= 1, lr > 0, weight_decay >= 0 and "
                             f"lr_gamma in (0, 1], got {self}")  # fmt: skip


@dataclass(frozen=True)
class DemoConfig:
    """Expert demonstrations from the embedded world (reference §1.4–§1.5)."""

    horizon_poses: int = 50
    """Poses per window (5 s at 10 Hz)."""
    stride_poses: int = 10
    """Frames between window starts (the reference's ``--overlap 10``, really a stride)."""
    min_distance_m: float = 1.0
    """Reject windows whose start-to-end displacement is shorter (reference ``--min_distance 1.0``)."""
    min_deviation_m: float = 0.0
    """Drop windows whose Hausdorff distance to the straight chord is below this (reference default 0)."""
    routes_per_area: int = 6
    """Expert routes sampled per area."""
    route_length_m: tuple[float, float] = (30.0, 70.0)
    """Expert route length range."""
    speed_mps: float = 1.0
    """Cruise speed of the expert drive."""
    rate_hz: float = 10.0
    """Pose rate."""


@dataclass(frozen=True)
class CounterfactualConfig:
    """Counterfactual candidates (paper and reference variants, reference §5.1)."""

    method: str = "paper"
    """``"paper"`` (3 control points, N(±1 m, 0.5 m), smooth fit) or ``"reference"`` (2 points, banded uniform)."""
    num: int = 10
    """Candidates per sample."""
    num_control: int = 3
    """Control points of the paper variant (the reference variant uses 2)."""
    offset_mean_m: float = 1.0
    """Mean lateral offset of a control point (paper)."""
    offset_std_m: float = 0.5
    """Standard deviation of the lateral offset (paper)."""
    offset_per_m: float | None = None
    """Paper variant: when set, a control point's offset is ``side · N(k·s, k·s·std/mean)`` with k this value
    and s its arc length from the start (metres), in place of ``N(offset_mean_m, offset_std_m)``: candidates
    depart gradually and stay in the camera's cone (with k = 0.4, inside a 70° field of view for a straight
    expert), instead of leaving it beside the robot where the reward is never trained. None: the paper's."""
    epsilon_m: float = 2.5
    """Reference variant: largest offset and the Hausdorff acceptance threshold."""
    num_points: int = 50
    """Points per candidate (as many as expert poses)."""


@dataclass(frozen=True)
class AnnotatorConfig:
    """The simulated operator that labels candidates from the embedded world's hidden cost."""

    cost_ratio: float = 1.3
    """A candidate is bad when its true cost exceeds this × the expert's."""
    sample_spacing_m: float = 0.05
    """Spacing at which a candidate is checked against the raster."""
    offpath_run_m: float = 0.0
    """A candidate that stays longer than this on grass or dirt at a stretch, with paving within
    ``paved_near_m`` of the stretch's middle, is also rejected as ``"offpath"``: the closed-loop operator's
    grass rule (it takes over after 5 s on grass beside paving, 5 m at the 1 m/s cruise speed), so the labels
    say what the operator would do. 0 = off (only ``"costly"`` prices a grass cut; the default and the ``paper``
    preset); the ``lab`` preset uses 5."""
    paved_near_m: float = 3.0
    """Radius of the paving check of ``offpath_run_m``, metres."""


@dataclass(frozen=True)
class ActiveConfig:
    """The active-learning loop (paper Phases I–III, reference §4.7)."""

    rounds: int = 1
    """Phase II + III repetitions."""
    select_hausdorff_m: float = 1.0
    """Phase II selects samples whose policy rollout is farther than this from the expert."""
    max_selected: int = 64
    """At most this many samples annotated per round (farthest first)."""
    phase3_alpha: float = 0.5
    """α of Phase III (reference CF config)."""
    policy_candidates: bool = False
    """Phase II also gives the operator the current policy's own planned path of each selected window
    (:func:`~creste_lab.reward.active.annotate_policy_paths`), besides the perturbations of the expert's."""
    phase1_epochs: int = 25
    """Paper: 25 epochs warm start."""
    phase3_epochs: int = 50
    """Paper: 50 epochs retraining from scratch."""
    phase3_init: str = "scratch"
    """``"scratch"``: Phase III retrains a fresh network (paper); ``"warm"``: it continues from the loop's
    current reward (Phase I in round 0), keeping what the demonstrations taught."""
    phase3_grad_penalty_weight: float | None = None
    """α_reg of Phase III (:attr:`IrlConfig.grad_penalty_weight` for the retraining with counterfactuals); ``None``:
    the same as Phase I's. The penalty pulls every cell's sensitivity to its inputs towards 1, a prior that stands in
    for data where the demonstrations say nothing; where the operator's labels order the classes, a weaker one lets
    them (``docs/reward.md`` §3.2)."""
    reason_weights: tuple[tuple[str, float], ...] = ()
    """Weight of a rejected counterfactual per rejection reason, e.g. ``(("costly", 0.25),)``; empty = every
    rejected trajectory weighs 1, as the reference (:func:`~creste_lab.reward.active.counterfactual_visits`)."""
    reason_levels: tuple[tuple[str, int], ...] = (("costly", 1), ("offpath", 2), ("road", 2), ("lethal", 2))
    """Severity of a rejection per reason, for the ranking term's between-candidate pairs
    (``IrlConfig.cf_rank_between_weight``): a trajectory's level is the largest among its reasons
    (1 for a reason not listed or none)."""
    cf_expert_margin_cells: int | None = None
    """Leave out of ρ_S the cells within this many cells of the expert's path (0: its own cells; None: keep
    them, as the reference). A candidate branches off the expert, so its raster shares the expert's first
    cells: counted as rejected, they push the expert's own paving down."""

    def __post_init__(self) -> None:
        if self.phase3_init not in ("scratch", "warm"):
            raise ValueError(f"ActiveConfig.phase3_init must be 'scratch' or 'warm', got {self.phase3_init!r}")
        if self.phase3_grad_penalty_weight is not None and not self.phase3_grad_penalty_weight >= 0:
            raise ValueError(f"ActiveConfig.phase3_grad_penalty_weight must be None or >= 0, "
                             f"got {self.phase3_grad_penalty_weight}")


@dataclass(frozen=True)
class RewardConfig:
    """Everything reward learning needs for one pipeline preset."""

    preset: str = "paper"
    """Pipeline preset name (:data:`creste_lab.presets.PRESET_NAMES`)."""
    msfcn: MsfcnConfig = field(default_factory=MsfcnConfig)
    irl: IrlConfig = field(default_factory=IrlConfig)
    demos: DemoConfig = field(default_factory=DemoConfig)
    counterfactuals: CounterfactualConfig = field(default_factory=CounterfactualConfig)
    annotator: AnnotatorConfig = field(default_factory=AnnotatorConfig)
    active: ActiveConfig = field(default_factory=ActiveConfig)

    def to_dict(self) -> dict:
        """JSON-serialisable dict of every field."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> RewardConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        sub = {"msfcn": MsfcnConfig, "irl": IrlConfig, "demos": DemoConfig,
               "counterfactuals": CounterfactualConfig, "annotator": AnnotatorConfig, "active": ActiveConfig}  # fmt: skip
        kwargs: dict = {}
        for key, value in d.items():
            if key == "preset":
                kwargs[key] = value
            elif key in sub:
                names = {f.name for f in dataclasses.fields(sub[key])}
                unknown = set(value) - names
                if unknown:
                    raise ValueError(f"RewardConfig.{key}: unknown fields {sorted(unknown)}")
                kwargs[key] = sub[key](**{k: _tuples(v) for k, v in value.items()})
            else:
                raise ValueError(f"RewardConfig: unknown section {key!r}")
        return cls(**kwargs)

    def for_encoder_inputs(self) -> RewardConfig:
        """The same config for a reward on the encoder's ``y_bev`` (or any input but the ground-truth classes).

        Two Phase III settings change:

        - Phase I's gradient-penalty weight is kept. ``active.phase3_grad_penalty_weight`` was chosen on
          ground-truth one-hot classes; on the encoder's continuous features it is unmeasured, and there a person's
          drawn detours moved the reward less with the lab preset's 0.01 (``tests/test_own_data.py``).
        - The ranking term compares mean rewards per cell (``irl.cf_rank_per_cell``). Returns per expert cell let a
          longer rejected candidate be ordered below the expert by lowering the whole map, which leaves the cells it
          crosses as they were. On a person's four drawn detours of the bundled sequence, over four training seeds
          and two encoders, the labels then moved the detour's standardised reward against the expert's by
          −0.31 to +3.19 (two seeds of eight the wrong way). Per cell the move is +0.12 to +4.13, mean 2.29
          against 1.12 (``docs/reward.md`` §3.3)."""
        return dataclasses.replace(
            self,
            irl=dataclasses.replace(self.irl, cf_rank_per_cell=True),
            active=dataclasses.replace(self.active, phase3_grad_penalty_weight=None),
        )

    def quick(self) -> RewardConfig:
        """The same config with the quick settings used under ``CRESTE_LAB_FAST=1`` (tests, notebooks)."""
        return dataclasses.replace(
            self,
            irl=dataclasses.replace(self.irl, epochs=min(self.irl.epochs, 3)),
            demos=dataclasses.replace(self.demos, routes_per_area=1),
            active=dataclasses.replace(self.active, phase1_epochs=min(self.active.phase1_epochs, 3),
                                       phase3_epochs=min(self.active.phase3_epochs, 3), max_selected=16),
        )


def _tuples(v: object) -> object:
    """JSON lists back to (nested) tuples."""
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def get_reward_preset(name: str | PresetConfig, *, quick: bool | None = None) -> RewardConfig:
    """Reward settings of a preset (its name or a :class:`~creste_lab.presets.PresetConfig`): the ``reward`` branch of
    :func:`creste_lab.presets.preset_config`; ``quick=None`` follows :func:`creste_lab.config.fast_mode`.

    Raises:
        ValueError: on an unknown preset (the message lists the valid names).
    """
    from creste_lab.presets import preset_config

    cfg = preset_config(name).reward
    if quick is None:
        quick = fast_mode()
    return cfg.quick() if quick else cfg
