"""A small untrained encoder export for the sample's ``lab`` camera and a reward network on its ``y_bev``."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from creste_lab.config import get_preset
from creste_lab.data.coda import CodaDataset
from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
from creste_lab.encoder.config import BevBackboneConfig, RgbdConfig, SplatConfig, encoder_config
from creste_lab.encoder.export import export_encoder
from creste_lab.encoder.model import CresteEncoder
from creste_lab.reward.config import get_reward_preset
from creste_lab.reward.msfcn import MultiScaleFCN
from creste_lab.reward.train import save_checkpoint


@pytest.fixture(scope="session")
def exports(tmp_path_factory) -> tuple[Path, Path]:
    """(encoder export, reward checkpoint) folders; narrow widths so a frame takes tens of milliseconds."""
    root = tmp_path_factory.mktemp("exports")
    torch.manual_seed(0)
    pipeline = get_preset("lab")
    cfg = dataclasses.replace(
        encoder_config("lab"),
        rgbd=RgbdConfig(pretrained=False, feature_channels=16, decoder_channels=16, depth_hidden=16, semantic_hidden=16, teacher_channels=8),
        splat=SplatConfig(channels=8, height_embedding=8),
        bev=BevBackboneConfig(widths=(8, 16, 16), decoder_channels=16, static_dim=8),
    )
    enc = CresteEncoder(cfg, pipeline).eval()
    # Non-trivial BatchNorm statistics, so eval-mode outputs vary across the map.
    with torch.no_grad():
        for m in enc.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    export_encoder(enc, pipeline, root / "encoder", CodaDataset(sample_root()).calibration(SAMPLE_SEQUENCE))
    n = len(json.loads((root / "encoder" / "contract.json").read_text())["contract"]["outputs"]["y_bev"])
    save_checkpoint(MultiScaleFCN(n, get_reward_preset("lab").msfcn).eval(), root / "reward")
    return root / "encoder", root / "reward"
