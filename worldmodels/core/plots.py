"""PNG plots of the training logs (the thesis's Figures 5.1 and 5.2 are of this kind)."""

from __future__ import annotations

import os
from pathlib import Path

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


def plot_log(log: str | os.PathLike, x: str, ys: list[str], path: str | os.PathLike, title: str = "",
             logy: bool = False) -> Path:
    """Plot columns `ys` of a log.csv against column `x`, one panel per column."""
    import matplotlib  # lazy: matplotlib loads only when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: after choosing the Agg backend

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
    import matplotlib  # lazy: matplotlib loads only when a plot is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: after choosing the Agg backend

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
