"""How far a person's drawn detours move the runtime reward, over training seeds: the own-data test as a study.

The bundled drive without its ground truth (what a user's own CODa folder holds). A person draws a detour on frames
0, 8, 16 and 24: the expert's first metre, then 2.5 m to the left, back by the end. Phase I and Phase III (IRL on
the encoder's ``y_bev``, ``runtime.weights.train_runtime_reward``, the lab preset's quick settings as in
``tests/test_own_data.py``) are trained once without labels and once with them, with the same seed. The printed
*move* is, per frame, the gap "expert cells − detour cells" of the standardised reward with the labels minus the
same gap without them, averaged over the four frames (the test asks for more than 0.1, at least three frames
positive). The ranking term compares trajectories either by returns per expert cell (``--rank expert-cell``, the
lab preset on ground-truth classes) or by mean reward per cell (``--rank per-cell``,
``RewardConfig.for_encoder_inputs``)::

    python benchmarks/own_data_labels.py --encoder shipped=creste_lab/weights/lab/encoder --seeds 0 1 2 3

Every training run is cached under ``--work`` (a finished run is skipped), so an interrupted study resumes. The
moves depend on the thread count (float reductions in another order): the logged table used torch's default, two
threads; ``--threads 1`` gives +0.80 instead of +1.35 for the ground-sampled export's seed 0 per cell.
Log: ``docs/reward.md`` §3.3.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import torch

from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
from creste_lab.reward.annotations import AnnotationStore
from creste_lab.reward.config import get_reward_preset
from creste_lab.reward.counterfactuals import lateral_detour
from creste_lab.reward.demos import rasterise_path, sequence_demo_set
from creste_lab.reward.train import load_checkpoint, predict_reward
from creste_lab.runtime import CrestePipeline, RuntimeConfig
from creste_lab.runtime.precision import machine_info
from creste_lab.runtime.weights import encoder_window_features, train_runtime_reward
from creste_lab.viz.drawing import save_drawn_counterfactual

FRAMES = (0, 8, 16, 24)


def _prepare(encoder: Path, work: Path):
    """The recorded folder, the person's four labels and the four labelled windows with their encoder features."""
    recorded = work / "coda"
    if not recorded.exists():
        tmp = work / "coda.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(sample_root(), tmp, ignore=shutil.ignore_patterns("sim_gt", "meta", "manifest.json"))
        tmp.rename(recorded)
    pipe = CrestePipeline.from_exports(encoder, None, RuntimeConfig(precision="fp32"))
    demos = sequence_demo_set(recorded, SAMPLE_SEQUENCE, frames=list(FRAMES),
                              features=encoder_window_features(pipe, recorded, SAMPLE_SEQUENCE))  # fmt: skip
    store = AnnotationStore(work / "labels")
    drawn = {w.frame: lateral_detour(w.path_ego, 2.5, leave_after_m=1.0) for w in demos.windows}
    for w in demos.windows:
        if (w.sequence, w.frame) not in store:
            save_drawn_counterfactual(store, w.sequence, w.frame, w.path_ego, drawn[w.frame], annotator="study",
                                      pose_xyyaw=w.pose_xyyaw)  # fmt: skip
    return recorded, store, demos, drawn


def _train(encoder: Path, recorded: Path, out: Path, cfg, seed: int, annotations: Path | None) -> Path:
    """One training run (cached: skipped when ``out/reward`` exists)."""
    if not (out / "reward" / "reward.json").is_file():
        shutil.rmtree(out, ignore_errors=True)
        train_runtime_reward(encoder, [(recorded, SAMPLE_SEQUENCE)], out, every=4, rounds=1, seed=seed, config=cfg,
                             annotations=annotations, progress=False)  # fmt: skip
    return out / "reward"


def _gaps(reward_dir: Path, demos, drawn) -> np.ndarray:
    """Per labelled frame: mean standardised reward on the expert's cells minus on the detour's own cells."""
    r = predict_reward(load_checkpoint(reward_dir), demos.features)
    out = []
    for k, w in enumerate(demos.windows):
        on_expert = rasterise_path(w.path_ego, demos.grid) > 0
        on_drawn = (rasterise_path(drawn[w.frame], demos.grid) > 0) & ~on_expert
        z = (r[k] - r[k].mean()) / r[k].std()
        out.append(float(z[on_expert].mean() - z[on_drawn].mean()))
    return np.asarray(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--encoder", nargs="+", required=True, help="NAME=EXPORT_DIR encoder exports")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3])
    ap.add_argument("--rank", nargs="+", choices=("expert-cell", "per-cell"), default=["expert-cell", "per-cell"])
    ap.add_argument("--init", choices=("scratch", "warm"), default="scratch", help="Phase III's start")
    ap.add_argument("--work", type=Path, default=Path.home() / ".cache" / "creste_lab" / "own_data_labels")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--out", type=Path, help="write the moves as JSON")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if a.threads:
        torch.set_num_threads(a.threads)
    info = machine_info()
    cpu = f"{info.cpu_model}; flags {info.shown_flags}; torch threads {torch.get_num_threads()}"
    print(f"CPU {cpu}")
    base = get_reward_preset("lab", quick=True).for_encoder_inputs()
    base = dataclasses.replace(base, active=dataclasses.replace(base.active, phase3_init=a.init))
    results: dict[str, dict[str, list[list[float]]]] = {}
    for spec in a.encoder:
        name, _, path = spec.partition("=")
        if not path:
            ap.error(f"--encoder takes NAME=EXPORT_DIR, got {spec!r}")
        encoder, work = Path(path), a.work / name
        recorded, store, demos, drawn = _prepare(encoder, work)
        for rank in a.rank:
            cfg = dataclasses.replace(base, irl=dataclasses.replace(base.irl, cf_rank_per_cell=rank == "per-cell"))
            row = results.setdefault(name, {}).setdefault(rank, [])
            for seed in a.seeds:
                # without labels the ranking term is inactive, so one run serves both ranking modes
                plain = _train(encoder, recorded, work / f"{a.init}_s{seed}_nolabels", cfg, seed, None)
                labelled = _train(encoder, recorded, work / f"{a.init}_s{seed}_{rank}", cfg, seed, store.root)
                move = _gaps(labelled, demos, drawn) - _gaps(plain, demos, drawn)
                row.append(move.round(3).tolist())
                print(f"{name:>10} {rank:>11} seed {seed}: move {move.mean():+.2f}  per frame {np.round(move, 2)}",
                      flush=True)  # fmt: skip
    print(f"\nmove of the detour against the expert (standardised reward), Phase III from {a.init}")
    print("| encoder | ranking | " + " | ".join(f"seed {s}" for s in a.seeds) + " | mean |")
    print("|---|---|" + "---|" * (len(a.seeds) + 1))
    for name, by_rank in results.items():
        for rank, rows in by_rank.items():
            means = [float(np.mean(m)) for m in rows]
            print(f"| {name} | {rank} | " + " | ".join(f"{m:+.2f}" for m in means) + f" | {np.mean(means):+.2f} |")
    if a.out:
        a.out.write_text(json.dumps({"cpu": cpu, "init": a.init, "seeds": a.seeds, "moves": results}, indent=1))


if __name__ == "__main__":
    main()
