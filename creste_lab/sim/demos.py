"""Expert demonstrations from the embedded world: routes sampled on its footways, driven by the planned expert.

The world's expert is the minimum-cost path under the hidden operator cost, smoothed and timed at 10 Hz
(:mod:`creste_lab.sim.expert`); :func:`build_demo_set` cuts its drives into reward-grid windows with the same
filters and rasterisation as a recorded drive's (:mod:`creste_lab.reward.demos`) and pairs each with the world's
ground-truth BEV inputs and hidden cost. :func:`cached_world` is the per-process world cache the simulated
operator and the evaluations share.
"""

from __future__ import annotations

import functools
import logging
import zlib
from collections.abc import Sequence

import numpy as np
import torch

from creste_lab.reward.bev_inputs import world_bev_cost, world_bev_features
from creste_lab.reward.config import DemoConfig, RewardGridSpec
from creste_lab.reward.demos import DemoSet, DemoWindow, make_window, rasterise_path, select_windows
from creste_lab.sim.areas import get_area
from creste_lab.sim.expert import plan_expert_path, sample_route, smooth_path, time_parametrise
from creste_lab.sim.scene import World
from creste_lab.sim.world import build_world

__all__ = ["cached_world", "expert_routes", "build_demo_set"]

logger = logging.getLogger(__name__)


def cached_world(area: str, resolution_m: float = 0.1, seed: int = 0) -> World:
    """:func:`~creste_lab.sim.world.build_world`, cached per process on ``(area, resolution, seed)``."""
    return _cached_world(str(area), float(resolution_m), int(seed))


@functools.lru_cache(maxsize=8)
def _cached_world(area: str, resolution_m: float, seed: int) -> World:
    return build_world(get_area(area), resolution_m=resolution_m, seed=seed)


def _stable_int(text: str) -> int:
    return zlib.crc32(text.encode())


@functools.lru_cache(maxsize=64)
def _route(area: str, index: int, seed: int, length_m: tuple[float, float], speed_mps: float, rate_hz: float,
           world_resolution_m: float) -> np.ndarray | None:  # fmt: skip
    world = cached_world(area, world_resolution_m, seed)
    rng = np.random.default_rng([seed, _stable_int(area), index])
    try:
        start, goal = sample_route(world, rng, length_m=length_m)
        expert = plan_expert_path(world, start, goal)
        xy = smooth_path(expert.xy_m, world=world)
        _, poses = time_parametrise(xy, speed_mps=speed_mps, rate_hz=rate_hz)
    except ValueError as e:
        logger.info("route %s/%d skipped: %s", area, index, e)
        return None
    poses.setflags(write=False)
    return poses


def expert_routes(area: str, cfg: DemoConfig, *, seed: int = 0, world_resolution_m: float = 0.1) -> list[np.ndarray]:
    """Timed expert drives along sampled footway routes of one area (cached per process).

    Args:
        area: area name (:data:`creste_lab.sim.areas.AREAS`).
        cfg: route count, length range, speed and rate.
        seed: world and route seed; route ``i`` uses ``rng([seed, crc32(area), i])``.
        world_resolution_m: world raster cell size.

    Returns:
        ``cfg.routes_per_area`` or fewer (T_i, 3) read-only arrays of world poses ``(x, y, yaw)``
        at ``cfg.rate_hz`` (routes that could not be sampled are skipped and logged).
    """
    out = []
    for i in range(cfg.routes_per_area):
        p = _route(area, i, seed, tuple(cfg.route_length_m), cfg.speed_mps, cfg.rate_hz, world_resolution_m)
        if p is not None:
            out.append(p)
    return out


def build_demo_set(
    areas: Sequence[str],
    spec: RewardGridSpec,
    cfg: DemoConfig,
    *,
    seed: int = 0,
    weighting: str = "binary",
    max_windows: int | None = None,
    rng: np.random.Generator | None = None,
) -> DemoSet:
    """Expert windows of sampled routes in ``areas``, with their ground-truth BEV inputs.

    Args:
        areas: area names (use ``area_names("train")`` / ``area_names("heldout")``).
        spec: the reward grid derivation (:func:`~creste_lab.reward.config.reward_grid`).
        cfg: route and window settings.
        seed: world and route seed.
        weighting: expert rasterisation, ``"binary"`` or ``"time"`` (:func:`rasterise_path`).
        max_windows: keep at most this many windows (a random subset drawn with ``rng``).
        rng: generator for the subset (required with ``max_windows``).

    Returns:
        A :class:`DemoSet`.

    Raises:
        ValueError: when no window passes the filters.
    """
    grid = spec.grid
    windows: list[DemoWindow] = []
    for area in areas:
        for r, poses in enumerate(expert_routes(area, cfg, seed=seed)):
            for start, dev in select_windows(poses, cfg):
                w = make_window(f"{area}_r{r:03d}", area, poses, start, dev, cfg, grid)
                if w is not None:
                    windows.append(w)
    if not windows:
        raise ValueError(f"build_demo_set: no expert window passed the filters in areas {list(areas)}")
    if max_windows is not None and len(windows) > max_windows:
        if rng is None:
            raise ValueError("build_demo_set: max_windows needs an rng")
        keep = np.sort(rng.choice(len(windows), size=max_windows, replace=False))
        windows = [windows[k] for k in keep]
    feats, visits, cost = [], [], []
    dt = 1.0 / cfg.rate_hz
    for w in windows:
        world = cached_world(w.area, 0.1, seed)
        feats.append(world_bev_features(world, w.pose_xyyaw, grid))
        t = np.arange(len(w.xy_ego)) * dt
        visits.append(rasterise_path(w.xy_ego, grid, weighting=weighting, timestamps_s=t))
        cost.append(torch.from_numpy(world_bev_cost(world, w.pose_xyyaw, grid)))
    logger.info("build_demo_set: %d windows from %s", len(windows), list(areas))
    return DemoSet(
        spec, tuple(windows), torch.stack(feats), torch.stack(visits),
        torch.tensor([w.start_cell for w in windows], dtype=torch.long),
        torch.tensor([w.goal_cell for w in windows], dtype=torch.long), torch.stack(cost),
    )
