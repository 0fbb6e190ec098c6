"""`python -m worldmodels.compare TAG [TAG ...] --seeds 0 1 2`: experiments over several seeds, compared.

For each tag and seed it runs what is missing through `worldmodels.run` (complete stages are
skipped, an interrupted one resumes), each seed in a folder of its own, `DATA_DIR/GAME/NAME-seedS/`
(`NAME` the tag's folder name), then writes a report under `DATA_DIR/reports/REPORT/`:

    report.md         the tables: per tag each seed's test mean +- std over its episodes, the mean over
                      seeds with its 95% bootstrap interval, the pooled episodes' mean and median; per
                      tag after the first, its difference from the first with a 95% bootstrap interval
                      and Welch's t-test over the seed means; links to each seed's GIFs
    report.json       the same numbers, machine-readable
    test_means.png    the seed means and the intervals
    controller.png    the controller's fitness and its real checks against generation, per seed
    model.png         the Model's held-out loss against epoch, per seed

The seeds are the replicates: every interval is over seed means, not episodes (`worldmodels.core.stats`).
A tag that reads another experiment's stages (`rollouts_from`, `vision_from`, as `dtc-quick/mdn-dnc`
reads `dtc-quick/mdn-lstm`'s) reads that experiment's folder for the same seed, `OTHER-seedS`, so
the MDN-DNC of seed 1 shares the MDN-LSTM of seed 1's rollouts and Vision, as in the thesis.
`--share STAGE[,STAGE]` (`random_rollouts`, `vision`) gives every seed the first seed's outputs of
those stages instead (by default every stage runs with each seed); the report records the choice.

    python -m worldmodels.compare dtc-quick/mdn-lstm dtc-quick/mdn-dnc dtc-quick/mdn-lstm-fair --seeds 0 1 2
    python -m worldmodels.compare smoke/DoomTakeCover --seeds 0 1 --data_dir /tmp/data --no_run
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from worldmodels import run
from worldmodels.core import seeding, stats, tags
from worldmodels.core.artefacts import Field, atomic_write, load_npz, write_json
from worldmodels.core.cli import resolve
from worldmodels.core.errors import UserError, report_errors
from worldmodels.core.layout import stage_dir
from worldmodels.core.logs import read_log
from worldmodels.core.plots import plot_seed_curves, plot_seed_means

SHAREABLE = {"random_rollouts": "rollouts_from", "vision": "vision_from"}
FROM_FLAGS = ("rollouts_from", "vision_from", "model_from")


@dataclasses.dataclass(frozen=True)
class Run:
    """One tag at one seed: the runner's flags and where its stages are."""

    tag: str
    seed: int
    flags: tuple[str, ...]
    skip: tuple[str, ...]  # the stages this seed takes from the first seed (--share)

    def settings(self, stage: str):
        return resolve(stage, ["--tag", self.tag, *self.flags])


def seed_folder(name: str, seed: int) -> str:
    """The experiment folder of `name` (a tag's folder name) at `seed`."""
    return f"{name}-seed{seed}"


def plan(tag: str, seeds: list[int], share: tuple[str, ...], flags: list[str]) -> list[Run]:
    """The runs of `tag`, one per seed (see the module's docstring)."""
    own = tags.folder_name(tag)
    common = tags.preset(tag, "random_rollouts") | tags.preset(tag, "vision") | tags.preset(tag, "model")
    runs = []
    for seed in seeds:
        extra = ["--seed", str(seed), "--experiment_name", seed_folder(own, seed)]
        for key in FROM_FLAGS:
            if common.get(key):
                extra += [f"--{key}", seed_folder(common[key], seed)]
        skip = ()
        if seed != seeds[0]:
            for stage in share:
                key = SHAREABLE[stage]
                extra += [f"--{key}", seed_folder(common.get(key) or own, seeds[0])]
            skip = share
        runs.append(Run(tag, seed, (*flags, *extra), skip))
    return runs


def execute(one: Run) -> None:
    """Run `one`'s pipeline through the runner, but the stages it shares with the first seed."""
    stages = [name for name, *_ in tags.pipeline(one.tag)]
    if "test" not in stages:
        raise UserError(f"{tags.path_of(one.tag)}: pipeline: no test stage; the comparison reads the test's results")
    if not one.skip:
        run.run(one.tag, list(one.flags))
        return
    for stage in stages:
        if stage not in one.skip:
            run.run_stage(one.tag, stage, list(one.flags))


# ------------------------------------------------------------------------------------------ results

def seed_results(one: Run, report_dir: Path) -> dict:
    """The test's results of one seed, its curves and its GIFs (paths relative to `report_dir`)."""
    test = stage_dir(one.settings("test"), "test")
    files = {name: test / f"{name}.npz" for name in ("results", "random_agent")}
    for path in files.values():
        if not path.exists():
            raise UserError(f"{path}: not found; run the comparison without --no_run (or "
                            f"python -m worldmodels.run {one.tag} {' '.join(one.flags)})")
    rewards = {name: load_npz(path, {"rewards": Field(np.float32, ("n",))})["rewards"].astype(np.float64)
               for name, path in files.items()}
    controller = stage_dir(one.settings("controller"), "controller")
    model = stage_dir(one.settings("model"), "model")
    gifs = sorted([*controller.glob("samples/*.gif"), *test.glob("samples/*.gif")])
    return {
        "seed": one.seed,
        "episodes": len(rewards["results"]),
        "mean": float(rewards["results"].mean()), "std": float(rewards["results"].std()),
        "random_mean": float(rewards["random_agent"].mean()), "random_std": float(rewards["random_agent"].std()),
        "rewards": rewards["results"].tolist(),
        "controller_log": read_log(controller / "log.csv") if (controller / "log.csv").exists() else [],
        "model_log": read_log(model / "log.csv") if (model / "log.csv").exists() else [],
        "gifs": [os.path.relpath(p, report_dir) for p in gifs],
        "folder": str(test.parent),
    }


def summarize(name: str, seeds: list[dict], index: int) -> dict:
    """One tag over its seeds: the interval of the seed means and the pooled episodes."""
    means = [s["mean"] for s in seeds]
    pooled = np.concatenate([s["rewards"] for s in seeds])
    interval = stats.mean_interval(means, seeding.generator(0, seeding.REPORT_BOOTSTRAP, index))
    random_means = [s["random_mean"] for s in seeds]
    return {"tag": name, "seeds": len(seeds), "mean": interval.estimate, "low": interval.low, "high": interval.high,
            "seed_std": float(np.std(means, ddof=1)) if len(means) > 1 else math.nan,
            "pooled_mean": float(pooled.mean()), "pooled_median": float(np.median(pooled)),
            "random_mean": float(np.mean(random_means))}


def compare(first: dict, other: dict, index: int) -> dict:
    """`other` against `first`: the difference of their means over seeds, with intervals and a test."""
    a, b = [s["mean"] for s in other["per_seed"]], [s["mean"] for s in first["per_seed"]]
    boot = stats.difference_interval(a, b, seeding.generator(0, seeding.REPORT_BOOTSTRAP, 1000 + index))
    test = stats.welch(a, b)
    return {"tag": other["tag"], "against": first["tag"], "difference": boot.estimate, "low": boot.low,
            "high": boot.high, "welch_t": test.t, "welch_dof": test.dof, "welch_p": test.p,
            "welch_low": test.low, "welch_high": test.high}


# ------------------------------------------------------------------------------------------- report

def fmt(x: float, digits: int = 1) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:,.{digits}f}"


def markdown(report: dict) -> str:
    """The report as Markdown (see the module's docstring)."""
    lines = [f"# {report['name']}", "", f"`{report['command']}`", "",
             f"Seeds {', '.join(map(str, report['seeds']))}; "
             + (f"every seed shares the first seed's {', '.join(report['share'])}." if report["share"]
                else "every stage runs with each seed (a tag that reads another tag's stages reads that tag's "
                     "run of the same seed)."), "",
             "## Per tag", "",
             "| tag | seeds | mean over seeds [95% bootstrap] | std of seed means | pooled mean | pooled median "
             "| random agent |", "|---|---|---|---|---|---|---|"]
    for t in report["tags"]:
        lines.append(f"| `{t['tag']}` | {t['seeds']} | **{fmt(t['mean'])}** [{fmt(t['low'])}, {fmt(t['high'])}] "
                     f"| {fmt(t['seed_std'])} | {fmt(t['pooled_mean'])} | {fmt(t['pooled_median'])} "
                     f"| {fmt(t['random_mean'])} |")
    lines += ["", "## Per seed", "", "| tag | seed | episodes | mean ± std | random agent | GIFs |",
              "|---|---|---|---|---|---|"]
    for t in report["tags"]:
        for s in t["per_seed"]:
            gifs = " ".join(f"[{Path(g).stem}]({g})" for g in s["gifs"]) or "-"
            lines.append(f"| `{t['tag']}` | {s['seed']} | {s['episodes']} | {fmt(s['mean'])} ± {fmt(s['std'])} "
                         f"| {fmt(s['random_mean'])} ± {fmt(s['random_std'])} | {gifs} |")
    if report["comparisons"]:
        lines += ["", "## Against the first tag", "",
                  "| tag | against | difference [95% bootstrap] | Welch's t interval | t | dof | p |",
                  "|---|---|---|---|---|---|---|"]
        for c in report["comparisons"]:
            lines.append(f"| `{c['tag']}` | `{c['against']}` | **{fmt(c['difference'])}** [{fmt(c['low'])}, "
                         f"{fmt(c['high'])}] | [{fmt(c['welch_low'])}, {fmt(c['welch_high'])}] | "
                         f"{fmt(c['welch_t'], 2)} | {fmt(c['welch_dof'], 1)} | {fmt(c['welch_p'], 3)} |")
        if min(t["seeds"] for t in report["tags"]) <= 3:
            lines += ["", "With three seeds or fewer a bootstrap over seeds can only draw a handful of distinct "
                      "means: its interval is coarse and too narrow. Welch's interval and p-value are the "
                      "more honest reading, and with so few seeds only a large difference shows."]
    lines += ["", "## Curves", "", "![test means](test_means.png)", "", "![controller](controller.png)", "",
              "![model](model.png)", ""]
    return "\n".join(lines)


def curves(report: dict, column_sets: dict[str, tuple[str, str, str]]) -> dict:
    """`{panel: {tag: [(xs, ys) per seed]}}` from each seed's log (`column_sets`: panel -> (log, x, y))."""
    panels = {}
    for panel, (log, x, y) in column_sets.items():
        panels[panel] = {t["tag"]: [([float(r[x]) for r in s[log] if r.get(y) not in (None, "")],
                                     [float(r[y]) for r in s[log] if r.get(y) not in (None, "")])
                                    for s in t["per_seed"]] for t in report["tags"]}
    return panels


def _without_nan(obj):
    """`obj` with NaN as None (JSON's null: one seed has no spread, a test needs two seeds a side)."""
    if isinstance(obj, dict):
        return {k: _without_nan(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_without_nan(v) for v in obj]
    return None if isinstance(obj, float) and math.isnan(obj) else obj


def write_report(folder: Path, report: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    plot_seed_means({t["tag"]: [s["mean"] for s in t["per_seed"]] for t in report["tags"]},
                    {t["tag"]: (t["mean"], t["low"], t["high"]) for t in report["tags"]}, folder / "test_means.png",
                    title="test: each seed's mean, and the mean over seeds [95%]", ylabel="cumulative reward")
    plot_seed_curves(curves(report, {"fitness (mean of the population)": ("controller_log", "generation", "mean"),
                                     "real checks of the mean": ("controller_log", "generation", "eval_mean")}),
                     folder / "controller.png", xlabel="generation")
    plot_seed_curves(curves(report, {"held-out NLL": ("model_log", "epoch", "val_nll")}), folder / "model.png",
                     xlabel="epoch")
    slim = _without_nan(json.loads(json.dumps(report)))
    for t in slim["tags"]:
        for s in t["per_seed"]:
            s.pop("controller_log"), s.pop("model_log")
    write_json(folder / "report.json", slim)
    with atomic_write(folder / "report.md") as temporary:
        temporary.write_text(markdown(report))


# --------------------------------------------------------------------------------------------- main

def parse_args(argv):
    parser = argparse.ArgumentParser(prog="python -m worldmodels.compare", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tags", nargs="+", help="experiment tags (or PATH.toml tag files); the first is the baseline")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="the seeds (default 0 1 2)")
    parser.add_argument("--share", default="", help="stages every seed takes from the first seed: "
                                                   "random_rollouts and/or vision, comma-separated (default: none)")
    parser.add_argument("--name", default=None, help="the report's folder under DATA_DIR/reports/ (default: the "
                                                     "tags' folder names joined by '_vs_')")
    parser.add_argument("--no_run", action="store_true", help="only report; every run must be complete")
    parser.add_argument("--data_dir", default="data", help="root of all artefacts (default data)")
    parser.add_argument("--cores", type=int, default=None, help="local worker processes for each stage")
    parser.add_argument("--gpu", action="store_true", help="train on CUDA when available")
    args = parser.parse_args(argv)
    if len(set(args.seeds)) != len(args.seeds) or min(args.seeds) < 0:
        parser.error(f"--seeds {' '.join(map(str, args.seeds))}: distinct seeds of at least 0")
    share = tuple(s for s in args.share.split(",") if s)
    unknown = [s for s in share if s not in SHAREABLE]
    if unknown:
        parser.error(f"--share {args.share}: {', '.join(unknown)} cannot be shared (random_rollouts, vision)")
    return args, share


def main(argv: list[str] | None = None) -> dict:
    args, share = parse_args(argv)
    flags = ["--data_dir", args.data_dir, *(["--cores", str(args.cores)] if args.cores is not None else []),
             *(["--gpu"] if args.gpu else [])]
    for tag in args.tags:
        tags.pipeline(tag)  # an unknown tag fails before any work
    name = args.name or "_vs_".join(tags.folder_name(t) for t in args.tags)
    folder = Path(args.data_dir) / "reports" / name
    # 1. Every tag at every seed, complete steps skipped.
    plans = {tag: plan(tag, args.seeds, share, flags) for tag in args.tags}
    if not args.no_run:  # seed by seed, so that a partial comparison is a complete one over fewer seeds
        for index in range(len(args.seeds)):
            for runs in plans.values():
                print(f"[compare] {runs[index].tag}, seed {runs[index].seed}")
                execute(runs[index])
    # 2. The results over seeds, and the comparisons with the first tag.
    command = "python -m worldmodels.compare " + " ".join(sys.argv[1:] if argv is None else argv)
    report = {"name": name, "command": command,
              "seeds": args.seeds, "share": list(share), "tags": [], "comparisons": []}
    for index, (tag, runs) in enumerate(plans.items()):
        per_seed = [seed_results(one, folder) for one in runs]
        report["tags"].append(summarize(tag, per_seed, index) | {"per_seed": per_seed})
    for index, other in enumerate(report["tags"][1:], 1):
        report["comparisons"].append(compare(report["tags"][0], other, index))
    # 3. The report.
    write_report(folder, report)
    print(markdown(report).split("## Curves")[0])
    print(f"report in {folder / 'report.md'}")
    return report


if __name__ == "__main__":
    report_errors(main)(sys.argv[1:])
