"""CLI-facing functions of the encoder (the lead registers them as ``creste-lab train-encoder``)."""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

import torch
import torch.distributed as dist

from creste_lab.config import get_preset
from creste_lab.encoder.config import EncoderConfig, encoder_config
from creste_lab.encoder.evaluate import evaluate_encoder
from creste_lab.encoder.export import export_encoder
from creste_lab.encoder.model import CresteEncoder
from creste_lab.encoder.targets import DYNAMIC_DILATION_M, GroundTruthLabels, LabelSetLabels, LabelSource, TeacherFrom
from creste_lab.encoder.train import latest_checkpoint, load_checkpoint, train_stage

if TYPE_CHECKING:  # presets.py imports creste_lab.encoder.config
    from creste_lab.presets import PresetConfig

__all__ = ["train_encoder", "export_encoder_settings", "load_run", "evaluate_runs", "format_table", "TABLE_METRICS"]

log = logging.getLogger(__name__)


class _TrainOverrides(TypedDict, total=False):
    """The :class:`~creste_lab.encoder.config.TrainConfig` fields :func:`train_encoder` may override."""

    batch_size: int
    freeze_epochs: int
    lr_gamma: float


def train_encoder(
    data: str | Path,
    out: str | Path,
    *,
    preset: str = "lab",
    variant: str = "rgbd",
    labels: str | Path | None = None,
    sequences: list[str] | None = None,
    stage1_epochs: int | None = None,
    stage2_epochs: int | None = None,
    splat_mode: str = "soft",
    dynamic_loss: str = "ce",
    batch_size: int | None = None,
    freeze_epochs: int | None = None,
    lr_gamma: float | None = None,
    dynamic_weighting: str = "frequency",
    mover_depth_weight: float = 1.0,
    dynamic_class_weights: tuple[float, ...] | None = None,
    lift_depth: str = "predicted",
    semantic_in_y_bev: bool = False,
    semantic_lift: str = "ground",
    max_steps: int | None = None,
    resume: bool = True,
    export: bool = True,
    progress: bool = True,
) -> Path:
    """Train the perceptual encoder (stage 1, then stage 2) on a CODa-layout dataset and export it.

    Runs the same under ``torchrun --nproc_per_node=N`` (gloo on CPU): the process group is created
    from the ``torchrun`` environment, and only rank 0 writes.

    Args:
        data: dataset root (CODa layout; e.g. ``data_samples`` or a generated folder).
        out: run folder: ``checkpoints/``, ``metrics.csv``, ``export/``.
        preset: pipeline preset (``lab`` or ``paper``); image size and BEV grid come from it.
        variant: ``rgbd`` (ours), ``rgb`` (no depth input) or ``frozen_teacher`` (teacher features fed in).
        labels: a label-set folder from ``creste-lab labels`` (keyframes only); default: the embedded
            world's ground truth with the pseudo-teacher (see :mod:`creste_lab.encoder.targets`).
        sequences: sequences to train on (default: all).
        stage1_epochs: distillation + depth epochs (default: the preset's).
        stage2_epochs: BEV epochs (default: the preset's; the first ``freeze_epochs`` keep f_rgbd frozen).
        splat_mode: ``soft`` (expected-depth bilinear splat, the reference) or ``distribution`` (LSS lift).
        dynamic_loss: ``ce`` or ``supcon``.
        batch_size: samples per step and process (default: the preset's).
        freeze_epochs: stage-2 epochs with f_rgbd frozen (default: the preset's).
        lr_gamma: exponential LR decay per epoch (default: the preset's, the reference's 0.98).
        dynamic_weighting: dynamic CE class weights: ``frequency`` (``1/ln(1.02 + f)`` from the training
            labels), ``sqrt_frequency`` (their square root, milder) or ``none``.
        mover_depth_weight: factor on the depth losses of pixels on a mover (``LossWeights.mover_depth``;
            1 = the paper; needs a label set, whose ``dynamic_image`` marks the movers).
        dynamic_class_weights: explicit dynamic CE class weights, one per class (overrides
            ``dynamic_weighting``).
        lift_depth: ``predicted`` (the depth head's, the paper) or ``lidar`` (the LiDAR return where a
            feature pixel has one, the prediction elsewhere; ``SplatConfig.lift_depth``).
        semantic_in_y_bev: append the semantic head (brought to the grid as ``semantic_lift`` says) to the exported
            ``y_bev`` (``EncoderConfig.semantic_in_y_bev``; training is the same, only the export's output changes).
        semantic_lift: how those channels reach the grid: ``ground`` (every cell reads the semantic map where its
            ground is seen) or ``splat`` (as ``z_rgbd``); ``EncoderConfig.semantic_lift``.
        max_steps: stop each stage after this many steps (smoke runs).
        resume: continue from the newest checkpoint in ``out``.
        export: write the inference model and its input contract to ``out/export``.
        progress: tqdm bars.

    Returns:
        The run folder.

    Raises:
        ValueError: unknown preset, variant, splat mode or loss; an empty dataset.
        MissingLabelError: a sample's labels are missing.
    """
    from creste_lab.presets import preset_config

    tree = preset_config(preset)
    pipeline = tree.pipeline
    cfg = encoder_config(tree, variant)
    overrides: _TrainOverrides = {}  # only the ones given; the rest stay the preset's
    if batch_size is not None:
        overrides["batch_size"] = batch_size
    if freeze_epochs is not None:
        overrides["freeze_epochs"] = freeze_epochs
    if lr_gamma is not None:
        overrides["lr_gamma"] = lr_gamma
    cfg = dataclasses.replace(
        cfg,
        semantic_in_y_bev=semantic_in_y_bev,
        semantic_lift=semantic_lift,
        splat=dataclasses.replace(cfg.splat, mode=splat_mode, lift_depth=lift_depth),
        bev=dataclasses.replace(cfg.bev, dynamic_loss=dynamic_loss),
        loss=dataclasses.replace(cfg.loss, mover_depth=mover_depth_weight),
        train=dataclasses.replace(
            cfg.train, dynamic_weighting=dynamic_weighting, dynamic_class_weights=dynamic_class_weights, **overrides
        ),
    )
    out = Path(out)
    own_group = False
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
        own_group = True
    try:
        source: LabelSource
        if labels is None:
            source = GroundTruthLabels(data, pipeline, teacher_channels=cfg.rgbd.teacher_channels,
                                       feature_downsample=cfg.rgbd.feature_downsample, sequences=sequences, seed=cfg.train.seed)
        else:
            source = LabelSetLabels(data, labels, pipeline, teacher_channels=cfg.rgbd.teacher_channels,
                                    feature_downsample=cfg.rgbd.feature_downsample, sequences=sequences)
        torch.manual_seed(cfg.train.seed)
        model = CresteEncoder(cfg, pipeline)
        e1 = cfg.train.stage1_epochs if stage1_epochs is None else stage1_epochs
        e2 = cfg.train.stage2_epochs if stage2_epochs is None else stage2_epochs
        train_stage(model, source, out, stage=1, epochs=e1, resume=resume, max_steps=max_steps, progress=progress)
        train_stage(model, source, out, stage=2, epochs=e2, resume=resume, max_steps=max_steps, progress=progress)
        rank = dist.get_rank() if dist.is_initialized() else 0
        if export and rank == 0:
            first = source.keys()[0][0]
            export_encoder(model, pipeline, out / "export", source.ds.calibration(first))
    finally:
        if own_group:
            dist.destroy_process_group()
    return out


def export_encoder_settings(export: str | Path, out: str | Path, *, semantic_lift: str = "ground") -> Path:
    """Write an encoder export again with other inference-only settings, its weights byte for byte unchanged.

    The one such setting is how the appended semantic channels reach the grid (``EncoderConfig.semantic_lift``): it
    has no weights and no training loss, so the same trained network can be exported either way. The result is
    loaded back before this returns.

    Args:
        export: an encoder export folder (``contract.json`` + ``model.safetensors``).
        out: the new export folder (must not be ``export``).
        semantic_lift: ``splat`` or ``ground``.

    Returns:
        ``out``.

    Raises:
        ValueError: ``out`` is ``export``; an unknown setting; an export without semantic channels.
        FileNotFoundError: ``export`` is not an export folder.
    """
    import json
    import shutil

    from creste_lab.data.atomic import atomic_save_json
    from creste_lab.encoder.config import SEMANTIC_LIFTS
    from creste_lab.encoder.export import load_exported

    src, dst = Path(export), Path(out)
    if src.resolve() == dst.resolve():
        raise ValueError(f"export_encoder_settings: out {dst} is the export itself; write to a new folder")
    if semantic_lift not in SEMANTIC_LIFTS:
        raise ValueError(f"export_encoder_settings: semantic_lift must be one of {SEMANTIC_LIFTS}, got {semantic_lift!r}")
    model, _ = load_exported(src)  # validates the source
    if not model.cfg.semantic_in_y_bev:
        raise ValueError(f"export_encoder_settings: {src} has no semantic channels in y_bev (semantic_in_y_bev is off)")
    rec = json.loads((src / "contract.json").read_text())
    rec["encoder_config"]["semantic_lift"] = semantic_lift
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "model.safetensors", dst / "model.safetensors")
    atomic_save_json(dst / "contract.json", rec, indent=1, sort_keys=False)
    load_exported(dst)
    log.info("wrote %s: %s with semantic_lift=%s", dst, src, semantic_lift)
    return dst


TABLE_METRICS = ("depth_absrel", "teacher_cosine", "elevation_mae_m", "static_ari", "dynamic_iou", "dynamic_iou_pooled")
"""The issue's table columns, in order (see :func:`creste_lab.encoder.evaluate.sample_metrics`)."""


def load_run(run: str | Path | None, *, preset: str | PresetConfig = "lab", variant: str = "rgbd") -> CresteEncoder:
    """The newest checkpoint of a run folder, or (``run=None``) the untrained network of ``preset``/``variant``.

    ``preset`` is a name or a :class:`~creste_lab.presets.PresetConfig`. The untrained network is what training
    starts from (seed of the preset's ``TrainConfig``; the ImageNet trunk loaded, every other weight at its
    initialisation). A checkpoint is built with the encoder settings it records, on the pipeline of ``preset`` when
    the checkpoint names that preset (else on the named preset's).
    """
    from creste_lab.presets import preset_config

    tree = preset_config(preset)
    if run is None:
        cfg = encoder_config(tree, variant)
        torch.manual_seed(cfg.train.seed)
        return CresteEncoder(cfg, tree.pipeline).eval()
    ck = latest_checkpoint(run)
    if ck is None:
        raise FileNotFoundError(f"{run}: no checkpoint under {Path(run) / 'checkpoints'}")
    import json

    cfg = EncoderConfig.from_dict(json.loads(ck.read_text())["config"])
    cfg = dataclasses.replace(cfg, rgbd=dataclasses.replace(cfg.rgbd, pretrained=False, trunk_weights=None))
    model = CresteEncoder(cfg, tree.pipeline if cfg.preset == tree.name else get_preset(cfg.preset))
    info = load_checkpoint(ck, model)
    log.info("loaded %s (stage %d, epoch %d, step %d)", ck, info.stage, info.epoch, info.global_step)
    return model.eval()


def evaluate_runs(
    runs: dict[str, str | Path | None],
    data: str | Path,
    labels: str | Path,
    *,
    preset: str | PresetConfig = "lab",
    against: str = "ground_truth",
    sequences: list[str] | None = None,
    dynamic_dilation_m: float = DYNAMIC_DILATION_M,
) -> dict[str, dict[str, float]]:
    """Evaluate several runs on a held-out dataset; return ``{name: metrics}``.

    Args:
        runs: name → run folder (``None`` = the untrained ``rgbd`` network).
        data: held-out dataset root.
        labels: its label set (``creste-lab labels``; labelled with the *training* PCA basis, so the
            teacher target is in the space the students were trained to predict).
        preset: pipeline preset (a name or a :class:`~creste_lab.presets.PresetConfig`).
        against: ``"ground_truth"`` (the embedded world's depth, instances, dynamic cells and elevation,
            with the label set's teacher target) or ``"labels"`` (everything from the label set).
        sequences: restrict to these sequences.
        dynamic_dilation_m: dilation of the dynamic target, metres each way (the reference's, by default;
            0 = the bare LiDAR cells of the movers).
    """
    if against not in ("ground_truth", "labels"):
        raise ValueError(f"evaluate_runs: against must be 'ground_truth' or 'labels', got {against!r}")
    from creste_lab.presets import preset_config

    tree = preset_config(preset)
    pipeline = tree.pipeline
    results: dict[str, dict[str, float]] = {}
    sources: dict[int, LabelSource] = {}
    for name, run in runs.items():
        model = load_run(run, preset=tree)
        K = model.cfg.rgbd.teacher_channels
        if K not in sources:
            ls = LabelSetLabels(data, labels, pipeline, teacher_channels=K, sequences=sequences, dynamic_dilation_m=dynamic_dilation_m)
            if against == "labels":
                sources[K] = ls
            else:
                sources[K] = TeacherFrom(GroundTruthLabels(data, pipeline, teacher_channels=K, sequences=sequences, dynamic_dilation_m=dynamic_dilation_m), ls)
        results[name] = evaluate_encoder(model, sources[K])
        log.info("%s: %s", name, results[name])
    return results


def format_table(results: dict[str, dict[str, float]], metrics: tuple[str, ...] = TABLE_METRICS) -> str:
    """A Markdown table of :func:`evaluate_runs`' results (one row per run)."""
    lines = ["| model | " + " | ".join(metrics) + " |", "|---" * (len(metrics) + 1) + "|"]
    for name, m in results.items():
        lines.append(f"| {name} | " + " | ".join("n/a" if m.get(k) != m.get(k) else f"{m[k]:.3f}" for k in metrics) + " |")
    return "\n".join(lines)
