"""Named experiment presets ("tags"): reading and checking the tag files against the settings.

A tag is one small TOML file per experiment of the thesis, in the folder `worldmodels/tags/` (the
program `python -m worldmodels.tags` lists them). A tag's name is the thesis's experiment tag without
the stage (the stage is the script you run), e.g. `dtc/mdn-dnc` for "[dtc / mdn-dnc / model]" and
"[dtc / mdn-dnc / controller]"; its file is `worldmodels/tags/dtc/mdn-dnc.toml`. Every value names
where it comes from:

    description = "..."
    extends = "dtc/mdn-lstm"            # optional: start from another tag
    pipeline = ["random_rollouts", "model", "dnc_vs_lstm"]   # optional: what `worldmodels.run` runs
    [model]                             # common, random_rollouts, vision, model, controller, test
    learning_rate = { value = 1e-4, source = "Table 4.7" }

`[common]` applies to every stage; a stage's own section may override it. Unknown sections, unknown
keys and values of the wrong type are errors that name the file.

`pipeline` (inherited through `extends`; by default the five stages) lists the steps of
`python -m worldmodels.run`: stages, in their order, and evaluations (`EVALUATIONS`, each the module
`worldmodels.NAME`), which may carry flags of their own, e.g. "state_reconstruction --compare TAG".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomllib

from worldmodels.core.errors import UserError
from worldmodels.core.settings import SETTINGS, STAGES, CommonSettings, check_name, check_value, coerce, field_types

TAGS_DIR = Path(__file__).resolve().parents[1] / "tags"  # the folder of tag files
SECTIONS = ("common",) + tuple(SETTINGS)
EVALUATIONS = ("dnc_vs_lstm", "state_reconstruction")  # tests beside test.py, thesis 4.3.2.2 and Table 5.3
STEPS = STAGES + EVALUATIONS


@dataclass
class Tag:
    """A resolved tag: `values[section][key] = (value, source)`, parents merged in."""

    name: str
    description: str
    path: Path
    extends: str | None = None
    values: dict[str, dict[str, tuple[Any, str]]] = field(default_factory=dict)
    pipeline: tuple[tuple[str, ...], ...] = tuple((stage,) for stage in STAGES)  # steps, each (name, *flags)


def names() -> list[str]:
    """All tag names, sorted."""
    return sorted(path.relative_to(TAGS_DIR).with_suffix("").as_posix() for path in TAGS_DIR.rglob("*.toml"))


def is_file_tag(name: str) -> bool:
    """Whether `name` is a tag file of the user's own (`--tag path/to/file.toml`), not a named tag."""
    return name.endswith(".toml")


def path_of(name: str) -> Path:
    if is_file_tag(name):
        path = Path(name)
        if not path.is_file():
            raise UserError(f"--tag {name}: no such tag file")
        return path
    path = TAGS_DIR / f"{name}.toml"
    if not path.is_file() or TAGS_DIR not in path.resolve().parents:
        close = [known for known in names() if known.split("/")[0] == name.split("/")[0]] or names()
        raise UserError(f"--tag {name}: unknown tag (known: {', '.join(close)})")
    return path


def folder_name(name: str) -> str:
    """The experiment folder a tag's runs use by default: the tag with '/' as '-' (`dtc-mdn-dnc`), or a
    tag file's name without `.toml`."""
    return Path(name).stem if is_file_tag(name) else name.replace("/", "-")


def load(name: str, _seen: tuple[str, ...] = ()) -> Tag:
    """Read a tag file and the tags it extends; check every key and value against the settings."""
    if name in _seen:
        raise UserError(f"--tag {name}: 'extends' forms a cycle ({' -> '.join(_seen + (name,))})")
    path = path_of(name)
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise UserError(f"{path}: not valid TOML ({error})") from error
    except OSError as error:
        raise UserError(f"{path}: unreadable tag file ({error.strerror or error})") from error
    unknown = set(raw) - set(SECTIONS) - {"description", "extends", "pipeline"}
    if unknown:
        raise UserError(f"{path}: unknown section(s) {sorted(unknown)} (expected {list(SECTIONS)})")
    if not isinstance(raw.get("description"), str):
        raise UserError(f"{path}: needs a 'description' string")
    extends = raw.get("extends")
    if extends is not None and not isinstance(extends, str):
        raise UserError(f"{path}: extends: expected a tag name, got {extends!r}")
    if extends and is_file_tag(extends) and is_file_tag(name):  # a user's tag file extends one beside it
        extends = str(path.parent / extends)
    tag = (load(extends, _seen + (name,)) if extends else Tag(name, "", path))
    tag = Tag(name, raw["description"], path, extends,
              {section: dict(values) for section, values in tag.values.items()},
              _pipeline(path, raw["pipeline"]) if "pipeline" in raw else tag.pipeline)
    for section in SECTIONS:
        if not isinstance(raw.get(section, {}), dict):
            raise UserError(f"{path}: [{section}] must be a table of settings")
        for key, entry in raw.get(section, {}).items():
            tag.values.setdefault(section, {})[key] = _entry(path, section, key, entry)
    return tag


def _pipeline(path: Path, entries) -> tuple[tuple[str, ...], ...]:
    """Check a `pipeline`: known step names, stages in the thesis's order and without flags (a stage
    takes its settings from the tag's sections); each step becomes (name, *flags)."""
    if not (isinstance(entries, list) and entries and all(isinstance(e, str) and e.split() for e in entries)):
        raise UserError(f"{path}: pipeline: expected a list of step names, got {entries!r}")
    steps = tuple(tuple(entry.split()) for entry in entries)
    for name, *flags in steps:
        if name not in STEPS:
            raise UserError(f"{path}: pipeline: unknown step {name!r} (known: {', '.join(STEPS)})")
        if flags and name in STAGES:
            raise UserError(f"{path}: pipeline: {' '.join([name, *flags])!r}: a stage takes its settings from "
                            f"the tag's [{name}] section, not from flags")
    stages = [name for name, *_ in steps if name in STAGES]
    if stages != sorted(set(stages), key=STAGES.index):
        raise UserError(f"{path}: pipeline: the stages must keep their order ({', '.join(STAGES)}), each once")
    return steps


def _entry(path: Path, section: str, key: str, entry) -> tuple[Any, str]:
    where = f"{path} [{section}] {key}"
    if not (isinstance(entry, dict) and set(entry) == {"value", "source"} and isinstance(entry["source"], str)):
        raise UserError(f"{where}: expected {{ value = ..., source = \"...\" }}, got {entry!r}")
    cls = CommonSettings if section == "common" else SETTINGS[section]
    annotations = field_types(cls)
    if key not in annotations:
        raise UserError(f"{where}: unknown setting {key!r} for {section}")
    if key in ("tag", "data_dir", "cores", "gpu", "no_resume", "resume_from"):
        raise UserError(f"{where}: {key!r} is a run-time flag, not part of an experiment")
    value = coerce(annotations[key], entry["value"], where)
    f = next(f for f in dataclasses.fields(cls) if f.name == key)
    check_value(f, value, where)
    if f.metadata["name"] and value is not None:
        value = check_name(value, where)
    return value, entry["source"]


def pipeline(name: str) -> tuple[tuple[str, ...], ...]:
    """The steps `python -m worldmodels.run` runs for a tag, each (name, *flags)."""
    return load(name).pipeline


def preset(name: str, stage: str) -> dict[str, Any]:
    """The values a tag sets for `stage`: its [common] section, then the stage's own section."""
    return preset_with_sources(name, stage)[0]


def preset_with_sources(name: str, stage: str) -> tuple[dict[str, Any], dict[str, str]]:
    """`preset`, and for each value where it is set (`FILE [SECTION] KEY`, for error messages)."""
    tag = load(name)
    values, sources = {}, {}
    for section in ("common", stage):
        for key, (value, _) in tag.values.get(section, {}).items():
            values[key] = value
            sources[key] = f"{_defined_in(tag, section, key)} [{section}] {key}"
    values["tag"] = name
    return values, sources


def _defined_in(tag: Tag, section: str, key: str) -> Path:
    """The file of `tag`'s chain (it, then what it extends) that sets `key` in `section`."""
    while True:
        raw = tomllib.loads(tag.path.read_text())
        if key in raw.get(section, {}) or tag.extends is None:
            return tag.path
        tag = load(tag.extends)
