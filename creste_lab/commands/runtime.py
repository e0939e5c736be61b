"""CLI-facing functions of the runtime: ``creste-lab run`` and ``creste-lab train-runtime-weights``."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated, Literal

import tyro

__all__ = ["run", "train_runtime_weights"]

log = logging.getLogger(__name__)


def run(
    source: Literal["coda", "bag", "live"] = "coda",
    data: Annotated[Path | None, tyro.conf.arg(aliases=("--path",))] = None,
    out: Path = Path("creste_lab_outputs/run"),
    encoder: Path | None = None,
    reward: Path | None = None,
    device: str = "cpu",
    precision: Literal["auto", "fp32", "bf16"] = "auto",
    channels_last: bool = False,
    compile: bool = False,
    threads: int | None = None,
    sequences: list[str] | None = None,
    max_frames: int | None = None,
    area: str = "kamppi",
    num_frames: int = 80,
    seed: int = 0,
    mcap: bool = False,
    allow_new_calibration: bool = False,
    memory_blend: float | None = 0.5,
    memory_near_weight: float = 0.25,
    progress: bool = True,
) -> None:
    """Run the deployed chain over recorded or live frames: cost maps, arcs, commands and a latency report.

    Args:
        source: ``coda`` (a CODa-layout folder; default the bundled sample), ``bag`` (a ROS1 ``.bag`` or
            ROS2 bag folder, topics of :class:`creste_lab.runtime.bag.BagTopics`) or ``live`` (the embedded
            world rendered on the fly).
        data: the folder or bag (``coda``: default the bundled sample; ``--path`` is the older name).
        out: output folder (``frames/``, ``commands.csv``, ``report.json``, ``run.mcap``).
        encoder: an encoder export folder (default: the shipped lab weights).
        reward: a reward checkpoint folder trained on that encoder (default: the shipped lab weights).
        device: ``cpu`` or ``cuda``.
        precision: ``auto`` (time fp32, fp32 channels-last and, where the CPU has bf16 units, bf16 on a
            synthetic frame at start-up and run the fastest), ``fp32`` or ``bf16``.
        channels_last: NHWC convolutions (with ``auto`` the start-up probe decides).
        compile: ``torch.compile`` the CNN trunk and the reward.
        threads: torch threads (default: torch's).
        sequences: only these sequences (``coda``).
        max_frames: stop after this many items.
        area: map area (``live``).
        num_frames: frames to render (``live``).
        seed: seed of the live drive.
        mcap: also write ``run.mcap``.
        allow_new_calibration: accept a LiDAR–camera mounting different from the export's.
        memory_blend: fuse each frame's cost map with the earlier frames' over their poses, this weight on the
            newest (the map memory); None: plan on each frame's own map.
        memory_near_weight: in the memory, a reading of ground closer than the LiDAR's lowest beam reaches weighs
            this much against 1 for the others (``RuntimeConfig.memory_near_weight``).
        progress: a progress bar.
    """
    import itertools

    from creste_lab.runtime.pipeline import CrestePipeline, RuntimeConfig
    from creste_lab.runtime.runner import PathGuidance, run_stream
    from creste_lab.runtime.sources import coda_frames
    from creste_lab.runtime.weights import lab_weights

    cfg = RuntimeConfig(device=device, precision=precision, channels_last=channels_last, compile=compile, threads=threads,
                        allow_new_calibration=allow_new_calibration, memory_blend=memory_blend,
                        memory_near_weight=memory_near_weight)  # fmt: skip
    pipe = CrestePipeline.from_exports(encoder or lab_weights("encoder"), reward or lab_weights("reward"), cfg)
    guidance, total, stats = None, None, None
    if source == "coda":
        from creste_lab.data.coda import CodaDataset
        from creste_lab.data.samples import sample_root

        root = data or sample_root()
        ds = CodaDataset(root)
        seqs = sequences or ds.sequences()
        items = coda_frames(root, seqs)
        total = sum(len(ds.frames(s)) for s in seqs)
        if len(seqs) == 1:  # a generated sequence's planned route, else the recorded drive
            from creste_lab.data.groundtruth import has_ground_truth, load_ground_truth

            if has_ground_truth(root, seqs[0]):
                guidance = PathGuidance(load_ground_truth(root, seqs[0]).expert_xy_m)
            else:
                guidance = PathGuidance(ds.poses(seqs[0]).xyz_m[:, :2])
    elif source == "bag":
        from creste_lab.runtime.bag import BagStats, bag_frames

        if data is None:
            raise SystemExit("creste-lab run --source bag needs --data BAG")
        stats = BagStats()
        items = bag_frames(data, stats=stats)
    else:
        from creste_lab.sim.generate import GenerateSpec, live_frames, plan_drive

        drive = plan_drive(GenerateSpec(preset=pipe.pipeline.name, area=area, seed=seed, num_frames=num_frames))
        guidance = PathGuidance(drive.expert_xy)
        items, total = live_frames(area, preset=pipe.pipeline.name, seed=seed, num_frames=num_frames), num_frames
    if max_frames is not None:
        items = itertools.islice(items, max_frames)
        total = min(total, max_frames) if total else max_frames
    rep = run_stream(items, pipe, out, guidance=guidance, mcap=mcap, progress=progress, total=total,
                     source_stats=None if stats is None else stats.to_dict)  # fmt: skip
    print(f"{rep.processed} frames processed, {len(rep.skipped)} skipped → {out}")
    if rep.faults:
        print(f"{len(rep.faults)} frames got a stop command ({rep.faults[0]['reason']}); see report.json")
    for name, s in rep.latency_ms.items():
        print(f"{name:>12}: median {s['median']:8.2f} ms   p90 {s['p90']:8.2f} ms")
    rate = f"{rep.frame_rate_hz:.2f} Hz" if rep.processed else "n/a (no frame processed)"
    print(f"{'rate':>12}: {rate} ({pipe.precision.name}{' (auto)' if precision == 'auto' else ''}, {device})")


def train_runtime_weights(
    out: Path = Path("creste_lab_outputs/runtime_weights"),
    encoder: Path | None = None,
    data: list[Path] | None = None,
    heldout: list[Path] | None = None,
    every: int = 2,
    rounds: int | None = None,
    seed: int = 0,
    quick: bool | None = None,
    method: Literal["irl", "distill"] = "distill",
    teacher: Path | None = None,
    teacher_nocf: Path | None = None,
    distill_inputs: tuple[str, ...] | None = None,
    frame_norm: bool = False,
    annotations: Path | None = None,
    install: bool = False,
    progress: bool = True,
) -> None:
    """Train the runtime reward on an encoder's output: the shipped lab weights' reward half, or a reward for your drives.

    The encoder half is ``creste-lab train-encoder`` (see ``creste_lab/weights/lab/provenance.json``
    for the exact commands); this trains the rewards on the encoder's ``y_bev`` of every sequence in ``data``
    and, with ``--install``, packs encoder + rewards into ``creste_lab/weights/lab``. ``--method irl`` (the paper)
    runs Phase I and Phases II–III on the encoder's output; ``--method distill`` fits ``reward/`` and
    ``reward_nocf/`` to the ground-truth-BEV rewards ``--teacher`` and ``--teacher-nocf`` on the same windows
    (``docs/reward.md``: on the lab encoder IRL prices range, distillation prices terrain).

    Your own drives (a CODa-layout folder without ``sim_gt``): ``--method irl --data DIR``. The expert is the recorded
    drive; Phase III trains on the counterfactuals a person labelled in the viewer (``--annotations``, the store of
    ``creste-lab view --data DIR``), and the report lists under ``to_label`` the windows worth labelling next.

    Args:
        out: output folder.
        encoder: encoder export folder (default: the shipped one).
        data: CODa-layout dataset roots, generated or recorded (every sequence in each is used; default: the bundled
            sample).
        heldout: generated dataset roots scored after training.
        every: a window starts at every ``every``-th frame.
        rounds: Phase II–III rounds (default: the preset's).
        seed: seed.
        quick: quick settings (default: follow ``CRESTE_LAB_FAST``).
        method: ``"distill"`` (the shipped weights' recipe) or ``"irl"`` (counterfactual IRL on the encoder's output).
        teacher: with ``distill``, the reward trained on the ground-truth BEV that ``reward/`` learns from
            (default: the shipped ``reward_gt``).
        teacher_nocf: with ``distill``, the one ``reward_nocf/`` learns from (default: the shipped ``reward_gt_nocf``).
        distill_inputs: with ``distill``, the ``y_bev`` channel groups the rewards read (``static``, ``dynamic``,
            ``elevation``, ``semantic``; default: :class:`~creste_lab.reward.config.DistillConfig`'s).
        frame_norm: with ``distill``, standardise each channel the rewards read per frame over the FOV.
        annotations: with ``irl``, an annotation store of a person's labels that Phase III trains on.
        install: copy the result (encoder in fp16) into the package's ``weights/lab``.
        progress: progress bars.
    """
    import shutil

    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.samples import sample_root
    from creste_lab.reward.config import DistillConfig
    from creste_lab.runtime.weights import (
        WEIGHTS_ROOT,
        distill_runtime_reward,
        lab_weights,
        pack_export,
        train_runtime_reward,
        update_lab_hashes,
    )

    enc = encoder or lab_weights("encoder")
    pairs = [(r, s) for r in (data or [sample_root()]) for s in CodaDataset(r).sequences()]
    held = [(r, s) for r in (heldout or []) for s in CodaDataset(r).sequences()]
    if (distill_inputs is not None or frame_norm) and method != "distill":
        raise ValueError("--distill-inputs and --frame-norm go with --method distill")
    if annotations is not None and method != "irl":
        raise ValueError("--annotations goes with --method irl (distillation learns from a teacher reward, not labels)")
    if method == "distill":
        from creste_lab.data.groundtruth import has_ground_truth

        bare = [f"{r}/{s}" for r, s in pairs if not has_ground_truth(r, s)]
        if bare:
            raise ValueError(f"--method distill needs ground truth (sim_gt/) to read the teacher's inputs, and {bare[0]} "
                             f"has none ({len(bare)} of {len(pairs)} sequences); for your own drives use --method irl")
        teachers = {"reward": teacher or lab_weights("reward_gt"), "reward_nocf": teacher_nocf or lab_weights("reward_gt_nocf")}
        dcfg = DistillConfig(input_groups=tuple(distill_inputs or ()) or None, frame_norm=frame_norm)
        rep = distill_runtime_reward(enc, pairs, out, teachers, every=every, seed=seed, config=dcfg, heldout=held,
                                     progress=progress)  # fmt: skip
    elif method == "irl":
        rep = train_runtime_reward(enc, pairs, out, every=every, seed=seed, quick=quick, rounds=rounds, heldout=held,
                                   annotations=annotations, progress=progress)  # fmt: skip
    else:
        raise ValueError(f"--method must be 'irl' or 'distill', got {method!r}")
    print(json.dumps(rep, indent=1))
    if install:
        dst = WEIGHTS_ROOT / "lab"
        if Path(enc).resolve() != (dst / "encoder").resolve():
            pack_export(enc, dst / "encoder")
        for part in ("reward", "reward_nocf"):
            shutil.rmtree(dst / part, ignore_errors=True)
            shutil.copytree(Path(out) / part, dst / part)
        update_lab_hashes(dst)  # provenance.json's sha256 of the new files, checked by lab_weights
        log.info("installed the lab weights into %s", dst)
