"""Shared fixtures: the repository root on sys.path (the stage scripts live there) and small helpers."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
# The runner's estimate before each stage times a second of the stage's code: tests of the runner
# would spend minutes on it. tests/test_estimate.py turns it on where it is what is tested.
os.environ.setdefault("WORLDMODELS_ESTIMATE", "0")


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    """A fresh --data_dir."""
    return tmp_path / "data"


def interrupted_then_resumed(monkeypatch, module, function: str, call: int, run):
    """Run `run()` with `module.function` raising KeyboardInterrupt at its `call`-th call (a Ctrl-C
    in the middle of the work), then `run()` again unpatched; return the second run's result."""
    real = getattr(module, function)
    calls = {"n": 0}

    def interrupting(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == call:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(module, function, interrupting)
    with pytest.raises(KeyboardInterrupt):
        run()
    monkeypatch.undo()
    return run()


def assert_same_arrays(a: dict, b: dict) -> None:
    """Two loaded `.npz` artefacts hold the same arrays (their settings aside)."""
    import numpy as np

    assert set(a) == set(b)
    for key in a:
        if key != "settings":
            assert np.array_equal(a[key], b[key]), key


@pytest.fixture(autouse=True)
def _release_stage_locks():
    """A stage run in the test's process keeps its folder's lock until the process ends; tests run many."""
    yield
    from worldmodels.core.layout import release_locks

    release_locks()
