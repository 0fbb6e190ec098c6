"""Benchmark the DNC: forward+backward time and activation memory per timestep.

Configurations: B = 1 and 32 with N = 256, W = 64, R = 4, hidden 256 (the thesis's sizes), the
dense link and the sparse link with K = 8, each also with the memory kept every
`--memory_checkpoint` steps only, and N = 1024 dense and sparse. Every figure is compared
with a baseline run in the same process: `reference_forward` below, a straightforward batched
DNC written from the equations and left to autograd (it shares the `DNC`'s weights, and its
outputs are checked against the `DNC`'s before anything is timed).

    python bench/bench_dnc.py                  # 2 threads, 16 timesteps, 5 rounds
    python bench/bench_dnc.py --threads 1 --repeats 9
    python bench/bench_dnc.py --quick          # B = 32 only, 3 rounds
    python bench/bench_dnc.py --memory_only    # the saved-bytes counts only, no timing
    python bench/bench_dnc.py --kernel_threads pool   # the kernels split on Python threads (the fallback)
    GOMP_SPINCOUNT=300000 python bench/bench_dnc.py   # libgomp's default spin (the benchmark sets 10000)
    python bench/bench_dnc.py --against /tmp/before   # against another checkout's dnc/ (see below)

`--against DIR` times this checkout's DNC against the `dnc/` package of another checkout `DIR`
(for example `git worktree add /tmp/before HEAD~1`), paired round by round in one process: the
dense and the sparse (K = 8) step at B = 32, N = 256, and the training rates of the quick MDN-DNC
(`dtc-quick/mdn-dnc`: N = 64, W = 32, R = 4, hidden 256) and of the thesis's (`dtc/mdn-dnc`: N = 256,
W = 64, R = 4, hidden 512), batches of 16 (an MDN-RNN of this checkout whose DNC is either
package's, with the same weights). `paired` below 1 is faster than
the other checkout.

Time: forward+backward passes over `--steps` timesteps, divided by the timesteps, after one
warm-up pass each (which also compiles the Numba kernels). The configurations of a group (B = 1
or 32 at N = 256, with the reference first; N = 1024) are timed in rounds, one pass of each per
round, the order alternating, so that every configuration meets the same load (on a shared
machine the load changes from one minute to the next, and configurations timed one after another
gave ratios that moved by several percent from one run to the next). Printed: the best and the
median of the `--repeats` rounds, and `paired`, the median over the rounds of the time relative
to the group's first configuration in the same round (the steadiest ratio).
Activation memory: the bytes of the distinct tensor storages autograd keeps for backward
(counted with `dnc.fast.perf.count_saved`, which also sees what a memory checkpoint's tape holds),
divided by the timesteps; on CUDA also the peak allocated memory. The counts do not depend on the
machine or its load (`--memory_only` prints them without timing anything).
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# libgomp reads this once, when torch loads (dnc/fast/perf.py); an exported value is kept
os.environ.setdefault("GOMP_SPINCOUNT", "10000")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from dnc import DNC  # noqa: E402
from dnc.fast import threads as fast_threads  # noqa: E402
from dnc.fast.perf import count_saved, tune_allocator  # noqa: E402
from worldmodels.core.devices import torch_device  # noqa: E402
from worldmodels.memory.mdnrnn import MDNRNN, model_loss  # noqa: E402

EPS = 1e-6


# ---------------------------------------------------------------------------------------------
# The baseline: a plain batched DNC, every equation left to autograd
# ---------------------------------------------------------------------------------------------
def reference_forward(model: DNC, x: torch.Tensor) -> torch.Tensor:
    """The DNC's equations written out directly (docs/dnc.md, eqs. 1-14), with `model`'s weights."""
    T, B, _ = x.shape
    N, W, R, H = model.memory_slots, model.memory_width, model.read_heads, model.hidden_size
    z = lambda *s: x.new_zeros(*s)  # noqa: E731
    h, c, r = z(B, H), z(B, H), z(B, R * W)
    M, u, p, ww, wr, L = z(B, N, W), z(B, N), z(B, N), z(B, N), z(B, R, N), z(B, N, N)
    eye = torch.eye(N, dtype=x.dtype, device=x.device)

    def content(M, k, beta):
        num = k @ M.transpose(1, 2)
        den = (k.pow(2).sum(-1, keepdim=True) + EPS).sqrt() * (M.pow(2).sum(-1) + EPS).sqrt().unsqueeze(1) + EPS
        return torch.softmax(beta.unsqueeze(-1) * num / den, -1)

    ys = []
    for t in range(T):
        h, c = model.controller(torch.cat([x[t], r], -1), (h, c))
        xi = model.interface(h).clamp(-model.clip, model.clip)
        kr, br, kw, bw, e, v, f, ga, gw, pi = torch.split(xi, [R * W, R, W, 1, W, W, R, 1, 1, 3 * R], -1)
        kr, br, kw, bw = kr.view(B, R, W), 1 + F.softplus(br), kw.view(B, 1, W), 1 + F.softplus(bw)
        e, f, ga, gw, pi = e.sigmoid(), f.sigmoid(), ga.sigmoid(), gw.sigmoid(), pi.view(B, R, 3).softmax(-1)
        psi = (1 - f.unsqueeze(-1) * wr).prod(1)
        u = (u + ww.detach() - u * ww.detach()) * psi
        uh = EPS + (1 - EPS) * u
        s, phi = uh.sort(dim=-1, stable=True)
        a_sorted = (1 - s) * torch.cumprod(torch.cat([torch.ones_like(s[:, :1]), s[:, :-1]], -1), -1)
        a = torch.zeros_like(u).scatter(-1, phi, a_sorted)
        ww = gw * (ga * a + (1 - ga) * content(M, kw, bw).squeeze(1))
        M = M * (1 - ww.unsqueeze(-1) * e.unsqueeze(1)) + ww.unsqueeze(-1) * v.unsqueeze(1)
        L = ((1 - ww.unsqueeze(2) - ww.unsqueeze(1)) * L + ww.unsqueeze(2) * p.unsqueeze(1)) * (1 - eye)
        p = (1 - ww.sum(-1, keepdim=True)) * p + ww
        fw, bw_ = wr @ L.transpose(1, 2), wr @ L
        wr = pi[..., 0:1] * bw_ + pi[..., 1:2] * content(M, kr, br) + pi[..., 2:3] * fw
        r = (wr @ M).reshape(B, R * W)
        ys.append(model.output(torch.cat([h, r], -1)))
    return torch.stack(ys)


# ---------------------------------------------------------------------------------------------
def saved_bytes(run, model) -> int:
    """Bytes of the distinct storages autograd saves while `run()` builds its graph (the model's
    parameters, which backward also keeps, are not activations and are left out)."""
    with count_saved(exclude=list(model.parameters())) as counted:
        out = run()
    return counted.nbytes, out


def measure_group(configs, B, T, X, repeats, device, timed=True):
    """Time `configs` (`(name, model, forward)`, or `(name, model, forward, kernel_threads)` for a
    pass with another `dnc.fast.threads.KERNEL_THREADS`) at batch `B`, their passes interleaved.

    After one warm-up pass each (which also compiles the kernels), every round times one
    forward+backward pass of each configuration, in an order that alternates from round to round,
    so that all of them meet the same load on a shared machine: the ratios between them are then
    far steadier than those of configurations timed one after another. Returns one row per
    configuration: best and median ms per timestep, the median over rounds of the time relative to
    the first configuration (`paired`), saved MiB per timestep, and the CUDA peak.
    """
    x = torch.randn(T, B, X, device=device, generator=None)

    def one_pass(model, forward, *kernel_threads):
        default = fast_threads.KERNEL_THREADS
        fast_threads.KERNEL_THREADS = kernel_threads[0] if kernel_threads else default
        try:
            y = forward(model, x)
            y.sum().backward()
            getattr(forward, "after_backward", lambda _model: None)(model)  # an optimiser's step, say
        finally:
            fast_threads.KERNEL_THREADS = default
        if device.type == "cuda":
            torch.cuda.synchronize()
        model.zero_grad(set_to_none=True)

    times = {config[0]: [] for config in configs}
    if timed:
        for _, *config in configs:
            one_pass(*config)
        for round_ in range(repeats):
            for name, *config in (configs if round_ % 2 == 0 else configs[::-1]):
                t0 = time.perf_counter()
                one_pass(*config)
                times[name].append(time.perf_counter() - t0)
    rows = []
    first = times[configs[0][0]]
    for name, model, forward, *_ in configs:
        if device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        nbytes, y = saved_bytes(lambda: forward(model, x), model)  # noqa: B023 - called at once
        if timed and device.type == "cuda":
            y.sum().backward()
            model.zero_grad(set_to_none=True)
        del y
        peak = torch.cuda.max_memory_allocated() / T if timed and device.type == "cuda" else None
        t = times[name]
        row = dict(name=name, B=B, ms=None, median_ms=None, paired=None, mib=nbytes / T / 2**20,
                   peak_mib=None if peak is None else peak / 2**20)
        if timed:
            row.update(ms=min(t) / T * 1e3, median_ms=statistics.median(t) / T * 1e3,
                       paired=statistics.median(a / b for a, b in zip(t, first, strict=True)))
        rows.append(row)
    return rows


def dnc_forward(model, x):
    return model(x)[0]


# ---------------------------------------------------------------------------------------------
# Against another checkout
# ---------------------------------------------------------------------------------------------
def load_dnc_package(root: Path):
    """The `dnc` package of the checkout at `root`, imported as `dnc_against` (beside this one's).

    It is imported from a copy, `dnc_against/` in the temporary folder: Numba's cache of the other
    checkout's kernels names their module `dnc...`, which is this checkout's package here."""
    if not (root / "dnc" / "__init__.py").is_file():
        raise SystemExit(f"error: --against {root}: no dnc/__init__.py there")
    copy = Path(tempfile.gettempdir()) / f"bench_dnc_{hashlib.sha1(str(root).encode()).hexdigest()[:8]}" / "dnc_against"
    shutil.copytree(root / "dnc", copy, ignore=shutil.ignore_patterns("__pycache__"), dirs_exist_ok=True)
    init = copy / "__init__.py"
    spec = importlib.util.spec_from_file_location("dnc_against", init, submodule_search_locations=[str(init.parent)])
    package = importlib.util.module_from_spec(spec)
    sys.modules["dnc_against"] = package
    spec.loader.exec_module(package)
    return package


QUICK_MODEL = dict(z_dim=64, action_dim=2, hidden_dim=256, mixtures=5, predict_done=True, model_type="dnc",
                   memory_slots=64, memory_width=32, read_heads=4, done_pos_weight=10.0)
"""The quick MDN-DNC of `dtc-quick/mdn-dnc` (Take Cover's latent and actions)."""


THESIS_MODEL = dict(QUICK_MODEL, hidden_dim=512, memory_slots=256, memory_width=64)
"""The MDN-DNC of `dtc/mdn-dnc` (Table 4.7: N = 256, W = 64, R = 4, hidden 512)."""


def quick_model(dnc_class=None, sizes: dict = QUICK_MODEL) -> MDNRNN:
    """The quick MDN-DNC (or another of `sizes`) with seed-0 weights; with `dnc_class`, its DNC
    replaced by one of that class carrying the same weights."""
    torch.manual_seed(0)
    model = MDNRNN(**sizes)
    if dnc_class is not None:
        mine = model.core.dnc
        other = dnc_class(mine.input_size, mine.output_size, mine.hidden_size, mine.memory_slots,
                          mine.memory_width, mine.read_heads)
        other.load_state_dict(mine.state_dict())
        model.core.dnc = other
    return model


def training_pass(batch: int, steps: int):
    """A forward for `measure_group`: one training step of an MDN-RNN on a fixed random batch
    (`[steps, batch]` latents, actions, targets, dones), returning the loss; its `after_backward`
    is the Adam update."""
    g = torch.Generator().manual_seed(1)
    z = torch.randn(steps, batch, QUICK_MODEL["z_dim"], generator=g)
    a = torch.rand(steps, batch, QUICK_MODEL["action_dim"], generator=g)
    target = torch.randn(steps, batch, QUICK_MODEL["z_dim"], generator=g)
    done = torch.rand(steps, batch, generator=g) < 0.01
    mask = torch.ones(steps, batch, dtype=torch.bool)
    optimisers = {}

    def forward(model, _x):
        prediction, _ = model(z, a)
        return model_loss(prediction, target, done, mask, QUICK_MODEL["done_pos_weight"])[0]

    def after_backward(model):
        optimisers.setdefault(id(model), torch.optim.Adam(model.parameters(), lr=1e-4)).step()

    forward.after_backward = after_backward
    return forward


def against(a, device) -> int:
    """`--against`: this checkout's DNC paired with another checkout's (see the module docstring)."""
    other = load_dnc_package(Path(a.against).resolve())
    repeats = a.repeats if a.repeats is not None else 9
    T, X, Y, H, W, R, B = a.steps, 32, 32, 256, 64, 4, 32
    print(f"DNC against {a.against} ({other.__file__}): {device}, {torch.get_num_threads()} threads, "
          f"torch {torch.__version__}, T={T}, B={B}, {repeats} interleaved rounds, load average "
          f"{os.getloadavg()[0]:.2f}")

    def build(cls, **kw):
        torch.manual_seed(0)
        return cls(X, Y, hidden_size=H, memory_slots=256, memory_width=W, read_heads=R, **kw).to(device)

    rows = []
    for label, kw in (("dense", {}), ("sparse K=8", dict(sparse_k=8))):
        mine, theirs = build(DNC, **kw), build(other.DNC, **kw)
        with torch.no_grad():
            x = torch.randn(6, 3, X, device=device)
            err = (mine(x)[0] - theirs(x)[0]).abs().max().item()
        print(f"  N=256 {label}: max |difference| of the outputs {err:.2e}")
        rows += measure_group([(f"N=256 {label}, against", theirs, dnc_forward),
                               (f"N=256 {label}, this", mine, dnc_forward)], B, T, X, repeats, device)
    quick_b, quick_t = 16, 64
    forward = training_pass(quick_b, quick_t)
    for label, sizes in (("quick", QUICK_MODEL), ("thesis", THESIS_MODEL)):
        theirs, mine = quick_model(other.DNC, sizes).to(device), quick_model(None, sizes).to(device)
        rows += measure_group([(f"{label} MDN-DNC training, against", theirs, forward),
                               (f"{label} MDN-DNC training, this", mine, forward)],
                              quick_b, quick_t, X, repeats, device)
    print(f"\n{'configuration':34s} {'B':>3s} {'ms/step':>9s} {'median':>9s} {'paired':>7s} {'steps/s':>9s}")
    for r in rows:
        print(f"{r['name']:34s} {r['B']:3d} {r['ms']:9.3f} {r['median_ms']:9.3f} {r['paired']:7.3f} "
              f"{r['B'] * 1e3 / r['ms']:9.0f}")
    print("\npaired ratios, this checkout's time over the other's (median over rounds; below 1 is faster):")
    for mine in rows[1::2]:
        print(f"  {mine['name'].rsplit(',', 1)[0]:30s} {mine['paired']:.3f}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2, help="torch (and Numba) threads")
    ap.add_argument("--steps", type=int, default=16, help="timesteps per pass")
    ap.add_argument("--repeats", type=int, default=None,
                    help="timed passes of each configuration (interleaved; default 5, 3 with --quick); the "
                         "best and the median are reported")
    ap.add_argument("--quick", action="store_true", help="B = 32 only, 3 repeats unless --repeats says otherwise")
    ap.add_argument("--memory_checkpoint", type=int, default=8,
                    help="the spacing S of the configurations that keep the memory every S steps only")
    ap.add_argument("--gpu", action="store_true", help="run on CUDA (when available)")
    ap.add_argument("--no_tune_allocator", action="store_true", help="leave glibc malloc as it is")
    ap.add_argument("--kernel_threads", choices=("auto", "numba", "pool", "serial"), default="auto",
                    help="how the Numba kernels use the threads (dnc.fast.threads.KERNEL_THREADS)")
    ap.add_argument("--against", metavar="DIR", default=None,
                    help="time this checkout's DNC paired against the dnc/ package of the checkout DIR")
    ap.add_argument("--memory_only", action="store_true",
                    help="only count the saved bytes per timestep (no timing: the counts do not depend on load)")
    a = ap.parse_args(argv)
    timed = not a.memory_only
    torch.set_num_threads(a.threads)
    fast_threads.KERNEL_THREADS = a.kernel_threads
    tuned = False if a.no_tune_allocator else tune_allocator()
    device = torch_device(a.gpu)  # without CUDA: one line on stderr, then the CPU
    if a.against is not None:
        return against(a, device)
    repeats = a.repeats if a.repeats is not None else 3 if a.quick else 5
    if repeats < 1:
        ap.error(f"--repeats must be at least 1, got {repeats}")
    T, X, Y, H, W, R = a.steps, 32, 32, 256, 64, 4
    print(f"DNC benchmark: {device}, {torch.get_num_threads()} threads, torch {torch.__version__}, "
          f"T={T}, X={X}, H={H}, W={W}, R={R}, malloc tuned: {tuned}, "
          + (f"{repeats} interleaved rounds" if timed else "saved bytes only, nothing timed"))
    print(f"cpu: {os.cpu_count()} logical cores, load average {os.getloadavg()[0]:.2f} at start, "
          f"GOMP_SPINCOUNT={os.environ.get('GOMP_SPINCOUNT')}, kernels' threads: {a.kernel_threads} -> "
          f"{fast_threads.kernel_threading() if device.type == 'cpu' and fast_threads.kernels is not None else 'none'}")

    def build(N, **kw):
        torch.manual_seed(0)
        return DNC(X, Y, hidden_size=H, memory_slots=N, memory_width=W, read_heads=R, **kw).to(device)

    # correctness of the baseline against the module, before timing anything
    m = build(64)
    x = torch.randn(6, 3, X, device=device)
    with torch.no_grad():
        err = (reference_forward(m, x) - m(x)[0]).abs().max().item()
    print(f"reference vs DNC output, max |difference|: {err:.2e}")
    assert err < 1e-4, err

    rows = []
    batches = [32] if a.quick else [1, 32]
    S = a.memory_checkpoint
    # the kernels on Numba's threads against the pool of Python threads, where both can run
    against_pool = (device.type == "cpu" and fast_threads.kernels is not None
                    and fast_threads.kernel_threading() == "numba")
    for B in batches:  # each group's passes interleaved; the first of a group is its baseline
        rows += measure_group([
            ("N=256 reference (autograd)", build(256), reference_forward),
            ("N=256 dense (fused)", build(256), dnc_forward),
            ("N=256 sparse K=8", build(256, sparse_k=8), dnc_forward),
            (f"N=256 dense, checkpoint {S}", build(256, memory_checkpoint=S), dnc_forward),
            (f"N=256 sparse K=8, checkpoint {S}", build(256, sparse_k=8, memory_checkpoint=S), dnc_forward),
            *([("N=256 dense, pool threads", build(256), dnc_forward, "pool"),
               ("N=256 sparse K=8, pool threads", build(256, sparse_k=8), dnc_forward, "pool")]
              if against_pool and B > 1 else []),
        ], B, T, X, repeats, device, timed)
    for B in batches:
        rows += measure_group([("N=1024 dense (fused)", build(1024), dnc_forward),
                               ("N=1024 sparse K=8", build(1024, sparse_k=8), dnc_forward)],
                              B, T, X, repeats, device, timed)

    print()
    if timed:
        print(f"{'configuration':30s} {'B':>3s} {'ms/step':>9s} {'median':>9s} {'paired':>7s} {'steps/s':>9s} "
              f"{'saved MiB/step':>15s}" + ("  peak MiB/step" if device.type == "cuda" else ""))
    else:
        print(f"{'configuration':30s} {'B':>3s} {'saved MiB/step':>15s} {'saved KiB/step':>15s}")
    for r in rows:
        if not timed:
            print(f"{r['name']:30s} {r['B']:3d} {r['mib']:15.2f} {r['mib'] * 1024:15.1f}")
            continue
        line = (f"{r['name']:30s} {r['B']:3d} {r['ms']:9.2f} {r['median_ms']:9.2f} {r['paired']:7.3f} "
                f"{r['B'] * 1e3 / r['ms']:9.0f} {r['mib']:15.2f}")
        if r["peak_mib"] is not None:
            line += f"  {r['peak_mib']:14.2f}"
        print(line)

    def get(name, B):
        return next(r for r in rows if r["name"] == name and r["B"] == B)

    def faster(a, b):
        if not timed:
            return ""
        ratio = a["ms"] / b["ms"]
        return f"{ratio:.2f}x faster, " if ratio >= 1 else f"{1 / ratio:.2f}x slower, "

    print("\nratios (same process, same machine):")
    for B in batches:
        ref, dense = get("N=256 reference (autograd)", B), get("N=256 dense (fused)", B)
        sparse = get("N=256 sparse K=8", B)
        d4, s4 = get("N=1024 dense (fused)", B), get("N=1024 sparse K=8", B)
        dense_c, sparse_c = get(f"N=256 dense, checkpoint {S}", B), get(f"N=256 sparse K=8, checkpoint {S}", B)
        if timed:
            print(f"  B={B:2d}: dense fused vs reference, median of the rounds' own ratios: "
                  f"{1 / dense['paired']:.2f}x faster")
        for label, slow, fast in (("dense fused vs reference", ref, dense), ("N=256  sparse vs dense", dense, sparse),
                                  (f"N=256  dense, checkpoint {S} vs dense", dense, dense_c),
                                  (f"N=256  sparse, checkpoint {S} vs sparse", sparse, sparse_c),
                                  (f"N=256  sparse vs dense, both checkpoint {S}", dense_c, sparse_c),
                                  ("N=1024 sparse vs dense", d4, s4)):
            print(f"  B={B:2d}: {label}: {faster(slow, fast)}{fast['mib'] / slow['mib']:.3f}x the memory")
        if timed and against_pool and B > 1:
            for kind in ("dense", "sparse K=8"):
                numba_, pool = get(f"N=256 {kind}" + (" (fused)" if kind == "dense" else ""), B), \
                    get(f"N=256 {kind}, pool threads", B)
                print(f"  B={B:2d}: N=256  {kind}, Numba's threads vs the pool's: {faster(pool, numba_)}"
                      f"paired {numba_['paired'] / pool['paired']:.3f}")
    dense32, d4, s4 = get("N=256 dense (fused)", 32), get("N=1024 dense (fused)", 32), get("N=1024 sparse K=8", 32)
    s256 = get("N=256 sparse K=8", 32)
    d256c, s256c = get(f"N=256 dense, checkpoint {S}", 32), get(f"N=256 sparse K=8, checkpoint {S}", 32)
    print("\ntargets (2 CPU cores):")
    def verdict(ok):
        return "met" if ok else "NOT met"

    if timed:
        print(f"  <= 10 ms/step at B=32 dense:           {dense32['ms']:.2f} ms  {verdict(dense32['ms'] <= 10)}")
        speedup = d4["ms"] / s4["ms"]
        print(f"  sparse >= 3x faster at N=1024 (B=32):  {speedup:.2f}x  {verdict(speedup >= 3)}")
    for label, s, d in (("N=1024", s4, d4), ("N=256", s256, dense32), (f"N=256, both checkpoint {S}", s256c, d256c)):
        ratio = s["mib"] / d["mib"]
        print(f"  sparse memory <= 1/4 dense ({label}):   {ratio:.3f}  {verdict(ratio <= 0.25)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
