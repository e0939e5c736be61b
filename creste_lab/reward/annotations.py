"""The counterfactual annotation store: labels per (sequence, frame), versioned JSON, atomic writes.

Layout: ``{root}/{sequence}/{frame:06d}.json``, one file per annotated sample, schema
``creste_lab.counterfactual_annotation`` version :data:`SCHEMA_VERSION`::

    {
      "schema": "creste_lab.counterfactual_annotation",
      "version": 1,
      "sequence": "kamppi_r000",          # the sample's sequence key
      "frame": 40,                        # the sample's frame key
      "frame_of_reference": "ego",        # trajectories in the ego frame of that frame
      "units": "m",
      "trajectories": [[[x, y], ...], ...],   # index 0 = the expert; then the candidates (may be ragged)
      "labels": [0, 1, 0, ...],           # 0 = acceptable, 1 = counterfactual (bad); labels[0] must be 0
      "annotator": "simulated" | "human:<name>",
      "method": "paper" | "reference" | "drawn",
      "pose_xyyaw": [x, y, yaw],          # world pose of the ego frame (optional, null if unknown)
      "reasons": [[], ["road"], ...]      # optional per-trajectory reasons
    }

This replaces the reference app's pickles (``{seq}/{frame}.pkl``, reference §5.2): plain JSON, a
schema tag and version, keys by (sequence, frame) rather than list position, the expert protected
from being marked bad. Writes go through :func:`creste_lab.data.atomic.atomic_save_json`, so a file is
either its old or its complete new version; readers skip the hidden temporary files of killed writers.
Writers of a sequence hold an exclusive ``flock`` on its folder (no lock file is left in the store), so
a read-modify-write (:meth:`AnnotationStore.update`) by two processes loses nothing.
A person's labels (the next issue's UI) land in the same store with ``annotator = "human:…"``.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from creste_lab.data.atomic import atomic_save_json, is_temp_file

__all__ = ["SCHEMA", "SCHEMA_VERSION", "GOOD", "BAD", "Annotation", "AnnotationStore", "severity_levels"]

SCHEMA = "creste_lab.counterfactual_annotation"
"""Schema tag of every annotation file."""
SCHEMA_VERSION = 1
"""Current schema version; readers reject newer versions."""
GOOD = 0
"""Label of an acceptable trajectory (the reference's rank 0)."""
BAD = 1
"""Label of a counterfactual the operator rejects (the reference's rank > 0)."""

_NAME_RE = re.compile(r"^(?!\.+$)[A-Za-z0-9_.\-]+$")
"""A sequence key: letters, digits, ``_ . -``, but not only dots (``.`` and ``..`` would leave the store)."""


@dataclass(frozen=True)
class Annotation:
    """Labelled trajectories of one sample: the expert first, then the candidates."""

    sequence: str
    """Sequence key (letters, digits, ``_ . -``)."""
    frame: int
    """Frame key, ≥ 0."""
    trajectories: tuple[np.ndarray, ...]
    """(K_i, 2) float64 ego-frame paths in metres; index 0 is the expert."""
    labels: np.ndarray
    """(N,) int8, :data:`GOOD` or :data:`BAD`, one per trajectory; ``labels[0] == GOOD``."""
    annotator: str = "simulated"
    """Who labelled: ``"simulated"`` or ``"human:<name>"``."""
    method: str = "paper"
    """How the candidates were made (``"paper"``, ``"reference"``, ``"drawn"``)."""
    pose_xyyaw: np.ndarray | None = None
    """(3,) world pose of the ego frame, or None."""
    reasons: tuple[tuple[str, ...], ...] = field(default_factory=tuple)
    """Optional per-trajectory reasons (empty, or one tuple per trajectory)."""

    def __post_init__(self) -> None:
        if not isinstance(self.sequence, str) or not _NAME_RE.match(self.sequence):
            raise ValueError(f"Annotation.sequence must be a non-empty name of [A-Za-z0-9_.-], not only dots, got {self.sequence!r}")
        if not isinstance(self.frame, (int, np.integer)) or self.frame < 0:
            raise ValueError(f"Annotation.frame must be an integer >= 0, got {self.frame!r}")
        trajs = tuple(np.asarray(t, dtype=np.float64) for t in self.trajectories)
        object.__setattr__(self, "trajectories", trajs)
        if len(trajs) < 2:
            raise ValueError(
                f"Annotation {self.sequence}/{self.frame}: empty annotation — need the expert and at least one "
                f"candidate, got {len(trajs)} trajectories"
            )
        for i, t in enumerate(trajs):
            if t.ndim != 2 or t.shape[1] != 2 or len(t) < 2 or not np.all(np.isfinite(t)):
                raise ValueError(f"Annotation.trajectories[{i}]: expected a finite (K >= 2, 2) path, got {t.shape}")
        labels = np.asarray(self.labels)
        if labels.shape != (len(trajs),):
            raise ValueError(f"Annotation.labels: expected ({len(trajs)},) one per trajectory, got {labels.shape}")
        if not np.all(np.isin(labels, (GOOD, BAD))):
            raise ValueError(f"Annotation.labels must be {GOOD} (acceptable) or {BAD} (counterfactual), got {labels.tolist()}")
        if labels[0] != GOOD:
            raise ValueError("Annotation.labels[0]: the expert (trajectory 0) cannot be marked as a counterfactual")
        object.__setattr__(self, "labels", labels.astype(np.int8))
        if self.pose_xyyaw is not None:
            p = np.asarray(self.pose_xyyaw, dtype=np.float64)
            if p.shape != (3,):
                raise ValueError(f"Annotation.pose_xyyaw must be (3,), got {p.shape}")
            object.__setattr__(self, "pose_xyyaw", p)
        if self.reasons and len(self.reasons) != len(trajs):
            raise ValueError(f"Annotation.reasons: expected {len(trajs)} entries or none, got {len(self.reasons)}")

    @property
    def key(self) -> tuple[str, int]:
        """(sequence, frame)."""
        return (self.sequence, int(self.frame))

    @property
    def expert(self) -> np.ndarray:
        """(K, 2) the expert path."""
        return self.trajectories[0]

    @property
    def bad(self) -> tuple[np.ndarray, ...]:
        """The trajectories labelled :data:`BAD` (the counterfactuals training uses)."""
        return tuple(t for t, lab in zip(self.trajectories, self.labels) if lab == BAD)

    @property
    def trajectory_reasons(self) -> tuple[tuple[str, ...], ...]:
        """One tuple of reasons per trajectory (all empty when the annotation gives none)."""
        return self.reasons if self.reasons else ((),) * len(self.labels)

    def to_json(self) -> dict:
        """The versioned JSON document (see the module docstring)."""
        return {
            "schema": SCHEMA, "version": SCHEMA_VERSION, "sequence": self.sequence, "frame": int(self.frame),
            "frame_of_reference": "ego", "units": "m",
            "trajectories": [t.tolist() for t in self.trajectories], "labels": self.labels.tolist(),
            "annotator": self.annotator, "method": self.method,
            "pose_xyyaw": None if self.pose_xyyaw is None else self.pose_xyyaw.tolist(),
            "reasons": [list(r) for r in self.reasons],
        }  # fmt: skip

    @classmethod
    def from_json(cls, doc: dict, *, source: str = "<json>") -> Annotation:
        """Parse and validate a document.

        Raises:
            ValueError: on a wrong schema tag, a newer version, missing keys or invalid content.
        """
        if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
            raise ValueError(f"{source}: not a {SCHEMA} document")
        version = doc.get("version")
        if not isinstance(version, int) or version > SCHEMA_VERSION or version < 1:
            raise ValueError(f"{source}: unsupported schema version {version!r} (this reader knows 1..{SCHEMA_VERSION})")
        missing = [k for k in ("sequence", "frame", "trajectories", "labels") if k not in doc]
        if missing:
            raise ValueError(f"{source}: missing keys {missing}")
        try:
            return cls(
                sequence=doc["sequence"], frame=doc["frame"], trajectories=tuple(np.asarray(t, dtype=np.float64) for t in doc["trajectories"]),
                labels=np.asarray(doc["labels"]), annotator=doc.get("annotator", "unknown"), method=doc.get("method", "unknown"),
                pose_xyyaw=None if doc.get("pose_xyyaw") is None else np.asarray(doc["pose_xyyaw"]),
                reasons=tuple(tuple(r) for r in doc.get("reasons", [])),
            )  # fmt: skip
        except ValueError as e:
            raise ValueError(f"{source}: {e}") from e


def severity_levels(ann: Annotation, reason_levels: Mapping[str, float] | None = None) -> np.ndarray:
    """(N,) the operator's severity of each trajectory of ``ann``: 0 for a :data:`GOOD` one, and for a :data:`BAD`
    one the largest level among its reasons (``reason_levels``, e.g. ``{"costly": 1, "road": 2}``; an unlisted
    reason, no reason, or ``reason_levels=None`` counts 1), at least 1.

    Example:
        >>> a = Annotation("s", 0, (np.zeros((2, 2)), np.ones((2, 2)), np.ones((2, 2))), np.array([GOOD, BAD, BAD]),
        ...                reasons=((), ("costly",), ("costly", "road")))
        >>> severity_levels(a, {"costly": 1, "road": 2}).tolist()
        [0.0, 1.0, 2.0]
    """
    levels = reason_levels or {}
    return np.asarray([0.0 if lab != BAD else max([float(levels.get(r, 1)) for r in why] + [1.0])
                       for lab, why in zip(ann.labels, ann.trajectory_reasons, strict=True)])  # fmt: skip


class AnnotationStore:
    """A folder of :class:`Annotation` files keyed by (sequence, frame)."""

    def __init__(self, root: str | Path) -> None:
        """Open (not create) a store rooted at ``root``; the folder is made on the first save."""
        self.root = Path(root)

    def path(self, sequence: str, frame: int) -> Path:
        """File of one key: ``root/sequence/{frame:06d}.json``."""
        if not isinstance(sequence, str) or not _NAME_RE.match(sequence) or frame < 0:
            raise ValueError(f"AnnotationStore: invalid key ({sequence!r}, {frame}): the sequence must be a name of "
                             "[A-Za-z0-9_.-] that is not only dots")  # fmt: skip
        return self.root / sequence / f"{int(frame):06d}.json"

    @contextlib.contextmanager
    def locked(self, sequence: str, frame: int) -> Iterator[Path]:
        """Hold the exclusive lock of a key's sequence folder (blocking until other writers release it); yields the key's file."""
        p = self.path(sequence, frame)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(p.parent, os.O_RDONLY)  # the folder itself is the lock: atomic renames replace files, not it
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield p
        finally:
            os.close(fd)  # releases the lock

    def save(self, ann: Annotation) -> Path:
        """Write (or replace) an annotation atomically, under its key's lock."""
        with self.locked(*ann.key) as p:
            return atomic_save_json(p, ann.to_json())

    def update(self, sequence: str, frame: int, change: Callable[[Annotation | None], Annotation]) -> Annotation:
        """Read-modify-write one key under its lock: save ``change(old)`` (``old`` is None without one); return it.

        Raises:
            ValueError: ``change`` returned an annotation of another key, or the stored file is corrupt.
        """
        with self.locked(sequence, frame) as p:
            new = change(self.load(sequence, frame) if p.is_file() else None)
            if new.key != (sequence, int(frame)):
                raise ValueError(f"AnnotationStore.update: got an annotation of {new.key} for {(sequence, int(frame))}")
            atomic_save_json(p, new.to_json())
            return new

    def load(self, sequence: str, frame: int) -> Annotation:
        """Read one annotation.

        Raises:
            KeyError: if there is none for the key.
            ValueError: if the file is corrupt or has an unsupported schema.
        """
        p = self.path(sequence, frame)
        if not p.is_file():
            raise KeyError(f"no annotation for ({sequence!r}, {frame}) in {self.root}")
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: corrupt annotation file ({e})") from e
        ann = Annotation.from_json(doc, source=str(p))
        if ann.key != (sequence, int(frame)):
            raise ValueError(f"{p}: holds key {ann.key}, expected {(sequence, int(frame))}")
        return ann

    def __contains__(self, key: tuple[str, int]) -> bool:
        return self.path(*key).is_file()

    def keys(self) -> list[tuple[str, int]]:
        """Every (sequence, frame) in the store, sorted (temporary files ignored)."""
        out: list[tuple[str, int]] = []
        if not self.root.is_dir():
            return out
        for seq_dir in sorted(p for p in self.root.iterdir() if p.is_dir()):
            for f in sorted(seq_dir.glob("*.json")):
                if is_temp_file(f) or not f.stem.isdigit():
                    continue
                out.append((seq_dir.name, int(f.stem)))
        return out

    def __iter__(self) -> Iterator[Annotation]:
        for k in self.keys():
            yield self.load(*k)

    def __len__(self) -> int:
        return len(self.keys())

    def load_many(self, keys: Sequence[tuple[str, int]]) -> dict[tuple[str, int], Annotation]:
        """The annotations of the keys that have one."""
        return {k: self.load(*k) for k in keys if k in self}
