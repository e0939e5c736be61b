"""Matplotlib figures: each function draws on an ``ax`` it is given and returns it (no ``show``, no files)."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.patches import Patch

from creste_lab.geometry import BevGrid, RasterGrid
from creste_lab.planning.arcs import ArcScores, ArcSet
from creste_lab.sim.scene import Terrain

__all__ = [
    "TERRAIN_RGB",
    "terrain_to_rgb",
    "plot_image_with_lidar",
    "plot_bev_terrain",
    "plot_bev_path",
    "plot_world_map",
    "terrain_legend",
    "terrain_patches",
    "LETHAL_COLOR",
    "plot_bev_map",
    "plot_bev_cost",
    "plot_bev_change",
    "plot_bev_policy",
    "plot_bev_rgb",
    "plot_bev_arcs",
]

TERRAIN_RGB = {
    Terrain.UNKNOWN: (40, 40, 40),
    Terrain.ROAD: (90, 90, 96),
    Terrain.SIDEWALK: (200, 196, 186),
    Terrain.FOOTWAY: (222, 205, 160),
    Terrain.CROSSWALK: (250, 250, 250),
    Terrain.GRASS: (96, 170, 80),
    Terrain.DIRT: (150, 110, 70),
    Terrain.BUILDING: (170, 80, 70),
    Terrain.CURB: (255, 140, 0),
    Terrain.RAMP: (0, 200, 220),
    Terrain.POLE: (30, 30, 200),
    Terrain.TREE: (20, 90, 30),
    Terrain.BENCH: (130, 60, 160),
    Terrain.PARKED_CAR: (220, 200, 0),
    Terrain.PEDESTRIAN: (255, 0, 120),
    Terrain.CAR: (255, 60, 0),
}
"""Display colours of the terrain classes (not the rendered albedo)."""

_LUT = np.zeros((256, 3), np.uint8)
for _k, _v in TERRAIN_RGB.items():
    _LUT[int(_k)] = _v


def terrain_to_rgb(terrain: np.ndarray) -> np.ndarray:
    """(…) uint8 class ids to (…, 3) uint8 display colours."""
    return _LUT[np.asarray(terrain, dtype=np.uint8)]


def _rgb01(rgb: tuple[int, int, int]) -> tuple[float, float, float]:
    """A 0–255 colour as matplotlib's 0–1 floats."""
    r, g, b = rgb
    return r / 255, g / 255, b / 255


def terrain_patches(classes: np.ndarray | None = None) -> list[Patch]:
    """Legend patches (the display colour, the class name) of the terrain classes present in ``classes`` (all if None)."""
    present = sorted(set(np.unique(classes).tolist())) if classes is not None else [int(t) for t in Terrain]
    known = {int(t) for t in Terrain}
    return [Patch(color=_rgb01(TERRAIN_RGB[Terrain(c)]), label=Terrain(c).name.lower()) for c in present if c in known]


def terrain_legend(ax: Axes, classes: np.ndarray | None = None, **kw) -> Axes:
    """Add a legend of the terrain classes present in ``classes`` (all if None)."""
    ax.legend(handles=terrain_patches(classes), fontsize=7, loc=kw.pop("loc", "upper right"), framealpha=0.8, **kw)
    return ax


def plot_image_with_lidar(ax: Axes, image_rgb: np.ndarray, uv: np.ndarray, depth_m: np.ndarray, *, max_depth_m: float = 25.0, s: float = 2.0) -> Axes:
    """The camera image with projected LiDAR points coloured by depth."""
    ax.imshow(image_rgb)
    sc = ax.scatter(uv[:, 0] - 0.5, uv[:, 1] - 0.5, c=np.clip(depth_m, 0, max_depth_m), s=s, cmap="turbo", vmin=0, vmax=max_depth_m, linewidths=0)
    plt.colorbar(sc, ax=ax, fraction=0.03, label="LiDAR depth [m]")
    ax.set_xlim(0, image_rgb.shape[1])
    ax.set_ylim(image_rgb.shape[0], 0)
    ax.set_axis_off()
    return ax


def _bev_extent(grid: BevGrid) -> tuple[float, float, float, float]:
    # imshow extent (left, right, bottom, top) in display coordinates where x_disp = −y (left is left) and y_disp = x.
    return (-grid.y_max_m, -grid.y_min_m, grid.x_min_m, grid.x_max_m)


def plot_bev_terrain(ax: Axes, terrain_bev: np.ndarray, grid: BevGrid, *, fov_mask: np.ndarray | None = None) -> Axes:
    """A BEV class map in the ego frame: forward up, left left, axes in metres (robot at the origin)."""
    if terrain_bev.shape != grid.shape:
        raise ValueError(f"plot_bev_terrain: map {terrain_bev.shape} does not match grid {grid.shape}")
    rgb = terrain_to_rgb(terrain_bev).astype(np.float64) / 255.0
    if fov_mask is not None:
        rgb = np.where(fov_mask[..., None], rgb, 0.55 * rgb)
    ax.imshow(rgb, extent=_bev_extent(grid), interpolation="nearest")
    ax.plot([0], [0], marker=(3, 0, 0), ms=12, color="k")
    ax.set_xlabel("−y (right) [m]")
    ax.set_ylabel("x (forward) [m]")
    return ax


def plot_bev_path(ax: Axes, xy_ego_m: np.ndarray, *, label: str | None = None, **kw) -> Axes:
    """A path given in ego (x, y) metres on a BEV drawn by :func:`plot_bev_terrain`."""
    xy = np.asarray(xy_ego_m)
    ax.plot(-xy[:, 1], xy[:, 0], label=label, **kw)
    return ax


def plot_world_map(ax: Axes, terrain: np.ndarray, grid: RasterGrid, *, paths: dict[str, np.ndarray] | None = None) -> Axes:
    """A north-up world raster with optional world-frame (x east, y north) polylines."""
    ax.imshow(terrain_to_rgb(terrain), origin="lower", extent=grid.extent_m, interpolation="nearest")
    for name, xy in (paths or {}).items():
        ax.plot(xy[:, 0], xy[:, 1], lw=2, label=name)
    if paths:
        ax.legend(fontsize=8, loc="lower left")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    return ax


LETHAL_COLOR = (0.85, 0.1, 0.1)
"""Display colour of lethal (+inf cost) cells in :func:`plot_bev_cost`."""

_OUTSIDE_GREY = (0.78, 0.78, 0.78)


def _check_map(values: np.ndarray, grid: BevGrid, mask: np.ndarray | None, name: str) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(values, dtype=np.float64)
    if v.shape != grid.shape:
        raise ValueError(f"{name}: map {v.shape} does not match grid {grid.shape}")
    m = np.ones(grid.shape, bool) if mask is None else np.asarray(mask, bool)
    if m.shape != grid.shape:
        raise ValueError(f"{name}: mask {m.shape} does not match grid {grid.shape}")
    return v, m


def _bev_image(ax: Axes, data: np.ndarray, grid: BevGrid, cmap, *, label: str, title: str | None,
               extend: str = "neither", **kw):  # fmt: skip
    im = ax.imshow(data, extent=_bev_extent(grid), interpolation="nearest", cmap=cmap, **kw)
    ax.plot([0], [0], marker=(3, 0, 0), ms=9, color="k")
    ax.set_xlabel("−y (right) [m]")
    ax.set_ylabel("x (forward) [m]")
    if title:
        ax.set_title(title, fontsize=9)
    plt.colorbar(im, ax=ax, fraction=0.046, pad=0.03, label=label, extend=extend)
    return im


def plot_bev_map(ax: Axes, values: np.ndarray, grid: BevGrid, *, label: str, cmap: str = "viridis",
                 vmin: float | None = None, vmax: float | None = None, mask: np.ndarray | None = None,
                 title: str | None = None) -> Axes:  # fmt: skip
    """A scalar map on a BEV grid (ego frame as :func:`plot_bev_terrain`) with a colour bar labelled ``label``.

    Cells outside ``mask`` (e.g. the camera's FOV) are grey and do not set the colour range.

    Args:
        ax: the axes.
        values: (H, W) values on ``grid`` (a reward, a learned cost, visits).
        grid: the grid the values live on.
        label: colour-bar label, with units (``"reward (a.u.)"``).
        cmap: a matplotlib colormap name.
        vmin: lower end of the colour range (None: the min over ``mask``).
        vmax: upper end (None: the max over ``mask``).
        mask: optional (H, W) bool cells to show.
        title: optional axes title.

    Returns:
        ``ax``.
    """
    v, m = _check_map(values, grid, mask, "plot_bev_map")
    cm = plt.get_cmap(cmap).with_extremes(bad=_OUTSIDE_GREY)
    data = np.ma.masked_array(v, ~(m & np.isfinite(v)))
    _bev_image(ax, data, grid, cm, label=label, title=title, vmin=vmin, vmax=vmax)
    return ax


def plot_bev_cost(ax: Axes, cost: np.ndarray, grid: BevGrid, *, label: str = "hidden cost per metre",
                  cmap: str = "YlGnBu", vmax: float | None = None, mask: np.ndarray | None = None,
                  title: str | None = None, lethal_color=LETHAL_COLOR) -> Axes:  # fmt: skip
    """A cost map whose lethal cells (+inf) get their own colour (:data:`LETHAL_COLOR`) and a legend entry.

    The colour bar spans the finite costs (``vmax``: the largest finite cost shown, by default); its
    "max" extension is the lethal colour. The legend entry "lethal (∞)" is a labelled artist, so a later
    ``ax.legend()`` (e.g. after drawing labelled paths) keeps it.

    Args:
        ax: the axes.
        cost: (H, W) cost on ``grid``, +inf lethal.
        grid: the grid.
        label: colour-bar label, with units.
        cmap: colormap of the finite costs.
        vmax: top of the colour range (None: the largest finite cost in ``mask``).
        mask: optional (H, W) bool cells to show (others grey).
        title: optional axes title.
        lethal_color: colour of the lethal cells.

    Returns:
        ``ax``.
    """
    c, m = _check_map(cost, grid, mask, "plot_bev_cost")
    finite = np.isfinite(c) & m
    lo = float(c[finite].min()) if finite.any() else 0.0
    hi = float(c[finite].max()) if vmax is None and finite.any() else (lo + 1.0 if vmax is None else float(vmax))
    hi = max(hi, lo + 1e-6)
    cm = plt.get_cmap(cmap).with_extremes(bad=_OUTSIDE_GREY, over=lethal_color)
    shown = np.where(np.isposinf(c), hi + 1.0 + abs(hi), c)  # above vmax: drawn in the 'over' (lethal) colour
    _bev_image(ax, np.ma.masked_array(shown, ~m | np.isnan(c)), grid, cm, label=label, title=title,
               extend="max", vmin=lo, vmax=hi)  # fmt: skip
    if (np.isposinf(c) & m).any():
        ax.fill([], [], color=lethal_color, label="lethal (∞)")  # a legend entry that a later ax.legend() keeps
        ax.legend(fontsize=7, loc="lower right", framealpha=0.8)
    return ax


def plot_bev_change(ax: Axes, delta: np.ndarray, grid: BevGrid, *, label: str = "Δ reward", cmap: str = "RdBu",
                    limit: float | None = None, mask: np.ndarray | None = None,
                    title: str | None = None) -> Axes:  # fmt: skip
    """A signed change (e.g. ``r_after − r_before``) on a diverging colormap centred at 0.

    With the default ``RdBu``, red is a fall and blue a rise; the colour range is ``[−limit, +limit]``.

    Args:
        ax: the axes.
        delta: (H, W) change on ``grid``.
        grid: the grid.
        label: colour-bar label.
        cmap: a diverging colormap.
        limit: half-range of the colour bar (None: the largest ``|delta|`` in ``mask``).
        mask: optional (H, W) bool cells to show (others grey).
        title: optional axes title.

    Returns:
        ``ax``.
    """
    d, m = _check_map(delta, grid, mask, "plot_bev_change")
    ok = m & np.isfinite(d)
    lim = float(limit) if limit is not None else (float(np.abs(d[ok]).max()) if ok.any() else 1.0)
    lim = max(lim, 1e-9)
    cm = plt.get_cmap(cmap).with_extremes(bad=_OUTSIDE_GREY)
    _bev_image(ax, np.ma.masked_array(d, ~ok), grid, cm, label=label, title=title, vmin=-lim, vmax=lim)
    return ax



def plot_bev_policy(ax: Axes, move_rc: np.ndarray, grid: BevGrid, *, every: int = 2, color: str = "w",
                    mask: np.ndarray | None = None, **kw) -> Axes:  # fmt: skip
    """Arrows of a grid policy's expected move per cell, over a BEV drawn by :func:`plot_bev_map`.

    ``move_rc`` is what :func:`creste_lab.reward.mdp.expected_move` returns for one map, the expected
    (Δrow, Δcol) in cells. Arrows are drawn in the ego frame (forward up, the robot's right to the
    right), at every ``every``-th cell, with a length of ``0.8·every`` cells per cell moved, so that
    neighbouring arrows do not overlap.

    Args:
        ax: the axes.
        move_rc: (2, H, W) expected move (Δrow, Δcol) per cell, cells.
        grid: the grid the policy lives on.
        every: draw one arrow per ``every × every`` block of cells.
        color: arrow colour.
        mask: optional (H, W) bool cells to draw arrows in.
        **kw: passed to ``ax.quiver``.

    Returns:
        ``ax``.

    Raises:
        ValueError: if ``move_rc`` is not (2, H, W) on ``grid`` or ``every < 1``.
    """
    m = np.asarray(move_rc, dtype=np.float64)
    if m.shape != (2,) + grid.shape:
        raise ValueError(f"plot_bev_policy: move_rc {m.shape} must be (2, {grid.rows}, {grid.cols}) like the grid")
    if every < 1:
        raise ValueError(f"plot_bev_policy: every must be >= 1, got {every}")
    keep = np.ones(grid.shape, bool) if mask is None else np.asarray(mask, bool)
    if keep.shape != grid.shape:
        raise ValueError(f"plot_bev_policy: mask {keep.shape} does not match grid {grid.shape}")
    r, c = np.mgrid[0 : grid.rows : every, 0 : grid.cols : every]
    sel = keep[r, c]
    xy = grid.cell_to_world(np.stack([r[sel], c[sel]], -1))  # cell centres, metres
    # Display axes are (−y, x): a move of +1 column is −res in y (display +res), +1 row is −res in x.
    u = m[1][r[sel], c[sel]] * grid.resolution_m
    v = -m[0][r[sel], c[sel]] * grid.resolution_m
    kw.setdefault("width", 0.004)
    ax.quiver(-xy[:, 1], xy[:, 0], u, v, color=color, angles="xy", scale_units="xy", scale=1.0 / (0.8 * every), **kw)
    return ax


def plot_bev_arcs(ax: Axes, arcs: ArcSet, scores: ArcScores, *, chosen: int | None = None, cmap: str = "plasma",
                  label: str = "arc score (path + goal cost)", carrot_xy: np.ndarray | None = None) -> Axes:  # fmt: skip
    """The local planner's arc fan over a BEV map (:func:`plot_bev_cost`), each arc coloured by its score.

    Arcs start at the ego origin. Feasible arcs get a colour from ``cmap`` over the range of the finite
    scores, with a colour bar labelled ``label``; infeasible arcs (score ``+inf``) are dotted grey; the
    ``chosen`` arc is drawn thick with a black outline; the carrot, when given, is a gold star.

    Args:
        ax: the axes.
        arcs: the arc fan (:func:`creste_lab.planning.arcs.make_arcs`).
        scores: their scores (:func:`creste_lab.planning.arcs.score_arcs`).
        chosen: index of the arc to highlight (e.g. ``scores.best``), or None.
        cmap: colormap of the finite scores (low = dark).
        label: colour-bar label.
        carrot_xy: optional (2,) ego-frame carrot, metres.

    Returns:
        ``ax``.

    Raises:
        ValueError: if ``scores`` does not have one entry per arc.
    """
    total = np.asarray(scores.total, dtype=np.float64)
    if total.shape != (len(arcs),):
        raise ValueError(f"plot_bev_arcs: {total.shape[0] if total.ndim else 0} scores for {len(arcs)} arcs")
    finite = np.isfinite(total)
    lo, hi = (float(total[finite].min()), float(total[finite].max())) if finite.any() else (0.0, 1.0)
    norm = Normalize(vmin=lo, vmax=max(hi, lo + 1e-9))
    cm = plt.get_cmap(cmap)
    for n in range(len(arcs)):
        xy = np.concatenate([np.zeros((1, 2)), arcs.xy_m[n]])
        if not finite[n]:
            ax.plot(-xy[:, 1], xy[:, 0], ":", color="0.55", lw=0.9)
            continue
        if n == chosen:
            ax.plot(-xy[:, 1], xy[:, 0], "-", color="k", lw=4.5)
        ax.plot(-xy[:, 1], xy[:, 0], "-", color=cm(norm(total[n])), lw=2.5 if n == chosen else 1.2)
    if carrot_xy is not None:
        ax.plot(-carrot_xy[1], carrot_xy[0], "*", color="gold", mec="k", ms=14, label="carrot")
    plt.colorbar(ScalarMappable(norm=norm, cmap=cm), ax=ax, fraction=0.046, pad=0.03, label=label)
    return ax


def plot_bev_rgb(ax: Axes, rgb: np.ndarray, grid: BevGrid, *, mask: np.ndarray | None = None,
                 background: float = 0.3, title: str | None = None) -> Axes:  # fmt: skip
    """An (H, W, 3) colour image on a BEV grid (e.g. camera colours lifted into the BEV), axes in metres.

    Drawn in the ego frame like :func:`plot_bev_map` (forward up, the robot's right to the right, the
    robot a black triangle). Cells outside ``mask`` (e.g. cells no pixel landed in) are a flat grey of
    level ``background``.

    Args:
        ax: the axes.
        rgb: (H, W, 3) float colours in [0, 1] on ``grid``.
        grid: the grid the image lives on.
        mask: optional (H, W) bool cells to show.
        background: grey level in [0, 1] of the cells outside ``mask``.
        title: optional axes title.

    Returns:
        ``ax``.

    Raises:
        ValueError: if ``rgb`` is not (H, W, 3) on ``grid`` or the mask does not match.
    """
    img = np.asarray(rgb, dtype=np.float64)
    if img.shape != grid.shape + (3,):
        raise ValueError(f"plot_bev_rgb: image {img.shape} must be ({grid.rows}, {grid.cols}, 3) like the grid")
    _, m = _check_map(img[..., 0], grid, mask, "plot_bev_rgb")
    shown = np.where(m[..., None], np.clip(img, 0.0, 1.0), background)
    ax.imshow(shown, extent=_bev_extent(grid), interpolation="nearest")
    ax.plot([0], [0], marker=(3, 0, 0), ms=9, color="k")
    ax.set_xlabel("−y (right) [m]")
    ax.set_ylabel("x (forward) [m]")
    if title:
        ax.set_title(title, fontsize=9)
    return ax
