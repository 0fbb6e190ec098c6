"""The GPU path in one run: every check on CUDA against the CPU, one table at the end.

Checks, in order, each timed, each under its own time cap, each catching its own failure (so that
one failure hides none of the others):

* `cuda_tests`: `pytest` over the tests that need CUDA (those of `tests/` whose decorators ask
  `torch.cuda.is_available()`, found by parsing the files, so a new one is run too);
* `pipeline`: `python -m worldmodels.run smoke/DoomTakeCover --gpu` end to end in a temporary
  `--data_dir`: every stage complete by its record (the test stage for both agents), and on CUDA no
  "--gpu given but CUDA is not available" line on stderr (nothing else records the device; the
  Vision and the Model train on CUDA, the controller's dreams and the tests run on the CPU); on the
  CPU exactly one such line (one per process, whichever stages ask);
* `dnc_step`: the DNC's forward+backward per timestep at B=32, N=256, W=64, R=4, hidden 256 on
  CUDA and on the CPU (`bench/bench_dnc.py`'s `measure_group`), the outputs of the same weights on
  the same inputs compared within a float32 tolerance, and no call into the DNC's Numba kernels
  on CUDA;
* `vision`: the ConvVAE of `dtc/mdn-lstm` (z 64, batch 100) trained on random 64x64x3 frames on
  CUDA, frames/s against a short CPU run; its loss finite and falling;
* `dream`: the controller's batched dream (`worldmodels.control.dream.dream_returns`) of one
  generation of `dtc/mdn-dnc` (64 x 16 = 1,024 episodes; MDN-DNC N=256, W=64, R=4, hidden 512, z 64)
  on CUDA against fewer episodes and steps on the CPU, per episode-step; episode 0's dreamed latents
  the same on both, and no call into the DNC's Numba kernels on CUDA (the mixture sampler is Numba
  on the CPU by design: the dream copies each step's mixture to the host).

The kernel counter (`counting_kernel_calls`) wraps `dnc.fast.threads.run` under every name a module
of `dnc` binds it to and each compiled kernel of `dnc.fast.kernels`; on the CPU the DNC's step calls
them (tested), so the zero on CUDA cannot pass vacuously.

    bash bench/gpu_check.sh                # on a machine with CUDA: 8 minutes at most (the caps)
    bash bench/gpu_check.sh --quick        # smaller sizes
    python bench/gpu_check.py --cpu_only   # anywhere, in seconds: the CPU parts at tiny sizes

`--cpu_only` runs every check on the CPU at tiny sizes: the CUDA tests are reported skipped, the
pipeline runs without CUDA (hidden from it), and the other checks compare the CPU's Numba kernels
with the torch operations that CUDA runs (the kernels switched off: `kernels_off`), which must then
call no kernel. Without CUDA and without `--cpu_only` the check refuses in one line (exit 2).

Printed: a line per check as it starts, then one Markdown table: check, device, result (pass,
skipped, or FAIL with a one-line reason), seconds, key figure (ms per DNC step on CUDA and CPU and
the speed-up, frames/s, microseconds per dreamed episode-step). Exit status 1 if any check failed.
"""

from __future__ import annotations

import argparse
import ast
import collections
import contextlib
import copy
import dataclasses
import os
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]  # the project, and bench_dnc beside this file

import bench_dnc  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from dnc import DNC  # noqa: E402
from dnc.fast import threads as fast_threads  # noqa: E402
from envs import game_spec  # noqa: E402
from worldmodels.control.dream import dream_returns  # noqa: E402
from worldmodels.control.policy import controller_shape  # noqa: E402
from worldmodels.core.cli import resolve  # noqa: E402
from worldmodels.core.devices import NO_CUDA_WARNING, bf16_supported  # noqa: E402
from worldmodels.core.settings import STAGES, to_dict  # noqa: E402
from worldmodels.memory import sampler  # noqa: E402
from worldmodels.memory.mdnrnn import build_model  # noqa: E402
from worldmodels.stages import load_stage  # noqa: E402
from worldmodels.vision.vae import ConvVAE  # noqa: E402

SEED = 0
SMOKE_TAG = "smoke/DoomTakeCover"
VISION_TAG = "dtc/mdn-lstm"  # the ConvVAE of Take Cover (Table 4.4)
DREAM_TAG = "dtc/mdn-dnc"  # the MDN-DNC and the generation of Tables 4.6, 4.7
DNC_IO = 32  # the DNC's input and output sizes, as bench_dnc's
DNC_TOLERANCE = dict(rtol=1e-4, atol=1e-5)  # float32 over a sequence: kernels, torch's CPU and CUDA ops
DREAM_TOLERANCE = 1e-3  # dreamed latents: sampled from those outputs over several steps


@dataclasses.dataclass(frozen=True)
class Sizes:
    """How much each check runs; the CPU side of a comparison runs less where it would take long."""

    dnc_batch: int = 32
    dnc_slots: int = 256
    dnc_width: int = 64
    dnc_heads: int = 4
    dnc_hidden: int = 256
    dnc_steps: int = 16
    dnc_repeats: int = 5
    vae_batch: int | None = None  # None: the tag's (100)
    vae_batches: int = 300
    vae_cpu_batches: int = 5
    dream_episodes: int | None = None  # None: the tag's generation, lambda_ x trials
    dream_steps: int = 200
    dream_cpu_episodes: int = 64
    dream_cpu_steps: int = 20


FULL = Sizes()
QUICK = Sizes(dnc_steps=8, dnc_repeats=2, vae_batches=100, vae_cpu_batches=2, dream_steps=50,
              dream_cpu_episodes=16, dream_cpu_steps=5)
TINY = Sizes(dnc_batch=4, dnc_slots=16, dnc_width=8, dnc_heads=4, dnc_hidden=32, dnc_steps=4, dnc_repeats=1,
             vae_batch=16, vae_batches=0, vae_cpu_batches=12, dream_episodes=6, dream_steps=6,
             dream_cpu_episodes=4, dream_cpu_steps=4)
"""`--cpu_only`: seconds on two busy cores (the dream keeps the thesis's model, with a few episodes; its
two sides differ in size as on CUDA, so that their comparison covers the batch's first episodes)."""


@dataclasses.dataclass(frozen=True)
class Context:
    """What every check is given."""

    cuda: bool  # whether the CUDA parts run (else the CPU stands in, see the module's docstring)
    sizes: Sizes
    cores: int  # the pipeline's --cores


class Skip(Exception):
    """A check that cannot run here: `(reason, device, figure)`."""


class CheckFailed(Exception):
    """A check that ran and found something wrong (its message is the table's reason)."""


class CheckTimeout(Exception):
    """A check past its time cap."""


# ---------------------------------------------------------------------------------------------
# Counting and switching off the DNC's CPU kernels
# ---------------------------------------------------------------------------------------------
@contextlib.contextmanager
def rebound(original, replacement, prefix: str = "dnc."):
    """`original` replaced by `replacement` under every name the loaded modules `prefix*` bind it to:
    `from .threads import run` binds a name of its own, which patching `threads.run` would miss."""
    bound = [(module, name) for module in list(sys.modules.values())
             if getattr(module, "__name__", "").startswith(prefix)
             for name, value in list(vars(module).items()) if value is original]
    for module, name in bound:
        setattr(module, name, replacement)
    try:
        yield len(bound)
    finally:
        for module, name in bound:
            setattr(module, name, original)


def counted(fn, counts: collections.Counter, key: str):
    """`fn`, adding 1 to `counts[key]` at each call."""
    def call(*args, **kwargs):
        counts[key] += 1
        return fn(*args, **kwargs)
    return call


@contextlib.contextmanager
def counting_kernel_calls():
    """A Counter of the calls into CPU-only Numba code while the block runs: `run` (the DNC's kernel
    entry, `dnc.fast.threads.run`, under each name it is bound to), `kernel` (each compiled kernel of
    `dnc.fast.kernels.KERNELS` and `PARALLEL_KERNELS`, in case a caller bypasses `run`) and `sampler`
    (the mixture sampler's kernel, which the dream calls on the CPU by design)."""
    counts = collections.Counter(run=0, kernel=0, sampler=0)
    kernels = fast_threads.kernels
    tables = [] if kernels is None else [kernels.KERNELS, kernels.PARALLEL_KERNELS]
    saved = [dict(table) for table in tables]
    with contextlib.ExitStack() as stack:
        stack.enter_context(rebound(fast_threads.run, counted(fast_threads.run, counts, "run")))
        stack.enter_context(rebound(sampler._sample, counted(sampler._sample, counts, "sampler"),
                                    "worldmodels.memory.sampler"))
        for table in tables:
            table.update({name: counted(fn, counts, "kernel") for name, fn in table.items()})
        try:
            yield counts
        finally:
            for table, original in zip(tables, saved, strict=True):
                table.update(original)


def dnc_kernel_calls(counts: collections.Counter) -> int:
    """The DNC's kernel calls in a `counting_kernel_calls` Counter (the sampler's left out)."""
    return counts["run"] + counts["kernel"]


def kernels_off():
    """The DNC's fast layer without its Numba kernels: the torch operations it runs on CUDA, on the CPU."""
    return rebound(fast_threads.use_kernels, lambda _tensor: False)


# ---------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------
@contextlib.contextmanager
def time_cap(seconds: float):
    """Raise CheckTimeout in the block after `seconds` (at the next Python bytecode after a long C call)."""
    def expire(_signum, _frame):
        raise CheckTimeout(f"over its {seconds:.3g} s cap")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, max(seconds, 0.001))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def run_command(argv: list[str], env: dict | None = None) -> tuple[int, str, str]:
    """Run `argv` from the repository root in a process group of its own, all of which is killed if
    the check is interrupted (its cap): returns the exit status, stdout and stderr."""
    with subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          start_new_session=True) as process:
        try:
            out, err = process.communicate()
        except BaseException:
            os.killpg(process.pid, signal.SIGKILL)
            process.communicate()
            raise
    return process.returncode, out, err


def line_of(text: str, index: int = -1) -> str:
    """The non-empty line `index` of `text`, shortened for the table: a program's last (its error),
    an exception message's first (its summary)."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return (lines[index] if lines else "no output")[:160]


def synchronize(device: torch.device) -> None:
    """Wait for CUDA's queued work, so that a clock read after it counts it."""
    if device.type == "cuda":
        torch.cuda.synchronize()


def no_cuda_env(cuda: bool) -> dict | None:
    """The environment of a subprocess: as it is with CUDA, else with CUDA hidden (on a GPU machine
    `--cpu_only` must still see the CPU path)."""
    return None if cuda else os.environ | {"CUDA_VISIBLE_DEVICES": ""}


def speedup(before: float, after: float) -> str:
    """How many times faster `after` is than `before` (times of the same work)."""
    return f"speed-up {before / after:.1f}x" if after > 0 else "speed-up n/a"


def devices(ctx: Context) -> str:
    """The table's device column for a comparison."""
    return "cuda, cpu" if ctx.cuda else "cpu"


# ---------------------------------------------------------------------------------------------
# The checks: each returns (device, key figure), or raises Skip or CheckFailed
# ---------------------------------------------------------------------------------------------
def cuda_test_ids(tests: Path = ROOT / "tests") -> list[str]:
    """pytest's ids of the tests that need CUDA: the test functions whose decorators ask
    `torch.cuda.is_available()` (a `skipif` without CUDA)."""
    ids = []
    for path in sorted(tests.glob("test_*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef) and node.name.startswith("test") and \
                    any("cuda.is_available" in ast.unparse(d) for d in node.decorator_list):
                ids.append(f"{path.relative_to(ROOT)}::{node.name}")
    return ids


def check_cuda_tests(ctx: Context) -> tuple[str, str]:
    ids = cuda_test_ids()
    if not ids:
        raise CheckFailed("no test in tests/ asks for CUDA: nothing to run")
    names = ", ".join(i.split("/")[-1] for i in ids)
    if not ctx.cuda:
        raise Skip("no CUDA", "cuda", f"{len(ids)} test function(s): {names}")
    rc, out, err = run_command([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs", *ids])
    summary = line_of(out)
    if rc != 0 or "skipped" in summary or "passed" not in summary:
        raise CheckFailed(f"pytest exit {rc}: {summary if rc in (0, 1) else line_of(err or out)}")
    return "cuda", f"{summary} ({names})"


def incomplete_stages(tag: str, flags: list[str]) -> list[str]:
    """The stages of `tag` (the test stage for each agent) that their records do not say complete."""
    missing = []
    for stage in STAGES:
        module = load_stage(stage)
        for extra in ([], ["--random_agent"]) if stage == "test" else ([],):
            if not module.status(resolve(stage, ["--tag", tag, *flags, *extra])).complete:
                missing.append(" ".join([stage, *extra]))
    return missing


def check_pipeline(ctx: Context) -> tuple[str, str]:
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as data_dir:
        flags = ["--gpu", "--data_dir", data_dir, "--cores", str(ctx.cores)]
        rc, out, err = run_command([sys.executable, "-m", "worldmodels.run", SMOKE_TAG, *flags], no_cuda_env(ctx.cuda))
        if rc != 0:
            print(err[-4000:], file=sys.stderr)  # the table keeps one line; the cause is above it
            raise CheckFailed(f"exit {rc}: {line_of(err or out)}")
        missing = incomplete_stages(SMOKE_TAG, flags)
    if missing:
        raise CheckFailed(f"exit 0, but not complete: {', '.join(missing)}")
    warnings = err.splitlines().count(NO_CUDA_WARNING)
    expected = 0 if ctx.cuda else 1
    if warnings != expected:
        raise CheckFailed(f"{warnings} lines '{NO_CUDA_WARNING}' on stderr, expected {expected}")
    device = "cuda (Vision, Model), cpu" if ctx.cuda else "cpu"
    return device, f"{len(STAGES)} stages complete, --cores {ctx.cores}; no-CUDA warnings: {warnings}"


def build_dnc(s: Sizes) -> DNC:
    torch.manual_seed(SEED)
    return DNC(DNC_IO, DNC_IO, hidden_size=s.dnc_hidden, memory_slots=s.dnc_slots, memory_width=s.dnc_width,
               read_heads=s.dnc_heads)


def dnc_ms_per_step(model: DNC, s: Sizes, device: torch.device) -> float:
    """The best forward+backward ms per timestep over `s.dnc_repeats` passes (bench_dnc's timing)."""
    torch.manual_seed(SEED)  # measure_group draws its inputs from torch's global generator
    return bench_dnc.measure_group([("dnc", model, bench_dnc.dnc_forward)], s.dnc_batch, s.dnc_steps, DNC_IO,
                                   s.dnc_repeats, device)[0]["ms"]


def check_dnc_step(ctx: Context) -> tuple[str, str]:
    s = ctx.sizes
    cpu_model = build_dnc(s)
    x = torch.randn(s.dnc_steps, s.dnc_batch, DNC_IO, generator=torch.Generator().manual_seed(SEED))
    with counting_kernel_calls() as cpu_counts:
        cpu_ms = dnc_ms_per_step(cpu_model, s, torch.device("cpu"))
        with torch.no_grad():
            y_cpu = cpu_model(x)[0]
    if fast_threads.kernels is not None and dnc_kernel_calls(cpu_counts) == 0:
        raise CheckFailed("the CPU's DNC called no Numba kernel: the counter sees nothing")
    if ctx.cuda:
        device, label, other = torch.device("cuda"), "cuda", copy.deepcopy(cpu_model).cuda()
        switch = contextlib.nullcontext()
    else:  # the torch operations CUDA runs, on the CPU
        device, label, other = torch.device("cpu"), "cpu torch ops", copy.deepcopy(cpu_model)
        switch = kernels_off()
    with switch, counting_kernel_calls() as counts:
        other_ms = dnc_ms_per_step(other, s, device)
        with torch.no_grad():
            y_other = other(x.to(device))[0].cpu()
    if dnc_kernel_calls(counts):
        raise CheckFailed(f"{label}: {dnc_kernel_calls(counts)} calls into the DNC's CPU kernels")
    difference = (y_other - y_cpu).abs().max().item()
    try:
        torch.testing.assert_close(y_other, y_cpu, **DNC_TOLERANCE)
    except AssertionError:
        raise CheckFailed(f"{label} and cpu outputs differ by up to {difference:.2e}") from None
    sizes = f"B={s.dnc_batch} N={s.dnc_slots} W={s.dnc_width} R={s.dnc_heads} H={s.dnc_hidden}"
    return devices(ctx), (f"{sizes}: {label} {other_ms:.2f} ms/step, cpu kernels {cpu_ms:.2f} ms/step, "
                          f"{speedup(cpu_ms, other_ms)}; max abs diff {difference:.1e}; {label}: 0 kernel calls")


def block_frames(count: int, rng: np.random.Generator) -> np.ndarray:
    """Random uint8 64x64x3 frames of 8x8 one-colour blocks: random, yet with structure the VAE can
    learn (uniform noise cannot be compressed, so its loss would hardly fall)."""
    return rng.integers(0, 256, (count, 8, 8, 3), dtype=np.uint8).repeat(8, axis=1).repeat(8, axis=2)


def train_vision(device: torch.device, batches: int, batch: int) -> tuple[list[float], float]:
    """Train `VISION_TAG`'s ConvVAE with `vision.py`'s own step (channels-last, bf16 autocast where it
    pays off, a loss read every batch) for `batches` batches after one untimed warm-up batch; returns
    the losses and the frames per second."""
    settings = resolve("vision", ["--tag", VISION_TAG])
    torch.manual_seed(SEED)
    vae = ConvVAE(settings.z_dim).to(device).to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(vae.parameters(), lr=settings.learning_rate)
    generator = torch.Generator(device).manual_seed(SEED)
    rng = np.random.default_rng(SEED)
    frames = block_frames(256, rng)
    use_bf16 = vae.autocast_bf16 and bf16_supported(device)
    train_step = load_stage("vision").train_step
    losses, start = [], time.perf_counter()
    for i in range(batches + 1):
        if i == 1:
            synchronize(device)
            start = time.perf_counter()
        x = vae.frames_to_tensor(frames[rng.integers(len(frames), size=batch)], device)
        losses.append(train_step(vae, optimizer, x, generator, settings.kl_tolerance, use_bf16)[0])
    synchronize(device)
    return losses, batches * batch / max(time.perf_counter() - start, 1e-9)


def falling(losses: list[float]) -> bool:
    """Whether the mean of the last quarter of `losses` is below that of the first."""
    quarter = max(len(losses) // 4, 1)
    return float(np.mean(losses[-quarter:])) < float(np.mean(losses[:quarter]))


def check_vision(ctx: Context) -> tuple[str, str]:
    s = ctx.sizes
    batch = s.vae_batch or resolve("vision", ["--tag", VISION_TAG]).batch_size
    cpu_losses, cpu_rate = train_vision(torch.device("cpu"), s.vae_cpu_batches, batch)
    figure = f"batch {batch}: cpu {cpu_rate:,.0f} frames/s"
    losses = cpu_losses
    if ctx.cuda:
        losses, rate = train_vision(torch.device("cuda"), s.vae_batches, batch)
        figure = f"batch {batch}: cuda {rate:,.0f}, cpu {cpu_rate:,.0f} frames/s, {speedup(1 / cpu_rate, 1 / rate)}"
    if not np.all(np.isfinite(losses + cpu_losses)):
        raise CheckFailed("a loss is not finite")
    if not falling(losses):
        raise CheckFailed(f"the loss does not fall over {len(losses)} batches: {losses[0]:.1f} -> {losses[-1]:.1f}")
    return devices(ctx), f"{figure}; loss {losses[0]:.0f} -> {losses[-1]:.0f} over {len(losses)} batches"


def dream_setup():
    """`DREAM_TAG`'s Model (seed-0 weights, done head switched off so that every episode runs every
    step and both devices dream the same episode-steps), its controller's shape and settings."""
    model_settings = resolve("model", ["--tag", DREAM_TAG])
    controller = resolve("controller", ["--tag", DREAM_TAG])
    action_dim = game_spec(model_settings.game).action_dim
    torch.manual_seed(SEED)
    model = build_model(to_dict(model_settings) | {"action_dim": action_dim}).eval()
    with torch.no_grad():
        model.done.weight.zero_()
        model.done.bias.fill_(-20.0)
    shape = controller_shape(controller.game, controller.weights_type, controller.controller_inputs,
                             model_settings.z_dim, model_settings.hidden_dim, action_dim)
    return model, shape, controller


def dream_once(model, shape, controller, episodes: int, steps: int) -> tuple[float, np.ndarray]:
    """Dream `episodes` episodes of `steps` steps after a 2-step warm-up; returns the microseconds per
    episode-step and episode 0's latents. Episode b's controller, first latent and generator do not
    depend on `episodes` (the first rows of a generator's draws, each from its own generator), so a
    smaller batch dreams the first episodes of a larger one."""
    device = next(model.parameters()).device
    params = np.random.default_rng([SEED, 0]).standard_normal((episodes, shape.parameters))
    z0 = np.random.default_rng([SEED, 1]).standard_normal((episodes, model.z_dim))

    def run(length):
        rngs = [np.random.default_rng([SEED, 2, b]) for b in range(episodes)]
        return dream_returns(model, shape, params, z0, length, controller.temperature, controller.done_threshold,
                             rngs, record=True)

    run(2)
    synchronize(device)
    start = time.perf_counter()
    returns, latents = run(steps)
    synchronize(device)
    return (time.perf_counter() - start) / max(returns.sum(), 1) * 1e6, latents


def check_dream(ctx: Context) -> tuple[str, str]:
    s = ctx.sizes
    model, shape, controller = dream_setup()
    with counting_kernel_calls() as cpu_counts:
        cpu_us, cpu_latents = dream_once(model, shape, controller, s.dream_cpu_episodes, s.dream_cpu_steps)
    if fast_threads.kernels is not None and dnc_kernel_calls(cpu_counts) == 0:
        raise CheckFailed("the CPU's dream called no DNC kernel: the counter sees nothing")
    episodes = s.dream_episodes or controller.lambda_ * controller.trials
    if ctx.cuda:
        label, other, switch = "cuda", copy.deepcopy(model).cuda(), contextlib.nullcontext()
    else:  # the torch operations CUDA runs, on the CPU
        label, other, switch = "cpu torch ops", model, kernels_off()
    steps = max(s.dream_steps, s.dream_cpu_steps)
    with switch, counting_kernel_calls() as counts:
        other_us, latents = dream_once(other, shape, controller, episodes, steps)
    if dnc_kernel_calls(counts):
        raise CheckFailed(f"{label}: {dnc_kernel_calls(counts)} calls into the DNC's CPU kernels")
    difference = float(np.abs(latents[:len(cpu_latents)] - cpu_latents).max())
    if not difference <= DREAM_TOLERANCE:
        raise CheckFailed(f"episode 0's dreamed latents differ by up to {difference:.2e} ({label} vs cpu)")
    return devices(ctx), (f"{episodes} x {steps} {label}, {s.dream_cpu_episodes} x {s.dream_cpu_steps} cpu kernels: "
                          f"{other_us:.1f} and {cpu_us:.1f} us/episode-step, {speedup(cpu_us, other_us)}; "
                          f"{label}: 0 kernel calls, {counts['sampler']} sampler calls")


CHECKS = {"cuda_tests": (check_cuda_tests, 90), "pipeline": (check_pipeline, 180), "dnc_step": (check_dnc_step, 60),
          "vision": (check_vision, 45), "dream": (check_dream, 60)}
"""Each check and its time cap in seconds. On a CUDA machine the caps sum to 435 s, inside `--budget`
(450) and the wrapper's 480; the estimate from 2-core CPU timings is under 3 minutes in all, the
first check and the DNC's paying Numba's first compilation (about 20 s) on a fresh checkout. The
CPU-only run takes seconds a check, the pipeline half a minute."""


# ---------------------------------------------------------------------------------------------
@dataclasses.dataclass
class Row:
    """A line of the table."""

    check: str
    device: str
    result: str
    seconds: float
    figure: str


def run_check(name: str, ctx: Context, cap: float) -> Row:
    """Run check `name` under its cap, turning whatever it raises into its row (a traceback on stderr
    for an unexpected error)."""
    function = CHECKS[name][0]
    print(f"[{name}] running (cap {cap:.0f} s)", flush=True)
    start = time.perf_counter()
    device, figure = ("cuda" if ctx.cuda else "cpu"), ""
    try:
        with time_cap(cap):
            device, figure = function(ctx)
        result = "pass"
    except Skip as skip:
        reason, device, figure = skip.args
        result = f"skipped ({reason})"
    except (CheckFailed, CheckTimeout) as failure:
        result = f"FAIL: {failure}"
    except Exception as error:  # one check's error must not hide the others
        traceback.print_exc()
        result = f"FAIL: {type(error).__name__}: {line_of(str(error), 0)}"
    return Row(name, device, result, time.perf_counter() - start, figure)


def run_checks(names: list[str], ctx: Context, budget: float) -> list[Row]:
    """Run the checks `names`, each under its cap or what is left of `budget` seconds if less."""
    start, rows = time.perf_counter(), []
    # `timeout`'s SIGTERM as an exception, so that a running subprocess's group is killed on the way out
    previous = signal.signal(signal.SIGTERM, lambda _signum, _frame: sys.exit(143))
    try:
        for name in names:
            left = budget - (time.perf_counter() - start)
            if left < 1:
                rows.append(Row(name, "-", "FAIL: no time left in --budget", 0.0, ""))
            else:
                rows.append(run_check(name, ctx, min(CHECKS[name][1], left)))
    finally:
        signal.signal(signal.SIGTERM, previous)
    return rows


def table(rows: list[Row]) -> str:
    """The rows as one Markdown table, its columns aligned."""
    cells = [["check", "device", "result", "seconds", "key figure"]] + \
        [[r.check, r.device, r.result, f"{r.seconds:.1f}", r.figure] for r in rows]
    widths = [max(len(line[i]) for line in cells) for i in range(5)]
    lines = ["| " + " | ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)) + " |" for line in cells]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cpu_only", action="store_true", help="every check on the CPU at tiny sizes (no CUDA needed)")
    ap.add_argument("--quick", action="store_true", help="smaller sizes on CUDA")
    ap.add_argument("--only", nargs="+", choices=list(CHECKS), default=list(CHECKS), help="run these checks only")
    ap.add_argument("--cores", type=int, default=None,
                    help="the pipeline's --cores (default 2; 1 with --cpu_only, where spawning workers costs "
                         "more than the tiny stages)")
    ap.add_argument("--threads", type=int, default=None, help="torch's CPU threads (default torch's)")
    ap.add_argument("--budget", type=float, default=450.0,
                    help="seconds for all the checks; each gets its cap or what is left, if less")
    a = ap.parse_args(argv)
    cuda = not a.cpu_only
    if cuda and not torch.cuda.is_available():
        print(f"gpu_check: CUDA is not available (torch {torch.__version__}, CUDA build {torch.version.cuda}); "
              "run with --cpu_only for the CPU parts", file=sys.stderr)
        return 2
    if a.threads:
        torch.set_num_threads(a.threads)
    ctx = Context(cuda, TINY if a.cpu_only else QUICK if a.quick else FULL,
                  a.cores or (1 if a.cpu_only else 2))
    gpu = torch.cuda.get_device_name(0) if cuda else "not used"
    print(f"gpu check: {'cpu only' if a.cpu_only else 'quick' if a.quick else 'full'}; torch {torch.__version__}; "
          f"CUDA device: {gpu}; CPU: {os.cpu_count()} cores, {torch.get_num_threads()} torch threads", flush=True)
    rows = run_checks([name for name in CHECKS if name in a.only], ctx, a.budget)  # in CHECKS's order
    print()
    print(table(rows))
    return 1 if any(r.result.startswith("FAIL") for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
