"""The two toy tasks of thesis appendix A: the MDN on an inverted sinusoid (A.1) and CMA-ES on the
shifted Schaffer function (A.2), each a check that the component works, with the thesis's figures.

    python -m worldmodels.toys mdn --out toys/        # A.1: Figures A.1-A.3, ~10 s
    python -m worldmodels.toys mdn --out toys/ --full # longer training (20,000 steps), ~40 s
    python -m worldmodels.toys mdn --out toys/ --data ha   # Bishop's / Ha's variant of the data
    python -m worldmodels.toys cmaes --out toys/      # A.2: a Figure A.4-style PNG, ~5 s

(wall-clock times of the whole command, imports included, on 2 cores of an AMD EPYC.)

A.1 (`mdn`): y ~ U[0, 1) (500 points), x = sin(2 pi y) + 0.2 U[0, 1) cos(2 pi y + 2) (eqs. A.1, A.2),
a one-to-many mapping from x to y. A feedforward network trained with MSE learns the conditional
mean of y (Figure A.2), which lies between the branches; the same network with the project's MDN
head (`worldmodels.memory.mdn`), trained on the negative log-likelihood and sampled with the
project's sampler (`worldmodels.memory.sampler`), puts its samples on the branches (Figure A.3). The
losses are compared as NLLs per point in the units of y: the MSE fit as a Gaussian with the variance
of its residuals, N(y; f(x), MSE), against the mixture. Writes `figure_a1_data.png`, `figure_a2_mse.png`,
`figure_a3_mdn.png` and `mdn_toy.json`.

A.2 (`cmaes`): f(x, y) = 0.5 + (sin^2[(x-10)^2 - (y-10)^2] - 0.5) / [1 + 0.001((x-10)^2 + (y-10)^2)]^2
(eq. A.3), minimum f(10, 10) = 0; the fitness maximised is F(s) = -(f(s) - f(10, 10))^2. CMA-ES with
lambda 64 and mu = 1/4 (the thesis's settings) from s = (0, 0) with sigma0 = 5. Writes
`figure_a4_cmaes.png` (population in red, mean in green, solution in blue over the contours of f, at
a few generations), `cmaes_toy.csv` (one row per generation) and `cmaes_toy.json`.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from worldmodels.control.cmaes import CMAES
from worldmodels.core.artefacts import atomic_write
from worldmodels.core.errors import report_errors
from worldmodels.memory.mdn import MDNHead, mdn_nll
from worldmodels.memory.sampler import draw, sample_mixture

SOLUTION = np.array([10.0, 10.0])  # the optimum of the shifted Schaffer function (eq. A.3)


# -- A.2: CMA-ES on the shifted Schaffer function ------------------------------------------------------

def shifted_schaffer(s: np.ndarray) -> np.ndarray:
    """Eq. A.3 for points `s` (..., 2) -> (...): 0.5 + (sin^2(a - b) - 0.5) / (1 + 0.001 (a + b))^2 with
    a = (s_1 - 10)^2, b = (s_2 - 10)^2; 0 at (10, 10)."""
    a, b = (s[..., 0] - SOLUTION[0]) ** 2, (s[..., 1] - SOLUTION[1]) ** 2
    return 0.5 + (np.sin(a - b) ** 2 - 0.5) / (1 + 0.001 * (a + b)) ** 2


def schaffer_fitness(s: np.ndarray) -> np.ndarray:
    """The thesis's fitness to maximise, F(s) = -(f(s) - f(10, 10))^2: (..., 2) -> (...)."""
    return -(shifted_schaffer(s) - shifted_schaffer(SOLUTION)) ** 2


def run_schaffer(seed: int = 0, sigma0: float = 5.0, x0=(0.0, 0.0), lambda_: int = 64, mu: float = 0.25,
                 generations: int = 100, tolerance: float = 1e-3, keep_going: bool = False) -> dict:
    """Run CMA-ES on the shifted Schaffer function until the mean is within `tolerance` of (10, 10)
    (unless `keep_going`) or for `generations` generations.

    Returns a dict: `reached` (the first generation whose mean is within `tolerance`, or None),
    `generations` (run), `mean` (2,), `history` (one dict per generation: generation, distance of the
    mean, best fitness of the generation, sigma) and `populations` {generation: ((lambda, 2) candidates,
    (2,) mean they were drawn around)}, generation 0 being the first population.
    """
    es = CMAES(np.asarray(x0, dtype=np.float64), sigma0, seed=seed, lambda_=lambda_, mu=mu, maximize=True)
    history, populations, reached = [], {}, None
    for _ in range(generations):
        mean = es.mean.copy()
        X = es.ask()                                                          # (lambda, 2)
        F = schaffer_fitness(X)                                               # (lambda,)
        populations[es.generation] = (X, mean)
        es.tell(X, F)
        distance = float(np.linalg.norm(es.mean - SOLUTION))
        history.append({"generation": es.generation, "distance": distance, "best_fitness": float(F.max()),
                        "sigma": es.sigma})
        if reached is None and distance < tolerance:
            reached = es.generation
            if not keep_going:
                break
    return {"reached": reached, "generations": es.generation, "mean": es.mean, "history": history,
            "populations": populations, "evaluations": es.evaluations}


def plot_schaffer(result: dict, path: Path, panels: int = 6) -> Path:
    """Figure A.4: the population (red), its mean (green) and the solution (blue) over the contours of
    f, at `panels` generations spread over the run."""
    plt = _pyplot()
    recorded = sorted(result["populations"])
    chosen = sorted({recorded[round(i * (len(recorded) - 1) / max(1, panels - 1))] for i in range(panels)})
    columns = min(3, len(chosen))
    rows = math.ceil(len(chosen) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(4 * columns, 3.8 * rows), squeeze=False)
    for axis in axes.flat[len(chosen):]:
        axis.set_visible(False)
    for axis, generation in zip(axes.flat, chosen, strict=False):
        X, mean = result["populations"][generation]
        points = np.vstack([X, mean, SOLUTION])
        centre = (points.max(0) + points.min(0)) / 2
        half = max(float((points.max(0) - points.min(0)).max()) / 2 * 1.15, 1e-6)
        u = np.linspace(centre[0] - half, centre[0] + half, 300)
        v = np.linspace(centre[1] - half, centre[1] + half, 300)
        U, V = np.meshgrid(u, v)
        axis.contourf(U, V, shifted_schaffer(np.stack([U, V], axis=-1)), levels=20, cmap="Greys", alpha=0.6)
        axis.scatter(X[:, 0], X[:, 1], s=8, c="red", label="population")
        axis.scatter(*mean, s=40, c="green", label="mean")
        axis.scatter(*SOLUTION, s=40, c="blue", label="solution (10, 10)")
        axis.set_title(f"generation {generation + 1}")
        axis.set_aspect("equal")
    axes.flat[0].legend(loc="lower right", fontsize=7)
    figure.suptitle("CMA-ES (lambda 64, mu 1/4) on the shifted Schaffer function")
    figure.tight_layout()
    return _save(figure, path)


def cmaes_toy(out: Path, seed: int = 0, sigma0: float = 5.0, generations: int = 100,
              keep_going: bool = False) -> dict:
    """Appendix A.2 into folder `out`; returns the summary also written to `cmaes_toy.json`."""
    out = Path(out)
    result = run_schaffer(seed=seed, sigma0=sigma0, generations=generations, keep_going=keep_going)
    plot_schaffer(result, out / "figure_a4_cmaes.png")
    table = io.StringIO()
    writer = csv.DictWriter(table, fieldnames=list(result["history"][0]))
    writer.writeheader()
    writer.writerows(result["history"])
    _write_text(out / "cmaes_toy.csv", table.getvalue())
    summary = {"seed": seed, "sigma0": sigma0, "lambda_": 64, "mu": 0.25, "reached_within_1e-3": result["reached"],
               "generations": result["generations"], "evaluations": result["evaluations"],
               "final_mean": result["mean"].tolist(), "final_distance": result["history"][-1]["distance"]}
    _write_text(out / "cmaes_toy.json", json.dumps(summary, indent=2) + "\n")
    return summary


# -- A.1: the MDN on an inverted sinusoid --------------------------------------------------------------

def inverted_sinusoid(rng: np.random.Generator, points: int = 500,
                      data: str = "thesis") -> tuple[np.ndarray, np.ndarray]:
    """The toy data (x, y), each (points,): `thesis` is eqs. A.1-A.2, y ~ U[0, 1),
    x = sin(2 pi y) + 0.2 U[0, 1) cos(2 pi y + 2); `ha` is Bishop's (1994) / Ha's (2015) variant,
    y ~ U[-10.5, 10.5), x = 7 sin(0.75 y) + 0.5 y + N(0, 1)."""
    if data == "thesis":
        y = rng.random(points)
        x = np.sin(2 * np.pi * y) + 0.2 * rng.random(points) * np.cos(2 * np.pi * y + 2)
    elif data == "ha":
        y = rng.uniform(-10.5, 10.5, points)
        x = 7 * np.sin(0.75 * y) + 0.5 * y + rng.standard_normal(points)
    else:
        raise ValueError(f"inverted_sinusoid: data must be 'thesis' or 'ha', got {data!r}")
    return x, y


def fit_mse_and_mdn(x: np.ndarray, y: np.ndarray, seed: int = 0, steps: int = 3000, hidden: int = 24,
                    mixtures: int = 5, lr: float = 5e-3) -> dict:
    """Train the same one-hidden-layer tanh network twice on (x, y), full batch with Adam: with a linear
    output and MSE, and with `MDNHead(hidden, 1, mixtures)` and `mdn_nll`. Inputs and targets are
    standardised for training; the returned losses are in the units of y.

    Returns a dict with `mse` (of the MSE fit), `mse_nll` (its NLL per point as N(y; f(x), mse)), `mdn_nll`
    (the mixture's NLL per point), `mse_net`, `mdn_net` (the torch modules) and `scale`
    (x_mean, x_std, y_mean, y_std).
    """
    x_mean, x_std, y_mean, y_std = x.mean(), x.std(), y.mean(), y.std()
    inputs = torch.as_tensor((x - x_mean) / x_std, dtype=torch.float32)[:, None]   # (N, 1)
    targets = torch.as_tensor((y - y_mean) / y_std, dtype=torch.float32)[:, None]  # (N, 1)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        mse_net = nn.Sequential(nn.Linear(1, hidden), nn.Tanh(), nn.Linear(hidden, 1))
        mdn_net = nn.Sequential(nn.Linear(1, hidden), nn.Tanh(), MDNHead(hidden, 1, mixtures, layout="per_dimension"))

    def train(net, loss_of):
        optimizer = torch.optim.Adam(net.parameters(), lr=lr)
        for _ in range(steps):
            optimizer.zero_grad()
            loss = loss_of(net)
            loss.backward()
            optimizer.step()
        with torch.no_grad():
            return float(loss_of(net))

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matrices: one thread is ~10x faster on a busy machine, and reproducible
    try:
        mse = train(mse_net, lambda net: (net(inputs) - targets).pow(2).mean())        # standardised units
        nll = train(mdn_net, lambda net: mdn_nll(net(inputs), targets).mean())         # (N,) -> ()
    finally:
        torch.set_num_threads(threads)
    mse_original = mse * y_std ** 2
    return {"mse": mse_original, "mse_nll": 0.5 * math.log(2 * math.pi * mse_original) + 0.5,
            "mdn_nll": nll + math.log(y_std),  # the density of y is that of (y - mean) / std, over std
            "mse_net": mse_net, "mdn_net": mdn_net, "scale": (x_mean, x_std, y_mean, y_std)}


def predict_mse(fit: dict, x: np.ndarray) -> np.ndarray:
    """The MSE network's prediction of y at `x` (N,) -> (N,)."""
    x_mean, x_std, y_mean, y_std = fit["scale"]
    with torch.no_grad():
        out = fit["mse_net"](torch.as_tensor((x - x_mean) / x_std, dtype=torch.float32)[:, None])
    return out[:, 0].double().numpy() * y_std + y_mean


def sample_mdn(fit: dict, x: np.ndarray, rng: np.random.Generator, temperature: float = 1.0) -> np.ndarray:
    """One sample of y from the mixture at each `x` (N,) -> (N,), with the project's sampler."""
    x_mean, x_std, y_mean, y_std = fit["scale"]
    with torch.no_grad():
        mixture = fit["mdn_net"](torch.as_tensor((x - x_mean) / x_std, dtype=torch.float32)[:, None])
    logpi, mu, logsigma = (t.double().numpy() for t in mixture)                   # each (N, 1, M)
    uniforms, normals = draw(rng, len(x), 1)                                        # (N, 1), (N, 1)
    return sample_mixture(logpi, mu, logsigma, uniforms, normals, temperature)[:, 0] * y_std + y_mean


def mdn_toy(out: Path, seed: int = 0, steps: int = 3000, data: str = "thesis", points: int | None = None,
            hidden: int = 24, mixtures: int = 5) -> dict:
    """Appendix A.1 into folder `out`; returns the summary also written to `mdn_toy.json`."""
    out = Path(out)
    points = points or (500 if data == "thesis" else 2500)
    x, y = inverted_sinusoid(np.random.default_rng([seed, 1]), points, data)
    fit = fit_mse_and_mdn(x, y, seed=seed, steps=steps, hidden=hidden, mixtures=mixtures)
    grid = np.linspace(x.min(), x.max(), points)
    samples = sample_mdn(fit, grid, np.random.default_rng([seed, 2]))
    plt = _pyplot()
    for name, title, overlay in (
            ("figure_a1_data.png", "Figure A.1: the inverted sinusoid", None),
            ("figure_a2_mse.png", "Figure A.2: predictions of the network trained with MSE", predict_mse(fit, grid)),
            ("figure_a3_mdn.png", "Figure A.3: samples from the network trained as an MDN", samples)):
        figure, axis = plt.subplots(figsize=(6, 4.5))
        axis.scatter(x, y, s=6, c="tab:blue", alpha=0.5, label="data")
        if overlay is not None:
            axis.scatter(grid, overlay, s=6, c="red", alpha=0.7, label="predictions")
            axis.legend(loc="best", fontsize=8)
        axis.set_xlabel("x")
        axis.set_ylabel("y")
        axis.set_title(title, fontsize=10)
        figure.tight_layout()
        _save(figure, out / name)
    summary = {"seed": seed, "data": data, "points": points, "steps": steps, "hidden": hidden, "mixtures": mixtures,
               "mse": fit["mse"], "mse_nll": fit["mse_nll"], "mdn_nll": fit["mdn_nll"]}
    _write_text(out / "mdn_toy.json", json.dumps(summary, indent=2) + "\n")
    return summary


# -- helpers and the command line --------------------------------------------------------------------

def _pyplot():
    import matplotlib  # lazy: matplotlib loads only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: after choosing the Agg backend

    return plt


def _save(figure, path: Path) -> Path:
    with atomic_write(path) as temporary:
        figure.savefig(temporary, format="png", dpi=100)
    _pyplot().close(figure)
    return path


def _write_text(path: Path, text: str) -> None:
    with atomic_write(path) as temporary:
        temporary.write_text(text)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m worldmodels.toys", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    tasks = parser.add_subparsers(dest="task", required=True)
    mdn = tasks.add_parser("mdn", help="A.1: MSE against MDN on the inverted sinusoid (Figures A.1-A.3)")
    mdn.add_argument("--out", type=Path, required=True, help="folder for the PNGs and mdn_toy.json")
    mdn.add_argument("--seed", type=int, default=0, help="seeds the data, the initial weights and the samples")
    mdn.add_argument("--steps", type=int, default=3000, help="Adam steps per network (full batch)")
    mdn.add_argument("--full", action="store_true", help="the long run: 20,000 steps")
    mdn.add_argument("--data", choices=("thesis", "ha"), default="thesis",
                     help="thesis: eqs. A.1-A.2; ha: x = 7 sin(0.75 y) + 0.5 y + N(0, 1) (Bishop 1994, Ha 2015)")
    mdn.add_argument("--points", type=int, default=None, help="data points (default 500 thesis, 2,500 ha)")
    mdn.add_argument("--hidden", type=int, default=24, help="tanh units of the hidden layer")
    mdn.add_argument("--mixtures", type=int, default=5, help="Gaussians in the MDN")
    es = tasks.add_parser("cmaes", help="A.2: CMA-ES on the shifted Schaffer function (Figure A.4)")
    es.add_argument("--out", type=Path, required=True, help="folder for the PNG, cmaes_toy.csv and .json")
    es.add_argument("--seed", type=int, default=0, help="seeds CMA-ES's generator")
    es.add_argument("--sigma0", type=float, default=5.0, help="initial step size (>= 5 converges in ~23 generations)")
    es.add_argument("--generations", type=int, default=100, help="at most this many generations")
    es.add_argument("--full", action="store_true",
                    help="keep going for all --generations after reaching (10, 10) (the thesis's longer picture)")
    args = parser.parse_args(argv)
    if args.task == "mdn":
        if args.steps < 1 or (args.points is not None and args.points < 2) or args.hidden < 1 or args.mixtures < 1:
            parser.error("--steps, --hidden, --mixtures must be >= 1 and --points >= 2")
        summary = mdn_toy(args.out, seed=args.seed, steps=20000 if args.full else args.steps, data=args.data,
                          points=args.points, hidden=args.hidden, mixtures=args.mixtures)
        print(f"A.1 MDN toy ({summary['data']} data, {summary['points']} points, {summary['steps']} steps): "
              f"MSE fit: mse {summary['mse']:.4f}, NLL {summary['mse_nll']:.3f} nats/point as N(y; f(x), mse); "
              f"MDN fit: NLL {summary['mdn_nll']:.3f} nats/point; figures in {args.out}")
    else:
        if not (math.isfinite(args.sigma0) and args.sigma0 > 0) or args.generations < 1:
            parser.error("--sigma0 must be > 0 and --generations >= 1")
        summary = cmaes_toy(args.out, seed=args.seed, sigma0=args.sigma0, generations=args.generations,
                            keep_going=args.full)
        reached = summary["reached_within_1e-3"]
        print(f"A.2 CMA-ES toy (lambda 64, mu 1/4, sigma0 {args.sigma0}): "
              + (f"mean within 1e-3 of (10, 10) after {reached} generations ({64 * reached} evaluations)"
                 if reached else f"not within 1e-3 of (10, 10) after {summary['generations']} generations")
              + f"; final mean ({summary['final_mean'][0]:.6f}, {summary['final_mean'][1]:.6f}); "
              f"figure in {args.out}")
    return summary


if __name__ == "__main__":
    report_errors(main)()
