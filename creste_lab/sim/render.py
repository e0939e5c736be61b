"""Camera and LiDAR ray casting against the 2.5-D world (vectorised numpy, deterministic).

Both sensors are rendered by one ray caster (:func:`cast_rays`) over the same scene, so the camera's
depth and the LiDAR's ranges agree by construction; the tests check that they do.

The scene seen by a sensor is a window of the :class:`~creste_lab.sim.scene.World` rasters around it,
with the moving agents (:class:`~creste_lab.sim.scene.AgentBox`) stamped in as solid boxes. A cell
is occupied at height z when ``z < height`` or ``overhang_lo <= z < overhang_hi``.

Ray marching runs on two levels: a coarse max-height map (``coarse`` × the world cell, dilated by one
coarse cell) lets a ray skip whole coarse steps while it stays above everything nearby; inside a
segment that might hit, the ray is sampled every half cell and the first occupied sample is refined by
bisection. Only + − × ÷ and sqrt touch per-ray data (trigonometry runs on scalars with ``math``), so
the output is bit-identical on any IEEE machine for a given seed.

Simplifications (documented, not hidden): the robot body stays level (no pitch/roll on ramps); the
LiDAR sweep is instantaneous (no motion distortion); there are no cast shadows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from creste_lab.config import CameraConfig, LidarConfig, RigConfig
from creste_lab.geometry import (
    T_CAM_FROM_ROBOT_AXES,
    RasterGrid,
    intrinsics_from_fov,
    pixel_rays,
    rot_y,
    rot_z,
    se3,
    se3_inverse,
)
from creste_lab.sim.scene import AgentBox, Terrain, World

__all__ = [
    "SceneWindow",
    "scene_window",
    "RayHits",
    "cast_rays",
    "CameraRender",
    "render_camera",
    "LidarRender",
    "render_lidar",
    "rig_transforms",
    "lidar_directions",
]

_FOLIAGE = np.array([[62, 104, 48], [74, 118, 54], [55, 92, 44], [86, 126, 60]], dtype=np.float64)


@dataclass(frozen=True)
class SceneWindow:
    """A crop of the world around a sensor with the moving agents stamped in."""

    grid: RasterGrid
    """Geometry of the crop (world frame)."""
    height_m: np.ndarray
    """(ny, nx) float64 top of the solid column."""
    lo_m: np.ndarray
    """(ny, nx) float64 overhang bottom (+inf where none)."""
    hi_m: np.ndarray
    """(ny, nx) float64 overhang top (+inf where none)."""
    terrain: np.ndarray
    """(ny, nx) uint8 class, agents included."""
    instance: np.ndarray
    """(ny, nx) int32 instance id, agents included."""
    albedo: np.ndarray
    """(ny, nx, 3) uint8 top colour."""
    side_albedo: np.ndarray
    """(ny, nx, 3) uint8 wall colour."""
    coarse_top_m: np.ndarray
    """(ny/c, nx/c) float64 max of every occupied height over the coarse cell and its 8 neighbours."""
    coarse: int
    """Coarse cell size in world cells."""


def scene_window(
    world: World, centre_xy: np.ndarray, radius_m: float, agents: Sequence[AgentBox] = (), coarse: int = 8
) -> SceneWindow:
    """Crop the world to a square of half-size ``radius_m`` around ``centre_xy`` and stamp the agents."""
    g = world.grid
    res = g.resolution_m
    half = int(math.ceil(radius_m / res / coarse)) * coarse
    cy, cx = (int(v) for v in np.floor(g.world_to_cell(np.asarray(centre_xy, float))))
    iy0, ix0 = cy - half, cx - half
    n = 2 * half
    sl_y = slice(max(iy0, 0), min(iy0 + n, g.ny))
    sl_x = slice(max(ix0, 0), min(ix0 + n, g.nx))
    dy, dx = sl_y.start - iy0, sl_x.start - ix0
    ty, tx = slice(dy, dy + sl_y.stop - sl_y.start), slice(dx, dx + sl_x.stop - sl_x.start)

    def crop(arr: np.ndarray, fill, dtype) -> np.ndarray:
        out = np.full((n, n) + arr.shape[2:], fill, dtype=dtype)
        out[ty, tx] = arr[sl_y, sl_x]
        return out

    # Outside the world raster: a flat, empty plain (rays there see ground at 0 m).
    height = crop(world.height_m, 0.0, np.float64)
    lo = crop(world.overhang_lo_m, np.inf, np.float64)
    hi = crop(world.overhang_hi_m, np.inf, np.float64)
    terrain = crop(world.terrain, int(Terrain.UNKNOWN), np.uint8)
    instance = crop(world.instance, 0, np.int32)
    albedo = crop(world.albedo, 90, np.uint8)
    side = crop(world.side_albedo, 90, np.uint8)
    ground = crop(world.ground_m, 0.0, np.float64)
    wgrid = RasterGrid(g.x0_m + ix0 * res, g.y0_m + iy0 * res, res, n, n)
    _stamp_agents(wgrid, agents, height, ground, terrain, instance, albedo, side)
    top = np.where(np.isfinite(hi), np.maximum(height, hi), height)
    coarse_top = top.reshape(n // coarse, coarse, n // coarse, coarse).max(axis=(1, 3))
    coarse_top = ndimage.maximum_filter(coarse_top, size=3, mode="nearest")
    return SceneWindow(wgrid, height, lo, hi, terrain, instance, albedo, side, coarse_top, coarse)


def _stamp_agents(grid: RasterGrid, agents, height, ground, terrain, instance, albedo, side) -> None:
    res = grid.resolution_m
    for a in agents:
        c, s = math.cos(a.yaw_rad), math.sin(a.yaw_rad)
        r = 0.5 * math.hypot(a.length_m, a.width_m)
        (iy0, ix0), _ = grid.world_to_index(np.array([a.xy_m[0] - r, a.xy_m[1] - r]))
        (iy1, ix1), _ = grid.world_to_index(np.array([a.xy_m[0] + r, a.xy_m[1] + r]))
        iy0, ix0 = max(int(iy0), 0), max(int(ix0), 0)
        iy1, ix1 = min(int(iy1) + 1, grid.ny), min(int(ix1) + 1, grid.nx)
        if iy0 >= iy1 or ix0 >= ix1:
            continue
        yy, xx = np.mgrid[iy0:iy1, ix0:ix1]
        px = grid.x0_m + (xx + 0.5) * res - a.xy_m[0]
        py = grid.y0_m + (yy + 0.5) * res - a.xy_m[1]
        along = px * c + py * s
        across = -px * s + py * c
        m = (np.abs(along) <= a.length_m / 2) & (np.abs(across) <= a.width_m / 2)
        if not m.any():
            continue
        ys, xs = yy[m], xx[m]
        height[ys, xs] = ground[ys, xs] + a.height_m
        terrain[ys, xs] = int(a.kind)
        instance[ys, xs] = a.instance_id
        albedo[ys, xs] = a.rgb
        side[ys, xs] = a.rgb


@dataclass(frozen=True)
class RayHits:
    """Where rays hit the scene."""

    t_m: np.ndarray
    """(N,) distance along the (unit) ray, +inf for a miss."""
    hit: np.ndarray
    """(N,) bool."""
    iy: np.ndarray
    """(N,) int64 window row of the hit cell (0 where missed)."""
    ix: np.ndarray
    """(N,) int64 window column of the hit cell."""
    face: np.ndarray
    """(N,) int8: 0 top, 1 −x wall, 2 +x wall, 3 −y wall, 4 +y wall, 5 overhang, −1 miss (wall k faces that way)."""


def _occupied(win: SceneWindow, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    g = win.grid
    fx = (x - g.x0_m) / g.resolution_m
    fy = (y - g.y0_m) / g.resolution_m
    ix = np.floor(fx).astype(np.int64)
    iy = np.floor(fy).astype(np.int64)
    inside = (ix >= 0) & (ix < g.nx) & (iy >= 0) & (iy < g.ny)
    ixc = np.clip(ix, 0, g.nx - 1)
    iyc = np.clip(iy, 0, g.ny - 1)
    solid = z < win.height_m[iyc, ixc]
    slab = (z >= win.lo_m[iyc, ixc]) & (z < win.hi_m[iyc, ixc])
    # Outside the window the plain at 0 m stops rays going down.
    occ = np.where(inside, solid | slab, z < 0.0)
    return occ, iyc, ixc, slab & ~solid & inside


def cast_rays(win: SceneWindow, origin: np.ndarray, dirs: np.ndarray, max_range_m: float, min_range_m: float = 0.0) -> RayHits:
    """Cast unit rays from one origin (world frame) against a scene window.

    Args:
        win: the scene window (from :func:`scene_window`).
        origin: (3,) ray origin, world frame, metres.
        dirs: (N, 3) unit directions, world frame.
        max_range_m: rays that travel this far without a hit miss.
        min_range_m: marching starts here.

    Returns:
        A :class:`RayHits`.
    """
    dirs = np.asarray(dirs, dtype=np.float64)
    if dirs.ndim != 2 or dirs.shape[1] != 3:
        raise ValueError(f"cast_rays: dirs must be (N, 3), got {dirs.shape}")
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    n = len(dirs)
    res = win.grid.resolution_m
    step_c = win.coarse * res  # coarse segment length
    n_fine = 2 * win.coarse  # samples per segment (every half cell)
    t_hit = np.full(n, np.inf)
    active = np.arange(n)
    t = np.full(n, float(min_range_m))
    cg = win.coarse_top_m
    c_res = step_c
    while active.size:
        d = dirs[active]
        ta = t[active]
        x = o[0] + ta * d[:, 0]
        y = o[1] + ta * d[:, 1]
        z0 = o[2] + ta * d[:, 2]
        z1 = z0 + step_c * d[:, 2]
        cx = np.floor((x - win.grid.x0_m) / c_res).astype(np.int64)
        cy = np.floor((y - win.grid.y0_m) / c_res).astype(np.int64)
        cin = (cx >= 0) & (cx < cg.shape[1]) & (cy >= 0) & (cy < cg.shape[0])
        top = np.where(cin, cg[np.clip(cy, 0, cg.shape[0] - 1), np.clip(cx, 0, cg.shape[1] - 1)], 0.0)
        need = np.minimum(z0, z1) < top
        # Rays leaving the window upward, or out of it entirely, can be decided without fine steps.
        if need.any():
            ra = active[need]
            dn = d[need]
            ks = (np.arange(1, n_fine + 1, dtype=np.float64) * (step_c / n_fine))[None, :]
            tt = ta[need][:, None] + ks  # (M, n_fine)
            xs = o[0] + tt * dn[:, 0:1]
            ys = o[1] + tt * dn[:, 1:2]
            zs = o[2] + tt * dn[:, 2:3]
            occ = _occupied(win, xs, ys, zs)[0]
            any_hit = occ.any(axis=1)
            if any_hit.any():
                k = np.argmax(occ[any_hit], axis=1)
                hi_t = tt[any_hit, k]
                lo_t = hi_t - step_c / n_fine
                rh = ra[any_hit]
                dh = dn[any_hit]
                for _ in range(10):  # bisection to 1/1024 of a half cell
                    mid = 0.5 * (lo_t + hi_t)
                    om = _occupied(win, o[0] + mid * dh[:, 0], o[1] + mid * dh[:, 1], o[2] + mid * dh[:, 2])[0]
                    hi_t = np.where(om, mid, hi_t)
                    lo_t = np.where(om, lo_t, mid)
                t_hit[rh] = hi_t
        t[active] = ta + step_c
        done = np.isfinite(t_hit[active]) | (t[active] > max_range_m)
        # A ray above every obstacle and climbing never comes back down.
        done |= (d[:, 2] > 0) & (z1 > win.coarse_top_m.max())
        active = active[~done]
    hit = np.isfinite(t_hit) & (t_hit <= max_range_m)
    t_hit[~hit] = np.inf
    iy = np.zeros(n, np.int64)
    ix = np.zeros(n, np.int64)
    face = np.full(n, -1, np.int8)
    if hit.any():
        th = t_hit[hit]
        dh = dirs[hit]
        px, py, pz = o[0] + th * dh[:, 0], o[1] + th * dh[:, 1], o[2] + th * dh[:, 2]
        _, iyh, ixh, on_slab = _occupied(win, px, py, pz)
        eps = res * 1e-3
        q = th - eps
        _, iyp, ixp, _ = _occupied(win, o[0] + q * dh[:, 0], o[1] + q * dh[:, 1], o[2] + q * dh[:, 2])
        f = np.zeros(len(th), np.int8)
        f = np.where(ixp < ixh, 1, f)  # entered through the cell's west face (normal −x)
        f = np.where(ixp > ixh, 2, f)
        f = np.where(iyp < iyh, 3, f)
        f = np.where(iyp > iyh, 4, f)
        f = np.where(on_slab, 5, f)
        iy[hit], ix[hit], face[hit] = iyh, ixh, f
    return RayHits(t_hit, hit, iy, ix, face)


def rig_transforms(xy_m: tuple[float, float], yaw_rad: float, ground_z_m: float, rig: RigConfig) -> tuple[np.ndarray, np.ndarray]:
    """World poses of the LiDAR and the camera for a level robot at (x, y, yaw) on ground height z.

    Returns:
        ``(T_world_lidar, T_lidar_cam)``, both 4×4.
    """
    T_world_lidar = se3(rot_z(yaw_rad), (xy_m[0], xy_m[1], ground_z_m + rig.lidar_height_m))
    R_ego_cam = T_CAM_FROM_ROBOT_AXES[:3, :3].T  # columns: camera axes in ego (geometry.pitched_camera_mount inverts this)
    T_lidar_cam = se3(rot_y(math.radians(rig.camera_pitch_deg)) @ R_ego_cam, rig.camera_offset_m)
    return T_world_lidar, T_lidar_cam


def _shade(win: SceneWindow, hits: RayHits, dirs: np.ndarray, style, sky_rgb: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
    n = len(hits.t_m)
    rgb = np.empty((n, 3), np.float64)
    # Sky: brighter towards the horizon (arithmetic only).
    up = np.clip(dirs[:, 2], 0.0, 1.0)[:, None]
    rgb[:] = sky_rgb[None] * (1.0 - 0.25 * up) + 255.0 * 0.25 * up * 0.9
    h = hits.hit
    if h.any():
        iy, ix, f = hits.iy[h], hits.ix[h], hits.face[h]
        col = np.where((f == 0)[:, None], win.albedo[iy, ix], win.side_albedo[iy, ix]).astype(np.float64)
        slab = f == 5
        if slab.any():
            col[slab] = _FOLIAGE[(win.instance[iy[slab], ix[slab]] % len(_FOLIAGE))]
        # Normals: walls from the face, tops from the height gradient, canopy facing up.
        hgt = win.height_m
        gx = (hgt[iy, np.minimum(ix + 1, hgt.shape[1] - 1)] - hgt[iy, np.maximum(ix - 1, 0)]) / (2 * win.grid.resolution_m)
        gy = (hgt[np.minimum(iy + 1, hgt.shape[0] - 1), ix] - hgt[np.maximum(iy - 1, 0), ix]) / (2 * win.grid.resolution_m)
        gx = np.clip(gx, -2.0, 2.0)
        gy = np.clip(gy, -2.0, 2.0)
        nrm = np.stack([-gx, -gy, np.ones_like(gx)], -1)
        nrm[slab] = (0.0, 0.0, 1.0)
        for k, v in ((1, (-1.0, 0.0, 0.0)), (2, (1.0, 0.0, 0.0)), (3, (0.0, -1.0, 0.0)), (4, (0.0, 1.0, 0.0))):
            nrm[f == k] = v
        nrm /= np.sqrt((nrm * nrm).sum(-1, keepdims=True))
        az, el = math.radians(style.sun_azimuth_deg), math.radians(style.sun_elevation_deg)
        sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        lam = np.clip(nrm[:, 0] * sun[0] + nrm[:, 1] * sun[1] + nrm[:, 2] * sun[2], 0.0, 1.0)
        light = (style.ambient + (1.0 - style.ambient) * lam) * style.brightness
        c = col * light[:, None]
        # Aerial perspective: fade to the sky colour with distance (rational, no exp).
        d = hits.t_m[h][:, None]
        fog = d / (d + 60.0)
        rgb[h] = c * (1.0 - fog) + sky_rgb[None] * fog
    if rng is not None:
        rgb += rng.normal(0.0, 2.0, size=rgb.shape)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class CameraRender:
    """One rendered camera image with its per-pixel ground truth."""

    image_rgb: np.ndarray
    """(H, W, 3) uint8."""
    depth_m: np.ndarray
    """(H, W) float32 camera z-depth of the visible surface, 0 for sky."""
    terrain: np.ndarray
    """(H, W) uint8 class of the visible surface (UNKNOWN for sky)."""
    instance: np.ndarray
    """(H, W) int32 instance id of the visible surface (0 for sky)."""
    K: np.ndarray
    """(3, 3) intrinsics."""


def render_camera(
    win: SceneWindow,
    world: World,
    T_world_cam: np.ndarray,
    cam: CameraConfig,
    *,
    max_range_m: float = 60.0,
    rng: np.random.Generator | None = None,
) -> CameraRender:
    """Render the pinhole camera at ``T_world_cam`` (OpenCV axes) into the scene window."""
    K = intrinsics_from_fov(cam.width_px, cam.height_px, cam.hfov_deg)
    rays = pixel_rays(K, cam.height_px, cam.width_px).reshape(-1, 3)
    norm = np.sqrt((rays * rays).sum(-1))
    unit_cam = rays / norm[:, None]
    R = np.asarray(T_world_cam, dtype=np.float64)[:3, :3]
    dirs = unit_cam[:, 0:1] * R[:, 0] + unit_cam[:, 1:2] * R[:, 1] + unit_cam[:, 2:3] * R[:, 2]
    hits = cast_rays(win, T_world_cam[:3, 3], dirs, max_range_m)
    img = _shade(win, hits, dirs, world.style, np.asarray(world.style.sky_rgb, np.float64), rng)
    depth = np.where(hits.hit, hits.t_m / norm, 0.0).astype(np.float32)  # ray length → z-depth
    terr = np.where(hits.hit, win.terrain[hits.iy, hits.ix], int(Terrain.UNKNOWN)).astype(np.uint8)
    terr = np.where(hits.face == 5, int(Terrain.TREE), terr).astype(np.uint8)
    inst = np.where(hits.hit, win.instance[hits.iy, hits.ix], 0).astype(np.int32)
    hw = (cam.height_px, cam.width_px)
    return CameraRender(img.reshape(hw + (3,)), depth.reshape(hw), terr.reshape(hw), inst.reshape(hw), K)


def lidar_directions(lidar: LidarConfig) -> np.ndarray:
    """(beams, columns, 3) unit beam directions in the LiDAR frame.

    Beam 0 is the highest; column j points at azimuth π − 2πj/columns (column 0 looks backwards and
    the sweep turns clockwise seen from above, as an Ouster's range image does).
    """
    el = [math.radians(lidar.vfov_max_deg + (lidar.vfov_min_deg - lidar.vfov_max_deg) * b / max(lidar.beams - 1, 1)) for b in range(lidar.beams)]
    az = [math.pi - 2.0 * math.pi * j / lidar.columns for j in range(lidar.columns)]
    ce = np.array([math.cos(e) for e in el])[:, None]
    se = np.array([math.sin(e) for e in el])[:, None]
    ca = np.array([math.cos(a) for a in az])[None, :]
    sa = np.array([math.sin(a) for a in az])[None, :]
    return np.stack([ce * ca, ce * sa, np.broadcast_to(se, (lidar.beams, lidar.columns))], -1)


@dataclass(frozen=True)
class LidarRender:
    """One LiDAR sweep with per-point ground truth."""

    sweep: np.ndarray
    """(beams·columns, 4) float32 (x, y, z, intensity) in the LiDAR frame; all-zero rows are no-returns."""
    valid: np.ndarray
    """(beams·columns,) bool: a return."""
    terrain: np.ndarray
    """(beams·columns,) uint8 class of the surface hit."""
    instance: np.ndarray
    """(beams·columns,) int32 instance id hit."""
    range_m: np.ndarray
    """(beams·columns,) float32 noise-free range (0 for no return)."""


def render_lidar(
    win: SceneWindow,
    T_world_lidar: np.ndarray,
    lidar: LidarConfig,
    *,
    rng: np.random.Generator | None = None,
) -> LidarRender:
    """Render one instantaneous sweep of the spinning LiDAR at ``T_world_lidar``."""
    d_l = lidar_directions(lidar).reshape(-1, 3)
    R = np.asarray(T_world_lidar, dtype=np.float64)[:3, :3]
    dirs = d_l[:, 0:1] * R[:, 0] + d_l[:, 1:2] * R[:, 1] + d_l[:, 2:3] * R[:, 2]
    hits = cast_rays(win, T_world_lidar[:3, 3], dirs, lidar.max_range_m, lidar.min_range_m)
    r_true = np.where(hits.hit, hits.t_m, 0.0)
    noise = rng.normal(0.0, lidar.range_noise_m, size=len(r_true)) if rng is not None else 0.0
    r = np.where(hits.hit, r_true + noise, 0.0)
    valid = hits.hit & (r >= lidar.min_range_m) & (r <= lidar.max_range_m)
    r = np.where(valid, r, 0.0)
    alb = win.albedo[hits.iy, hits.ix].astype(np.float64)
    refl = (alb[:, 0] * 0.299 + alb[:, 1] * 0.587 + alb[:, 2] * 0.114) / 255.0
    intensity = np.where(valid, 1000.0 * refl / (1.0 + 0.02 * r * r), 0.0)
    sweep = np.zeros((len(r), 4), np.float32)
    sweep[:, :3] = (d_l * r[:, None]).astype(np.float32)
    sweep[:, 3] = intensity.astype(np.float32)
    terr = np.where(valid, win.terrain[hits.iy, hits.ix], 0).astype(np.uint8)
    terr = np.where(valid & (hits.face == 5), int(Terrain.TREE), terr).astype(np.uint8)
    inst = np.where(valid, win.instance[hits.iy, hits.ix], 0).astype(np.int32)
    return LidarRender(sweep, valid, terr, inst, np.where(valid, r_true, 0.0).astype(np.float32))


def T_world_cam_of(T_world_lidar: np.ndarray, T_lidar_cam: np.ndarray) -> np.ndarray:
    """Compose the camera's world pose."""
    return np.asarray(T_world_lidar) @ np.asarray(T_lidar_cam)


def T_cam_lidar_of(T_lidar_cam: np.ndarray) -> np.ndarray:
    """LiDAR → camera, the extrinsic written to the calibration file."""
    return se3_inverse(T_lidar_cam)
