"""Tabular MDP kernels (:mod:`creste_lab.reward.tabular`) and Objectworld (:mod:`creste_lab.reward.objectworld`)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from creste_lab.reward.config import MsfcnConfig
from creste_lab.reward.irl import irl_visitation_loss, normalize_visits
from creste_lab.reward.msfcn import MultiScaleFCN
from creste_lab.reward.objectworld import (
    DEFAULT_MSFCN,
    Objectworld,
    ObjectworldConfig,
    ObjectworldTrainConfig,
    continuous_features,
    dihedral_copies,
    discrete_features,
    expected_value_difference,
    make_objectworld,
    sample_demonstrations,
    train_objectworld,
    undo_dihedral,
)
from creste_lab.reward.tabular import (
    GRID_ACTION_NAMES,
    TabularMDP,
    discounted_occupancy,
    finite_horizon_soft_policy,
    greedy_policy,
    grid_mdp,
    maxent_policy,
    policy_evaluation,
    soft_value_iteration,
    state_visitation,
    value_iteration,
)

RIGHT, DOWN, LEFT, UP, STAY = range(5)


def _cell(row: int, col: int, width: int) -> int:
    return row * width + col


def _random_mdp(rng: np.random.Generator, S: int = 7, A: int = 3, discount: float = 0.8) -> TabularMDP:
    P = rng.random((S, A, S)) ** 3
    return TabularMDP(P / P.sum(axis=2, keepdims=True), discount)


# --------------------------------------------------------------------------------------------
# Grid transition model
# --------------------------------------------------------------------------------------------


def test_action_order_is_right_down_left_up_stay() -> None:
    assert GRID_ACTION_NAMES == ("right", "down", "left", "up", "stay")


@pytest.mark.parametrize("noise_model", ["uniform", "others"])
@pytest.mark.parametrize("noise", [0.0, 0.3, 1.0])
def test_grid_rows_sum_to_one(noise: float, noise_model: str) -> None:
    mdp = grid_mdp(4, 3, noise=noise, noise_model=noise_model)
    assert mdp.P.shape == (12, 5, 12) and mdp.shape == (4, 3)
    np.testing.assert_allclose(mdp.P.sum(axis=2), 1.0, atol=1e-15)
    assert (mdp.P >= 0).all()


def test_grid_uniform_noise_hand_worked_entries() -> None:
    """ε = 0.3 over all 5 actions: chosen 0.7 + 0.06 = 0.76, every other action 0.06; off-grid moves stay."""
    mdp = grid_mdp(3, noise=0.3)
    P = mdp.P
    c = lambda r, k: _cell(r, k, 3)  # noqa: E731
    # corner (0, 0), action right: right 0.76, down 0.06; left, up and stay all stay: 3 × 0.06
    assert P[c(0, 0), RIGHT, c(0, 1)] == pytest.approx(0.76)
    assert P[c(0, 0), RIGHT, c(1, 0)] == pytest.approx(0.06)
    assert P[c(0, 0), RIGHT, c(0, 0)] == pytest.approx(0.18)
    assert np.count_nonzero(P[c(0, 0), RIGHT]) == 3
    # corner (0, 0), stay: 0.76 + left 0.06 + up 0.06 = 0.88 in place, 0.06 right, 0.06 down
    assert P[c(0, 0), STAY, c(0, 0)] == pytest.approx(0.88)
    assert P[c(0, 0), STAY, c(0, 1)] == pytest.approx(0.06)
    assert P[c(0, 0), STAY, c(1, 0)] == pytest.approx(0.06)
    # centre, stay: 0.76 in place, 0.06 to each 4-neighbour, nothing diagonal
    assert P[c(1, 1), STAY, c(1, 1)] == pytest.approx(0.76)
    for nb in (c(0, 1), c(1, 0), c(1, 2), c(2, 1)):
        assert P[c(1, 1), STAY, nb] == pytest.approx(0.06)
    assert P[c(1, 1), STAY, c(0, 0)] == 0.0
    # centre, up: 0.76 up, 0.06 down / left / right / stay
    assert P[c(1, 1), UP, c(0, 1)] == pytest.approx(0.76)
    assert P[c(1, 1), UP, c(2, 1)] == pytest.approx(0.06)
    assert P[c(1, 1), UP, c(1, 1)] == pytest.approx(0.06)


def test_grid_levine_noise_hand_worked_entries() -> None:
    """Levine's toolkit: determinism 0.7 on the chosen action, 0.3 / 4 = 0.075 on each other one."""
    P = grid_mdp(3, noise=0.3, noise_model="others").P
    assert P[_cell(1, 1, 3), UP, _cell(0, 1, 3)] == pytest.approx(0.7)
    assert P[_cell(1, 1, 3), UP, _cell(1, 1, 3)] == pytest.approx(0.075)
    assert P[_cell(0, 0, 3), STAY, _cell(0, 0, 3)] == pytest.approx(0.7 + 0.075 + 0.075)


def test_grid_deterministic_moves() -> None:
    P = grid_mdp(2, 3, noise=0.0).P
    assert P[_cell(0, 0, 3), RIGHT, _cell(0, 1, 3)] == 1.0
    assert P[_cell(0, 2, 3), RIGHT, _cell(0, 2, 3)] == 1.0  # off the grid: stay
    assert P[_cell(0, 1, 3), DOWN, _cell(1, 1, 3)] == 1.0


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="sum to 1"):
        TabularMDP(np.full((2, 1, 2), 0.4), 0.9)
    with pytest.raises(ValueError, match="shape"):
        TabularMDP(np.ones((2, 1, 3)) / 3, 0.9)
    with pytest.raises(ValueError, match="negative"):
        TabularMDP(np.array([[[1.5, -0.5]], [[0.5, 0.5]]]), 0.9)
    with pytest.raises(ValueError, match="discount"):
        grid_mdp(3, discount=1.0)
    with pytest.raises(ValueError, match="noise"):
        grid_mdp(3, noise=1.5)
    with pytest.raises(ValueError, match="noise_model"):
        grid_mdp(3, noise_model="wind")
    mdp = grid_mdp(3)
    with pytest.raises(ValueError, match="reward"):
        soft_value_iteration(mdp, np.zeros(8))
    with pytest.raises(ValueError, match="NaN"):
        value_iteration(mdp, np.full(9, np.nan))
    with pytest.raises(ValueError, match="temperature"):
        soft_value_iteration(mdp, np.zeros(9), temperature=0.0)
    pi = np.full((9, 5), 0.2)
    with pytest.raises(ValueError, match="start"):
        state_visitation(mdp, pi, np.full(9, 0.5), 3)
    with pytest.raises(ValueError, match="sum to 1 over actions"):
        state_visitation(mdp, np.full((9, 5), 0.3), np.full(9, 1 / 9), 3)
    with pytest.raises(ValueError, match="time-varying"):
        state_visitation(mdp, np.full((1, 9, 5), 0.2), np.full(9, 1 / 9), 4)
    with pytest.raises(ValueError, match="horizon"):
        finite_horizon_soft_policy(mdp, np.zeros(9), 1)
    with pytest.raises(ValueError, match="state reward"):
        finite_horizon_soft_policy(mdp, np.zeros((9, 5)), 3)


# --------------------------------------------------------------------------------------------
# Value iteration and policy evaluation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["grid", "random", "state-action"])
def test_soft_vi_satisfies_soft_bellman(kind: str) -> None:
    rng = np.random.default_rng(0)
    if kind == "grid":
        mdp, r = grid_mdp(5, noise=0.3, discount=0.9), rng.normal(size=25)
    elif kind == "random":
        mdp = _random_mdp(rng)
        r = rng.normal(size=7)
    else:
        mdp = _random_mdp(rng)
        r = rng.normal(size=(7, 3))
    for temperature in (1.0, 0.3):
        sv = soft_value_iteration(mdp, r, temperature=temperature)
        R = r[:, None] if r.ndim == 1 else r
        Q = R + mdp.discount * np.einsum("sat,t->sa", mdp.P, sv.V)  # dense reference of the backup
        V = temperature * np.log(np.exp(Q / temperature).sum(axis=1))
        np.testing.assert_allclose(sv.V, V, rtol=0, atol=1e-10)
        np.testing.assert_allclose(sv.Q, Q, rtol=0, atol=1e-10)
        np.testing.assert_allclose(sv.pi.sum(axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(sv.pi, maxent_policy(sv.Q, temperature), atol=1e-12)


def test_soft_vi_warm_start_and_shift_invariance() -> None:
    mdp = grid_mdp(4, noise=0.3)
    r = np.random.default_rng(1).normal(size=16)
    a = soft_value_iteration(mdp, r)
    b = soft_value_iteration(mdp, r, V0=a.V + 0.01)
    assert b.iters < a.iters
    np.testing.assert_allclose(b.V, a.V, atol=1e-9)
    c = soft_value_iteration(mdp, r + 3.0)  # a constant shifts V by 3/(1−γ), the policy not at all
    np.testing.assert_allclose(c.V - a.V, 3.0 / (1 - mdp.discount), atol=1e-8)
    np.testing.assert_allclose(c.pi, a.pi, atol=1e-9)


def test_hard_vi_and_exact_policy_evaluation() -> None:
    rng = np.random.default_rng(2)
    mdp, r = grid_mdp(5, noise=0.3), rng.normal(size=25)
    hv = value_iteration(mdp, r)
    Q = r[:, None] + mdp.discount * np.einsum("sat,t->sa", mdp.P, hv.V)
    np.testing.assert_allclose(hv.V, Q.max(axis=1), atol=1e-10)
    np.testing.assert_allclose(hv.policy.sum(axis=1), 1.0)
    assert set(np.unique(hv.policy)) == {0.0, 1.0}
    np.testing.assert_allclose(policy_evaluation(mdp, r, hv.policy), hv.V, atol=1e-9)
    # a stochastic policy against the dense solve of (I − γ P_π) V = r
    pi = rng.dirichlet(np.ones(5), size=25)
    P_pi = np.einsum("sa,sat->st", pi, mdp.P)
    np.testing.assert_allclose(policy_evaluation(mdp, r, pi), np.linalg.solve(np.eye(25) - 0.9 * P_pi, r), atol=1e-12)


def test_greedy_policy_ties_take_the_first_action() -> None:
    np.testing.assert_array_equal(greedy_policy(np.array([[1.0, 1.0], [0.0, 2.0]])), [[1.0, 0.0], [0.0, 1.0]])


# --------------------------------------------------------------------------------------------
# Visitation
# --------------------------------------------------------------------------------------------


def _visitation_loop(P: np.ndarray, policy: np.ndarray, d0: np.ndarray, T: int, w: float = 1.0) -> np.ndarray:
    """Reference: explicit loops over time, s, a and s'."""
    S, A, _ = P.shape
    mu = d0.copy()
    D = d0.copy()
    for t in range(1, T):
        pi = policy if policy.ndim == 2 else policy[t - 1]
        nxt = np.zeros(S)
        for s in range(S):
            for a in range(A):
                for s2 in range(S):
                    nxt[s2] += mu[s] * pi[s, a] * P[s, a, s2]
        mu = nxt
        D += w**t * mu
    return D


def test_visitation_matches_loop_reference_and_has_mass_T() -> None:
    rng = np.random.default_rng(3)
    mdp = grid_mdp(3, noise=0.3)
    d0 = rng.dirichlet(np.ones(9))
    pi = soft_value_iteration(mdp, rng.normal(size=9)).pi
    for T in (1, 2, 8):
        D, steps = state_visitation(mdp, pi, d0, T, return_per_step=True)
        np.testing.assert_allclose(D, _visitation_loop(mdp.P, pi, d0, T), atol=1e-14)
        assert D.sum() == pytest.approx(T, abs=1e-12)
        np.testing.assert_allclose(steps.sum(axis=1), 1.0, atol=1e-14)
    # time-varying policy (the finite-horizon MaxEnt policy) and discounted weights
    pis = finite_horizon_soft_policy(mdp, rng.normal(size=9), 6)
    assert pis.shape == (5, 9, 5)
    np.testing.assert_allclose(pis.sum(axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(state_visitation(mdp, pis, d0, 6), _visitation_loop(mdp.P, pis, d0, 6), atol=1e-14)
    Dw = state_visitation(mdp, pi, d0, 6, discount=0.9)
    np.testing.assert_allclose(Dw, _visitation_loop(mdp.P, pi, d0, 6, 0.9), atol=1e-14)
    assert Dw.sum() == pytest.approx((1 - 0.9**6) / (1 - 0.9))


def test_discounted_occupancy_is_the_limit_of_the_discounted_sum() -> None:
    rng = np.random.default_rng(4)
    mdp = _random_mdp(rng, discount=0.8)
    pi = rng.dirichlet(np.ones(3), size=7)
    d0 = rng.dirichlet(np.ones(7))
    rho = discounted_occupancy(mdp, pi, d0)
    assert rho.sum() == pytest.approx(1 / (1 - 0.8))
    np.testing.assert_allclose(rho, state_visitation(mdp, pi, d0, 300, discount=0.8), atol=1e-12)
    # ⟨ρ, r⟩ = ⟨d0, V^π⟩ (occupancy and value are adjoint)
    r = rng.normal(size=7)
    assert rho @ r == pytest.approx(d0 @ policy_evaluation(mdp, r, pi))


def _finite_soft_v0(mdp: TabularMDP, r: np.ndarray, T: int) -> np.ndarray:
    V = r.copy()
    for _ in range(T - 1):
        Q = r[:, None] + np.einsum("sat,t->sa", mdp.P, V)
        V = np.log(np.exp(Q).sum(axis=1))
    return V


def test_finite_horizon_visitation_is_the_exact_maxent_gradient() -> None:
    """∂/∂r [⟨μ_E, r⟩ − Σ d0 V_0(r)] = μ_E − D by central differences: D is the MaxEnt forward pass."""
    rng = np.random.default_rng(5)
    mdp, T = grid_mdp(3, noise=0.3), 5
    r = rng.normal(size=9)
    d0 = rng.dirichlet(np.ones(9))
    D = state_visitation(mdp, finite_horizon_soft_policy(mdp, r, T), d0, T)
    h = 1e-6
    g = lambda rr: d0 @ _finite_soft_v0(mdp, rr, T)  # noqa: E731
    fd = np.array([(g(r + h * e) - g(r - h * e)) / (2 * h) for e in np.eye(9)])
    np.testing.assert_allclose(D, fd, atol=1e-7)


def test_loss_gradient_is_normalised_visitation_difference() -> None:
    rng = np.random.default_rng(6)
    world = make_objectworld(ObjectworldConfig(size=8, n_objects=6), rng)
    demos = sample_demonstrations(world, 10, rng)
    N, T = world.size, demos.length
    reward = torch.tensor(rng.normal(size=(1, N, N)), requires_grad=True)
    pis = finite_horizon_soft_policy(world.mdp, reward.detach().numpy().ravel(), T)
    D = state_visitation(world.mdp, pis, demos.start_distribution(), T)
    mu = torch.tensor(demos.counts().reshape(1, N, N))
    rho_pi = torch.tensor(D.reshape(1, N, N))
    irl_visitation_loss(reward, mu, rho_pi).backward()
    expected = normalize_visits(rho_pi) - normalize_visits(mu)
    torch.testing.assert_close(reward.grad, expected, rtol=0, atol=1e-15)
    # both masses are T, so this is (D − μ_E) / (T + 1e-5)
    torch.testing.assert_close(reward.grad, (rho_pi - mu) / (T + 1e-5), rtol=0, atol=1e-15)


def test_grid_mdp_is_dihedral_invariant() -> None:
    """What the dihedral augmentation relies on: the visitation of a rotated / mirrored reward and start is the
    rotated / mirrored visitation."""
    rng = np.random.default_rng(7)
    N, T = 5, 6
    mdp = grid_mdp(N, noise=0.3)
    r = torch.tensor(rng.normal(size=(1, N, N)))
    d0 = torch.tensor(rng.dirichlet(np.ones(N * N)).reshape(1, N, N))
    rs, ds = dihedral_copies(r), dihedral_copies(d0)
    D = [
        state_visitation(mdp, finite_horizon_soft_policy(mdp, rs[g].numpy().ravel(), T), ds[g].numpy().ravel(), T)
        for g in range(8)
    ]
    back = undo_dihedral(torch.tensor(np.stack(D)).reshape(8, N, N))
    for g in range(8):
        torch.testing.assert_close(back[g], back[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(undo_dihedral(rs), r.expand(8, N, N), rtol=0, atol=0)


# --------------------------------------------------------------------------------------------
# Objectworld
# --------------------------------------------------------------------------------------------


def _handmade_world() -> Objectworld:
    cfg = ObjectworldConfig(size=10, n_objects=2)
    mdp = grid_mdp(10, noise=0.3)
    # outer colour 0 at (5, 2), outer colour 1 at (5, 6)
    return Objectworld(cfg, np.array([[5, 2], [5, 6]]), np.array([0, 1]), np.array([1, 1]), mdp)


def test_true_reward_definition() -> None:
    w = _handmade_world()
    r = w.reward
    assert r[5, 4] == 1.0  # 2 from colour 0, 2 from colour 1
    assert r[5, 5] == 1.0  # 3 from colour 0, 1 from colour 1
    assert r[5, 2] == -1.0  # on colour 0, 4 from colour 1
    assert r[3, 4] == -1.0  # √8 ≈ 2.83 from colour 0, √8 from colour 1 > 2
    assert r[5, 6] == 0.0  # on colour 1, 4 from colour 0
    assert r[0, 9] == 0.0
    assert dataclasses.replace(w, config=dataclasses.replace(w.config, metric="manhattan")).reward[3, 4] == 0.0  # 4 > 3
    assert dataclasses.replace(w, config=dataclasses.replace(w.config, reward_scale=5.0)).reward[5, 4] == 5.0


def test_features() -> None:
    w = _handmade_world()
    d = w.distances
    assert d.shape == (4, 10, 10)  # outer 0, outer 1, inner 0, inner 1
    assert d[0, 5, 2] == 0.0 and d[1, 5, 2] == 4.0
    assert d[0, 0, 0] == pytest.approx(math.hypot(5, 2))
    assert d[2, 3, 3] == pytest.approx(10 * math.sqrt(2))  # no object of inner colour 0: the grid diagonal
    assert d[3, 5, 4] == 2.0  # inner colour 1: nearest of both objects
    f = discrete_features(w)
    assert f.shape == (40, 10, 10) and set(np.unique(f)) <= {0.0, 1.0}
    np.testing.assert_array_equal(f[0 * 10 + 2], d[0] <= 3)  # colour channel 0, k = 3
    np.testing.assert_array_equal(f[1 * 10 + 1], d[1] <= 2)  # colour channel 1, k = 2
    np.testing.assert_allclose(continuous_features(w, 4.0), d / 4)
    np.testing.assert_allclose(continuous_features(w, 4.0, "clip"), np.minimum(d / 4, 1))
    np.testing.assert_allclose(continuous_features(w, 2.0, "exp"), np.exp(-d / 2))


def test_world_and_demos_are_seeded() -> None:
    cfg = ObjectworldConfig(size=16, n_objects=12)
    a, b = (make_objectworld(cfg, np.random.default_rng(11)) for _ in range(2))
    np.testing.assert_array_equal(a.cells, b.cells)
    np.testing.assert_array_equal(a.outer, b.outer)
    assert len({tuple(c) for c in a.cells}) == 12  # distinct cells
    da = sample_demonstrations(a, 20, np.random.default_rng(1))
    db = sample_demonstrations(b, 20, np.random.default_rng(1))
    np.testing.assert_array_equal(da.states, db.states)
    assert da.states.shape == (20, 8) and da.actions.shape == (20, 7)
    assert da.counts().sum() == pytest.approx(8)
    assert da.start_distribution().sum() == pytest.approx(1)
    # consecutive states are 4-neighbours or equal
    rows, cols = np.divmod(da.states, 16)
    assert (np.abs(np.diff(rows, axis=1)) + np.abs(np.diff(cols, axis=1)) <= 1).all()


def test_expected_value_difference() -> None:
    w = make_objectworld(ObjectworldConfig(size=16, n_objects=12), np.random.default_rng(12))
    assert expected_value_difference(w, w.reward) == pytest.approx(0.0, abs=1e-12)
    assert expected_value_difference(w, 3.0 * w.reward + 1.0) == pytest.approx(0.0, abs=1e-12)  # same optimal policy
    zero = expected_value_difference(w, np.zeros((16, 16)))
    assert zero > 0.5
    assert expected_value_difference(w, -w.reward) > zero  # the worst of the three


def test_train_config_validation() -> None:
    with pytest.raises(ValueError):
        ObjectworldTrainConfig(model="mlp")
    with pytest.raises(ValueError):
        ObjectworldTrainConfig(visitation="infinite")
    with pytest.raises(ValueError):
        ObjectworldTrainConfig(augment="flip")
    with pytest.raises(ValueError):
        ObjectworldTrainConfig(msfcn=dataclasses.replace(DEFAULT_MSFCN, kernels="3x3"))
    with pytest.raises(ValueError):
        ObjectworldConfig(size=15)


def test_msfcn_1x1_kernels_keep_the_layout_and_shrink_the_receptive_field() -> None:
    """``kernels="1x1"``: every conv 1×1, same parameter names; a cell's reward reads only its 2×2-pooled block and
    the neighbouring blocks (the trunk's bilinear ×2), never a cell 4 or more rows away; the paper kernels do."""
    cfg = MsfcnConfig(prepool=(8, 8), skip=(8, 4), trunk=(8, 8))
    torch.manual_seed(0)
    paper = MultiScaleFCN(4, cfg)
    torch.manual_seed(0)
    net = MultiScaleFCN(4, dataclasses.replace(cfg, kernels="1x1"))
    assert list(net.state_dict()) == list(paper.state_dict())
    assert {m.kernel_size for m in net.modules() if isinstance(m, torch.nn.Conv2d)} == {(1, 1)}
    with pytest.raises(ValueError, match="kernels"):
        MultiScaleFCN(4, dataclasses.replace(cfg, kernels="3x3"))
    x = torch.rand(1, 4, 16, 16, dtype=torch.float64, requires_grad=True)
    for model, reach in ((net.double(), False), (paper.double(), True)):
        (grad,) = torch.autograd.grad(model(x)[0, 8, 8], x)
        far = grad[0].abs().sum(0)
        far[5:12, 5:12] = 0.0  # rows / cols 5-11: within 3 cells of (8, 8)
        assert (far.max() > 0) == reach


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3, 5])
def test_msfcn_recovers_reward_better_than_linear_maxent(seed: int) -> None:
    """Quick recovery (the 32×32 benchmark world, 128 demos, 150 steps instead of 200; ≈ 12 s per seed on one core).

    The MS-FCN (the defaults: 1×1 kernels, stationary soft policy, weight decay) against linear MaxEnt (exact
    finite-horizon visitation, the benchmark's linear row) on the same demonstrations: on the training world the
    MS-FCN's EVD is well below linear's, and far below the zero reward's on both the training and a new transfer
    world. Measured: seed 3 train 0.50 vs linear 1.33 (ratio 0.37), transfer 0.61, zero 6.06 / 6.99; seed 5 train
    0.41 vs 1.10 (0.38), transfer 0.25, zero 7.48 / 7.19.
    """
    torch.set_num_threads(1)
    cfg = ObjectworldConfig()
    world = make_objectworld(cfg, np.random.default_rng([seed, 0]))
    transfer = make_objectworld(cfg, np.random.default_rng([seed, 2]))
    demos = sample_demonstrations(world, 128, np.random.default_rng([seed, 1]))
    net = train_objectworld(world, demos, ObjectworldTrainConfig(iters=150), rng=np.random.default_rng([seed, 3]))
    lin_cfg = ObjectworldTrainConfig(
        model="linear", lr=0.05, iters=150, reward_l2=0.0, weight_decay=0.0, visitation="finite", vi_tol=1e-5
    )
    lin = train_objectworld(world, demos, lin_cfg, rng=np.random.default_rng([seed, 3]))
    zero = np.zeros((cfg.size, cfg.size))
    evd = {
        name: (expected_value_difference(world, train_r), expected_value_difference(transfer, transfer_r))
        for name, train_r, transfer_r in (
            ("net", net.reward, net.predict(transfer)),
            ("linear", lin.reward, lin.predict(transfer)),
            ("zero", zero, zero),
        )
    }
    assert np.isfinite(net.losses).all() and len(net.losses) == 150
    assert evd["net"][0] < 0.8 * evd["linear"][0], evd
    assert evd["net"][0] < 0.3 * evd["zero"][0], evd
    assert evd["net"][1] < 0.3 * evd["zero"][1], evd
