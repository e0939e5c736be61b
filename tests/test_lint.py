"""The code passes the project's lint rules (``[tool.ruff.lint]`` in ``pyproject.toml``: pyflakes, pycodestyle's errors,
import order, pyupgrade, Google-style docstrings on the package) and its type check (``[tool.mypy]``: the whole
package)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_finds_nothing():
    out = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "creste_lab", "tests", "benchmarks"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert "No module named ruff" not in out.stderr, "ruff is a dev dependency: pip install -e '.[dev]'"
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]


@pytest.mark.slow
def test_mypy_finds_nothing_in_the_package():
    out = subprocess.run([sys.executable, "-m", "mypy", "--no-incremental", "--config-file", "pyproject.toml"], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)  # fmt: skip
    assert "No module named mypy" not in out.stderr, "mypy is a dev dependency: pip install -e '.[dev]'"
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
