"""Linear-probe benchmark of encoder exports: do their ``y_bev`` maps tell terrain apart on held-out areas?

The protocol is :mod:`creste_lab.eval.probe`'s: one balanced logistic regression per task (paved vs road,
paved vs grass/dirt, grass vs dirt) on the FOV cells of the training areas' frames, scored by ROC AUC on
the held-out areas' frames. Beside every encoder it scores the untrained network (what training starts
from) and a probe that sees only where a cell is (``position only``).

    python benchmarks/encoder_probe.py --encoder shipped=creste_lab/weights/lab/encoder \\
        --train runs/probe/train_kluuvi:0 runs/probe/train_esplanadi:0 runs/probe/train_kamppi:0 \\
        --heldout kaisaniemi=runs/probe/heldout_kaisaniemi:0 siltasaari=runs/probe/heldout_siltasaari:0 \\
        --out probe.json

Every table is printed twice: on all FOV cells, and on the cells where a LiDAR return the camera sees lands (where
a LiDAR-lifted map such as ``--teacher``'s has a value). ``--teacher-ground`` reads the teacher's patches at every
cell's ground point instead (:func:`~creste_lab.eval.probe.ground_lift`): the most a student that samples its semantic
map there can read from this teacher, on all FOV cells. Cells are cached per (encoder, sequence) under ``--cache``
so a second run only fits the probes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from creste_lab.eval.probe import ProbeCells, pooled, probe_report, range_features, sequence_probe_cells, subset

log = logging.getLogger("encoder_probe")


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _pair(s: str) -> tuple[str, str]:
    root, _, seq = s.rpartition(":")
    if not root:
        raise argparse.ArgumentTypeError(f"{s!r}: expected ROOT:SEQUENCE")
    return root, seq


def _untrained_export(preset: str) -> Path:
    from creste_lab.config import get_preset
    from creste_lab.encoder.commands import load_run
    from creste_lab.encoder.export import export_encoder

    out = Path(tempfile.mkdtemp(prefix="untrained_encoder_"))
    return export_encoder(load_run(None, preset=preset), get_preset(preset), out)


def _cached(cache: Path, key: str, compute) -> ProbeCells:
    """``compute()``'s cells, stored once under ``cache`` by the digest of ``key`` (written atomically)."""
    f = cache / f"{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"
    if f.exists():
        z = np.load(f)
        return ProbeCells(z["features"], z["group"], z["xy_m"])
    c = compute()
    tmp = f.with_suffix(".tmp.npz")
    np.savez(tmp, features=c.features, group=c.group, xy_m=c.xy_m)
    tmp.replace(f)
    return c


def _encoder_cells(enc: Path, a, held: dict, cache: Path) -> tuple[list[ProbeCells], dict[str, ProbeCells]]:
    """Cells of an export's ``y_bev`` (cached by the export's digest, the sequence and ``every``)."""
    from creste_lab.runtime.pipeline import CrestePipeline, RuntimeConfig

    # weights and contract: one set of weights exported with other settings (the lift) maps differently
    digest = hashlib.sha256((enc / "model.safetensors").read_bytes() + (enc / "contract.json").read_bytes()).hexdigest()
    state: dict = {}

    def compute(pair):
        if not state:
            state["pipe"] = CrestePipeline.from_exports(enc, None, RuntimeConfig(precision="fp32"))
        return sequence_probe_cells(state["pipe"], pair[0], pair[1], every=a.every, progress=True)

    def cells(pair):
        return _cached(cache, f"{digest}|{Path(pair[0]).resolve()}|{pair[1]}|{a.every}", lambda: compute(pair))

    return [cells(p) for p in a.train], {k: cells(p) for k, p in held.items()}


def _teacher_cells(a, held: dict, cache: Path, lift: str = "lidar") -> tuple[list[ProbeCells], dict[str, ProbeCells]]:
    """Cells of :func:`~creste_lab.eval.probe.teacher_bev` maps (PCA basis fitted on the first training sequence),
    lifted by the LiDAR or read at every cell's ground point (``lift="ground"``)."""
    from creste_lab.config import get_preset
    from creste_lab.eval.probe import sequence_teacher_cells
    from creste_lab.reward.config import reward_grid

    spec = reward_grid(get_preset(a.preset).bev)
    root = a.train[0][0]
    state: dict = {}

    ground_z = -get_preset(a.preset).rig.lidar_height_m if lift == "ground" else None

    def compute(pair):
        if not state:  # the teacher and its PCA basis only when some cells are not cached
            state["teacher"], state["basis"] = _teacher_and_basis(a)
        return sequence_teacher_cells(state["teacher"], pair[0], pair[1], spec, state["basis"], every=a.every,
                                      scale=a.teacher_scale, ground_z_m=ground_z, progress=True)  # fmt: skip

    def cells(pair):
        key = (f"teacher|{a.teacher_dims}|{a.teacher_scale}|{Path(pair[0]).resolve()}|{pair[1]}|{a.every}|"
               f"{Path(root).resolve()}" + ("" if lift == "lidar" else f"|{lift}|{a.preset}"))  # fmt: skip
        return _cached(cache, key, lambda: compute(pair))

    return [cells(p) for p in a.train], {k: cells(p) for k, p in held.items()}


def _return_cells(a, held: dict, cache: Path) -> tuple[list[ProbeCells], dict[str, ProbeCells]]:
    """Cells of :func:`~creste_lab.eval.probe.sequence_return_cells` (1 where a seen LiDAR return lands)."""
    from creste_lab.config import get_preset
    from creste_lab.eval.probe import sequence_return_cells
    from creste_lab.reward.config import reward_grid

    spec = reward_grid(get_preset(a.preset).bev)

    def cells(pair):
        return _cached(cache, f"returns|{a.preset}|{Path(pair[0]).resolve()}|{pair[1]}|{a.every}",
                       lambda: sequence_return_cells(pair[0], pair[1], spec, every=a.every, progress=True))  # fmt: skip

    return [cells(p) for p in a.train], {k: cells(p) for k, p in held.items()}


def _teacher_and_basis(a):
    """The teacher and a PCA basis of its tokens on every 10th frame of the first training sequence."""
    from creste_lab.data.coda import CodaDataset
    from creste_lab.labels.teacher import load_teacher

    teacher = load_teacher()
    root, seq = a.train[0]
    ds = CodaDataset(root)
    cal = ds.frame(seq, 0).calib
    hw = teacher.input_size(cal.height_px, cal.width_px, scale=a.teacher_scale)
    toks = np.concatenate([teacher.features(ds.frame(seq, k).image_rgb, input_hw=hw).features.reshape(-1, teacher.dim)
                           for k in range(0, len(ds.poses(seq).yaw_rad), 10)])  # fmt: skip
    mean = toks.mean(0)
    _, _, vt = np.linalg.svd(toks - mean, full_matrices=False)
    basis = vt[: a.teacher_dims].T.astype(np.float32)
    log.info("teacher PCA: %d tokens, %d dims", len(toks), basis.shape[1])
    return teacher, basis


def _semantic_cells(run: Path, a, held: dict, cache: Path,
                    lift: str = "depth") -> tuple[list[ProbeCells], dict[str, ProbeCells]]:  # fmt: skip
    """Cells of a run's semantic head lifted into BEV (cached by its newest checkpoint's digest)."""
    from creste_lab.encoder.commands import load_run
    from creste_lab.encoder.train import latest_checkpoint
    from creste_lab.runtime.pipeline import CrestePipeline, RuntimeConfig

    ck = latest_checkpoint(run)
    if ck is None:
        raise SystemExit(f"--semantic: {run} has no checkpoint")
    digest = hashlib.sha256(Path(str(ck).replace(".json", ".model.safetensors")).read_bytes()).hexdigest()
    state: dict = {}

    def compute(pair):
        if not state:
            state["model"] = load_run(run)
            state["pipe"] = CrestePipeline.from_exports(run / "export", None, RuntimeConfig(precision="fp32"))
        return sequence_probe_cells(state["pipe"], pair[0], pair[1], every=a.every, progress=True,
                                    semantic_model=state["model"], semantic_lift=lift)  # fmt: skip

    def cells(pair):
        key = f"semantic|{lift}|{digest}|{Path(pair[0]).resolve()}|{pair[1]}|{a.every}"
        return _cached(cache, key, lambda: compute(pair))

    return [cells(p) for p in a.train], {k: cells(p) for k, p in held.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--encoder", nargs="*", default=[], help="NAME=EXPORT_DIR (encoder exports; none: only the "
                    "teacher's views, e.g. on drives of another rig)")
    ap.add_argument("--train", nargs="+", required=True, type=_pair, help="ROOT:SEQUENCE of the training areas")
    ap.add_argument("--heldout", nargs="+", required=True, help="NAME=ROOT:SEQUENCE of held-out areas")
    ap.add_argument("--semantic", nargs="*", default=[], help="NAME=RUN_DIR (a train-encoder run with export/): "
                    "also probe the run's semantic head lifted into BEV (eval.probe.student_semantic_bev)")
    ap.add_argument("--semantic-lidar", action="store_true", help="also lift the semantic heads by the LiDAR")
    ap.add_argument("--every", type=int, default=2, help="use every n-th frame")
    ap.add_argument("--no-untrained", action="store_true", help="skip the untrained network")
    ap.add_argument("--teacher", action="store_true", help="also probe the teacher's features lifted by the LiDAR")
    ap.add_argument("--teacher-ground", action="store_true", help="also probe the teacher's features read at every "
                    "cell's ground point (what a ground-sampling student could read at best)")
    ap.add_argument("--teacher-scale", type=float, default=1.0, help="image scale before the ViT")
    ap.add_argument("--teacher-dims", type=int, default=64, help="PCA dimensions of the teacher's tokens")
    ap.add_argument("--preset", default="lab")
    ap.add_argument("--cache", default=str(Path.home() / ".cache/creste_lab/probe_cells"))
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", default=None, help="write the results as JSON")
    a = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if a.threads:
        torch.set_num_threads(a.threads)
    encoders = dict(e.split("=", 1) for e in a.encoder)
    if not a.no_untrained:
        encoders = {"untrained": str(_untrained_export(a.preset)), **encoders}
    held = {}
    for h in a.heldout:
        name, _, pair = h.partition("=")
        held[name] = _pair(pair)
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results: dict = {"cpu": _cpu(), "torch_threads": torch.get_num_threads(), "every": a.every,
                     "train": [f"{r}:{s}" for r, s in a.train],
                     "heldout": {k: f"{r}:{s}" for k, (r, s) in held.items()},
                     "models": {}}  # fmt: skip
    sets: dict[str, tuple[list[ProbeCells], dict[str, ProbeCells]]] = {}
    for name, enc in encoders.items():
        sets[name] = _encoder_cells(Path(enc), a, held, cache)
    for spec in a.semantic:
        name, _, run = spec.partition("=")
        sets[f"{name} semantic head"] = _semantic_cells(Path(run), a, held, cache)
        if a.semantic_lidar:
            sets[f"{name} semantic head (LiDAR lift)"] = _semantic_cells(Path(run), a, held, cache, lift="lidar")
    if a.teacher:
        sets["teacher (LiDAR lift)"] = _teacher_cells(a, held, cache)
    if a.teacher_ground:
        sets["teacher (ground points)"] = _teacher_cells(a, held, cache, lift="ground")
    if not sets:
        ap.error("nothing to probe: give --encoder, --semantic, --teacher or --teacher-ground")
    first = next(iter(sets))  # every set holds the same cells in the same order
    sets["position only"] = ([range_features(c) for c in sets[first][0]],
                             {k: range_features(v) for k, v in sets[first][1].items()})  # fmt: skip
    views = {"all FOV cells": None}
    # the cells with a LiDAR return the camera sees (where a LiDAR-lifted map has a value), for every model alike
    tr, te = _return_cells(a, held, cache)
    views["cells with a LiDAR return"] = ([c.features[:, 0] > 0 for c in tr],
                                          {k: c.features[:, 0] > 0 for k, c in te.items()})  # fmt: skip
    for view, masks in views.items():
        results["models"][view] = {}
        for name, (tr, te) in sets.items():
            if masks is not None:
                tr = [subset(c, m) for c, m in zip(tr, masks[0])]
                te = {k: subset(c, masks[1][k]) for k, c in te.items()}
            results["models"][view][name] = probe_report(pooled(tr), te)
    results["seconds"] = time.perf_counter() - t0
    print(f"CPU: {results['cpu']}; torch threads {results['torch_threads']}; {results['seconds']:.0f} s")
    for view, models in results["models"].items():
        for t in sorted({t for m in models.values() for t in m}):
            print(f"\n{t}, {view}: AUC of a probe fitted on the training areas")
            print("| model | train | " + " | ".join(held) + " | " + " | ".join(f"{h} near / far" for h in held) + " |")
            for name, m in models.items():
                r = m.get(t, {})
                cols = [f"{r.get(h, float('nan')):.3f}" for h in held]
                nf = [f"{r.get(h + ' near', float('nan')):.3f} / {r.get(h + ' far', float('nan')):.3f}" for h in held]
                row = [f"{r.get('train', float('nan')):.3f}", *cols, *nf]
                print(f"| {name} | " + " | ".join(row) + " |")
    if a.out:
        Path(a.out).write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
