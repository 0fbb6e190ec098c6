"""The five stage scripts (thesis 3.1.1-3.1.5) as modules, for the programs that drive them: the runner
(`worldmodels.run`), the estimate (`worldmodels.estimate`) and the comparison over seeds.

The scripts live at the top of a checkout, not in the installed package (`test` and `model` are no
names to install; `test` would shadow the standard library's), so they are loaded by their files.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
SECTIONS = {"random_rollouts": "3.1.1", "vision": "3.1.2", "model": "3.1.3", "controller": "3.1.4",
            "test": "3.1.5"}
SCRIPTS = {"random_rollouts": "random_rollouts.py", "vision": "vision.py", "model": "model.py",
           "controller": "controller.py", "test": "test.py"}


def load_stage(stage: str) -> ModuleType | None:
    """The stage script as a module (it lives at the top of the checkout), or None if absent."""
    path = ROOT / SCRIPTS[stage]
    if not path.is_file():
        return None
    name = f"_stage_{stage}"  # not the script's own name: `test` would shadow the standard library's
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def flags_taken(accepted: set[str], flags: list[str]) -> tuple[list[str], list[str]]:
    """Split `flags` into those an evaluation takes and the others (each flag with its values): the
    stages' own (--snapshot_interval, --rollouts_from, ...) mean nothing to it."""
    taken, others, keep = [], [], False
    for item in flags:
        if item.startswith("--"):
            name = item[2:].split("=")[0]
            keep = name in accepted or (name.startswith("no-") and name[3:] in accepted)  # --no-gpu
        (taken if keep else others).append(item)
    return taken, others
