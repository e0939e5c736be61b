"""A saved mission replay in viser, with a tick slider.

:func:`show_replay` lays the replay out in a scene made by :func:`~creste_lab.viz.scene.make_server`
(127.0.0.1 only): the area's terrain when a world is given, the route and its subgoals, and per tick the
robot (a coordinate frame at its true pose), the path driven so far (broken at operator resets), the
chosen arc (from the saved curvature) and the interventions reached so far (red spheres). The
replay stores no cost maps or arc scores (see :func:`~creste_lab.viz.animate.animate_replay`), so none
are shown. Node names: ``/replay/route``, ``/replay/robot``, ``/replay/driven``, ``/replay/chosen_arc``,
``/replay/interventions/{k}``.

Example (a live viewer on http://127.0.0.1:PORT)::

    server = make_server(8080)
    view = show_replay(server, "creste_lab_outputs/evaluate/replays/table1/oracle_kamppi_0_s0")
"""

from __future__ import annotations

import math

import numpy as np

from creste_lab.geometry import rot_to_quat
from creste_lab.viz.animate import chosen_arc_xy, read_replay
from creste_lab.viz.scene import add_path, add_terrain

__all__ = ["ReplayView", "show_replay"]

_Z_M = 0.05
"""Height of the drawn lines above the ground, metres (above the terrain image at −0.01 m)."""


def _yaw_quat(yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return rot_to_quat(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]))


def _xyz(xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, np.float64)
    return np.c_[xy, np.full(len(xy), _Z_M)]


class ReplayView:
    """The replay's scene nodes and tick slider; :meth:`set_tick` (or moving the slider) shows a tick."""

    def __init__(self, server, replay, *, world=None, root: str = "/replay", arc_length_m: float | None = None) -> None:
        """Build the scene (see the module docstring).

        Args:
            server: a viser server (:func:`~creste_lab.viz.scene.make_server`).
            replay: a :class:`~creste_lab.eval.mission.MissionLog` or a saved replay's path.
            world: the :class:`~creste_lab.sim.scene.World` the mission ran in, for the terrain (optional).
            root: scene node under which everything is added.
            arc_length_m: drawn length of the chosen arc (default: the default navigator's arc length).

        Raises:
            ValueError: if the replay cannot be read or has no ticks.
        """
        from creste_lab.eval.mission import MissionConfig

        self.log = read_replay(replay)
        if len(self.log.t_s) == 0:
            raise ValueError("ReplayView: the replay has no ticks")
        self.server, self.root = server, root
        self.arc_length_m = MissionConfig().navigator.arcs.length_m if arc_length_m is None else float(arc_length_m)
        scene, T = server.scene, len(self.log.t_s)
        if world is not None:
            add_terrain(scene, f"{root}/terrain", world.terrain, world.grid)
        route = self.log.mission.route_xy_m
        if len(route) >= 2:
            add_path(scene, f"{root}/route", _xyz(route), (0, 0, 0), thickness=0.04)
        sg = self.log.mission.subgoals_xy_m
        if len(sg):
            scene.add_point_cloud(f"{root}/subgoals", _xyz(sg).astype(np.float32), np.full((len(sg), 3), 255, np.uint8),
                                  point_size=0.3, precision="float32")  # fmt: skip
        self.robot = scene.add_frame(f"{root}/robot", axes_length=0.8, axes_radius=0.06)
        self.interventions = [
            scene.add_icosphere(f"{root}/interventions/{k}", radius=0.4, color=(230, 30, 30),
                                position=(*iv.xy_before, 0.4), visible=False)  # fmt: skip
            for k, iv in enumerate(self.log.interventions)
        ]
        self._driven = None
        self._chosen = None
        self.tick = -1
        self.slider = server.gui.add_slider("tick", min=0, max=max(T - 1, 1), step=1, initial_value=0)
        self.info = server.gui.add_markdown("")
        self.slider.on_update(lambda _: None if int(self.slider.value) == self.tick else self.set_tick(int(self.slider.value)))
        self.set_tick(0)

    def _segments(self, t: int) -> list[np.ndarray]:
        """The driven path up to tick ``t`` as polylines, split after every reset."""
        cuts = [iv.tick + 1 for iv in self.log.interventions if iv.tick < t]
        pieces, a = [], 0
        for c in cuts + [t + 1]:
            if c - a >= 2:
                pieces.append(self.log.pose[a:c, :2])
            a = c
        return pieces

    def set_tick(self, t: int) -> None:
        """Show tick ``t`` (clamped to the replay): robot pose, path so far, chosen arc, interventions so far."""
        from creste_lab.eval.mission import MODES

        lg = self.log
        t = int(min(max(t, 0), len(lg.t_s) - 1))
        scene = self.server.scene
        pose = lg.pose[t]
        with self.server.atomic():
            self.robot.position = (float(pose[0]), float(pose[1]), _Z_M)
            self.robot.wxyz = _yaw_quat(float(pose[2]))
            segs = [np.stack([p[:-1], p[1:]], 1) for p in self._segments(t)]
            if self._driven is not None:
                self._driven.remove()
                self._driven = None
            if segs:
                seg = np.concatenate(segs)
                seg3 = np.concatenate([seg, np.full(seg.shape[:2] + (1,), _Z_M)], -1).astype(np.float32)
                self._driven = scene.add_line_segments(f"{self.root}/driven", seg3, (20, 30, 140), thickness=0.06)
            if self._chosen is not None:
                self._chosen.remove()
                self._chosen = None
            if int(lg.arc_index[t]) >= 0:
                arc = chosen_arc_xy(pose, float(lg.curvature_m_inv[t]), self.arc_length_m)
                self._chosen = add_path(scene, f"{self.root}/chosen_arc", _xyz(arc), (230, 0, 200), thickness=0.08)
            for iv, h in zip(lg.interventions, self.interventions):
                h.visible = iv.tick <= t
        self.tick = t
        if int(self.slider.value) != t:
            self.slider.value = t  # its callback sees the tick already shown and does nothing
        mode = MODES[int(lg.mode[t])] if 0 <= int(lg.mode[t]) < len(MODES) else "?"
        n_iv = sum(iv.tick <= t for iv in lg.interventions)
        self.info.content = (f"**{lg.method or 'replay'}** · {lg.mission.name} · t = {lg.t_s[t]:.1f} s · mode {mode} · "
                             f"v = {lg.v_mps[t]:.2f} m/s · interventions {n_iv}/{len(lg.interventions)}")  # fmt: skip


def show_replay(server, replay, *, world=None, arc_length_m: float | None = None) -> ReplayView:
    """Lay a mission replay out in ``server``'s scene with a tick slider (:class:`ReplayView`)."""
    return ReplayView(server, replay, world=world, arc_length_m=arc_length_m)
