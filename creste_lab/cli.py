"""``creste-lab``: one command, with subcommands.

    creste-lab demo [--out DIR]                 the pipeline on the embedded sample data
    creste-lab sim generate [--preset lab ...]  render a sequence of the embedded world (CODa layout)
    creste-lab sim verify DIR                   regenerate DIR from its manifest and compare bytes
    creste-lab sim areas                        list the map areas
    creste-lab view [--data DIR]                the viser inspector: learned layers, slider, counterfactual drawing
    creste-lab labels [DIR]                     label every keyframe (depth, DINOv2 targets, instances, elevation)
    creste-lab evaluate [--out DIR]             closed-loop missions: Table I (areas) and Table III (long mission)
    creste-lab train-encoder --data D --out O   RGB-D encoder, lift-splat, BEV heads (stages 1-2; torchrun-ready)
    creste-lab export-encoder --export E --out O  an export again with other inference-only settings (semantic lift)
    creste-lab train-reward [--annotations D]   MS-FCN reward by (counterfactual) MaxEnt IRL
    creste-lab counterfactuals [--checkpoint]   Phase II: roll out, select, generate and annotate candidates
    creste-lab active-learning                  Phases I–III end to end
    creste-lab eval-reward --checkpoint DIR     expert match, ranking accuracy, regret on held-out areas
    creste-lab run [--source coda|bag|live]     the deployed chain per frame: cost maps, arcs, commands, latency
    creste-lab train-runtime-weights            the runtime reward on the encoder's output (the shipped lab weights)
    creste-lab animate vi | irl | replay PATH   GIFs: value iteration converging, the reward over IRL epochs, a mission replay

A command that fails prints one line, ``creste-lab COMMAND: error: MESSAGE``, to stderr and exits with
status 1 (Ctrl-C: status 130); the output folder it created is removed again (resumable commands keep
their finished work, and a folder that existed before is never touched). ``--debug``, anywhere on the
command line, or ``CRESTE_LAB_DEBUG=1`` lets the exception through with its traceback instead.
Default outputs go under ``creste_lab_outputs/`` in the working directory, never into ``data_samples/``.
"""

from __future__ import annotations

import functools
import inspect
import logging
import os
import sys
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import tyro

__all__ = ["main"]


def demo(out: Path = Path("creste_lab_outputs/demo"), data: Path | None = None, frame: int | None = None,
         stages: tuple[str, ...] = ("data", "labels", "encoder", "reward", "runtime", "mission"), quick: bool | None = None) -> None:
    """Run the whole chain on the embedded sample sequence and write its figures and metrics table.

    Stages: data (sensors, BEV truth, route), labels, encoder (shipped lab weights vs the labels),
    reward (counterfactual IRL on the encoder's output), runtime (the deployed chain per frame), mission
    (closed loop with rendered sensors through the chain, against geometric-only).

    Args:
        out: output folder.
        data: a generated CODa-layout folder (default: the bundled sample).
        frame: frame shown by the data stage (default: the middle one).
        stages: the stages to run, in order.
        quick: small settings (default: follow CRESTE_LAB_FAST).
    """
    from creste_lab.demo import mission_reading, run_demo

    res = run_demo(out, data_root=data, frame=frame, stages=tuple(stages), quick=quick)
    for k, v in res.summary.items():
        print(f"{k:>48}: {v:.4g}" if isinstance(v, float) else f"{k:>48}: {v}")
    for name, p in res.figures.items():
        print(f"figure {name}: {p}")
    for name, p in res.files.items():
        print(f"file {name}: {p}")
    reading = mission_reading(res.summary)
    if reading:
        print(reading)


def view(
    data: Path | None = None, sequence: str | None = None, port: int = 8080, store: Path | None = None, annotator: str = "human",
    encoder: Path | None = None, reward: Path | None = None,
) -> None:
    """Open the viser inspector on a sequence (http://127.0.0.1:PORT): learned BEV layers, time slider, counterfactual drawing.

    With no arguments: the bundled sample, the camera behind the robot, and the layers the shipped lab weights
    compute per frame (encoder features, elevation, dynamic probability, cost, reward); clicks on the ground
    draw a counterfactual, and "retrain reward" fine-tunes the reward on what you saved.

    Args:
        data: A CODa-layout folder (default: the bundled sample).
        sequence: Sequence name (default: the first).
        port: Port on 127.0.0.1.
        store: Annotation store (default: DATA/counterfactuals; the sample's: creste_lab_outputs/view/counterfactuals).
        annotator: Name recorded with your labels.
        encoder: Encoder export for the learned layers (default: the shipped lab encoder).
        reward: Reward checkpoint trained on that encoder (default: the shipped lab reward).
    """
    import time

    from creste_lab.data.samples import sample_root
    from creste_lab.viz.inspector import Inspector

    ins = Inspector(data or sample_root(), sequence, store_root=store, port=port, annotator=annotator, encoder_dir=encoder, reward_dir=reward)
    print(f"inspector on http://127.0.0.1:{ins.port}  (Ctrl-C to stop); labels go to {ins.store.root}")
    if ins.learned_note:
        print(ins.learned_note)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        ins.stop()


def labels(
    data: Annotated[Path | None, tyro.conf.Positional, tyro.conf.arg(metavar="DIR")] = None,
    root: Annotated[Path | None, tyro.conf.arg(aliases=("--data",))] = None,
    preset: str = "lab",
    out: Path | None = None,
    shard: str = "0/1",
    sequences: tuple[str, ...] = (),
    limit: int | None = None,
    teacher_checkpoint: Path | None = None,
    teacher_scale: float | None = None,
) -> None:
    """Generate the label set of every keyframe (dense depth, DINOv2 PCA targets, instances, elevation); resumable.

    Args:
        data: A CODa-layout folder, the same as --data / --root (default: the bundled sample).
        root: A CODa-layout folder (default: the bundled sample); --data is the same option.
        preset: BEV/camera preset ('lab' or 'paper').
        out: Output folder (default: ROOT/creste_labels/PRESET; the sample's: creste_lab_outputs/labels/PRESET).
        shard: 'i/n' — this process labels every n-th keyframe starting at i.
        sequences: Only these sequences (default: all).
        limit: At most this many keyframes (quick runs).
        teacher_checkpoint: A DINOv2 .pth to use instead of the bundled ViT-S/14.
        teacher_scale: Scale the image by this before the ViT (default: the preset's, 1).
    """
    from creste_lab.data.samples import sample_root
    from creste_lab.labels.commands import labels as run

    if data is not None and root is not None and data != root:
        raise ValueError(f"two dataset folders given, {data} and --root {root}; give one")
    path = run(data or root or sample_root(), preset=preset, out=out, shard=shard, sequences=sequences, limit=limit,
               teacher_checkpoint=teacher_checkpoint, teacher_scale=teacher_scale)  # fmt: skip
    print(f"labels: {path}")


def sim_generate(
    out: Path = Path("creste_lab_outputs/sim"),
    preset: str = "lab",
    area: str = "kamppi",
    seed: int = 0,
    num_frames: int = 80,
    sequence: str = "0",
    image_format: str = "jpg",
    num_pedestrians: int | None = None,
    num_cars: int | None = None,
    robot_clearance_m: float | None = None,
    style_seed: int | None = None,
    camera_height_m: float | None = None,
) -> None:
    """Render a sequence of the embedded world into OUT (CODa layout + ground truth + manifest).

    Args:
        out: Destination folder.
        preset: Sensor preset ('lab' or 'paper').
        area: Map area (`creste-lab sim areas`).
        seed: Master seed; the same seed reproduces the same bytes.
        num_frames: Frames at 10 Hz.
        sequence: Sequence name on disk.
        image_format: 'jpg' (as CODa) or 'png'.
        num_pedestrians: Moving pedestrians in the area (default: the preset's 30).
        num_cars: Moving cars in the area (default: the preset's 10).
        robot_clearance_m: Agents step aside to keep this distance (m) from the robot (default: they ignore it).
        style_seed: Render under a random light, sky and palette of this seed (domain randomisation; default: the
            area's own style).
        camera_height_m: Mount the camera this high above the ground, metres (default: the preset's rig, 0.6 m for
            both presets); the sequence's calibration records it.
    """
    from creste_lab.sim.generate import GenerateSpec, generate_sequence

    spec = GenerateSpec(preset=preset, area=area, seed=seed, num_frames=num_frames, sequence=sequence, image_format=image_format,
                        num_pedestrians=num_pedestrians, num_cars=num_cars, robot_clearance_m=robot_clearance_m,
                        style_seed=style_seed, camera_height_m=camera_height_m)  # fmt: skip
    print(f"manifest: {generate_sequence(spec, out).resolve()}")


def sim_verify(root: Annotated[Path, tyro.conf.Positional]) -> None:
    """Regenerate a generated folder from its manifest and check it byte for byte, else within float tolerance.

    Args:
        root: Folder holding manifest.json.
    """
    from creste_lab.sim.generate import verify_manifest

    report = verify_manifest(root, progress=True)
    for name, why in report.close.items():
        print(f"close      {name}: {why}")
    for name, why in report.different.items():
        print(f"DIFFERENT  {name}: {why}")
    print(f"{len(report.identical)} files identical, {len(report.close)} the same within floating-point tolerance, "
          f"{len(report.different)} different")  # fmt: skip
    if not report.ok:
        raise SystemExit(1)


def sim_areas() -> None:
    """List the areas of the embedded world."""
    from creste_lab.sim.areas import AREAS

    for name, a in AREAS.items():
        print(f"{name:>16}  {a.split:8}  centre {a.centre_lon_deg:.5f}, {a.centre_lat_deg:.5f}  {a.size_m:.0f} m")


class Command(NamedTuple):
    """Where a subcommand lives, and which of its parameters is the output folder it creates."""

    module: str
    func: str
    output: str | None = None
    """Parameter holding the output folder: a failed run removes it again if the run created it."""
    keep_if_any: tuple[str, ...] = ()
    """Glob patterns (under the output folder) of resumable work that a failed run keeps."""


# Only the chosen command's module is imported (torch is slow to import). `labels` cleans up after
# itself (its default folder depends on the dataset); `view`'s store holds hand-drawn labels and is
# never removed.
_RESUMABLE_REWARD = ("train_state.pt", "reward.json", "**/train_state.pt", "**/reward.json")
_RESUMABLE_ACTIVE = _RESUMABLE_REWARD + ("annotations/*/*.json",)
COMMANDS: dict[str, Command] = {
    "demo": Command("creste_lab.cli", "demo", "out"),
    "view": Command("creste_lab.cli", "view"),
    "labels": Command("creste_lab.cli", "labels"),
    "evaluate": Command("creste_lab.eval.commands", "evaluate", "out"),
    "train-encoder": Command("creste_lab.encoder.commands", "train_encoder", "out", ("checkpoints/*.json",)),
    "export-encoder": Command("creste_lab.encoder.commands", "export_encoder_settings", "out"),
    "train-reward": Command("creste_lab.commands.reward", "train_reward", "out", _RESUMABLE_REWARD),
    "counterfactuals": Command("creste_lab.commands.reward", "counterfactuals", "out", ("*/*.json",)),
    "active-learning": Command("creste_lab.commands.reward", "active_learning", "out", _RESUMABLE_ACTIVE),
    "eval-reward": Command("creste_lab.commands.reward", "eval_reward"),
    "run": Command("creste_lab.commands.runtime", "run", "out"),
    "train-runtime-weights": Command("creste_lab.commands.runtime", "train_runtime_weights", "out", _RESUMABLE_REWARD),
    "sim generate": Command("creste_lab.cli", "sim_generate", "out"),
    "sim verify": Command("creste_lab.cli", "sim_verify"),
    "sim areas": Command("creste_lab.cli", "sim_areas"),
    "animate vi": Command("creste_lab.viz.commands", "animate_vi", "out"),
    "animate irl": Command("creste_lab.viz.commands", "animate_irl", "out"),
    "animate replay": Command("creste_lab.viz.commands", "animate_replay_command", "out"),
}
_GROUPS = ("sim", "animate")
"""Commands with a second word (``sim generate``, ``animate vi``)."""


def _usage() -> str:
    return (__doc__ + "\nSubcommands: " + ", ".join(COMMANDS)
            + "\n`creste-lab COMMAND --help` describes each; `--debug` shows tracebacks.\n")  # fmt: skip


def _with_output_cleanup(func: Callable[..., Any], cmd: Command) -> Callable[..., Any]:
    """``func`` run inside :func:`~creste_lab.data.atomic.created_dir_cleanup` of its output folder.

    tyro reads the signature and docstring through ``functools.wraps``, so ``--help`` is unchanged.
    Under ``torchrun`` only rank 0 cleans up: the other ranks write nothing and own no folder.
    """
    output = cmd.output  # a local, so that the check below narrows it inside ``run`` too
    if output is None or os.environ.get("RANK", "0") != "0":
        return func

    @functools.wraps(func)
    def run(*args: Any, **kwargs: Any) -> Any:
        from creste_lab.data.atomic import created_dir_cleanup

        bound = inspect.signature(func).bind(*args, **kwargs)
        bound.apply_defaults()
        out = bound.arguments.get(output)
        with nullcontext() if out is None else created_dir_cleanup(out, keep_if_any=cmd.keep_if_any):
            return func(*args, **kwargs)

    return run


def _one_line(exc: BaseException) -> str:
    """The exception's message on one line; the type is named where the message alone would not say what failed."""
    msg = " ".join(str(exc).split())
    expected = isinstance(exc, (ValueError, OSError)) or type(exc).__module__.startswith("creste_lab")
    if expected and msg:
        return msg
    return f"{type(exc).__name__}{': ' + msg if msg else ''} (--debug shows the traceback)"


def _debug_requested(args: list[str]) -> bool:
    return "--debug" in args or os.environ.get("CRESTE_LAB_DEBUG", "").strip().lower() in ("1", "true", "yes", "on")


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``creste-lab`` console script.

    Args:
        argv: the arguments after the program name (default: ``sys.argv[1:]``).

    Raises:
        SystemExit: 0 after ``--help``; 2 for an unknown command or bad options (tyro's message);
            1 when the command fails, after printing ``creste-lab COMMAND: error: MESSAGE`` to stderr;
            130 on Ctrl-C.
    """
    import importlib

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = sys.argv[1:] if argv is None else list(argv)
    debug = _debug_requested(args)
    args = [a for a in args if a != "--debug"]
    if not args or args[0] in ("-h", "--help"):
        print(_usage())
        raise SystemExit(0 if args else 2)
    name, rest = args[0], args[1:]
    if name in _GROUPS and rest and not rest[0].startswith("-"):
        name, rest = f"{name} {rest[0]}", rest[1:]
    if name not in COMMANDS:
        group = name.split()[0]
        subs = [c.split()[1] for c in COMMANDS if c.startswith(f"{group} ")]
        what = f"{group} needs one of {', '.join(subs)}" if group in _GROUPS else f"unknown command {name!r}"
        print(f"creste-lab: {what}\n\n{_usage()}", file=sys.stderr)
        raise SystemExit(2)
    cmd = COMMANDS[name]
    try:
        func = _with_output_cleanup(getattr(importlib.import_module(cmd.module), cmd.func), cmd)
        tyro.cli(func, args=rest, prog=f"creste-lab {name}")
    except SystemExit:
        raise  # tyro's --help and usage errors, and commands that set their own status
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"creste-lab {name}: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    except Exception as e:
        if debug:
            raise
        print(f"creste-lab {name}: error: {_one_line(e)}", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
