"""Test-wide settings: quick mode for notebooks and CLIs, a headless matplotlib."""

import os

os.environ.setdefault("CRESTE_LAB_FAST", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_collection_modifyitems(config, items):
    """Every notebook counts as slow: ``pytest -m "not slow"`` is the quick inner loop (README)."""
    import pytest

    for item in items:
        if str(item.fspath).endswith(".ipynb"):
            item.add_marker(pytest.mark.slow)
