"""Animations: each writes a GIF with the expected frames, rejects bad input by name; the CLI; the viser replay."""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import numpy as np
import pytest
import torch
from PIL import Image

from creste_lab.eval.mission import Intervention, Mission, MissionLog
from creste_lab.eval.replay import save_replay
from creste_lab.geo import GeoFrame
from creste_lab.geometry import BevGrid, RasterGrid
from creste_lab.reward.config import IrlConfig
from creste_lab.sim.scene import AreaStyle, Terrain, World
from creste_lab.viz import animate as va

IRL = IrlConfig(vi_iters=10, horizon=5)
GRID = BevGrid(rows=8, cols=12, resolution_m=0.5, x_max_m=4.0, y_max_m=3.0)


def _frames(path) -> int:
    with Image.open(path) as im:
        assert im.format == "GIF"
        return im.n_frames


def _reward() -> torch.Tensor:
    r = -torch.ones(8, 12)
    r[:, 5:7] = -0.2  # a cheap lane up the middle
    return r


def tiny_log(T: int = 12) -> MissionLog:
    """A hand-made log: 12 ticks east along y = 5, an intervention at tick 5 (robot) and 9 (traffic)."""
    route = np.array([[1.0, 5.0], [19.0, 5.0]])
    mission = Mission("tiny_0", route, np.array([[10.0, 5.0], [19.0, 5.0]]), np.array([1.0, 5.0, 0.0]))
    x = 1.0 + 0.5 * np.arange(T)
    pose = np.c_[x, np.full(T, 5.0), np.zeros(T)]
    ivs = (Intervention(0.6, 5, "lethal", "POLE", (3.5, 5.0), (4.0, 5.0), 3.0),
           Intervention(1.0, 9, "no_progress", "agent", (5.5, 5.0), (6.0, 5.0), 5.0, "traffic"))  # fmt: skip
    arc = np.full(T, 15, np.int16)
    arc[-1] = -1
    return MissionLog(
        mission=mission, method="oracle", world_name="tiny", t_s=np.arange(T) * 0.1, pose=pose,
        gps_xy_m=pose[:, :2].copy(), v_mps=np.full(T, 1.0), omega_rps=np.zeros(T), mode=np.zeros(T, np.int8),
        arc_index=arc, curvature_m_inv=np.full(T, 0.2), subgoal_index=np.zeros(T, np.int32), progress_m=x - 1.0,
        eval_stations_m=np.array([18.0]), eval_xy_m=route[1:], reached_t_s=np.array([np.nan]),
        reached_by_reset=np.zeros(1, bool), interventions=ivs, distance_m=5.5, duration_s=1.2, success=False,
    )  # fmt: skip


def tiny_world() -> World:
    """20 × 10 m at 0.5 m: grass, a sidewalk along y ∈ [4, 6), a lethal pole cell."""
    nx, ny = 40, 20
    t = np.full((ny, nx), int(Terrain.GRASS), np.uint8)
    t[8:12] = int(Terrain.SIDEWALK)
    cost = np.where(t == int(Terrain.SIDEWALK), 1.0, 2.5).astype(np.float32)
    cost[9, 8] = math.inf
    z = np.zeros((ny, nx), np.float32)
    inf = np.full((ny, nx), np.inf, np.float32)
    alb = np.full((ny, nx, 3), 128, np.uint8)
    return World(
        name="tiny", split="train", geo=GeoFrame(32635, 385000.0, 6672000.0), grid=RasterGrid(0.0, 0.0, 0.5, nx, ny),
        terrain=t, instance=np.zeros((ny, nx), np.int32), ground_m=z, height_m=z.copy(), overhang_lo_m=inf,
        overhang_hi_m=inf.copy(), albedo=alb, side_albedo=alb.copy(), cost=cost, style=AreaStyle(), footways=(), roads=(),
    )  # fmt: skip


class TestValueIteration:
    def test_writes_one_frame_per_backup_count(self, tmp_path):
        res = va.animate_value_iteration(_reward(), (7, 6), (1, 6), IRL, tmp_path / "vi.gif", grid=GRID, backups=[1, 2, 5, 10])
        assert res.frames == 4 and _frames(res.path) == 4 and res.path.stat().st_size > 1000
        assert list(tmp_path.iterdir()) == [res.path]  # no temporary file left behind

    def test_default_backups_and_no_grid(self, tmp_path):
        res = va.animate_value_iteration(_reward().numpy(), [7, 6], [1, 6], IRL, tmp_path / "vi.gif")
        assert res.frames == 10 == _frames(res.path)  # geometric counts up to vi_iters = 10: every one of 1…10

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"reward": torch.zeros(2, 8, 12)}, r"reward: expected an \(H, W\) numeric map"),
            ({"reward": torch.full((8, 12), math.nan)}, "NaN or infinite"),
            ({"start": (20, 0)}, r"start: cell \(20, 0\) is outside the 8×12 grid"),
            ({"goal": (1, 2, 3)}, "goal: expected a"),
            ({"backups": [5, 2]}, "backups must be increasing"),
            ({"grid": BevGrid.centred(4, 4, 0.5)}, "does not match grid"),
            ({"out": "vi.png"}, "must end in .gif or .mp4"),
        ],
    )
    def test_exception(self, tmp_path, kwargs, match):
        args = {"reward": _reward(), "start": (7, 6), "goal": (1, 6), "cfg": IRL, "out": tmp_path / "vi.gif", "grid": GRID}
        args.update(kwargs)
        if not str(args["out"]).startswith(str(tmp_path)):
            args["out"] = tmp_path / args["out"]
        with pytest.raises(ValueError, match=match):
            va.animate_value_iteration(**args)
        assert not any(tmp_path.iterdir())

    def test_mp4_without_ffmpeg_is_refused(self, tmp_path, monkeypatch):
        monkeypatch.setattr(va, "ffmpeg_available", lambda: False)
        with pytest.raises(ValueError, match="MP4 needs ffmpeg"):
            va.animate_value_iteration(_reward(), (7, 6), (1, 6), IRL, tmp_path / "vi.mp4", grid=GRID, backups=[1])


class TestRewardTraining:
    def test_writes_one_frame_per_epoch(self, tmp_path):
        rng = np.random.default_rng(0)
        frames = [(e, rng.normal(size=GRID.shape)) for e in range(3)]
        fov = GRID.fov_mask(70.0, 0.0, 10.0)
        res = va.animate_reward_training(frames, GRID, tmp_path / "irl.gif", mask=fov, path_xy_m=np.array([[0.0, 0.0], [2.0, 0.5]]))
        assert res.frames == 3 == _frames(res.path)

    @pytest.mark.parametrize(
        ("frames", "match"),
        [
            ([], "no frames"),
            ([(0, np.zeros(GRID.shape)), (1, np.zeros((4, 4)))], r"frame 1 map \(4, 4\) does not match grid"),
            ([(0, np.full(GRID.shape, np.inf))], r"frame 0 \(epoch 0\) has NaN or infinite"),
            ([np.zeros(GRID.shape)], r"not an \(epoch, reward map\) pair"),
        ],
    )
    def test_exception(self, tmp_path, frames, match):
        with pytest.raises(ValueError, match=match):
            va.animate_reward_training(frames, GRID, tmp_path / "irl.gif")


class TestReplay:
    def test_log_and_saved_replay(self, tmp_path):
        res = va.animate_replay(tiny_log(), tmp_path / "a.gif", max_frames=5)
        assert res.frames == 5 == _frames(res.path)
        save_replay(tiny_log(), tmp_path / "r")
        for path in (tmp_path / "r", tmp_path / "r.npz", tmp_path / "r.json"):
            assert va.animate_replay(path, tmp_path / "b.gif", max_frames=3).frames == 3 == _frames(tmp_path / "b.gif")

    @pytest.mark.parametrize("background", ["terrain", "cost"])
    def test_over_the_world(self, tmp_path, background):
        res = va.animate_replay(tiny_log(), tmp_path / "w.gif", world=tiny_world(), background=background, window_m=10.0)
        assert res.frames == 12 == _frames(res.path)

    def test_exception(self, tmp_path):
        with pytest.raises(ValueError, match="no replay at"):
            va.animate_replay(tmp_path / "missing", tmp_path / "x.gif")
        lg = tiny_log()
        lg.arc_index[0] = 40
        with pytest.raises(ValueError, match="chose arc 40 but the fan has 31 arcs"):
            va.animate_replay(lg, tmp_path / "x.gif")
        with pytest.raises(ValueError, match="background must be"):
            va.animate_replay(tiny_log(), tmp_path / "x.gif", background="cheese")
        assert not any(tmp_path.iterdir())

    def test_chosen_arc_follows_the_curvature(self):
        xy = va.chosen_arc_xy(np.array([1.0, 2.0, math.pi / 2]), 0.0, 3.0)
        np.testing.assert_allclose(xy[-1], [1.0, 5.0], atol=1e-12)  # straight ahead, heading north
        xy = va.chosen_arc_xy(np.zeros(3), 1.0, math.pi / 2)
        np.testing.assert_allclose(xy[-1], [1.0, 1.0], atol=1e-9)  # a left quarter circle of radius 1


class TestCli:
    def test_vi_irl_replay_write_files(self, tmp_path, capsys):
        from creste_lab.cli import main

        out = tmp_path / "anim"
        main(["animate", "vi", "--out", str(out), "--frames", "4"])
        main(["animate", "irl", "--out", str(out), "--epochs", "1", "--windows", "2"])
        save_replay(tiny_log(), tmp_path / "r")
        main(["animate", "replay", str(tmp_path / "r.npz"), "--out", str(out), "--max-frames", "6"])
        printed = capsys.readouterr().out
        assert _frames(out / "vi.gif") == 4 and _frames(out / "irl.gif") == 2 and _frames(out / "replay_r.gif") == 6
        assert "(4 frames)" in printed and "(2 frames)" in printed and "(6 frames) (no map)" in printed

    def test_bad_replay_path_fails_with_one_line(self, tmp_path, capsys):
        from creste_lab.cli import main

        out = tmp_path / "anim"
        with pytest.raises(SystemExit) as e:
            main(["animate", "replay", str(tmp_path / "nope"), "--out", str(out)])
        assert e.value.code == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("creste-lab animate replay: error: no replay at")
        assert not out.exists()  # the output folder it would have created is not left behind

    def test_never_writes_into_the_sample(self, capsys):
        from creste_lab.cli import main
        from creste_lab.data.samples import sample_root

        out = sample_root() / "animations"
        with pytest.raises(SystemExit) as e:
            main(["animate", "vi", "--out", str(out)])
        assert e.value.code == 1 and "refusing to write animations into the bundled sample" in capsys.readouterr().err
        assert not out.exists()

    def test_unknown_animation(self, capsys):
        from creste_lab.cli import main

        with pytest.raises(SystemExit) as e:
            main(["animate", "nothing"])
        assert e.value.code == 2 and "animate needs one of vi, irl, replay" in capsys.readouterr().err


def test_viser_replay_slider_moves_the_robot(tmp_path):
    from creste_lab.viz.replay_view import show_replay
    from creste_lab.viz.scene import make_server

    save_replay(tiny_log(), tmp_path / "r")
    server = make_server()
    try:
        assert server.get_host() == "127.0.0.1"
        view = show_replay(server, tmp_path / "r", world=tiny_world())
        lg = view.log
        np.testing.assert_allclose(view.robot.position, [*lg.pose[0, :2], 0.05])
        assert not any(h.visible for h in view.interventions)
        view.slider.value = 8  # as a client would
        assert view.tick == 8
        np.testing.assert_allclose(view.robot.position, [*lg.pose[8, :2], 0.05])
        assert [h.visible for h in view.interventions] == [True, False]  # tick 5 reached, tick 9 not yet
        assert view._chosen is not None and "interventions 1/2" in view.info.content
        view.set_tick(11)  # the last tick chose no arc
        assert int(view.slider.value) == 11 and view._chosen is None and all(h.visible for h in view.interventions)
        assert len(server.scene.as_html()) > 10_000
    finally:
        server.stop()
