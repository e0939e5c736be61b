"""Counterfactual candidates: perturbations of an expert path sharing its start and goal (reference §5.1).

Two generators, both parametrised by **arc length** (so paths that turn back, where x is not
monotone and the reference's ``y(x)`` spline raises, work the same):

- :func:`paper_counterfactuals` — the paper's: ``num_control = 3`` control points equally spaced
  in arc length, each pushed along the path's left normal by ``side · N(1 m, 0.5 m)`` with the side
  alternating between candidates (half left, half right), then a cubic interpolating spline in arc
  length through start, the control points and goal; with ``offset_per_m = k`` the offset of a control
  point at arc length s is drawn around k·s instead, so the candidate stays in the camera's cone;
- :func:`reference_counterfactuals` — the authors' code: magnitudes in ``num/2`` uniform bands
  ``linspace(0, ε, num/2 + 1)`` (ε = 2.5 m), one left and one right path per band, 2 control points
  at pose indices ``linspace(0, T, 4)[1:−1]``, the same spline fit (fixing the reference's left-path
  index mix-up and its failure on non-monotone x), kept only when the symmetric Hausdorff distance
  to the expert is < ε, redrawn until ``num`` are accepted.

Every candidate is resampled to ``num_points`` points equally spaced in its own arc length; its
first and last points are exactly the expert's. Randomness comes from the ``rng`` passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import make_interp_spline

from creste_lab.polyline import arc_length_m, hausdorff_m
from creste_lab.reward.config import CounterfactualConfig

__all__ = ["CandidateSet", "paper_counterfactuals", "reference_counterfactuals", "generate_counterfactuals", "resample_n",
           "lateral_detour"]


@dataclass(frozen=True)
class CandidateSet:
    """An expert path and counterfactual candidates sharing its start and goal (ego frame, metres)."""

    expert_xy: np.ndarray
    """(T, 2) the expert path."""
    candidates: np.ndarray
    """(N, P, 2) candidate paths, ``candidates[:, 0] == expert_xy[0]`` and ``[:, -1] == expert_xy[-1]``."""
    method: str
    """``"paper"`` or ``"reference"``."""

    def __post_init__(self) -> None:
        e, c = np.asarray(self.expert_xy), np.asarray(self.candidates)
        if e.ndim != 2 or e.shape[1] != 2 or c.ndim != 3 or c.shape[2] != 2:
            raise ValueError(f"CandidateSet: expected expert (T, 2) and candidates (N, P, 2), got {e.shape}, {c.shape}")


def resample_n(xy: np.ndarray, n: int) -> np.ndarray:
    """(n, 2) points equally spaced in arc length along a polyline (end points kept exactly)."""
    xy = np.asarray(xy, dtype=np.float64)
    s = arc_length_m(xy)
    if s[-1] <= 0:
        return np.repeat(xy[:1], n, axis=0)
    t = np.linspace(0.0, s[-1], n)
    out = np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], -1)
    out[0], out[-1] = xy[0], xy[-1]
    return out


def lateral_detour(path_xy: np.ndarray, offset_m: float = 2.5, *, leave_after_m: float = 1.0) -> np.ndarray:
    """The detour a person draws beside a path: its first ``leave_after_m``, then out to ``offset_m`` to its left
    (negative: right) along a half sine in arc length, back onto it by its end.

    Each point moves along the path's left normal, so the detour has the path's point count and end points. The
    own-data test and ``benchmarks/own_data_labels.py`` label it as a person would.

    Args:
        path_xy: (T, 2) the path, T ≥ 2, metres.
        offset_m: the largest lateral offset (at the middle of the part after ``leave_after_m``).
        leave_after_m: arc length kept on the path first.

    Returns:
        (T, 2) float64.

    Raises:
        ValueError: on a path that is not (T ≥ 2, 2) or a negative ``leave_after_m``.

    Example:
        >>> d = lateral_detour(np.c_[np.linspace(0.0, 5.0, 11), np.zeros(11)], 2.0)
        >>> d[:3, 1].tolist(), round(float(d[:, 1].max()), 3), d[-1].tolist()
        ([0.0, 0.0, 0.0], 2.0, [5.0, 0.0])
    """
    xy = np.asarray(path_xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
        raise ValueError(f"lateral_detour: path_xy must be (T >= 2, 2), got {xy.shape}")
    if not leave_after_m >= 0:
        raise ValueError(f"lateral_detour: leave_after_m must be >= 0, got {leave_after_m}")
    s = arc_length_m(xy)
    side = np.stack([-np.gradient(xy[:, 1]), np.gradient(xy[:, 0])], 1)
    side /= np.linalg.norm(side, axis=1, keepdims=True).clip(1e-9)
    frac = np.clip((s - leave_after_m) / max(s[-1] - leave_after_m, 1e-9), 0, 1)
    bump = np.where(frac < 1, offset_m * np.sin(np.pi * frac), 0.0)  # exactly back on the path at its end
    return xy + bump[:, None] * side


def _prepare(expert_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xy = np.asarray(expert_xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2 or not np.all(np.isfinite(xy)):
        raise ValueError(f"counterfactuals: expert path must be a finite (T >= 2, 2) array, got {xy.shape}")
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-9])
    xy = xy[keep]
    s = arc_length_m(xy)
    if len(xy) < 2 or s[-1] < 0.05:
        raise ValueError(f"counterfactuals: expert path is too short ({s[-1]:.3f} m) to perturb")
    return xy, s


def _frame_at(xy: np.ndarray, s: np.ndarray, s_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit left normals of the path at arc lengths ``s_q``."""
    p = np.stack([np.interp(s_q, s, xy[:, 0]), np.interp(s_q, s, xy[:, 1])], -1)
    h = max(1e-3, 0.05 * s[-1])
    a = np.stack([np.interp(s_q - h, s, xy[:, 0]), np.interp(s_q - h, s, xy[:, 1])], -1)
    b = np.stack([np.interp(s_q + h, s, xy[:, 0]), np.interp(s_q + h, s, xy[:, 1])], -1)
    t = b - a
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    return p, np.stack([-t[:, 1], t[:, 0]], -1)  # left of the direction of travel (ego +y for forward)


def _fit(xy: np.ndarray, s: np.ndarray, s_ctrl: np.ndarray, ctrl: np.ndarray, n_points: int) -> np.ndarray:
    """Cubic interpolating spline in arc length through start, control points and goal, resampled."""
    u = np.concatenate([[0.0], s_ctrl, [s[-1]]])
    pts = np.concatenate([xy[:1], ctrl, xy[-1:]])
    k = min(3, len(u) - 1)
    spl = make_interp_spline(u, pts, k=k)
    dense = spl(np.linspace(0.0, s[-1], max(4 * n_points, 200)))
    dense[0], dense[-1] = xy[0], xy[-1]
    return resample_n(dense, n_points)


def paper_counterfactuals(expert_xy: np.ndarray, rng: np.random.Generator, cfg: CounterfactualConfig | None = None) -> CandidateSet:
    """The paper's candidates: ``num_control`` points pushed by ``side · N(1, 0.5)`` m, spline through them.

    Args:
        expert_xy: (T, 2) expert path, metres.
        rng: randomness (consumed).
        cfg: ``num``, ``num_control``, ``offset_mean_m``, ``offset_std_m``, ``num_points``.

    Returns:
        A :class:`CandidateSet` of ``cfg.num`` candidates (even indices left, odd right).

    Raises:
        ValueError: on a malformed or degenerate (< 5 cm) expert path.
    """
    cfg = cfg or CounterfactualConfig()
    xy, s = _prepare(expert_xy)
    s_ctrl = s[-1] * np.arange(1, cfg.num_control + 1) / (cfg.num_control + 1)
    p, nrm = _frame_at(xy, s, s_ctrl)
    out = []
    if cfg.offset_per_m is None:
        mean, std = np.full(cfg.num_control, cfg.offset_mean_m), np.full(cfg.num_control, cfg.offset_std_m)
    else:
        if not cfg.offset_per_m > 0:
            raise ValueError(f"CounterfactualConfig.offset_per_m must be > 0 or None, got {cfg.offset_per_m}")
        mean = cfg.offset_per_m * s_ctrl
        std = mean * (cfg.offset_std_m / cfg.offset_mean_m if cfg.offset_mean_m > 0 else 0.5)
    for i in range(cfg.num):
        side = 1.0 if i % 2 == 0 else -1.0
        d = side * rng.normal(mean, std)
        out.append(_fit(xy, s, s_ctrl, p + d[:, None] * nrm, cfg.num_points))
    return CandidateSet(xy, np.stack(out), "paper")


def reference_counterfactuals(
    expert_xy: np.ndarray, rng: np.random.Generator, cfg: CounterfactualConfig | None = None, *, max_draws: int = 200
) -> CandidateSet:
    """The reference code's candidates (banded uniform offsets of 2 control points, Hausdorff < ε).

    Args:
        expert_xy: (T, 2) expert path, metres.
        rng: randomness (consumed).
        cfg: ``num`` (even), ``epsilon_m``, ``num_points``.
        max_draws: give up after this many rejected draws per candidate.

    Returns:
        A :class:`CandidateSet` ordered band by band, left then right.

    Raises:
        ValueError: on a degenerate expert path or when a band yields no accepted path.
    """
    cfg = cfg or CounterfactualConfig(method="reference")
    xy, s = _prepare(expert_xy)
    T = len(xy)
    idx = np.linspace(0, T - 1, 2 + 2)[1:-1]
    s_ctrl = np.interp(idx, np.arange(T), s)
    # Heading from pose idx to idx + 1, as the reference.
    i0 = np.clip(np.floor(idx).astype(int), 0, T - 2)
    tan = xy[i0 + 1] - xy[i0]
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    nrm = np.stack([-tan[:, 1], tan[:, 0]], -1)
    p = np.stack([np.interp(s_ctrl, s, xy[:, 0]), np.interp(s_ctrl, s, xy[:, 1])], -1)
    bands = np.linspace(0.0, cfg.epsilon_m, cfg.num // 2 + 1)
    out = []
    for k in range(cfg.num // 2):
        for side in (1.0, -1.0):
            for _ in range(max_draws):
                d = side * rng.uniform(bands[k], bands[k + 1], size=2)
                cand = _fit(xy, s, s_ctrl, p + d[:, None] * nrm, cfg.num_points)
                if hausdorff_m(cand, xy, resolution_m=0.05) < cfg.epsilon_m:
                    out.append(cand)
                    break
            else:
                raise ValueError(f"reference_counterfactuals: no path within ε = {cfg.epsilon_m} m in band {k}")
    return CandidateSet(xy, np.stack(out), "reference")


def generate_counterfactuals(expert_xy: np.ndarray, rng: np.random.Generator, cfg: CounterfactualConfig) -> CandidateSet:
    """Dispatch on ``cfg.method`` (``"paper"`` or ``"reference"``).

    Raises:
        ValueError: on an unknown method (the message lists the valid ones).
    """
    if cfg.method == "paper":
        return paper_counterfactuals(expert_xy, rng, cfg)
    if cfg.method == "reference":
        return reference_counterfactuals(expert_xy, rng, cfg)
    raise ValueError(f"unknown counterfactual method {cfg.method!r}; valid: 'paper', 'reference'")
