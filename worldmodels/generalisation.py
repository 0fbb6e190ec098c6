"""`python -m worldmodels.generalisation DATA_DIR/dnc/TASK`: Figure A.6 over seeds, compared (thesis A.3).

`python -m dnc.tasks TASK --generalise --seeds S [S ...]` trains a DNC and an LSTM per seed on
sequences up to `--max_length` and writes `generalise_seeds.csv`: each seed's error against
sequence length, up to `--test_factor` times the longest trained. This reads it and writes beside
it

    generalise_report.md    per length: each model's mean error over the seeds with its 95%
                            bootstrap interval, and the DNC's difference from the LSTM with Welch's
                            95% interval and two-sided p over the seed errors
    generalise_report.json  the same numbers, machine-readable

The seeds are the replicates, as in `worldmodels.compare` (`worldmodels.core.stats`); with 3 seeds
Welch's interval is the honest one. The summary line gives the longest trained length and 2, 3 and
4 times it.

    python -m worldmodels.generalisation data/dnc/addition
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from pathlib import Path

import numpy as np

from worldmodels.core import stats
from worldmodels.core.artefacts import atomic_write, without_nan, write_json
from worldmodels.core.errors import UserError, report_errors

CSV = "generalise_seeds.csv"
MODELS = ("dnc", "lstm")


def read_errors(folder: Path) -> tuple[list[int], list[int], dict[str, np.ndarray], int]:
    """(lengths, seeds, per model its errors `[seeds, lengths]`, the longest trained length) from
    `folder/generalise_seeds.csv` and the first seed's DNC settings."""
    path = folder / CSV
    if not path.exists():
        raise UserError(f"{path}: not found; run python -m dnc.tasks TASK --generalise --seeds S [S ...] first")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    columns = rows[0].keys() if rows else ()
    seeds = sorted(int(m.group(1)) for name in columns if (m := re.fullmatch(r"dnc_seed(\d+)", name)))
    if not seeds:
        raise UserError(f"{path}: no dnc_seedS columns; not a generalise_seeds.csv")
    try:
        lengths = [int(row["length"]) for row in rows]
        errors = {m: np.array([[float(row[f"{m}_seed{s}"]) for row in rows] for s in seeds]) for m in MODELS}
    except (KeyError, ValueError) as error:
        raise UserError(f"{path}: a row lacks a length or a seed's error ({error})") from error
    settings = folder / f"seed{seeds[0]}" / "dnc" / "settings.json"
    try:
        trained = int(json.loads(settings.read_text())["max_length"])
    except (OSError, ValueError, KeyError) as error:
        raise UserError(f"{settings}: cannot read the trained max_length ({error})") from error
    return lengths, seeds, errors, trained


def summarize(lengths: list[int], seeds: list[int], errors: dict[str, np.ndarray], trained: int,
              rng: np.random.Generator) -> dict:
    """Per length each model's mean over seeds and bootstrap interval, and Welch's test of the DNC
    against the LSTM."""
    rows = []
    for i, length in enumerate(lengths):
        row = {"length": length, "trained": length <= trained}
        for m in MODELS:
            row[m] = stats.mean_interval(errors[m][:, i], rng)._asdict()
        row["difference"] = stats.welch(errors["dnc"][:, i], errors["lstm"][:, i])._asdict()
        rows.append(row)
    return {"seeds": seeds, "trained_max_length": trained, "rows": rows,
            "highlight": [n for n in (trained, 2 * trained, 3 * trained, 4 * trained) if n in lengths]}


def _g(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.3g}"


def markdown(report: dict, folder: Path) -> str:
    seeds = ", ".join(map(str, report["seeds"]))
    lines = [f"# Generalisation over seeds: {folder}", "",
             f"Seeds {seeds}; trained on lengths up to {report['trained_max_length']}. Error = mean |answer - sum| "
             "over the test batches (thesis Figure A.6). Intervals are 95% over the seed errors: each model's a "
             "percentile bootstrap, the difference Welch's t (with few seeds the bootstrap's is too narrow).", "",
             "| length | DNC [95%] | LSTM [95%] | DNC - LSTM [Welch 95%] | p |", "|---|---|---|---|---|"]
    for row in report["rows"]:
        d, lo, w = row["dnc"], row["lstm"], row["difference"]
        mark = " (trained)" if row["trained"] else (" **" if row["length"] in report["highlight"] else "")
        lines.append(f"| {row['length']}{mark} | {_g(d['estimate'])} [{_g(d['low'])}, {_g(d['high'])}] | "
                     f"{_g(lo['estimate'])} [{_g(lo['low'])}, {_g(lo['high'])}] | {_g(w['difference'])} "
                     f"[{_g(w['low'])}, {_g(w['high'])}] | {_g(w['p'])} |")
    return "\n".join(lines) + "\n"


def summary_line(report: dict) -> str:
    parts = []
    for row in report["rows"]:
        if row["length"] in report["highlight"]:
            w = row["difference"]
            parts.append(f"length {row['length']}: DNC {_g(row['dnc']['estimate'])}, LSTM "
                         f"{_g(row['lstm']['estimate'])}, difference {_g(w['difference'])} [{_g(w['low'])}, "
                         f"{_g(w['high'])}], p = {_g(w['p'])}")
    return "; ".join(parts)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", help="DATA_DIR/dnc/TASK, where dnc.tasks --generalise --seeds wrote "
                                       "generalise_seeds.csv")
    args = parser.parse_args(argv)
    folder = Path(args.folder)
    lengths, seeds, errors, trained = read_errors(folder)
    report = summarize(lengths, seeds, errors, trained, np.random.default_rng(0))
    write_json(folder / "generalise_report.json", without_nan(report))
    with atomic_write(folder / "generalise_report.md") as temporary:
        temporary.write_text(markdown(report, folder))
    print(f"{folder / 'generalise_report.md'}: {summary_line(report)}")
    return report


if __name__ == "__main__":
    report_errors(main)(sys.argv[1:])
