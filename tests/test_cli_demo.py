"""The README's main command, ``creste-lab demo``, and the CLI around it."""

import subprocess
import sys

import pytest

from creste_lab.cli import main
from creste_lab.demo import run_demo


@pytest.mark.slow
def test_demo_runs_the_whole_chain(tmp_path):
    """Every stage runs (quick settings) and writes its figure; the numbers are sane."""
    res = run_demo(tmp_path, quick=True)
    assert set(res.figures) == {"camera_lidar", "bev_route", "labels", "encoder", "reward", "runtime", "mission"}
    for p in res.figures.values():
        assert p.stat().st_size > 20_000 and p.read_bytes()[:4] == b"\x89PNG"
    s = res.summary
    assert s["data.frames"] >= 60 and s["data.route_length_m"] > 30
    assert s["data.lidar_camera_median_rel_depth_error"] < 0.01
    assert s["labels.keyframes"] >= 1 and s["labels.dense_depth_absrel_vs_truth"] < 0.1
    # the shipped encoder, not an untrained one (≈ 9); 0.63–0.67 for the shipped LiDAR-lift encoder, whose predicted depth
    # only places the features of pixels without a LiDAR return (0.31 for the previous, depth-lift encoder)
    assert s["encoder.depth_absrel"] < 1.0
    assert s["reward.windows"] >= 5 and s["reward.bad_counterfactuals"] >= 1
    assert s["runtime.frames"] == 12 and s["runtime.rate_hz"] > 0
    assert s["mission.creste.perceptions"] >= 5 and s["mission.creste.distance_m"] > 5
    table = (tmp_path / "metrics.md").read_text()
    assert "| mission | creste.interventions |" in table and "| runtime | rate_hz |" in table
    g, c = int(s["mission.geometric.interventions"]), int(s["mission.creste.interventions"])
    noun = "intervention" if c == 1 else "interventions"
    assert f"needed {c} {noun}," in table and f"geometric-only's {g}." in table  # the one-line reading


def test_console_script_demo(tmp_path):
    out = subprocess.run([sys.executable, "-m", "creste_lab.cli", "demo", "--out", str(tmp_path), "--stages", "data"],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "figure camera_lidar" in out.stdout and (tmp_path / "bev_route.png").is_file()
    assert (tmp_path / "metrics.json").is_file()


def test_cli_sim_areas(capsys):
    main(["sim", "areas"])
    out = capsys.readouterr().out
    assert "kamppi" in out and "heldout" in out


def test_cli_rejects_unknown_subcommand():
    with pytest.raises(SystemExit) as e:
        main(["fly"])
    assert e.value.code != 0


def test_demo_missing_data_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("CRESTE_LAB_SAMPLES", str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="creste-lab sim generate"):
        run_demo(tmp_path / "out", stages=("data",))


def test_demo_unknown_stage_is_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown stage 'fly'"):
        run_demo(tmp_path, stages=("fly",))
