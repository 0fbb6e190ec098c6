"""`python -m worldmodels.rehearse TAG`: a slice of a tag at its real sizes, each stage timed against its
estimate (`worldmodels.estimate`).

The slice keeps every size of the tag (images, Vision, Model, memory, population, trials, caps) and
cuts only how far each stage goes (`SLICE`): a few hundred rollouts, the Vision trained on the frames
of a few dozen, one Model epoch, two controller generations, ten test episodes. It runs as a tag file
of its own (`DATA_DIR/reports/rehearsal/NAME.toml`, extending TAG), so its folders never mix with a
real run's. Before each stage it takes the stage's estimate with the upstream stages on disk (so the
work is counted exactly), then runs the stage and times it; the table says whether each measured time
falls within 25% of the estimate's range. The evaluations of a pipeline (dnc-vs-lstm, the state
reconstruction) read other tags' stages at full size and are not rehearsed.

    python -m worldmodels.rehearse dtc/mdn-dnc --data_dir ~/rehearsal --cores 2
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from worldmodels import estimate, run
from worldmodels.core import tags
from worldmodels.core.artefacts import write_json
from worldmodels.core.cli import resolve
from worldmodels.core.errors import report_errors
from worldmodels.core.settings import STAGES
from worldmodels.stages import load_stage

SLICE = {
    "random_rollouts": {"num_rollouts": 300},
    "vision": {"train_rollouts": 30, "epoch": 1},
    "model": {"epoch": 1},
    "controller": {"generations": 2, "eval_interval": 1, "eval_rollouts": 8, "dream_check": 4},
    "test": {"rollouts": 10},
}
"""How far each stage of a rehearsal goes (never beyond the tag's own value); every size is the tag's."""

TOLERANCE = 0.25
"""A measured time agrees with its estimate when it is within this share of the estimate's range."""

JUDGED_FROM = 60.0
"""Below this many estimated seconds a stage's fixed costs (worker processes, environments, plots and
GIFs, which the estimate leaves out) outweigh its work: its time is shown but not judged."""


def slice_values(tag: str, stage: str) -> dict:
    """The stage's `SLICE`, each value no larger than the tag's own (`None`, as an unbounded run, is larger)."""
    own = resolve(stage, ["--tag", tag])
    values = {}
    for key, value in SLICE[stage].items():
        theirs = getattr(own, key)
        if key == "eval_interval" and not theirs:
            continue  # a tag without real checks keeps none
        values[key] = value if theirs is None or key == "eval_interval" else min(value, theirs)
    return values


def write_slice_tag(tag: str, folder: Path) -> Path:
    """The slice of `tag` as a tag file extending it, in `folder`."""
    lines = [f'description = "a rehearsal slice of {tag} at its real sizes (worldmodels.rehearse)"',
             f'extends = "{tag}"', ""]
    for stage in STAGES:
        lines.append(f"[{stage}]")
        for key, value in slice_values(tag, stage).items():
            lines.append(f'{key} = {{ value = {json.dumps(value)}, source = "rehearsal slice" }}')
        lines.append("")
    path = folder / f"{tags.folder_name(tag)}-slice.toml"
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    return path


def agrees(measured: float, low: float, high: float) -> bool | None:
    """Whether `measured` is within `TOLERANCE` of [low, high]; None for a stage too short to judge."""
    if high < JUDGED_FROM:
        return None
    return bool((1 - TOLERANCE) * low <= measured <= (1 + TOLERANCE) * high)  # not NumPy's bool: JSON


def rehearse(tag: str, flags: list[str]) -> list[dict]:
    """Run the slice of `tag` stage by stage, each after its estimate; the rows of the comparison."""
    data_dir = Path(resolve("random_rollouts", ["--tag", tag, *flags]).data_dir)
    folder = data_dir / "reports" / "rehearsal"
    sliced = str(write_slice_tag(tag, folder))
    rows = []
    cores = resolve("random_rollouts", ["--tag", sliced, *flags]).cores
    os.environ["WORLDMODELS_ESTIMATE"] = "0"  # the runner's own line would calibrate each stage again
    for name, *_ in tags.pipeline(tag):
        if name not in STAGES:
            print(f"[{name}] an evaluation reads other tags' stages at full size: not rehearsed")
            continue
        if load_stage(name) is None:
            break
        workspace = estimate.Workspace(cores)  # a fresh one: it counts the upstream stages now on disk
        try:
            predicted = estimate.estimate_stage(workspace, sliced, name, flags)
        finally:
            workspace.close()
        print(f"[{name}] rehearsal: estimated {'; '.join(r.work for r in predicted)}")
        start = time.perf_counter()
        run.run_stage(sliced, name, flags)
        seconds = time.perf_counter() - start
        low, high = float(sum(r.low for r in predicted)), float(sum(r.high for r in predicted))
        rows.append({"stage": name, "measured_s": round(seconds, 1), "estimate_low_s": round(low, 1),
                     "estimate_high_s": round(high, 1), "agrees": agrees(seconds, low, high),
                     "work": "; ".join(r.work for r in predicted)})
    write_json(folder / f"{tags.folder_name(tag)}-slice.json", {"tag": tag, "flags": flags, "rows": rows})
    return rows


def format_rows(tag: str, rows: list[dict]) -> str:
    lines = [f"rehearsal of {tag} (a slice at its real sizes): each stage's time against its estimate",
             f"{'stage':16} {'measured':>10} {'estimate':>18}  agrees  work"]
    for row in rows:
        span = f"{estimate.duration(row['estimate_low_s'])}-{estimate.duration(row['estimate_high_s'])}"
        lines.append(f"{row['stage']:16} {estimate.duration(row['measured_s']):>10} {span:>18}  "
                     f"{ {True: 'yes', False: 'NO', None: '-'}[row['agrees']]:6}  {row['work']}")
    return "\n".join(lines)


@report_errors
def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tag", help="the tag to rehearse (python -m worldmodels.tags lists them)")
    parser.add_argument("flags", nargs=argparse.REMAINDER, help="run-time flags: --data_dir DIR --cores N ...")
    args = parser.parse_args(argv)
    tags.pipeline(args.tag)  # an unknown tag fails here
    rows = rehearse(args.tag, args.flags)
    print(format_rows(args.tag, rows))
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
