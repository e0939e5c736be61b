"""MS-FCN, the training loop (checkpoints, metrics, frozen encoder, LR schedule) and the active loop."""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from creste_lab.reward.active import (
    annotate_policy_paths,
    annotate_windows,
    counterfactual_visits,
    phase1_irl,
    phase3_irl,
    run_active_learning,
    select_for_annotation,
)
from creste_lab.reward.annotations import BAD, GOOD, Annotation, AnnotationStore
from creste_lab.reward.annotator import WorldAnnotator
from creste_lab.reward.config import IrlConfig, MsfcnConfig, RewardConfig, get_reward_preset
from creste_lab.reward.evaluate import OPERATOR_LEVELS, evaluate_reward, oracle_reward, path_score
from creste_lab.reward.msfcn import MultiScaleFCN
from creste_lab.reward.train import load_checkpoint, predict_reward, train_reward_model

from .conftest import small_spec

TINY = MsfcnConfig(prepool=(8, 8), skip=(8, 4), trunk=(8, 8))
FAST = IrlConfig(epochs=2, batch_size=3, vi_iters=40, horizon=25, lr=1e-3)


class TestMsfcn:
    @pytest.mark.parametrize("preset, widths", [("paper", ((64, 32), (32, 16), (32, 32))), ("lab", ((32, 16), (16, 8), (16, 16)))])
    def test_shapes_and_presets(self, preset: str, widths) -> None:
        torch.manual_seed(3)  # at init the bias can put every output on one side of 0 (lab: seeds 0, 2, 4); seed 3 straddles it
        cfg = get_reward_preset(preset, quick=False).msfcn
        assert (cfg.prepool, cfg.skip, cfg.trunk) == widths
        net = MultiScaleFCN(40, cfg)
        with torch.no_grad():
            r = net(torch.randn(2, 40, 64, 128))
        assert r.shape == (2, 64, 128) and float(r.min()) < 0 < float(r.max())  # signed head by default
        assert not any(isinstance(m, nn.BatchNorm2d) for m in net.modules())
        assert net.features(torch.randn(1, 40, 64, 128)).shape[1] == widths[2][1] + widths[1][1]
        ref = MultiScaleFCN(40, dataclasses.replace(cfg, norm="batch", output="relu"))  # the reference's reward
        assert bool((ref(torch.randn(2, 40, 64, 128)) >= 0).all())
        assert sum(isinstance(m, nn.BatchNorm2d) for m in ref.modules()) == 7

    def test_linear_head_is_signed(self) -> None:
        torch.manual_seed(0)
        with torch.no_grad():
            r = MultiScaleFCN(3, dataclasses.replace(TINY, output="linear"))(torch.randn(4, 3, 8, 8))
        assert float(r.min()) < 0 < float(r.max())

    def test_exceptions(self) -> None:
        net = MultiScaleFCN(3, TINY)
        with pytest.raises(ValueError, match=r"expected \(B, 3, H, W\)"):
            net(torch.zeros(1, 4, 8, 8))
        with pytest.raises(ValueError, match="even"):
            net(torch.zeros(1, 3, 7, 8))
        with pytest.raises(ValueError, match="output"):
            MsfcnConfig(output="sigmoid")


class TestTraining:
    def test_checkpoint_metrics_and_schedule(self, street_demos, tmp_path) -> None:
        res = train_reward_model(street_demos, dataclasses.replace(FAST, epochs=3), TINY,
                                 generator=torch.Generator().manual_seed(0), out_dir=tmp_path)  # fmt: skip
        assert [h["epoch"] for h in res.history] == [0, 1, 2]
        lrs = [h["lr"] for h in res.history]
        assert lrs == pytest.approx([1e-3, 1e-3 * 0.96, 1e-3 * 0.96**2])  # the schedule is stepped
        rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
        assert len(rows) == 3 and float(rows[-1]["lr"]) == pytest.approx(lrs[-1])
        loaded = load_checkpoint(tmp_path)
        torch.testing.assert_close(predict_reward(loaded, street_demos.features), predict_reward(res.model, street_demos.features))
        assert not loaded.training

    def test_checkpoint_records_the_whole_reward_config(self, street_demos, tmp_path) -> None:
        import json

        cfg = dataclasses.replace(get_reward_preset("lab", quick=False), irl=dataclasses.replace(FAST, epochs=1))
        train_reward_model(street_demos, cfg.irl, TINY, generator=torch.Generator().manual_seed(0), out_dir=tmp_path,
                           config=cfg)  # fmt: skip
        meta = json.loads((tmp_path / "reward.json").read_text())
        assert RewardConfig.from_dict(meta["config"]) == cfg and meta["config"]["preset"] == "lab"
        train_reward_model(street_demos, cfg.irl, TINY, generator=torch.Generator().manual_seed(0), out_dir=tmp_path / "b")
        assert json.loads((tmp_path / "b" / "reward.json").read_text())["config"] is None  # not given: recorded as such

    def test_checkpoint_records_the_kernels(self, street_demos, tmp_path) -> None:
        import json

        from creste_lab.reward.train import save_checkpoint

        torch.manual_seed(0)
        net = MultiScaleFCN(street_demos.features.shape[1], dataclasses.replace(TINY, kernels="1x1")).eval()
        assert net.config.kernels == "1x1" and net.prepool[0][0].kernel_size == (1, 1)
        save_checkpoint(net, tmp_path / "k1")
        loaded = load_checkpoint(tmp_path / "k1")
        assert loaded.config.kernels == "1x1"
        torch.testing.assert_close(loaded(street_demos.features[:2]), net(street_demos.features[:2]))
        # a checkpoint written before the field existed loads with the paper kernels
        meta = json.loads((tmp_path / "k1" / "reward.json").read_text())
        assert meta["msfcn"].pop("kernels") == "1x1"
        paper = MultiScaleFCN(street_demos.features.shape[1], TINY).eval()
        save_checkpoint(paper, tmp_path / "old")
        old = json.loads((tmp_path / "old" / "reward.json").read_text())
        del old["msfcn"]["kernels"]
        (tmp_path / "old" / "reward.json").write_text(json.dumps(old))
        assert load_checkpoint(tmp_path / "old").config.kernels == "paper"
        with pytest.raises(ValueError, match="kernels"):
            MsfcnConfig(kernels="3x3")

    def test_deterministic_given_generator(self, street_demos) -> None:
        a, b = (train_reward_model(street_demos, FAST, TINY, generator=torch.Generator().manual_seed(3)) for _ in range(2))
        torch.testing.assert_close(predict_reward(a.model, street_demos.features), predict_reward(b.model, street_demos.features))

    def test_encoder_stays_frozen_in_eval_mode(self, street_demos) -> None:
        C = street_demos.features.shape[1]
        enc = nn.Sequential(nn.Conv2d(C, 6, 1), nn.BatchNorm2d(6), nn.ReLU())
        enc.train()
        before = {k: v.clone() for k, v in enc.state_dict().items()}
        res = train_reward_model(street_demos, FAST, TINY, generator=torch.Generator().manual_seed(0), encoder=enc)
        assert not enc.training and all(not p.requires_grad for p in enc.parameters())
        for k, v in enc.state_dict().items():  # weights and BN running statistics untouched
            assert torch.equal(v, before[k]), k
        assert res.model.in_channels == 6

    def test_exception(self, street_demos) -> None:
        with pytest.raises(ValueError, match="cf_visits"):
            train_reward_model(street_demos, FAST, TINY, generator=torch.Generator(), cf_visits=torch.zeros(2, 3, 3))


def _street_candidates(w) -> tuple[np.ndarray, ...]:
    """The expert of a street window and three candidates: grass (y = 3.4, 2.5/m), road (y = 6.5, 50/m) and a
    zigzag that stays on the sidewalk (worse by length only)."""
    e = w.path_ego
    zigzag = e + np.stack([np.zeros(len(e)), 0.4 * np.sin(np.linspace(0, 6 * np.pi, len(e)))], -1)
    return e, e + [0.0, -1.6], e + [0.0, 1.5], zigzag


class TestEvaluate:
    def test_oracle_beats_a_flat_reward(self, street_demos, street_crop) -> None:
        cfg = IrlConfig(vi_iters=80, horizon=40)
        good = evaluate_reward(oracle_reward(street_demos), street_demos, cfg, lambda a: street_crop)
        assert good.expert_match_rate == 1.0 and good.lethal_rate == 0.0 and good.goal_reached_rate == 1.0
        assert good.mean_regret < 0.5  # a staircase of 0.2 m cells along the same sidewalk

    def test_path_score_prefers_high_reward(self) -> None:
        grid = small_spec().grid
        r = torch.zeros(16, 32)
        r[:, 16] = 1.0
        on = np.stack([np.linspace(0, 2.9, 20), np.full(20, -0.1)], -1)
        off = on + [0.0, 1.0]
        assert path_score(r, on, grid) > path_score(r, off, grid)

    def test_counterfactual_surface_accuracy_is_length_neutral(self, street_demos, street_crop) -> None:
        cfg = IrlConfig(vi_iters=40, horizon=25)
        anns = []
        for w in street_demos.windows:
            anns.append(Annotation(w.sequence, w.frame, _street_candidates(w), np.array([GOOD, BAD, BAD, BAD])))
        oracle = oracle_reward(street_demos)
        rep = evaluate_reward(oracle, street_demos, cfg, lambda a: street_crop, annotations=anns)
        # the zigzag stays on the sidewalk: bad by length only, so it is left out of the surface pairs
        assert rep.cf_pairs == 18 and rep.cf_surface_pairs == 12 and rep.cf_surface_accuracy == 1.0
        flat = evaluate_reward(torch.zeros_like(oracle), street_demos, cfg, lambda a: street_crop, annotations=anns)
        assert flat.cf_surface_accuracy == 0.5  # a constant reward ties every pair
        inverted = evaluate_reward(-oracle, street_demos, cfg, lambda a: street_crop, annotations=anns)
        assert inverted.cf_surface_accuracy == 0.0
        # between candidates: grass < road, zigzag (sidewalk) < grass, zigzag < road in every window
        assert rep.cf_between_pairs == 3 * len(anns) and rep.cf_between_accuracy == 1.0
        assert flat.cf_between_accuracy == 0.5 and inverted.cf_between_accuracy == 0.0

    def test_operator_accuracy_follows_the_operator_severities(self, street_demos, street_crop) -> None:
        cfg = IrlConfig(vi_iters=40, horizon=25)
        anns = []
        for w in street_demos.windows:
            # the operator calls the long grass run as bad as the road, the zigzag on the sidewalk only costly
            anns.append(Annotation(w.sequence, w.frame, _street_candidates(w), np.array([GOOD, BAD, BAD, BAD]),
                                   reasons=((), ("costly", "offpath"), ("road",), ("costly",))))  # fmt: skip
        levels = {"costly": 1, "offpath": 2, "road": 2}

        def report(reward, **kw):
            return evaluate_reward(reward, street_demos, cfg, lambda a: street_crop, annotations=anns, **kw)

        oracle = oracle_reward(street_demos)
        rep = report(oracle, reason_levels=levels)
        # per window: zigzag (1) < grass (2) and zigzag (1) < road (2); grass and road are level, so not a pair
        assert rep.cf_operator_pairs == 2 * len(anns) and rep.cf_operator_accuracy == 1.0
        assert report(oracle, reason_levels=OPERATOR_LEVELS).cf_operator_pairs == 2 * len(anns)  # the same levels
        assert report(-oracle, reason_levels=levels).cf_operator_accuracy == 0.0
        assert report(torch.zeros_like(oracle), reason_levels=levels).cf_operator_accuracy == 0.5
        # the operator's severities, not the hidden cost: road above grass at level 3 adds the grass-road pair
        assert report(oracle, reason_levels={**levels, "road": 3}).cf_operator_pairs == 3 * len(anns)
        # without levels every rejection is level 1: no pair among three rejected candidates
        plain = report(oracle)
        assert plain.cf_operator_pairs == 0 and math.isnan(plain.cf_operator_accuracy)


class TestActive:
    def test_select(self) -> None:
        assert select_for_annotation(np.array([0.2, 0.3]), 1.0, 5).tolist() == []
        assert select_for_annotation(np.array([2.0, 5.0, 3.0]), 1.0, 5).tolist() == [1, 2, 0]

    def test_counterfactual_visits_from_the_store(self, street_demos, tmp_path) -> None:
        store = AnnotationStore(tmp_path)
        w = street_demos.windows[2]
        bad = w.path_ego + [0.0, 1.0]
        store.save(Annotation(w.sequence, w.frame, (w.path_ego, bad, w.path_ego + [0, -0.5]), np.array([GOOD, BAD, GOOD])))
        v, has = counterfactual_visits(street_demos, store)
        assert has.tolist() == [False, False, True, False, False, False]
        assert float(v[2].sum()) > 0 and float(v[[0, 1, 3, 4, 5]].abs().sum()) == 0
        cols = v[2].nonzero()[:, 1].unique().tolist()
        assert cols == [11]  # 1 m to the left of column 16 = 5 cells

    def test_counterfactual_visits_can_leave_out_the_shared_stem(self, street_demos, tmp_path) -> None:
        store = AnnotationStore(tmp_path)
        w = street_demos.windows[1]
        e = w.path_ego
        branch = e.copy()
        branch[len(e) // 2 :, 1] += 1.0  # follows the expert for half its length, then 1 m to the left
        store.save(Annotation(w.sequence, w.frame, (e, branch), np.array([GOOD, BAD])))
        full, _ = counterfactual_visits(street_demos, store)
        own, _ = counterfactual_visits(street_demos, store, expert_margin_cells=0)
        wide, has = counterfactual_visits(street_demos, store, expert_margin_cells=1)
        expert = street_demos.expert_visits[1] > 0
        assert float(full[1][expert].sum()) > 0  # the reference counts the shared stem as rejected
        assert float(own[1][expert].sum()) == 0 and torch.equal(own[1][~expert], full[1][~expert])
        assert 0 < float(wide[1].sum()) < float(own[1].sum()) and bool(has[1])
        with pytest.raises(ValueError, match="expert_margin_cells"):
            counterfactual_visits(street_demos, store, expert_margin_cells=-1)

    def test_phases_one_to_three(self, street_demos, street_crop, tmp_path) -> None:
        base = get_reward_preset("lab", quick=True)
        cfg = dataclasses.replace(
            base, msfcn=TINY, irl=dataclasses.replace(FAST, epochs=1),
            active=dataclasses.replace(base.active, rounds=1, phase1_epochs=1, phase3_epochs=1, select_hausdorff_m=-1.0, max_selected=3),
        )  # fmt: skip
        assert isinstance(cfg, RewardConfig)
        store = AnnotationStore(tmp_path / "store")
        res = run_active_learning(street_demos, cfg, store, generator=torch.Generator().manual_seed(0),
                                  rng=np.random.default_rng(0), annotator=WorldAnnotator(lambda a: street_crop, cfg.annotator), out_dir=tmp_path)  # fmt: skip
        assert len(res.rounds) == 1 and len(res.rounds[0].selected) == 3 and len(store) == 3
        assert res.rounds[0].deviation_m.shape == (len(street_demos),)
        assert (tmp_path / "phase1" / "reward.safetensors").is_file() and (tmp_path / "round0" / "reward.json").is_file()
        assert res.final is res.rounds[0].train and res.final.model is not res.phase1.model
        # each phase trained with its own gradient-penalty weight (the lab preset: Phase I the paper's 1, Phase III 0.01)
        stored = {p: json.loads((tmp_path / p / "reward.json").read_text())["extra"]["irl"] for p in ("phase1", "round0")}
        assert stored["phase1"]["grad_penalty_weight"] == FAST.grad_penalty_weight == 1.0
        assert stored["round0"]["grad_penalty_weight"] == base.active.phase3_grad_penalty_weight == 0.01
        assert stored["phase1"]["alpha"] == 0.0 and stored["round0"]["alpha"] == base.active.phase3_alpha

    def test_phase3_settings(self) -> None:
        lab, paper = get_reward_preset("lab", quick=False), get_reward_preset("paper", quick=False)
        p1, p3 = phase1_irl(lab), phase3_irl(lab)
        assert (p1.grad_penalty_weight, p3.grad_penalty_weight) == (1.0, 0.01)
        assert (p1.alpha, p3.alpha, p3.epochs, phase3_irl(lab, epochs=2).epochs) == (0.0, 0.0, lab.active.phase3_epochs, 2)
        # every other field is cfg.irl's: only alpha, epochs and the penalty weight differ
        assert dataclasses.replace(p3, grad_penalty_weight=1.0, alpha=lab.irl.alpha, epochs=lab.irl.epochs) == lab.irl
        assert phase3_irl(paper).grad_penalty_weight == paper.irl.grad_penalty_weight == 1.0  # None: Phase I's weight
        enc = phase3_irl(lab.for_encoder_inputs())
        assert enc.grad_penalty_weight == 1.0 and enc.cf_rank_per_cell  # on y_bev: Phase I's weight, means per cell
        assert not lab.irl.cf_rank_per_cell and lab.for_encoder_inputs().msfcn == lab.msfcn
        with pytest.raises(ValueError, match="phase3_grad_penalty_weight"):
            dataclasses.replace(lab.active, phase3_grad_penalty_weight=-0.1)

    def test_the_policys_own_path_is_labelled_and_appended(self, street_demos, street_crop, tmp_path) -> None:
        cfg = get_reward_preset("lab", quick=True)
        store = AnnotationStore(tmp_path / "store")
        rng = np.random.default_rng(0)
        annotate_windows(street_demos, np.array([0, 1, 2]), cfg, store, rng, annotator=WorldAnnotator(lambda a: street_crop, cfg.annotator))
        w = street_demos.windows
        e = [win.path_ego for win in w]
        human = Annotation(w[4].sequence, w[4].frame, (e[4], e[4] + [0.0, -1.5]), np.array([GOOD, BAD]), annotator="human")
        store.save(human)
        before = {k: store.load(w[k].sequence, w[k].frame) for k in (0, 1, 2, 4)}
        # window 0: 1.5 m to the left is the road; 1: the expert's own path; 2: 0.2 m right, still the sidewalk;
        # 3: not annotated; 4: a person's labels
        paths = [e[0] + [0.0, 1.5], e[1], e[2] + [0.0, -0.2], e[3] + [0.0, 1.5], e[4] + [0.0, 1.5], e[5]]
        idx = np.arange(6)
        assert annotate_policy_paths(street_demos, idx, paths, store, annotator=WorldAnnotator(lambda a: street_crop, cfg.annotator)) == 2
        a0, a2 = store.load(w[0].sequence, w[0].frame), store.load(w[2].sequence, w[2].frame)
        assert len(a0.trajectories) == len(before[0].trajectories) + 1 and np.array_equal(a0.trajectories[-1], paths[0])
        assert a0.labels[-1] == BAD and "road" in a0.reasons[-1]
        assert a2.labels[-1] == GOOD and a2.reasons[-1] == ()
        assert np.array_equal(a0.labels[:-1], before[0].labels)  # the earlier labels are kept
        for k in (1, 4):
            assert len(store.load(w[k].sequence, w[k].frame).trajectories) == len(before[k].trajectories)
        assert (w[3].sequence, w[3].frame) not in store
        assert annotate_policy_paths(street_demos, idx, paths, store, annotator=WorldAnnotator(lambda a: street_crop, cfg.annotator)) == 0  # once

    def test_phase_two_with_policy_candidates(self, street_demos, street_crop, tmp_path) -> None:
        base = get_reward_preset("lab", quick=True)
        active = dataclasses.replace(base.active, rounds=1, phase1_epochs=1, phase3_epochs=1, select_hausdorff_m=-1.0,
                                     max_selected=3, policy_candidates=True)  # fmt: skip
        cfg = dataclasses.replace(base, msfcn=TINY, irl=dataclasses.replace(FAST, epochs=1), active=active)
        store = AnnotationStore(tmp_path / "store")
        res = run_active_learning(street_demos, cfg, store, generator=torch.Generator().manual_seed(0),
                                  rng=np.random.default_rng(0), annotator=WorldAnnotator(lambda a: street_crop, cfg.annotator))  # fmt: skip
        k = cfg.counterfactuals.num
        sizes = [len(store.load(*key).trajectories) for key in res.rounds[0].selected]
        assert len(sizes) == 3 and all(n in (k + 1, k + 2) for n in sizes) and max(sizes) == k + 2

    def test_warm_phase_three_starts_from_phase_one_and_leaves_it_alone(self, street_demos, street_crop, tmp_path) -> None:
        base = get_reward_preset("lab", quick=True)
        active = dataclasses.replace(base.active, rounds=1, phase1_epochs=1, phase3_epochs=1, select_hausdorff_m=-1.0,
                                     max_selected=3, phase3_init="warm")  # fmt: skip
        cfg = dataclasses.replace(base, msfcn=TINY, irl=dataclasses.replace(FAST, epochs=1, lr=1e-5), active=active)
        res = run_active_learning(street_demos, cfg, AnnotationStore(tmp_path / "store"), generator=torch.Generator().manual_seed(0),
                                  rng=np.random.default_rng(0), annotator=WorldAnnotator(lambda a: street_crop, cfg.annotator))  # fmt: skip
        p1 = predict_reward(res.phase1.model, street_demos.features)
        p3 = predict_reward(res.final.model, street_demos.features)
        scratch = predict_reward(MultiScaleFCN(street_demos.features.shape[1], TINY), street_demos.features)
        # a tiny learning rate: the warm Phase III stays next to Phase I, far from any fresh network
        assert 0 < float((p3 - p1).abs().max()) < 0.1 * float((scratch - p1).abs().max())
        irl1 = dataclasses.replace(cfg.irl, alpha=0.0, epochs=1)
        alone = train_reward_model(street_demos, irl1, TINY, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(p1, predict_reward(alone.model, street_demos.features), rtol=0, atol=0)  # not mutated
        with pytest.raises(ValueError, match="phase3_init"):
            dataclasses.replace(base.active, phase3_init="phase1")


class TestNormOptions:
    @pytest.mark.parametrize("norm", ["group", "none"])
    def test_no_batchnorm_anywhere(self, norm: str) -> None:
        net = MultiScaleFCN(5, dataclasses.replace(TINY, norm=norm, output="linear"))
        assert not any(isinstance(m, nn.BatchNorm2d) for m in net.modules())
        # batch-independent: a sample's reward does not depend on the other samples of its batch
        x = torch.randn(3, 5, 8, 8)
        net.train()
        with torch.no_grad():
            torch.testing.assert_close(net(x)[:1], net(x[:1]))

    def test_bad_norm(self) -> None:
        with pytest.raises(ValueError, match="norm"):
            MsfcnConfig(norm="layer")


class TestReasonWeights:
    def test_weights_scale_each_bad_trajectory(self, street_demos, tmp_path) -> None:
        w = street_demos.windows[0]
        a = np.stack([np.linspace(0, 2.0, 20), np.full(20, 1.0)], -1)
        b = np.stack([np.linspace(0, 2.0, 20), np.full(20, -1.0)], -1)
        store = AnnotationStore(tmp_path)
        store.save(Annotation(w.sequence, w.frame, (w.path_ego, a, b), np.array([GOOD, BAD, BAD]),
                              reasons=((), ("road",), ("costly",))))  # fmt: skip
        plain, has = counterfactual_visits(street_demos, store)
        weighted, has_w = counterfactual_visits(street_demos, store, reason_weights={"costly": 0.25})
        from creste_lab.reward.demos import rasterise_path

        ra, rb = rasterise_path(a, street_demos.grid), rasterise_path(b, street_demos.grid)
        torch.testing.assert_close(plain[0], ra + rb)
        torch.testing.assert_close(weighted[0], ra + 0.25 * rb)
        assert bool(has[0]) and bool(has_w[0]) and not bool(has[1:].any())


class TestResume:
    def test_killed_run_resumes_to_the_same_weights(self, street_demos, tmp_path) -> None:
        """3 epochs in one go == 1 epoch (the 'killed' run), then the same command with 3 epochs resumed."""
        net = dataclasses.replace(TINY, norm="none", output="linear")
        cfg = dataclasses.replace(FAST, epochs=3)
        full = train_reward_model(street_demos, cfg, net, generator=torch.Generator().manual_seed(4), out_dir=tmp_path / "a")
        train_reward_model(street_demos, dataclasses.replace(cfg, epochs=1), net,
                           generator=torch.Generator().manual_seed(4), out_dir=tmp_path / "b")  # fmt: skip
        resumed = train_reward_model(street_demos, cfg, net, generator=torch.Generator().manual_seed(4),
                                     out_dir=tmp_path / "b")  # fmt: skip
        for (k, a), b in zip(full.model.state_dict().items(), resumed.model.state_dict().values()):
            torch.testing.assert_close(a, b, msg=k)
        assert [h["epoch"] for h in resumed.history] == [0.0, 1.0, 2.0]
        with pytest.raises(ValueError, match="other settings"):
            train_reward_model(street_demos, dataclasses.replace(cfg, lr=0.5), net,
                               generator=torch.Generator().manual_seed(4), out_dir=tmp_path / "b")  # fmt: skip
        # new counterfactual labels are new data: the finished state is not reused, training starts afresh
        cf = torch.zeros_like(street_demos.expert_visits)
        H, W = cf.shape[-2:]
        cf[:, H // 2 : H // 2 + 2, W // 2 - 4 : W // 2 - 1] = 1.0  # inside the FOV, beside the expert
        again = train_reward_model(street_demos, dataclasses.replace(cfg, alpha=0.5), net, cf_visits=cf,
                                   generator=torch.Generator().manual_seed(4), out_dir=tmp_path / "c")  # fmt: skip
        fresh = train_reward_model(street_demos, dataclasses.replace(cfg, alpha=0.5), net,
                                   cf_visits=cf.roll(5, dims=-1), generator=torch.Generator().manual_seed(4),
                                   out_dir=tmp_path / "c")  # fmt: skip
        assert len(fresh.history) == 3 and len(again.history) == 3
        assert any(not torch.equal(a, b) for a, b in zip(again.model.state_dict().values(), fresh.model.state_dict().values()))


def test_half_precision_features_train_and_predict_as_their_float32_copy(street_demos):
    half = dataclasses.replace(street_demos, features=street_demos.features.half())
    full = dataclasses.replace(street_demos, features=half.features.float())  # the same values in fp32
    a = train_reward_model(half, FAST, TINY, generator=torch.Generator().manual_seed(0)).model
    b = train_reward_model(full, FAST, TINY, generator=torch.Generator().manual_seed(0)).model
    for (name, p), q in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(p, q), name
    assert torch.equal(predict_reward(a, half.features), predict_reward(b, full.features))
    with pytest.raises(ValueError, match="float32 or float16"):
        dataclasses.replace(street_demos, features=street_demos.features.to(torch.float64))
