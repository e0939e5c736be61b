"""The deployed chain: equal to the library's step-by-step outputs, bags, contracts, bad input, outputs."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math

import numpy as np
import pytest
import torch

from creste_lab.data.coda import CodaDataset
from creste_lab.data.npz import load_npz
from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
from creste_lab.encoder.export import load_exported
from creste_lab.encoder.model import feature_p2p
from creste_lab.encoder.targets import sparse_depth_image
from creste_lab.eval.closed_loop import warp_cost_map
from creste_lab.planning.memory import CostMapMemory
from creste_lab.planning.navigator import plan_step, reward_to_cost
from creste_lab.reward.bev_inputs import reward_input_from_bev
from creste_lab.reward.config import reward_grid
from creste_lab.reward.train import load_checkpoint
from creste_lab.runtime import (
    ContractError,
    CrestePipeline,
    PathGuidance,
    RuntimeConfig,
    Skipped,
    coda_frames,
    run_stream,
)
from creste_lab.runtime.bag import BagError, bag_frames, write_bag
from creste_lab.runtime.contract import check_frame
from creste_lab.runtime.pipeline import frame_pose
from creste_lab.types import Calibration, SensorFrame

FRAMES = [0, 1, 2, 3]


@pytest.fixture(scope="module")
def frames():
    return [f for f in coda_frames(sample_root(), frames=FRAMES)]


@pytest.fixture(scope="module")
def pipe(exports):
    # fp32 eager, not the "auto" default: compared with the library's fp32 functions to 1e-5.
    return CrestePipeline.from_exports(*exports, config=RuntimeConfig(precision="fp32"))


def _outputs(out_dir, seq=SAMPLE_SEQUENCE):
    return {int(p.stem): load_npz(p) for p in sorted((out_dir / "frames" / seq).glob("*.npz"))}


def test_runner_equals_library_step_by_step(exports, pipe, frames, tmp_path):
    """Runner cost maps equal the library functions called one by one (fp32, 1e-5), and the same arcs."""
    enc, contract = load_exported(exports[0])
    rew = load_checkpoint(exports[1])
    spec = reward_grid(pipe.pipeline.bev)
    traj = CodaDataset(sample_root()).poses(SAMPLE_SEQUENCE)
    guide = PathGuidance(traj.xyz_m[:, :2])
    rep = run_stream(iter(frames), pipe, tmp_path, guidance=guide, progress=False)
    assert rep.processed == len(FRAMES) and not rep.skipped
    outs = _outputs(tmp_path)
    prev, rotating = None, False
    memory = (CostMapMemory(pipe.config.memory_blend, near_m=pipe.pipeline.lidar_ground_near_m,
                            near_weight=pipe.config.memory_near_weight)
              if pipe.config.memory_blend is not None else None)  # fmt: skip
    for fr in frames:
        rgb = torch.from_numpy(fr.image_rgb).permute(2, 0, 1)[None].float() / 255.0
        depth = torch.from_numpy(sparse_depth_image(fr))[None, None]
        p2p = torch.from_numpy(feature_p2p(fr.calib, contract["p2p"]["feature_downsample"])).float()[None]
        with torch.no_grad():
            y = enc(rgb, depth, p2p).y_bev
            r = rew(reward_input_from_bev(y, spec)).reshape(spec.grid.shape).numpy()
        cost = reward_to_cost(r, spec.fov_mask())
        cm = pipe.cost(r, fr)
        if memory is not None:  # the runner plans on the map fused with the earlier frames'
            cm = memory.update(cm, frame_pose(fr.T_world_lidar), known=spec.fov_mask())
            cost = cm.cost
        o = outs[fr.frame]
        assert np.std(cost) > 1e-3  # a non-trivial map is compared
        np.testing.assert_allclose(o["cost"], cost, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(o["reward"], r, rtol=1e-5, atol=1e-6)
        carrot, _ = guide.carrot(fr.T_world_lidar)
        v = 0.0 if prev is None else float(np.linalg.norm(fr.T_world_lidar[:2, 3] - prev.T_world_lidar[:2, 3]) / (fr.timestamp_s - prev.timestamp_s))
        cmd = plan_step(cm, carrot, v, arcs=pipe.arcs, config=pipe.navigator, rotating=rotating)
        rotating = cmd.mode == "rotate"
        assert int(o["arc_index"]) == (-1 if cmd.arc_index is None else cmd.arc_index)
        assert math.isclose(float(o["v_mps"]), cmd.v_mps, abs_tol=1e-12)
        prev = fr
    report = json.loads((tmp_path / "report.json").read_text())
    assert set(report["latency_ms"]) == {"preprocess", "perception", "reward", "cost", "plan", "total"}
    assert report["processed"] == len(FRAMES)


@pytest.mark.parametrize("ros", ["ros2", "ros1"])
def test_bag_replays_through_runner(pipe, frames, tmp_path, ros, monkeypatch):
    """A bag written from the sample replays: same cost maps as the folder, the dropped sweep skipped."""
    monkeypatch.setattr(pipe, "memory", None)  # each frame's own map: the skipped sweep must not change the others
    bag = tmp_path / ("s.bag" if ros == "ros1" else "s_bag")
    write_bag(frames, bag, ros=ros, drop_lidar=[2])
    items = list(bag_frames(bag, sequence=SAMPLE_SEQUENCE))
    kinds = [type(i).__name__ for i in items]
    assert kinds == ["SensorFrame", "SensorFrame", "Skipped", "SensorFrame"]
    assert "dropped LiDAR" in items[2].reason
    rep_bag = run_stream(iter(items), pipe, tmp_path / "bag_out", progress=False)
    rep_dir = run_stream(iter(frames), pipe, tmp_path / "dir_out", progress=False)
    assert rep_bag.processed == 3 and len(rep_bag.skipped) == 1 and rep_dir.processed == 4
    a, b = _outputs(tmp_path / "bag_out"), _outputs(tmp_path / "dir_out")
    assert sorted(a) == [0, 1, 3]
    for k in a:
        np.testing.assert_allclose(a[k]["cost"], b[k]["cost"], rtol=1e-6, atol=1e-6)
    f0 = items[0]
    np.testing.assert_array_equal(f0.points_lidar, frames[0].points_lidar)
    np.testing.assert_allclose(f0.T_world_lidar, frames[0].T_world_lidar, atol=1e-9)
    np.testing.assert_allclose(f0.calib.T_cam_lidar, frames[0].calib.T_cam_lidar, atol=1e-9)


def test_corrupt_and_truncated_bags(frames, tmp_path):
    """Garbage is refused at open; a truncated bag yields what it holds and a Skipped item, never a crash."""
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 40)
    with pytest.raises(BagError, match="cannot open"):
        list(bag_frames(junk))
    with pytest.raises(BagError, match="cannot open"):
        list(bag_frames(tmp_path / "missing.bag"))
    bag = write_bag(frames, tmp_path / "t.bag", ros="ros1")
    data = bag.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    try:
        items = list(bag_frames(cut))
    except BagError as e:  # the index at the end is gone: refused with the reason
        assert "cannot open" in str(e)
    else:
        assert all(isinstance(i, (SensorFrame, Skipped)) for i in items)


def test_runner_never_leaves_partial_files(pipe, frames, tmp_path):
    """A source that dies mid-run: finished frames are complete, no mcap (nor its temp file) is left."""

    def dying():
        yield frames[0]
        yield frames[1]
        raise OSError("disk unplugged")

    with pytest.raises(OSError, match="unplugged"):
        run_stream(dying(), pipe, tmp_path, mcap=True, progress=False)
    names = sorted(p.name for p in tmp_path.rglob("*") if p.is_file())
    assert names == ["000000.npz", "000001.npz"]
    for k, o in _outputs(tmp_path).items():
        assert o["cost"].shape == pipe.spec.grid.shape


def test_mcap_written_and_readable(pipe, frames, tmp_path):
    from mcap.reader import make_reader

    run_stream(iter(frames[:2]), pipe, tmp_path, mcap=True, write_frames=False, progress=False)
    with open(tmp_path / "run.mcap", "rb") as f:
        msgs = [(c.topic, json.loads(m.data)) for _, c, m in make_reader(f).iter_messages()]
    assert [t for t, _ in msgs].count("/creste/command") == 2
    cost = next(m for t, m in msgs if t == "/creste/costmap")
    assert len(cost["cost_u8"]) == cost["rows"] * cost["cols"]


def _with(frame: SensorFrame, **kw) -> SensorFrame:
    return dataclasses.replace(frame, **kw)


def test_contract_refuses_with_the_fix(pipe, frames, tmp_path):
    fr = frames[0]
    c = fr.calib
    # 1. wrong image size (calibration consistent with it)
    small = _with(fr, image_rgb=np.ascontiguousarray(fr.image_rgb[::2, ::2]), calib=c.scaled(0.5))
    with pytest.raises(ContractError, match=r"expects 306×256 px.*resize"):
        check_frame(small, pipe.contract)
    # 2. intrinsics taken at twice the resolution
    K2 = c.K.copy()
    K2[:2] *= 2
    wrong_k = _with(fr, calib=Calibration(K2, c.width_px, c.height_px, c.T_cam_lidar))
    with pytest.raises(ContractError, match=r"2× the model's"):
        check_frame(wrong_k, pipe.contract)
    # 3. a re-mounted LiDAR: refused by default, accepted when allowed
    T = c.T_cam_lidar.copy()
    T[0, 3] += 0.05
    moved = _with(fr, calib=Calibration(c.K, c.width_px, c.height_px, T))
    with pytest.raises(ContractError, match="allow_new_calibration"):
        check_frame(moved, pipe.contract)
    check_frame(moved, pipe.contract, allow_new_calibration=True)
    # 4. LiDAR in millimetres
    mm = _with(fr, points_lidar=fr.points_lidar * np.array([1000, 1000, 1000, 1], np.float32))
    with pytest.raises(ContractError, match="millimetres"):
        check_frame(mm, pipe.contract)
    # The runner skips each bad frame with its reason and keeps going.
    rep = run_stream(iter([small, fr, mm, frames[1]]), pipe, tmp_path, progress=False)
    assert rep.processed == 2 and [s["frame"] for s in rep.skipped] == [0, 0]
    assert "expects 306×256" in rep.skipped[0]["reason"] and "millimetres" in rep.skipped[1]["reason"]


def test_dropped_files_in_a_coda_folder(tmp_path):
    """A CODa folder with a missing sweep and a corrupt image: both Skipped, with the reason."""
    import shutil

    root = tmp_path / "coda"
    shutil.copytree(sample_root(), root, ignore=shutil.ignore_patterns("sim_gt", "creste_labels"))
    ds = CodaDataset(root)
    img, scan = ds._paths(SAMPLE_SEQUENCE, 1)
    scan.unlink()
    img2, _ = ds._paths(SAMPLE_SEQUENCE, 2)
    img2.write_bytes(b"not a jpeg")
    items = list(coda_frames(root, frames=[0, 1, 2, 3]))
    assert [type(i).__name__ for i in items] == ["SensorFrame", "Skipped", "Skipped", "SensorFrame"]
    assert "LiDAR sweep missing" in items[1].reason and "decode" in items[2].reason


def test_bf16_and_channels_last_close_to_fp32(exports, frames):
    """bf16 autocast + channels-last give the fp32 reward to bf16 accuracy."""
    fp32 = CrestePipeline.from_exports(*exports, config=RuntimeConfig(precision="fp32"))
    fast = CrestePipeline.from_exports(*exports, config=RuntimeConfig(precision="bf16", channels_last=True))
    a, b = fp32.step(frames[0]), fast.step(frames[0])
    scale = float(np.abs(a.reward).max())
    assert scale > 0 and float(np.abs(a.reward - b.reward).max()) / scale < 0.1
    assert b.cost_map.cost.min() >= 0 and b.cost_map.cost.max() <= 1


def test_reward_must_read_the_encoder_output(exports):
    from creste_lab.reward.msfcn import MultiScaleFCN

    enc, contract = load_exported(exports[0])
    from creste_lab.config import get_preset

    with pytest.raises(ValueError, match="train the reward on this encoder"):
        CrestePipeline(enc, contract, MultiScaleFCN(17), get_preset("lab"))


def test_path_guidance_carrot_hand_worked():
    g = PathGuidance(np.c_[np.linspace(0, 20, 41), np.zeros(41)])
    T = np.eye(4)
    c, rem = g.carrot(T)
    np.testing.assert_allclose(c, [6.0, 0.0]) and None
    assert rem == pytest.approx(20.0)
    T[:2, :2] = [[0, -1], [1, 0]]  # facing +y (90°): the path ahead is on the robot's right
    c, _ = g.carrot(T)
    np.testing.assert_allclose(c, [0.0, -6.0], atol=1e-12)


def test_warp_cost_map_round_trip():
    """Warping into a pose and back restores every cell that stayed in view."""
    from creste_lab.geometry import BevGrid
    from creste_lab.planning.navigator import CostMap

    g = BevGrid.centred(20, 20, 0.5)
    rng = np.random.default_rng(0)
    cm = CostMap(rng.random(g.shape).astype(np.float32), rng.random(g.shape) > 0.9, g)
    p0, p1 = np.array([3.0, -2.0, 0.4]), np.array([3.0 + 1.0 * math.cos(0.4), -2.0 + 1.0 * math.sin(0.4), 0.4])
    back = warp_cost_map(warp_cost_map(cm, p0, p1), p1, p0)
    seen = back.cost < 1.0
    assert seen.mean() > 0.7
    np.testing.assert_array_equal(back.cost[seen], cm.cost[seen])


def test_sensor_loop_cost_takes_the_lethal_mask_from_shared_obstacles(pipe, monkeypatch):
    """With ``obstacles`` the lethal mask is the shared check's on every tick; the cost stays the chain's."""
    from creste_lab.eval.closed_loop import SensorLoopCost
    from creste_lab.eval.costs import SimFrame
    from creste_lab.planning.navigator import CostMap

    g = pipe.spec.grid
    rng = np.random.default_rng(0)
    chain = CostMap(rng.random(g.shape).astype(np.float32), np.zeros(g.shape, bool), g)
    chain.lethal[0, 0] = True  # the pipeline's own detection: dropped when obstacles are given
    shared_lethal = np.zeros(g.shape, bool)
    shared_lethal[g.shape[0] // 2, :] = True
    calls = []

    def shared(frame):
        calls.append(frame.t_s)
        return CostMap(np.zeros(g.shape, np.float32), shared_lethal, g)

    frames = [SimFrame(0.1 * k, 0.0, 0.0, 0.0) for k in range(3)]  # standing still: the warp is the identity
    monkeypatch.setattr(pipe, "memory", None)  # the chain's own map each time (no map memory)
    for obstacles in (None, shared):
        src = SensorLoopCost(pipe, None, None, period_ticks=5, obstacles=obstacles)
        src.perceive = lambda t_s, pose: chain  # no rendering: the chain's cost map is fixed
        maps = [src(f) for f in frames]
        for cm in maps:
            np.testing.assert_array_equal(cm.cost, chain.cost)
            np.testing.assert_array_equal(cm.lethal, chain.lethal if obstacles is None else shared_lethal)
    assert calls == [f.t_s for f in frames]  # the shared check runs every tick, between perceptions too


def test_sensor_loop_cost_remembers_what_left_the_field_of_view(pipe, monkeypatch):
    """With the chain's map memory (the default) a cell seen ahead stays known after the robot turned away from it;
    without it the same cell reads as unknown (cost 1)."""
    from creste_lab.eval.closed_loop import SensorLoopCost
    from creste_lab.eval.costs import SimFrame
    from creste_lab.planning.memory import CostMapMemory
    from creste_lab.planning.navigator import CostMap

    g = pipe.spec.grid
    chain = CostMap(np.where(pipe.fov, 0.2, 1.0).astype(np.float32), np.zeros(g.shape, bool), g)
    ahead = g.world_to_index(np.array([[3.0, 0.0]]))[0][0]  # 3 m straight ahead at the start: in view
    assert pipe.fov[ahead[0], ahead[1]]
    yaw = math.radians(80)  # turned 80° left on the spot: the cell is now on the right, out of view
    (r, c), = g.world_to_index(np.array([[3.0 * math.cos(-yaw), 3.0 * math.sin(-yaw)]]))[0]
    assert not pipe.fov[r, c]
    for memory, expect in ((CostMapMemory(0.5), 0.2), (None, 1.0)):
        monkeypatch.setattr(pipe, "memory", memory)
        src = SensorLoopCost(pipe, None, None, period_ticks=1)
        src.perceive = lambda t_s, pose: chain
        src(SimFrame(0.0, 0.0, 0.0, 0.0))
        assert src(SimFrame(0.5, 0.0, 0.0, yaw)).cost[r, c] == pytest.approx(expect)


def test_runtime_config_memory_blend_is_checked():
    with pytest.raises(ValueError, match="memory_blend"):
        RuntimeConfig(memory_blend=1.5)
    with pytest.raises(ValueError, match="memory_near_weight"):
        RuntimeConfig(memory_near_weight=0.0)


def test_live_source_matches_the_generator():
    """The live world's frame 0 is the sample's frame 0 (LiDAR bit-exact; image before JPEG close)."""
    from creste_lab.sim.generate import live_frames

    ds = CodaDataset(sample_root())
    meta = ds.meta(SAMPLE_SEQUENCE)
    live = next(itertools.islice(live_frames(meta["area"], seed=0, num_frames=len(ds.frames(SAMPLE_SEQUENCE)), sequence=SAMPLE_SEQUENCE), 1))
    ref = ds.frame(SAMPLE_SEQUENCE, 0)
    np.testing.assert_array_equal(live.points_lidar, ref.points_lidar)
    np.testing.assert_allclose(live.T_world_lidar, ref.T_world_lidar)
    assert np.abs(live.image_rgb.astype(int) - ref.image_rgb).mean() < 3.0


def test_pack_export_halves_the_file_and_loads_the_same_model(exports, frames, tmp_path):
    from creste_lab.runtime.weights import pack_export

    dst = pack_export(exports[0], tmp_path / "fp16")
    a, b = (exports[0] / "model.safetensors").stat().st_size, (dst / "model.safetensors").stat().st_size
    assert b < 0.55 * a
    full = CrestePipeline.from_exports(exports[0], exports[1]).step(frames[0])
    half = CrestePipeline.from_exports(dst, exports[1]).step(frames[0])
    scale = float(np.abs(full.reward).max())
    assert float(np.abs(full.reward - half.reward).max()) <= 0.02 * scale


def test_lab_weights_names_the_missing_part(monkeypatch, tmp_path):
    from creste_lab.runtime import weights

    monkeypatch.setattr(weights, "WEIGHTS_ROOT", tmp_path)
    with pytest.raises(FileNotFoundError, match="train-runtime-weights"):
        weights.lab_weights("reward")
    with pytest.raises(ValueError, match="part must be"):
        weights.lab_weights("decoder")


def test_encoder_windows_are_half_precision_copies_of_the_runtime_reward_input(pipe):
    from creste_lab.reward.demos import sequence_demo_set
    from creste_lab.runtime.weights import encoder_window_features

    d = sequence_demo_set(sample_root(), SAMPLE_SEQUENCE, frames=[0, 10],
                          features=encoder_window_features(pipe, sample_root(), SAMPLE_SEQUENCE))  # fmt: skip
    assert d.features.dtype == torch.float16 and d.features.shape[0] == len(d.windows) == 2
    frame = CodaDataset(sample_root()).frame(SAMPLE_SEQUENCE, 10)
    x = reward_input_from_bev(pipe.perceive(*pipe.preprocess(frame)), pipe.spec)[0]
    torch.testing.assert_close(d.features[1].float(), x, atol=2e-3 * float(x.abs().max()) + 1e-3, rtol=1e-3)


def test_distilled_runtime_reward_reads_the_encoders_output(exports, tmp_path):
    from creste_lab.reward.config import DistillConfig
    from creste_lab.runtime.weights import distill_runtime_reward, lab_weights

    teachers = {"reward": lab_weights("reward_gt"), "reward_nocf": lab_weights("reward_gt_nocf")}
    rep = distill_runtime_reward(exports[0], [(sample_root(), SAMPLE_SEQUENCE)], tmp_path, teachers, every=20,
                                 config=DistillConfig(epochs=2, batch_size=2), progress=False)  # fmt: skip
    assert rep["method"] == "distilled" and rep["windows"] >= 3 and len(rep["history_reward"]) == 2
    rec = json.loads((tmp_path / "reward" / "reward.json").read_text())
    assert rec["extra"]["method"] == "distilled" and rec["extra"]["teacher"] == str(teachers["reward"])
    assert rec["cost_calibration"][1] > rec["cost_calibration"][0]
    pipe = CrestePipeline.from_exports(exports[0], tmp_path / "reward", RuntimeConfig(precision="fp32"))
    frame = CodaDataset(sample_root()).frame(SAMPLE_SEQUENCE, 0)
    r = pipe.reward(pipe.perceive(*pipe.preprocess(frame)))
    assert r.shape == pipe.spec.grid.shape and np.isfinite(r).all()


def test_runtime_obstacle_height_is_the_embedded_operators():
    from creste_lab.runtime.pipeline import OBSTACLE_MIN_M
    from creste_lab.sim.cost import OBSTACLE_HEIGHT_M

    assert RuntimeConfig().obstacle_min_m == OBSTACLE_MIN_M == OBSTACLE_HEIGHT_M  # the runtime's own default, kept equal


def test_a_reward_checkpoint_records_its_grid_and_the_pipeline_refuses_another(exports, tmp_path):
    from creste_lab.geometry import BevGrid
    from creste_lab.reward.train import save_checkpoint

    reward = load_checkpoint(exports[1])
    spec = reward_grid(CrestePipeline.from_exports(*exports, RuntimeConfig(precision="fp32")).pipeline.bev)
    save_checkpoint(reward, tmp_path / "same", grid=spec.grid)
    assert load_checkpoint(tmp_path / "same").grid == spec.grid
    CrestePipeline.from_exports(exports[0], tmp_path / "same", RuntimeConfig(precision="fp32"))  # loads
    other = BevGrid(spec.grid.rows, spec.grid.cols, 0.1, spec.grid.x_max_m / 2, spec.grid.y_max_m / 2)
    save_checkpoint(reward, tmp_path / "other", grid=other)
    with pytest.raises(ValueError, match="trained on the grid .* but this pipeline's reward grid"):
        CrestePipeline.from_exports(exports[0], tmp_path / "other", RuntimeConfig(precision="fp32"))


def test_the_commands_default_to_the_runtimes_memory_settings():
    """`evaluate`, `creste-lab run` and the benchmark's chain repeat RuntimeConfig's memory defaults (they import the
    runtime lazily); they must not drift from it."""
    import dataclasses
    import inspect

    from creste_lab.commands.runtime import run
    from creste_lab.eval.commands import SensorChain, evaluate

    rc = RuntimeConfig()
    chain = {f.name: f.default for f in dataclasses.fields(SensorChain)}
    assert (chain["memory_blend"], chain["memory_near_weight"]) == (rc.memory_blend, rc.memory_near_weight)
    ev = inspect.signature(evaluate).parameters
    assert (ev["runtime_memory_blend"].default, ev["runtime_memory_near_weight"].default) == (rc.memory_blend,
                                                                                           rc.memory_near_weight)
    rn = inspect.signature(run).parameters
    assert (rn["memory_blend"].default, rn["memory_near_weight"].default) == (rc.memory_blend, rc.memory_near_weight)
