"""``creste-lab animate vi | irl | replay PATH``: GIF (or MP4) animations with quick settings.

- ``vi``: soft value iteration converging on one window of the bundled sample, the reward being the
  operator's hidden cost negated (the oracle reward; lethal cells a finite floor) — a few seconds.
- ``irl``: the MS-FCN reward of one sample window over MaxEnt IRL epochs, trained epoch by epoch on a
  few windows of the bundled sample (lab preset) — about ten seconds.
- ``replay PATH``: a mission replay saved by ``creste-lab evaluate`` (``replays/…/*.npz`` + ``.json``),
  over its area's map when the area can be rebuilt (the long mission's too) — 10–20 s for 60 frames.

Files go into ``--out`` (default ``creste_lab_outputs/animations/``), never into ``data_samples/``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Literal

import tyro

__all__ = ["animate_vi", "animate_irl", "animate_replay_command"]

log = logging.getLogger(__name__)

_OUT = Path("creste_lab_outputs/animations")


def _target(out: Path, name: str, fmt: str) -> Path:
    from creste_lab.data.samples import sample_root

    out = Path(out)
    if out.resolve().is_relative_to(Path(sample_root()).resolve()):
        raise ValueError(f"refusing to write animations into the bundled sample ({out}); choose another --out")
    return out / f"{name}.{fmt}"


def _sample_demos(frames: tuple[int, ...]):
    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.samples import sample_root
    from creste_lab.reward.demos import sequence_demo_set

    root = sample_root()
    seq = CodaDataset(root).sequences()[0]
    return sequence_demo_set(root, seq, preset="lab", frames=frames)


def _agg() -> None:
    import matplotlib

    matplotlib.use("Agg")


def animate_vi(out: Path = _OUT, frame: int = 0, frames: int = 24, format: Literal["gif", "mp4"] = "gif") -> None:
    """Soft value iteration converging on a sample window (oracle reward = −hidden cost), written to OUT/vi.gif.

    Args:
        out: Output folder.
        frame: Sample frame whose window is shown.
        frames: Animation frames (backup counts spaced geometrically up to the lab preset's VI cap).
        format: 'gif', or 'mp4' (needs ffmpeg).
    """
    import torch

    from creste_lab.reward.config import get_reward_preset
    from creste_lab.viz.animate import animate_value_iteration

    _agg()
    path = _target(out, "vi", format)
    demos = _sample_demos((frame,))
    cost = demos.cost[0].clone()
    finite = cost[torch.isfinite(cost)]
    cost[~torch.isfinite(cost)] = 2.0 * float(finite.max()) if finite.numel() else 1.0  # lethal: a finite floor
    res = animate_value_iteration(-cost, demos.start_cells[0], demos.goal_cells[0], get_reward_preset("lab").irl, path,
                                  grid=demos.grid, max_frames=frames, mask=demos.spec.fov_mask())  # fmt: skip
    print(f"animation vi: {res.path} ({res.frames} frames)")


def animate_irl(out: Path = _OUT, epochs: int = 6, windows: int = 4, seed: int = 0, format: Literal["gif", "mp4"] = "gif") -> None:
    """The reward of a sample window over MaxEnt IRL epochs (lab preset, trained epoch by epoch), written to OUT/irl.gif.

    Args:
        out: Output folder.
        epochs: Training epochs (one frame each, plus the initial network).
        windows: Training windows from the sample sequence (every 4th frame); the first is shown.
        seed: Initialisation and shuffling seed.
        format: 'gif', or 'mp4' (needs ffmpeg).
    """
    import torch

    from creste_lab.reward.config import get_reward_preset
    from creste_lab.viz.animate import animate_reward_training, reward_training_snapshots

    _agg()
    if windows < 2:
        raise ValueError(f"--windows must be >= 2 (a training batch needs two windows), got {windows}")
    path = _target(out, "irl", format)
    demos = _sample_demos(tuple(range(0, 4 * windows, 4)))
    cfg = get_reward_preset("lab")
    snaps = reward_training_snapshots(demos, cfg.irl, cfg.msfcn, generator=torch.Generator().manual_seed(seed), epochs=epochs)
    w = demos.windows[0]
    res = animate_reward_training(snaps, demos.grid, path, mask=demos.spec.fov_mask(), path_xy_m=w.xy_ego[: w.n_in_grid])
    print(f"animation irl: {res.path} ({res.frames} frames)")


def animate_replay_command(
    replay: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="PATH")],
    out: Path = _OUT,
    background: Literal["terrain", "cost", "none"] = "terrain",
    world_seed: int = 0,
    world_resolution_m: float = 0.2,
    max_frames: int = 60,
    format: Literal["gif", "mp4"] = "gif",
) -> None:
    """A saved mission replay (PATH: its .npz, .json or stem) tick by tick, written to OUT/replay_NAME.gif.

    Args:
        replay: The replay's .npz / .json / stem, as `creste-lab evaluate` writes under replays/.
        out: Output folder.
        background: 'terrain' or 'cost' (the area rebuilt from the embedded map), or 'none'.
        world_seed: Seed the evaluation built its worlds with (evaluate's --seed).
        world_resolution_m: Raster cell of the evaluation's worlds, metres.
        max_frames: Frames at most (ticks subsampled evenly).
        format: 'gif', or 'mp4' (needs ffmpeg).
    """
    from creste_lab.viz.animate import animate_replay, read_replay

    _agg()
    log_ = read_replay(replay)  # a bad path fails here, before anything is written
    stem = Path(replay).name.removesuffix(".npz").removesuffix(".json")
    path = _target(out, f"replay_{stem}", format)
    world = None
    if background != "none":
        world = _area_world(log_.world_name, world_seed, world_resolution_m)
    res = animate_replay(log_, path, world=world, background="terrain" if background == "none" else background,
                         max_frames=max_frames)  # fmt: skip
    print(f"animation replay: {res.path} ({res.frames} frames){'' if world is not None else ' (no map)'}")


def _area_world(name: str, seed: int, resolution_m: float):
    """The world of area ``name`` as ``creste-lab evaluate`` builds it, or None (with a note) if it is not an area."""
    from creste_lab.eval.commands import LONG_MISSION_AREA
    from creste_lab.osm import read_osm
    from creste_lab.sim.areas import AREAS
    from creste_lab.sim.world import build_world

    # The long mission's area is 700 m (400 m in fast runs: the same place, so the bigger map covers it).
    area = LONG_MISSION_AREA if name == LONG_MISSION_AREA.name else AREAS.get(name)
    if area is None:
        log.warning("animate replay: %r is not an area of the embedded map; drawing without a map", name)
        return None
    return build_world(area, resolution_m=resolution_m, seed=seed, osm=read_osm())
