"""The label-set writer: resume after a kill gives identical files, shards partition the work, bad inputs fail clearly."""

import dataclasses
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from creste_lab.data.npz import load_npz
from creste_lab.data.samples import sample_root
from creste_lab.labels.pipeline import LabelError, label_config
from creste_lab.labels.writer import LABEL_KEYS, LabelLayout, parse_shard, write_labels

N_FRAMES = 16  # keyframes 0, 5, 10, 15


def _small_dataset(dst: Path) -> Path:
    src = sample_root()
    for sub in ("calibrations", "poses", "timestamps", "meta"):
        shutil.copytree(src / sub, dst / sub)
    for k in range(N_FRAMES):
        for rel in (f"2d_rect/cam0/0/2d_rect_cam0_0_{k}.jpg", f"3d_raw/os1/0/3d_raw_os1_0_{k}.bin"):
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / rel, dst / rel)
    return dst


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return _small_dataset(tmp_path_factory.mktemp("ds"))


@pytest.fixture(scope="module")
def cfg():
    c = label_config("lab")
    return dataclasses.replace(c, static_horizon=2, elevation_horizon=1, pca_components=8,
                               depth=dataclasses.replace(c.depth, accumulate_scans=2),
                               dynamic=dataclasses.replace(c.dynamic, motion_offset=5, ransac_iterations=200))  # fmt: skip


def _run(root, out, cfg, **kw):
    return write_labels(root, out=out, cfg=cfg, teacher_random_seed=0, progress=False, **kw)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def full_run(small, cfg, tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    _run(small, out, cfg, limit=3)
    return out


def test_label_files_have_the_documented_arrays(full_run, cfg):
    lay = LabelLayout(full_run)
    d = load_npz(lay.labels("0", 5), required=LABEL_KEYS)
    assert d["depth_dense_mm"].shape == (256, 306) and d["depth_dense_mm"].dtype == np.uint16
    assert d["teacher_pca"].shape == (8, 64, 76)
    assert d["static_bev"].shape == (128, 128) and d["dynamic_bev"].shape == (3, 128, 128)
    assert d["elevation"].shape == (2, 128, 128) and d["elevation_count"].shape == (128, 128)
    v = d["elevation_count"] >= cfg.elevation_min_points
    assert np.isfinite(d["elevation"][:, v]).all() and np.isinf(d["elevation"][:, ~v]).all()
    assert (d["depth_dense_mm"] > 0).sum() > (d["depth_sparse_mm"] > 0).sum()
    assert d["static_bev"].max() >= 2
    assert not (full_run / "0" / "labels" / "15.npz").exists()  # limit=3


def test_resume_after_kill_is_identical(small, cfg, full_run, tmp_path):
    out = tmp_path / "killed"

    class Killed(Exception):
        pass

    def die_after_first(seq, k):
        raise Killed

    with pytest.raises(Killed):
        _run(small, out, cfg, limit=3, on_frame_done=die_after_first)
    assert len(list((out / "0" / "labels").glob("*.npz"))) == 1
    done = []
    _run(small, out, cfg, limit=3, on_frame_done=lambda s, k: done.append(k))
    assert done == [5, 10]  # frame 0 was skipped
    assert _files(out) == _files(full_run)
    assert not [p for p in out.rglob("*.tmp")]


@pytest.mark.slow
def test_shards_partition_and_agree(small, cfg, full_run, tmp_path):
    out = tmp_path / "sharded"
    seen = []
    for i in range(2):
        _run(small, out, cfg, limit=3, shard=f"{i}/2", on_frame_done=lambda s, k: seen.append(k))
    assert sorted(seen) == [0, 5, 10]
    a, b = _files(out), _files(full_run)
    assert {k: v for k, v in a.items() if "/labels/" in k} == {k: v for k, v in b.items() if "/labels/" in k}
    with pytest.raises(ValueError, match="i/n"):
        parse_shard("2/2")


def test_other_config_in_the_same_folder_is_refused(small, cfg, full_run):
    with pytest.raises(LabelError, match="another configuration"):
        _run(small, full_run, dataclasses.replace(cfg, pca_components=4), limit=1)


def test_frame_without_points_is_a_clear_error(small, cfg, tmp_path):
    ds = _small_dataset(tmp_path / "ds")
    scan = ds / "3d_raw/os1/0/3d_raw_os1_0_0.bin"
    scan.write_bytes(np.zeros(scan.stat().st_size // 4, np.float32).tobytes())
    with pytest.raises(LabelError, match=r"0/0: the LiDAR sweep has no points"):
        _run(ds, tmp_path / "out", cfg, limit=1)


def test_wrong_image_size_is_a_clear_error(small, cfg, tmp_path):
    ds = _small_dataset(tmp_path / "ds")
    img = ds / "2d_rect/cam0/0/2d_rect_cam0_0_0.jpg"
    cv2.imwrite(str(img), cv2.resize(cv2.imread(str(img)), (200, 100)))
    # The dataset reader already refuses it (CodaFormatError, a ValueError naming the file and both sizes).
    with pytest.raises(ValueError, match=r"2d_rect_cam0_0_0.jpg: image is 200.100 px but .* says 306.256"):
        _run(ds, tmp_path / "out", cfg, limit=1)


def test_corrupt_intermediate_is_a_clear_error(small, cfg, full_run, tmp_path):
    out = tmp_path / "c"
    shutil.copytree(full_run, out)
    (out / "0" / "labels" / "10.npz").unlink()
    (out / "0" / "image" / "10.npz").write_bytes(b"not a zip")
    with pytest.raises(LabelError, match="unreadable intermediate"):
        _run(small, out, cfg, limit=3)


def test_command_function_forwards_its_arguments(small):
    from creste_lab.labels.commands import labels

    with pytest.raises(ValueError, match="0 <= i < n"):
        labels(small, shard="3/2")
    with pytest.raises(ValueError, match="unknown preset"):
        labels(small, preset="nope")
    with pytest.raises(ValueError, match="teacher_scale must be > 0"):
        labels(small, teacher_scale=0.0)


def test_command_teacher_scale_reaches_the_label_config(monkeypatch, small, tmp_path):
    import creste_lab.labels.writer as writer
    from creste_lab.labels.commands import labels

    seen = {}

    def fake_write(root, **kw):
        seen.update(kw)
        return kw["out"]

    monkeypatch.setattr(writer, "write_labels", fake_write)
    labels(small, out=tmp_path / "l", teacher_scale=2.0, progress=False)
    assert seen["cfg"].teacher_scale == 2.0
    assert dataclasses.replace(seen["cfg"], teacher_scale=1.0) == label_config("lab")
    labels(small, out=tmp_path / "l", progress=False)
    assert seen["cfg"] is None  # the preset's settings


def test_label_config_refuses_a_preset_it_has_no_settings_for():
    import dataclasses as dc

    from creste_lab.config import get_preset

    assert label_config("paper").pca_components == 128 and label_config("lab").pca_components == 64
    with pytest.raises(ValueError, match="unknown preset 'campus'; valid presets"):
        label_config(dc.replace(get_preset("lab"), name="campus"))
