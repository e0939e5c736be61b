"""Tests for the grid MDP: soft value iteration and state visitation (fast kernels vs loop references).

Kinds of test: smoke, shapes, exceptions, known values (corridor, uniform reward,
deterministic goal reaching), invariants (π sums to 1, shift invariance, mass conservation, with
hypothesis), gradcheck, fast-vs-reference agreement, and the MaxEnt gradient identities that tie
value iteration and visitation together.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from creste_lab.reward.mdp import (
    ACTION_DELTAS,
    ACTION_NAMES,
    ACTION_STEP_LENGTHS,
    NUM_ACTIONS,
    SoftPolicy,
    Visitation,
    cells_to_distribution,
    cells_to_mask,
    greedy_path,
    soft_value_iteration,
    soft_value_iteration_reference,
    state_visitation,
    state_visitation_reference,
    transition_kernel,
)

F64 = torch.float64
HYP = settings(max_examples=15, deadline=None)


def _reward(B: int, H: int, W: int, seed: int = 0, dtype: torch.dtype = F64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, H, W, generator=g, dtype=dtype)


def _corridor(H: int = 7, W: int = 16, row: int = 3, lethal: float = -50.0) -> torch.Tensor:
    """A cheap straight row (reward 0) through lethal terrain."""
    r = torch.full((1, H, W), lethal, dtype=F64)
    r[:, row, :] = 0.0
    return r


# --------------------------------------------------------------------------------------------
# Actions and the transition model
# --------------------------------------------------------------------------------------------


class TestActions:
    def test_known_values(self) -> None:
        assert ACTION_NAMES == ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
        assert ACTION_DELTAS[0] == (-1, 0)  # N = row − 1 = forward
        assert ACTION_DELTAS[2] == (0, 1)  # E = col + 1
        assert ACTION_STEP_LENGTHS == pytest.approx([1, math.sqrt(2)] * 4)
        # clockwise: consecutive actions are 45° apart
        for a in range(NUM_ACTIONS):
            (r0, c0), (r1, c1) = ACTION_DELTAS[a], ACTION_DELTAS[(a + 1) % NUM_ACTIONS]
            cos = (r0 * r1 + c0 * c1) / (math.hypot(r0, c0) * math.hypot(r1, c1))
            assert cos == pytest.approx(math.cos(math.pi / 4))

    @pytest.mark.parametrize("slip", [0.0, 0.2, 1.0])
    def test_kernel_rows_are_distributions(self, slip: float) -> None:
        K = transition_kernel(slip, dtype=F64)
        assert K.shape == (NUM_ACTIONS, 1, 3, 3)
        torch.testing.assert_close(K.sum((1, 2, 3)), torch.ones(NUM_ACTIONS, dtype=F64))
        assert float(K[:, 0, 1, 1].abs().max()) == 0.0  # no 'stay' outcome
        for a, (dr, dc) in enumerate(ACTION_DELTAS):
            assert float(K[a, 0, 1 + dr, 1 + dc]) == pytest.approx(1.0 - slip)


class TestHelpers:
    def test_cells_to_mask_and_distribution(self) -> None:
        m = cells_to_mask(torch.tensor([[[0, 0], [2, 3]], [[1, 1], [1, 1]]]), 3, 4)
        assert m.shape == (2, 3, 4) and m.dtype == torch.bool
        assert m[0, 0, 0] and m[0, 2, 3] and int(m[0].sum()) == 2 and int(m[1].sum()) == 1
        d = cells_to_distribution(torch.tensor([[2, 1]]), 3, 4, dtype=F64)
        assert float(d.sum()) == 1.0 and float(d[0, 2, 1]) == 1.0

    @pytest.mark.parametrize("cell", [[-1, 0], [0, 4], [3, 0]])
    def test_cell_outside_map_raises(self, cell: list[int]) -> None:
        with pytest.raises(ValueError, match="outside the 3x4 grid"):
            cells_to_mask(torch.tensor([cell]), 3, 4)
        with pytest.raises(ValueError, match="outside"):
            cells_to_distribution(torch.tensor([cell]), 3, 4)

    def test_float_cells_raise(self) -> None:
        with pytest.raises(ValueError, match="integer"):
            cells_to_mask(torch.tensor([[0.5, 1.0]]), 3, 4)


# --------------------------------------------------------------------------------------------
# Soft value iteration
# --------------------------------------------------------------------------------------------


class TestSoftValueIteration:
    def test_smoke(self) -> None:
        r = _reward(2, 64, 128, dtype=torch.float32)
        goal = cells_to_mask(torch.tensor([[5, 64], [10, 20]]), 64, 128)
        p = soft_value_iteration(r, goal, max_iters=50)
        assert isinstance(p, SoftPolicy) and p.iters == 50
        assert p.V.dtype == torch.float32 and torch.isfinite(p.Q).all()

    @pytest.mark.parametrize("B,H,W", [(1, 1, 1), (1, 2, 3), (3, 5, 4)])
    @pytest.mark.parametrize("dtype", [torch.float32, F64])
    @pytest.mark.parametrize("with_goal", [False, True])
    def test_shapes(self, B: int, H: int, W: int, dtype: torch.dtype, with_goal: bool) -> None:
        r = _reward(B, H, W, dtype=dtype)
        goal = cells_to_mask(torch.zeros(B, 2, dtype=torch.long), H, W) if with_goal else None
        p = soft_value_iteration(r, goal, max_iters=7, tol=None)
        assert p.V.shape == (B, H, W) and p.Q.shape == (B, 8, H, W) and p.log_pi.shape == (B, 8, H, W)
        assert p.residual.shape == (B,) and p.exit_value.shape == (B,) and p.iters == 7
        assert p.V.dtype == dtype and p.log_pi.dtype == dtype
        assert (p.goal_value is not None) == with_goal

    @pytest.mark.parametrize(
        "kw",
        [
            dict(slip=0.2),
            dict(slip=0.0),
            dict(slip=0.5, temperature=0.5),
            dict(slip=0.2, temperature=2.0, discount=0.95),
            dict(slip=0.2, exit_value=0.0, goal_value=3.0),
        ],
    )
    @pytest.mark.parametrize("with_goal", [False, True])
    def test_matches_reference(self, kw: dict, with_goal: bool) -> None:
        """Fast (buffered, no autograd) and loop reference agree to 1e-6 in float64."""
        r = _reward(2, 3, 4, seed=1)
        goal = cells_to_mask(torch.tensor([[0, 3], [2, 1]]), 3, 4) if with_goal else None
        kw = dict(discount=0.9, max_iters=60, tol=1e-5, check_every=7) | kw
        fast = soft_value_iteration(r, goal, **kw)
        ref = soft_value_iteration_reference(r, goal, **kw)
        assert fast.iters == ref.iters
        for name in ("V", "Q", "log_pi", "residual", "exit_value"):
            torch.testing.assert_close(getattr(fast, name), getattr(ref, name), rtol=0, atol=1e-6, msg=name)

    def test_autograd_path_matches_buffered_path(self) -> None:
        r = _reward(2, 6, 5, seed=2)
        goal = cells_to_mask(torch.tensor([[0, 0], [5, 4]]), 6, 5)
        a = soft_value_iteration(r, goal, max_iters=80, tol=1e-4)
        b = soft_value_iteration(r.clone().requires_grad_(), goal, max_iters=80, tol=1e-4)
        assert a.iters == b.iters
        torch.testing.assert_close(a.V, b.V.detach(), rtol=0, atol=1e-10)
        torch.testing.assert_close(a.log_pi, b.log_pi.detach(), rtol=0, atol=1e-10)

    def test_float32_close_to_float64(self) -> None:
        r = _reward(1, 16, 24, seed=3)
        goal = cells_to_mask(torch.tensor([[0, 12]]), 16, 24)
        p64 = soft_value_iteration(r, goal, max_iters=300, tol=None)
        p32 = soft_value_iteration(r.float(), goal, max_iters=300, tol=None)
        torch.testing.assert_close(p32.V.double(), p64.V, rtol=1e-5, atol=1e-3)
        torch.testing.assert_close(p32.pi.double(), p64.pi, rtol=0, atol=1e-4)

    @pytest.mark.parametrize("with_goal", [False, True])
    def test_gradients_match_reference(self, with_goal: bool) -> None:
        """∂(w·V + u·log π)/∂r through autograd: fast and reference agree in float64."""
        r = _reward(1, 3, 3, seed=4)
        goal = cells_to_mask(torch.tensor([[0, 2]]), 3, 3) if with_goal else None
        g = torch.Generator().manual_seed(5)
        w = torch.randn(1, 3, 3, generator=g, dtype=F64)
        u = torch.randn(1, 8, 3, 3, generator=g, dtype=F64)
        grads = []
        for solve in (soft_value_iteration, soft_value_iteration_reference):
            x = r.clone().requires_grad_()
            p = solve(x, goal, discount=0.85, slip=0.2, max_iters=40, tol=None)
            ((p.V * w).sum() + (p.log_pi * u).sum()).backward()
            grads.append(x.grad)
        torch.testing.assert_close(grads[0], grads[1], rtol=0, atol=1e-6)
        assert float(grads[0].abs().max()) > 0.1

    @pytest.mark.parametrize("kw", [dict(), dict(slip=0.0, temperature=0.7, exit_value=-1.0, goal_value=2.0)])
    def test_gradcheck(self, kw: dict) -> None:
        goal = cells_to_mask(torch.tensor([[[0, 0]], [[2, 3]]]), 3, 4)
        r = _reward(2, 3, 4, seed=6).requires_grad_()

        def f(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            p = soft_value_iteration(x, goal, discount=0.8, max_iters=25, tol=None, **kw)
            return p.V, p.log_pi

        assert torch.autograd.gradcheck(f, (r,), eps=1e-6, atol=1e-5)

    @HYP
    @given(
        seed=st.integers(0, 2**16),
        H=st.integers(1, 5),
        W=st.integers(1, 5),
        slip=st.sampled_from([0.0, 0.2, 0.6]),
        temperature=st.sampled_from([0.3, 1.0, 3.0]),
        with_goal=st.booleans(),
    )
    def test_invariants_policy_is_distribution(
        self, seed: int, H: int, W: int, slip: float, temperature: float, with_goal: bool
    ) -> None:
        r = 5.0 * _reward(2, H, W, seed=seed)
        goal = cells_to_mask(torch.tensor([[0, 0], [H - 1, W - 1]]), H, W) if with_goal else None
        p = soft_value_iteration(r, goal, slip=slip, temperature=temperature, max_iters=30, tol=None)
        torch.testing.assert_close(p.pi.sum(1), torch.ones_like(p.V), rtol=0, atol=1e-12)
        assert bool((p.log_pi <= 1e-12).all())
        torch.testing.assert_close(p.V, temperature * torch.logsumexp(p.Q / temperature, 1), rtol=0, atol=1e-9)
        torch.testing.assert_close(p.log_pi, (p.Q - p.V[:, None]) / temperature, rtol=0, atol=1e-9)
        if goal is not None:
            assert p.goal_value is not None
            torch.testing.assert_close(p.V[goal], p.goal_value, rtol=0, atol=1e-9)

    @HYP
    @given(
        seed=st.integers(0, 2**16), c=st.floats(-20.0, 20.0), slip=st.sampled_from([0.0, 0.2]), with_goal=st.booleans()
    )
    def test_invariants_constant_shift(self, seed: int, c: float, slip: float, with_goal: bool) -> None:
        """r → r + c leaves π unchanged and shifts V by c/(1 − γ) (default exit/goal values, γ < 1).

        Without a goal this is the textbook invariance; the default exit value min r/(1 − γ) (and
        the goal value) move with the reward, so it holds at the border and with a goal too.
        """
        r = _reward(1, 4, 5, seed=seed)
        goal = cells_to_mask(torch.tensor([[1, 3]]), 4, 5) if with_goal else None
        kw = dict(discount=0.9, slip=slip, max_iters=400, tol=1e-10)
        p, q = soft_value_iteration(r, goal, **kw), soft_value_iteration(r + c, goal, **kw)
        torch.testing.assert_close(q.log_pi, p.log_pi, rtol=0, atol=1e-8)
        torch.testing.assert_close(q.V, p.V + c / (1 - 0.9), rtol=0, atol=1e-7)

    def test_known_values_default_exit_never_preferred(self) -> None:
        """Deterministic moves: with the default exit value no greedy action leaves the grid.

        Q(s, off-grid) = r(s) + γ·min r/(1 − γ) ≤ r(s) + γ·V(s') for every in-grid s'. With the
        reference's zero padding (exit_value = 0) and costs larger than the entropy bonus
        (r < −T·log 8), leaving is attractive instead.
        """
        H, W = 4, 6
        r = -5.0 - _reward(1, H, W, seed=7).abs()
        rows = torch.arange(H)[:, None].expand(H, W)
        cols = torch.arange(W)[None, :].expand(H, W)

        def leaves(p: SoftPolicy) -> torch.Tensor:
            best = p.log_pi[0].argmax(0)
            d = torch.tensor(ACTION_DELTAS)[best]
            i, j = rows + d[..., 0], cols + d[..., 1]
            return (i < 0) | (i >= H) | (j < 0) | (j >= W)

        p = soft_value_iteration(r, slip=0.0, max_iters=500, tol=1e-9)
        assert not bool(leaves(p).any())
        q = soft_value_iteration(r, slip=0.0, exit_value=0.0, max_iters=500, tol=1e-9)
        assert bool(leaves(q).any())

    def test_known_values_uniform_reward_goes_straight_to_goal(self) -> None:
        """On a flat reward the greedy path reaches the goal in the Chebyshev number of moves."""
        r = torch.zeros(1, 9, 9, dtype=F64)
        goal = cells_to_mask(torch.tensor([[1, 7]]), 9, 9)
        for slip in (0.0, 0.2):
            p = soft_value_iteration(r, goal, slip=slip, max_iters=2000, tol=1e-6)
            path = greedy_path(p, torch.tensor([[8, 0]]), 10)[0]
            assert path[7].tolist() == [1, 7] and path[6].tolist() != [1, 7]
            assert (path[8:] == torch.tensor([1, 7])).all()  # stays at the goal

    @pytest.mark.parametrize("slip", [0.0, 0.2])
    def test_known_values_corridor(self, slip: float) -> None:
        """A cheap row through lethal terrain with the goal at its end: the greedy path follows the
        row and the visitation concentrates on it."""
        r = _corridor()
        goal = cells_to_mask(torch.tensor([[3, 15]]), 7, 16)
        p = soft_value_iteration(r, goal, slip=slip, max_iters=2000, tol=1e-6)
        path = greedy_path(p, torch.tensor([[3, 0]]), 20)[0]
        assert path[:, 0].eq(3).all()
        assert path[:16, 1].tolist() == list(range(16)) and path[16:, 1].eq(15).all()
        v = state_visitation(p, cells_to_distribution(torch.tensor([[3, 0]]), 7, 16, dtype=F64), horizon=40)
        on_row = float(v.total[0, 3].sum() / v.total.sum())
        assert on_row > (0.99 if slip == 0.0 else 0.75)
        # off-corridor mass (from slips) stays next to the row and is smaller than on any row cell
        assert float(v.total[0, [0, 1, 5, 6]].sum()) < 1e-3
        assert float(v.total[0, [2, 4]].max()) < float(v.total[0, 3].min())
        assert float(v.absorbed[-1, 0]) > 0.99

    def test_deterministic_policy_reaches_goal(self) -> None:
        r = _corridor()
        goal = cells_to_mask(torch.tensor([[3, 15]]), 7, 16)
        p = soft_value_iteration(r, goal, slip=0.0, max_iters=2000, tol=1e-6)
        v = state_visitation(p, cells_to_distribution(torch.tensor([[3, 0]]), 7, 16, dtype=F64), horizon=40)
        assert float(v.absorbed[14, 0]) == 0.0  # 15 moves are needed
        assert float(v.absorbed[-1, 0]) > 0.999 and float(v.lost[-1, 0]) < 1e-12
        assert float(v.total[0, 3, 15]) == pytest.approx(float(v.absorbed[-1, 0]))  # the goal counts once

    def test_early_stop(self) -> None:
        r = _reward(2, 8, 8, seed=8)
        p = soft_value_iteration(r, discount=0.9, max_iters=1000, tol=1e-3, check_every=5)
        assert p.iters < 1000 and p.iters % 5 == 0 and float(p.residual.max()) <= 1e-3
        q = soft_value_iteration(r, discount=0.9, max_iters=1000, tol=1e-3, check_every=5 * 7)
        assert q.iters % 35 == 0 and q.iters >= p.iters
        f = soft_value_iteration(r, discount=0.9, max_iters=123, tol=None)
        assert f.iters == 123 and float(f.residual.max()) > 0
        # the residual bounds the distance to the fixed point: ‖V_k − V*‖ ≤ γ/(1 − γ)·residual
        star = soft_value_iteration(r, discount=0.9, max_iters=3000, tol=1e-12)
        assert float((p.V - star.V).abs().max()) <= 0.9 / 0.1 * float(p.residual.max()) + 1e-9

    def test_host_syncs_only_at_checks(self, monkeypatch: pytest.MonkeyPatch) -> None:
        """VI reads the device only every ``check_every`` backups, visitation never (plus input validation)."""
        calls = {"n": 0}
        for name in ("__bool__", "item", "tolist"):
            original = getattr(torch.Tensor, name)

            def counted(self: torch.Tensor, *a: object, _orig: Callable[..., object] = original, **k: object) -> object:
                calls["n"] += 1
                return _orig(self, *a, **k)

            monkeypatch.setattr(torch.Tensor, name, counted)
        r = _reward(1, 16, 16, seed=9, dtype=torch.float32)
        goal = cells_to_mask(torch.tensor([[0, 8]]), 16, 16)
        calls["n"] = 0
        soft_value_iteration(r, goal, max_iters=200, tol=1e-30, check_every=20)
        assert calls["n"] <= 200 // 20 + 4
        calls["n"] = 0
        p = soft_value_iteration(r, goal, max_iters=200, tol=None)
        assert calls["n"] <= 4
        calls["n"] = 0
        state_visitation(p, cells_to_distribution(torch.tensor([[15, 8]]), 16, 16), horizon=100)
        assert calls["n"] <= 6  # validation only: the propagation loop never syncs

    @pytest.mark.parametrize(
        "bad,exc,match",
        [
            (torch.zeros(4, 5), ValueError, r"\(B, H, W\)"),
            (torch.zeros(1, 1, 4, 5), ValueError, "drop the channel dim"),
            (torch.zeros(1, 4, 5, dtype=torch.long), TypeError, "floating"),
            (torch.zeros(1, 0, 5), ValueError, "non-empty"),
            (torch.tensor([[[0.0, float("nan")]]]), ValueError, "NaN"),
            (torch.tensor([[[0.0, float("inf")]]]), ValueError, "NaN or inf"),
        ],
    )
    def test_exception_bad_reward(self, bad: torch.Tensor, exc: type, match: str) -> None:
        for solve in (soft_value_iteration, soft_value_iteration_reference):
            with pytest.raises(exc, match=match):
                solve(bad)

    def test_exception_bad_goal(self) -> None:
        r = torch.zeros(2, 3, 4)
        with pytest.raises(ValueError, match="empty for batch element"):
            keep = torch.tensor([True, False])[:, None, None]
            soft_value_iteration(r, cells_to_mask(torch.tensor([[0, 0], [1, 1]]), 3, 4) & keep)
        with pytest.raises(ValueError, match="shape"):
            soft_value_iteration(r, torch.ones(2, 3, 5, dtype=torch.bool))
        with pytest.raises(TypeError, match="bool"):
            soft_value_iteration(r, torch.ones(2, 3, 4))
        with pytest.raises(ValueError, match="outside"):
            soft_value_iteration(r, cells_to_mask(torch.tensor([[0, 0], [3, 0]]), 3, 4))

    @pytest.mark.parametrize(
        "kw,match",
        [
            (dict(discount=1.0), "discount"),
            (dict(discount=0.0), "discount"),
            (dict(slip=-0.1), "slip"),
            (dict(slip=1.5), "slip"),
            (dict(temperature=0.0), "temperature"),
            (dict(max_iters=0), "max_iters"),
            (dict(tol=-1.0), "tol"),
            (dict(check_every=0), "check_every"),
        ],
    )
    def test_exception_bad_parameters(self, kw: dict, match: str) -> None:
        with pytest.raises(ValueError, match=match):
            soft_value_iteration(torch.zeros(1, 3, 3), **kw)


# --------------------------------------------------------------------------------------------
# State visitation
# --------------------------------------------------------------------------------------------


def _policy(B: int, H: int, W: int, seed: int, goal: torch.Tensor | None = None, **kw: float) -> SoftPolicy:
    return soft_value_iteration(3.0 * _reward(B, H, W, seed=seed), goal, max_iters=40, tol=None, **kw)


def _random_start(B: int, H: int, W: int, seed: int) -> torch.Tensor:
    x = torch.rand(B, H, W, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return x / x.sum((1, 2), keepdim=True)


class TestStateVisitation:
    def test_smoke(self) -> None:
        p = _policy(2, 64, 128, seed=0)
        v = state_visitation(p, cells_to_distribution(torch.tensor([[63, 64], [63, 10]]), 64, 128, dtype=F64))
        assert isinstance(v, Visitation) and v.horizon == 50 and v.per_step is None
        assert v.total.shape == (2, 64, 128) and v.lost.shape == (51, 2)

    @pytest.mark.parametrize("B,H,W,T", [(1, 1, 1, 3), (2, 3, 4, 0), (3, 5, 2, 6)])
    def test_shapes(self, B: int, H: int, W: int, T: int) -> None:
        p = _policy(B, H, W, seed=1)
        mu0 = _random_start(B, H, W, seed=2)
        v = state_visitation(p, mu0, horizon=T, return_per_step=True)
        assert v.per_step is not None and v.per_step.shape == (T + 1, B, H, W)
        assert v.lost.shape == v.absorbed.shape == (T + 1, B) and v.total.shape == (B, H, W)
        if T == 0:
            torch.testing.assert_close(v.total, mu0)

    @pytest.mark.parametrize("slip", [0.0, 0.2, 0.7])
    @pytest.mark.parametrize("goal_mode", ["none", "policy", "override"])
    def test_matches_reference(self, slip: float, goal_mode: str) -> None:
        goal = cells_to_mask(torch.tensor([[[0, 3], [1, 1]], [[2, 0], [2, 0]]]), 3, 4)
        p = _policy(2, 3, 4, seed=3, goal=goal if goal_mode == "policy" else None, slip=slip)
        override = goal if goal_mode == "override" else None
        mu0 = _random_start(2, 3, 4, seed=4)
        fast = state_visitation(p, mu0, horizon=7, goal_mask=override, return_per_step=True)
        ref = state_visitation_reference(p, mu0, horizon=7, goal_mask=override, return_per_step=True)
        for name in ("total", "lost", "absorbed", "per_step"):
            torch.testing.assert_close(getattr(fast, name), getattr(ref, name), rtol=0, atol=1e-12, msg=name)

    def test_autograd_path_matches_buffered_path_and_gradcheck(self) -> None:
        goal = cells_to_mask(torch.tensor([[1, 2]]), 3, 4)
        p = _policy(1, 3, 4, seed=5, goal=goal)
        mu0 = _random_start(1, 3, 4, seed=6)
        a = state_visitation(p, mu0, horizon=5, return_per_step=True)
        b = state_visitation(p, mu0.clone().requires_grad_(), horizon=5, return_per_step=True)
        for name in ("total", "lost", "absorbed", "per_step"):
            torch.testing.assert_close(getattr(a, name), getattr(b, name).detach(), rtol=0, atol=1e-14)

        def f(log_pi: torch.Tensor, start: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            # normalised inside so that gradcheck's perturbations keep a valid distribution
            v = state_visitation(dataclasses.replace(p, log_pi=log_pi), start / start.sum(), horizon=4)
            return v.total, v.lost

        assert torch.autograd.gradcheck(f, (p.log_pi.clone().requires_grad_(), mu0.clone().requires_grad_()))

    @HYP
    @given(
        seed=st.integers(0, 2**16),
        H=st.integers(1, 6),
        W=st.integers(1, 6),
        slip=st.sampled_from([0.0, 0.2, 1.0]),
        with_goal=st.booleans(),
        T=st.integers(0, 12),
    )
    def test_invariants_mass_conservation(
        self, seed: int, H: int, W: int, slip: float, with_goal: bool, T: int
    ) -> None:
        goal = cells_to_mask(torch.tensor([[H // 2, W // 2], [0, W - 1]]), H, W) if with_goal else None
        p = _policy(2, H, W, seed=seed, goal=goal, slip=slip)
        v = state_visitation(p, _random_start(2, H, W, seed=seed + 1), horizon=T, return_per_step=True)
        assert v.per_step is not None
        assert bool((v.per_step >= 0).all()) and bool((v.total >= 0).all())
        torch.testing.assert_close(v.per_step.sum((2, 3)), 1.0 - v.lost, rtol=0, atol=1e-12)
        assert float(v.lost[0].abs().max()) == 0.0
        assert bool((v.lost.diff(dim=0) >= -1e-15).all()) and bool((v.absorbed.diff(dim=0) >= -1e-15).all())
        expected_total = (1.0 - v.lost - v.absorbed).sum(0) + v.absorbed[-1]
        torch.testing.assert_close(v.total.sum((1, 2)), expected_total, rtol=0, atol=1e-11)

    def test_invariants_total_is_horizon_plus_one_without_loss(self) -> None:
        """When no move can leave the grid, the visits sum to T + 1."""
        p = soft_value_iteration(torch.zeros(1, 5, 5, dtype=F64), slip=0.0, exit_value=-1e4, max_iters=60, tol=None)
        v = state_visitation(p, cells_to_distribution(torch.tensor([[0, 0]]), 5, 5, dtype=F64), horizon=30)
        assert float(v.lost[-1, 0]) < 1e-12
        assert float(v.total.sum()) == pytest.approx(31.0, abs=1e-9)

    def test_known_values_single_move(self) -> None:
        """One move from the centre of a 3×3 grid under the slip model, by hand."""
        log_pi = torch.full((1, 8, 3, 3), -1e4, dtype=F64)
        log_pi[:, 0] = 0.0  # always N
        p = dataclasses.replace(_policy(1, 3, 3, seed=7, slip=0.2), log_pi=log_pi)
        mu0 = cells_to_distribution(torch.tensor([[1, 1]]), 3, 3, dtype=F64)
        v = state_visitation(p, mu0, horizon=2, return_per_step=True)
        assert v.per_step is not None
        expected = torch.zeros(3, 3, dtype=F64)
        expected[0] = torch.tensor([0.1, 0.8, 0.1], dtype=F64)  # NW, N, NE
        torch.testing.assert_close(v.per_step[1, 0], expected)
        torch.testing.assert_close(v.lost[2, 0], torch.tensor(1.0, dtype=F64))  # the second move leaves

    def test_goal_override_is_a_sink(self) -> None:
        """A goal mask given only to the visitation absorbs mass (the reference's zero_terminal_state)."""
        p = _policy(1, 4, 4, seed=8)
        sink = cells_to_mask(torch.tensor([[1, 1]]), 4, 4)
        mu0 = cells_to_distribution(torch.tensor([[1, 2]]), 4, 4, dtype=F64)
        v = state_visitation(p, mu0, horizon=20, goal_mask=sink, return_per_step=True)
        assert v.per_step is not None
        assert float(v.total[0, 1, 1]) <= 1.0 and float(v.total[0, 1, 1]) == pytest.approx(float(v.absorbed[-1, 0]))
        assert bool((v.per_step[:, 0, 1, 1].diff() >= -1e-15).all())  # mass at the sink never leaves

    def test_float32_subnormal_flush_is_harmless(self) -> None:
        p = _policy(1, 32, 32, seed=9, slip=0.2)
        p32 = dataclasses.replace(p, log_pi=p.log_pi.float())
        mu0 = cells_to_distribution(torch.tensor([[16, 16]]), 32, 32)
        a = state_visitation(p32, mu0, horizon=60, return_per_step=True)
        b = state_visitation(p, mu0.double(), horizon=60, return_per_step=True)
        torch.testing.assert_close(a.total.double(), b.total, rtol=1e-5, atol=1e-6)
        assert a.per_step is not None
        torch.testing.assert_close(a.per_step.sum((2, 3)), 1.0 - a.lost, rtol=0, atol=1e-5)

    def test_exception(self) -> None:
        p = _policy(2, 3, 4, seed=10)
        good = _random_start(2, 3, 4, seed=11)
        with pytest.raises(ValueError, match="sum to 1"):
            state_visitation(p, good * 1.1)
        with pytest.raises(ValueError, match="non-negative"):
            state_visitation(p, good - good.mean())
        with pytest.raises(ValueError, match="finite"):
            state_visitation(p, torch.full((2, 3, 4), float("nan"), dtype=F64))
        with pytest.raises(ValueError, match="shape"):
            state_visitation(p, good[:1])
        with pytest.raises(TypeError, match="floating"):
            state_visitation(p, good.long())
        with pytest.raises(ValueError, match="horizon"):
            state_visitation(p, good, horizon=-1)
        with pytest.raises(TypeError, match="SoftPolicy"):
            state_visitation(p.V, good)  # type: ignore[arg-type]  # the point of the test
        with pytest.raises(ValueError, match="empty"):
            state_visitation(p, good, goal_mask=torch.zeros(2, 3, 4, dtype=torch.bool))

    def test_greedy_path_exceptions(self) -> None:
        p = _policy(1, 3, 4, seed=12)
        with pytest.raises(ValueError, match="outside"):
            greedy_path(p, torch.tensor([[3, 0]]), 5)
        with pytest.raises(ValueError, match=r"\(B, 2\)"):
            greedy_path(p, torch.tensor([0, 0]), 5)
        assert greedy_path(p, torch.tensor([[1, 1]]), 0).shape == (1, 1, 2)


# --------------------------------------------------------------------------------------------
# MaxEnt identities: value iteration and visitation describe the same MDP
# --------------------------------------------------------------------------------------------


class TestMaxEntIdentities:
    """Gradient identities that hold exactly for this formulation (converged VI, fixed exit and goal
    values so they do not depend on r; with the reward-dependent defaults, min r and max r add terms)."""

    GAMMA = 0.8
    HORIZON = 250  # γ^T ≈ 5e-25: the truncated discounted sums are exact to float64 precision

    def _solve(self, r: torch.Tensor, goal: torch.Tensor, slip: float, temperature: float = 1.0) -> SoftPolicy:
        return soft_value_iteration(
            r, goal, discount=self.GAMMA, slip=slip, temperature=temperature, max_iters=400, tol=None,
            exit_value=-5.0, goal_value=4.0,
        )

    def _discounted_visits(self, policy: SoftPolicy, start: torch.Tensor) -> torch.Tensor:
        mu0 = cells_to_distribution(start, *policy.shape[1:], dtype=F64)
        v = state_visitation(policy, mu0, horizon=self.HORIZON, return_per_step=True)
        assert v.per_step is not None
        weights = self.GAMMA ** torch.arange(self.HORIZON + 1, dtype=F64)
        return (weights[:, None, None, None] * v.per_step).sum(0)

    @pytest.mark.parametrize("slip", [0.0, 0.2])
    def test_value_gradient_is_discounted_visitation(self, slip: float) -> None:
        """∂V(s₀)/∂r(x) = Σ_t γᵗ Pr(s_t = x | s₀) under the soft policy and the slip model.

        Differentiating V = T·logsumexp(Q/T) gives ∂V(s)/∂r = e_s + γ Σ_a π(a|s) Σ_s' P(s'|s,a) ∂V(s'),
        whose solution is the discounted occupancy of the policy from s (goal and exit values are
        constants, so their cells contribute 0). Autograd through VI must therefore equal the
        discounted sum of the per-step visitation: this fails if visitation used another transition
        model (e.g. the reference's deterministic propagation under stochastic VI).
        """
        r = 0.5 * _reward(1, 4, 5, seed=20)
        goal = cells_to_mask(torch.tensor([[0, 4]]), 4, 5)
        x = r.clone().requires_grad_()
        p = self._solve(x, goal, slip)
        (grad,) = torch.autograd.grad(p.V[0, 3, 0], x)
        occupancy = self._discounted_visits(dataclasses.replace(p, log_pi=p.log_pi.detach()), torch.tensor([[3, 0]]))
        occupancy = torch.where(goal, torch.zeros_like(occupancy), occupancy)
        torch.testing.assert_close(grad, occupancy, rtol=0, atol=1e-10)
        assert float(grad[0, 0, 4]) == 0.0  # the goal's reward is never collected

    @pytest.mark.parametrize("temperature", [1.0, 0.5])
    def test_demo_log_likelihood_gradient_is_expert_minus_expected(self, temperature: float) -> None:
        """∂/∂r Σ_t γᵗ log π(a_t|s_t) = (ρ_E − ρ_π)/T for a demo that ends at the goal (slip = 0).

        With deterministic moves, log π(a|s) = (r(s) + γV(s') − V(s))/T, so along a demo
        s₀ → … → s_K = goal the discounted sum telescopes to
        (Σ_{t<K} γᵗ r(s_t) + γᴷ V_goal − V(s₀))/T.
        Its gradient is the expert's discounted visit counts ρ_E(x) = Σ_{t<K} γᵗ 1[s_t = x] minus
        ∂V(s₀)/∂r = ρ_π(x), the policy's discounted visitation from s₀: the textbook MaxEnt IRL
        gradient, here with discounting and temperature. (With slip > 0 the realised successor
        differs from the expectation in (9.1) and the identity only holds in expectation.)
        """
        r = 0.5 * _reward(1, 4, 5, seed=21)
        goal = cells_to_mask(torch.tensor([[0, 4]]), 4, 5)
        demo = [(3, 0), (3, 1), (2, 2), (2, 3), (1, 3), (0, 4)]  # ends at the goal
        action_of = {d: a for a, d in enumerate(ACTION_DELTAS)}
        x = r.clone().requires_grad_()
        p = self._solve(x, goal, slip=0.0, temperature=temperature)
        loglik = sum(
            self.GAMMA**t * p.log_pi[0, action_of[(s1[0] - s0[0], s1[1] - s0[1])], s0[0], s0[1]]
            for t, (s0, s1) in enumerate(zip(demo[:-1], demo[1:]))
        )
        (grad,) = torch.autograd.grad(loglik, x)
        expert = torch.zeros(1, 4, 5, dtype=F64)
        for t, (i, j) in enumerate(demo[:-1]):
            expert[0, i, j] += self.GAMMA**t
        expected = self._discounted_visits(dataclasses.replace(p, log_pi=p.log_pi.detach()), torch.tensor([[3, 0]]))
        expected = torch.where(goal, torch.zeros_like(expected), expected)
        torch.testing.assert_close(grad, (expert - expected) / temperature, rtol=0, atol=1e-10)
