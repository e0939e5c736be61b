"""Figures of missions and planning steps: functions that take a matplotlib ``Axes`` and return it.

Nothing here imports matplotlib at module level (the caller makes the figure); colours of the
terrain come from :mod:`creste_lab.viz.mpl`, imported inside the functions.
"""

from __future__ import annotations

from itertools import pairwise
from typing import Any

import numpy as np

from creste_lab.eval.mission import MissionLog
from creste_lab.geometry import BevGrid
from creste_lab.planning.arcs import ArcScores, ArcSet
from creste_lab.sim.scene import World

__all__ = ["plot_arc_fan", "plot_mission_map"]

_REASON_COLOUR = {
    "lethal": "red",
    "road": "orange",
    "grass_dirt": "yellowgreen",
    "no_progress": "magenta",
    "no_arc": "cyan",
}


def plot_mission_map(
    ax: Any, world: World, log: MissionLog, *, margin_m: float = 15.0, title: str | None = None
) -> Any:
    """The terrain around a mission with its route, subgoals, driven path and interventions marked
    (``x`` the robot's faults, ``+`` traffic, coloured by reason).

    Args:
        ax: a matplotlib Axes.
        world: the world the mission ran in.
        log: the mission's record.
        margin_m: margin around the route's bounding box, metres.
        title: optional title (default: method, mission and the intervention count).

    Returns:
        ``ax``.
    """
    from creste_lab.viz.mpl import terrain_patches, terrain_to_rgb

    route = log.mission.route_xy_m
    lo = np.minimum(route.min(0), log.pose[:, :2].min(0) if len(log.pose) else route.min(0)) - margin_m
    hi = np.maximum(route.max(0), log.pose[:, :2].max(0) if len(log.pose) else route.max(0)) + margin_m
    g = world.grid
    (i0, j0), _ = g.world_to_index(np.maximum(lo, [g.x0_m, g.y0_m]))
    (i1, j1), _ = g.world_to_index(
        np.minimum(hi, [g.x0_m + g.nx * g.resolution_m, g.y0_m + g.ny * g.resolution_m]) - 1e-6
    )
    i0, j0 = max(int(i0), 0), max(int(j0), 0)
    i1, j1 = min(int(i1) + 1, g.ny), min(int(j1) + 1, g.nx)
    ext = (
        g.x0_m + j0 * g.resolution_m,
        g.x0_m + j1 * g.resolution_m,
        g.y0_m + i0 * g.resolution_m,
        g.y0_m + i1 * g.resolution_m,
    )
    crop = world.terrain[i0:i1, j0:j1]
    ax.imshow(terrain_to_rgb(crop), origin="lower", extent=ext, interpolation="nearest")
    ax.plot(route[:, 0], route[:, 1], "k--", lw=1.2, label="OSM route")
    sg = log.mission.subgoals_xy_m
    ax.plot(sg[:, 0], sg[:, 1], "o", ms=3, mfc="white", mec="k", lw=0, label="subgoals (10 m)")
    # The driven path, broken at each reset (the operator's carry is not driven).
    cuts = [0] + [i.tick + 1 for i in log.interventions] + [len(log.pose)]
    for k, (a, b) in enumerate(pairwise(cuts)):
        seg = log.pose[a:b, :2]
        if len(seg) > 1:
            ax.plot(seg[:, 0], seg[:, 1], "-", color="navy", lw=1.8, label="driven" if k == 0 else None)
    seen: set[str] = set()
    for i in log.interventions:
        col = _REASON_COLOUR.get(i.reason, "red")
        traffic = getattr(i, "fault", "robot") == "traffic"
        name = f"intervention: {i.reason}" + (" (traffic)" if traffic else "")
        ax.plot(*i.xy_before, "+" if traffic else "x", color=col, ms=10 if traffic else 9, mew=2.5,
                label=name if name not in seen else None)  # fmt: skip
        ax.annotate("", xy=i.xy_after, xytext=i.xy_before, arrowprops={"arrowstyle": "->", "color": col, "lw": 1})
        seen.add(name)
    ax.plot(*route[0], "s", color="lime", mec="k", ms=8, label="start")
    ax.plot(*route[-1], "*", color="gold", mec="k", ms=14, label="goal")
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=handles + terrain_patches(crop), fontsize=7, loc="best", framealpha=0.85, ncol=2)
    if title is None:
        title = (f"{log.method}: {log.mission.name}, {log.mission.length_m:.0f} m route, "
                 f"{len(log.interventions)} interventions, {log.distance_m:.0f} m driven")  # fmt: skip
    ax.set_title(title, fontsize=9)
    return ax


def plot_arc_fan(
    ax: Any,
    cost: np.ndarray,
    grid: BevGrid,
    arcs: ArcSet,
    scores: ArcScores,
    *,
    carrot_xy: np.ndarray | None = None,
    lethal: np.ndarray | None = None,
    chosen: int | None = None,
) -> Any:
    """An ego cost map (forward up, left to the left) with the arc fan coloured by score.

    Each arc is drawn solid up to its free length (coloured by score, blue = best) and dotted grey beyond
    it (infeasible arcs entirely dotted); the chosen arc is thick; the carrot is a star.

    Returns:
        ``ax``.
    """
    import matplotlib

    ext = (grid.y_max_m, grid.y_min_m, grid.x_min_m, grid.x_max_m)  # columns run left (+y) to right
    ax.imshow(cost, cmap="viridis", vmin=0, vmax=1, extent=ext, interpolation="nearest")
    if lethal is not None and lethal.any():
        over = np.zeros(lethal.shape + (4,))
        over[lethal] = (1.0, 0.0, 0.0, 0.8)
        ax.imshow(over, extent=ext, interpolation="nearest")
    tot = scores.total[np.isfinite(scores.total)]
    lo, hi = (float(tot.min()), float(tot.max())) if len(tot) else (0.0, 1.0)
    cmap = matplotlib.colormaps["coolwarm"]
    for n in range(len(arcs)):
        xy = np.concatenate([[[0.0, 0.0]], arcs.xy_m[n]])
        free = (
            len(xy) if scores.free_length_m is None else 1 + int(np.sum(arcs.s_m[n] <= scores.free_length_m[n] + 1e-9))
        )
        ax.plot(xy[max(free - 1, 0) :, 1], xy[max(free - 1, 0) :, 0], ":", color="0.6", lw=0.8)  # the cut-off part
        if scores.feasible[n]:
            t = (scores.total[n] - lo) / max(hi - lo, 1e-9)
            ax.plot(xy[:free, 1], xy[:free, 0], "-", color=cmap(t), lw=3.0 if n == chosen else 1.0)
    if carrot_xy is not None:
        ax.plot(carrot_xy[1], carrot_xy[0], "*", color="gold", mec="k", ms=14)
    ax.set_xlim(grid.y_max_m, grid.y_min_m)
    ax.set_ylim(grid.x_min_m, grid.x_max_m)
    ax.set_xlabel("y (left) [m]")
    ax.set_ylabel("x (forward) [m]")
    return ax
