"""train_encoder end to end at one step per stage: its options reach the checkpoint and the export."""

from __future__ import annotations

import json

import pytest


@pytest.mark.slow
def test_train_encoder_records_lift_and_semantic_channels_in_the_export(tmp_path):
    from creste_lab.data.samples import sample_root
    from creste_lab.encoder.commands import load_run, train_encoder
    from creste_lab.encoder.export import load_exported

    run = train_encoder(sample_root(), tmp_path / "run", preset="lab", stage1_epochs=1, stage2_epochs=1, max_steps=1,
                        lift_depth="lidar", semantic_in_y_bev=True, progress=False)  # fmt: skip
    model = load_run(run)
    assert model.cfg.splat.lift_depth == "lidar" and model.cfg.semantic_in_y_bev and model.cfg.semantic_lift == "ground"
    rec = json.loads((run / "export" / "contract.json").read_text())
    names = rec["contract"]["outputs"]["y_bev"]
    assert names.count("semantic") == model.cfg.rgbd.teacher_channels and rec["dropped"] == []
    exported, _ = load_exported(run / "export")
    assert exported.rgbd.semantic_head is not None and exported.cfg == model.cfg.replace(
        rgbd=exported.cfg.rgbd)  # the export loads without the ImageNet trunk file, otherwise the same settings
