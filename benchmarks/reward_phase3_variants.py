"""Phase III alone, on the cached Phase I windows and labels of ``reward_heldout.py``: one change at a time.

Run ``python benchmarks/reward_heldout.py --epochs 4 --routes-per-area 4 --select-hausdorff 1.0`` first (it leaves
``--work/seed{S}/{phase1,annotations}``), then for example::

    python benchmarks/reward_phase3_variants.py --seed 1 --init 11 --out s1_init11.json      # another initialisation
    python benchmarks/reward_phase3_variants.py --seed 1 --repeat 8 --out s1_r8.json         # labelled windows 8x
    python benchmarks/reward_phase3_variants.py --seed 1 --costly 0 --out s1_c0.json         # costly detours weigh 0
    python benchmarks/reward_phase3_variants.py --seed 1 --offset-per-m 0.4 --store S1_CONE --out s1_cone.json
    python benchmarks/reward_phase3_variants.py --seed 1 --select 400 --store S1_400 --out s1_400.json
    python benchmarks/reward_phase3_variants.py --seed 1 --select 400 --store S1_400 --rank-between 0 --out s1_B.json

Each run rebuilds the seed's training windows and the 300 held-out windows exactly as ``reward_heldout.py`` does,
trains Phase III from scratch (the lab preset's Phase III settings, ``creste_lab.reward.active.phase3_irl``,
4 epochs, initialisation ``torch.Generator().manual_seed(init)``, ``init`` = seed by default) and writes the held-out
scores of ``reward_heldout.py`` to ``--out``. The lab preset's Phase III is now the ranking term with severity pairs
(α = 0);
the α-mix runs of the diagnosis log are ``--alpha 0.5 --rank-weight 0``. It also prints
where the rejected candidates put their weight: the share of ρ_S inside the field of view and, by the first static
class present in a cell, its share per class. The log of the study is in
``docs/experiments/2026-12-17-phase3-diagnosis.md`` and ``docs/experiments/2026-12-17-ranking-term.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from reward_heldout import _score_model, heldout_windows  # benchmarks/ is the script's folder

from creste_lab.config import get_preset
from creste_lab.reward.active import (
    annotate_policy_paths,
    annotate_windows,
    counterfactual_paths,
    counterfactual_visits,
    phase3_irl,
    select_for_annotation,
)
from creste_lab.reward.annotations import BAD, AnnotationStore
from creste_lab.reward.annotator import SimulatedAnnotator, WorldAnnotator
from creste_lab.reward.bev_inputs import STATIC_CLASSES
from creste_lab.reward.config import AnnotatorConfig, get_reward_preset, reward_grid
from creste_lab.reward.demos import ego_to_world
from creste_lab.reward.evaluate import path_deviation, planned_paths
from creste_lab.reward.train import load_checkpoint, predict_reward, train_reward_model
from creste_lab.sim.areas import area_names
from creste_lab.sim.demos import build_demo_set, cached_world


def _rho_s_shares(visits: torch.Tensor, has: torch.Tensor, features: torch.Tensor, fov: np.ndarray) -> dict:
    """Share of ρ_S inside the FOV, and per static class (first class present in a cell) of the part inside."""
    idx = torch.nonzero(has).flatten()
    v = visits[idx]
    m = torch.from_numpy(fov).float()
    inside = (v * m).sum()
    cls = features[idx, : len(STATIC_CLASSES)].argmax(1)
    per = {c.name: float((v * m * (cls == k)).sum() / inside) for k, c in enumerate(STATIC_CLASSES)}
    return {"in_fov": float(inside / v.sum()), "by_class": {k: round(x, 3) for k, x in per.items() if x > 0.005}}


def _mark_offpath(train, store: AnnotationStore, run_m: float) -> int:
    """Add ``"offpath"`` to the reasons of the store's rejections that the operator's grass rule flags."""
    judges: dict[str, SimulatedAnnotator] = {}
    marked = 0
    for k in range(len(train)):
        w = train.windows[k]
        if (w.sequence, w.frame) not in store:
            continue
        ann = store.load(w.sequence, w.frame)
        op = judges.setdefault(w.area, SimulatedAnnotator(cached_world(w.area), AnnotatorConfig(offpath_run_m=run_m)))
        expert = ego_to_world(ann.pose_xyyaw, ann.expert)
        reasons = list(ann.reasons)
        for j in range(1, len(reasons)):
            if ann.labels[j] == BAD and "offpath" not in reasons[j]:
                if "offpath" in op.judge(ego_to_world(ann.pose_xyyaw, ann.trajectories[j]), expert).reasons:
                    reasons[j] = (*reasons[j], "offpath")
                    marked += 1
        if reasons != list(ann.reasons):
            store.save(dataclasses.replace(ann, reasons=tuple(reasons)))
    return marked


def _reason_map(ap: argparse.ArgumentParser, flag: str, spec: str, cast) -> dict:
    """``"costly=0.25,offpath=0.5"`` → ``{"costly": 0.25, "offpath": 0.5}`` (values through ``cast``); a malformed
    list is a usage error naming ``flag``."""
    try:
        return {k: cast(v) for k, v in (item.split("=") for item in spec.split(","))}
    except ValueError:
        ap.error(f"{flag}: expected reason=value,..., got {spec!r}")


def _order_costly(train, store, operator: WorldAnnotator, weights, reason_levels, levels, bin_width: float) -> None:
    """Raise each level-1 rejection by ``q / 20`` (q = its cost-ratio bin, < 20) in place, so the ranking term's
    between pairs order two costly detours of a window by the operator's own cost."""
    from creste_lab.reward.active import _rejected  # the rows counterfactual_paths laid out, in its order

    anns = store.load_many([train.key(k) for k in range(len(train))])
    bins = []
    for k in range(len(train)):
        ann = anns.get(train.key(k))
        if ann is None:
            continue
        rows = [row for row in _rejected(ann, weights, reason_levels) if row[1] > 0]
        for j, (t, _, level) in enumerate(rows):
            if level != 1:
                continue
            d = operator.judge(train.windows[k], t, ann.trajectories[0])
            q = min(19, int((d.cost / d.expert_cost - 1.0) / bin_width)) if np.isfinite(d.cost) else 19
            levels[k, j] = 1 + max(q, 0) / 20
            bins.append(q)
    print(f"costly rejections ordered by cost ratio: {len(bins)}, bins {np.bincount(np.clip(bins, 0, 19)).tolist()}",
          flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, required=True, help="the reward_heldout.py seed whose windows and labels to use")
    ap.add_argument("--work", type=Path, default=Path.home() / ".cache" / "creste_lab" / "reward_heldout")
    ap.add_argument("--init", type=int, default=None, help="initialisation seed of Phase III (default: --seed)")
    ap.add_argument("--repeat", type=int, default=1, help="draw every window with a counterfactual this many times per epoch")
    ap.add_argument("--costly", type=float, default=None, help="weight of 'costly' rejections (default: the preset's)")
    ap.add_argument("--expert-margin", type=int, default=None, help="cf_expert_margin_cells (default: none)")
    ap.add_argument("--offset-per-m", type=float, default=None,
                    help="relabel the same windows with candidates of CounterfactualConfig.offset_per_m (needs --store)")
    ap.add_argument("--select", type=int, default=None,
                    help="label the N windows whose Phase I plan strays farthest, the seed's labels kept (needs --store)")
    ap.add_argument("--store", type=Path, default=None, help="annotation store written by --offset-per-m / --select")
    ap.add_argument("--alpha", type=float, default=None, help="alpha of Phase III (default: the preset's)")
    ap.add_argument("--rank-weight", type=float, default=None,
                    help="IrlConfig.cf_rank_weight: per-trajectory ranking term on the rejected candidates (default: the preset's)")
    ap.add_argument("--rank-temperature", type=float, default=None, help="IrlConfig.cf_rank_temperature (default: the preset's)")
    ap.add_argument("--rank-between", type=float, default=None,
                    help="IrlConfig.cf_rank_between_weight: pairs of rejected candidates ordered by severity (default: the preset's)")
    ap.add_argument("--rank-push", choices=("both", "worse", "exclusive"), default=None,
                    help="IrlConfig.cf_rank_between_push (default: the preset's)")
    ap.add_argument("--rank-raise", type=float, default=None,
                    help="IrlConfig.cf_rank_between_raise, with --rank-push exclusive (default: the preset's)")
    ap.add_argument("--rank-margin", type=float, default=None, help="IrlConfig.cf_rank_margin (default: the preset's)")
    ap.add_argument("--rank-per-cell", type=int, choices=(0, 1), default=None,
                    help="IrlConfig.cf_rank_per_cell (default: the preset's)")
    ap.add_argument("--rank-shift", type=int, choices=(0, 1), default=None, help="IrlConfig.cf_rank_shift (default: the preset's)")
    ap.add_argument("--policy-candidates", action="store_true",
                    help="add the seed's Phase I planned path to each labelled window (ActiveConfig.policy_candidates); "
                         "needs --select and a --store (copy the plain selection's store there first to keep its labels)")
    ap.add_argument("--offpath-run", type=float, default=None,
                    help="AnnotatorConfig.offpath_run_m: add 'offpath' to the reasons of the stored rejections that stay "
                         "longer than this on grass or dirt beside paving (labels unchanged); needs a --store (copy "
                         "the plain selection's store there first)")
    ap.add_argument("--reason-weights", default=None,
                    help="ActiveConfig.reason_weights as reason=weight,... (e.g. costly=0.25,offpath=0.5; default: the "
                         "preset's, then --costly)")
    ap.add_argument("--reason-levels", default=None,
                    help="ActiveConfig.reason_levels as reason=level,... (e.g. costly=1,offpath=2,road=3,lethal=3; "
                         "default: the preset's)")
    ap.add_argument("--cost-order", type=float, default=None,
                    help="order the 'costly'-only rejections of a window among themselves by the operator's cost ratio "
                         "to the expert, in bins of this width (e.g. 0.1; default: off)")
    ap.add_argument("--warm", action="store_true", help="start Phase III from the seed's Phase I network (default: from scratch)")
    ap.add_argument("--smooth", type=float, default=None, help="IrlConfig.smooth_weight (default: the preset's)")
    ap.add_argument("--grad-penalty", type=float, default=None,
                    help="IrlConfig.grad_penalty_weight of Phase III (default: the preset's Phase III weight)")
    ap.add_argument("--epochs", type=int, default=4, help="Phase III epochs")
    ap.add_argument("--save", type=Path, default=None, help="write the Phase III checkpoint here")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    if (args.offset_per_m is not None or args.select is not None) and args.store is None:
        ap.error("--offset-per-m and --select write a new annotation store: give --store")
    torch.set_num_threads(1)
    cfg = get_reward_preset("lab", quick=False)
    demos_cfg = dataclasses.replace(cfg.demos, routes_per_area=4)
    spec = reward_grid(get_preset("lab").bev)
    t0 = time.perf_counter()
    held, anns = heldout_windows(cfg, demos_cfg)
    train = build_demo_set(area_names("train"), spec, demos_cfg, seed=args.seed, rng=np.random.default_rng(args.seed))
    print(f"{len(train)} training, {len(held)} held-out windows ({time.perf_counter() - t0:.0f} s)", flush=True)
    seed_dir = args.work / f"seed{args.seed}"
    store = AnnotationStore(seed_dir / "annotations")
    if args.select is not None:
        if not args.store.exists():
            shutil.copytree(store.root, args.store)
        phase1 = load_checkpoint(seed_dir / "phase1")
        planned, _ = planned_paths(predict_reward(phase1, train.features), train, cfg.irl)
        dev = path_deviation(planned, train)
        store = AnnotationStore(args.store)
        chosen = select_for_annotation(dev, -1.0, args.select)
        n = annotate_windows(train, chosen, cfg, store, np.random.default_rng(args.seed + 100),
                             annotator=WorldAnnotator(cached_world, cfg.annotator))
        print(f"{args.select} windows labelled ({n} new; {int((dev > 1.0).sum())} stray > 1 m)", flush=True)
        if args.policy_candidates:
            n = annotate_policy_paths(train, chosen, planned, store, annotator=WorldAnnotator(cached_world, cfg.annotator))
            print(f"the Phase I planned path added to {n} annotations", flush=True)
    elif args.policy_candidates:
        ap.error("--policy-candidates needs --select")
    if args.offpath_run is not None:
        if args.select is None:
            ap.error("--offpath-run rewrites the --select store: give --select and --store")
        print(f"'offpath' added to {_mark_offpath(train, store, args.offpath_run)} rejections", flush=True)
    if args.offset_per_m is not None:
        keys = set(store.keys())
        idx = np.array([k for k in range(len(train)) if train.key(k) in keys])
        cf = dataclasses.replace(cfg.counterfactuals, offset_per_m=args.offset_per_m)
        store = AnnotationStore(args.store)
        annotate_windows(train, idx, dataclasses.replace(cfg, counterfactuals=cf), store, np.random.default_rng(args.seed),
                         annotator=WorldAnnotator(cached_world, cfg.annotator))
    weights = dict(cfg.active.reason_weights) if args.reason_weights is None else \
        _reason_map(ap, "--reason-weights", args.reason_weights, float)
    if args.costly is not None:
        weights["costly"] = args.costly
    visits, has = counterfactual_visits(train, store, reason_weights=weights, expert_margin_cells=args.expert_margin)
    shares = _rho_s_shares(visits, has, train.features, spec.fov_mask())
    print(f"{int(has.sum())} windows with counterfactuals; rho_S in the FOV {shares['in_fov']:.3f}, by class "
          f"{shares['by_class']}", flush=True)  # fmt: skip
    irl3 = phase3_irl(cfg, epochs=args.epochs)
    ranking = {"alpha": args.alpha, "cf_rank_weight": args.rank_weight, "cf_rank_temperature": args.rank_temperature,
               "cf_rank_between_push": args.rank_push, "cf_rank_between_weight": args.rank_between,
               "cf_rank_margin": args.rank_margin, "cf_rank_between_raise": args.rank_raise,
               "smooth_weight": args.smooth, "grad_penalty_weight": args.grad_penalty,
               "cf_rank_shift": None if args.rank_shift is None else bool(args.rank_shift),
               "cf_rank_per_cell": None if args.rank_per_cell is None else bool(args.rank_per_cell)}  # fmt: skip
    irl3 = dataclasses.replace(irl3, **{k: v for k, v in ranking.items() if v is not None})
    reason_levels = dict(cfg.active.reason_levels) if args.reason_levels is None else \
        _reason_map(ap, "--reason-levels", args.reason_levels, int)
    paths = weights_k = levels = None
    if irl3.cf_rank_weight > 0:
        paths, weights_k, levels = counterfactual_paths(train, store, reason_weights=weights,
                                                        reason_levels=reason_levels)  # fmt: skip
        if args.cost_order is not None:
            _order_costly(train, store, WorldAnnotator(cached_world, cfg.annotator), weights, reason_levels, levels,
                          args.cost_order)  # fmt: skip
    if args.repeat > 1:
        idx = torch.cat([torch.arange(len(train))] + [torch.nonzero(has).flatten()] * (args.repeat - 1))
        train, visits = train.subset(idx.tolist()), visits[idx]
        if paths is not None:
            paths, weights_k, levels = paths[idx], weights_k[idx], levels[idx]
    init = args.seed if args.init is None else args.init
    t = time.perf_counter()
    res = train_reward_model(train, irl3, cfg.msfcn, generator=torch.Generator().manual_seed(init), cf_visits=visits,
                             cf_paths=paths, cf_weights=weights_k, cf_levels=levels, out_dir=args.save,
                             model=load_checkpoint(seed_dir / "phase1").train() if args.warm else None)  # fmt: skip
    s = _score_model(res.model, held, cfg, anns)
    s.update(train_s=time.perf_counter() - t, rho_s=shares)
    args.out.write_text(json.dumps(s, indent=1, default=float))
    print(f"within {s['within']:.3f} pooled {s['pooled']:.3f} cf_surface {s['cf_surface']:.3f} "
          f"cf_between {s['cf_between']:.3f} cf_operator {s['cf_operator']:.3f} grass premium {s['grass_premium']:.3f}; " + ", ".join(f"{p} {v:.2f}" for p, v in s["pairs"].items()))


if __name__ == "__main__":
    main()
