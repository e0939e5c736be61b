"""Held-out study of the learned reward: Phase I vs Phase III against baselines, over seeds.

Run ``python benchmarks/reward_heldout.py`` (defaults: the ``lab`` preset, its demonstration settings,
3 seeds). For every seed it runs CREStE's active loop on ground-truth BEV inputs of the training areas —
Phase I (MaxEnt IRL, α = 0), Phase II (the simulated operator labels counterfactuals around the
windows whose plan strays from the expert) and Phase III (retrain from scratch with the preset's counterfactual
term: for ``lab`` the ranking term with α = 0, for ``paper`` α = 0.5) — and scores
both rewards on the held-out areas, beside the untrained network, the zero reward and the oracle
(−hidden cost) on the same windows:

- cost ranking agreement within a frame and pooled (:func:`creste_lab.reward.evaluate.cost_ranking`),
  and per class pair;
- counterfactual ranking accuracy on freshly generated, simulator-labelled held-out candidates (against the
  expert, ``cf_acc`` / ``cf_surface``; among themselves by hidden cost, ``cf_between``, and by the operator's
  severities, ``cf_operator``), expert match rate and regret of the planned paths
  (:func:`creste_lab.reward.evaluate.evaluate_reward`).

It prints the CPU, a markdown table (mean and the range over seeds) and writes ``--out`` (JSON with every
seed's numbers). Training state is kept under ``--work`` so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from creste_lab.commands.reward import _heldout_annotations
from creste_lab.config import get_preset
from creste_lab.reward.active import phase1_irl, run_active_learning
from creste_lab.reward.annotations import AnnotationStore
from creste_lab.reward.annotator import WorldAnnotator
from creste_lab.reward.config import get_reward_preset, reward_grid
from creste_lab.reward.evaluate import (
    OPERATOR_LEVELS,
    cost_ranking,
    evaluate_reward,
    oracle_reward,
    planner_class_cost,
    ranking_by_cell_kind,
)
from creste_lab.reward.msfcn import MultiScaleFCN
from creste_lab.reward.train import load_checkpoint, predict_reward, train_reward_model
from creste_lab.sim.areas import area_names
from creste_lab.sim.demos import build_demo_set, cached_world


def _cpu() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _score(reward: torch.Tensor, held, cfg, anns, calibration: tuple[float, float] | None = None) -> dict:
    rk = cost_ranking(reward, held, cached_world)
    kinds = ranking_by_cell_kind(reward, held, cached_world)  # where the within-frame pairs are lost
    ev = evaluate_reward(reward, held, cfg.irl, cached_world, annotations=anns, reason_levels=OPERATOR_LEVELS)
    out = {"within": rk.within_frame, "pooled": rk.pooled, "pairs": rk.per_pair, "group_cost": rk.group_mean_cost,
           "cf_acc": ev.cf_ranking_accuracy, "cf_surface": ev.cf_surface_accuracy, "cf_surface_pairs": ev.cf_surface_pairs,
           "cf_between": ev.cf_between_accuracy, "cf_between_pairs": ev.cf_between_pairs,
           "cf_operator": ev.cf_operator_accuracy, "cf_operator_pairs": ev.cf_operator_pairs,
           "match": ev.expert_match_rate, "regret": ev.mean_regret, "lethal": ev.lethal_rate,
           "kinds": {k: {"share": v.share, "concordance": v.concordance, "lost": v.lost} for k, v in kinds.items()}}  # fmt: skip
    if calibration is not None:  # the class costs as the arc planner reads them, and the grass premium
        planner = planner_class_cost(reward, held, cached_world, calibration)
        out.update(planner_cost=planner,  # NaN where the held-out cells lack grass or paving
                   grass_premium=planner.get("grass", float("nan")) - planner.get("paved", float("nan")))
    return out


def _score_model(model, held, cfg, anns) -> dict:
    """:func:`_score` of a trained network, with its stored cost calibration."""
    return _score(predict_reward(model, held.features), held, cfg, anns, getattr(model, "cost_calibration", None))


def heldout_windows(cfg, demos_cfg, n: int = 300):
    """The held-out windows every reward is scored on (kaisaniemi, siltasaari; 4 routes per area, seed 1000) and
    their simulator-labelled candidates: ``(DemoSet, annotations)``."""
    spec = reward_grid(get_preset("lab").bev)
    held = build_demo_set(area_names("heldout"), spec, dataclasses.replace(demos_cfg, routes_per_area=4), seed=1000,
                          max_windows=n, rng=np.random.default_rng(1000))  # fmt: skip
    return held, _heldout_annotations(held, cfg, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--routes-per-area", type=int, default=None, help="default: the preset's")
    ap.add_argument("--max-windows", type=int, default=None, help="cap on training windows")
    ap.add_argument("--heldout-windows", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=None, help="Phase I and III epochs (default: the preset's)")
    ap.add_argument("--select", type=int, default=None, help="Phase II windows (default: the preset's)")
    ap.add_argument("--select-hausdorff", type=float, default=None,
                    help="Phase II annotates windows whose plan strays farther than this, metres (default: the preset's)")
    ap.add_argument("--cf-expert-margin", type=int, default=None,
                    help="leave the cells within this many cells of the expert out of the rejected rasters (default: the preset's)")
    ap.add_argument("--phase3-init", choices=("scratch", "warm"), default=None,
                    help="Phase III from a fresh network or from Phase I (default: the preset's)")
    ap.add_argument("--phase3-alpha", type=float, default=None, help="alpha of Phase III (default: the preset's)")
    ap.add_argument("--grad-penalty", type=float, default=None,
                    help="IrlConfig.grad_penalty_weight of both phases (default: the preset's)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path.home() / ".cache" / "creste_lab" / "reward_heldout")
    ap.add_argument("--out", type=Path, default=Path("reward_heldout.json"))
    ap.add_argument("--phase1-only", action="store_true",
                    help="train and score Phase I only (writes --work/seed*/phase1 and an empty annotation store, the "
                         "inputs of reward_phase3_variants.py --select); a seed whose phase1 exists is loaded, not "
                         "retrained")
    ap.add_argument("--score-only", action="store_true",
                    help="score the checkpoints already under --work/seed*/{phase1,round0} without training")  # fmt: skip
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"CPU {_cpu()}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    cfg = get_reward_preset("lab", quick=False)
    demos_cfg = cfg.demos if args.routes_per_area is None else dataclasses.replace(cfg.demos, routes_per_area=args.routes_per_area)
    active = cfg.active
    if args.epochs is not None:
        active = dataclasses.replace(active, phase1_epochs=args.epochs, phase3_epochs=args.epochs)
    if args.select is not None:
        active = dataclasses.replace(active, max_selected=args.select)
    if args.select_hausdorff is not None:
        active = dataclasses.replace(active, select_hausdorff_m=args.select_hausdorff)
    if args.phase3_alpha is not None:
        active = dataclasses.replace(active, phase3_alpha=args.phase3_alpha)
    if args.phase3_init is not None:
        active = dataclasses.replace(active, phase3_init=args.phase3_init)
    if args.cf_expert_margin is not None:
        active = dataclasses.replace(active, cf_expert_margin_cells=args.cf_expert_margin)
    irl = cfg.irl
    if args.grad_penalty is not None:  # both phases: Phase III's own weight (ActiveConfig) no longer overrides it
        irl = dataclasses.replace(cfg.irl, grad_penalty_weight=args.grad_penalty)
        active = dataclasses.replace(active, phase3_grad_penalty_weight=None)
    cfg = dataclasses.replace(cfg, demos=demos_cfg, active=active, irl=irl)
    spec = reward_grid(get_preset("lab").bev)
    t0 = time.perf_counter()
    held, anns = heldout_windows(cfg, demos_cfg, args.heldout_windows)
    results: dict[str, list[dict]] = {"oracle": [_score(oracle_reward(held), held, cfg, anns)],
                                      "zero": [_score(torch.zeros_like(held.cost), held, cfg, anns)]}  # fmt: skip
    print(f"{len(held)} held-out windows ({time.perf_counter() - t0:.0f} s)")
    for seed in args.seeds:
        work = args.work / f"seed{seed}"
        if args.score_only:
            torch.manual_seed(seed)
            untrained = MultiScaleFCN(held.features.shape[1], cfg.msfcn).eval()
            results.setdefault("untrained", []).append(_score(predict_reward(untrained, held.features), held, cfg, anns))
            for name, sub in (("phase1", "phase1"), ("phase3", "round0")):
                results.setdefault(name, []).append(_score_model(load_checkpoint(work / sub), held, cfg, anns))
            print(f"seed {seed}: phase1 {results['phase1'][-1]['cf_surface']:.3f} phase3 {results['phase3'][-1]['cf_surface']:.3f} "
                  "(counterfactual surface accuracy)", flush=True)  # fmt: skip
            args.out.write_text(json.dumps(results, indent=1, default=float))
            continue
        train = build_demo_set(area_names("train"), spec, demos_cfg, seed=seed, max_windows=args.max_windows,
                               rng=np.random.default_rng(seed))  # fmt: skip
        torch.manual_seed(seed)
        untrained = MultiScaleFCN(train.features.shape[1], cfg.msfcn).eval()
        results.setdefault("untrained", []).append(_score(predict_reward(untrained, held.features), held, cfg, anns))
        t = time.perf_counter()
        if args.phase1_only:
            if (work / "phase1").exists():
                model = load_checkpoint(work / "phase1")
            else:
                model = train_reward_model(train, phase1_irl(cfg), cfg.msfcn,
                                           generator=torch.Generator().manual_seed(seed), out_dir=work / "phase1",
                                           progress=True).model  # fmt: skip
            (work / "annotations").mkdir(parents=True, exist_ok=True)
            s = _score_model(model, held, cfg, anns)
            s.update(windows=len(train), minutes=(time.perf_counter() - t) / 60)
            results.setdefault("phase1", []).append(s)
            print(f"seed {seed}: {len(train)} windows; phase1 {s['within']:.3f} (within-frame ranking)", flush=True)
            args.out.write_text(json.dumps(results, indent=1, default=float))
            continue
        res = run_active_learning(train, cfg, AnnotationStore(work / "annotations"),
                                  generator=torch.Generator().manual_seed(seed), rng=np.random.default_rng(seed),
                                  out_dir=work, annotator=WorldAnnotator(cached_world, cfg.annotator), progress=True)  # fmt: skip
        minutes = (time.perf_counter() - t) / 60
        for name, model in (("phase1", res.phase1.model), ("phase3", res.final.model)):
            s = _score_model(model, held, cfg, anns)
            s.update(windows=len(train), minutes=minutes, selected=len(res.rounds[0].selected) if res.rounds else 0)
            results.setdefault(name, []).append(s)
        print(f"seed {seed}: {len(train)} windows, {minutes:.1f} min; phase1 {results['phase1'][-1]['within']:.3f} "
              f"phase3 {results['phase3'][-1]['within']:.3f} (within-frame ranking)", flush=True)
        args.out.write_text(json.dumps(results, indent=1, default=float))
    cols = ("within", "pooled", "cf_acc", "cf_surface", "cf_between", "cf_operator", "match", "regret")
    print("\n| reward | " + " | ".join(cols) + " |\n|---|" + "---|" * len(cols))
    for name, runs in results.items():
        cells = []
        for c in cols:
            v = np.array([r[c] for r in runs], dtype=float)
            cells.append(f"{np.nanmean(v):.3f}" + (f" [{np.nanmin(v):.3f}, {np.nanmax(v):.3f}]" if len(v) > 1 else ""))
        print(f"| {name} | " + " | ".join(cells) + " |")
    pairs = list(results["oracle"][0]["pairs"])
    print("\n| reward | " + " | ".join(pairs) + " |\n|---|" + "---|" * len(pairs))
    for name, runs in results.items():
        print(f"| {name} | " + " | ".join(f"{np.nanmean([r['pairs'][p] for r in runs]):.3f}" for p in pairs) + " |")
    last = list(results)[-1]  # where its within-frame pairs are lost (reward.evaluate.ranking_by_cell_kind)
    lost = {k: np.mean([r["kinds"].get(k, {"lost": 0.0})["lost"] for r in results[last]]) for k in results[last][0]["kinds"]}
    print(f"\n| pair of cells ({last}) | share | concordance | lost |\n|---|---|---|---|")
    for k in sorted(lost, key=lost.get, reverse=True)[:8]:
        share = np.mean([r["kinds"][k]["share"] for r in results[last] if k in r["kinds"]])
        conc = np.mean([r["kinds"][k]["concordance"] for r in results[last] if k in r["kinds"]])
        print(f"| {k} | {share:.3f} | {conc:.3f} | {lost[k]:.4f} |")


if __name__ == "__main__":
    main()
