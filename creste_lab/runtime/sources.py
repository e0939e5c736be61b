"""Frame sources of the runtime: a CODa-layout folder, a ROS bag (:mod:`creste_lab.runtime.bag`); the embedded world
renders a third one on the fly (``live_frames`` of the simulator's ``generate`` module).

A source is any iterable of :class:`SensorFrame` and :class:`Skipped` items, in time order. A
:class:`Skipped` item stands for a frame the source could not assemble — a dropped LiDAR message, an
undecodable image, a corrupt file — with the reason; the runner reports it and keeps going.

Example:
    >>> from creste_lab.data.samples import sample_root, SAMPLE_SEQUENCE
    >>> items = list(coda_frames(sample_root(), frames=[0, 1]))
    >>> [(type(i).__name__, i.frame) for i in items]
    [('SensorFrame', 0), ('SensorFrame', 1)]
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from creste_lab.data.coda import CodaDataset
from creste_lab.types import SensorFrame

__all__ = ["Skipped", "SourceItem", "coda_frames"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Skipped:
    """A frame the source could not deliver (or the runner refused), with why."""

    sequence: str
    """Sequence (or bag) name."""
    frame: int
    """Frame index, or the message counter of the source."""
    timestamp_s: float
    """Time of the frame (NaN when unknown)."""
    reason: str
    """What was wrong, in words."""


SourceItem = SensorFrame | Skipped
"""What a source yields."""


def coda_frames(root: str | Path, sequences: Sequence[str] | None = None, frames: Iterable[int] | None = None) -> Iterator[SourceItem]:
    """Frames of a CODa-layout folder, sequence by sequence, in frame order.

    A frame whose image or LiDAR sweep is missing (a dropped message) or malformed is yielded as
    :class:`Skipped`; frames present in only one of ``2d_rect/`` and ``3d_raw/`` count as dropped.

    Args:
        root: dataset root.
        sequences: only these sequences (default: all).
        frames: only these frame indices (default: all).

    Raises:
        FileNotFoundError: ``root`` does not exist.
    """
    ds = CodaDataset(root)
    if not ds.root.is_dir():
        raise FileNotFoundError(f"coda_frames: no dataset folder at {ds.root}")
    seqs = list(sequences) if sequences else ds.sequences()
    wanted = None if frames is None else set(int(f) for f in frames)
    for seq in seqs:
        have = set(ds.frames(seq))
        missing = ds.unpaired_frames(seq)
        for f in sorted(have | set(missing)):
            if wanted is not None and f not in wanted:
                continue
            if f in missing:
                what = "LiDAR sweep" if missing[f] == "sweep" else "camera image"
                yield Skipped(seq, f, float("nan"), f"{what} missing (dropped message) in {ds.root}/{seq}")
                continue
            try:
                yield ds.frame(seq, f)
            except (ValueError, OSError) as e:  # CodaFormatError is a ValueError
                yield Skipped(seq, f, float("nan"), f"{type(e).__name__}: {e}")
