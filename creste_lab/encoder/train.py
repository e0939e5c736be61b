"""Training of Θ: stage 1 (distillation + depth), stage 2 (BEV heads, backbone frozen first, then joint).

The maths lives in :func:`compute_losses` (paper / reference weights, reference §3.6); the loop
(:func:`train_stage`) is thin: AdamW, an exponential LR schedule stepped at every epoch end, checkpoints
as safetensors + JSON written atomically after every epoch, resume from the latest, tqdm progress and a
metrics CSV (one row per step).

**Frozen really means frozen** (the reference left its frozen backbone in train mode): during stage 2's
first ``freeze_epochs`` the RGB-D encoder is in ``eval()`` mode (BatchNorm statistics do not move) and
its parameters have ``requires_grad = False`` (AdamW skips them, weight decay included).

**Distributed** (``torchrun``; gloo on CPU): when a process group is initialised, rank 0's weights and
buffers are broadcast at start and buffers again before every step, each rank takes every
``world``-th sample, and gradients are averaged with ``all_reduce`` before the optimiser step — what
DDP does, done explicitly so that freezing parameters between epochs needs no re-wrapping. Only rank 0
writes checkpoints and metrics. The SupCon loss is per rank (no all-gather across ranks).
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from creste_lab.data.atomic import atomic_save_json, atomic_write_bytes
from creste_lab.encoder.export import load_safetensors
from creste_lab.encoder.losses import (
    depth_ce_loss,
    depth_l1_loss,
    distill_loss,
    dynamic_ce_loss,
    dynamic_class_weights,
    elevation_loss,
    supcon_loss,
)
from creste_lab.encoder.model import CresteEncoder
from creste_lab.encoder.targets import LabelSource, collate

__all__ = ["compute_losses", "train_stage", "dynamic_label_counts", "resolve_dynamic_weights", "set_backbone_frozen", "save_checkpoint", "load_checkpoint", "CheckpointInfo", "latest_checkpoint", "bev_trunk_features", "train_dynamic_head", "dynamic_probabilities", "best_dynamic_threshold", "set_dynamic_threshold"]

log = logging.getLogger(__name__)


def _rank_world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def compute_losses(model: CresteEncoder, batch: dict[str, torch.Tensor], stage: int, generator: torch.Generator | None = None,
                   dynamic_weights: torch.Tensor | None = None) -> dict[str, torch.Tensor]:  # fmt: skip
    """Forward a batch and return every weighted term plus ``"total"``.

    Stage 1: ``0.5·CE_depth + 0.1·SmoothL1(metric depth) + 1.0·MSE(teacher)`` (f_rgbd only).
    Stage 2: ``1·SupCon(static) + 2·dynamic + 2·MSE(teacher) + 0.5·CE_depth + 0.1·SmoothL1 + 3·elevation``.
    With ``cfg.loss.mover_depth`` ≠ 1 the depth terms weight pixels on a mover (``batch["dynamic_mask"]``) by it.
    ``dynamic_weights`` (one per dynamic class) weights the dynamic CE (:func:`resolve_dynamic_weights`).
    """
    cfg = model.cfg
    w, bins = cfg.loss, cfg.rgbd.depth_bins
    terms: dict[str, torch.Tensor] = {}
    if stage == 1:
        out = model.rgbd(batch["rgb"], batch["depth_m"])
        rgbd = out
    else:
        full = model(batch["rgb"], batch["depth_m"], batch["p2p"], teacher=batch["teacher"])
        rgbd = full.rgbd
    pw = None
    if w.mover_depth != 1.0:
        if "dynamic_mask" not in batch:
            raise ValueError("LossWeights.mover_depth != 1 needs samples with a dynamic_mask (a label set with dynamic_image)")
        pw = 1.0 + (w.mover_depth - 1.0) * batch["dynamic_mask"].float()
    terms["depth_ce"] = w.depth_ce * depth_ce_loss(rgbd.depth_logits, batch["depth_label_m"], bins, pixel_weight=pw)
    terms["depth_l1"] = w.depth_l1 * depth_l1_loss(rgbd.depth_m, batch["depth_label_m"], bins, pixel_weight=pw)
    if rgbd.semantic is not None:
        terms["distill"] = (w.distill_stage1 if stage == 1 else w.distill) * distill_loss(rgbd.semantic, batch["teacher"])
    if stage == 2:
        t = cfg.train
        fov = batch["fov_mask"]
        terms["static"] = w.static * supcon_loss(full.bev.static, batch["static_bev"], fov, temperature=t.supcon_temperature,
                                                 max_per_instance=t.supcon_max_per_instance, generator=generator)  # fmt: skip
        if cfg.bev.dynamic_loss == "ce":
            terms["dynamic"] = w.dynamic * dynamic_ce_loss(full.bev.dynamic, batch["dynamic_bev"], fov, class_weights=dynamic_weights)
        else:
            terms["dynamic"] = w.dynamic * supcon_loss(full.bev.dynamic, batch["dynamic_bev"], fov, temperature=t.supcon_temperature,
                                                       max_per_instance=t.supcon_max_per_instance, generator=generator)  # fmt: skip
        terms["elevation"] = w.elevation * elevation_loss(full.bev.elevation, batch["elevation"])
    # ``terms`` always holds the two depth terms, so the sum is a tensor, never ``sum``'s int start value.
    terms["total"] = cast(torch.Tensor, sum(terms.values()))
    return terms


def dynamic_label_counts(source: LabelSource, keys: list[tuple[str, int]], num_classes: int) -> torch.Tensor:
    """(num_classes,) float64 counts of each dynamic class over the FOV cells of ``keys``' labels."""
    counts = torch.zeros(num_classes, dtype=torch.float64)
    for k in keys:
        s = source.load(*k)
        cls = s.dynamic_bev[s.fov_mask.expand_as(s.dynamic_bev)].long()
        if cls.numel() and (cls.min() < 0 or cls.max() >= num_classes):
            raise ValueError(f"{k}: dynamic labels outside [0, {num_classes}): {cls.unique().tolist()}")
        counts += torch.bincount(cls, minlength=num_classes).double()
    return counts


def resolve_dynamic_weights(model: CresteEncoder, source: LabelSource, keys: list[tuple[str, int]]) -> torch.Tensor | None:
    """The dynamic CE class weights of ``model.cfg.train`` (explicit, from label frequencies, or ``None``)."""
    cfg = model.cfg
    if cfg.bev.dynamic_loss != "ce":
        return None
    n = cfg.bev.dynamic_classes
    if cfg.train.dynamic_class_weights is not None:
        w = torch.tensor(cfg.train.dynamic_class_weights, dtype=torch.float32)
        if w.shape != (n,):
            raise ValueError(f"TrainConfig.dynamic_class_weights has {w.numel()} entries, the dynamic head {n} classes")
        return w
    if cfg.train.dynamic_weighting == "none":
        return None
    counts = dynamic_label_counts(source, keys, n)
    w = dynamic_class_weights(counts)
    if cfg.train.dynamic_weighting == "sqrt_frequency":
        w = w.sqrt()
    log.info("dynamic CE: FOV cell counts %s -> class weights %s", counts.long().tolist(), [round(float(x), 3) for x in w])
    return w


def set_backbone_frozen(model: CresteEncoder, frozen: bool) -> None:
    """Freeze (eval mode, no gradients) or release the RGB-D encoder ``f_rgbd``, heads included."""
    for p in model.rgbd.parameters():
        p.requires_grad_(not frozen)
    model.rgbd.train(not frozen and model.training)


# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint's JSON records."""

    stage: int
    epoch: int
    """Epochs of this stage completed."""
    global_step: int
    lr: float
    config: dict


def _ckpt_paths(out_dir: Path, stage: int, epoch: int) -> tuple[Path, Path, Path]:
    base = out_dir / "checkpoints" / f"stage{stage}_epoch{epoch:03d}"
    return base.with_suffix(".model.safetensors"), base.with_suffix(".optim.safetensors"), base.with_suffix(".json")


def save_checkpoint(out_dir: str | Path, model: CresteEncoder, opt: torch.optim.Optimizer, sched, stage: int, epoch: int, global_step: int,
                    extra: dict | None = None) -> Path:  # fmt: skip
    """Write model + optimiser safetensors and a JSON record (atomically; the JSON last). Returns the JSON path.

    ``extra`` (JSON-serialisable) is stored in the record too (e.g. the dynamic class weights used).
    """
    out_dir = Path(out_dir)
    (out_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    pm, po, pj = _ckpt_paths(out_dir, stage, epoch)
    from safetensors.torch import save

    atomic_write_bytes(pm, save({k: v.detach().contiguous().clone() for k, v in model.state_dict().items()}))
    osd = opt.state_dict()
    flat = {f"{i}.{k}": (v if v.ndim else v.reshape(1)).contiguous() for i, st in osd["state"].items() for k, v in st.items()}
    atomic_write_bytes(po, save(flat) if flat else save({"_empty": torch.zeros(1)}))
    rec = {"stage": stage, "epoch": epoch, "global_step": global_step, "lr": opt.param_groups[0]["lr"], "scheduler": sched.state_dict(),
           "param_groups": osd["param_groups"], "config": model.cfg.to_dict(), "model_file": pm.name, "optim_file": po.name, **(extra or {})}  # fmt: skip
    atomic_save_json(pj, rec, indent=1, sort_keys=False)
    return pj


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The JSON of the newest checkpoint (highest stage, then epoch), or ``None``."""
    d = Path(out_dir) / "checkpoints"
    found = sorted(d.glob("stage*_epoch*.json")) if d.is_dir() else []
    return found[-1] if found else None


def load_checkpoint(path: str | Path, model: CresteEncoder, opt: torch.optim.Optimizer | None = None, sched=None) -> CheckpointInfo:
    """Load a checkpoint written by :func:`save_checkpoint` into ``model`` (and ``opt``/``sched`` if given)."""
    path = Path(path)
    rec = json.loads(path.read_text())
    model.load_state_dict(load_safetensors(path.parent / rec["model_file"]))
    if opt is not None and rec["stage"] == _stage_of(opt):
        flat = load_safetensors(path.parent / rec["optim_file"])
        state: dict[int, dict[str, torch.Tensor]] = {}
        for k, v in flat.items():
            if k == "_empty":
                continue
            i, name = k.split(".", 1)
            state.setdefault(int(i), {})[name] = v.reshape(()) if name == "step" else v
        opt.load_state_dict({"state": state, "param_groups": rec["param_groups"]})
        if sched is not None:
            sched.load_state_dict(rec["scheduler"])
    return CheckpointInfo(rec["stage"], rec["epoch"], rec["global_step"], rec["lr"], rec["config"])


def _stage_of(opt: torch.optim.Optimizer) -> int:
    return int(opt.param_groups[0].get("stage", 0))


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


def _batches(keys: list[tuple[str, int]], batch_size: int, epoch: int, seed: int, rank: int, world: int) -> Iterator[list[tuple[str, int]]]:
    g = torch.Generator().manual_seed(seed * 1000 + epoch)
    order = torch.randperm(len(keys), generator=g).tolist()
    n = (len(order) // world) * world or len(order)
    mine = order[:n][rank::world]
    for s in range(0, len(mine), batch_size):
        yield [keys[i] for i in mine[s : s + batch_size]]


def _sync_buffers(model: torch.nn.Module) -> None:
    for b in model.buffers():
        dist.broadcast(b, 0)


def _average_grads(model: torch.nn.Module, world: int) -> None:
    for p in model.parameters():
        if p.requires_grad:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            dist.all_reduce(p.grad, op=dist.ReduceOp.SUM)
            p.grad /= world


def train_stage(
    model: CresteEncoder,
    source: LabelSource,
    out_dir: str | Path,
    *,
    stage: int,
    epochs: int,
    keys: list[tuple[str, int]] | None = None,
    resume: bool = True,
    max_steps: int | None = None,
    progress: bool = True,
) -> dict[str, float]:
    """Train one stage; return the last epoch's mean of every loss term.

    Args:
        model: the encoder (its ``cfg.train`` gives lr, γ, batch size, freeze epochs, seed).
        source: samples and labels.
        out_dir: checkpoints in ``out_dir/checkpoints``, metrics in ``out_dir/metrics.csv``.
        stage: 1 (distillation + depth) or 2 (BEV; backbone frozen for ``freeze_epochs``).
        epochs: epochs of this stage.
        keys: the training (sequence, frame) pairs (default: all of ``source``).
        resume: continue from the newest checkpoint of this stage in ``out_dir``.
        max_steps: stop after this many optimiser steps (tests, smoke runs).
        progress: show tqdm bars (rank 0 only).

    Raises:
        ValueError: on a bad stage or an empty source.
    """
    if stage not in (1, 2):
        raise ValueError(f"train_stage: stage must be 1 or 2, got {stage}")
    keys = list(source.keys()) if keys is None else list(keys)
    if not keys:
        raise ValueError("train_stage: the label source has no samples")
    out_dir = Path(out_dir)
    rank, world = _rank_world()
    t = model.cfg.train
    params = [p for n, p in model.named_parameters() if stage == 2 or n.startswith("rgbd.")]
    opt = torch.optim.AdamW(params, lr=t.lr, weight_decay=t.weight_decay)
    opt.param_groups[0]["stage"] = stage
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=t.lr_gamma)
    start_epoch, step = 0, 0
    ck = latest_checkpoint(out_dir) if resume else None
    if ck is not None:
        info = load_checkpoint(ck, model, opt, sched)
        if info.stage == stage:
            start_epoch, step = info.epoch, info.global_step
        elif info.stage > stage:
            log.info("stage %d already done (checkpoint %s)", stage, ck.name)
            return {}
        log.info("resumed from %s (stage %d, epoch %d)", ck.name, info.stage, info.epoch)
    if world > 1:
        for p in model.state_dict().values():
            dist.broadcast(p, 0)
    gen = torch.Generator().manual_seed(t.seed + 7919 * rank)
    dyn_w = resolve_dynamic_weights(model, source, keys) if stage == 2 else None
    extra = {"dynamic_class_weights": None if dyn_w is None else [float(x) for x in dyn_w]}
    metrics_path = out_dir / "metrics.csv"
    means: dict[str, float] = {}
    for epoch in range(start_epoch, epochs):
        model.train()
        if stage == 1:
            model.rgbd.train()
        frozen = stage == 2 and epoch < t.freeze_epochs
        set_backbone_frozen(model, frozen)
        sums: dict[str, float] = {}
        n = 0
        batches = list(_batches(keys, t.batch_size, epoch, t.seed, rank, world))
        bar = tqdm(batches, desc=f"stage {stage} epoch {epoch + 1}/{epochs}", disable=not progress or rank != 0 or None, leave=False)
        for bkeys in bar:
            batch = collate([source.load(s, f) for s, f in bkeys])
            if world > 1:
                _sync_buffers(model)
            terms = compute_losses(model, batch, stage, gen, dyn_w)
            if not torch.isfinite(terms["total"]):
                raise FloatingPointError(f"stage {stage} step {step}: non-finite loss {({k: float(v) for k, v in terms.items()})}")
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            if world > 1:
                _average_grads(model, world)
            opt.step()
            step += 1
            n += 1
            row = {k: float(v.detach()) for k, v in terms.items()}
            for k, v in row.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.set_postfix(loss=f"{row['total']:.3f}")
            if rank == 0:
                new = not metrics_path.exists()
                metrics_path.parent.mkdir(parents=True, exist_ok=True)
                with open(metrics_path, "a", newline="") as f:
                    wtr = csv.writer(f)
                    cols = ["stage", "epoch", "step", "lr", "frozen", "total", "depth_ce", "depth_l1", "distill", "static", "dynamic", "elevation"]
                    if new:
                        wtr.writerow(cols)
                    wtr.writerow([stage, epoch, step, opt.param_groups[0]["lr"], int(frozen)] + [f"{row.get(c, math.nan):.6g}" for c in cols[5:]])
            if max_steps is not None and step >= max_steps:
                break
        if world > 1:
            _sync_buffers(model)  # BN statistics of rank 0 everywhere, so every rank holds the same model
        sched.step()  # the schedule really steps (the reference's IRL stage never did)
        means = {k: v / max(n, 1) for k, v in sums.items()}
        if rank == 0:
            save_checkpoint(out_dir, model, opt, sched, stage, epoch + 1, step, extra)
        log.info("stage %d epoch %d: %s", stage, epoch + 1, {k: round(v, 4) for k, v in means.items()})
        if max_steps is not None and step >= max_steps:
            break
    set_backbone_frozen(model, False)
    return means


# --------------------------------------------------------------------------------------------
# Dynamic-head refit (stage 3)
# --------------------------------------------------------------------------------------------


@torch.no_grad()
def bev_trunk_features(model: CresteEncoder, source: LabelSource, keys: list[tuple[str, int]], batch_size: int = 4) -> list[dict[str, torch.Tensor]]:
    """Per sample: the shared BEV-encoder features ``l1``, ``l3`` (eval mode), the dynamic labels and the FOV.

    What :meth:`~creste_lab.encoder.bev.BevBackbone.trunk` gives the decoders, cached so a single decoder
    can be trained without re-running f_rgbd, the splat and the BEV encoder every step.
    """
    model.eval()
    rows: list[dict[str, torch.Tensor]] = []
    for s in range(0, len(keys), batch_size):
        samples = [source.load(*k) for k in keys[s : s + batch_size]]
        b = collate(samples)
        out = model.rgbd(b["rgb"], b["depth_m"])
        feats = b["teacher"] if model.cfg.variant == "frozen_teacher" else out.features
        bev, _ = model.splat(out, feats, b["p2p"].to(feats.dtype), b["depth_m"])
        l1, l3 = model.bev_net.trunk(bev)
        for i, smp in enumerate(samples):
            rows.append({"l1": l1[i].clone(), "l3": l3[i].clone(), "dynamic_bev": smp.dynamic_bev.long(), "fov_mask": smp.fov_mask})
    return rows


def train_dynamic_head(
    model: CresteEncoder,
    source: LabelSource,
    out_dir: str | Path,
    *,
    epochs: int,
    keys: list[tuple[str, int]] | None = None,
    lr: float | None = None,
    lr_gamma: float | None = None,
    max_steps: int | None = None,
    progress: bool = True,
) -> dict[str, float]:
    """Stage 3: refit only the dynamic decoder on cached BEV features; every other weight stays as it is.

    After stage 2 at the ``lab`` scale the dynamic head was under-fitted (training IoU ≈ 0.03) while the
    four other outputs were good; more joint epochs cost ~70 s each and could move those. This trains
    ``model.bev_net.dynamic_head`` alone (AdamW, ``cfg.train``'s lr / γ / batch size / seed unless given),
    with the rest of Θ in eval mode and without gradients, so depth, teacher, elevation and static
    outputs are bit-identical to the input model. The shared BEV-encoder features are computed once
    (:func:`bev_trunk_features`), which makes an epoch a few seconds. The class weights come from
    ``cfg.train`` (:func:`resolve_dynamic_weights`; e.g. ``dynamic_weighting="sqrt_frequency"``).

    Checkpoints are written as ``stage3_epochNNN`` (so :func:`latest_checkpoint` and ``load_run`` pick the
    refit model, and :func:`train_stage` treats stages 1–2 as done); the JSON records the class weights
    and the training IoU against the labels (``dynamic_train_iou``, argmax, pooled over FOV cells).
    Resumes from the newest ``stage3`` checkpoint in ``out_dir``. Returns the last epoch's mean loss
    (``"dynamic"``, unweighted CE) and ``"train_iou"``.

    Raises:
        ValueError: the dynamic head is not a CE head, or the source is empty.
    """
    if model.cfg.bev.dynamic_loss != "ce":
        raise ValueError("train_dynamic_head: needs the cross-entropy dynamic head (dynamic_loss='ce')")
    keys = list(source.keys()) if keys is None else list(keys)
    if not keys:
        raise ValueError("train_dynamic_head: the label source has no samples")
    out_dir = Path(out_dir)
    t = model.cfg.train
    head = model.bev_net.dynamic_head
    for p in model.parameters():
        p.requires_grad_(False)
    for p in head.parameters():
        p.requires_grad_(True)
    opt = torch.optim.AdamW(head.parameters(), lr=t.lr if lr is None else lr, weight_decay=t.weight_decay)
    opt.param_groups[0]["stage"] = 3
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=t.lr_gamma if lr_gamma is None else lr_gamma)
    start_epoch, step = 0, 0
    ck = latest_checkpoint(out_dir)
    if ck is not None and json.loads(ck.read_text())["stage"] == 3:
        info = load_checkpoint(ck, model, opt, sched)
        start_epoch, step = info.epoch, info.global_step
        log.info("resumed from %s (stage 3, epoch %d)", ck.name, info.epoch)
    dyn_w = resolve_dynamic_weights(model, source, keys)
    cache = bev_trunk_features(model, source, keys, t.batch_size)
    hw = tuple(cache[0]["dynamic_bev"].shape[-2:])

    def batch_of(idx: list[int]) -> tuple[torch.Tensor, ...]:
        c = [cache[i] for i in idx]
        return tuple(torch.stack([r[k] for r in c]) for k in ("l1", "l3", "dynamic_bev", "fov_mask"))

    def train_iou() -> float:
        head.eval()
        inter = union = 0
        with torch.no_grad():
            for s in range(0, len(cache), 8):
                l1, l3, y, fov = batch_of(list(range(s, min(s + 8, len(cache)))))
                pred = head(l3, l1, hw).argmax(1) > 0
                tt, pp = (y > 0) & fov, pred & fov
                inter, union = inter + int((tt & pp).sum()), union + int((tt | pp).sum())
        return inter / union if union else math.nan

    means: dict[str, float] = {}
    for epoch in range(start_epoch, epochs):
        head.train()
        g = torch.Generator().manual_seed(t.seed * 1000 + 3 * 7919 + epoch)
        order = torch.randperm(len(cache), generator=g).tolist()
        total, n = 0.0, 0
        bar = tqdm(range(0, len(order), t.batch_size), desc=f"stage 3 epoch {epoch + 1}/{epochs}", disable=not progress or None, leave=False)
        for s in bar:
            l1, l3, y, fov = batch_of(order[s : s + t.batch_size])
            loss = dynamic_ce_loss(head(l3, l1, hw), y, fov, class_weights=dyn_w)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step, n, total = step + 1, n + 1, total + float(loss.detach())
            if max_steps is not None and step >= max_steps:
                break
        sched.step()
        means = {"dynamic": total / max(n, 1), "train_iou": train_iou()}
        save_checkpoint(out_dir, model, opt, sched, 3, epoch + 1, step,
                        {"dynamic_class_weights": None if dyn_w is None else [float(x) for x in dyn_w], "dynamic_train_iou": means["train_iou"]})  # fmt: skip
        log.info("stage 3 epoch %d: %s", epoch + 1, {k: round(v, 4) for k, v in means.items()})
        if max_steps is not None and step >= max_steps:
            break
    for p in model.parameters():
        p.requires_grad_(True)
    model.eval()
    return means


@torch.no_grad()
def dynamic_probabilities(model: CresteEncoder, source: LabelSource, keys: list[tuple[str, int]], batch_size: int = 4) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per sample: (P(dynamic) of the FOV cells, their label ``> 0``), from the 2-class CE head in eval mode."""
    from creste_lab.encoder.evaluate import predict

    if model.cfg.bev.dynamic_loss != "ce" or model.cfg.bev.dynamic_classes != 2:
        raise ValueError("dynamic_probabilities: needs the 2-class cross-entropy dynamic head")
    rows = []
    for s in range(0, len(keys), batch_size):
        samples = [source.load(*k) for k in keys[s : s + batch_size]]
        out = predict(model, samples)
        for i, smp in enumerate(samples):
            fov = smp.fov_mask.expand_as(smp.dynamic_bev)
            rows.append((torch.softmax(out.bev.dynamic[i].float(), 0)[1][fov], (smp.dynamic_bev > 0)[fov]))
    return rows


def best_dynamic_threshold(rows: list[tuple[torch.Tensor, torch.Tensor]], thresholds: torch.Tensor | None = None) -> tuple[float, float]:
    """The threshold on P(dynamic) with the highest mean per-sample IoU (samples with a positive, as
    :func:`~creste_lab.encoder.evaluate.evaluate_encoder`) and that IoU; ties go to the higher threshold.

    Example:
        >>> rows = [(torch.tensor([0.9, 0.6, 0.2]), torch.tensor([True, False, False]))]
        >>> best_dynamic_threshold(rows, torch.tensor([0.5, 0.7]))
        (0.7, 1.0)
    """
    th = torch.linspace(0.5, 0.995, 100) if thresholds is None else torch.as_tensor(thresholds, dtype=torch.float32)
    pos = [(p, t) for p, t in rows if t.any()]
    if not pos:
        raise ValueError("best_dynamic_threshold: no sample has a positive cell")
    ious = torch.stack([((p[None] > th[:, None]) & t).sum(1) / ((p[None] > th[:, None]) | t).sum(1) for p, t in pos]).double().mean(0)
    best = int(len(th) - 1 - torch.argmax(ious.flip(0)))
    return round(float(th[best]), 6), float(ious[best])


def set_dynamic_threshold(model: CresteEncoder, threshold: float) -> None:
    """Fold a decision threshold into the dynamic head: afterwards argmax ⇔ the old P(dynamic) > ``threshold``.

    Subtracts ``logit(threshold)`` from the dynamic class's output bias (2-class CE head). This is the
    prior correction for class-weighted training: weights ``w`` shift the learnt log-odds by about
    ``ln(w_1 / w_0)``, so the plain argmax over-predicts the rare class. The logits every consumer sees
    (the reward's ``y_bev`` included) change by that constant; the other heads are untouched.
    """
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"set_dynamic_threshold: threshold must be in (0, 1), got {threshold}")
    if model.cfg.bev.dynamic_loss != "ce" or model.cfg.bev.dynamic_classes != 2:
        raise ValueError("set_dynamic_threshold: needs the 2-class cross-entropy dynamic head")
    bias = model.bev_net.dynamic_head.proj.bias
    if bias is None:
        raise ValueError("set_dynamic_threshold: the dynamic head's output projection has no bias to shift")
    with torch.no_grad():
        bias[1] -= math.log(threshold / (1.0 - threshold))
