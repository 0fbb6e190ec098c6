"""CMA-ES `tell` time per generation: ours (worldmodels/control/cmaes.py) against pycma in the same
process.

Two cases, population lambda = 64 with mu = 1/4 as in the thesis:
- n = 1,088 (the Take Cover controller, Table 4.6) with the full covariance;
- n = 8,400 (the Pommerman controller) with the diagonal covariance (sep-CMA).
pycma (`pip install cma`) runs with the same settings and CSA step size (it would use TPA above 300
dimensions); it is skipped when not installed. The fitness is the sphere; only `tell` is timed, over
`--generations` generations after `--warmup` (so the lazy eigendecomposition is included at its
natural rate in the full case). BLAS threads: `--threads` (default 1) sets OPENBLAS/OMP/MKL_NUM_THREADS
before NumPy is imported.

    python bench/bench_cmaes.py                  # both cases, ~1-2 minutes on 2 cores
    python bench/bench_cmaes.py --generations 10 --threads 2
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path


def time_generations(make, ask, tell, generations: int, warmup: int) -> tuple[float, float, float]:
    """Seconds per generation after `warmup` untimed ones: mean and median of `tell`, mean of `ask` + `tell`."""
    import numpy as np

    es = make()
    tells, totals = [], []
    for g in range(warmup + generations):
        start = time.perf_counter()
        X = np.asarray(ask(es), dtype=np.float64)
        asked = time.perf_counter()
        F = (X ** 2).sum(axis=1)
        told = time.perf_counter()
        tell(es, X, F)
        end = time.perf_counter()
        if g >= warmup:
            tells.append(end - told)
            totals.append(end - told + asked - start)
    return float(np.mean(tells)), float(np.median(tells)), float(np.mean(totals))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--generations", type=int, default=20, help="timed generations per case")
    parser.add_argument("--warmup", type=int, default=3, help="untimed generations first")
    parser.add_argument("--threads", type=int, default=1, help="BLAS threads")
    parser.add_argument("--no_pycma", action="store_true", help="time ours only")
    args = parser.parse_args()
    for variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[variable] = str(args.threads)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import numpy as np

    from worldmodels.control.cmaes import CMAES

    try:
        import cma
    except ImportError:
        cma = None
    if args.no_pycma:
        cma = None

    print(f"lambda 64, mu 1/4, sphere; {args.generations} timed generations after {args.warmup}; "
          f"BLAS threads {args.threads}; numpy {np.__version__}"
          + (f"; pycma {cma.__version__}" if cma else "; pycma not used"))
    print("milliseconds per generation: tell mean, tell median, ask+tell mean;")
    print("r.tell, r.all = pycma / ours of the tell means and of the ask+tell means")
    print(f"{'case':<18}{'ours tell':>11}{'median':>9}{'ask+tell':>10}{'pycma tell':>12}{'median':>9}"
          f"{'ask+tell':>10}{'r.tell':>7}{'r.all':>7}")
    for n, diagonal in ((1088, False), (8400, True)):
        rng = np.random.default_rng(0)
        x0 = rng.standard_normal(n)

        def ours(n=n, diagonal=diagonal, x0=x0):
            return CMAES(x0, 1.0, seed=1, lambda_=64, mu=0.25, diagonal=diagonal)

        mean, median, total = time_generations(ours, lambda es: es.ask(), lambda es, X, F: es.tell(X, F),
                                  args.generations, args.warmup)
        row = f"{f'n={n} ' + ('diagonal' if diagonal else 'full'):<18}{1e3 * mean:>11.2f}{1e3 * median:>9.2f}"
        row += f"{1e3 * total:>10.2f}"
        if cma is not None:
            def theirs(n=n, diagonal=diagonal, x0=x0):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    return cma.CMAEvolutionStrategy(x0, 1.0, {
                        "seed": 1, "verbose": -9, "popsize": 64, "CMA_mu": 16, "CMA_diagonal": diagonal,
                        "AdaptSigma": cma.sigma_adaptation.CMAAdaptSigmaCSA})

            p_mean, p_median, p_total = time_generations(
                theirs, lambda es: es.ask(), lambda es, X, F: es.tell(list(X), F.tolist()),
                args.generations, args.warmup)
            row += f"{1e3 * p_mean:>12.2f}{1e3 * p_median:>9.2f}{1e3 * p_total:>10.2f}"
            row += f"{p_mean / mean:>7.2f}{p_total / total:>7.2f}"
        print(row, flush=True)


if __name__ == "__main__":
    main()
