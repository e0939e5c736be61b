"""Annotation store: names that would leave the store are refused; concurrent appends keep every label."""

from __future__ import annotations

import multiprocessing as mp

import numpy as np
import pytest

from creste_lab.reward.annotations import BAD, GOOD, Annotation, AnnotationStore
from creste_lab.viz.drawing import append_trajectory

EXPERT = np.stack([np.linspace(0, 3, 10), np.zeros(10)], -1)


@pytest.mark.parametrize("name", [".", "..", "...", "a/b", ""])
def test_exception_names_outside_the_store(tmp_path, name) -> None:
    store = AnnotationStore(tmp_path / "store")
    with pytest.raises(ValueError, match="invalid key"):
        store.path(name, 0)
    with pytest.raises(ValueError, match="sequence"):
        store.save(Annotation(name, 0, (EXPERT, EXPERT + [0, 1]), np.array([GOOD, BAD])))
    assert not any(tmp_path.glob("*.json")) and not any(tmp_path.glob("store/*.json"))  # nothing written outside a sequence folder


def test_dotted_names_inside_a_name_are_fine(tmp_path) -> None:
    store = AnnotationStore(tmp_path)
    assert store.path("kamppi.r000", 3) == tmp_path / "kamppi.r000" / "000003.json"


def _append_many(root: str, worker: int, n: int) -> None:
    store = AnnotationStore(root)
    for k in range(n):
        append_trajectory(store, "s", 0, EXPERT, EXPERT + [0.0, 1.0 + worker + k / n], bad=bool(k % 2), annotator=f"w{worker}")


def test_concurrent_appends_keep_every_label(tmp_path) -> None:
    """Two processes appending to one sample: all 2 × 60 trajectories are kept (the expert stays first)."""
    n = 60
    ctx = mp.get_context("spawn" if "fork" not in mp.get_all_start_methods() else "fork")
    procs = [ctx.Process(target=_append_many, args=(str(tmp_path), w, n)) for w in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    ann = AnnotationStore(tmp_path).load("s", 0)
    assert len(ann.trajectories) == 1 + 2 * n
    np.testing.assert_array_equal(ann.expert, EXPERT)
    assert int(ann.labels.sum()) == n  # half of each worker's appends are bad
    assert [p.name for p in tmp_path.rglob("*") if p.is_file()] == ["000000.json"]  # no lock or temporary file is left
