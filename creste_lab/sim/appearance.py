"""Colours and textures of one area's world (step 6 of :func:`~creste_lab.sim.world.build_world`).

:func:`_building_looks` gives every kept building its height (tagged, from its levels, or seeded), a roof colour
and a distinct facade colour; :func:`_palette` draws the area's class colours and texture parameters from its
style's palette seed; :func:`_paint_albedo` bakes them into the top and side colour rasters: grass and dirt
blends, paving tiles and cobbles, crosswalk stripes, lane markings, roofs, facades and objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from creste_lab.geometry import RasterGrid
from creste_lab.sim.ground import _Ground
from creste_lab.sim.objects import _Objects
from creste_lab.sim.osm_features import _SURF_ASPHALT, _SURF_COBBLE, _SURF_TILES, _Area, _parse_float
from creste_lab.sim.raster import _rng, _value_noise
from creste_lab.sim.scene import AreaStyle, Terrain

__all__ = ["BUILDING_LEVEL_M", "BUILDING_DEFAULT_HEIGHT_M", "SMALL_BUILDING_HEIGHT_M"]

# --------------------------------------------------------------------------------------------
# Buildings
# --------------------------------------------------------------------------------------------

BUILDING_LEVEL_M = 3.2
"""Storey height: a building's height is ``building:levels × BUILDING_LEVEL_M`` when tagged."""

BUILDING_DEFAULT_HEIGHT_M = (12.0, 22.0)
"""Seeded uniform range of untagged building heights."""

SMALL_BUILDING_HEIGHT_M = (3.3, 4.5)
"""Seeded range for kiosks, sheds and other small untagged buildings."""

# ``building=*`` values that get :data:`SMALL_BUILDING_HEIGHT_M` when untagged.
_SMALL_BUILDINGS = frozenset(
    {"kiosk", "shed", "garage", "garages", "hut", "cabin", "toilets", "pavilion", "booth", "service"}
)


def _hsv_to_rgb(h: float, s: float, v: float) -> tuple[int, int, int]:
    """HSV in [0, 1] to 0–255 RGB (piecewise linear, scalar)."""
    i = int(h * 6.0) % 6
    f = h * 6.0 - math.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    r, g, b = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return (int(round(r * 255)), int(round(g * 255)), int(round(b * 255)))


def _building_looks(
    buildings: list[_Area], rng_h: np.random.Generator, rng_c: np.random.Generator, pal_seed: int
) -> tuple[list[float], np.ndarray, np.ndarray]:
    """Heights (m), roof colours and distinct facade colours of the kept buildings."""
    heights: list[float] = []
    roof = np.zeros((max(len(buildings), 1), 3), np.float32)
    facade = np.zeros((max(len(buildings), 1), 3), np.float32)
    h0 = _rng(pal_seed, "", "colours").random()
    used: set[tuple[int, int, int]] = set()
    for i, w in enumerate(buildings):
        small = w.tags.get("building") in _SMALL_BUILDINGS
        u_h = rng_h.uniform(*(SMALL_BUILDING_HEIGHT_M if small else BUILDING_DEFAULT_HEIGHT_M))
        h = _parse_float(w.tags.get("height"))
        levels = _parse_float(w.tags.get("building:levels"))
        if h is None or not 2.5 <= h <= 200.0:
            h = levels * BUILDING_LEVEL_M if levels is not None and 1 <= levels <= 60 else u_h
        heights.append(max(float(h), BUILDING_LEVEL_M))
        r = _ROOF_RGB[int(rng_c.integers(len(_ROOF_RGB)))]
        roof[i] = np.clip(np.asarray(r) + rng_c.integers(-10, 11, size=3), 0, 255)
        # Facades: hues on the golden-ratio sequence (all different), Helsinki-pastel saturation.
        hue = (h0 + i * 0.6180339887498949) % 1.0
        s, v = 0.18 + 0.37 * rng_c.random(), 0.62 + 0.3 * rng_c.random()
        rgb = _hsv_to_rgb(hue, s, v)
        while rgb in used:
            v = v - 0.01 if v > 0.3 else v + 0.37
            rgb = _hsv_to_rgb(hue, s, v)
        used.add(rgb)
        facade[i] = rgb
    return heights, roof, facade


# --------------------------------------------------------------------------------------------
# Palette and textures
# --------------------------------------------------------------------------------------------

_BASE_RGB = {
    Terrain.UNKNOWN: (44, 72, 104),  # water
    Terrain.ROAD: (80, 80, 84),
    Terrain.SIDEWALK: (170, 166, 158),
    Terrain.FOOTWAY: (152, 144, 130),
    Terrain.CROSSWALK: (80, 80, 84),
    Terrain.GRASS: (86, 138, 60),
    Terrain.DIRT: (136, 112, 80),
    Terrain.BUILDING: (120, 116, 112),
    Terrain.CURB: (188, 188, 184),
    Terrain.RAMP: (184, 178, 166),
    Terrain.POLE: (70, 74, 78),
    Terrain.TREE: (92, 70, 50),
    Terrain.BENCH: (118, 84, 56),
    Terrain.PARKED_CAR: (160, 164, 168),
    Terrain.PEDESTRIAN: (0, 0, 0),
    Terrain.CAR: (0, 0, 0),
}
_ROOF_RGB = [(96, 96, 100), (70, 70, 74), (128, 72, 58), (92, 140, 122), (150, 146, 140), (58, 58, 62)]
_STRIPE_RGB = (232, 232, 226)
_MARKING_RGB = (222, 222, 214)


@dataclass(frozen=True)
class _Palette:
    """Per-area colours and texture parameters (all drawn from the style's palette seed)."""

    base: np.ndarray
    """(256, 3) float32 class colours."""
    grass_b: np.ndarray
    dirt_b: np.ndarray
    tile_m: float
    cobble_m: float
    stripe_m: float
    contrast: float


def _palette(style: AreaStyle) -> _Palette:
    rng = _rng(style.palette_seed, "", "palette")
    tint = rng.integers(-6, 7, size=3)  # a slight colour cast over the whole area
    base = np.zeros((256, 3), np.float32)
    for cls, rgb in _BASE_RGB.items():
        # Mostly brightness, a little hue: gravel stays gravel-coloured, grass stays green.
        jitter = rng.integers(-14, 15) + rng.integers(-6, 7, size=3)
        base[int(cls)] = np.clip(np.asarray(rgb) + jitter + tint, 0, 255)
    base[int(Terrain.CROSSWALK)] = base[int(Terrain.ROAD)]  # painted stripes on the same asphalt
    # Second tones that grass (drier, yellower patches) and dirt (darker, wetter patches) blend towards.
    dry = np.array([22, 4, -6]) + rng.integers(-8, 9, size=3)
    grass_b = np.clip(base[Terrain.GRASS] + dry, 0, 255).astype(np.float32)
    dirt_b = np.clip(base[Terrain.DIRT] * 0.82 + rng.integers(-6, 7, size=3), 0, 255).astype(np.float32)
    return _Palette(
        base=base,
        grass_b=grass_b,
        dirt_b=dirt_b,
        tile_m=float(rng.choice([0.3, 0.4, 0.5])),
        cobble_m=float(rng.choice([0.12, 0.15, 0.18])),
        stripe_m=float(rng.choice([0.4, 0.5, 0.6])),
        contrast=float(rng.uniform(0.7, 1.3)),
    )


def _tile_pattern(grid: RasterGrid, tile_m: float, bond: bool, table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Paving pattern: (joint mask, per-tile value in [0, 1)) for tiles of edge ``tile_m``.

    ``bond`` offsets every other row by half a tile (running bond, as cobbles are laid).
    """
    res = grid.resolution_m
    u = (np.arange(grid.nx) + 0.5) * (res / tile_m)  # tile coordinates of cell centres
    v = (np.arange(grid.ny) + 0.5) * (res / tile_m)
    tj = np.floor(v).astype(np.int64)
    fv = v - tj
    if bond:
        uu = u[None, :] + 0.5 * (tj % 2)[:, None]
    else:
        uu = np.broadcast_to(u[None, :], grid.shape)
    ti = np.floor(uu).astype(np.int64)
    fu = uu - ti
    joint_frac = min(0.5, 0.6 * res / tile_m) if res < tile_m else 0.0
    joint = (fu < joint_frac) | (fv < joint_frac)[:, None]
    val = table[tj[:, None] % table.shape[0], ti % table.shape[1]]
    return joint, val


def _paint_albedo(
    grid: RasterGrid,
    terrain: np.ndarray,
    gr: _Ground,
    objs: _Objects,
    bld_roof: np.ndarray,
    bld_facade: np.ndarray,
    pal: _Palette,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Top and side colours, (ny, nx, 3) uint8 each."""
    t = terrain
    blotch = _value_noise(rng, grid, 4.0, 3)
    fine = _value_noise(rng, grid, 0.6, 2)
    grain = rng.random(grid.shape, dtype=np.float32)
    tiles = rng.random((257, 263), dtype=np.float32)
    col, bright = _ground_tones(t, pal, blotch, fine, grain)
    _pave(col, bright, t, gr.surface, grid, pal, tiles)
    _crosswalk_stripes(col, t, gr, grid, pal)
    marks = gr.lane_marks & (t == Terrain.ROAD)
    col[marks] = np.asarray(_MARKING_RGB, np.float32)
    bmask, bidx = _roofs(col, bright, t, gr, bld_roof, fine)
    omask = _object_tops(col, bright, objs, grain)
    return _top_and_side(col, bright, t, pal, bmask, bidx, bld_facade, omask)


def _ground_tones(
    t: np.ndarray, pal: _Palette, blotch: np.ndarray, fine: np.ndarray, grain: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(ny, nx, 3) float32 class colours with grass and dirt blended towards their second tones, and the
    (ny, nx) float32 brightness factor (blotches and grain)."""
    k = np.float32(pal.contrast)
    one = np.float32(1.0)
    col = pal.base[t].copy()  # (ny, nx, 3) float32
    bright = one + k * (np.float32(0.16) * (blotch - np.float32(0.5)) + np.float32(0.10) * (grain - np.float32(0.5)))
    grass = t == Terrain.GRASS
    mix = (blotch * np.float32(0.6) + fine * np.float32(0.4))[grass][:, None]
    col[grass] = pal.base[Terrain.GRASS] * (one - mix) + pal.grass_b * mix
    dirt = t == Terrain.DIRT
    mix = fine[dirt][:, None]
    col[dirt] = pal.base[Terrain.DIRT] * (one - mix) + pal.dirt_b * mix
    return col, bright


def _pave(
    col: np.ndarray,
    bright: np.ndarray,
    t: np.ndarray,
    surface: np.ndarray,
    grid: RasterGrid,
    pal: _Palette,
    tiles: np.ndarray,
) -> None:
    """Texture paved pedestrian cells (in place): tile and cobble patterns in ``bright``, asphalt colour in ``col``."""
    k = np.float32(pal.contrast)
    one = np.float32(1.0)
    paved = (t == Terrain.SIDEWALK) | (t == Terrain.FOOTWAY)
    for code, size, bond, depth in ((_SURF_TILES, pal.tile_m, False, 0.12), (_SURF_COBBLE, pal.cobble_m, True, 0.25)):
        m = paved & (surface == code)
        if not m.any():
            continue
        joint, val = _tile_pattern(grid, size, bond, tiles)
        f = one + k * np.float32(depth) * (val[m] - np.float32(0.5))
        f = np.where(joint[m], np.float32(0.78), f)
        bright[m] *= f
    asph = paved & (surface == _SURF_ASPHALT)
    col[asph] = pal.base[Terrain.ROAD] * np.float32(1.15)


def _crosswalk_stripes(col: np.ndarray, t: np.ndarray, gr: _Ground, grid: RasterGrid, pal: _Palette) -> None:
    """Paint crosswalk stripes into ``col`` (in place): bars across the walking direction, every ``stripe_m``,
    with a 0.25 m border."""
    cw = np.flatnonzero((t == Terrain.CROSSWALK).ravel())
    if not (len(cw) and gr.xing_segments):
        return
    seg = gr.xing_seg.ravel()[cw]
    ok = seg > 0
    cw, seg = cw[ok], seg[ok] - 1
    a = np.array([s[0] for s in gr.xing_segments])
    b = np.array([s[1] for s in gr.xing_segments])
    wdt = np.array([s[2] for s in gr.xing_segments])
    d = b - a
    ln = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    ln[ln < 1e-9] = 1.0
    u = d / ln[:, None]
    iy, ix = np.divmod(cw, grid.nx)
    px = grid.x0_m + (ix + 0.5) * grid.resolution_m - a[seg, 0]
    py = grid.y0_m + (iy + 0.5) * grid.resolution_m - a[seg, 1]
    s_along = px * u[seg, 0] + py * u[seg, 1]
    s_across = np.abs(py * u[seg, 0] - px * u[seg, 1])
    stripe = (np.floor(s_along / pal.stripe_m) % 2 == 0) & (s_across <= wdt[seg] / 2 - 0.25)
    flat = col.reshape(-1, 3)
    flat[cw[stripe]] = np.asarray(_STRIPE_RGB, np.float32)


def _roofs(
    col: np.ndarray, bright: np.ndarray, t: np.ndarray, gr: _Ground, bld_roof: np.ndarray, fine: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Give building cells their roof colour and a faint brightness texture (in place).

    Returns:
        ``(building cell mask, the 1-based building index of those cells)``.
    """
    one = np.float32(1.0)
    bmask = t == Terrain.BUILDING
    bidx = gr.building_index[bmask]
    col[bmask] = bld_roof[np.maximum(bidx - 1, 0)]
    bright[bmask] = one + np.float32(0.08) * (fine[bmask] - np.float32(0.5))
    return bmask, bidx


def _object_tops(col: np.ndarray, bright: np.ndarray, objs: _Objects, grain: np.ndarray) -> np.ndarray:
    """Give object cells their object's colour and a faint grain (in place); return the object cell mask."""
    one = np.float32(1.0)
    omask = objs.index > 0
    if omask.any() and objs.records:
        obj_rgb = np.array([r[3] for r in objs.records], np.float32)
        col[omask] = obj_rgb[objs.index[omask] - 1]
        bright[omask] = one + np.float32(0.06) * (grain[omask] - np.float32(0.5))
    return omask


def _top_and_side(
    col: np.ndarray,
    bright: np.ndarray,
    t: np.ndarray,
    pal: _Palette,
    bmask: np.ndarray,
    bidx: np.ndarray,
    bld_facade: np.ndarray,
    omask: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Top colour (``col × bright``) and side colour (darker; facades, curb faces, object colours), uint8."""
    top = col * bright[..., None]
    side = top * np.float32(0.82)
    side[bmask] = bld_facade[np.maximum(bidx - 1, 0)]
    curb = t == Terrain.CURB
    side[curb] = pal.base[Terrain.CURB] * np.float32(0.92)
    if omask.any():
        side[omask] = col[omask]
    albedo = np.clip(np.rint(top), 0, 255).astype(np.uint8)
    side_albedo = np.clip(np.rint(side), 0, 255).astype(np.uint8)
    return albedo, side_albedo
