"""The deployed chain, one frame at a time: sensor frame → exported encoder → reward → cost map → arc → speed.

:class:`CrestePipeline` holds the exported perception model (``creste_lab.encoder.export``), a reward
checkpoint trained on that encoder's structured BEV (``creste_lab.reward.train.save_checkpoint``) and
the navigator's local planner, and runs the named stages of one frame:

1. ``preprocess`` — the contract check (:mod:`creste_lab.runtime.contract`), RGB to [0, 1], the
   single-scan LiDAR depth image (nearest return per pixel, metres), the feature-grid ``p2p``; written
   into buffers allocated once (no per-frame allocation of the large inputs);
2. ``perception`` — Θ (``f_rgbd`` → lift-splat → ``f_bev``) → ``y_bev``;
3. ``reward`` — the forward half of ``y_bev`` (:func:`~creste_lab.reward.bev_inputs.reward_input_from_bev`)
   through the MS-FCN; no value iteration (that is training only);
4. ``cost`` — ``normalise(−r)`` over the FOV (:func:`~creste_lab.planning.navigator.reward_to_cost`;
   with the reward's fixed training-set range when its checkpoint has one, per-frame min–max otherwise)
   and the geometric obstacle check from the LiDAR (:func:`lidar_obstacles`, the paper's shared check);
5. ``plan`` — 31 arcs scored on the cost map, 1-D time-optimal speed
   (:func:`~creste_lab.planning.navigator.plan_step`).

A frame whose model output (the reward, downstream of ``y_bev``) holds NaN or inf — diverged or
corrupted weights — is not planned on: its command is a stop (mode ``"stop"``, v = ω = 0), logged and kept in
:attr:`FrameResult.fault` (the cost map would otherwise read the NaN cells as merely unknown).

Precision ``auto`` (the default) times fp32, fp32 channels-last and — only where the CPU has bf16 units
or on CUDA — bf16 + channels-last on a synthetic frame when the pipeline is built, and runs the fastest
(:mod:`creste_lab.runtime.precision`; never one slower than fp32 eager; cached per process). ``bf16`` runs
stages 2–3 under ``torch.autocast(dtype=bfloat16)`` (fast with AMX, several times slower than fp32 on
CPUs without bf16 units); ``channels_last`` converts the convolutional models and inputs;
``compile`` wraps them with ``torch.compile`` (falling back to eager, with a warning, where the compiler is
unavailable).
Every stage's wall time is recorded per frame (:class:`FrameResult.latency_ms`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from creste_lab.config import PipelineConfig
from creste_lab.geometry import BevGrid, yaw_of
from creste_lab.planning.memory import CostMapMemory
from creste_lab.planning.navigator import (
    CostMap,
    NavCommand,
    NavigatorConfig,
    navigator_for_rig,
    plan_step,
    reward_to_cost,
)
from creste_lab.runtime.contract import ContractError, check_frame
from creste_lab.runtime.precision import PRECISIONS, Candidate, PrecisionChoice, resolve_precision, time_per_call
from creste_lab.types import SensorFrame

OBSTACLE_MIN_M = 0.25
"""Default height above the ground plane from which a LiDAR return is an obstacle: a curb the robot climbs is lower.
The embedded world's operator treats columns above the same height as lethal (its ``OBSTACLE_HEIGHT_M``; a test keeps
the two equal); set :attr:`RuntimeConfig.obstacle_min_m` for your robot."""

__all__ = ["OBSTACLE_MIN_M", "RuntimeConfig", "FrameResult", "CrestePipeline", "frame_pose", "lidar_obstacles", "non_finite_reason",
           "STAGES"]

log = logging.getLogger(__name__)

STAGES = ("preprocess", "perception", "reward", "cost", "plan")
"""The timed stages of one frame, in order."""


def frame_pose(T_world_lidar: np.ndarray) -> np.ndarray:
    """(3,) ``(x, y, yaw)`` of a frame's 4×4 LiDAR pose in the world (the ego grid's origin and heading).

    Example:
        >>> T = np.eye(4); T[:2, 3] = [2.0, -1.0]; T[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
        >>> frame_pose(T).round(4).tolist()
        [2.0, -1.0, 1.5708]
    """
    T = np.asarray(T_world_lidar, np.float64)
    return np.array([T[0, 3], T[1, 3], yaw_of(T)])


@dataclass(frozen=True)
class RuntimeConfig:
    """How the chain runs."""

    device: str = "cpu"
    """``"cpu"`` or ``"cuda"`` (``"cuda:N"``)."""
    precision: str = "auto"
    """``"auto"`` (time the settings this machine supports when the pipeline is built, run the fastest),
    ``"fp32"`` or ``"bf16"`` (autocast of perception and reward)."""
    channels_last: bool = False
    """NHWC memory format for the convolutional models (with ``"auto"`` the probe decides it instead)."""
    compile: bool = False
    """``torch.compile`` the encoder and the reward network."""
    threads: int | None = None
    """``torch.set_num_threads`` (``None``: leave torch's default)."""
    max_cost: float = 1.0
    """Clamp of the normalised learned cost (the reference's runtime uses 244/255)."""
    allow_new_calibration: bool = False
    """Accept a LiDAR → camera mounting that differs from the contract's (same intrinsics)."""
    obstacle_min_m: float = OBSTACLE_MIN_M
    """LiDAR points higher than this above the ground plane are obstacles (:data:`OBSTACLE_MIN_M`)."""
    obstacle_max_m: float = 1.5
    """…up to this height (overhangs above the robot are not)."""
    memory_blend: float | None = 0.5
    """Fuse each frame's cost map with the earlier ones over the frames' poses
    (:class:`~creste_lab.planning.memory.CostMapMemory`, this weight on the newest), so ground that left the
    camera's field of view, e.g. beside the robot, stays known, as the paper's deployed planner accumulates its
    maps; ``None``: plan on each frame's own map (cells outside its field of view unknown)."""
    memory_near_weight: float = 0.25
    """With the memory, a reading of ground closer than the LiDAR's lowest beam reaches
    (``PipelineConfig.lidar_ground_near_m``, where no return anchors the lift) weighs this much against 1 for the
    others (``CostMapMemory.near_weight``); 1: every reading weighs the same. 0.25 halves the grass cuts of the
    held-out closed loop but adds stalls (``docs/runtime.md``, "The map memory")."""

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"RuntimeConfig.precision must be one of {list(PRECISIONS)}, got {self.precision!r}")
        if not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ValueError(f"RuntimeConfig.device must be 'cpu' or 'cuda[:N]', got {self.device!r}")
        if self.memory_blend is not None and not 0 < self.memory_blend <= 1:
            raise ValueError(f"RuntimeConfig.memory_blend must be None or in (0, 1], got {self.memory_blend}")
        if not 0 < self.memory_near_weight <= 1:
            raise ValueError(f"RuntimeConfig.memory_near_weight must be in (0, 1], got {self.memory_near_weight}")
        if not 0 < self.max_cost <= 1:
            raise ValueError(f"RuntimeConfig.max_cost must be in (0, 1], got {self.max_cost}")
        if not 0 <= self.obstacle_min_m < self.obstacle_max_m:
            raise ValueError("RuntimeConfig: need 0 <= obstacle_min_m < obstacle_max_m")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"RuntimeConfig.threads must be >= 1, got {self.threads}")


@dataclass(frozen=True, eq=False)
class FrameResult:
    """Everything the chain produced for one frame."""

    sequence: str
    frame: int
    timestamp_s: float
    reward: np.ndarray
    """(Hr, Wr) float32 reward on the reward grid (forward half)."""
    cost_map: CostMap
    """Cost in [0, 1] and the LiDAR lethal mask on the reward grid."""
    command: NavCommand
    """The arc and speed command."""
    latency_ms: dict[str, float] = field(default_factory=dict)
    """Wall time of each of :data:`STAGES`, milliseconds."""
    fault: str | None = None
    """Why :attr:`command` is a stop instead of a plan (non-finite model output), or ``None``."""

    @property
    def total_ms(self) -> float:
        """Sum of the stage latencies."""
        return float(sum(self.latency_ms.values()))


def lidar_obstacles(points: np.ndarray, grid: BevGrid, lidar_height_m: float, min_m: float = OBSTACLE_MIN_M, max_m: float = 1.5) -> np.ndarray:
    """(H, W) bool cells holding a LiDAR return between ``min_m`` and ``max_m`` above the ground plane.

    The ground is the plane ``z = −lidar_height_m`` of the LiDAR frame (a flat-ground check like the
    paper's planner's; curbs below ``min_m`` pass, as do overhangs above ``max_m``).

    Example:
        >>> g = BevGrid.centred(10, 10, 1.0)
        >>> pts = np.array([[2.0, 0.0, -0.2, 0], [3.0, 1.0, -0.74, 0], [4.0, 0.0, 2.0, 0]], np.float32)
        >>> int(lidar_obstacles(pts, g, 0.75).sum())
        1
    """
    p = np.asarray(points)
    h = p[:, 2] + lidar_height_m
    keep = (h > min_m) & (h < max_m)
    out = np.zeros(grid.shape, bool)
    ij, inside = grid.world_to_index(p[keep, :2].astype(np.float64))
    ij = ij[inside]
    out[ij[:, 0], ij[:, 1]] = True
    return out


def non_finite_reason(reward: np.ndarray) -> str | None:
    """Why a reward map cannot be planned on (NaN or inf cells), or ``None`` when every cell is finite.

    Example:
        >>> non_finite_reason(np.array([[0.0, np.nan]]))
        'non-finite model output: 1 of 2 reward cells are NaN or inf'
    """
    bad = int(np.count_nonzero(~np.isfinite(reward)))
    return None if bad == 0 else f"non-finite model output: {bad} of {reward.size} reward cells are NaN or inf"


def _autocast(cfg: RuntimeConfig):
    if cfg.precision == "bf16":
        return torch.autocast(device_type="cuda" if cfg.device.startswith("cuda") else "cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


class CrestePipeline:
    """The deployed chain (module docstring). Build it with :meth:`from_exports`.

    Args:
        encoder: the exported :class:`~creste_lab.encoder.model.CresteEncoder` (eval mode).
        contract: its input contract.
        reward: the MS-FCN reward network reading the encoder's ``y_bev`` (``None``: perception only,
            e.g. to compute the features a reward is trained on).
        pipeline: the pipeline preset the encoder was exported for.
        config: runtime settings.
        navigator: planner settings; its arcs' footprint radius is the rig's (``pipeline.rig.footprint_radius_m``,
            :func:`~creste_lab.planning.navigator.navigator_for_rig`), which :attr:`navigator` then holds.
        contract_path: the ``contract.json`` the contract came from, named in contract errors.

    With ``precision="auto"`` the constructor times the candidate settings (1.2–1.5 s for the ``lab`` chain on
    one core; once per process for the same models) and :attr:`config` then holds the chosen precision and
    memory format; :attr:`precision` records the request and the measurements.
    """

    def __init__(self, encoder: torch.nn.Module, contract: dict, reward: torch.nn.Module | None, pipeline: PipelineConfig,
                 config: RuntimeConfig = RuntimeConfig(), navigator: NavigatorConfig = NavigatorConfig(),
                 contract_path: Path | None = None) -> None:  # fmt: skip
        from creste_lab.planning.arcs import make_arcs
        from creste_lab.reward.config import reward_grid

        navigator = navigator_for_rig(pipeline.rig, navigator)  # the robot's size lives in the rig
        self.config, self.pipeline, self.contract, self.navigator = config, pipeline, contract, navigator
        self.contract_path = contract_path
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        self.device = torch.device(config.device)
        self.spec = reward_grid(pipeline.bev)
        n_out = len(contract["outputs"]["y_bev"])
        if reward is not None and getattr(reward, "in_channels", n_out) != n_out:
            raise ValueError(
                f"the reward network reads {reward.in_channels} channels but the encoder's y_bev has {n_out} "
                f"({contract['outputs']['y_bev'][0]}…): train the reward on this encoder's output"
            )
        trained_on = getattr(reward, "grid", None)
        if reward is not None and trained_on is not None and trained_on != self.spec.grid:
            raise ValueError(f"the reward network was trained on the grid {trained_on} but this pipeline's reward grid is "
                             f"{self.spec.grid} (preset {pipeline.name!r}): train the reward on this encoder's output")
        self.encoder = encoder.eval().to(self.device)
        self.reward_net = None if reward is None else reward.eval().to(self.device)
        self.fov = self.spec.fov_mask()
        self.arcs = make_arcs(navigator.arcs)
        self.memory = (None if config.memory_blend is None
                       else CostMapMemory(config.memory_blend, near_m=pipeline.lidar_ground_near_m,
                                          near_weight=config.memory_near_weight))  # fmt: skip
        """The cost-map memory :meth:`step` fuses into (``None`` without ``memory_blend``)."""
        self._memory_sequence: str | None = None
        self._rotating = False
        cam = pipeline.camera
        self._rgb = torch.zeros(1, 3, cam.height_px, cam.width_px, device=self.device)
        self._depth = torch.zeros(1, 1, cam.height_px, cam.width_px, device=self.device)
        self._p2p = torch.zeros(1, 4, 4, device=self.device)
        self._p2p_key: bytes | None = None
        if config.precision == "auto" and config.channels_last:
            log.warning("RuntimeConfig: channels_last=True is ignored with precision 'auto' (the probe decides); give a precision to force it")
        auto = config.precision == "auto"
        self.precision: PrecisionChoice = resolve_precision(config.precision, config.channels_last, probe=self._probe, device=config.device,
                                                            key=self._probe_key() if auto else None)  # fmt: skip
        """What runs (``auto`` resolved) and the probe's measurements; :attr:`config` holds the resolved values."""
        self._use(self.precision.precision, self.precision.channels_last)
        if config.compile:
            # In place (``nn.Module.compile``): the CNN trunk and the reward; the splat's sparse ops stay eager.
            try:
                self.encoder.rgbd.compile()  # type: ignore[union-attr, operator]  # an nn.Module submodule
                if self.reward_net is not None:
                    self.reward_net.compile()
            except Exception as e:  # pragma: no cover - depends on the toolchain
                log.warning("torch.compile unavailable (%s); running eager", e)

    # ---- precision ------------------------------------------------------------------------

    def _use(self, precision: str, channels_last: bool) -> None:
        """Run with ``precision`` and memory format from now on (models converted in place)."""
        self.config = dataclasses.replace(self.config, precision=precision, channels_last=channels_last)
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        self.encoder.to(memory_format=fmt)  # type: ignore[call-overload]  # Module.to takes memory_format (torch's stubs omit it)
        if self.reward_net is not None:
            self.reward_net.to(memory_format=fmt)  # type: ignore[call-overload]

    def _probe_key(self) -> tuple:
        """What a probe's timing depends on besides the machine: the input size and every parameter's shape."""
        shapes = [tuple(getattr(p, "shape", ())) for p in self.encoder.state_dict().values()]
        if self.reward_net is not None:
            shapes += [(-1,)] + [tuple(getattr(p, "shape", ())) for p in self.reward_net.state_dict().values()]
        return (tuple(self._rgb.shape), hash(tuple(shapes)))

    def _probe(self, cand: Candidate, give_up_s: float | None) -> float:
        """Seconds of one frame's perception + reward with ``cand``, on a synthetic frame of the contract's size.

        Random RGB, no LiDAR returns and the export's ``p2p``: the convolutions' cost does not depend on the
        values, and the splat (the only value-dependent stage) runs in fp32 in every candidate.
        """
        self._use(cand.precision, cand.channels_last)
        g = torch.Generator().manual_seed(0)
        rgb = torch.rand(tuple(self._rgb.shape), generator=g).to(self.device)
        depth = torch.zeros_like(self._depth)
        m = self.contract["p2p"].get("matrix")
        p2p = torch.tensor(m, dtype=torch.float32, device=self.device)[None] if m is not None else torch.eye(4, device=self.device)[None]
        if cand.channels_last:
            rgb, depth = rgb.contiguous(memory_format=torch.channels_last), depth.contiguous(memory_format=torch.channels_last)

        def frame() -> None:
            y = self.perceive(rgb, depth, p2p)
            if self.reward_net is not None:
                self.reward(y)

        sync = torch.cuda.synchronize if self.device.type == "cuda" else None
        return time_per_call(frame, warmup=1, iters=2, give_up_s=give_up_s, sync=sync)

    @classmethod
    def from_exports(cls, encoder_dir: str | Path, reward_dir: str | Path | None, config: RuntimeConfig = RuntimeConfig(),
                     navigator: NavigatorConfig = NavigatorConfig()) -> CrestePipeline:  # fmt: skip
        """Load an encoder export folder and a reward checkpoint folder (``None``: perception only).

        Raises:
            FileNotFoundError: a file of either folder is missing.
            ValueError: a file is unreadable or the two do not fit together (the message names the file).
        """
        from safetensors import SafetensorError

        from creste_lab.encoder.export import load_exported
        from creste_lab.reward.train import load_checkpoint

        encoder, contract = load_exported(encoder_dir)
        cpath = Path(encoder_dir) / "contract.json"
        rec = json.loads(cpath.read_text())  # valid: load_exported read it
        reward = None
        if reward_dir is not None:
            rdir = Path(reward_dir)
            try:
                reward = load_checkpoint(rdir)
            except SafetensorError as e:
                raise ValueError(f"{rdir / 'reward.safetensors'}: not a readable safetensors file ({e})") from e
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise ValueError(f"{rdir / 'reward.json'}: not a reward checkpoint record ({type(e).__name__}: {e})") from e
            except RuntimeError as e:  # load_state_dict: missing keys, shape mismatches
                raise ValueError(f"{rdir / 'reward.safetensors'}: does not fit the network of {rdir / 'reward.json'} ({e})") from e
        return cls(encoder, contract, reward, PipelineConfig.from_dict(rec["pipeline"]), config, navigator, cpath)

    # ---- stages ---------------------------------------------------------------------------

    def preprocess(self, frame: SensorFrame) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Contract check, then the model inputs in the pipeline's reused buffers.

        Raises:
            ContractError: the frame does not fit the exported model.
        """
        from creste_lab.encoder.model import feature_p2p
        from creste_lab.encoder.targets import sparse_depth_image

        try:
            check_frame(frame, self.contract, allow_new_calibration=self.config.allow_new_calibration)
        except ContractError as e:
            if self.contract_path is None:
                raise
            raise ContractError(f"{e} (contract {self.contract_path})") from None
        c = frame.calib
        img = torch.from_numpy(frame.image_rgb).permute(2, 0, 1)
        self._rgb[0].copy_(img).div_(255.0)
        self._depth[0, 0].copy_(torch.from_numpy(sparse_depth_image(frame)))
        key = c.K.tobytes() + c.T_cam_lidar.tobytes()
        if key != self._p2p_key:
            self._p2p[0].copy_(torch.from_numpy(feature_p2p(c, int(self.contract["p2p"]["feature_downsample"]))))
            self._p2p_key = key
        rgb, depth = self._rgb, self._depth
        if self.config.channels_last:
            rgb, depth = rgb.contiguous(memory_format=torch.channels_last), depth.contiguous(memory_format=torch.channels_last)
        return rgb, depth, self._p2p

    def perceive(self, rgb: torch.Tensor, depth: torch.Tensor, p2p: torch.Tensor) -> torch.Tensor:
        """(1, C, rows, cols) float32 ``y_bev``."""
        with torch.inference_mode(), _autocast(self.config):
            y = self.encoder(rgb, depth, p2p).y_bev
        return y.float()

    def reward(self, y_bev: torch.Tensor) -> np.ndarray:
        """(Hr, Wr) float32 reward of the forward half of ``y_bev``."""
        from creste_lab.reward.bev_inputs import reward_input_from_bev

        if self.reward_net is None:
            raise RuntimeError("CrestePipeline: built without a reward network (perception only)")
        x = reward_input_from_bev(y_bev, self.spec)
        if self.config.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode(), _autocast(self.config):
            r = self.reward_net(x)
        return r.float().reshape(r.shape[-2:]).cpu().numpy()

    def cost(self, reward: np.ndarray, frame: SensorFrame) -> CostMap:
        """Normalised inverted reward over the FOV + LiDAR obstacles, on the reward grid."""
        cal = None if self.reward_net is None else getattr(self.reward_net, "cost_calibration", None)
        cost = reward_to_cost(reward, self.fov, max_cost=self.config.max_cost, calibration=cal)
        lethal = lidar_obstacles(frame.points_lidar, self.spec.grid, self.pipeline.rig.lidar_height_m,
                                 self.config.obstacle_min_m, self.config.obstacle_max_m)  # fmt: skip
        return CostMap(cost, lethal, self.spec.grid)

    def fuse(self, cost_map: CostMap, pose: np.ndarray) -> CostMap:
        """``cost_map`` (seen at world pose ``(x, y, yaw)``) fused into :attr:`memory`; itself without a memory."""
        if self.memory is None:
            return cost_map
        return self.memory.update(cost_map, pose, known=self.fov)

    def reset_memory(self) -> None:
        """Forget the remembered cost maps and the turn in place (a new drive; :meth:`step` does it when the sequence
        changes)."""
        if self.memory is not None:
            self.memory.reset()
        self._memory_sequence = None
        self._rotating = False

    def plan(self, cost_map: CostMap, carrot_xy: np.ndarray, v_now: float, goal_distance_m: float | None = None,
             rotating: bool = False) -> NavCommand:  # fmt: skip
        """The arc and the speed (``rotating``: the last command turned in place, see ``plan_step``)."""
        return plan_step(cost_map, carrot_xy, v_now, goal_distance_m=goal_distance_m, arcs=self.arcs, config=self.navigator,
                         rotating=rotating)  # fmt: skip

    def perceive_cost(self, frame: SensorFrame) -> tuple[np.ndarray, CostMap, dict[str, float]]:
        """The stages up to the cost map: ``(reward, cost map, {stage: ms})`` for preprocess … cost.

        Raises:
            ContractError: from :meth:`preprocess`.
        """
        sync = torch.cuda.synchronize if self.device.type == "cuda" else (lambda: None)
        t0 = time.perf_counter()
        inputs = self.preprocess(frame)
        sync()
        t1 = time.perf_counter()
        y = self.perceive(*inputs)
        sync()
        t2 = time.perf_counter()
        r = self.reward(y)
        t3 = time.perf_counter()
        cm = self.cost(r, frame)
        t4 = time.perf_counter()
        lat = {name: (b - a) * 1e3 for name, a, b in zip(STAGES[:4], (t0, t1, t2, t3), (t1, t2, t3, t4))}
        return r, cm, lat

    def step(self, frame: SensorFrame, carrot_xy: np.ndarray | None = None, v_now: float = 0.0,
             goal_distance_m: float | None = None) -> FrameResult:  # fmt: skip
        """Run every stage on one frame (carrot default: 6 m straight ahead).

        Raises:
            ContractError: from :meth:`preprocess`.
        """
        carrot = np.array([self.navigator.global_planner.carrot_radius_m, 0.0]) if carrot_xy is None else np.asarray(carrot_xy, float)
        r, cm, lat = self.perceive_cost(frame)
        t0 = time.perf_counter()
        fault = non_finite_reason(r)
        if fault is None:
            if self._memory_sequence != frame.sequence:
                self.reset_memory()
                self._memory_sequence = frame.sequence
            cm = self.fuse(cm, frame_pose(frame.T_world_lidar))
            cmd = self.plan(cm, carrot, max(float(v_now), 0.0), goal_distance_m, rotating=self._rotating)
        else:
            log.warning("%s/%s: %s; stop command", frame.sequence, frame.frame, fault)
            cmd = NavCommand(0.0, 0.0, "stop", None, 0.0, carrot)
        self._rotating = cmd.mode == "rotate"  # a stop command ends a turn in place too
        lat["plan"] = (time.perf_counter() - t0) * 1e3
        return FrameResult(frame.sequence, frame.frame, frame.timestamp_s, r.astype(np.float32), cm, cmd, lat, fault)
