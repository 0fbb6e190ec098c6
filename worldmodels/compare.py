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

A tag whose pipeline ends in the dnc-vs-lstm test instead of a test stage (`ptc-quick/no-vision/model-dnc`,
thesis Figure 5.4) gets per part the LSTM's, the DNC's and the random guess's shares of the right
predictions over seeds, and the DNC's difference from the LSTM with its intervals; each seed's test
reads the twin Model of the same seed (`OTHER-seedS`).

The seeds are the replicates: every interval is over seed means, not episodes (`worldmodels.core.stats`).
A tag that reads another experiment's stages (`rollouts_from`, `vision_from`, as `dtc-quick/mdn-dnc`
reads `dtc-quick/mdn-lstm`'s) reads that experiment's folder for the same seed, `OTHER-seedS`, so
the MDN-DNC of seed 1 shares the MDN-LSTM of seed 1's rollouts and Vision, as in the thesis.
`--share STAGE[,STAGE]` (`random_rollouts`, `vision`) gives every seed the first seed's outputs of
those stages instead (by default every stage runs with each seed); the report records the choice.

    python -m worldmodels.compare dtc-quick/mdn-lstm dtc-quick/mdn-dnc dtc-quick/mdn-lstm-fair --seeds 0 1 2
    python -m worldmodels.compare ptc-quick/no-vision/model-dnc --seeds 0 1 2     # Figure 5.4 over seeds
    python -m worldmodels.compare smoke/DoomTakeCover --seeds 0 1 --data_dir /tmp/data --no_run
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

from worldmodels import dnc_vs_lstm, run
from worldmodels.core import seeding, stats, tags
from worldmodels.core.artefacts import Field, atomic_write, load_npz, without_nan, write_json
from worldmodels.core.cli import resolve
from worldmodels.core.errors import UserError, report_errors
from worldmodels.core.layout import stage_dir
from worldmodels.core.logs import read_log
from worldmodels.core.plots import plot_seed_curves, plot_seed_means
from worldmodels.core.settings import STAGES, check_name

SHAREABLE = {"random_rollouts": "rollouts_from", "vision": "vision_from"}
EVALUATIONS = ("dnc_vs_lstm",)  # the evaluations whose results a comparison reads, besides the test
FROM_FLAGS = ("rollouts_from", "vision_from", "model_from")


@dataclasses.dataclass(frozen=True)
class Run:
    """One tag at one seed: the runner's flags and where its stages are."""

    tag: str
    seed: int
    flags: tuple[str, ...]
    skip: tuple[str, ...]  # the stages this seed takes from the first seed (--share)
    seeds: tuple[int, ...] = ()  # the comparison's seeds, share and run-time flags (for the tags it reads)
    share: tuple[str, ...] = ()
    base: tuple[str, ...] = ()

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
        runs.append(Run(tag, seed, (*flags, *extra), skip, tuple(seeds), share, tuple(flags)))
    return runs


def evaluation(tag: str) -> str | None:
    """The evaluation that ends `tag`'s pipeline in place of the test, if any (one of `EVALUATIONS`)."""
    steps = [name for name, *_ in tags.pipeline(tag)]
    if "test" in steps:
        return None
    found = [name for name in steps if name not in STAGES]
    if len(found) != 1 or found[0] not in EVALUATIONS:
        raise UserError(f"{tags.path_of(tag)}: pipeline: no test stage and no evaluation a comparison reads "
                        f"({', '.join(EVALUATIONS)})")
    return found[0]


def same_seed(one: Run, other: str) -> Run:
    """The run of tag `other` at `one`'s seed, in the same comparison."""
    return plan(other, list(one.seeds), one.share, list(one.base))[one.seeds.index(one.seed)]


def execute(one: Run) -> None:
    """Run `one`'s pipeline through the runner's steps, but the stages it shares with the first seed; an
    evaluation reads the other tags' runs of the same seed (the dnc-vs-lstm test the twin's Model)."""
    evaluation(one.tag)  # a pipeline the comparison cannot read fails first
    for name, *step_flags in tags.pipeline(one.tag):
        if name in STAGES:
            if name not in one.skip:
                run.run_stage(one.tag, name, list(one.flags))
            continue
        module = importlib.import_module(f"worldmodels.{name}")
        taken, _ = run.flags_taken(module.FLAGS, list(one.flags))
        argv = ["--tag", one.tag, *step_flags, *taken]
        for other, until in module.needs(argv):
            twin = same_seed(one, other)
            stages = [n for n, *_ in tags.pipeline(other) if n in STAGES]
            for stage in stages[:stages.index(until) + 1]:
                if stage not in twin.skip:
                    run.run_stage(other, stage, list(twin.flags), label=f"{stage} of {other}")
            argv += [f"--{dnc_vs_lstm.own_kind(other)}_from", seed_folder(tags.folder_name(other), one.seed)]
        if module.is_complete(argv):
            print(f"[{name}] complete for these settings and inputs; skipped")
        else:
            print(f"[{name}] python -m worldmodels.{name} {' '.join(argv)}")
            module.main(argv)


# ------------------------------------------------------------------------------------------ results

def log_rows(folder: Path) -> list[dict]:
    """The rows of a stage folder's log.csv (none if it has no log)."""
    return read_log(folder / "log.csv") if (folder / "log.csv").exists() else []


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
        "controller_log": log_rows(controller), "model_log": log_rows(model),
        "gifs": [os.path.relpath(p, report_dir) for p in gifs],
        "folder": str(test.parent),
    }


def evaluation_results(one: Run) -> dict:
    """The dnc-vs-lstm test's shares of one seed (`dnc_vs_lstm.json`) and its Model's curve."""
    taken, _ = run.flags_taken(dnc_vs_lstm.FLAGS, list(one.flags))
    path = dnc_vs_lstm.results_path(dnc_vs_lstm.resolve_settings(["--tag", one.tag, *taken]))
    if not path.exists():
        raise UserError(f"{path}: not found; run the comparison without --no_run")
    saved = json.loads(path.read_text())
    model = stage_dir(one.settings("model"), "model")
    return {"seed": one.seed, "games": saved["games"], "transitions": saved["transitions"], "shares": saved["shares"],
            "model_log": log_rows(model),
            "controller_log": [], "gifs": [], "folder": str(path.parent.parent)}


def summarize_evaluation(name: str, seeds: list[dict], index: int) -> dict:
    """The dnc-vs-lstm test over seeds: per part each Model's share with its bootstrap interval, and
    the DNC's difference from the LSTM with its bootstrap and Welch intervals."""
    parts = {}
    for p, part in enumerate(seeds[0]["shares"]["lstm"]):
        row = {}
        for kind in ("lstm", "dnc", "random"):
            values = [s["shares"][kind][part] for s in seeds]
            interval = stats.mean_interval(values, seeding.generator(0, seeding.REPORT_BOOTSTRAP, index, p, len(row)))
            row[kind] = interval._asdict()
        dnc, lstm = ([s["shares"][kind][part] for s in seeds] for kind in ("dnc", "lstm"))
        boot = stats.difference_interval(dnc, lstm, seeding.generator(0, seeding.REPORT_BOOTSTRAP, index, p, 9))
        test = stats.welch(dnc, lstm)
        row["dnc_minus_lstm"] = boot._asdict() | {"welch_low": test.low, "welch_high": test.high, "welch_p": test.p}
        parts[part] = row
    return {"tag": name, "evaluation": "dnc_vs_lstm", "seeds": len(seeds), "parts": parts}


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
                     "run of the same seed)."), ""]
    if report["tags"]:
        lines += ["## Per tag", "",
                  "| tag | seeds | mean over seeds [95% bootstrap] | std of seed means | pooled mean | pooled median "
                  "| random agent |", "|---|---|---|---|---|---|---|"]
    for t in report["tags"]:
        lines.append(f"| `{t['tag']}` | {t['seeds']} | **{fmt(t['mean'])}** [{fmt(t['low'])}, {fmt(t['high'])}] "
                     f"| {fmt(t['seed_std'])} | {fmt(t['pooled_mean'])} | {fmt(t['pooled_median'])} "
                     f"| {fmt(t['random_mean'])} |")
    if report["tags"]:
        lines += ["", "## Per seed", "", "| tag | seed | episodes | mean ± std | random agent | GIFs |",
                  "|---|---|---|---|---|---|"]
    for t in report["tags"]:
        for s in t["per_seed"]:
            gifs = " ".join(f"[{Path(g).stem}]({g})" for g in s["gifs"]) or "-"
            lines.append(f"| `{t['tag']}` | {s['seed']} | {s['episodes']} | {fmt(s['mean'])} ± {fmt(s['std'])} "
                         f"| {fmt(s['random_mean'])} ± {fmt(s['random_std'])} | {gifs} |")
    for e in report["evaluations"]:
        lines += ["", f"## The dnc-vs-lstm test of `{e['tag']}` (Figure 5.4)", "",
                  "Shares of the predicted states with the part right, the mean over seeds [95% bootstrap].", "",
                  "| part | LSTM | DNC | random guess | DNC - LSTM [95% bootstrap] | Welch's interval | p |",
                  "|---|---|---|---|---|---|---|"]
        for part, row in e["parts"].items():
            d = row["dnc_minus_lstm"]
            cells = [f"{100 * row[k]['estimate']:.1f}% [{100 * row[k]['low']:.1f}, {100 * row[k]['high']:.1f}]"
                     for k in ("lstm", "dnc", "random")]
            lines.append(f"| {part} | {' | '.join(cells)} | {100 * d['estimate']:+.1f} [{100 * d['low']:+.1f}, "
                         f"{100 * d['high']:+.1f}] | [{fmt(100 * d['welch_low'])}, {fmt(100 * d['welch_high'])}] "
                         f"| {fmt(d['welch_p'], 3)} |")
        lines += ["", "| seed | games | transitions | " + " | ".join(f"{p} LSTM / DNC" for p in e["parts"]) + " |",
                  "|---|---|---|" + "---|" * len(e["parts"])]
        for s in e["per_seed"]:
            lines.append(f"| {s['seed']} | {s['games']} | {s['transitions']} | " + " | ".join(
                f"{100 * s['shares']['lstm'][p]:.1f} / {100 * s['shares']['dnc'][p]:.1f}" for p in e["parts"]) + " |")
    if report["comparisons"]:
        lines += ["", "## Against the first tag", "",
                  "| tag | against | difference [95% bootstrap] | Welch's t interval | t | dof | p |",
                  "|---|---|---|---|---|---|---|"]
        for c in report["comparisons"]:
            lines.append(f"| `{c['tag']}` | `{c['against']}` | **{fmt(c['difference'])}** [{fmt(c['low'])}, "
                         f"{fmt(c['high'])}] | [{fmt(c['welch_low'])}, {fmt(c['welch_high'])}] | "
                         f"{fmt(c['welch_t'], 2)} | {fmt(c['welch_dof'], 1)} | {fmt(c['welch_p'], 3)} |")
    if report["comparisons"] or report["evaluations"]:
        if min(t["seeds"] for t in [*report["tags"], *report["evaluations"]]) <= 3:
            lines += ["", "With three seeds or fewer a bootstrap over seeds can only draw a handful of distinct "
                      "means: its interval is coarse and too narrow. Welch's interval and p-value are the "
                      "more honest reading, and with so few seeds only a large difference shows."]
    lines += ["", "## Curves", ""]
    if report["tags"]:
        lines += ["![test means](test_means.png)", "", "![controller](controller.png)", ""]
    lines += ["![model](model.png)", ""]
    return "\n".join(lines)


def curves(groups: list[dict], column_sets: dict[str, tuple]) -> dict:
    """`{panel: {tag: [(xs, ys) per seed]}}` from each seed's log (`column_sets`: panel -> (log, x, y, ...):
    the first of the y columns the log has)."""
    panels = {}
    for panel, (log, x, *ys) in column_sets.items():
        panels[panel] = {}
        for t in groups:
            panels[panel][t["tag"]] = []
            for s in t["per_seed"]:
                y = next((c for c in ys if s[log] and c in s[log][0]), ys[0])
                rows = [r for r in s[log] if _finite(r.get(y))]
                panels[panel][t["tag"]].append(([float(r[x]) for r in rows], [float(r[y]) for r in rows]))
    return panels


def _finite(text) -> bool:
    try:
        return math.isfinite(float(text))
    except (TypeError, ValueError):
        return False


def write_report(folder: Path, report: dict) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    if report["tags"]:
        plot_seed_means({t["tag"]: [s["mean"] for s in t["per_seed"]] for t in report["tags"]},
                        {t["tag"]: (t["mean"], t["low"], t["high"]) for t in report["tags"]},
                        folder / "test_means.png", title="test: each seed's mean, and the mean over seeds [95%]",
                        ylabel="cumulative reward")
        plot_seed_curves(curves(report["tags"], {
            "fitness (mean of the population)": ("controller_log", "generation", "mean"),
            "real checks of the mean": ("controller_log", "generation", "eval_mean")}),
            folder / "controller.png", xlabel="generation")
    plot_seed_curves(curves([*report["tags"], *report["evaluations"]],
                            {"held-out loss": ("model_log", "epoch", "val_nll", "val_mse")}), folder / "model.png",
                     xlabel="epoch")
    slim = without_nan(json.loads(json.dumps(report)))
    for t in [*slim["tags"], *slim["evaluations"]]:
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
    name = check_name(args.name, "--name") if args.name else "_vs_".join(tags.folder_name(t) for t in args.tags)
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
              "seeds": args.seeds, "share": list(share), "tags": [], "evaluations": [], "comparisons": []}
    for index, (tag, runs) in enumerate(plans.items()):
        if evaluation(tag) is None:
            per_seed = [seed_results(one, folder) for one in runs]
            report["tags"].append(summarize(tag, per_seed, index) | {"per_seed": per_seed})
        else:
            per_seed = [evaluation_results(one) for one in runs]
            report["evaluations"].append(summarize_evaluation(tag, per_seed, index) | {"per_seed": per_seed})
    for index, other in enumerate(report["tags"][1:], 1):
        report["comparisons"].append(compare(report["tags"][0], other, index))
    # 3. The report.
    write_report(folder, report)
    print(markdown(report).split("## Curves")[0])
    print(f"report in {folder / 'report.md'}")
    return report


if __name__ == "__main__":
    report_errors(main)(sys.argv[1:])
