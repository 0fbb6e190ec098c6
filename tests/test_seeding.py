"""The registry of seed keys: no two uses can draw the same numbers, and the code uses no other keys."""

import ast
from pathlib import Path

import numpy as np

from worldmodels.core import seeding

ROOT = Path(__file__).resolve().parents[1]
DRAWS = {"generator", "int_seed", "seed_sequence", "trial_setup"}


def project_files() -> list[Path]:
    return sorted([*ROOT.glob("*.py"), *(ROOT / "worldmodels").rglob("*.py"), *(ROOT / "bench").glob("*.py")])


def test_no_key_is_another_keys_prefix():
    """A key followed by its items is a draw's whole key: if one key were a prefix of another, the
    first key's items could spell the second and two uses would draw the same numbers."""
    keys = list(seeding.KEYS.items())
    assert len(keys) >= 20 and all(isinstance(k, tuple) and k for _, k in keys)
    for name, key in keys:
        for other, value in keys:
            if name != other:
                assert value[:len(key)] != key, f"{name} {key} is a prefix of {other} {value}"
    assert {key[0] for _, key in keys} <= {seeding.RANDOM_ROLLOUTS, seeding.VISION, seeding.MODEL,
                                             seeding.CONTROLLER, seeding.TEST}


def test_a_key_and_its_items_make_the_seed_sequence():
    seq = seeding.seed_sequence(7, seeding.PAIR_TRIALS, 3, 4)
    assert seq.entropy == 7 and seq.spawn_key == (*seeding.PAIR_TRIALS, 3, 4)
    a, b = seeding.generator(7, seeding.MODEL_BATCHES, 2), np.random.default_rng(seq)
    assert a.integers(1 << 30) != b.integers(1 << 30)  # other keys, other numbers
    assert seeding.generator(7, seeding.MODEL_BATCHES, 2).integers(1 << 30) == \
        np.random.default_rng(np.random.SeedSequence(7, spawn_key=(*seeding.MODEL_BATCHES, 2))).integers(1 << 30)


def key_argument_problems(path: Path, root: Path = ROOT) -> list[str]:
    """Every draw in `path` whose key is not a name of the registry (`seeding.NAME`), or a parameter
    `key` passed on by a helper that takes one."""
    problems = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None
        if name not in DRAWS or len(node.args) < 2:
            continue
        if name != "trial_setup" and not (isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name)
                                          and func.value.id == "seeding"):
            continue  # another module's generator (torch's, NumPy's)
        key = node.args[1]
        named = (isinstance(key, ast.Attribute) and isinstance(key.value, ast.Name) and key.value.id == "seeding"
                 and key.attr in seeding.KEYS)
        if not named and not (isinstance(key, ast.Name) and key.id == "key"):
            problems.append(f"{path.relative_to(root)}:{node.lineno}: {ast.unparse(key)}")
    return problems


def test_every_draw_of_the_code_uses_a_key_of_the_registry():
    problems = [p for path in project_files() for p in key_argument_problems(path)]
    assert not problems, problems
    used = {node.attr for path in project_files() for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "seeding"}
    assert set(seeding.KEYS) <= used, f"keys nobody uses: {sorted(set(seeding.KEYS) - used)}"


def test_the_check_sees_a_bare_key(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("from worldmodels.core import seeding\nrng = seeding.generator(0, (4, 1), 2)\n"
                   "ok = seeding.generator(0, seeding.CONTROLLER_X0)\n")
    assert key_argument_problems(bad, tmp_path) == ["bad.py:2: (4, 1)"]
