"""Animations to watch: soft value iteration converging, the reward over IRL epochs, a mission replay.

Each ``animate_*`` function draws its frames with matplotlib (the figure helpers of
:mod:`creste_lab.viz.mpl` where they fit, then only the changing artists are updated per frame) and
writes them to ``out``: a GIF through :class:`matplotlib.animation.PillowWriter` (Pillow is a matplotlib
dependency, so GIF always works), or an MP4 when ``out`` ends in ``.mp4`` and ``ffmpeg`` is on the PATH.
The file is written to a temporary name beside ``out`` and renamed, so a failed run leaves nothing
half-written. Each returns an :class:`AnimationFile` (path and frame count).

The maths stays in the library: value-iteration frames come from
:func:`creste_lab.reward.irl.solve_policy` capped at k backups (soft VI starts from the same V₀ every
time, so the k-backup solution *is* the k-th iterate), and reward snapshots from
:func:`creste_lab.reward.train.train_reward_model` continued one epoch at a time
(:func:`reward_training_snapshots`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib import animation
from matplotlib.collections import LineCollection

from creste_lab.geometry import BevGrid
from creste_lab.viz.mpl import plot_bev_map, terrain_to_rgb

__all__ = [
    "AnimationFile",
    "ffmpeg_available",
    "animate_value_iteration",
    "reward_training_snapshots",
    "animate_reward_training",
    "animate_replay",
    "read_replay",
    "replay_ticks",
    "arc_world_xy",
    "chosen_arc_xy",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AnimationFile:
    """A written animation."""

    path: Path
    """The GIF or MP4 file."""
    frames: int
    """Number of frames written."""


def ffmpeg_available() -> bool:
    """Whether matplotlib can write MP4 (an ``ffmpeg`` executable is on the PATH)."""
    return bool(animation.writers.is_available("ffmpeg"))


def _writer(out: Path, fps: float) -> animation.AbstractMovieWriter:
    # The stubs type ``fps`` as int; the writers divide by it and format it, and matplotlib's own
    # Animation.save passes them a float (1000 / interval), so a float fps is what they take.
    suffix = out.suffix.lower()
    if suffix == ".gif":
        return animation.PillowWriter(fps=fps)  # type: ignore[arg-type]  # stub says int, float works (above)
    if suffix == ".mp4":
        if not ffmpeg_available():
            raise ValueError(f"cannot write {out}: MP4 needs ffmpeg on the PATH (not found); write a .gif instead")
        return animation.FFMpegWriter(fps=fps)  # type: ignore[arg-type]  # stub says int, float works (above)
    raise ValueError(f"cannot write {out}: the animation file must end in .gif or .mp4, not {suffix or 'nothing'!r}")


def _save(fig, update, n_frames: int, out: str | Path, fps: float, dpi: int) -> AnimationFile:
    """Render ``update(i)`` for every frame into ``out`` (atomically) and close ``fig``."""
    out = Path(out)
    writer = _writer(out, fps)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}{out.suffix}")
    try:
        update(0)
        fig.tight_layout()  # laid out once, with the first frame's (two-line) title in place
        with writer.saving(fig, str(tmp), dpi):
            for i in range(n_frames):
                update(i)
                writer.grab_frame()
        os.replace(tmp, out)
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    log.info("wrote %s (%d frames)", out, n_frames)
    return AnimationFile(out, n_frames)


def _as_map(x, name: str) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{name}: expected an (H, W) numeric map, got shape {a.shape} of {a.dtype}")
    return a.astype(np.float64)


def _check_cell(cell, shape: tuple[int, int], name: str) -> tuple[int, int]:
    c = np.asarray(cell).reshape(-1)
    if c.shape != (2,):
        raise ValueError(f"{name}: expected a (row, col) cell, got {np.asarray(cell).tolist()}")
    r, k = int(c[0]), int(c[1])
    if not (0 <= r < shape[0] and 0 <= k < shape[1]):
        raise ValueError(f"{name}: cell ({r}, {k}) is outside the {shape[0]}×{shape[1]} grid")
    return r, k


def _cell_display(grid: BevGrid, cell: tuple[int, int]) -> tuple[float, float]:
    """A cell centre in the BEV display coordinates of :mod:`creste_lab.viz.mpl` (−y right, x up)."""
    xy = grid.cell_to_world(np.asarray([cell], np.float64))[0]
    return -float(xy[1]), float(xy[0])


# --------------------------------------------------------------------------------------------
# Soft value iteration
# --------------------------------------------------------------------------------------------


def animate_value_iteration(
    reward, start, goal, cfg, out: str | Path, *, grid: BevGrid | None = None, backups: Sequence[int] | None = None,
    max_frames: int = 30, mask: np.ndarray | None = None, fps: float = 6.0, dpi: int = 80,
) -> AnimationFile:  # fmt: skip
    """Animate the soft value V over the Bellman backups of soft value iteration, from V₀ to convergence.

    Frame k shows V after k backups of :func:`creste_lab.reward.irl.solve_policy` (the IRL loss's VI:
    absorbing goal, ``cfg``'s γ, slip and temperature; with ``cfg.visitation == "distribution"`` the
    reward is shifted to max 0 first, so V is that of the shifted reward). The goal's value spreads out
    one cell per backup. The colour range is fixed over all frames and excludes the goal cell (its value
    is the large fixed ``goal_value``); the title gives the backup count and the max change of V.

    Args:
        reward: (H, W) reward r(s), reward units (a tensor or an array).
        start: (row, col) start cell, drawn as a white circle.
        goal: (row, col) goal cell, drawn as a gold star.
        cfg: an :class:`~creste_lab.reward.config.IrlConfig` (MDP settings; ``vi_iters`` is the last frame's
            backup count unless ``backups`` is given).
        out: ``.gif`` (or ``.mp4`` with ffmpeg) file to write.
        grid: the grid the reward lives on (axes in metres); None: a forward-half grid of 1 m cells,
            so the axes count cells.
        backups: backup counts to show, increasing (default: up to ``max_frames`` counts spaced
            geometrically from 1 to ``cfg.vi_iters``, so the early spreading is seen in detail).
        max_frames: frame cap of the default ``backups``.
        mask: optional (H, W) bool cells to colour (e.g. the FOV); others grey.
        fps: frames per second.
        dpi: resolution of the frames.

    Returns:
        The :class:`AnimationFile`.

    Raises:
        ValueError: on a reward that is not an (H, W) finite map, a start or goal off the grid, a grid of
            another shape, empty or non-increasing ``backups``, or an unsupported file type.
    """
    from creste_lab.reward.irl import solve_policy

    r = _as_map(reward, "animate_value_iteration: reward")
    if not np.isfinite(r).all():
        raise ValueError("animate_value_iteration: reward has NaN or infinite cells (clip lethal cells to a finite value)")
    H, W = r.shape
    if grid is None:
        grid = BevGrid(rows=H, cols=W, resolution_m=1.0, x_max_m=float(H), y_max_m=W / 2.0)
    if grid.shape != (H, W):
        raise ValueError(f"animate_value_iteration: reward {r.shape} does not match grid {grid.shape}")
    s_cell, g_cell = _check_cell(start, (H, W), "animate_value_iteration: start"), _check_cell(goal, (H, W), "animate_value_iteration: goal")
    if backups is None:
        ks = np.unique(np.round(np.geomspace(1, max(cfg.vi_iters, 1), max(1, max_frames))).astype(int))
    else:
        ks = np.asarray(list(backups), dtype=int)
        if ks.size == 0 or ks.min() < 1 or np.any(np.diff(ks) <= 0):
            raise ValueError(f"animate_value_iteration: backups must be increasing counts >= 1, got {ks.tolist()}")
    r_t = torch.as_tensor(r, dtype=torch.float32)[None]
    s_t, g_t = torch.tensor([s_cell]), torch.tensor([g_cell])
    values, residuals = [], []
    for k in ks:
        pol, _ = solve_policy(r_t, s_t, g_t, dataclasses.replace(cfg, vi_iters=int(k), vi_tol=None, horizon=1))
        values.append(pol.V[0].numpy().astype(np.float64))
        residuals.append(float(pol.residual[0]))
    off_goal = np.ones((H, W), bool)
    off_goal[g_cell] = False
    shown = off_goal if mask is None else (off_goal & np.asarray(mask, bool))
    stack = np.stack(values)
    vmin, vmax = float(stack[:, shown].min()), float(stack[:, shown].max())
    vmax = max(vmax, vmin + 1e-6)

    fig, ax = plt.subplots(figsize=(6.4, 3.9))
    plot_bev_map(ax, values[0], grid, label="soft value V (reward units)", cmap="magma", vmin=vmin, vmax=vmax, mask=shown)
    im = ax.images[0]
    ax.plot(*_cell_display(grid, s_cell), "o", ms=8, mfc="white", mec="k", label="start")
    ax.plot(*_cell_display(grid, g_cell), "*", ms=15, color="gold", mec="k", label="goal")
    ax.legend(fontsize=7, loc="lower right", framealpha=0.8)
    title = ax.set_title("", fontsize=9)

    def update(i: int) -> None:
        im.set_data(np.ma.masked_array(values[i], ~shown))
        title.set_text(f"soft value iteration: backup {ks[i]} of {ks[-1]}   max|ΔV| = {residuals[i]:.3g}\n"
                       f"γ = {cfg.discount}, slip = {cfg.slip}, T = {cfg.temperature}")  # fmt: skip

    return _save(fig, update, len(ks), out, fps, dpi)


# --------------------------------------------------------------------------------------------
# Reward over IRL epochs
# --------------------------------------------------------------------------------------------


def reward_training_snapshots(demos, irl, msfcn, *, generator: torch.Generator, epochs: int | None = None,
                              window: int = 0, **train_kwargs) -> list[tuple[int, np.ndarray]]:  # fmt: skip
    """Train the reward one epoch at a time and return ``(epoch, reward map)`` after each (and at 0).

    Each epoch is a call of :func:`~creste_lab.reward.train.train_reward_model` with ``epochs=1`` that
    continues the previous call's network (``model=``), at the learning rate the exponential schedule
    would have reached (``lr · lr_gamma^epoch``). The optimiser's moments restart every epoch, so the
    result is close to, not identical with, one run of ``epochs`` epochs; it is for watching, not for
    reporting numbers.

    Args:
        demos: the :class:`~creste_lab.reward.demos.DemoSet` to train on.
        irl: an :class:`~creste_lab.reward.config.IrlConfig`.
        msfcn: the network config.
        generator: initialisation and shuffling randomness (consumed).
        epochs: epochs to run (default: ``irl.epochs``).
        window: the window whose reward map is snapshotted.
        **train_kwargs: passed on (``cf_visits=``, ``encoder=``, …).

    Returns:
        ``epochs + 1`` pairs ``(epoch, (H, W) reward)``, epoch 0 being the initial network.

    Raises:
        ValueError: if ``window`` is not a window of ``demos`` or ``epochs < 1``.
    """
    from creste_lab.reward.train import predict_reward, train_reward_model

    n = irl.epochs if epochs is None else int(epochs)
    if n < 1:
        raise ValueError(f"reward_training_snapshots: epochs must be >= 1, got {n}")
    if not 0 <= window < len(demos):
        raise ValueError(f"reward_training_snapshots: window {window} is not one of the {len(demos)} windows")
    x = demos.features[window : window + 1]
    encoder = train_kwargs.get("encoder")
    model = train_reward_model(demos, dataclasses.replace(irl, epochs=0), msfcn, generator=generator, **train_kwargs).model
    snaps = [(0, predict_reward(model, x, encoder=encoder)[0].numpy())]
    for e in range(n):
        step = dataclasses.replace(irl, epochs=1, lr=irl.lr * irl.lr_gamma**e)
        model = train_reward_model(demos, step, msfcn, generator=generator, model=model, **train_kwargs).model
        snaps.append((e + 1, predict_reward(model, x, encoder=encoder)[0].numpy()))
    return snaps


def animate_reward_training(
    frames_of_reward: Sequence[tuple[int, np.ndarray]], grid: BevGrid, out: str | Path, *, mask: np.ndarray | None = None,
    path_xy_m: np.ndarray | None = None, label: str = "reward r_φ (a.u., higher = preferred)", fps: float = 3.0, dpi: int = 80,
) -> AnimationFile:  # fmt: skip
    """Animate a reward map over IRL epochs (e.g. :func:`reward_training_snapshots`).

    The colour range is fixed over all frames (min to max over ``mask``), so a region that the training
    pushes down darkens; cells outside ``mask`` (the camera's FOV, where the loss never constrains the
    reward) are grey.

    Args:
        frames_of_reward: ``(epoch, (H, W) reward)`` pairs, in the order to show.
        grid: the reward grid.
        out: ``.gif`` (or ``.mp4`` with ffmpeg) file to write.
        mask: optional (H, W) bool FOV mask.
        path_xy_m: optional (K, 2) ego-frame expert path of the window, drawn in white.
        label: colour-bar label, with units.
        fps: frames per second.
        dpi: resolution of the frames.

    Returns:
        The :class:`AnimationFile`.

    Raises:
        ValueError: on no frames, a map of another shape than ``grid``, a non-finite map, or an
            unsupported file type.
    """
    frames = list(frames_of_reward)
    if not frames:
        raise ValueError("animate_reward_training: no frames (give a list of (epoch, reward map))")
    maps = []
    for k, item in enumerate(frames):
        if not (isinstance(item, (tuple, list)) and len(item) == 2):
            raise ValueError(f"animate_reward_training: frame {k} is not an (epoch, reward map) pair")
        m = _as_map(item[1], f"animate_reward_training: frame {k} (epoch {item[0]})")
        if m.shape != grid.shape:
            raise ValueError(f"animate_reward_training: frame {k} map {m.shape} does not match grid {grid.shape}")
        if not np.isfinite(m).all():
            raise ValueError(f"animate_reward_training: frame {k} (epoch {item[0]}) has NaN or infinite cells")
        maps.append(m)
    shown = np.ones(grid.shape, bool) if mask is None else np.asarray(mask, bool)
    if shown.shape != grid.shape:
        raise ValueError(f"animate_reward_training: mask {shown.shape} does not match grid {grid.shape}")
    stack = np.stack(maps)
    vmin, vmax = float(stack[:, shown].min()), float(stack[:, shown].max())
    vmax = max(vmax, vmin + 1e-6)

    fig, ax = plt.subplots(figsize=(6.4, 3.9))
    plot_bev_map(ax, maps[0], grid, label=label, vmin=vmin, vmax=vmax, mask=shown)
    im = ax.images[0]
    if path_xy_m is not None:
        p = np.asarray(path_xy_m, np.float64)
        ax.plot(-p[:, 1], p[:, 0], "-", color="w", lw=1.5, label="expert path")
        ax.legend(fontsize=7, loc="lower right", framealpha=0.8)
    title = ax.set_title("", fontsize=9)
    last = frames[-1][0]

    def update(i: int) -> None:
        im.set_data(np.ma.masked_array(maps[i], ~shown))
        m = maps[i][shown]
        title.set_text(f"MaxEnt IRL: reward after epoch {frames[i][0]} of {last}   (in FOV: {m.min():.2f} … {m.max():.2f})")

    return _save(fig, update, len(frames), out, fps, dpi)


# --------------------------------------------------------------------------------------------
# Mission replay
# --------------------------------------------------------------------------------------------


def read_replay(replay):
    """A :class:`~creste_lab.eval.mission.MissionLog` as it is, or the replay saved at a stem / .npz / .json path.

    Raises:
        ValueError: if the path has no replay pair, or ``replay`` is neither a log nor a path.
    """
    from creste_lab.eval.mission import MissionLog
    from creste_lab.eval.replay import load_replay

    if isinstance(replay, MissionLog):
        return replay
    if isinstance(replay, (str, Path)):
        stem = Path(replay)
        stem = stem.with_suffix("") if stem.suffix in (".npz", ".json") else stem
        for p in (stem.with_suffix(".json"), stem.with_suffix(".npz")):
            if not p.is_file():
                raise ValueError(f"no replay at {stem}: {p} does not exist (give the .npz/.json pair that `creste-lab evaluate` writes under replays/)")
        return load_replay(stem)
    raise ValueError(f"replay must be a MissionLog or the path of a saved replay, got {type(replay).__name__}")


def replay_ticks(n_ticks: int, max_frames: int) -> np.ndarray:
    """The ticks a replay of ``n_ticks`` shows: all of them, or ``max_frames`` evenly spaced (first and last included).

    Example:
        >>> replay_ticks(5, 10).tolist(), replay_ticks(101, 3).tolist()
        ([0, 1, 2, 3, 4], [0, 50, 100])
    """
    if n_ticks < 1:
        raise ValueError("replay_ticks: the replay has no ticks")
    if max_frames < 1:
        raise ValueError(f"replay_ticks: max_frames must be >= 1, got {max_frames}")
    return np.unique(np.round(np.linspace(0, n_ticks - 1, min(n_ticks, max_frames))).astype(int))


def arc_world_xy(pose: np.ndarray, xy_ego: np.ndarray) -> np.ndarray:
    """Ego-frame points (…, 2) (x forward, y left) to the world frame at ``pose`` (x, y, yaw)."""
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    x, y = xy_ego[..., 0], xy_ego[..., 1]
    return np.stack([pose[0] + c * x - s * y, pose[1] + s * x + c * y], -1)


def chosen_arc_xy(pose: np.ndarray, curvature_m_inv: float, length_m: float, samples: int = 30) -> np.ndarray:
    """(samples + 1, 2) world points of the constant-curvature arc of ``length_m`` driven from ``pose``."""
    from creste_lab.planning.arcs import ArcSet

    s = np.linspace(0.0, length_m, samples + 1)
    ego = ArcSet.pose_at(np.full_like(s, curvature_m_inv), s)[:, :2]
    return arc_world_xy(pose, ego)


def _world_crop(world, xy_m: np.ndarray, margin_m: float) -> tuple[slice, slice, tuple[float, float, float, float]] | None:
    """Rows, columns and imshow extent of the part of ``world`` within ``margin_m`` of the points (None: outside)."""
    g = world.grid
    lo, hi = xy_m.min(0) - margin_m, xy_m.max(0) + margin_m
    j0, j1 = max(math.floor((lo[0] - g.x0_m) / g.resolution_m), 0), min(math.ceil((hi[0] - g.x0_m) / g.resolution_m), g.nx)
    i0, i1 = max(math.floor((lo[1] - g.y0_m) / g.resolution_m), 0), min(math.ceil((hi[1] - g.y0_m) / g.resolution_m), g.ny)
    if j1 <= j0 or i1 <= i0:
        return None
    r = g.resolution_m
    return slice(i0, i1), slice(j0, j1), (g.x0_m + j0 * r, g.x0_m + j1 * r, g.y0_m + i0 * r, g.y0_m + i1 * r)


def _robot_triangle(pose: np.ndarray, size_m: float) -> np.ndarray:
    tri = np.array([[size_m, 0.0], [-0.6 * size_m, 0.55 * size_m], [-0.6 * size_m, -0.55 * size_m]])
    return arc_world_xy(pose, tri)


def _replay_background(fig, ax, world, lg, half: float, background: str) -> None:
    """Draw ``world`` around the route and the path: its terrain colours, or its hidden cost with a colour bar."""
    crop = None if world is None else _world_crop(world, np.vstack([lg.mission.route_xy_m, lg.pose[:, :2]]), half)
    if crop is None:
        return
    rows, cols, ext = crop
    if background == "terrain":
        ax.imshow(terrain_to_rgb(world.terrain[rows, cols]), origin="lower", extent=ext, interpolation="nearest")
    else:
        cost = np.asarray(world.cost[rows, cols], np.float64)
        finite = cost[np.isfinite(cost)]
        hi = float(finite.max()) if finite.size else 1.0
        cm = plt.get_cmap("YlGnBu").with_extremes(over=(0.85, 0.1, 0.1))
        im = ax.imshow(np.where(np.isposinf(cost), 2 * hi + 1, cost), origin="lower", extent=ext,
                       interpolation="nearest", cmap=cm, vmin=float(finite.min()) if finite.size else 0.0, vmax=hi)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03, extend="max",
                     label="hidden operator cost per metre (red: lethal)")


def _replay_artists(ax, lg) -> tuple:
    """Draw the route and subgoals; return the per-tick artists ``(fan, driven, chosen, robot, marks, title)``."""
    route = lg.mission.route_xy_m
    ax.plot(route[:, 0], route[:, 1], "k--", lw=1.0, label="OSM route")
    sg = lg.mission.subgoals_xy_m
    ax.plot(sg[:, 0], sg[:, 1], "o", ms=3, mfc="white", mec="k", lw=0, label="subgoals")
    fan_lines = LineCollection([], colors="0.45", linewidths=0.7, alpha=0.8, label="candidate arcs (unscored)")
    ax.add_collection(fan_lines)
    (driven,) = ax.plot([], [], "-", color="navy", lw=1.8, label="driven")
    (chosen,) = ax.plot([], [], "-", color="magenta", lw=3.0, label="chosen arc")
    robot = plt.Polygon(np.zeros((3, 2)), closed=True, fc="yellow", ec="k", lw=1.2, zorder=5)
    ax.add_patch(robot)
    marks = []
    for k, iv in enumerate(lg.interventions):
        (m,) = ax.plot(*iv.xy_before, "+" if iv.fault == "traffic" else "x", color="red", ms=11, mew=2.5, zorder=6,
                       label="intervention" if k == 0 else None, visible=False)  # fmt: skip
        marks.append((iv.tick, m))
    ax.legend(fontsize=7, loc="upper left", framealpha=0.8)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    title = ax.set_title("", fontsize=9)
    return fan_lines, driven, chosen, robot, marks, title


def _broken_path(lg) -> tuple[np.ndarray, np.ndarray]:
    """The driven path with a NaN row after each reset tick, and the row of each tick in it."""
    T = len(lg.t_s)
    # The operator's carry after a reset is not driven.
    path = lg.pose[:, :2].copy()
    cuts = sorted({iv.tick for iv in lg.interventions if 0 <= iv.tick < T - 1})
    path_nan = np.insert(path, [c + 1 for c in cuts], np.nan, axis=0)
    where = np.arange(T) + np.searchsorted(np.asarray(cuts), np.arange(T), side="left")  # row of tick t in path_nan
    return path_nan, where


def animate_replay(
    replay, out: str | Path, *, world=None, arcs=None, background: str = "terrain", window_m: float = 24.0,
    max_frames: int = 60, fps: float = 10.0, dpi: int = 72,
) -> AnimationFile:  # fmt: skip
    """Animate a closed-loop mission replay tick by tick, the view following the robot.

    What a saved replay (:mod:`creste_lab.eval.replay`) holds, and so what is drawn: the route and its
    subgoals, the true pose per tick (the robot triangle and the path driven so far, broken at each
    operator reset), the navigator's mode, the chosen arc's index and curvature (the chosen arc is drawn
    from the curvature, thick and magenta), and the interventions (an ``x`` at the spot, appearing at its
    tick). The replay does **not** store the cost maps the navigator planned on nor the arcs' scores: the
    candidate fan drawn in grey is the arc fan of ``arcs`` (default: the default navigator's 31 arcs,
    which the saved arc indices refer to), unscored; the map under the robot is the world's terrain, or
    with ``background="cost"`` the operator's hidden cost per metre — ground truth, not what the method
    saw. Without ``world`` there is no map: the route, path and arcs on white.

    Args:
        replay: a :class:`~creste_lab.eval.mission.MissionLog` or the stem / .npz / .json path of a saved replay.
        out: ``.gif`` (or ``.mp4`` with ffmpeg) file to write.
        world: the :class:`~creste_lab.sim.scene.World` the mission ran in, for the map (optional).
        arcs: the candidate :class:`~creste_lab.planning.arcs.ArcSet` (default: ``make_arcs()`` of the
            default navigator).
        background: ``"terrain"`` (class colours) or ``"cost"`` (hidden cost; lethal cells red).
        window_m: side of the square view around the robot, metres.
        max_frames: frames at most (the ticks are subsampled evenly beyond that).
        fps: frames per second.
        dpi: resolution of the frames.

    Returns:
        The :class:`AnimationFile`.

    Raises:
        ValueError: if the replay cannot be read, has no ticks, names an arc outside the fan, or on a bad
            ``background`` / ``window_m`` / file type.
    """
    from creste_lab.eval.mission import MODES, MissionConfig
    from creste_lab.planning.arcs import make_arcs

    lg = read_replay(replay)
    if background not in ("terrain", "cost"):
        raise ValueError(f"animate_replay: background must be 'terrain' or 'cost', got {background!r}")
    if not window_m > 0:
        raise ValueError(f"animate_replay: window_m must be > 0, got {window_m}")
    T = len(lg.t_s)
    ticks = replay_ticks(T, max_frames)
    fan = make_arcs(MissionConfig().navigator.arcs) if arcs is None else arcs
    used = lg.arc_index[lg.arc_index >= 0]
    if used.size and int(used.max()) >= len(fan):
        raise ValueError(f"animate_replay: the replay chose arc {int(used.max())} but the fan has {len(fan)} arcs; pass the fan the mission used")
    arc_len = float(np.max(fan.length_m))

    half = window_m / 2.0
    fig, ax = plt.subplots(figsize=(6.0, 6.0))
    _replay_background(fig, ax, world, lg, half, background)
    fan_lines, driven, chosen, robot, marks, title = _replay_artists(ax, lg)
    path_nan, where = _broken_path(lg)

    def update(i: int) -> None:
        t = int(ticks[i])
        pose = lg.pose[t]
        driven.set_data(path_nan[: where[t] + 1, 0], path_nan[: where[t] + 1, 1])
        mode = MODES[int(lg.mode[t])] if 0 <= int(lg.mode[t]) < len(MODES) else "?"
        if mode == "arc":
            fan_lines.set_segments(list(arc_world_xy(pose, np.concatenate([np.zeros((len(fan), 1, 2)), fan.xy_m], 1))))
        else:
            fan_lines.set_segments([])
        if int(lg.arc_index[t]) >= 0:
            xy = chosen_arc_xy(pose, float(lg.curvature_m_inv[t]), arc_len)
            chosen.set_data(xy[:, 0], xy[:, 1])
        else:
            chosen.set_data([], [])
        robot.set_xy(_robot_triangle(pose, 0.9))
        n_iv = 0
        for tick, m in marks:
            m.set_visible(tick <= t)
            n_iv += tick <= t
        ax.set_xlim(pose[0] - half, pose[0] + half)
        ax.set_ylim(pose[1] - half, pose[1] + half)
        title.set_text(f"{lg.method or 'replay'} · {lg.mission.name} · t = {lg.t_s[t]:.1f} s (tick {t}/{T - 1})\n"
                       f"mode {mode}, v = {lg.v_mps[t]:.2f} m/s, interventions so far {n_iv}")  # fmt: skip

    return _save(fig, update, len(ticks), out, fps, dpi)
