"""``creste-lab demo``: the whole chain on the embedded sample sequence, headless, writing figures and a metrics table.

Stages (each writes its figure into ``out_dir`` and its numbers into ``metrics.json`` / ``metrics.md``):

1. **data** — the camera with the LiDAR projected into it, the BEV ground truth, the route;
2. **labels** — the label set of a few keyframes (dense depth, DINOv2 PCA targets, instances, elevation);
3. **encoder** — the shipped ``lab`` encoder's predictions on those keyframes against the labels;
4. **reward** — counterfactual IRL on the encoder's output: Phase I, Phase II (counterfactuals labelled
   by the simulated operator), Phase III, and the shipped rewards scored on the same windows;
5. **runtime** — the deployed chain streamed over the sequence (cost maps, arcs, speed, latency);
6. **mission** — a closed-loop mission along the sample's route where every cost map comes from
   rendered sensors through the chain, against the geometric-only baseline on the same mission; both
   take their lethal mask from the same simulated LiDAR obstacle check (as in ``creste-lab evaluate``).

With ``CRESTE_LAB_FAST=1`` (tests) every stage shrinks (fewer keyframes, epochs, frames, a shorter
mission). The whole demo runs in a few minutes on 2 CPU cores.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from creste_lab.polyline import polyline_length_m

if TYPE_CHECKING:  # for annotations only; each stage imports what it runs
    from creste_lab.planning.navigator import CostSource

__all__ = ["DemoResult", "mission_reading", "run_demo"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoResult:
    """What the demo wrote."""

    figures: dict[str, Path]
    """Figure name → PNG path."""
    summary: dict[str, float]
    """Numbers worth printing (``stage.metric``)."""
    files: dict[str, Path] = dataclasses.field(default_factory=dict)
    """Other outputs (metrics table, runtime report)."""


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    from creste_lab.data.atomic import atomic_write_bytes

    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _data_stage(root: Path, seq: str, k: int, out: Path, figs: dict, summary: dict) -> None:
    import matplotlib.pyplot as plt

    from creste_lab.config import get_preset
    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.groundtruth import bev_layer, load_ground_truth, world_to_ego_xy
    from creste_lab.geometry import project_lidar_to_image
    from creste_lab.viz.mpl import (
        plot_bev_path,
        plot_bev_terrain,
        plot_image_with_lidar,
        plot_world_map,
        terrain_legend,
    )

    ds = CodaDataset(root)
    f = ds.frame(seq, k)
    meta = ds.meta(seq)
    cfg = get_preset(meta.get("preset", "lab"))
    gt = load_ground_truth(root, seq)
    # Sensor agreement: LiDAR points projected into the camera against the rendered depth there.
    proj = project_lidar_to_image(f.points_lidar, f.calib.K, f.calib.T_rect_lidar, f.calib.height_px, f.calib.width_px)
    d_img = gt.frame(k)["camera_depth_mm"].astype(np.float64) / 1000.0
    uv = proj.uv[proj.kept]
    z = proj.depth_of_point_m[proj.kept]
    di = d_img[np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)]
    ok = di > 0
    rel_err = float(np.median(np.abs(z[ok] - di[ok]) / di[ok])) if ok.any() else float("nan")
    fig, ax = plt.subplots(figsize=(8, 6.5))
    plot_image_with_lidar(ax, f.image_rgb, uv, z)
    ax.set_title(f"sequence {seq}, frame {k}: camera with {int(proj.kept.sum())} LiDAR points "
                 f"(median depth error {100 * rel_err:.2f} %)", fontsize=9)  # fmt: skip
    figs["camera_lidar"] = _save(fig, out / "camera_lidar.png")

    traj = ds.poses(seq)
    grid = cfg.bev.grid
    T = f.T_world_lidar
    terr = bev_layer(gt.world, "terrain", T, grid, fill=0).astype(np.uint8)
    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    plot_bev_terrain(axes[0], terr, grid, fov_mask=grid.fov_mask(cfg.bev.fov_deg, cfg.bev.fov_near_m, cfg.bev.fov_far_m))
    plot_bev_path(axes[0], world_to_ego_xy(T, gt.expert_xy_m), label="expert path", color="m", lw=2)
    plot_bev_path(axes[0], world_to_ego_xy(T, traj.xyz_m[:, :2]), label="driven (poses)", color="k", lw=1, ls="--")
    axes[0].set_xlim(-grid.y_max_m, -grid.y_min_m)
    axes[0].set_ylim(grid.x_min_m, grid.x_max_m)
    axes[0].legend(fontsize=8, loc="lower left")
    axes[0].set_title(f"BEV ground truth at frame {k} ({grid.rows}×{grid.cols} @ {grid.resolution_m} m; FOV bright)", fontsize=9)
    plot_world_map(axes[1], gt.world.terrain, gt.world.grid, paths={"expert path": gt.expert_xy_m, "driven": traj.xyz_m[:, :2]})
    axes[1].plot(*gt.start_xy_m, "go", ms=8)
    axes[1].plot(*gt.goal_xy_m, "r*", ms=12)
    axes[1].set_title(f"route in area '{meta.get('area', '?')}' (world crop, north up)", fontsize=9)
    terrain_legend(axes[1], gt.world.terrain, loc="upper left")
    figs["bev_route"] = _save(fig, out / "bev_route.png")
    summary.update({
        "data.frames": float(len(ds.frames(seq))),
        "data.route_length_m": polyline_length_m(gt.expert_xy_m),
        "data.driven_m": traj.length_m(),
        "data.lidar_points": float(len(f.points_lidar)),
        "data.lidar_camera_median_rel_depth_error": rel_err,
    })  # fmt: skip


def _labels_stage(root: Path, seq: str, out: Path, n_keyframes: int, figs: dict, summary: dict) -> Path:
    import matplotlib.pyplot as plt

    from creste_lab.data.groundtruth import load_ground_truth
    from creste_lab.data.npz import load_npz
    from creste_lab.labels.writer import LabelLayout, write_labels

    lab_dir = write_labels(root, preset="lab", out=out / "labels", sequences=[seq], limit=n_keyframes, progress=False)
    layout = LabelLayout(Path(lab_dir))
    keys = sorted(int(p.stem) for p in (Path(lab_dir) / seq / "labels").glob("*.npz"))
    gt = load_ground_truth(root, seq)
    rel = []
    for k in keys:
        d = load_npz(layout.labels(seq, k))["depth_dense_mm"].astype(np.float64) / 1000.0
        t = gt.frame(k)["camera_depth_mm"].astype(np.float64) / 1000.0
        m = (d > 0) & (t > 0)
        rel.append(float(np.mean(np.abs(d[m] - t[m]) / t[m])))
    lab = load_npz(layout.labels(seq, keys[-1]))
    fig, axes = plt.subplots(1, 4, figsize=(16, 4))
    axes[0].imshow(lab["depth_dense_mm"] / 1000.0, cmap="turbo", vmin=0, vmax=25)
    axes[0].set_title("dense depth label (m)", fontsize=9)
    tp = lab["teacher_pca"][:3].astype(np.float64)
    tp = (tp - tp.min((1, 2), keepdims=True)) / np.maximum(np.ptp(tp, axis=(1, 2), keepdims=True), 1e-9)
    axes[1].imshow(np.moveaxis(tp, 0, -1))
    axes[1].set_title("DINOv2 PCA target (first 3 components)", fontsize=9)
    axes[2].imshow(lab["static_bev"] % 20, cmap="tab20", interpolation="nearest")
    axes[2].set_title("static instances (BEV)", fontsize=9)
    axes[3].imshow(lab["elevation"][0], cmap="viridis")
    axes[3].set_title("elevation label: ground (BEV, m)", fontsize=9)
    for a in axes:
        a.axis("off")
    figs["labels"] = _save(fig, out / "labels.png")
    summary.update({"labels.keyframes": float(len(keys)), "labels.dense_depth_absrel_vs_truth": float(np.mean(rel))})
    return Path(lab_dir)


def _encoder_stage(root: Path, seq: str, lab_dir: Path, encoder_dir: Path, out: Path, figs: dict, summary: dict) -> None:
    import matplotlib.pyplot as plt
    import torch

    from creste_lab.config import get_preset
    from creste_lab.encoder.evaluate import embedding_to_rgb, evaluate_encoder, predict
    from creste_lab.encoder.export import load_exported
    from creste_lab.encoder.targets import LabelSetLabels

    model, _ = load_exported(encoder_dir)
    src = LabelSetLabels(root, lab_dir, get_preset("lab"), teacher_channels=model.cfg.rgbd.teacher_channels,
                         feature_downsample=model.cfg.rgbd.feature_downsample, sequences=[seq])
    with torch.no_grad():
        m = evaluate_encoder(model, src)
        s = src.load(*src.keys()[-1])
        o = predict(model, [s])
    fig, axes = plt.subplots(1, 5, figsize=(20, 4))
    axes[0].imshow(s.rgb.permute(1, 2, 0).numpy())
    axes[0].set_title(f"frame {s.frame}", fontsize=9)
    depth = axes[1].imshow(o.rgbd.depth_m[0].squeeze().numpy(), cmap="turbo", vmin=0, vmax=25)
    axes[1].set_title("predicted depth (1/4 res)", fontsize=9)
    axes[2].imshow(s.depth_label_m.numpy(), cmap="turbo", vmin=0, vmax=25)
    axes[2].set_title("depth label (0: no label)", fontsize=9)
    sd = model.cfg.bev.static_dim
    axes[3].imshow(embedding_to_rgb(o.y_bev[0, :sd]))
    axes[3].set_title("static embedding (BEV; 3 PCA components as RGB)", fontsize=9)
    height = axes[4].imshow(o.y_bev[0, -1].numpy(), cmap="viridis")
    axes[4].set_title("predicted height above ground (BEV)", fontsize=9)
    for a in axes:
        a.axis("off")
    fig.colorbar(depth, ax=axes[2], fraction=0.046, pad=0.02, label="depth, m (both depth panels)")
    fig.colorbar(height, ax=axes[4], fraction=0.046, pad=0.02, label="height, m")
    figs["encoder"] = _save(fig, out / "encoder.png")
    summary.update({f"encoder.{k}": float(v) for k, v in m.items() if isinstance(v, (int, float))})


def _reward_stage(root: Path, seq: str, encoder_dir: Path, reward_dirs: dict[str, Path], out: Path, quick: bool,
                  figs: dict, summary: dict) -> None:  # fmt: skip
    import matplotlib.pyplot as plt

    from creste_lab.data.groundtruth import load_ground_truth
    from creste_lab.reward.annotations import AnnotationStore
    from creste_lab.reward.config import get_reward_preset
    from creste_lab.reward.demos import sequence_demo_set
    from creste_lab.reward.evaluate import evaluate_reward
    from creste_lab.reward.train import load_checkpoint, predict_reward
    from creste_lab.runtime.pipeline import CrestePipeline, RuntimeConfig
    from creste_lab.runtime.weights import encoder_window_features, train_runtime_reward

    every = 8 if quick else 4
    rep = train_runtime_reward(encoder_dir, [(root, seq)], out / "reward", every=every, quick=True, progress=False)
    pipe = CrestePipeline.from_exports(encoder_dir, None, RuntimeConfig(precision="fp32"))  # the features the reward was trained on
    demos = sequence_demo_set(root, seq, every=every, features=encoder_window_features(pipe, root, seq))
    store = AnnotationStore(out / "reward" / "annotations")
    anns = store.load_many([demos.key(k) for k in range(len(demos))])
    ann_list = [anns.get(demos.key(k)) for k in range(len(demos))]
    world = load_ground_truth(root, seq).world
    cfg = get_reward_preset("lab")
    models = {"demo Phase I (no CF)": out / "reward" / "reward_nocf", "demo Phase III (CF)": out / "reward" / "reward", **reward_dirs}
    rewards = {}
    for name, path in models.items():
        r = predict_reward(load_checkpoint(path), demos.features)
        rewards[name] = r
        m = evaluate_reward(r, demos, cfg.irl, lambda _a: world, annotations=ann_list)
        tag = name.replace(" ", "_").replace("(", "").replace(")", "")
        summary[f"reward.{tag}.expert_match"] = m.expert_match_rate
        summary[f"reward.{tag}.cf_ranking_accuracy"] = m.cf_ranking_accuracy
    summary["reward.windows"] = float(len(demos))
    summary["reward.bad_counterfactuals"] = float(rep["bad_counterfactuals"])
    k = next((i for i, a in enumerate(ann_list) if a is not None and a.bad), 0)
    grid = demos.grid
    panels = len(rewards) + (demos.cost is not None)  # the hidden operator cost beside them (the sample has it)
    fig, axes = plt.subplots(1, panels, figsize=(4.2 * panels, 3.2))
    axes = np.atleast_1d(axes)
    ext = (-grid.y_max_m, -grid.y_min_m, grid.x_min_m, grid.x_max_m)
    for ax, (name, r) in zip(axes, rewards.items()):
        im = ax.imshow(r[k].numpy(), cmap="viridis", extent=ext)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03, label="reward r(s), a.u. (higher = preferred)")
        ax.set_title(name, fontsize=9)
    if demos.cost is not None:
        im = axes[-1].imshow(np.ma.masked_invalid(demos.cost[k].numpy()), cmap="magma_r", extent=ext)  # lethal: white
        fig.colorbar(im, ax=axes[-1], fraction=0.046, pad=0.03, label="operator cost per metre (higher = avoided)")
        axes[-1].set_title("true cost (hidden; white: lethal)", fontsize=9)
    w, a = demos.windows[k], ann_list[k]
    for ax in axes:
        ax.set_xlabel("right of the robot (m)", fontsize=8)
        ax.set_ylabel("ahead (m)", fontsize=8)
        ax.plot(-w.path_ego[:, 1], w.path_ego[:, 0], "m-", lw=2, label="expert")
        if a is not None:
            for j, bad in enumerate(a.bad):
                ax.plot(-bad[:, 1], bad[:, 0], "r--", lw=1, label="bad counterfactual" if j == 0 else None)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    figs["reward"] = _save(fig, out / "reward.png")


def _runtime_stage(root: Path, seq: str, encoder_dir: Path, reward_dir: Path, out: Path, max_frames: int,
                   figs: dict, summary: dict, files: dict):  # fmt: skip
    import itertools

    import matplotlib.pyplot as plt

    from creste_lab.data.groundtruth import load_ground_truth
    from creste_lab.data.npz import load_npz
    from creste_lab.runtime.pipeline import CrestePipeline, RuntimeConfig
    from creste_lab.runtime.runner import PathGuidance, run_stream
    from creste_lab.runtime.sources import coda_frames

    pipe = CrestePipeline.from_exports(encoder_dir, reward_dir, RuntimeConfig(precision="auto"))
    # The carrot follows the drive's planned route (the sample records only its first metres of it).
    route = load_ground_truth(root, seq).expert_xy_m
    rep = run_stream(itertools.islice(coda_frames(root, [seq]), max_frames), pipe, out / "run",
                     guidance=PathGuidance(route), progress=False)  # fmt: skip
    files["runtime_report"] = out / "run" / "report.json"
    for st, v in rep.latency_ms.items():
        summary[f"runtime.{st}_ms_median"] = v["median"]
    summary["runtime.frames"] = float(rep.processed)
    summary["runtime.rate_hz"] = rep.frame_rate_hz
    done = sorted((out / "run" / "frames" / seq).glob("*.npz"))
    last = done[len(done) // 2]  # mid-drive: the carrot is a full 6 m ahead
    o = load_npz(last)
    g = pipe.spec.grid
    fig, ax = plt.subplots(figsize=(7, 4))
    ext = (-g.y_max_m, -g.y_min_m, g.x_min_m, g.x_max_m)
    im = ax.imshow(o["cost"], cmap="magma", vmin=0, vmax=1, extent=ext)
    fig.colorbar(im, ax=ax, label="cost the arcs are scored on (0–1, no unit)")
    ax.contour(o["lethal"], levels=[0.5], colors="c", extent=(ext[0], ext[1], ext[3], ext[2]), linewidths=0.8)
    if int(o["arc_index"]) >= 0:
        xy = pipe.arcs.xy_m[int(o["arc_index"])]
        ax.plot(-xy[:, 1], xy[:, 0], "g-", lw=2.5, label=f"chosen arc, v = {float(o['v_mps']):.2f} m/s")
    ax.plot(-o["carrot_xy"][1], o["carrot_xy"][0], "w*", ms=12, label="carrot")
    ax.legend(fontsize=8, loc="lower left")
    ax.set_xlabel("lateral, m (right of the robot →)")
    ax.set_ylabel("forward, m")
    ax.set_title(f"runtime cost map (frame {last.stem}, {pipe.precision.name}): {rep.frame_rate_hz:.1f} Hz over {rep.processed} frames", fontsize=9)
    figs["runtime"] = _save(fig, out / "runtime.png")
    return pipe


def _mission_stage(root: Path, seq: str, pipe, out: Path, length_m: float, figs: dict, summary: dict) -> None:
    import matplotlib.pyplot as plt

    from creste_lab.data.coda import CodaDataset
    from creste_lab.eval.closed_loop import SensorLoopCost
    from creste_lab.eval.costs import AgentObstacles
    from creste_lab.eval.metrics import mission_metrics
    from creste_lab.eval.mission import MissionConfig, RouteProgress, mission_from_route, run_mission
    from creste_lab.eval.plots import plot_mission_map
    from creste_lab.eval.sensor_geometry import LidarGeometryCost
    from creste_lab.planning.navigator import navigator_for_rig
    from creste_lab.sim.generate import GenerateSpec, plan_drive

    ds = CodaDataset(root)
    meta = ds.meta(seq)
    drive = plan_drive(GenerateSpec(preset=meta.get("preset", "lab"), area=meta["area"], seed=0, num_frames=len(ds.frames(seq)), sequence=seq))
    rp = RouteProgress(drive.expert_xy)
    route = rp.at(np.linspace(0.0, min(length_m, rp.length_m), max(2, int(min(length_m, rp.length_m)))))
    mission = mission_from_route("sample_route", route)
    agents = AgentObstacles(drive.agents)
    grid = pipe.spec.grid
    # Both methods avoid the obstacles one shared LiDAR check detects (the closed-loop benchmark's rule):
    # they differ only in the cost the arcs are scored on, geometric clearance against the learned reward.
    sources: dict[str, CostSource] = {
        "geometric": LidarGeometryCost(drive.world, grid, agents),
        "creste (sensors in the loop)": SensorLoopCost(pipe, drive.world, drive.agents, period_ticks=5,
                                                        obstacles=LidarGeometryCost(drive.world, grid, agents)),
    }  # fmt: skip
    config = MissionConfig(navigator=navigator_for_rig(pipe.pipeline.rig))  # the planner's footprint is the rig's
    fig, axes = plt.subplots(1, 2, figsize=(14, 7))
    for ax, (name, src) in zip(axes, sources.items()):
        t0 = time.perf_counter()
        mlog = run_mission(drive.world, mission, src, np.random.default_rng([0, 13]), agents=agents, config=config,
                           method=name)
        m = mission_metrics(mlog)
        tag = name.split(" ")[0]
        summary.update({f"mission.{tag}.interventions": float(m.interventions), f"mission.{tag}.NIR": m.nir,
                        f"mission.{tag}.pct_S": m.pct_subgoals, f"mission.{tag}.AST_s": m.ast_s,
                        f"mission.{tag}.distance_m": m.distance_m, f"mission.{tag}.seconds": time.perf_counter() - t0})  # fmt: skip
        noun = "intervention" if m.interventions == 1 else "interventions"
        plot_mission_map(ax, drive.world, mlog, title=f"{name}: {m.interventions} {noun}, %S {m.pct_subgoals:.0f}")
        if isinstance(src, SensorLoopCost):
            summary["mission.creste.perceptions"] = float(len(src.latency_ms))
            summary["mission.creste.render_ms_median"] = float(np.median([r["render"] for r in src.latency_ms]))
    summary["mission.route_m"] = mission.length_m
    figs["mission"] = _save(fig, out / "mission.png")


def _loaded(encoder_dir: Path | None, stage: str) -> Path:
    """The shipped encoder folder that :func:`run_demo` looked up for its model stages.

    Raises:
        ValueError: it was not looked up (``stage`` is not one of the stages that need it).
    """
    if encoder_dir is None:
        raise ValueError(f"run_demo: stage {stage!r} needs the shipped encoder weights, which were not looked up")
    return encoder_dir


def mission_reading(summary: dict) -> str | None:
    """One line comparing the two methods of the mission stage (``None`` without it)."""
    try:
        g, c = int(summary["mission.geometric.interventions"]), int(summary["mission.creste.interventions"])
        route = float(summary["mission.route_m"])
    except KeyError:
        return None
    verdict = "fewer than" if c < g else ("as many as" if c == g else "more than")
    return (f"Reading: on the same {route:.0f} m route, with the same LiDAR obstacle check, CREStE (sensors through "
            f"the encoder and the learned reward) needed {c} intervention{'' if c == 1 else 's'}, {verdict} geometric-only's "
            f"{g}. One mission "
            "is one draw: `creste-lab evaluate` runs the benchmark over many missions and seeds.")


def _write_table(summary: dict, out: Path) -> dict[str, Path]:
    from creste_lab.data.atomic import atomic_save_json, atomic_write_text

    clean = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in summary.items()}
    j = atomic_save_json(out / "metrics.json", clean)
    lines = ["| stage | metric | value |", "|---|---|---|"]
    for k, v in summary.items():
        stage, _, name = k.partition(".")
        lines.append(f"| {stage} | {name} | {'n/a' if v is None or (isinstance(v, float) and not np.isfinite(v)) else f'{v:.4g}'} |")
    reading = mission_reading(summary)
    if reading:
        lines += ["", reading]
    md = atomic_write_text(out / "metrics.md", "\n".join(lines) + "\n")
    return {"metrics.json": j, "metrics.md": md}


def run_demo(out_dir: str | Path = "creste_lab_outputs/demo", *, data_root: str | Path | None = None, frame: int | None = None,
             quick: bool | None = None, stages: tuple[str, ...] = ("data", "labels", "encoder", "reward", "runtime", "mission")) -> DemoResult:  # fmt: skip
    """Run the demo's stages (module docstring) on the sample sequence (or ``data_root``); write into ``out_dir``.

    Args:
        out_dir: output folder.
        data_root: a generated CODa-layout folder (default: the bundled sample).
        frame: the frame shown by the data stage (default: the middle one).
        quick: small settings (default: follow ``CRESTE_LAB_FAST``).
        stages: which stages to run (later stages need the earlier ones they read: encoder ← labels).

    Raises:
        FileNotFoundError: no sample data, or no shipped weights for the model stages.
    """
    import matplotlib

    matplotlib.use("Agg")
    from creste_lab.config import fast_mode
    from creste_lab.data.coda import CodaDataset
    from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
    from creste_lab.runtime.weights import lab_weights

    quick = fast_mode() if quick is None else quick
    root = Path(data_root) if data_root is not None else sample_root()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds = CodaDataset(root)
    seq = SAMPLE_SEQUENCE if SAMPLE_SEQUENCE in ds.sequences() else ds.sequences()[0]
    frames = ds.frames(seq)
    k = frames[len(frames) // 2] if frame is None else frame
    figs: dict[str, Path] = {}
    summary: dict[str, float] = {}
    files: dict[str, Path] = {}
    timing: dict[str, float] = {}
    needs_weights = {"encoder", "reward", "runtime", "mission"} & set(stages)
    enc_dir = lab_weights("encoder") if needs_weights else None
    rew = {"shipped (no CF)": lab_weights("reward_nocf"), "shipped (CF)": lab_weights("reward")} if needs_weights else {}
    lab_dir = None
    for st in stages:
        t0 = time.perf_counter()
        log.info("demo: stage %s", st)
        if st == "data":
            _data_stage(root, seq, k, out, figs, summary)
        elif st == "labels":
            lab_dir = _labels_stage(root, seq, out, 2 if quick else 6, figs, summary)
        elif st == "encoder":
            if lab_dir is None:
                raise ValueError("run_demo: the encoder stage needs the labels stage")
            _encoder_stage(root, seq, lab_dir, _loaded(enc_dir, st), out, figs, summary)
        elif st == "reward":
            _reward_stage(root, seq, _loaded(enc_dir, st), rew, out, quick, figs, summary)
        elif st == "runtime":
            _runtime_stage(root, seq, _loaded(enc_dir, st), rew["shipped (CF)"], out, 12 if quick else len(frames), figs,
                           summary, files)  # fmt: skip
        elif st == "mission":
            from creste_lab.runtime.pipeline import CrestePipeline, RuntimeConfig

            # fp32, not the runtime stage's "auto": which precision wins the start-up timing depends on the CPU and on
            # its load, and the mission's outcome must not (bf16 and fp32 cost maps differ in the last bits)
            mission_pipe = CrestePipeline.from_exports(_loaded(enc_dir, st), rew["shipped (CF)"],
                                                       RuntimeConfig(precision="fp32"))  # fmt: skip
            _mission_stage(root, seq, mission_pipe, out, 12.0 if quick else 60.0, figs, summary)
        else:
            raise ValueError(f"run_demo: unknown stage {st!r}")
        timing[st] = time.perf_counter() - t0
    summary.update({f"time.{s}_s": v for s, v in timing.items()})
    files.update(_write_table(summary, out))
    return DemoResult(figs, summary, files)
