"""The layers of the code (README, "Layout"): no import circles, and no arrow running back up.

Every module of `worldmodels/`, `envs/` and `dnc/` and the five stage scripts is read with `ast`, and
each import of a project module, at a module's top or inside a function, is an arrow from the
importing module to the imported one. The packages are layered, bottom to top:

    envs, dnc            the ground: they import nothing of the project but themselves
    worldmodels.core     errors, settings, tags, artefacts, ...
    worldmodels.data     rollouts and what the Vision and the Model train on
    worldmodels.vision   the Vision
    worldmodels.memory   the Model
    worldmodels.control  the Controller and the dream
    worldmodels.pommerman  Pommerman's team
    worldmodels          the programs (`python -m worldmodels.NAME`)
    the stage scripts

A module may import from its own package or from a package below its own, never from one beside or
above it, and the modules of a package import one another without a circle. A project import sits
at the top of its module, where the arrows are seen at once, unless its line says why it waits
(`# lazy: ...`, for a heavy dependency).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ("random_rollouts", "vision", "model", "controller", "test")
PROJECT = ("worldmodels", "envs", "dnc")
LAYERS = {
    "envs": 0, "dnc": 0,
    "worldmodels.core": 1, "worldmodels.data": 2, "worldmodels.vision": 3, "worldmodels.memory": 4,
    "worldmodels.control": 5, "worldmodels.pommerman": 6,
    "worldmodels": 7,  # the programs, beside the packages
    "scripts": 8,
}
LAZY = "# lazy:"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def sources() -> dict[str, Path]:
    """Every module of the project by its dotted name (a stage script by its file's name)."""
    found = {module_name(path): path for root in PROJECT for path in sorted((ROOT / root).rglob("*.py"))}
    found.update({name: ROOT / f"{name}.py" for name in SCRIPTS})
    return found


MODULES = sources()


def package(module: str) -> str:
    """The layer a module belongs to: its package among LAYERS (the scripts are one)."""
    if module in SCRIPTS:
        return "scripts"
    parts = module.split(".")
    if parts[0] == "worldmodels" and len(parts) > 1 and ".".join(parts[:2]) in LAYERS:
        return ".".join(parts[:2])
    return parts[0]


def is_package(module: str) -> bool:
    return MODULES[module].name == "__init__.py"


def imported(module: str, node: ast.Import | ast.ImportFrom) -> list[str]:
    """The project modules an import statement names (a name that is no module: its module or package)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names if alias.name.split(".")[0] in PROJECT]
    if node.level:  # relative: from the importing module's package
        base = module.split(".") if is_package(module) else module.split(".")[:-1]
        base = base[:len(base) - node.level + 1]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    if target.split(".")[0] not in PROJECT:
        return []
    return [f"{target}.{alias.name}" if f"{target}.{alias.name}" in MODULES else target for alias in node.names]


def import_nodes(tree: ast.Module):
    """Every import statement of a module, with whether it sits at the module's top (not in a function
    or class; a module-level `try` or `if` counts as the top)."""
    def visit(node, top: bool):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import | ast.ImportFrom):
                yield child, top
            inner = top and not isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef | ast.Lambda)
            yield from visit(child, inner)

    yield from visit(tree, True)


def graph() -> dict[str, list[tuple[str, int]]]:
    """module -> [(imported module, line)], for every project import of every module."""
    arrows: dict[str, list[tuple[str, int]]] = {}
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(), str(path))
        arrows[module] = [(target, node.lineno) for node, _ in import_nodes(tree)
                          for target in imported(module, node) if target != module]
    return arrows


ARROWS = graph()


def where(module: str, line: int) -> str:
    return f"{MODULES[module].relative_to(ROOT)}:{line}"


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan's algorithm), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for other in edges.get(node, ()):
            if other not in index:
                connect(other)
                low[node] = min(low[node], low[other])
            elif other in stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                other = stack.pop()
                component.append(other)
                if other == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            connect(node)
    return found


def module_edges(keep) -> dict[str, set[str]]:
    return {module: {target for target, _ in arrows if keep(target)} for module, arrows in ARROWS.items()
            if keep(module)}


def test_every_import_names_a_module_of_the_project():
    missing = [f"{where(module, line)}: {target}" for module, arrows in ARROWS.items()
               for target, line in arrows if target not in MODULES]
    assert not missing, "imports of modules that do not exist:\n" + "\n".join(missing)


def test_every_arrow_points_down():
    """A module imports from its own package or from one below it: never beside it, never above it."""
    upward = [f"{where(module, line)}: {package(module)} imports {target} ({package(target)})"
              for module, arrows in ARROWS.items() for target, line in arrows
              if package(target) != package(module) and LAYERS[package(target)] >= LAYERS[package(module)]]
    assert not upward, "imports beside or above the importing package:\n" + "\n".join(upward)


def test_no_circle_between_packages():
    edges: dict[str, set[str]] = {}
    for module, arrows in ARROWS.items():
        edges.setdefault(package(module), set()).update(package(t) for t, _ in arrows if package(t) != package(module))
    assert circles(edges) == []


def test_no_circle_between_the_modules_of_worldmodels_envs_and_the_scripts():
    assert circles(module_edges(lambda module: package(module) != "dnc")) == []


def test_no_circle_between_the_modules_of_dnc():
    assert circles(module_edges(lambda module: package(module) == "dnc")) == []


AREAS = {  # the modules whose project imports must sit at the top, by area
    "worldmodels": lambda module: module.startswith("worldmodels"),
    "envs": lambda module: module.startswith("envs") and not module.startswith("envs.pommerman"),
    "envs.pommerman": lambda module: module.startswith("envs.pommerman"),
    "dnc": lambda module: module.startswith("dnc"),
    "scripts": lambda module: module in SCRIPTS,
}


@pytest.mark.parametrize("area", list(AREAS))
def test_project_imports_sit_at_the_top_of_their_module_unless_marked_lazy(area):
    hidden = []
    for module, path in MODULES.items():
        if not AREAS[area](module):
            continue
        lines = path.read_text().splitlines()
        for node, top in import_nodes(ast.parse("\n".join(lines), str(path))):
            marked = any(LAZY in line for line in lines[node.lineno - 1:node.end_lineno])
            if not top and imported(module, node) and not marked:
                hidden.append(f"{where(module, node.lineno)}: {lines[node.lineno - 1].strip()}")
    assert not hidden, f"project imports inside a function without a '{LAZY} why' comment:\n" + "\n".join(hidden)


def test_a_lazy_mark_gives_its_reason():
    bare = [f"{path.relative_to(ROOT)}:{number}" for path in MODULES.values()
            for number, line in enumerate(path.read_text().splitlines(), start=1)
            if LAZY in line and not line.split(LAZY, 1)[1].strip()]
    assert not bare


def test_import_envs_stays_cheap():
    """`import envs` loads no simulator and nothing of the library above it."""
    heavy = ("gymnasium", "cv2", "vizdoom", "torch", "numba", "worldmodels", "dnc", "envs.pommerman")
    code = f"import sys, envs; print(sorted(m for m in {heavy!r} if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_the_checks_see_a_circle_and_an_upward_arrow():
    """The checks themselves: a made-up circle is found, and so is an arrow from core up to control."""
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert LAYERS[package("worldmodels.control.dream")] > LAYERS[package("worldmodels.core.errors")]
    assert package("worldmodels.run") == "worldmodels" and package("controller") == "scripts"
    tree = ast.parse("def f():\n    from worldmodels.control import dream\n")
    [(node, top)] = list(import_nodes(tree))
    assert not top and imported("worldmodels.core.errors", node) == ["worldmodels.control.dream"]
