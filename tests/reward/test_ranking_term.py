"""The per-trajectory counterfactual ranking term: hand-worked values, its gradient, padding and the data path."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from creste_lab.reward.active import (
    counterfactual_inputs,
    counterfactual_paths,
    counterfactual_visits,
    run_active_learning,
)
from creste_lab.reward.annotations import BAD, GOOD, Annotation, AnnotationStore
from creste_lab.reward.annotator import WorldAnnotator
from creste_lab.reward.config import IrlConfig, MsfcnConfig, get_reward_preset
from creste_lab.reward.irl import counterfactual_ranking_loss
from creste_lab.reward.train import train_reward_model

TINY = MsfcnConfig(prepool=(8, 8), skip=(8, 4), trunk=(8, 8))


def _line() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One 1×4 window: the expert on cells 0–1, a rejected candidate on cells 1–2 (cell 1 shared)."""
    e = torch.tensor([[[1.0, 1.0, 0.0, 0.0]]])
    s = torch.tensor([[[[0.0, 1.0, 1.0, 0.0]]]])
    return e, s, torch.ones(1, 1)


class TestRankingLoss:
    def test_hand_worked_value(self) -> None:
        e, s, w = _line()
        r = torch.tensor([[[0.2, 0.5, -0.3, 9.0]]])
        # R_E = (0.2 + 0.5) / 2, R_S = (0.5 − 0.3) / 2 (per expert cell), d = (R_S − R_E) / τ = −0.25 / 0.5
        want = math.log1p(math.exp(-0.5))
        assert float(counterfactual_ranking_loss(r, e, s, w, temperature=0.5)) == pytest.approx(want, rel=1e-6)

    def test_gradient_raises_the_expert_lowers_the_candidate_and_ignores_shared_cells(self) -> None:
        e, s, w = _line()
        r = torch.zeros(1, 1, 4, requires_grad=True)
        counterfactual_ranking_loss(r, e, s, w, temperature=1.0).backward()
        g = r.grad[0, 0]
        sig = 1.0 / (1.0 + math.exp(0.0))  # σ(0) at r = 0
        assert g.tolist() == pytest.approx([-sig / 2, 0.0, sig / 2, 0.0], abs=1e-7)  # descent raises cell 0, lowers 2

    def test_an_ordered_pair_stops_pushing(self) -> None:
        e, s, w = _line()
        close = torch.tensor([[[0.0, 0.0, -0.1, 0.0]]], requires_grad=True)
        far = torch.tensor([[[0.0, 0.0, -3.0, 0.0]]], requires_grad=True)
        for r in (close, far):
            counterfactual_ranking_loss(r, e, s, w, temperature=0.1).backward()
        assert float(far.grad.abs().max()) < 1e-5 < float(close.grad.abs().max())

    def test_margin_grows_with_severity(self) -> None:
        e, s, w = _line()
        r = torch.tensor([[[0.2, 0.5, -0.3, 9.0]]])  # R_S − R_E = −0.25 per expert cell
        no_levels = counterfactual_ranking_loss(r, e, s, w, temperature=0.5, margin=0.1)
        assert float(no_levels) == pytest.approx(math.log1p(math.exp((-0.25 + 0.1) / 0.5)), rel=1e-6)  # level 1
        road = counterfactual_ranking_loss(r, e, s, w, temperature=0.5, margin=0.1, cf_levels=torch.tensor([[2.0]]))
        assert float(road) == pytest.approx(math.log1p(math.exp((-0.25 + 0.2) / 0.5)), rel=1e-6)
        # a pair ordered by a few τ but by less than its gap still pushes; past the gap it stops
        far = torch.tensor([[[0.0, 0.0, -3.0, 0.0]]], requires_grad=True)
        counterfactual_ranking_loss(far, e, s, w, temperature=0.1, margin=2.0).backward()  # R_E − R_S = 1.5 < 2
        assert float(far.grad.abs().max()) > 1.0
        with pytest.raises(ValueError, match="margin"):
            counterfactual_ranking_loss(r, e, s, w, margin=-0.1)

    def test_shift_makes_the_returns_costs(self) -> None:
        e = torch.tensor([[[1.0, 1.0, 0.0, 0.0]]])
        longer = torch.tensor([[[[0.0, 1.0, 1.0, 1.0]]]])  # 3 cells against the expert's 2
        r = torch.tensor([[[0.2, 0.5, -0.3, 9.0]]])
        w = torch.ones(1, 1)
        # raw: R_S − R_E = (0.5 − 0.3 + 9 − 0.2 − 0.5) / 2 = 4.25 — the longer candidate wins on a positive reward;
        # shifted by max r = 9: (−8.5 − 9.3 + 0 + 8.8 + 8.5) / 2 = −0.25
        raw = counterfactual_ranking_loss(r, e, longer, w, temperature=0.5)
        assert float(raw) == pytest.approx(math.log1p(math.exp(4.25 / 0.5)), rel=1e-6)
        shifted = counterfactual_ranking_loss(r, e, longer, w, temperature=0.5, shift=True)
        assert float(shifted) == pytest.approx(math.log1p(math.exp(-0.25 / 0.5)), rel=1e-6)
        # invariant to the reward's level, as value iteration and the calibrated planner are
        up = counterfactual_ranking_loss(r + 3.0, e, longer, w, temperature=0.5, shift=True)
        assert float(up) == pytest.approx(float(shifted), rel=1e-6)
        assert float(counterfactual_ranking_loss(r + 3.0, e, longer, w, temperature=0.5)) != pytest.approx(float(raw))
        # the maximum is taken inside the mask only
        m = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
        masked = counterfactual_ranking_loss(r, e, longer, w, temperature=0.5, shift=True, mask=m)
        # max 0.5 in the mask: R_S − R_E = ((0 − 0.8) − (−0.3 + 0)) / 2 over the candidate's cells 1, 2 in the mask
        assert float(masked) == pytest.approx(math.log1p(math.exp(-0.25 / 0.5)), rel=1e-6)

    def test_padding_and_weights(self) -> None:
        e, s, w = _line()
        r = torch.tensor([[[0.3, 0.1, 0.4, 0.0]]])
        one = counterfactual_ranking_loss(r, e, s, w)
        padded = counterfactual_ranking_loss(r, e, torch.cat([s, torch.ones_like(s)], 1), torch.tensor([[1.0, 0.0]]))
        assert float(padded) == pytest.approx(float(one))  # a zero-weight slot changes nothing
        half = counterfactual_ranking_loss(r, e, s, torch.tensor([[0.5]]))
        assert float(half) == pytest.approx(0.5 * float(one))
        none = counterfactual_ranking_loss(r, e, torch.zeros_like(s), torch.zeros(1, 1))
        assert float(none) == 0.0

    def test_mask_hides_cells(self) -> None:
        e, s, w = _line()
        r = torch.tensor([[[0.0, 0.0, 5.0, 0.0]]], requires_grad=True)
        mask = torch.tensor([[1.0, 1.0, 0.0, 1.0]])
        loss = counterfactual_ranking_loss(r, e, s, w, mask=mask, temperature=1.0)
        assert float(loss.detach()) == pytest.approx(math.log(2.0))  # the candidate's only own cell is masked: a tie
        loss.backward()
        assert float(r.grad[0, 0, 2]) == 0.0

    def test_between_pairs_follow_the_severity(self) -> None:
        e = torch.tensor([[[1.0, 0.0, 0.0, 0.0]]])
        s = torch.tensor([[[[0.0, 1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0, 0.0]]]])  # a costly cut (cell 1), a road crossing (2)
        w = torch.ones(1, 2)
        lv = torch.tensor([[1.0, 2.0]])
        r = torch.tensor([[[0.0, -1.0, -1.0, 0.0]]], requires_grad=True)
        base = counterfactual_ranking_loss(r, e, s, w, temperature=1.0)
        both = counterfactual_ranking_loss(r, e, s, w, temperature=1.0, cf_levels=lv, between_weight=0.5)
        # expert pairs: mean of softplus(−1) twice; one between pair, R_road − R_costly = 0: 0.5 · log 2
        assert float(base.detach()) == pytest.approx(math.log1p(math.exp(-1.0)))
        assert float(both.detach()) == pytest.approx(float(base.detach()) + 0.5 * math.log(2.0))
        both.backward()
        assert float(r.grad[0, 0, 2]) > 0 > float(r.grad[0, 0, 1])  # descent lowers the road below the grass cut
        same = counterfactual_ranking_loss(r, e, s, w, temperature=1.0, cf_levels=torch.ones(1, 2), between_weight=0.5)
        assert float(same.detach()) == pytest.approx(float(base.detach()))  # equal severities make no pair
        pad = counterfactual_ranking_loss(r, e, s, torch.tensor([[1.0, 0.0]]), temperature=1.0, cf_levels=lv,
                                          between_weight=0.5)  # fmt: skip
        assert float(pad.detach()) == pytest.approx(math.log1p(math.exp(-1.0)))  # padding makes no pair
        with pytest.raises(ValueError, match="cf_levels"):
            counterfactual_ranking_loss(r, e, s, w, cf_levels=torch.ones(1, 3), between_weight=1.0)

    def test_between_pairs_can_push_only_the_worse(self) -> None:
        e = torch.tensor([[[1.0, 0.0, 0.0, 0.0]]])
        s = torch.tensor([[[[0.0, 1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0, 0.0]]]])
        w, lv = torch.ones(1, 2), torch.tensor([[1.0, 2.0]])
        grads = {}
        for push in ("both", "worse"):
            r = torch.tensor([[[0.0, -1.0, -1.0, 0.0]]], requires_grad=True)
            loss = counterfactual_ranking_loss(r, e, s, w, temperature=1.0, cf_levels=lv, between_weight=0.5, between_push=push)
            loss.backward()
            grads[push] = r.grad[0, 0].clone()
            value = float(loss.detach())
        assert value == pytest.approx(math.log1p(math.exp(-1.0)) + 0.5 * math.log(2.0))  # same value, other gradient
        expert_only = 0.5 * (1.0 / (1.0 + math.exp(1.0)))  # ∂/∂r of the mean expert pair on a candidate's own cell
        assert float(grads["worse"][1]) == pytest.approx(expert_only)  # the grass cut is not raised by its pair
        assert float(grads["both"][1]) < float(grads["worse"][1])
        assert float(grads["worse"][2]) == pytest.approx(float(grads["both"][2]))  # the road crossing is lowered alike
        with pytest.raises(ValueError, match="between_push"):
            counterfactual_ranking_loss(r, e, s, w, cf_levels=lv, between_weight=1.0, between_push="better")
        with pytest.raises(ValueError, match="cf_rank_between_push"):
            IrlConfig(cf_rank_between_push="x")

    def test_exclusive_push_lowers_only_the_worse_candidates_own_cells(self) -> None:
        # cells: 0 expert, 1 shared by both candidates (paving at the start), 2 grass cut only, 3 road only
        e = torch.tensor([[[1.0, 0.0, 0.0, 0.0]]])
        s = torch.tensor([[[[0.0, 1.0, 1.0, 0.0]], [[0.0, 1.0, 0.0, 1.0]]]])
        w, lv = torch.ones(1, 2), torch.tensor([[1.0, 2.0]])
        out = {}
        for push in ("both", "worse", "exclusive"):
            r = torch.tensor([[[0.0, 0.5, -1.0, -0.5]]], requires_grad=True)
            loss = counterfactual_ranking_loss(r, e, s, w, temperature=1.0, cf_levels=lv, between_weight=1.0, between_push=push)
            loss.backward()
            out[push] = (float(loss.detach()), r.grad[0, 0].clone())
        # R_costly = 0.5 − 1 = −0.5, R_road = 0.5 − 0.5 = 0: the pair is out of order by 0.5
        pair_grad = 1.0 / (1.0 + math.exp(-0.5))  # σ(0.5), ∂softplus/∂(R_road − R_costly)
        for push in ("worse", "exclusive"):
            assert out[push][0] == pytest.approx(out["both"][0])  # the value is the same
        g_both, g_worse, g_excl = out["both"][1], out["worse"][1], out["exclusive"][1]
        # the expert pairs alone on a candidate cell: 0.5 · σ(R_k − R_E) per candidate crossing it
        expert = [0.0, 0.5 * (1 / (1 + math.exp(0.5))) + 0.5 * (1 / (1 + math.exp(0.0))),
                  0.5 * (1 / (1 + math.exp(0.5))), 0.5 * (1 / (1 + math.exp(0.0)))]  # fmt: skip
        assert float(g_excl[1]) == pytest.approx(expert[1])  # the shared cell is not lowered by the pair
        assert float(g_excl[2]) == pytest.approx(expert[2])  # nor the grass cut raised
        assert float(g_excl[3]) == pytest.approx(expert[3] + pair_grad)  # only the road cell is lowered
        assert float(g_both[1]) == pytest.approx(expert[1])  # Bradley–Terry: the shared cell cancels too ...
        assert float(g_both[2]) == pytest.approx(expert[2] - pair_grad)  # ... but the grass cut is raised
        assert float(g_worse[1]) == pytest.approx(expert[1] + pair_grad)  # "worse" lowers the shared paving

    def test_exclusive_raise_weighs_the_better_candidates_own_cells(self) -> None:
        # the cells of the test above: 0 expert, 1 shared paving, 2 grass cut only, 3 road only
        e = torch.tensor([[[1.0, 0.0, 0.0, 0.0]]])
        s = torch.tensor([[[[0.0, 1.0, 1.0, 0.0]], [[0.0, 1.0, 0.0, 1.0]]]])
        w, lv = torch.ones(1, 2), torch.tensor([[1.0, 2.0]])
        out = {}
        for push, beta in (("both", 0.0), ("exclusive", 0.0), ("exclusive", 0.25), ("exclusive", 1.0)):
            r = torch.tensor([[[0.0, 0.5, -1.0, -0.5]]], requires_grad=True)
            loss = counterfactual_ranking_loss(r, e, s, w, temperature=1.0, cf_levels=lv, between_weight=1.0,
                                               between_push=push, between_raise=beta)  # fmt: skip
            loss.backward()
            out[push, beta] = (float(loss.detach()), r.grad[0, 0].clone())
        pair_grad = 1.0 / (1.0 + math.exp(-0.5))  # σ(0.5), as above
        g0, g25, g1 = out["exclusive", 0.0][1], out["exclusive", 0.25][1], out["exclusive", 1.0][1]
        assert [v for v, _ in out.values()] == pytest.approx([out["both", 0.0][0]] * 4)  # one value for all four
        assert torch.allclose(g1, out["both", 0.0][1])  # β = 1: the gradient of "both"
        assert float(g25[2]) == pytest.approx(float(g0[2]) - 0.25 * pair_grad)  # the grass cut raised by β
        assert float(g25[1]) == pytest.approx(float(g0[1]))  # the shared paving untouched at every β
        assert float(g25[3]) == pytest.approx(float(g0[3]))  # the road lowered fully at every β
        with pytest.raises(ValueError, match="between_raise"):
            counterfactual_ranking_loss(r, e, s, w, cf_levels=lv, between_weight=1.0, between_push="both", between_raise=0.5)
        with pytest.raises(ValueError, match="between_raise"):
            counterfactual_ranking_loss(r, e, s, w, cf_levels=lv, between_weight=1.0, between_push="exclusive",
                                        between_raise=1.5)  # fmt: skip
        with pytest.raises(ValueError, match="cf_rank_between_raise"):
            IrlConfig(cf_rank_between_raise=0.5)

    def test_per_cell_compares_means_over_each_trajectorys_own_cells(self) -> None:
        e = torch.tensor([[[1.0, 1.0, 0.0, 0.0, 0.0]]])
        s = torch.tensor([[[[0.0, 1.0, 1.0, 1.0, 1.0]]]])  # a longer candidate: 4 cells against the expert's 2
        w = torch.ones(1, 1)
        r = torch.tensor([[[0.2, 0.5, 0.1, 0.1, 0.1]]], requires_grad=True)
        # R_E = (0.2 + 0.5) / 2 = 0.35; per cell R_S = (0.5 + 0.3) / 4 = 0.2; per expert cell it would be 0.8 / 2 = 0.4
        loss = counterfactual_ranking_loss(r, e, s, w, temperature=0.5, per_cell=True)
        assert float(loss.detach()) == pytest.approx(math.log1p(math.exp((0.2 - 0.35) / 0.5)), rel=1e-6)
        plain = counterfactual_ranking_loss(r, e, s, w, temperature=0.5)
        assert float(plain.detach()) == pytest.approx(math.log1p(math.exp((0.4 - 0.35) / 0.5)), rel=1e-6)
        loss.backward()
        g = r.grad[0, 0]
        # the candidate's own cells get 1/4 of the push each, the expert's 1/2; the shared cell both (1/4 − 1/2 < 0)
        assert g[2] == pytest.approx(g[3]) and g[3] == pytest.approx(g[4]) and float(g[2]) > 0
        assert float(g[0]) == pytest.approx(-2 * float(g[2]), rel=1e-6)
        assert float(g[1]) == pytest.approx(float(g[0]) + float(g[2]), rel=1e-6)

    def test_a_uniform_offset_decides_a_longer_candidate_only_per_expert_cell(self) -> None:
        """Returns per expert cell can be ordered by lowering the whole map (a longer candidate then loses by its
        length); means per cell cannot, so their gradient has no uniform component."""
        e = torch.tensor([[[1.0, 1.0, 0.0, 0.0, 0.0]]])
        s = torch.tensor([[[[0.0, 1.0, 1.0, 1.0, 1.0]]]])  # 4 cells against the expert's 2
        w = torch.ones(1, 1)
        r = torch.tensor([[[0.2, 0.5, 0.1, 0.1, 0.1]]])
        for per_cell, moves in ((False, True), (True, False)):
            losses = [float(counterfactual_ranking_loss(r + c, e, s, w, temperature=0.5, per_cell=per_cell)) for c in (0.0, -1.0)]
            # per expert cell: R_S − R_E shifts by c · (4 − 2) / 2 = c, so the loss falls with c = −1
            assert (losses[1] < losses[0] - 0.1) if moves else losses[1] == pytest.approx(losses[0], abs=1e-7)
            x = r.clone().requires_grad_(True)
            counterfactual_ranking_loss(x, e, s, w, temperature=0.5, per_cell=per_cell).backward()
            total = float(x.grad.sum())  # the loss's derivative along a uniform offset
            assert (total > 0.1) if moves else total == pytest.approx(0.0, abs=1e-7)

    def test_exceptions(self) -> None:
        e, s, w = _line()
        r = torch.zeros(1, 1, 4)
        with pytest.raises(ValueError, match="temperature"):
            counterfactual_ranking_loss(r, e, s, w, temperature=0.0)
        with pytest.raises(ValueError, match="cf_paths"):
            counterfactual_ranking_loss(r, e, s[0], w)
        with pytest.raises(ValueError, match="cf_weights"):
            counterfactual_ranking_loss(r, e, s, torch.ones(1, 2))
        with pytest.raises(ValueError, match="cf_rank_temperature"):
            IrlConfig(cf_rank_temperature=-1.0)
        with pytest.raises(ValueError, match="cf_rank_weight"):
            IrlConfig(cf_rank_weight=-1.0)
        with pytest.raises(ValueError, match="per_cell"):
            counterfactual_ranking_loss(r, e, s, w, cf_levels=torch.ones(1, 1), per_cell=True, between_push="exclusive")
        with pytest.raises(ValueError, match="cf_rank_per_cell"):
            IrlConfig(cf_rank_per_cell=True, cf_rank_between_push="exclusive")


class TestRankingData:
    def test_paths_from_the_store(self, street_demos, tmp_path) -> None:
        store = AnnotationStore(tmp_path)
        w = street_demos.windows[2]
        left, right = w.path_ego + [0.0, 1.0], w.path_ego + [0.0, -1.0]
        store.save(Annotation(w.sequence, w.frame, (w.path_ego, left, right), np.array([GOOD, BAD, BAD]),
                              reasons=((), ("costly",), ("road",))))  # fmt: skip
        paths, weights, levels = counterfactual_paths(street_demos, store, reason_weights={"costly": 0.25},
                                                      reason_levels={"costly": 1, "road": 2})  # fmt: skip
        H, W = street_demos.grid.shape
        assert paths.shape == (len(street_demos), 2, H, W) and paths.dtype == torch.bool
        assert weights[2].tolist() == [0.25, 1.0] and float(weights[[0, 1, 3, 4, 5]].abs().sum()) == 0
        assert levels[2].tolist() == [1.0, 2.0]
        assert paths[2, 0].nonzero()[:, 1].unique().tolist() == [11]  # 1 m to the left of column 16
        assert not bool(paths[[0, 1, 3, 4, 5]].any())
        dropped, wd, _ = counterfactual_paths(street_demos, store, reason_weights={"costly": 0.0})
        assert dropped.shape[1] == 1 and wd[2].tolist() == [1.0]  # a zero-weight rejection is left out

    def test_inputs_follow_the_config(self, street_demos, tmp_path) -> None:
        store = AnnotationStore(tmp_path)
        w = street_demos.windows[2]
        store.save(Annotation(w.sequence, w.frame, (w.path_ego, w.path_ego + [0.0, 1.0], w.path_ego + [0.0, -1.0]),
                              np.array([GOOD, BAD, BAD]), reasons=((), ("costly",), ("road", "lethal"))))  # fmt: skip
        base = get_reward_preset("lab", quick=True)
        cfg = dataclasses.replace(base, irl=dataclasses.replace(base.irl, cf_rank_weight=0.0),
                                  active=dataclasses.replace(base.active, reason_weights=(("costly", 0.25),)))  # fmt: skip
        off = counterfactual_inputs(street_demos, store, cfg)
        want, _ = counterfactual_visits(street_demos, store, reason_weights={"costly": 0.25})
        assert torch.equal(off.visits, want) and off.paths is None and off.has_cf.tolist()[2]
        on = counterfactual_inputs(street_demos, store, cfg, irl=dataclasses.replace(cfg.irl, cf_rank_weight=1.0))
        # the lab preset's levels: costly 1, road 2, lethal 3 (a trajectory takes its worst reason's)
        assert on.paths.shape[1] == 2 and on.weights[2].tolist() == [0.25, 1.0] and on.levels[2].tolist() == [1.0, 3.0]
        assert set(on.train_kwargs()) == {"cf_visits", "cf_paths", "cf_weights", "cf_levels"}

    def test_ranking_term_trains_the_candidate_down(self, street_demos, tmp_path) -> None:
        """The same data, the same seed: with the ranking term the rejected candidate ends cheaper relative to
        the expert than without it."""
        store = AnnotationStore(tmp_path)
        for k in (1, 3, 4):
            w = street_demos.windows[k]
            store.save(Annotation(w.sequence, w.frame, (w.path_ego, w.path_ego + [0.0, 1.0]), np.array([GOOD, BAD])))
        paths, weights, _ = counterfactual_paths(street_demos, store)
        irl = IrlConfig(epochs=3, batch_size=3, vi_iters=40, horizon=25, lr=3e-3)
        gaps = []
        for rank_w in (0.0, 5.0):
            cfg = dataclasses.replace(irl, cf_rank_weight=rank_w)
            res = train_reward_model(street_demos, cfg, TINY, generator=torch.Generator().manual_seed(0),
                                     cf_paths=paths, cf_weights=weights)  # fmt: skip
            with torch.no_grad():
                r = res.model(street_demos.features)
            e = (street_demos.expert_visits > 0).float()
            s = paths.float().sum(1)
            gap = [float((r[k] * e[k]).sum() / e[k].sum() - (r[k] * s[k]).sum() / s[k].sum()) for k in (1, 3, 4)]
            gaps.append(np.mean(gap))
            if rank_w > 0:
                assert "rank_loss" in res.history[-1] and res.history[-1]["rank_loss"] < res.history[0]["rank_loss"]
        assert gaps[1] > gaps[0]

    def test_train_checks_the_shapes(self, street_demos) -> None:
        with pytest.raises(ValueError, match="go together"):
            train_reward_model(street_demos, IrlConfig(epochs=0), TINY, generator=torch.Generator(),
                               cf_paths=torch.zeros(len(street_demos), 1, 2, 2, dtype=torch.bool))  # fmt: skip
        with pytest.raises(ValueError, match="cf_paths must be"):
            train_reward_model(street_demos, IrlConfig(epochs=0), TINY, generator=torch.Generator(),
                               cf_paths=torch.zeros(len(street_demos), 1, 2, 2, dtype=torch.bool),
                               cf_weights=torch.zeros(len(street_demos), 1))  # fmt: skip

    def test_active_loop_builds_the_paths_when_the_term_is_on(self, street_demos, street_crop, tmp_path) -> None:
        base = get_reward_preset("lab", quick=True)
        cfg = dataclasses.replace(
            base, msfcn=TINY, irl=IrlConfig(epochs=1, batch_size=3, vi_iters=40, horizon=25, cf_rank_weight=1.0),
            active=dataclasses.replace(base.active, rounds=1, phase1_epochs=1, phase3_epochs=1, select_hausdorff_m=-1.0,
                                       max_selected=3),
        )  # fmt: skip
        res = run_active_learning(street_demos, cfg, AnnotationStore(tmp_path / "s"), generator=torch.Generator().manual_seed(0),
                                  rng=np.random.default_rng(0), annotator=WorldAnnotator(lambda a: street_crop, cfg.annotator))  # fmt: skip
        hist = res.rounds[0].train.history
        assert "rank_loss" in hist[-1] and "rank_loss" not in res.phase1.history[-1]
