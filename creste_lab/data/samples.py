"""Locate the small pre-generated sample sequence (``data_samples/`` at the repository root).

The sample is read-only for every command: outputs that would otherwise go beside a dataset (label
sets, annotation stores) go under :data:`OUTPUTS_ROOT` when the dataset is the sample.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["sample_root", "is_sample_root", "SAMPLE_SEQUENCE", "OUTPUTS_ROOT"]

SAMPLE_SEQUENCE = "0"
"""The sequence name inside ``data_samples/``."""

OUTPUTS_ROOT = Path("creste_lab_outputs")
"""Folder (relative to the working directory) of the commands' default outputs."""

_BUNDLED = Path(__file__).resolve().parents[2] / "data_samples"


def sample_root() -> Path:
    """The sample dataset folder: ``$CRESTE_LAB_SAMPLES`` if set, else ``data_samples/`` beside the package.

    Raises:
        FileNotFoundError: with the command that regenerates it, if it is missing.
    """
    env = os.environ.get("CRESTE_LAB_SAMPLES")
    root = Path(env) if env else _BUNDLED
    if not (root / "manifest.json").is_file():
        raise FileNotFoundError(
            f"sample data not found at {root} (no manifest.json); regenerate it with "
            "`creste-lab sim generate --out data_samples` or set CRESTE_LAB_SAMPLES"
        )
    return root


def is_sample_root(root: str | os.PathLike[str]) -> bool:
    """Whether ``root`` is the sample folder (the bundled one or ``$CRESTE_LAB_SAMPLES``) or inside it.

    Example:
        >>> is_sample_root(sample_root()), is_sample_root("/tmp")
        (True, False)
    """
    r = Path(root).resolve()
    samples = [_BUNDLED] + ([Path(os.environ["CRESTE_LAB_SAMPLES"])] if os.environ.get("CRESTE_LAB_SAMPLES") else [])
    return any(r == s.resolve() or s.resolve() in r.parents for s in samples)
