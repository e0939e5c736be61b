"""Export the inference model (no training-only heads) with its input contract recorded in the artefact.

An export is a folder with ``model.safetensors`` (weights without the semantic distillation head,
which inference never uses — the reference traced it anyway) and ``contract.json``: the encoder
config, the pipeline preset, and the input contract (image size, channel order and units, depth units,
the feature-grid ``p2p`` of the calibration it was exported with, the feature stride, the BEV grid and
the output channels of ``y_bev``). :func:`load_exported` rebuilds the model and checks inputs against it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from creste_lab.config import PipelineConfig
from creste_lab.data.atomic import atomic_save_json, atomic_write_bytes
from creste_lab.encoder.config import EncoderConfig
from creste_lab.encoder.model import CresteEncoder, feature_p2p
from creste_lab.geometry import pitched_camera_mount
from creste_lab.types import Calibration

__all__ = ["export_encoder", "load_exported", "load_safetensors", "input_contract", "EXPORT_VERSION"]

log = logging.getLogger(__name__)

EXPORT_VERSION = 1
"""Bumped when the artefact layout changes."""


def input_contract(model: CresteEncoder, pipeline: PipelineConfig, calib: Calibration | None = None) -> dict:
    """The JSON-serialisable input/output contract of ``model``."""
    cam, g = pipeline.camera, model.grid
    ds = model.cfg.rgbd.feature_downsample
    c: dict[str, dict[str, Any]] = {
        "image": {"height_px": cam.height_px, "width_px": cam.width_px, "layout": "B 3 H W", "channel_order": "RGB",
                  "dtype": "float32", "range": [0.0, 1.0], "rectified": True},
        "depth": {"layout": "B 1 H W", "units": "metres", "no_return": 0.0, "required": model.rgbd.use_depth,
                  "source": "single-scan LiDAR projected with the nearest return per pixel"},
        "p2p": {"layout": "B 4 4", "maps": "[u*d, v*d, d, 1] at feature-pixel centres (u = col + 0.5) -> LiDAR xyz (m)",
                "feature_downsample": ds, "feature_hw": [cam.height_px // ds, cam.width_px // ds]},
        "teacher": {"required": model.cfg.variant == "frozen_teacher", "channels": model.cfg.rgbd.teacher_channels},
        "bev_grid": dataclasses.asdict(g),
        "outputs": {"y_bev": ["static"] * model.cfg.bev.static_dim + ["dynamic"] * model.cfg.bev.dynamic_channels
                    + ["elevation_min_m", "elevation_height_m"]
                    + ["semantic"] * (model.cfg.rgbd.teacher_channels if model.cfg.semantic_in_y_bev else 0),
                    "depth_m": "B h w metres"},
    }  # fmt: skip
    if calib is not None:
        c["p2p"]["matrix"] = feature_p2p(calib, ds).tolist()
    return c


def export_encoder(model: CresteEncoder, pipeline: PipelineConfig, out_dir: str | Path, calib: Calibration | None = None) -> Path:
    """Write ``model.safetensors`` (semantic head dropped unless ``y_bev`` carries it) and ``contract.json``.

    With ``calib`` the contract records the rig that calibration implies (its camera's offset and pitch, e.g. a
    camera generated with ``--camera-height-m``) instead of the preset's, so the runtime and the closed-loop
    simulator build the camera the encoder was trained on; a mount the rig model cannot describe keeps the preset's
    rig, with a warning.
    """
    if calib is not None:
        mount = pitched_camera_mount(calib.T_cam_lidar)
        if mount is None:
            log.warning("export_encoder: the calibration's camera is not a pitched mount the rig describes; the contract "
                        "keeps preset %r's rig (a simulator would render another camera than this one)", pipeline.name)
        else:
            rig = dataclasses.replace(pipeline.rig, camera_offset_m=mount[0], camera_pitch_deg=mount[1])
            if rig != pipeline.rig:
                log.info("export_encoder: the calibration's camera is mounted at %s m, pitch %.2f deg (preset %r: %s m, "
                         "%.2f deg); the contract records the calibration's", rig.camera_offset_m, rig.camera_pitch_deg,
                         pipeline.name, pipeline.rig.camera_offset_m, pipeline.rig.camera_pitch_deg)  # fmt: skip
                pipeline = dataclasses.replace(pipeline, rig=rig)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    keep_sem = model.cfg.semantic_in_y_bev
    sd = {k: v.detach().contiguous().clone() for k, v in model.state_dict().items()
          if keep_sem or not k.startswith("rgbd.semantic_head.")}  # fmt: skip
    atomic_write_bytes(out / "model.safetensors", save(sd))
    rec = {"export_version": EXPORT_VERSION, "encoder_config": model.cfg.to_dict(), "pipeline": pipeline.to_dict(),
           "contract": input_contract(model, pipeline, calib),
           "dropped": [] if keep_sem else ["rgbd.semantic_head (distillation only)"]}  # fmt: skip
    atomic_save_json(out / "contract.json", rec, indent=1, sort_keys=False)
    return out


def load_safetensors(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a ``.safetensors`` file (on the CPU).

    Raises:
        FileNotFoundError: the file is missing.
        ValueError: the file is not a readable safetensors file (truncated, empty, another format), naming it.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"safetensors file not found: {p}")
    try:
        return load_file(p)
    except (SafetensorError, OSError) as e:
        raise ValueError(f"{p}: not a readable safetensors file ({e}); truncated or overwritten? write it again") from e


def load_exported(path: str | Path) -> tuple[CresteEncoder, dict]:
    """Rebuild an exported model in eval mode; returns it and the contract.

    Raises:
        FileNotFoundError: ``contract.json`` or ``model.safetensors`` is missing.
        ValueError: either file is unreadable or does not fit the other (the message names the file).
    """
    path = Path(path)
    cpath, wpath = path / "contract.json", path / "model.safetensors"
    if not cpath.is_file():
        raise FileNotFoundError(f"encoder export: {cpath} not found (is {path} an export folder?)")
    try:
        rec = json.loads(cpath.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{cpath}: not valid JSON ({e})") from e
    if not isinstance(rec, dict) or rec.get("export_version") != EXPORT_VERSION:
        raise ValueError(f"{cpath}: export version {rec.get('export_version') if isinstance(rec, dict) else None} != {EXPORT_VERSION}")
    missing = [k for k in ("encoder_config", "pipeline", "contract") if k not in rec]
    if "contract" in rec:
        missing += [f"contract.{k}" for k in ("image", "p2p", "outputs") if k not in rec["contract"]]
    if missing:
        raise ValueError(f"{cpath}: missing {missing} (written by export_encoder)")
    try:
        cfg = EncoderConfig.from_dict(rec["encoder_config"])
        cfg = dataclasses.replace(cfg, rgbd=dataclasses.replace(cfg.rgbd, pretrained=False, trunk_weights=None))
        model = CresteEncoder(cfg, PipelineConfig.from_dict(rec["pipeline"]))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{cpath}: invalid encoder_config / pipeline ({type(e).__name__}: {e})") from e
    if not cfg.semantic_in_y_bev:
        model.rgbd.semantic_head = None  # distillation only
    try:
        model.load_state_dict(load_safetensors(wpath))
    except RuntimeError as e:  # missing/unexpected keys, shape mismatches
        raise ValueError(f"{wpath}: does not fit the encoder described by {cpath} ({e})") from e
    model.eval()
    return model, rec["contract"]

