"""The simulated operator: labels counterfactual candidates from the embedded world's hidden cost.

A candidate is **bad** (a counterfactual) when any of these holds:

- ``"road"`` — it touches road outside a crosswalk (:attr:`Terrain.ROAD`; crosswalks are their own class);
- ``"lethal"`` — it touches a lethal cell (cost +inf: curbs, obstacles and their inflation) or leaves the raster;
- ``"costly"`` — its integrated true cost exceeds ``cost_ratio`` × the expert's;
- ``"offpath"`` (only with ``offpath_run_m > 0``) — it stays longer than ``offpath_run_m`` on grass or dirt at a
  stretch with paving within ``paved_near_m`` of the stretch's middle: what the closed-loop operator takes over for.

Paths are checked on samples every ``sample_spacing_m`` along the polyline (the cost integral is
exact, :func:`~creste_lab.polyline.path_cost`). The annotator drives headless runs; a person's
labels go into the same :class:`~creste_lab.reward.annotations.AnnotationStore`.

It needs only ground-truth rasters (``terrain`` and ``cost``, :class:`~creste_lab.data.groundtruth.RasterLayers`):
the embedded world, a generated sequence's crop, or a user's own surveyed map. Phase II takes any
:class:`Annotator`; :class:`WorldAnnotator` is the simulated operator over windows from several areas or sequences,
and ``None`` means that only labels already in the store (a person's, from the viewer) are used.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from creste_lab.data.classes import Terrain
from creste_lab.polyline import path_cost, resample_polyline
from creste_lab.reward.annotations import BAD, GOOD, Annotation
from creste_lab.reward.config import AnnotatorConfig
from creste_lab.reward.counterfactuals import CandidateSet
from creste_lab.reward.demos import DemoWindow, ego_to_world
from creste_lab.reward.evaluate import CLASS_GROUPS, CostRasters

__all__ = ["Decision", "Annotator", "SimulatedAnnotator", "WorldAnnotator"]

_UNPAVED = [int(c) for c in CLASS_GROUPS["grass"] + CLASS_GROUPS["dirt"]]
_PAVED = [int(c) for c in CLASS_GROUPS["paved"]]
_DIRECTIONS = np.stack([np.cos(np.arange(16) * math.pi / 8), np.sin(np.arange(16) * math.pi / 8)], 1)


@dataclass(frozen=True)
class Decision:
    """The operator's verdict on one path."""

    bad: bool
    """True when the path is a counterfactual."""
    reasons: tuple[str, ...]
    """Subset of ``("road", "lethal", "costly", "offpath")``."""
    cost: float
    """True cost of the path (inf when lethal or off the raster)."""
    expert_cost: float
    """True cost of the expert path it was compared with."""


class SimulatedAnnotator:
    """Labels paths in the world frame against the hidden cost of one world (or world crop)."""

    def __init__(self, world: CostRasters, config: AnnotatorConfig | None = None) -> None:
        """Args:
        world: ground-truth rasters, the world or a ``WorldCrop`` (``grid``, ``terrain``, ``cost``, ``sample``).
        config: thresholds.
        """
        self.world = world
        self.config = config or AnnotatorConfig()
        if not self.config.cost_ratio >= 1.0:
            raise ValueError(f"AnnotatorConfig.cost_ratio must be >= 1, got {self.config.cost_ratio}")

    def judge(self, path_xy: np.ndarray, expert_xy: np.ndarray) -> Decision:
        """Judge one world-frame path against the expert's.

        Args:
            path_xy: (K, 2) candidate, world frame, metres.
            expert_xy: (M, 2) expert path, world frame, metres.

        Returns:
            A :class:`Decision`.
        """
        pts = resample_polyline(np.asarray(path_xy, dtype=np.float64), self.config.sample_spacing_m)
        terrain = self.world.sample("terrain", pts, fill=int(Terrain.UNKNOWN))
        cost_at = self.world.sample("cost", pts, fill=math.inf)
        reasons = []
        if np.any(terrain == int(Terrain.ROAD)):
            reasons.append("road")
        if not np.all(np.isfinite(cost_at)):
            reasons.append("lethal")
        cost = path_cost(self.world.grid, self.world.cost, path_xy)
        expert_cost = path_cost(self.world.grid, self.world.cost, expert_xy)
        if "lethal" not in reasons and not math.isfinite(cost):
            reasons.append("lethal")
        if math.isfinite(cost) and math.isfinite(expert_cost) and cost > self.config.cost_ratio * expert_cost:
            reasons.append("costly")
        if self.config.offpath_run_m > 0 and self._offpath(pts, terrain):
            reasons.append("offpath")
        return Decision(bool(reasons), tuple(reasons), cost, expert_cost)

    def _offpath(self, pts: np.ndarray, terrain: np.ndarray) -> bool:
        """The longest stretch of samples on grass or dirt is longer than ``offpath_run_m`` and has paving nearby."""
        c = self.config
        off = np.isin(terrain, _UNPAVED).astype(np.int8)
        if not off.any():
            return False
        edges = np.flatnonzero(np.diff(np.concatenate([[0], off, [0]])))
        starts, ends = edges[0::2], edges[1::2]  # runs [start, end)
        k = int(np.argmax(ends - starts))
        if (ends[k] - starts[k]) * c.sample_spacing_m <= c.offpath_run_m:
            return False
        mid = pts[(starts[k] + ends[k] - 1) // 2]
        radii = np.arange(1, math.ceil(c.paved_near_m) + 1, dtype=np.float64).clip(max=c.paved_near_m)
        ring = np.concatenate([r * _DIRECTIONS for r in radii]) + mid
        return bool(np.isin(self.world.sample("terrain", ring, fill=int(Terrain.UNKNOWN)), _PAVED).any())

    def annotate(self, sequence: str, frame: int, pose_xyyaw: np.ndarray, cands: CandidateSet) -> Annotation:
        """Label a candidate set given in the ego frame of ``pose_xyyaw``; the expert is kept GOOD.

        Returns:
            An :class:`Annotation` (expert first), ``annotator = "simulated"``, with reasons.
        """
        expert_w = ego_to_world(pose_xyyaw, cands.expert_xy)
        labels = [GOOD]
        reasons: list[tuple[str, ...]] = [()]  # the expert has none
        for c in cands.candidates:
            d = self.judge(ego_to_world(pose_xyyaw, c), expert_w)
            labels.append(BAD if d.bad else GOOD)
            reasons.append(d.reasons)
        return Annotation(
            sequence=sequence, frame=int(frame), trajectories=(cands.expert_xy, *cands.candidates),
            labels=np.asarray(labels), annotator="simulated", method=cands.method,
            pose_xyyaw=np.asarray(pose_xyyaw, dtype=np.float64), reasons=tuple(reasons),
        )  # fmt: skip


class Annotator(Protocol):
    """Who labels a window's counterfactual candidates in Phase II (:func:`~creste_lab.reward.active.annotate_windows`)."""

    name: str
    """The ``annotator`` recorded in the annotations it writes (e.g. ``"simulated"``)."""

    def annotate(self, window: DemoWindow, cands: CandidateSet) -> Annotation:
        """Labels of the expert (kept GOOD) and every candidate of ``cands`` (ego frame of ``window``)."""
        ...

    def judge(self, window: DemoWindow, path_ego: np.ndarray, expert_ego: np.ndarray) -> Decision:
        """The verdict on one more path of ``window`` (e.g. the robot's own plan), ego frame."""
        ...


class WorldAnnotator:
    """The simulated operator over windows of several areas or sequences: ``world_of(window.area)`` gives each
    window's ground-truth rasters (the world, or a sequence's crop); an :class:`Annotator`."""

    name = "simulated"

    def __init__(self, world_of: Callable[[str], CostRasters], config: AnnotatorConfig | None = None) -> None:
        """Args:
        world_of: area name → ground-truth rasters (``grid``, ``terrain``, ``cost``, ``sample``).
        config: thresholds.
        """
        self.world_of = world_of
        self.config = config or AnnotatorConfig()

    def _operator(self, window: DemoWindow) -> SimulatedAnnotator:
        return SimulatedAnnotator(self.world_of(window.area), self.config)

    def annotate(self, window: DemoWindow, cands: CandidateSet) -> Annotation:
        """:meth:`SimulatedAnnotator.annotate` against the window's world."""
        return self._operator(window).annotate(window.sequence, window.frame, window.pose_xyyaw, cands)

    def judge(self, window: DemoWindow, path_ego: np.ndarray, expert_ego: np.ndarray) -> Decision:
        """:meth:`SimulatedAnnotator.judge` of an ego-frame path against an ego-frame expert."""
        pose = window.pose_xyyaw
        return self._operator(window).judge(ego_to_world(pose, path_ego), ego_to_world(pose, expert_ego))
