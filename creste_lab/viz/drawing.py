"""Drawing counterfactual trajectories by hand: pure geometry, shared by the viser inspector and notebooks.

A person clicks points on the ground; :func:`ray_ground` turns a click ray into a ground point,
:class:`CounterfactualDraft` collects ego-frame waypoints (refusing clicks off the map), and
:meth:`CounterfactualDraft.finish` joins the robot, the clicks and the expert's goal with a smooth
curve parametrised by arc length (so paths that turn back are fine), resampled every ``spacing_m``.
:func:`save_drawn_counterfactual` stores it as a *bad* trajectory beside the expert in the
annotation store, the same store the simulated annotator writes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from creste_lab.geometry import BevGrid
from creste_lab.polyline import arc_length_m

__all__ = ["ray_ground", "smooth_through", "CounterfactualDraft", "DrawingError", "append_trajectory", "save_drawn_counterfactual"]


class DrawingError(ValueError):
    """A click or a drawn path the UI refuses; the message says why and is shown to the person."""


def ray_ground(origin: np.ndarray, direction: np.ndarray, ground_z_m: float = 0.0) -> np.ndarray | None:
    """Intersect a ray with the horizontal plane ``z = ground_z_m``; None if it never reaches it going forward.

    Example:
        >>> ray_ground(np.array([0.0, 0.0, 2.0]), np.array([1.0, 0.0, -1.0])).tolist()
        [2.0, 0.0, 0.0]
    """
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    if abs(d[2]) < 1e-12:
        return None
    t = (ground_z_m - o[2]) / d[2]
    if t <= 0:
        return None
    return o + t * d


def smooth_through(points_xy: np.ndarray, spacing_m: float = 0.2) -> np.ndarray:
    """A C²-smooth curve through (K, 2) points (natural cubic spline in chord length), resampled every ``spacing_m``.

    Raises:
        DrawingError: for fewer than 2 distinct points.
    """
    p = np.asarray(points_xy, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise DrawingError(f"a path needs (K, 2) points, got shape {p.shape}")
    keep = np.r_[True, np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-6]
    p = p[keep]
    if len(p) < 2:
        raise DrawingError("a path needs at least 2 distinct points")
    s = arc_length_m(p)
    if len(p) == 2:
        q = np.linspace(0, s[-1], max(2, int(np.ceil(s[-1] / spacing_m)) + 1))
        return p[0] + (q / s[-1])[:, None] * (p[1] - p[0])
    spline = CubicSpline(s, p, bc_type="natural")
    dense = spline(np.linspace(0, s[-1], 20 * len(p) + 50))
    ds = arc_length_m(dense)
    q = np.linspace(0, ds[-1], max(2, int(np.ceil(ds[-1] / spacing_m)) + 1))
    return np.stack([np.interp(q, ds, dense[:, 0]), np.interp(q, ds, dense[:, 1])], -1)


@dataclass
class CounterfactualDraft:
    """Waypoints a person is drawing for one (sequence, frame), in that frame's ego frame (metres).

    The finished path starts at the robot (the ego origin) and ends at the expert's goal, like the
    generated candidates, so both go through the same IRL loss.
    """

    grid: BevGrid
    """The grid the path must stay inside (clicks outside are refused)."""
    goal_xy_m: np.ndarray
    """(2,) the expert's goal in the ego frame."""
    waypoints: list[np.ndarray] = field(default_factory=list)
    """Clicked points so far."""

    def add_click(self, xy_ego_m: np.ndarray) -> None:
        """Append a clicked ground point.

        Raises:
            DrawingError: if the point is off the map (outside the grid) — nothing is added.
        """
        xy = np.asarray(xy_ego_m, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(xy)) or not bool(self.grid.contains(xy)):
            raise DrawingError(f"click at ({xy[0]:.1f}, {xy[1]:.1f}) m is off the map; click inside the BEV grid")
        self.waypoints.append(xy)

    def undo(self) -> None:
        """Drop the last waypoint (no-op when empty)."""
        if self.waypoints:
            self.waypoints.pop()

    def clear(self) -> None:
        """Drop every waypoint."""
        self.waypoints.clear()

    def finish(self, spacing_m: float = 0.2) -> np.ndarray:
        """The smooth path robot → waypoints → goal, as (M, 2) ego-frame points.

        Raises:
            DrawingError: with no waypoint (a one-point path is not a counterfactual), or if the smoothed
                curve leaves the grid.
        """
        if not self.waypoints:
            raise DrawingError("click at least one point between the robot and the goal before saving")
        pts = np.vstack([np.zeros(2), *self.waypoints, np.asarray(self.goal_xy_m, dtype=np.float64)])
        path = smooth_through(pts, spacing_m)
        inside = self.grid.contains(path)
        if not inside.all():
            raise DrawingError(f"the smoothed path leaves the map at {int((~inside).sum())} of {len(path)} points; move the clicks inwards")
        return path


def append_trajectory(store, sequence: str, frame: int, expert_xy_ego: np.ndarray, traj_xy_ego: np.ndarray, *, bad: bool,
                      annotator: str = "human", method: str = "drawn", pose_xyyaw: np.ndarray | None = None,
                      reason: str | None = None):  # fmt: skip
    """Add one labelled trajectory to the annotation of (sequence, frame); return the saved annotation.

    An existing annotation keeps its trajectories, labels and method (its expert stays index 0); a new one is
    created with the expert first. The read-modify-write holds the key's lock and the write is atomic
    (:meth:`~creste_lab.reward.annotations.AnnotationStore.update`), so concurrent appends are all kept.
    """
    from creste_lab.reward.annotations import BAD, GOOD, Annotation

    traj = np.asarray(traj_xy_ego, dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != 2 or len(traj) < 2:
        raise DrawingError(f"a counterfactual needs (M >= 2, 2) points, got {traj.shape}")
    who = annotator if annotator.startswith("human") else f"human:{annotator}"
    label = BAD if bad else GOOD

    def add(old: Annotation | None) -> Annotation:
        if old is None:
            return Annotation(sequence, frame, (np.asarray(expert_xy_ego, dtype=np.float64), traj), np.array([GOOD, label], np.int8),
                              annotator=who, method=method, pose_xyyaw=pose_xyyaw)  # fmt: skip
        reasons = (*old.reasons, (reason,) if reason else ()) if old.reasons else ()
        return Annotation(sequence, frame, (*old.trajectories, traj), np.r_[old.labels, label].astype(np.int8),
                          annotator=who, method=old.method, pose_xyyaw=old.pose_xyyaw, reasons=reasons)  # fmt: skip

    return store.update(sequence, frame, add)


def save_drawn_counterfactual(store, sequence: str, frame: int, expert_xy_ego: np.ndarray, drawn_xy_ego: np.ndarray, *,
                              annotator: str = "human", pose_xyyaw: np.ndarray | None = None):  # fmt: skip
    """Add a drawn path as a bad trajectory to the annotation of (sequence, frame); return the saved annotation."""
    return append_trajectory(store, sequence, frame, expert_xy_ego, drawn_xy_ego, bad=True, annotator=annotator,
                             method="drawn", pose_xyyaw=pose_xyyaw, reason="drawn")  # fmt: skip
