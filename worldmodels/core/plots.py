"""PNG plots of the training logs (the thesis's Figures 5.1 and 5.2 are of this kind), and of results over
seeds."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from worldmodels.core.artefacts import atomic_write
from worldmodels.core.logs import read_log


def save_figure(figure, path: str | os.PathLike) -> Path:
    """Lay out `figure`, write it to `path` as a PNG atomically, and close it."""
    import matplotlib.pyplot as plt  # lazy: matplotlib loads only when a plot is drawn

    figure.tight_layout()
    path = Path(path)
    with atomic_write(path) as temporary:
        figure.savefig(temporary, format="png", dpi=100)
    plt.close(figure)
    return path


def _pyplot():
    import matplotlib  # lazy: matplotlib loads only when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: after choosing the Agg backend

    return plt


def plot_log(log: str | os.PathLike, x: str, ys: list[str], path: str | os.PathLike, title: str = "",
             logy: bool = False) -> Path:
    """Plot columns `ys` of a log.csv against column `x`, one panel per column."""
    plt = _pyplot()
    rows = read_log(log)
    figure, axes = plt.subplots(1, len(ys), figsize=(4.5 * len(ys), 3.2), squeeze=False)
    for axis, y in zip(axes[0], ys, strict=True):
        points = [(float(r[x]), float(r[y])) for r in rows if r.get(y) not in (None, "")]
        if points:
            axis.plot(*zip(*points, strict=True))
        axis.set_xlabel(x)
        axis.set_ylabel(y)
        if logy:
            axis.set_yscale("log")
        axis.grid(alpha=0.3)
    if title:
        figure.suptitle(title)
    return save_figure(figure, path)


def plot_bars(categories: list[str], series: dict[str, list[float | None]], path: str | os.PathLike,
              title: str = "", ylabel: str = "") -> Path:
    """A grouped bar chart of shares in [0, 1]: a group per category, a bar per series (in the legend);
    a value None draws no bar."""
    plt = _pyplot()
    width = 0.8 / len(series)
    figure, axis = plt.subplots(figsize=(5 + 0.25 * len(categories) * len(series), 4))
    for i, (label, values) in enumerate(series.items()):
        shown = [(c + (i - (len(series) - 1) / 2) * width, v) for c, v in enumerate(values) if v is not None]
        bars = axis.bar([x for x, _ in shown], [v for _, v in shown], width, label=label)
        axis.bar_label(bars, labels=[f"{v:.0%}" for _, v in shown], fontsize=6, padding=1)
    axis.set_xticks(range(len(categories)), categories, rotation=30, ha="right")
    axis.set_ylim(0, 1.12)
    axis.set_ylabel(ylabel)
    axis.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axis.grid(axis="y", alpha=0.3)
    if title:
        axis.set_title(title, fontsize=10)
    return save_figure(figure, path)


def plot_seed_curves(panels: dict[str, dict[str, list[tuple[list[float], list[float]]]]], path: str | os.PathLike,
                     title: str = "", xlabel: str = "") -> Path:
    """Curves over several seeds, one panel per entry of `panels` (its title -> group -> one `(xs, ys)`
    per seed): each seed a thin line, each group's mean over the seeds (at the x values every seed
    has) a thick line with a band of plus and minus one standard deviation."""
    plt = _pyplot()
    figure, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.4), squeeze=False)
    for axis, (panel, groups) in zip(axes[0], panels.items(), strict=True):
        for index, (group, curves) in enumerate(groups.items()):
            color = f"C{index}"
            for xs, ys in curves:
                axis.plot(xs, ys, color=color, alpha=0.3, linewidth=0.8)
            common = sorted(set.intersection(*(set(xs) for xs, _ in curves))) if curves else []
            if common:
                table = np.array([[dict(zip(xs, ys, strict=True))[x] for x in common] for xs, ys in curves])
                mean, spread = table.mean(0), table.std(0)
                axis.plot(common, mean, color=color, linewidth=2, label=f"{group} ({len(curves)} seeds)")
                axis.fill_between(common, mean - spread, mean + spread, color=color, alpha=0.15)
        axis.set_title(panel, fontsize=10)
        axis.set_xlabel(xlabel)
        axis.grid(alpha=0.3)
        if axis.get_legend_handles_labels()[1]:
            axis.legend(fontsize=7)
    if title:
        figure.suptitle(title)
    return save_figure(figure, path)


def plot_seed_means(groups: dict[str, list[float]], intervals: dict[str, tuple[float, float, float]],
                    path: str | os.PathLike, title: str = "", ylabel: str = "") -> Path:
    """Each group's seed means as points and their mean with its interval (`(estimate, low, high)`)
    as a bar."""
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(1.8 + 1.6 * len(groups), 3.6))
    for index, (group, means) in enumerate(groups.items()):
        estimate, low, high = intervals[group]
        axis.errorbar([index], [estimate], yerr=[[estimate - low], [high - estimate]], fmt="o", color="black",
                      capsize=6, markersize=7, zorder=3)
        axis.scatter(np.full(len(means), index) + np.linspace(-0.12, 0.12, len(means)), means, color=f"C{index}",
                     alpha=0.8, zorder=2)
    axis.set_xticks(range(len(groups)), list(groups), rotation=15, ha="right", fontsize=8)
    axis.set_xlim(-0.6, len(groups) - 0.4)
    axis.set_ylabel(ylabel)
    axis.grid(axis="y", alpha=0.3)
    if title:
        axis.set_title(title, fontsize=10)
    return save_figure(figure, path)
