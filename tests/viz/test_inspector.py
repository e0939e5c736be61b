"""The inspector: drawing counterfactuals end to end, through Python, the websocket protocol and a real browser."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from creste_lab.data.samples import sample_root
from creste_lab.reward.annotations import BAD, GOOD, AnnotationStore
from creste_lab.viz.drawing import (
    CounterfactualDraft,
    DrawingError,
    ray_ground,
    save_drawn_counterfactual,
    smooth_through,
)
from creste_lab.viz.inspector import Inspector

FRAME = 30


@pytest.fixture()
def inspector(tmp_path):
    ins = Inspector(sample_root(), store_root=tmp_path / "store", port=0)
    ins.show_frame(FRAME)
    yield ins
    ins.stop()


def _ray_to(ins: Inspector, xy_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = ins.T_world_lidar(ins.frame)
    w = T[:2, 3] + xy_ego[0] * T[:2, 0] + xy_ego[1] * T[:2, 1]
    z = ins._ground_z(ins.frame)
    o = np.r_[T[:2, 3] - 4.0 * T[:2, 0], z + 6.0]
    d = np.r_[w, z] - o
    return o, d / np.linalg.norm(d)


def _screen_ray(ins: Inspector, u: float, v: float, width: int = 800, height: int = 600) -> tuple[np.ndarray, np.ndarray]:
    """The ray through screen point (u, v) in [0, 1]² (v down) of a pinhole at the inspector's default view."""
    cam = ins.server.initial_camera
    pos, at = np.asarray(cam.position, float), np.asarray(cam.look_at, float)
    fwd = (at - pos) / np.linalg.norm(at - pos)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    t = np.tan(cam.fov / 2)
    d = fwd + (2 * u - 1) * t * width / height * right - (2 * v - 1) * t * up
    return pos, d / np.linalg.norm(d)


class TestDrawingGeometry:
    def test_ray_ground_known_values(self):
        assert ray_ground(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, -1.0]), 1.0).tolist() == [1.0, 2.0, 1.0]
        assert ray_ground(np.zeros(3) + [0, 0, 1], np.array([1.0, 0.0, 0.0])) is None  # parallel
        assert ray_ground(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])) is None  # away from the ground

    def test_smooth_path_passes_through_the_clicks(self):
        pts = np.array([[0.0, 0.0], [2.0, 1.0], [4.0, -1.0], [6.0, 0.0]])
        p = smooth_through(pts, 0.1)
        assert np.allclose(p[0], pts[0]) and np.allclose(p[-1], pts[-1])
        for q in pts[1:-1]:
            assert np.linalg.norm(p - q, axis=1).min() < 0.06
        steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
        assert steps.max() < 0.11

    def test_turning_back_is_fine(self):
        p = smooth_through(np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 2.0], [0.5, 2.0]]), 0.2)
        assert np.all(np.isfinite(p)) and p[:, 0].max() > 3.0

    def test_draft_refuses_bad_input(self):
        from creste_lab.config import get_preset

        d = CounterfactualDraft(get_preset("lab").bev.grid, np.array([8.0, 0.0]))
        with pytest.raises(DrawingError, match="off the map"):
            d.add_click(np.array([30.0, 0.0]))
        with pytest.raises(DrawingError, match="at least one point"):
            d.finish()
        d.add_click(np.array([4.0, 2.0]))
        path = d.finish()
        assert np.allclose(path[0], 0.0) and np.allclose(path[-1], [8.0, 0.0])


def test_python_flow_saves_to_the_store(inspector):
    ins = inspector
    for xy in ([2.5, 1.0], [5.0, 2.0], [7.0, 1.0]):
        assert "waypoint" in ins.click(*_ray_to(ins, np.array(xy)))
    assert "refused" in ins.click(*_ray_to(ins, np.array([40.0, 0.0])))
    assert len(ins.draft.waypoints) == 3
    assert "saved" in ins.save_drawing()
    ann = ins.store.load("0", FRAME)
    drawn = ann.trajectories[1]
    assert ann.labels.tolist() == [GOOD, BAD] and ann.annotator.startswith("human")
    assert drawn.ndim == 2 and drawn.shape[1] == 2 and len(drawn) > 10
    assert np.allclose(drawn[0], 0.0)  # starts at the robot
    assert np.allclose(drawn[-1], ann.trajectories[0][-1])  # ends at the expert's goal
    assert ins.grid.contains(drawn).all()
    # A second save of the same frame appends, the first survives.
    ins.click(*_ray_to(ins, np.array([4.0, -2.0])))
    ins.save_drawing()
    again = ins.store.load("0", FRAME)
    assert len(again.trajectories) == 3 and np.array_equal(again.trajectories[1], drawn)


def test_one_point_path_is_refused_and_nothing_saved(inspector):
    msg = inspector.save_drawing()
    assert msg.startswith("not saved") and ("0", FRAME) not in inspector.store


def test_candidates_labelled_one_by_one(inspector):
    assert "candidates" in inspector.generate_candidates()
    inspector.label_candidate(True)
    inspector.label_candidate(False)
    ann = inspector.store.load("0", FRAME)
    assert ann.labels.tolist() == [GOOD, BAD, GOOD]
    assert np.allclose(ann.trajectories[1][0], ann.trajectories[0][0])


def test_retrain_button_adds_layers(tmp_path):
    calls = []

    def retrain(store):
        calls.append(len(store))
        return {"reward": lambda f: (np.zeros((128, 128, 3), np.uint8), ins.grid)}

    ins = Inspector(sample_root(), store_root=tmp_path, retrain=retrain)
    try:
        assert "retrained" in ins.retrain()
        assert calls == [0] and "reward" in ins.layer_boxes and ins.layer_boxes["reward"].value
    finally:
        ins.stop()


def test_store_survives_a_crash_mid_save(tmp_path, monkeypatch):
    store = AnnotationStore(tmp_path)
    expert = np.c_[np.linspace(0, 5, 20), np.zeros(20)]
    save_drawn_counterfactual(store, "s", 1, expert, np.c_[np.linspace(0, 5, 10), np.linspace(0, 1, 10)])
    before = store.path("s", 1).read_bytes()
    import creste_lab.data.atomic as atomic

    def boom(*a, **k):
        raise KeyboardInterrupt("power cut")

    monkeypatch.setattr(atomic.os, "replace", boom)
    with pytest.raises(KeyboardInterrupt):
        save_drawn_counterfactual(store, "s", 1, expert, np.c_[np.linspace(0, 5, 10), -np.linspace(0, 1, 10)])
    assert store.path("s", 1).read_bytes() == before
    assert [p.name for p in tmp_path.rglob("*") if p.is_file()] == [store.path("s", 1).name]


def test_websocket_click_flow(inspector):
    """The same flow through viser's wire protocol, as a browser would speak it (no browser), in the default view:
    draw mode is on, the camera starts behind the robot, and the first click on the ground counts."""
    import msgspec
    import viser
    import websockets

    ins = inspector
    ins.show_frame(FRAME)
    cam0 = ins.server.initial_camera

    async def run():
        async with websockets.connect(f"ws://127.0.0.1:{ins.port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None) as ws:
            cam = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": tuple(map(float, cam0.position)),
                   "fov": float(cam0.fov), "near": 0.01, "far": 1000.0, "image_height": 600, "image_width": 800,
                   "look_at": tuple(map(float, cam0.look_at)), "up_direction": (0.0, 0.0, 1.0)}  # fmt: skip
            await ws.send(msgspec.msgpack.encode(cam))

            async def until(cond, timeout_s: float = 20.0) -> None:
                deadline = time.time() + timeout_s
                while not cond() and time.time() < deadline:
                    try:
                        await asyncio.wait_for(ws.recv(), 0.2)
                    except asyncio.TimeoutError:
                        pass

            for k, (u, v) in enumerate(((0.5, 0.64), (0.45, 0.55))):  # the lower middle of the screen: the ground ahead
                o, d = _screen_ray(ins, u, v)
                msg = {"type": "ScenePointerMessage", "event_type": "click", "ray_origin": tuple(map(float, o)), "ray_direction": tuple(map(float, d)),
                       "screen_pos": ((u, v),), "modifier": None}  # fmt: skip
                await ws.send(msgspec.msgpack.encode(msg))
                await until(lambda: len(ins.draft.waypoints) > k)  # one click at a time (callbacks run on a thread pool)
            await until(lambda: bool(ins.server.get_clients()))
            assert len(ins.draft.waypoints) == 2, ins.messages[-4:]
            assert "saved" in ins.save_drawing()
            # The camera follows the frame slider: the connected client's camera moves behind the robot of the new frame.
            (client,) = ins.server.get_clients().values()
            ins.show_frame(FRAME + 10)
            pos, at = ins.camera_pose(FRAME + 10)
            assert np.allclose(client.camera.position, pos) and np.allclose(client.camera.look_at, at)
            assert np.allclose(ins.server.initial_camera.position, pos)

    asyncio.run(run())
    assert ins.draw_mode.value  # nothing ticked by hand
    drawn = ins.store.load("0", FRAME).trajectories[1]
    assert np.allclose(drawn[0], 0.0) and ins.grid.contains(drawn).all()
    assert drawn[:, 0].max() > 2.0  # the clicks landed ahead of the robot


@pytest.fixture(scope="class")
def default_view(tmp_path_factory):
    """The inspector as ``creste-lab view`` opens it, computing layers in the foreground (deterministic tests)."""
    ins = Inspector(sample_root(), store_root=tmp_path_factory.mktemp("store"), background=False)
    yield ins
    ins.stop()


class TestDefaultView:
    """``creste-lab view`` with no arguments: learned layers, the camera behind the robot, clicks that count."""

    def test_layers_from_the_shipped_weights(self, default_view):
        ins = default_view
        from creste_lab.viz.layers import LEARNED_LAYER_NAMES

        assert ins.learned is not None and ins.learned_note == ""
        assert list(ins.layers) == ["terrain (ground truth)", *LEARNED_LAYER_NAMES]
        assert [n for n, b in ins.layer_boxes.items() if b.value] == ["reward"]
        assert list(ins.drawn_layers) == ["reward"]  # drawn at once (background=False)
        f = ins.frame
        for name, layer in ins.layers.items():
            rgb, grid = layer(f)
            assert rgb.shape[:2] == grid.shape and rgb.shape[2] in (3, 4) and rgb.dtype == np.uint8 and rgb[..., :3].std() > 5, name
        assert ins.layers["reward"](f)[0][..., 3][~ins.learned.reward_fov].max() == 0  # transparent outside the FOV
        m = ins.learned.maps(f)
        assert m.reward.shape == m.cost.shape == ins.learned.reward_grid.shape
        assert 0 <= m.cost.min() and m.cost.max() <= 1 and 0 <= m.dynamic_prob.min() and m.dynamic_prob.max() <= 1
        assert np.isfinite(m.reward).all() and m.reward_input.shape[-2:] == m.reward.shape

    def test_distinct_heights_below_the_paths(self, default_view):
        ins = default_view
        h = [ins.layer_height_m(n) for n in ins.layers]
        assert len(set(h)) == len(h) and h == sorted(h) and min(np.diff(h)) >= 0.01
        assert ins._overlay_z(ins.frame) - ins._ground_z(ins.frame) > max(h)
        for name in ins.layers:
            ins.layer_boxes[name].value = True
        try:
            assert set(ins.drawn_layers) == set(ins.layers)
            z = [float(ins.drawn_layers[n].position[2]) - ins._ground_z(ins.frame) for n in ins.layers]
            assert np.allclose(z, h, atol=1e-4)
        finally:
            for name, box in ins.layer_boxes.items():
                box.value = name == "reward"

    def test_every_layer_has_a_legend(self, default_view):
        ins = default_view
        for name in ins.layers:
            ins.layer_boxes[name].value = True
        try:
            html = {n: ins.layer_legends[n].content for n in ins.layers}
            assert all(ins.layer_legends[n].visible for n in ins.layers)
            assert "grass" in html["terrain (ground truth)"] and "sidewalk" in html["terrain (ground truth)"]
            for name in ("predicted elevation", "dynamic probability", "cost", "reward"):
                assert "linear-gradient" in html[name], name
            assert " m" in html["predicted elevation"] and "P(dynamic" in html["dynamic probability"]
            assert "principal components" in html["encoder features (PCA)"]
        finally:
            for name, box in ins.layer_boxes.items():
                box.value = name == "reward"
        assert not ins.layer_legends["cost"].visible and ins.layer_legends["reward"].visible

    def test_camera_starts_behind_the_robot_and_follows_the_slider(self, default_view):
        ins = default_view
        for f in (ins.frames[0], FRAME):
            ins.show_frame(f)
            T = ins.T_world_lidar(f)
            cam = ins.server.initial_camera
            rel = np.asarray(cam.position) - T[:3, 3]
            ahead = np.asarray(cam.look_at) - T[:3, 3]
            assert np.linalg.norm(rel) < 10 and rel[:2] @ T[:2, 0] < -4 and rel[2] > 5  # behind and above
            assert 5 < ahead[:2] @ T[:2, 0] < 7 and abs(cam.look_at[2] - ins._ground_z(f)) < 1e-6  # the ground 6 m ahead

    def test_first_click_in_the_default_view_adds_a_waypoint(self, default_view):
        ins = default_view
        ins.show_frame(ins.frames[0])
        ins.draft.clear()
        assert ins.draw_mode.value
        msg = ins.click(*_screen_ray(ins, 0.5, 0.6))
        assert msg.startswith("waypoint 1"), msg
        xy = ins.draft.waypoints[0]
        assert 1 < xy[0] < 8 and abs(xy[1]) < 1  # on the ground ahead of the robot
        ins.draft.clear()

    def test_the_frame_cache_makes_a_second_look_free(self, default_view):
        ins = default_view
        f = FRAME + 3
        assert not ins.learned.cached(f)
        a = ins.layers["encoder features (PCA)"](f)[0]
        assert ins.learned.cached(f)
        t0 = time.perf_counter()
        b = ins.layers["encoder features (PCA)"](f)[0]
        assert np.array_equal(a, b) and time.perf_counter() - t0 < 0.5

    @pytest.mark.slow
    def test_default_retrain_fine_tunes_the_shipped_reward(self, default_view):
        ins = default_view
        import torch

        assert ins.retrain_button.visible
        ins.show_frame(FRAME)
        ins.draft.clear()
        for u, v in ((0.44, 0.62), (0.4, 0.54)):
            assert ins.click(*_screen_ray(ins, u, v)).startswith("waypoint")
        assert "saved" in ins.save_drawing()
        assert "retrained" in ins.retrain()
        layer = ins.layers["reward (retrained)"]
        assert list(ins.layers)[-1] == "reward (retrained)" and ins.layer_boxes["reward (retrained)"].value
        assert "reward (retrained)" in ins.drawn_layers and "linear-gradient" in ins.layer_legends["reward (retrained)"].content
        shipped = ins.learned.reward_model()
        tuned = layer.provider.model
        assert any(not torch.equal(a, b) for a, b in zip(shipped.state_dict().values(), tuned.state_dict().values()))
        rgb, grid = layer(FRAME)
        assert grid.shape == ins.learned.reward_grid.shape and rgb.std() > 0


def test_background_layers_do_not_hold_up_opening(tmp_path):
    """The viewer opens before the learned layers are computed; they are drawn when the worker is done."""
    ins = Inspector(sample_root(), store_root=tmp_path)
    try:
        assert ins.wait_layers(180), ins.messages[-4:]
        assert "reward" in ins.drawn_layers and ins.learned.cached(ins.frame)
        assert any("ready" in m for m in ins.messages)
    finally:
        ins.stop()


def test_a_failing_background_layer_is_reported_not_fatal(tmp_path):
    from creste_lab.viz.layers import BevLayer

    def broken(frame):
        raise RuntimeError("no such model")

    ins = Inspector(sample_root(), store_root=tmp_path, layers={"broken": BevLayer(broken, visible=True, ready=lambda f: False)})
    try:
        assert ins.learned is None and list(ins.layers) == ["terrain (ground truth)", "broken"]
        assert ins.wait_layers(60)
        assert ins.layers_note.visible and "no such model" in ins.layers_note.content
        ins.show_frame(FRAME)  # the viewer still works
        assert "waypoint" in ins.click(*_ray_to(ins, np.array([3.0, 0.0])))
    finally:
        ins.stop()


def test_missing_weights_fall_back_to_the_terrain(tmp_path):
    ins = Inspector(sample_root(), store_root=tmp_path / "store", encoder_dir=tmp_path / "no_encoder")
    try:
        assert ins.learned is None and list(ins.layers) == ["terrain (ground truth)"]
        assert "unavailable" in ins.learned_note and ins.layers_note.visible and "unavailable" in ins.layers_note.content
        assert ins.layer_boxes["terrain (ground truth)"].value and "terrain (ground truth)" in ins.drawn_layers
        assert ins.retrain_button.visible  # without weights the default retrain trains on the ground-truth BEV
    finally:
        ins.stop()


def _browser_tools() -> tuple[str | None, Path | None]:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    node = shutil.which("node")
    pw = Path(os.environ.get("CRESTE_LAB_PLAYWRIGHT_DIR", Path(__file__).resolve().parents[2] / ".ci" / "node"))
    return (chromium if node else None), (pw if (pw / "node_modules" / "playwright-core").is_dir() else None)


def _png(path: Path) -> np.ndarray:
    import matplotlib.image

    return (matplotlib.image.imread(str(path))[..., :3] * 255).astype(np.int16)


@pytest.mark.slow
@pytest.mark.browser
def test_real_browser_default_view(tmp_path):
    """Headless Chromium opens the inspector exactly as ``creste-lab view`` does (nothing set by hand): the first
    click on the ground adds a waypoint, more clicks and "save" store a counterfactual, and the reward layer is
    on screen (the ground ahead of the robot changes when its checkbox is unticked)."""
    chromium, pw = _browser_tools()
    if chromium is None or pw is None:
        if os.environ.get("CI"):
            pytest.fail("CI must provide chromium, node and playwright-core (.ci/run installs them)")
        pytest.skip("chromium/node/playwright-core not installed (.ci/run installs them)")
    ins = Inspector(sample_root(), store_root=tmp_path / "store")
    frame = ins.frame
    try:
        assert ins.wait_layers(180), ins.messages[-4:]  # the browser then sees the reward layer from its first frame
        out_dir = Path(os.environ.get("CRESTE_LAB_ARTEFACTS", tmp_path))
        out_dir.mkdir(parents=True, exist_ok=True)
        shots = [out_dir / f"inspector_browser_{k}.png" for k in ("layer_on", "layer_off", "drawn")]
        script = Path(__file__).with_name("browser_draw.js")
        out = subprocess.run(["node", str(script), f"http://127.0.0.1:{ins.port}", *map(str, shots), chromium, "reward"],
                             capture_output=True, text=True, timeout=240, env={**os.environ, "NODE_PATH": str(pw / "node_modules")})  # fmt: skip
        assert out.returncode == 0, out.stdout + out.stderr + "\n".join(ins.messages[-8:])
        report = json.loads(out.stdout.strip().splitlines()[-1])
        deadline = time.time() + 30
        while ("0", frame) not in ins.store and time.time() < deadline:
            time.sleep(0.2)
        # The first click counted (no draw mode ticked, no camera set by hand) and the saved path is on the map.
        first = next((m for m in ins.messages if m.startswith("waypoint") or m.startswith("refused") or "does not hit" in m), None)
        assert first is not None and first.startswith("waypoint 1 "), ins.messages[-12:]
        assert ("0", frame) in ins.store, "\n".join(ins.messages[-8:])
        ann = ins.store.load("0", frame)
        drawn = ann.trajectories[-1]
        assert ann.labels[-1] == BAD and drawn.shape[1] == 2 and len(drawn) >= 2
        assert np.allclose(drawn[0], 0.0) and ins.grid.contains(drawn).all()
        assert report["clicks"] >= 4
        # Not blank: a rendered scene has many colours and real contrast.
        on, off, done = (_png(p) for p in shots)
        assert on.shape[0] > 400 and on.std() > 20 and len(np.unique(on.reshape(-1, 3), axis=0)) > 500
        # The reward layer is visible: unticking it changes the ground ahead of the robot (lower middle of the view).
        h, w = on.shape[:2]
        region = (slice(int(0.45 * h), int(0.95 * h)), slice(int(0.2 * w), int(0.65 * w)))
        changed = (np.abs(on[region] - off[region]).sum(-1) > 60).mean()
        assert changed > 0.05, f"only {changed:.1%} of the ground region changed when the reward layer was unticked"
        assert done.std() > 20
    finally:
        ins.stop()


def test_matplotlib_drawing_widget_headless():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from creste_lab.config import get_preset
    from creste_lab.viz.mpl import plot_bev_terrain
    from creste_lab.viz.widgets import BevDrawing

    grid = get_preset("lab").bev.grid
    fig, ax = plt.subplots()
    plot_bev_terrain(ax, np.ones(grid.shape, np.uint8), grid)
    w = BevDrawing(ax, CounterfactualDraft(grid, np.array([9.0, 0.0])))
    assert w.click(-1.5, 3.0) == "1 waypoints"  # 3 m ahead, 1.5 m to the left
    assert np.allclose(w.draft.waypoints[0], [3.0, 1.5])
    assert w.click(0.0, 50.0).startswith("refused")
    x, y = w._line.get_data()
    assert len(x) > 5 and np.isclose(y[-1], 9.0)
    # A real matplotlib button event reaches the same handler.
    from matplotlib.backend_bases import MouseEvent

    px, py = ax.transData.transform((1.0, 5.0))
    fig.canvas.callbacks.process("button_press_event", MouseEvent("button_press_event", fig.canvas, px, py, button=1))
    assert len(w.draft.waypoints) == 2 and np.allclose(w.draft.waypoints[1], [5.0, -1.0], atol=0.05)
    plt.close(fig)


def test_retrain_from_the_ui_with_a_drawn_counterfactual(tmp_path):
    """Look, draw, retrain, look again: the retrain button trains on the store and shows a reward layer."""
    from creste_lab.viz.loop import make_retrain, sequence_demo_set

    demos = sequence_demo_set(sample_root(), "0", every=10)
    assert [w.frame for w in demos.windows][:3] == [0, 10, 20] and demos.key(1) == ("0", 10)
    ins = Inspector(sample_root(), store_root=tmp_path, retrain=make_retrain(sample_root(), "0", epochs=1, every=10))
    try:
        ins.show_frame(10)
        ins.click(*_ray_to(ins, np.array([3.0, 2.0])))
        assert "saved" in ins.save_drawing()
        assert "retrained" in ins.retrain()
        rgb, grid = ins.layers["reward (retrained)"](10)
        assert rgb.shape == grid.shape + (3,) and rgb.dtype == np.uint8 and rgb.std() > 0
        assert ins.layer_boxes["reward (retrained)"].value
    finally:
        ins.stop()
