"""``creste-lab`` out of the box: one-line errors, ``--debug``, no folder left by a failed run, the sample untouched."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

import creste_lab.labels.writer as label_writer
import creste_lab.sim.generate as sim_generate
from creste_lab.cli import main
from creste_lab.data.atomic import created_dir_cleanup
from creste_lab.data.samples import OUTPUTS_ROOT, is_sample_root, sample_root
from creste_lab.labels.pipeline import LabelError
from creste_lab.labels.writer import default_label_dir


@pytest.fixture(autouse=True)
def _plain_environment(monkeypatch):
    """No debug switch and no torchrun rank from the caller's shell."""
    monkeypatch.delenv("CRESTE_LAB_DEBUG", raising=False)
    monkeypatch.delenv("RANK", raising=False)


def _cli(*args: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """The console script in a fresh interpreter (what a user sees on the terminal)."""
    full_env = dict(os.environ) | (env or {})
    return subprocess.run([sys.executable, "-m", "creste_lab.cli", *args], cwd=cwd, env=full_env, capture_output=True,
                          text=True, timeout=120)  # fmt: skip


def _exit_code(argv: list[str]) -> int | str | None:
    with pytest.raises(SystemExit) as e:
        main(argv)
    return e.value.code


# --- one clear line, or the traceback on request ------------------------------------------------


def test_error_is_one_line_without_traceback(tmp_path):
    r = _cli("sim", "generate", "--area", "nowhere", "--out", "new/run", cwd=tmp_path)
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("creste-lab sim generate: error: unknown area 'nowhere'; valid areas: kamppi")
    assert list(tmp_path.iterdir()) == []  # nothing created, not even the parent


@pytest.mark.parametrize("where", ["first", "last", "env"])
def test_debug_shows_the_traceback(tmp_path, where):
    cmd = ["sim", "generate", "--area", "nowhere", "--out", "run"]
    args = {"first": ["--debug", *cmd], "last": [*cmd, "--debug"], "env": cmd}[where]
    r = _cli(*args, cwd=tmp_path, env={"CRESTE_LAB_DEBUG": "1"} if where == "env" else None)
    assert r.returncode == 1  # the uncaught exception's status
    assert "Traceback (most recent call last)" in r.stderr
    assert "ValueError: unknown area 'nowhere'" in r.stderr
    assert "error: unknown area" not in r.stderr  # the traceback replaces the one-line form
    assert not (tmp_path / "run").exists()


def test_debug_propagates_in_process(tmp_path):
    with pytest.raises(ValueError, match="unknown area 'nowhere'"):
        main(["sim", "generate", "--debug", "--area", "nowhere", "--out", str(tmp_path / "run")])


def test_unexpected_exception_names_its_type(tmp_path, monkeypatch, capsys):
    def broken(spec, out, **_):
        raise KeyError("route")

    monkeypatch.setattr(sim_generate, "generate_sequence", broken)
    assert _exit_code(["sim", "generate", "--out", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert "creste-lab sim generate: error: KeyError: 'route' (--debug shows the traceback)" in err


def test_tyro_usage_errors_and_help_are_unchanged(capsys):
    assert _exit_code(["sim", "generate", "--no-such-option", "1"]) == 2
    assert _exit_code(["sim", "generate", "--help"]) == 0
    assert "--num-frames" in capsys.readouterr().out
    assert _exit_code(["--debug"]) == 2  # only the flag: the usage, as with no arguments
    assert "--debug" in capsys.readouterr().out
    assert _exit_code(["sim"]) == 2
    assert "creste-lab: sim needs one of generate, verify, areas" in capsys.readouterr().err


# --- a failed run leaves nothing behind -----------------------------------------------------------


def _fail_after_writing(exc: BaseException):
    def fake(spec, out, **_):
        (Path(out) / "sim_gt").mkdir(parents=True)
        (Path(out) / "sim_gt" / "half.npz").write_bytes(b"partial")
        raise exc

    return fake


def test_failed_generate_removes_the_folders_it_created(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sim_generate, "generate_sequence", _fail_after_writing(OSError(28, "No space left on device")))
    assert _exit_code(["sim", "generate", "--out", str(tmp_path / "a" / "b" / "run")]) == 1
    assert "error: [Errno 28] No space left on device" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # run/ and the parents a/, a/b/ it made


def test_interrupt_exits_130_and_cleans_up(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sim_generate, "generate_sequence", _fail_after_writing(KeyboardInterrupt()))
    assert _exit_code(["sim", "generate", "--out", str(tmp_path / "run")]) == 130
    assert capsys.readouterr().err.strip() == "creste-lab sim generate: interrupted"
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("content", ["empty", "user file"])
def test_pre_existing_folder_is_never_removed(tmp_path, monkeypatch, content):
    out = tmp_path / "mine"
    out.mkdir()
    if content == "user file":
        (out / "notes.txt").write_text("keep me")
    monkeypatch.setattr(sim_generate, "generate_sequence", _fail_after_writing(ValueError("bad")))
    assert _exit_code(["sim", "generate", "--out", str(out)]) == 1
    assert out.is_dir()
    if content == "user file":
        assert (out / "notes.txt").read_text() == "keep me"
    # a real failure too (unknown area, before anything is written)
    assert _exit_code(["sim", "generate", "--area", "nowhere", "--out", str(out)]) == 1
    assert out.is_dir()


def test_cleanup_keeps_resumable_work_and_successful_exits(tmp_path):
    keep = tmp_path / "train"
    with pytest.raises(RuntimeError), created_dir_cleanup(keep, keep_if_any=("checkpoints/*.json",)):
        (keep / "checkpoints").mkdir(parents=True)
        (keep / "checkpoints" / "epoch001.json").write_text("{}")
        raise RuntimeError("killed in epoch 2")
    assert (keep / "checkpoints" / "epoch001.json").is_file()

    ok = tmp_path / "verify"
    with pytest.raises(SystemExit), created_dir_cleanup(ok):
        ok.mkdir()
        raise SystemExit(0)
    assert ok.is_dir()

    shared = tmp_path / "shared"
    (shared / "other").mkdir(parents=True)
    with pytest.raises(ValueError), created_dir_cleanup(shared / "new" / "run"):
        (shared / "new" / "run").mkdir(parents=True)
        (shared / "new" / "sibling.txt").write_text("written meanwhile by someone else")
        raise ValueError("bad")
    assert not (shared / "new" / "run").exists() and (shared / "new" / "sibling.txt").is_file()  # non-empty parent kept
    assert (shared / "other").is_dir()


def test_failed_labels_run_removes_its_folder_but_keeps_finished_keyframes(tmp_path, monkeypatch, capsys):
    def fails_early(root, *, out, **_):
        Path(out).mkdir(parents=True)
        (Path(out) / "config.json").write_text("{}")
        raise LabelError(f"{root}: no sequences found (need 2d_rect/ and 3d_raw/ folders)")

    monkeypatch.setattr(label_writer, "write_labels", fails_early)
    assert _exit_code(["labels", str(tmp_path / "data"), "--out", str(tmp_path / "labels")]) == 1
    assert "creste-lab labels: error: " in (err := capsys.readouterr().err) and "no sequences found" in err
    assert not (tmp_path / "labels").exists()

    def fails_late(root, *, out, **_):
        (Path(out) / "0" / "labels").mkdir(parents=True)
        (Path(out) / "0" / "labels" / "5.npz").write_bytes(b"done")
        raise LabelError("frame 10: no LiDAR points")

    monkeypatch.setattr(label_writer, "write_labels", fails_late)
    assert _exit_code(["labels", str(tmp_path / "data"), "--out", str(tmp_path / "labels")]) == 1
    assert (tmp_path / "labels" / "0" / "labels" / "5.npz").is_file()  # a rerun resumes from here


# --- outputs never go into the bundled sample ------------------------------------------------------


@pytest.fixture
def captured_label_out(monkeypatch):
    """Replace the label writer by one that records the dataset and output folder it was given."""
    calls: list[tuple[Path, Path]] = []

    def record(root, *, out, **_):
        calls.append((Path(root), Path(out)))
        return Path(out)

    monkeypatch.setattr(label_writer, "write_labels", record)
    return calls


@pytest.mark.parametrize("argv", [["labels"], ["labels", "SAMPLE"], ["labels", "--root", "SAMPLE"]])
def test_labels_default_output_is_not_inside_the_sample(captured_label_out, argv, capsys):
    sample = sample_root()
    main([str(sample) if a == "SAMPLE" else a for a in argv])
    (root, out), = captured_label_out
    assert is_sample_root(root)
    assert out == OUTPUTS_ROOT / "labels" / "lab"
    assert not is_sample_root(out) and sample.resolve() not in out.resolve().parents
    assert f"labels: {out}" in capsys.readouterr().out


def test_labels_positional_root_for_own_data(captured_label_out, tmp_path):
    main(["labels", str(tmp_path), "--preset", "paper"])
    assert captured_label_out == [(tmp_path, tmp_path / "creste_labels" / "paper")]  # beside the user's own data
    assert default_label_dir(tmp_path, "lab") == tmp_path / "creste_labels" / "lab"


def test_labels_positional_and_root_must_agree(captured_label_out, tmp_path, capsys):
    assert _exit_code(["labels", str(tmp_path / "a"), "--root", str(tmp_path / "b")]) == 1
    assert "give one" in capsys.readouterr().err and captured_label_out == []


def test_labels_data_is_the_same_option_as_root(captured_label_out, tmp_path):
    main(["labels", "--data", str(tmp_path)])
    assert captured_label_out == [(tmp_path, tmp_path / "creste_labels" / "lab")]


def test_consistent_names_keep_the_old_ones_as_aliases(monkeypatch, tmp_path):
    """``evaluate --out`` and ``run --data`` are the names; ``--out-dir`` and ``--path`` still reach the same field."""
    import creste_lab.commands.runtime as rt
    import creste_lab.eval.commands as ev

    seen = []
    monkeypatch.setattr(ev, "run_comparison", lambda out, **kw: seen.append(("evaluate", Path(out))))
    for flag in ("--out", "--out-dir"):
        main(["evaluate", flag, str(tmp_path / flag), "--areas", "kamppi", "--methods", "geometric"])
    assert seen == [("evaluate", tmp_path / "--out"), ("evaluate", tmp_path / "--out-dir")]
    with pytest.raises(SystemExit, match="needs --data BAG"):
        rt.run(source="bag", out=tmp_path / "r")


def test_distill_options_need_the_distill_method(tmp_path, capsys):
    code = _exit_code(["train-runtime-weights", "--method", "irl", "--frame-norm", "--out", str(tmp_path / "w")])
    assert code == 1 and "--frame-norm go with --method distill" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_view_default_store_is_not_inside_the_sample(tmp_path):
    from creste_lab.viz.inspector import default_store_root

    store = default_store_root(sample_root())
    assert store == OUTPUTS_ROOT / "view" / "counterfactuals" and not is_sample_root(store)
    assert default_store_root(tmp_path) == tmp_path / "counterfactuals"
