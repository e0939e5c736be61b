"""CODa readers on corrupted copies of the sample: each bad file is refused with its name (and line)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from creste_lab.data.coda import CodaDataset, CodaFormatError, read_scan, read_timestamps
from creste_lab.data.samples import SAMPLE_SEQUENCE, sample_root
from creste_lab.runtime.sources import coda_frames


@pytest.fixture
def root(tmp_path: Path) -> Path:
    dst = tmp_path / "coda"
    shutil.copytree(sample_root(), dst, ignore=shutil.ignore_patterns("sim_gt", "creste_labels"))
    return dst


def test_exception_zero_byte_image_names_the_file(root: Path) -> None:
    ds = CodaDataset(root)
    img, _ = ds._paths(SAMPLE_SEQUENCE, 1)
    img.write_bytes(b"")
    with pytest.raises(CodaFormatError, match=rf"{img.name}.*empty"):
        ds.image(SAMPLE_SEQUENCE, 1)
    with pytest.raises(CodaFormatError, match=img.name):
        ds.frame(SAMPLE_SEQUENCE, 1)
    items = list(coda_frames(root, frames=[0, 1, 2]))  # the runtime's source skips it and goes on
    assert [type(i).__name__ for i in items] == ["SensorFrame", "Skipped", "SensorFrame"]
    assert img.name in items[1].reason


def test_exception_float64_sweep_is_not_8_columns(root: Path) -> None:
    ds = CodaDataset(root)
    _, scan = ds._paths(SAMPLE_SEQUENCE, 0)
    pps = ds.expected_points_per_sweep(SAMPLE_SEQUENCE)
    assert pps is not None
    raw = read_scan(scan, points_per_sweep=pps, raw=True)
    scan.write_bytes(raw[:, :4].astype(np.float64).tobytes())  # same slots, written as float64: 32 bytes a row
    with pytest.raises(CodaFormatError, match=rf"{scan.name}.*4 or 5 float32 columns.*float64"):
        read_scan(scan, points_per_sweep=pps)
    for cols in (6, 16):  # any other column count is refused too, as the message says
        scan.write_bytes(np.zeros((pps, cols), np.float32).tobytes())
        with pytest.raises(CodaFormatError, match="4 or 5 float32 columns"):
            read_scan(scan, points_per_sweep=pps)
    scan.write_bytes(np.zeros((pps, 5), np.float32).tobytes())
    assert read_scan(scan, points_per_sweep=pps, raw=True).shape == (pps, 5)


@pytest.mark.parametrize(
    ("text", "line", "what"),
    [("1.0\n2.0\nnan\n4.0\n", 3, "NaN or inf"), ("1.0\n2.0\ninf\n", 3, "NaN or inf"),
     ("1.0\n3.0\n2.0\n", 3, "not after"), ("1.0\n1.0\n", 2, "not after")],
)  # fmt: skip
def test_exception_bad_timestamps_name_file_and_line(tmp_path: Path, text: str, line: int, what: str) -> None:
    p = tmp_path / "0.txt"
    p.write_text(text)
    with pytest.raises(CodaFormatError, match=rf"{p.name}, line {line}: .*{what}"):
        read_timestamps(p)


def test_timestamps_known_values(tmp_path: Path) -> None:
    p = tmp_path / "0.txt"
    p.write_text("1.5\n1.6\n\n")
    np.testing.assert_array_equal(read_timestamps(p), [1.5, 1.6])


def test_exception_bad_timestamps_in_the_dataset(root: Path) -> None:
    ds = CodaDataset(root)
    p = ds.layout.timestamps(SAMPLE_SEQUENCE)
    lines = p.read_text().splitlines()
    lines[4] = "nan"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(CodaFormatError, match=rf"{p.name}, line 5"):
        ds.frame(SAMPLE_SEQUENCE, 0)
