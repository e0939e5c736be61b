"""Training loop of the reward (a thin driver around :func:`creste_lab.reward.irl.irl_step`).

Per step (reference §4.7, with its two bugs fixed): the frozen encoder (if any) runs in eval mode
under ``no_grad``; r_φ runs forward; soft VI and the visitation run under ``no_grad``; the loss is
back-propagated and AdamW steps. The exponential LR schedule is stepped once per epoch (the
reference builds one and never steps it). Checkpoints are ``safetensors`` weights plus a JSON config,
written atomically; metrics go to a CSV (one row per epoch), rewritten atomically.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import Tensor, nn
from tqdm.auto import tqdm

from creste_lab.data.atomic import atomic_save_json, atomic_write_bytes, atomic_write_text
from creste_lab.geometry import BevGrid
from creste_lab.reward.config import IrlConfig, MsfcnConfig, RewardConfig
from creste_lab.reward.demos import DemoSet
from creste_lab.reward.irl import irl_step
from creste_lab.reward.msfcn import MultiScaleFCN

__all__ = [
    "TrainResult",
    "train_reward_model",
    "save_checkpoint",
    "load_checkpoint",
    "predict_reward",
    "calibrate_cost",
    "COST_QUANTILES",
]

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "creste_lab.reward.msfcn/1"
"""Schema tag written into every checkpoint's JSON."""


@dataclass(frozen=True)
class TrainResult:
    """A trained reward and its training curve."""

    model: MultiScaleFCN
    """The trained network (in eval mode)."""
    history: list[dict[str, float]] = field(default_factory=list)
    """One dict per epoch: ``epoch``, ``loss``, ``vis_loss``, ``grad_penalty``, ``smooth_penalty``, ``lr``, ``seconds``."""


def _encode(encoder: nn.Module | None, x: Tensor) -> Tensor:
    x = x.float()  # inputs may be stored in half precision (large encoder sets); every network computes in fp32
    if encoder is None:
        return x
    with torch.no_grad():
        return encoder(x)


def train_reward_model(
    demos: DemoSet,
    irl: IrlConfig,
    msfcn: MsfcnConfig,
    *,
    generator: torch.Generator,
    cf_visits: Tensor | None = None,
    cf_paths: Tensor | None = None,
    cf_weights: Tensor | None = None,
    cf_levels: Tensor | None = None,
    encoder: nn.Module | None = None,
    model: MultiScaleFCN | None = None,
    out_dir: Path | None = None,
    config: RewardConfig | None = None,
    progress: bool = False,
) -> TrainResult:
    """Train r_φ by counterfactual MaxEnt IRL on a demonstration set.

    Args:
        demos: the training windows (features, expert visitation, start and goal cells).
        irl: loss weights, α, MDP, optimiser and epoch count.
        msfcn: network widths (used when ``model`` is None).
        generator: shuffling and initialisation randomness.
        cf_visits: (N, H, W) counterfactual visitation aligned with ``demos`` (zeros where none), or None.
        cf_paths: (N, K, H, W) rasters of each window's rejected candidates for the ranking term
            (``irl.cf_rank_weight``; :func:`~creste_lab.reward.active.counterfactual_paths`), or None.
        cf_weights: (N, K) their weights (0 = padding); required with ``cf_paths``.
        cf_levels: (N, K) their severities (``irl.cf_rank_between_weight``), or None.
        encoder: optional frozen perceptual encoder applied to ``demos.features`` (eval mode, no grad).
        model: a network to continue training; None builds a fresh one (Xavier init from ``generator``).
        out_dir: where to write ``reward.safetensors``, ``reward.json``, ``metrics.csv`` and the per-epoch
            :data:`STATE_FILE` (None: nothing). A state left there by a killed run of the same settings
            and data is resumed after its last finished epoch.
        config: the whole reward configuration, recorded in the checkpoint (:func:`save_checkpoint`).
        progress: show a tqdm bar.

    Returns:
        A :class:`TrainResult`.

    Raises:
        ValueError: if ``cf_visits`` or ``cf_paths`` / ``cf_weights`` do not match the demonstrations.
    """
    N = len(demos)
    if cf_visits is not None and tuple(cf_visits.shape) != tuple(demos.expert_visits.shape):
        raise ValueError(f"cf_visits must be {tuple(demos.expert_visits.shape)}, got {tuple(cf_visits.shape)}")
    if (cf_paths is None) != (cf_weights is None):
        raise ValueError("train_reward_model: cf_paths and cf_weights go together")
    if cf_paths is not None and cf_weights is not None:  # both or neither (checked above)
        H, W = demos.expert_visits.shape[1:]
        if cf_paths.ndim != 4 or cf_paths.shape[0] != N or tuple(cf_paths.shape[2:]) != (H, W):
            raise ValueError(f"cf_paths must be ({N}, K, {H}, {W}), got {tuple(cf_paths.shape)}")
        if tuple(cf_weights.shape) != tuple(cf_paths.shape[:2]):
            raise ValueError(f"cf_weights must be {tuple(cf_paths.shape[:2])}, got {tuple(cf_weights.shape)}")
        if cf_levels is not None and tuple(cf_levels.shape) != tuple(cf_paths.shape[:2]):
            raise ValueError(f"cf_levels must be {tuple(cf_paths.shape[:2])}, got {tuple(cf_levels.shape)}")
    if encoder is not None:
        encoder.eval()
        for p in encoder.parameters():
            p.requires_grad_(False)
    if model is None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=generator)))
            in_ch = _encode(encoder, demos.features[:1]).shape[1]
            model = MultiScaleFCN(in_ch, msfcn)
    opt = torch.optim.AdamW(model.parameters(), lr=irl.lr, weight_decay=irl.weight_decay)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=irl.lr_gamma)
    mask = torch.from_numpy(demos.spec.fov_mask()) if irl.use_fov_mask else None
    history: list[dict[str, float]] = []
    start_epoch = 0
    state_path = None if out_dir is None else Path(out_dir) / STATE_FILE
    data_key = _fingerprint(demos.expert_visits, cf_visits, demos.features[:: max(1, N // 64)],
                            *(() if cf_paths is None else (cf_paths.float().sum(1), cf_weights, cf_levels)))  # fmt: skip
    if state_path is not None and state_path.exists():
        start_epoch, history = _resume(state_path, model, opt, sched, generator, irl, N, data_key)
        logger.info("train_reward_model: resuming %s at epoch %d of %d", state_path, start_epoch, irl.epochs)
    steps_per_epoch = max(1, -(-N // irl.batch_size))
    bar = tqdm(total=irl.epochs * steps_per_epoch, initial=start_epoch * steps_per_epoch, disable=not progress,
               desc="train-reward")  # fmt: skip
    for epoch in range(start_epoch, irl.epochs):
        model.train()
        t0 = time.perf_counter()
        perm = torch.randperm(N, generator=generator)
        sums = {"loss": 0.0, "vis_loss": 0.0, "grad_penalty": 0.0, "smooth_penalty": 0.0}
        steps = 0
        for b in range(0, N, irl.batch_size):
            idx = perm[b : b + irl.batch_size]
            if len(idx) < 2:  # BatchNorm needs two samples
                continue
            x = _encode(encoder, demos.features[idx])
            cf = {name: None if t is None else t[idx] for name, t in
                  (("cf_visits", cf_visits), ("cf_paths", cf_paths), ("cf_weights", cf_weights), ("cf_levels", cf_levels))}
            step = irl_step(model, x, demos.expert_visits[idx], demos.start_cells[idx], demos.goal_cells[idx], irl,
                            **cf, mask=mask)  # fmt: skip
            opt.zero_grad(set_to_none=True)
            step.loss.backward()
            opt.step()
            sums["loss"] += float(step.loss.detach())
            sums["vis_loss"] += float(step.vis_loss)
            sums["grad_penalty"] += float(step.grad_penalty)
            sums["smooth_penalty"] += float(step.smooth_penalty)
            if step.rank_loss is not None:  # the ranking term, when Phase III trains with it
                sums["rank_loss"] = sums.get("rank_loss", 0.0) + float(step.rank_loss)
            steps += 1
            bar.update(1)
        row = {k: v / max(steps, 1) for k, v in sums.items()}
        row.update(epoch=float(epoch), lr=float(opt.param_groups[0]["lr"]), seconds=time.perf_counter() - t0)
        history.append(row)
        sched.step()
        logger.info("epoch %d: loss %.4f (vis %.4f, gp %.4f, smooth %.4f)", epoch, row["loss"], row["vis_loss"],
                    row["grad_penalty"], row["smooth_penalty"])  # fmt: skip
        if out_dir is not None:
            _write_metrics(Path(out_dir) / "metrics.csv", history)
            _save_state(Path(out_dir) / STATE_FILE, model, opt, sched, generator, irl, N, data_key, epoch + 1, history)
    bar.close()
    model.eval()
    model.cost_calibration = calibrate_cost(model, demos, encoder=encoder)
    model.grid = demos.grid
    if out_dir is not None:
        save_checkpoint(model, Path(out_dir), extra={"irl": irl.__dict__, "epochs_done": irl.epochs}, config=config)
    return TrainResult(model, history)


COST_QUANTILES = (0.02, 0.98)
"""Quantiles of the training set's in-FOV rewards that :func:`calibrate_cost` maps to cost 1 and 0."""


def calibrate_cost(
    model: nn.Module,
    demos: DemoSet,
    *,
    encoder: nn.Module | None = None,
    quantiles: tuple[float, float] = COST_QUANTILES,
    max_windows: int = 512,
) -> tuple[float, float]:
    """The fixed reward range ``(r_lo, r_hi)`` of the deployed cost map, measured on training windows.

    ``r_lo`` / ``r_hi`` are the ``quantiles`` of the reward over the FOV cells of (at most
    ``max_windows``, evenly spaced) training windows; :func:`~creste_lab.planning.navigator.reward_to_cost`
    maps them to cost 1 and 0 in every frame, instead of re-stretching each frame's own min and max.

    Returns:
        ``(r_lo, r_hi)`` with ``r_hi > r_lo``.
    """
    idx = np.unique(np.linspace(0, len(demos) - 1, min(max_windows, len(demos))).round().astype(np.int64))
    r = predict_reward(model, demos.features[torch.from_numpy(idx)], encoder=encoder)
    vals = r[:, torch.from_numpy(demos.spec.fov_mask())].flatten().double()
    lo, hi = (float(torch.quantile(vals, q)) for q in quantiles)
    if not hi > lo:
        lo, hi = lo - 0.5, lo + 0.5  # a constant reward: any unit range gives cost 0.5 everywhere
    return (lo, hi)


STATE_FILE = "train_state.pt"
"""Per-epoch training state in an output folder (weights, optimiser, schedule, RNG, history): a killed
run started again with the same folder and settings continues after its last finished epoch (and a
finished one given more epochs continues where it stopped)."""


def _fingerprint(*tensors: Tensor | None) -> list[str | None]:
    """Content fingerprint of the training data: the SHA-1 of each tensor's float32 bytes."""
    return [None if t is None else hashlib.sha1(t.detach().float().contiguous().numpy().tobytes()).hexdigest()
            for t in tensors]  # fmt: skip


def _state_key(irl: IrlConfig, n: int, data: list[str | None] | None = None) -> str:
    # The epoch count is left out: a finished run continued with more epochs follows the same trajectory.
    # The data fingerprint is in: new counterfactual labels (or other windows) start training afresh.
    d = {k: v for k, v in dataclasses.asdict(irl).items() if k != "epochs"}
    return json.dumps({"irl": d, "windows": n, "data": data}, sort_keys=True, default=_jsonable)


def _save_state(path: Path, model: nn.Module, opt, sched, generator: torch.Generator, irl: IrlConfig, n: int,
                data: list, epoch: int, history: list[dict[str, float]]) -> None:  # fmt: skip
    buf = io.BytesIO()
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                "rng": generator.get_state(), "epoch": epoch, "key": _state_key(irl, n, data),
                "history": json.dumps(history)}, buf)  # fmt: skip
    atomic_write_bytes(path, buf.getvalue())


def _resume(path: Path, model: nn.Module, opt, sched, generator: torch.Generator, irl: IrlConfig,
            n: int, data: list) -> tuple[int, list[dict[str, float]]]:  # fmt: skip
    st = torch.load(path, weights_only=True)
    old = json.loads(st["key"])
    if "data" not in old:  # a state written before the data fingerprint existed: trust the settings
        old["data"] = data
    if json.dumps(old, sort_keys=True) != _state_key(irl, n, data):
        if old.get("irl") == json.loads(_state_key(irl, n, data))["irl"] and old.get("windows") == n:
            logger.info("%s: the training data changed (e.g. new counterfactual labels); training afresh", path)
            return 0, []
        raise ValueError(
            f"{path}: a training state of other settings is in this folder; "
            "use another output folder or delete the state file to start over"
        )
    model.load_state_dict(st["model"])
    opt.load_state_dict(st["opt"])
    sched.load_state_dict(st["sched"])
    generator.set_state(st["rng"])
    return int(st["epoch"]), json.loads(st["history"])


def _write_metrics(path: Path, history: list[dict[str, float]]) -> None:
    buf = io.StringIO()
    keys = ["epoch", "loss", "vis_loss", "grad_penalty", "smooth_penalty", "lr", "seconds"]
    if any("rank_loss" in row for row in history):
        keys.insert(5, "rank_loss")  # the counterfactual ranking term, when Phase III trains with it
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for row in history:
        w.writerow({k: row.get(k, "") for k in keys})
    atomic_write_text(path, buf.getvalue())


def save_checkpoint(model: MultiScaleFCN, out_dir: Path, *, extra: dict | None = None, grid: BevGrid | None = None,
                    config: RewardConfig | None = None) -> Path:  # fmt: skip
    """Write ``reward.safetensors`` (weights and BN buffers) and ``reward.json`` (architecture + ``extra``).

    Both writes are atomic; the JSON is written last, so a readable JSON implies complete weights. ``grid`` (default:
    the model's ``grid`` attribute, set by :func:`load_checkpoint` and training) is the reward grid the network was
    trained on; the runtime refuses a checkpoint whose grid differs from its own. ``config``: the whole reward
    configuration it was trained with (preset, network, IRL, demonstrations, counterfactuals, annotator, phases),
    recorded as ``reward.json["config"]`` (:meth:`~creste_lab.reward.config.RewardConfig.from_dict` reads it back).

    Returns:
        The JSON path.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    atomic_write_bytes(out_dir / "reward.safetensors", st_save(state))
    grid = grid if grid is not None else getattr(model, "grid", None)
    meta = {"format": CHECKPOINT_FORMAT, "in_channels": model.in_channels, "msfcn": model.config.__dict__,
            "cost_calibration": getattr(model, "cost_calibration", None), "extra": extra or {},
            "grid": None if grid is None else dataclasses.asdict(grid),
            "config": None if config is None else config.to_dict(),
            "input": None if model.adapter is None else model.adapter.record()}  # fmt: skip
    return atomic_save_json(out_dir / "reward.json", json.loads(json.dumps(meta, default=_jsonable)))


def _jsonable(obj: object) -> object:
    if isinstance(obj, (tuple, set)):
        return list(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    return str(obj)


def load_checkpoint(out_dir: Path) -> MultiScaleFCN:
    """Rebuild a reward network from :func:`save_checkpoint` output (in eval mode).

    The fixed cost range of :func:`calibrate_cost` is set as ``model.cost_calibration`` (None for a
    checkpoint written before it existed: the navigator then falls back to per-frame min–max), and the reward grid
    it was trained on as ``model.grid`` (None for a checkpoint that does not record it).

    Raises:
        FileNotFoundError: if a file is missing.
        ValueError: on an unknown format tag.
    """
    out_dir = Path(out_dir)
    meta = json.loads((out_dir / "reward.json").read_text())
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{out_dir / 'reward.json'}: format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    fields = dict(meta["msfcn"])
    fields.setdefault("norm", "batch")  # checkpoints written before the option existed are BatchNorm networks
    kwargs: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}  # as JSON read
    cfg = MsfcnConfig(**kwargs)
    # An input adapter (None: the network reads its whole input as it is); its mask's values come with the weights.
    adapter = meta.get("input")
    shape = None if not adapter else adapter["frame_norm_shape"]
    mask = None if shape is None else torch.ones(*shape, dtype=torch.bool)
    channels = None if not adapter else tuple(adapter["channels"])
    model = MultiScaleFCN(int(meta["in_channels"]), cfg, channels=channels, frame_norm_mask=mask)
    model.load_state_dict(st_load((out_dir / "reward.safetensors").read_bytes()))
    cal = meta.get("cost_calibration")
    model.cost_calibration = None if cal is None else (float(cal[0]), float(cal[1]))
    model.grid = None if meta.get("grid") is None else BevGrid(**meta["grid"])
    return model.eval()


def predict_reward(model: nn.Module, features: Tensor, *, batch_size: int = 16, encoder: nn.Module | None = None) -> Tensor:
    """(N, H, W) reward of (N, C, H, W) inputs in eval mode, no grad, batched."""
    model.eval()
    out = []
    with torch.no_grad():
        for b in range(0, len(features), batch_size):
            out.append(model(_encode(encoder, features[b : b + batch_size])))
    return torch.cat(out)
