"""The viser inspector: scrub a sequence, look at every layer, draw and label counterfactuals.

``creste-lab view`` (no arguments: the bundled sample and the shipped weights), or :class:`Inspector` in a
notebook, serves on 127.0.0.1 only:

- the LiDAR cloud of the current frame (coloured by height, or by true class / instance when the data came
  from the embedded world), the camera frustum with its image, the driven poses and the expert's next 5 s;
- BEV layers on the ground under the robot, each a checkbox with its legend (colour bar and units, or the
  class legend) and each at its own height, listed bottom to top. By default: the true terrain (when ground
  truth is present) and what the shipped ``lab`` weights make of the frame — encoder features (PCA → RGB),
  predicted elevation, dynamic probability, cost and reward (:mod:`creste_lab.viz.layers`), computed in the
  background the first time a frame is shown and cached. Without the weights the viewer says so and shows
  the terrain only. Any ``name → provider(frame) -> (rgb, BevGrid)`` plugs in the same way;
- the camera behind and above the robot (5 m behind, 7 m up, looking 6 m ahead), following the frame slider
  (untick "camera follows the robot" to keep your own view);
- a frame slider and a progress bar while a frame's layers are computed;
- drawing (on by default, so the first click on the ground counts): each click on the ground adds a
  waypoint; the path robot → clicks → expert goal is smoothed and shown live; "save" stores it as a bad
  trajectory for that (sequence, frame) in the annotation store; off-map clicks and one-point paths are
  refused with a message;
- generated candidates (the paper's sampler) to label good/bad one by one, as the reference's web app did;
- "retrain reward": by default fine-tunes the shipped reward on the store's labels
  (:func:`~creste_lab.viz.loop.make_retrain` on the encoder's features) and shows the result as a new layer;
  any function ``store → {name: provider}`` can replace it.

Every interaction is also a plain method (:meth:`Inspector.click`, :meth:`Inspector.save_drawing`, …), so
tests and notebooks drive the same code without a browser.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from creste_lab.data.coda import CodaDataset
from creste_lab.data.groundtruth import bev_layer, has_ground_truth, load_ground_truth
from creste_lab.data.samples import OUTPUTS_ROOT, is_sample_root
from creste_lab.geometry import BevGrid, rot_to_quat, se3_inverse, transform_points
from creste_lab.viz.drawing import CounterfactualDraft, DrawingError, append_trajectory, save_drawn_counterfactual
from creste_lab.viz.layers import BevLayer, BevProvider, class_legend_html, colorbar_html, learned_maps_or_reason
from creste_lab.viz.mpl import terrain_to_rgb
from creste_lab.viz.scene import add_camera, add_lidar, add_path, height_colors, make_server

if TYPE_CHECKING:  # for annotations only; viser is imported when the server starts
    from viser import GuiCheckboxHandle, GuiHtmlHandle

    from creste_lab.presets import PresetConfig

__all__ = ["Inspector", "default_store_root", "add_bev_image", "BevProvider", "BevLayer", "chase_camera"]

log = logging.getLogger(__name__)

LAYER_BASE_M = 0.02
"""Height of the lowest BEV layer above the ground plane, metres."""
LAYER_STEP_M = 0.02
"""Height between consecutive BEV layers, metres (each layer has its own height, so none z-fight)."""
CAMERA_BEHIND_M = 5.0
"""Default view: the camera this far behind the robot, metres."""
CAMERA_UP_M = 7.0
"""…this far above the LiDAR, metres…"""
CAMERA_AHEAD_M = 6.0
"""…looking at the ground this far ahead of the robot, metres."""

# Image plane axes in the ego frame for a row-flipped BEV image: local x = −y_ego (columns), local y = +x_ego.
_R_EGO_IMAGE = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def add_bev_image(scene, name: str, rgb: np.ndarray, grid: BevGrid, T_world_ego: np.ndarray, ground_z_m: float, *, z_offset_m: float = 0.02):
    """Lay an ego-frame BEV image (row 0 = forward, column 0 = left; RGB or RGBA) flat at height ``ground_z_m + z_offset_m``."""
    if rgb.shape[:2] != grid.shape:
        raise ValueError(f"add_bev_image: image {rgb.shape[:2]} does not match grid {grid.shape}")
    c_ego = np.array([(grid.x_max_m + grid.x_min_m) / 2, (grid.y_max_m + grid.y_min_m) / 2, 0.0])
    R = np.asarray(T_world_ego)[:3, :3] @ _R_EGO_IMAGE
    pos = np.asarray(T_world_ego)[:3, :3] @ c_ego + np.asarray(T_world_ego)[:3, 3]
    pos[2] = ground_z_m + z_offset_m
    return scene.add_image(name, np.ascontiguousarray(rgb[::-1]), grid.cols * grid.resolution_m, grid.rows * grid.resolution_m,
                           format="png", wxyz=rot_to_quat(R), position=pos)  # fmt: skip


def default_store_root(data_root: str | Path) -> Path:
    """The annotation store of a dataset when none is given: beside it, or under ``creste_lab_outputs`` for the sample.

    Example:
        >>> default_store_root("/data/coda").as_posix()
        '/data/coda/counterfactuals'
    """
    if is_sample_root(data_root):
        return OUTPUTS_ROOT / "view" / "counterfactuals"
    return Path(data_root) / "counterfactuals"



def chase_camera(T_world_lidar: np.ndarray, ground_z_m: float, *, behind_m: float = CAMERA_BEHIND_M, up_m: float = CAMERA_UP_M,
                 ahead_m: float = CAMERA_AHEAD_M) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """``(position, look_at)`` of a camera behind and above the robot, looking at the ground ahead (world frame).

    Only the robot's heading is used (the view stays level when the robot pitches or rolls).

    Example:
        >>> pos, at = chase_camera(np.eye(4), -0.75)
        >>> pos.tolist(), at.tolist()
        ([-5.0, 0.0, 7.0], [6.0, 0.0, -0.75])
    """
    T = np.asarray(T_world_lidar, dtype=np.float64)
    yaw = math.atan2(T[1, 0], T[0, 0])
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    p = T[:3, 3]
    position = p - behind_m * forward + np.array([0.0, 0.0, up_m])
    look_at = p + ahead_m * forward
    look_at[2] = ground_z_m
    return position, look_at


class Inspector:
    """A viser app over one sequence of a CODa-layout folder.

    Args:
        data_root: the dataset folder (e.g. ``data_samples``).
        sequence: sequence name (default: the first).
        store_root: annotation store folder (default :func:`default_store_root`: ``{data_root}/counterfactuals``,
            or ``creste_lab_outputs/view/counterfactuals`` for the bundled sample, which is never written into).
        preset: BEV preset, a name or a :class:`~creste_lab.presets.PresetConfig` (default: the sequence's ``meta``
            preset, else ``lab``); the retrain hook trains with its reward settings.
        port: TCP port on 127.0.0.1 (0 = any free port).
        layers: BEV layers, name → :class:`~creste_lab.viz.layers.BevLayer` or plain provider, shown above the
            true terrain. ``None`` (default): the layers of the shipped weights (module docstring).
        retrain: called with the :class:`~creste_lab.reward.annotations.AnnotationStore` by the retrain button;
            may return a dict of new layers to show. ``None`` (default): fine-tune the shipped reward on the
            store on the encoder's features (a recorded sequence: its own drive is the expert), or, without the
            weights, train one on the ground-truth BEV (no button when there are neither); ``False``: no button.
        annotator: name recorded with drawn labels (``human:<name>``).
        horizon: expert poses shown ahead (50 = 5 s at 10 Hz, the reference's label horizon).
        encoder_dir: encoder export of the default layers (default: the shipped ``lab`` encoder).
        reward_dir: reward checkpoint of the default layers (default: the shipped ``lab`` reward).
        background: compute layers that are not cached in a worker thread (the viewer opens at once and
            draws them when ready); ``False`` computes them inside :meth:`show_frame`.
    """

    def __init__(self, data_root: str | Path, sequence: str | None = None, *, store_root: str | Path | None = None,
                 preset: str | PresetConfig | None = None, port: int = 0,
                 layers: dict[str, BevProvider | BevLayer] | None = None,
                 retrain: Callable | bool | None = None, annotator: str = "human", horizon: int = 50,
                 encoder_dir: str | Path | None = None, reward_dir: str | Path | None = None, background: bool = True) -> None:  # fmt: skip
        from creste_lab.presets import preset_config
        from creste_lab.reward.annotations import AnnotationStore

        t_open = time.perf_counter()
        self.root = Path(data_root)
        self.ds = CodaDataset(self.root)
        seqs = self.ds.sequences()
        if not seqs:
            raise FileNotFoundError(f"no sequences under {self.root}")
        self.sequence = sequence if sequence is not None else seqs[0]
        if self.sequence not in seqs:
            raise ValueError(f"sequence {self.sequence!r} not in {self.root}; have {seqs}")
        self.frames = self.ds.frames(self.sequence)
        meta = self.ds.meta(self.sequence)
        self.tree = preset_config(preset or meta.get("preset", "lab"))
        """The preset's configuration tree (:attr:`cfg` is its ``pipeline``)."""
        self.cfg = self.tree.pipeline
        self.grid = self.cfg.bev.grid
        self.traj = self.ds.poses(self.sequence)
        self.horizon = horizon
        self.store = AnnotationStore(Path(store_root) if store_root is not None else default_store_root(self.root))
        self.annotator = annotator
        self.background = background
        self.gt = load_ground_truth(self.root, self.sequence) if has_ground_truth(self.root, self.sequence) else None
        self.layers: dict[str, BevLayer] = {}
        """name → layer, bottom to top (the order of the checkboxes and of the heights)."""
        if self.gt is not None:
            classes = np.unique(self.gt.world.terrain)
            self.layers["terrain (ground truth)"] = BevLayer(self._terrain_layer, class_legend_html(classes, note="the world's true classes"))
        self.learned = None
        self.learned_note = ""
        """Why the default learned layers are not shown ('' when they are, or when layers were given)."""
        if layers is None:
            self.learned, why = learned_maps_or_reason(self.ds, self.sequence, self.tree, encoder_dir=encoder_dir,
                                                       reward_dir=reward_dir)  # fmt: skip
            if self.learned is not None:
                self.layers.update(self.learned.layers())
            else:
                self.learned_note = f"learned layers unavailable ({why}); showing the ground-truth terrain only"
                log.warning("inspector: %s", self.learned_note)
        else:
            self.layers.update({name: _as_layer(p) for name, p in layers.items()})
        if not any(layer.visible for layer in self.layers.values()) and self.layers:
            first = next(iter(self.layers))
            self.layers[first] = _replace_visible(self.layers[first], True)
        self._retrain = self._default_retrain() if retrain is None or retrain is True else (retrain or None)
        self.frame = self.frames[0]
        self.draft = CounterfactualDraft(self.grid, np.zeros(2))
        self.candidates: list[np.ndarray] = []
        self.candidate_index = 0
        self.messages: list[str] = []
        self._lock = threading.RLock()
        self._syncing = False
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="inspector-layers")
        self._futures: list[concurrent.futures.Future] = []
        self._stopped = False
        self.drawn_layers: dict[str, object] = {}
        """name → viser image handle of each BEV layer drawn for the current frame."""
        self.server = make_server(port)
        self._build_gui()
        self._shown: int | None = None
        self.show_frame(self.frame)
        self.open_seconds = time.perf_counter() - t_open
        """Wall time of the constructor (the viewer is usable from then on; learned layers may still be computing)."""

    # ----------------------------------------------------------------------------------- data

    def T_world_lidar(self, frame: int) -> np.ndarray:
        """The LiDAR pose at a frame (CODa: the pose file's row index is the frame index)."""
        if not 0 <= frame < len(self.traj):
            raise ValueError(f"frame {frame} has no pose (the pose file has {len(self.traj)} rows)")
        return self.traj.T_world_body[frame]

    def expert_ego(self, frame: int) -> np.ndarray:
        """The next ``horizon`` poses in the ego frame of ``frame`` (clamped at the end), cut where they leave the grid."""
        rel = self.traj.window(frame, self.horizon).T_world_body
        xy = (se3_inverse(self.traj.T_world_body[frame])[None] @ rel)[:, :2, 3]
        inside = self.grid.contains(xy)
        n = int(np.argmin(inside)) if not inside.all() else len(xy)
        return xy[: max(n, 1)]

    def _terrain_layer(self, frame: int) -> tuple[np.ndarray, BevGrid]:
        if self.gt is None:
            raise RuntimeError(f"inspector: the terrain layer needs the ground truth (sim_gt) of {self.sequence!r}")
        terr = bev_layer(self.gt.world, "terrain", self.T_world_lidar(frame), self.grid, fill=0).astype(np.uint8)
        return terrain_to_rgb(terr), self.grid

    def _ground_z(self, frame: int) -> float:
        return float(self.T_world_lidar(frame)[2, 3]) - self.cfg.rig.lidar_height_m

    def layer_height_m(self, name: str) -> float:
        """Height of a BEV layer above the ground plane (bottom to top in :attr:`layers` order)."""
        return LAYER_BASE_M + LAYER_STEP_M * list(self.layers).index(name)

    def _overlay_z(self, frame: int, above_m: float = 0.0) -> float:
        """Height of paths and markers: above the top BEV layer."""
        return self._ground_z(frame) + LAYER_BASE_M + LAYER_STEP_M * len(self.layers) + 0.04 + above_m

    def camera_pose(self, frame: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(position, look_at)`` of the default view of a frame (:func:`chase_camera`)."""
        f = self.frame if frame is None else frame
        return chase_camera(self.T_world_lidar(f), self._ground_z(f))

    def move_camera(self, frame: int | None = None, *, clients: bool = True) -> None:
        """Put the default view of a frame behind the robot: for new clients and "reset view", and (``clients``)
        for every connected browser."""
        pos, at = self.camera_pose(frame)
        cam = self.server.initial_camera
        cam.position = tuple(map(float, pos))
        cam.look_at = tuple(map(float, at))
        cam.up = (0.0, 0.0, 1.0)
        if not clients:
            return
        for client in self.server.get_clients().values():
            if client.camera.update_timestamp == 0.0:  # has not reported a camera yet: it starts at initial_camera
                continue
            with client.atomic():
                client.camera.up_direction = (0.0, 0.0, 1.0)
                client.camera.position = tuple(map(float, pos))
                client.camera.look_at = tuple(map(float, at))

    # ----------------------------------------------------------------------------------- GUI

    def _build_gui(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Frame"):
            self.slider = gui.add_slider("frame", min=self.frames[0], max=self.frames[-1], step=1, initial_value=self.frames[0])
            self.follow = gui.add_checkbox("camera follows the robot", True)
            behind = gui.add_button("view from behind the robot")
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
        with gui.add_folder("Draw a counterfactual"):
            self.draw_mode = gui.add_checkbox("draw (click the ground)", True)
            undo = gui.add_button("undo last point")
            clear = gui.add_button("clear")
            save = gui.add_button("save as counterfactual", color="red")
        self._layers_folder = gui.add_folder("Layers")
        with self._layers_folder:
            self.show_lidar = gui.add_checkbox("LiDAR", True)
            options = ["height"] + (["class", "instance"] if self.gt is not None else [])
            self.colour_by = gui.add_dropdown("colour LiDAR by", options, initial_value="height")
            self.show_camera = gui.add_checkbox("camera", True)
            self.show_expert = gui.add_checkbox("expert path", True)
            self.show_cfs = gui.add_checkbox("counterfactuals", True)
            gui.add_markdown("**BEV layers** (bottom to top; each at its own height above the ground)")
            self.layers_note = gui.add_markdown(self.learned_note, visible=bool(self.learned_note))
            self.layer_boxes: dict[str, GuiCheckboxHandle] = {}
            self.layer_legends: dict[str, GuiHtmlHandle] = {}
            for name, layer in self.layers.items():
                self._add_layer_gui(name, layer.visible)
        with gui.add_folder("Label generated candidates"):
            gen = gui.add_button("generate candidates")
            good = gui.add_button("good")
            bad = gui.add_button("bad", color="red")
        self.retrain_button = gui.add_button("retrain reward", visible=self._retrain is not None)
        self.status = gui.add_markdown("Ready.")

        self.slider.on_update(lambda _: None if self._syncing else self.show_frame(int(self.slider.value)))
        for box in (self.show_lidar, self.show_camera, self.show_expert, self.show_cfs):
            box.on_update(lambda _: self.show_frame(self.frame))
        self.colour_by.on_update(lambda _: self.show_frame(self.frame))
        self.follow.on_update(lambda _: self.move_camera() if self.follow.value else None)
        behind.on_click(lambda _: self.move_camera())
        undo.on_click(lambda _: self._undo())
        clear.on_click(lambda _: self._clear())
        save.on_click(lambda _: self.save_drawing())
        gen.on_click(lambda _: self.generate_candidates())
        good.on_click(lambda _: self.label_candidate(False))
        bad.on_click(lambda _: self.label_candidate(True))
        self.retrain_button.on_click(lambda _: self.retrain())

        @self.server.scene.on_click()
        def _(event) -> None:
            if self.draw_mode.value and event.ray_origin is not None and event.ray_direction is not None:
                self.click(np.asarray(event.ray_origin), np.asarray(event.ray_direction))

    def _add_layer_gui(self, name: str, visible: bool) -> None:
        gui = self.server.gui
        box = gui.add_checkbox(name, visible)
        legend = gui.add_html(self.layers[name].legend_at(self.frame) or "", visible=visible)
        box.on_update(lambda _: self._draw_layers_now(self.frame))
        self.layer_boxes[name] = box
        self.layer_legends[name] = legend

    def _say(self, text: str) -> str:
        self.messages.append(text)
        self.status.content = text
        log.info("inspector: %s", text)
        return text

    # ----------------------------------------------------------------------------------- frames

    def show_frame(self, frame: int) -> None:
        """Show a frame: every enabled layer, the expert, saved counterfactuals and the current drawing.

        The camera moves behind the robot when the frame changes (while "camera follows the robot" is ticked).
        Layers not cached yet are computed in the background (``background=True``) and drawn when ready.
        """
        if frame not in self.frames:
            raise ValueError(f"frame {frame} not in sequence {self.sequence} (frames {self.frames[0]}..{self.frames[-1]})")
        with self._lock:
            if frame != self.frame:
                self.draft.clear()
                self.candidates, self.candidate_index = [], 0
            self.frame = frame
            if int(self.slider.value) != frame:
                self._syncing = True  # moving the slider to match must not re-enter show_frame
                self.slider.value = frame
                self._syncing = False
            self.progress.visible = True
            self.progress.value = 5.0
            scene = self.server.scene
            f = self.ds.frame(self.sequence, frame)
            T = f.T_world_lidar
            expert = self.expert_ego(frame)
            self.draft.goal_xy_m = expert[-1]
            with self.server.atomic():
                scene.remove_by_name("/frame")
                self.progress.value = 30.0
                if self.show_lidar.value:
                    pts = transform_points(T, f.points_lidar[:, :3])
                    add_lidar(scene, "/frame/lidar", pts, self._lidar_colours(frame, pts))
                if self.show_camera.value:
                    add_camera(scene, "/frame/camera", T @ f.calib.T_lidar_cam, f.calib.K, f.image_rgb)
                self.progress.value = 60.0
                pending = self._draw_layers(frame, schedule=self.background)
                z = self._overlay_z(frame)
                if self.show_expert.value and len(expert) >= 2:
                    add_path(scene, "/frame/expert", self._ego_to_world3(T, expert, z), (255, 0, 200))
                if self.show_cfs.value and (self.sequence, frame) in self.store:
                    ann = self.store.load(self.sequence, frame)
                    for i, (traj, lab) in enumerate(zip(ann.trajectories, ann.labels)):
                        if i and len(traj) >= 2:
                            add_path(scene, f"/frame/cf/{i}", self._ego_to_world3(T, traj, z), (230, 40, 40) if lab else (40, 200, 60), thickness=0.04)
                self._draw_draft()
                self._draw_candidate()
            if self._shown != frame:
                self.move_camera(frame, clients=self.follow.value and self._shown is not None)
                self._shown = frame
            self.progress.value = 100.0
            self.progress.visible = bool(pending)
            more = f"; computing {', '.join(pending)} …" if pending else ""
            self._say(f"frame {frame}: {len(f.points_lidar)} LiDAR points; {len(self.draft.waypoints)} waypoints drawn{more}")

    def _draw_layers(self, frame: int, *, schedule: bool) -> list[str]:
        """(Re)draw the ticked BEV layers of a frame; with ``schedule``, layers not ready are left to the worker.

        Returns:
            The names left to the worker.
        """
        scene = self.server.scene
        T, ground = self.T_world_lidar(frame), self._ground_z(frame)
        scene.remove_by_name("/frame/bev")
        self.drawn_layers = {}
        pending = []
        for name, layer in self.layers.items():
            on = bool(self.layer_boxes[name].value)
            self.layer_legends[name].visible = on
            if not on:
                continue
            if schedule and not layer.is_ready(frame):
                pending.append(name)
            else:
                rgb, grid = layer(frame)
                self.drawn_layers[name] = add_bev_image(scene, f"/frame/bev/{_slug(name)}", rgb, grid, T, ground, z_offset_m=self.layer_height_m(name))
            self.layer_legends[name].content = layer.legend_at(frame)
        if pending:
            self._futures = [f for f in self._futures if not f.done()]
            self._futures.append(self._pool.submit(self._compute_layers, frame, tuple(pending)))
        return pending

    def _draw_layers_now(self, frame: int) -> None:
        with self._lock, self.server.atomic():
            pending = self._draw_layers(frame, schedule=self.background)
            self.progress.visible = bool(pending)

    def _compute_layers(self, frame: int, names: tuple[str, ...]) -> None:
        """Worker: compute layers of a frame (filling their caches), then draw them if the frame is still shown."""
        t0 = time.perf_counter()
        try:
            for name in names:
                if self.frame == frame and name in self.layers:
                    self.layers[name](frame)
        except Exception as e:  # a worker has no caller to raise to: show it, keep the viewer alive
            if self._stopped:
                return
            log.exception("inspector: layers of frame %d failed", frame)
            self.progress.visible = False
            self.layers_note.content = f"{', '.join(names)} of frame {frame} failed: {type(e).__name__}: {e}"
            self.layers_note.visible = True
            self._say(f"layers of frame {frame} failed: {type(e).__name__}: {e}")
            return
        with self._lock:
            if self.frame != frame or self._stopped:
                return
            with self.server.atomic():
                self._draw_layers(frame, schedule=False)
            self.progress.visible = False
            self._say(f"frame {frame}: {', '.join(names)} ready ({time.perf_counter() - t0:.1f} s)")

    def wait_layers(self, timeout_s: float = 120.0) -> bool:
        """Wait until the background layer computations have finished; whether they did within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                futs = [f for f in self._futures if not f.done()]
            if not futs:
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            concurrent.futures.wait(futs, timeout=left)

    def _lidar_colours(self, frame: int, pts_world: np.ndarray) -> np.ndarray:
        mode = self.colour_by.value
        if mode == "height" or self.gt is None:
            return height_colors(pts_world[:, 2])
        raw = self.ds.scan(self.sequence, frame, raw=True)
        valid = np.any(raw != 0, axis=1)
        g = self.gt.frame(frame)
        if mode == "class":
            return terrain_to_rgb(g["lidar_terrain"][valid])
        inst = g["lidar_instance"][valid].astype(np.int64)
        rng = np.random.default_rng(0)
        lut = rng.integers(40, 255, size=(int(inst.max()) + 1 if inst.size else 1, 3)).astype(np.uint8) if inst.size and inst.max() < 2_000_000 else None
        return lut[inst] if lut is not None else height_colors(pts_world[:, 2])

    @staticmethod
    def _ego_to_world3(T: np.ndarray, xy: np.ndarray, z: float) -> np.ndarray:
        w = np.asarray(xy)[:, 0:1] * T[:2, 0] + np.asarray(xy)[:, 1:2] * T[:2, 1] + T[:2, 3]
        return np.c_[w, np.full(len(w), z)]

    # ----------------------------------------------------------------------------------- drawing

    def click(self, ray_origin: np.ndarray, ray_direction: np.ndarray) -> str:
        """Handle a ground click (the viser callback calls this); return the status message."""
        from creste_lab.viz.drawing import ray_ground

        with self._lock:  # viser runs callbacks on a thread pool: a click must not interleave with a frame change
            hit = ray_ground(ray_origin, ray_direction, self._ground_z(self.frame))
            if hit is None:
                return self._say("that click does not hit the ground; click below the horizon")
            T = self.T_world_lidar(self.frame)
            d = hit[:2] - T[:2, 3]
            xy_ego = np.array([d @ T[:2, 0], d @ T[:2, 1]])
            try:
                self.draft.add_click(xy_ego)
            except DrawingError as e:
                return self._say(f"refused: {e}")
            self._draw_draft()
            return self._say(f"waypoint {len(self.draft.waypoints)} at ({xy_ego[0]:.1f}, {xy_ego[1]:.1f}) m ahead/left")

    def _draw_draft(self) -> None:
        scene = self.server.scene
        scene.remove_by_name("/frame/draft")
        if not self.draft.waypoints:
            return
        T = self.T_world_lidar(self.frame)
        z = self._overlay_z(self.frame, 0.02)
        for i, w in enumerate(self.draft.waypoints):
            scene.add_icosphere(f"/frame/draft/wp{i}", radius=0.12, color=(255, 120, 0), position=self._ego_to_world3(T, w[None], z)[0])
        try:
            path = self.draft.finish()
        except DrawingError:
            return
        add_path(scene, "/frame/draft/path", self._ego_to_world3(T, path, z), (255, 120, 0), thickness=0.05)

    def _undo(self) -> None:
        with self._lock:
            self.draft.undo()
            self._draw_draft()
            self._say(f"{len(self.draft.waypoints)} waypoints")

    def _clear(self) -> None:
        with self._lock:
            self.draft.clear()
            self._draw_draft()
            self._say("drawing cleared")

    def save_drawing(self) -> str:
        """Smooth the drawn waypoints and store them as a counterfactual of the current frame."""
        with self._lock:
            try:
                path = self.draft.finish()
            except DrawingError as e:
                return self._say(f"not saved: {e}")
            pose = self._pose_xyyaw(self.frame)
            save_drawn_counterfactual(self.store, self.sequence, self.frame, self.expert_ego(self.frame), path, annotator=self.annotator, pose_xyyaw=pose)
            self.draft.clear()
            self.show_frame(self.frame)
            return self._say(f"saved a counterfactual of {len(path)} points for ({self.sequence}, {self.frame})")

    def _pose_xyyaw(self, frame: int) -> np.ndarray:
        T = self.T_world_lidar(frame)
        return np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])])

    # ----------------------------------------------------------------------------------- candidates

    def generate_candidates(self, seed: int = 0) -> str:
        """Sample the paper's counterfactual candidates around the expert of the current frame."""
        from creste_lab.reward.counterfactuals import generate_counterfactuals

        cfg = _counterfactual_config()
        with self._lock:
            cs = generate_counterfactuals(self.expert_ego(self.frame), np.random.default_rng([seed, self.frame]), cfg)
            self.candidates = [np.asarray(c) for c in cs.candidates]
            self.candidate_index = 0
            self._draw_candidate()
            return self._say(f"{len(self.candidates)} candidates; label candidate 1 good or bad")

    def _draw_candidate(self) -> None:
        scene = self.server.scene
        scene.remove_by_name("/frame/candidate")
        if self.candidate_index < len(self.candidates):
            T = self.T_world_lidar(self.frame)
            xy = self.grid_clip(self.candidates[self.candidate_index])
            if len(xy) >= 2:
                add_path(scene, "/frame/candidate", self._ego_to_world3(T, xy, self._overlay_z(self.frame, 0.04)), (255, 220, 0), thickness=0.05)

    def grid_clip(self, xy: np.ndarray) -> np.ndarray:
        """The prefix of a path inside the grid."""
        inside = self.grid.contains(xy)
        return xy[: int(np.argmin(inside))] if not inside.all() else xy

    def label_candidate(self, bad: bool) -> str:
        """Label the shown candidate and move to the next; bad ones (and good ones) go to the store."""
        with self._lock:
            if self.candidate_index >= len(self.candidates):
                return self._say("no candidate to label; press 'generate candidates'")
            append_trajectory(self.store, self.sequence, self.frame, self.expert_ego(self.frame), self.candidates[self.candidate_index],
                              bad=bad, annotator=self.annotator, method="paper", pose_xyyaw=self._pose_xyyaw(self.frame))  # fmt: skip
            self.candidate_index += 1
            self.show_frame(self.frame)
            left = len(self.candidates) - self.candidate_index
            return self._say(f"labelled {'bad' if bad else 'good'}; {left} candidates left")

    # ----------------------------------------------------------------------------------- loop

    def retrain(self) -> str:
        """Run the retrain function on the store; new layers it returns are added on top and shown."""
        if self._retrain is None:
            return self._say("no retrain function was given to the inspector")
        self.progress.visible = True
        self._say(f"retraining on {len(self.store)} annotated samples …")
        t0 = time.perf_counter()
        new_layers = self._retrain(self.store) or {}
        with self._lock:
            for name, provider in new_layers.items():
                layer = _replace_visible(_as_layer(provider), True)
                self.layers[name] = layer
                if name not in self.layer_boxes:
                    with self._layers_folder:
                        self._add_layer_gui(name, True)
                else:
                    # viser's handle declares ``value`` both as a property with a setter and as a props field;
                    # mypy reads the setter as missing. Assigning is viser's documented way to tick a box.
                    self.layer_boxes[name].value = True  # type: ignore[misc]
            self.show_frame(self.frame)
        return self._say(f"retrained in {time.perf_counter() - t0:.0f} s; showing {', '.join(new_layers) or 'the same layers'}")

    def _default_retrain(self) -> Callable | None:
        """Fine-tune the shipped reward on the encoder's features (or, without weights, train one on the true BEV).

        Built on the first press (importing the training code pulls in torch), then kept.
        """
        lm, made = self.learned, {}
        if self.gt is None and lm is None:
            return None  # without ground truth the windows need the encoder's features as inputs
        legend = colorbar_html("viridis", 0, 1, "retrained reward, a.u. (higher = preferred), min–max of each frame", ends=("low", "high"),
                               note="fine-tuned from the shipped reward on the store's labels; grey: outside the FOV" if lm is not None
                               else "trained on the ground-truth BEV and the store's labels; grey: outside the FOV")  # fmt: skip

        def retrain(store) -> dict:
            from creste_lab.viz.loop import make_retrain

            if "fn" not in made:
                if lm is None:
                    made["fn"] = make_retrain(self.root, self.sequence, preset=self.tree)
                else:
                    made["fn"] = make_retrain(self.root, self.sequence, preset=self.tree, init=lm.reward_model,
                                              features=lambda w: lm.maps(int(w.frame)).reward_input,
                                              frame_features=lambda f: lm.maps(f).reward_input)  # fmt: skip
            ready = None if lm is None else lm.cached
            return {name: BevLayer(p, legend, True, ready) for name, p in made["fn"](store).items()}

        return retrain

    @property
    def port(self) -> int:
        """The port the server listens on (127.0.0.1)."""
        return self.server.get_port()

    def stop(self) -> None:
        """Stop the server and the layer worker."""
        with self._lock:  # a layer computation finishing now finds the flag and draws nothing
            self._stopped = True
        self._pool.shutdown(wait=False, cancel_futures=True)
        self.server.stop()


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name)


def _as_layer(layer: BevProvider | BevLayer) -> BevLayer:
    return layer if isinstance(layer, BevLayer) else BevLayer(layer)


def _replace_visible(layer: BevLayer, visible: bool) -> BevLayer:
    import dataclasses

    return dataclasses.replace(layer, visible=visible)


def _counterfactual_config():
    from creste_lab.reward.config import CounterfactualConfig

    return CounterfactualConfig()
