"""DNC toy tasks (thesis appendix A.3): repeat (copy), addition and priority sort, DNC vs LSTM.

Reads nothing; writes under `DATA_DIR/dnc/TASK/MODEL/`: `settings.json`, `snapshot.npz` (to
resume from), `log.csv` (one row per logged iteration) and `TASK_MODEL.png` (loss curve and one
example). `--generalise` trains both models (or resumes them) and writes
`DATA_DIR/dnc/TASK/generalise.{csv,png}`: error against sequence length up to 4x the training
length (thesis Figure A.6); with `--seeds S [S ...]` once per seed, in `DATA_DIR/dnc/TASK/seedS/`,
and `DATA_DIR/dnc/TASK/generalise_seeds.{csv,png}`, the error over the seeds as a band.

    python -m dnc.tasks addition --model dnc               # quick preset (default)
    python -m dnc.tasks copy --model lstm --iterations 2000
    python -m dnc.tasks addition --generalise              # Figure A.6, about 30 min on 2 cores
    python -m dnc.tasks addition --generalise --preset thesis   # 256 hidden, 256x64, 50k iterations
    python -m dnc.tasks addition --generalise --seeds 0 1 2     # Figure A.6 as a band over 3 seeds

The tasks:

* `copy` (thesis "repeat"): `L` random binary rows of `bits` columns, a delimiter step, then the
  rows again. Input `bits + 1`, output `bits`; loss: binary cross-entropy on the answer steps;
  error: wrong bits per sequence.
* `addition`: `L` rows, each one-hot over `digits` columns (row value = its column), then a query
  step; the answer, at the query step, is the sum of the values (regressed, divided by
  `target_scale`). Input `digits + 1`, output 1; loss: squared error; error: |answer - sum|.
* `sort` (thesis "priority sort", Graves et al. 2014): `L` random binary rows, each with a
  priority drawn uniformly from [-1, 1], a delimiter, then the rows ordered by descending
  priority. Input `bits + 2`, output `bits`; loss and error as for copy.
"""

from __future__ import annotations

import argparse
import ast
import csv
import dataclasses
import inspect
import io
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm import tqdm

from .dnc import DNC
from .fast.perf import tune_allocator, with_openmp_spincount

TASKS = ("copy", "addition", "sort")
MODELS = ("dnc", "lstm")


# ---------------------------------------------------------------------------------------------
# Settings
# ---------------------------------------------------------------------------------------------
@dataclass
class Settings:
    """Everything that defines a toy-task run. The defaults are the `quick` preset."""

    task: str = "addition"
    """one of copy, addition, sort (thesis A.3: repeat, addition, priority sort)"""
    model: str = "dnc"
    """dnc or lstm (same hidden size; thesis A.3 compares the two)"""
    preset: str = "quick"
    """quick (about 30 min for --generalise on 2 cores) or thesis (A.3: 256 hidden, 256x64, 50k)"""
    iterations: int = 20_000
    """training iterations (one batch each); thesis Figure A.6: 50,000"""
    batch_size: int = 16
    """sequences per iteration (the thesis could only train with 1, 3.2.2)"""
    hidden_size: int = 64
    """controller LSTM units, and the LSTM baseline's; thesis A.3: 256"""
    memory_slots: int = 32
    """N at training time; thesis A.3: 256"""
    memory_width: int = 16
    """W; thesis A.3: 64"""
    read_heads: int = 2
    """R; thesis 3.2 (its DNC default): 4"""
    sparse_k: int = 0
    """0 = dense link, else the sparse link's K (Graves et al. 2016)"""
    memory_checkpoint: int = 0
    """0 keeps every step's memory for backward; S >= 2 keeps it every S steps and rebuilds the
    rest (less activation memory, the same gradients)"""
    learning_rate: float = 1e-3
    """Adam step size at the start (not given in the thesis; Graves et al. 2016: 1e-4, RMSProp)"""
    final_learning_rate: float = 1e-4
    """step size at the last iteration, reached by exponential decay over --iterations (so a run
    extended with a larger --iterations continues on the longer schedule); = learning_rate: constant"""
    gradient_clip: float = 10.0
    """clip the gradient's global norm (DeepMind's max_grad_norm: 50)"""
    min_length: int = 2
    """shortest training sequence (thesis Figure A.6: 2)"""
    max_length: int = 12
    """longest training sequence (thesis Figure A.6: 12)"""
    bits: int = 6
    """columns of copy and sort rows (not given in the thesis)"""
    digits: int = 10
    """columns (values 0..digits-1) of addition rows (not given in the thesis)"""
    target_scale: float = 10.0
    """addition answers are regressed as sum / target_scale"""
    test_factor: int = 4
    """--generalise tests lengths min_length .. test_factor * max_length"""
    test_batches: int = 4
    """batches per tested length in --generalise"""
    test_memory_slots: int = 0
    """N for testing (0: max(N, longest test sequence)); the memory is not part of the weights"""
    seed: int = 0
    """all randomness derives from it"""
    log_interval: int = 50
    """iterations between log rows"""
    snapshot_interval: int = 500
    """iterations between snapshots"""

    def model_key(self) -> dict:
        """The settings a snapshot must agree with to be resumed (everything but the run length)."""
        d = dataclasses.asdict(self)
        for k in ("iterations", "log_interval", "snapshot_interval", "test_batches", "test_factor",
                  "test_memory_slots", "preset", "memory_checkpoint"):
            d.pop(k)
        return d


PRESETS = {
    "quick": {},  # the dataclass defaults
    "thesis": dict(
        iterations=50_000,  # Figure A.6 caption
        hidden_size=256,  # A.3: "both with 256 hidden units"
        memory_slots=256,  # A.3: "256x64 memory matrix"
        memory_width=64,  # A.3
        read_heads=4,  # the thesis DNC's default (3.2)
        batch_size=1,  # 3.2.2: the thesis trained the DNC with batch size 1
        learning_rate=1e-4,  # Graves et al. 2016
        final_learning_rate=1e-4,  # constant
    ),
}


def parse_args(argv=None) -> tuple[Settings, argparse.Namespace]:
    docs = _field_docs()
    p = argparse.ArgumentParser(
        prog="python -m dnc.tasks", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("task", choices=TASKS, help=docs["task"])
    p.add_argument("--model", choices=MODELS, default="dnc", help=docs["model"])
    p.add_argument("--preset", choices=sorted(PRESETS), default="quick", help=docs["preset"])
    for f in dataclasses.fields(Settings):
        if f.name in ("task", "model", "preset"):
            continue
        p.add_argument(f"--{f.name}", type=f.type if callable(f.type) else eval(f.type), default=None,
                       help=f"{docs[f.name]} (quick: {f.default})")
    p.add_argument("--generalise", action="store_true", help="train LSTM and DNC, then plot error vs length (Fig. A.6)")
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="with --generalise: one run per seed (DATA_DIR/dnc/TASK/seedS/) and their band over seeds")
    p.add_argument("--data_dir", default="data", help="root of all artefacts")
    p.add_argument("--gpu", action="store_true", help="use CUDA when available")
    p.add_argument("--cores", type=int, default=0, help="torch threads (0 = all cores)")
    p.add_argument("--no_resume", action="store_true", help="start afresh even if a snapshot exists")
    a = p.parse_args(argv)
    values = dict(PRESETS[a.preset])
    for f in dataclasses.fields(Settings):
        v = getattr(a, f.name)
        if v is not None:
            values[f.name] = v
    values.update(task=a.task, model=a.model, preset=a.preset)
    return Settings(**values), a


def _field_docs() -> dict[str, str]:
    """The docstring under each Settings field, for --help."""
    tree = ast.parse(inspect.getsource(Settings))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = nxt.value.value
    return docs


# ---------------------------------------------------------------------------------------------
# Tasks: each returns x [T, B, X], target [T, B, Y] and mask [T, B] of the answer steps
# ---------------------------------------------------------------------------------------------
def task_sizes(s: Settings) -> tuple[int, int]:
    """(input size X, output size Y) of the task."""
    return {"copy": (s.bits + 1, s.bits), "addition": (s.digits + 1, 1), "sort": (s.bits + 2, s.bits)}[s.task]


def sample(s: Settings, length: int, batch: int, gen: torch.Generator):
    """One batch of `batch` sequences of `length` rows, drawn from `gen` (on the CPU)."""
    L, B = length, batch
    if s.task == "copy":
        rows = torch.randint(0, 2, (L, B, s.bits), generator=gen).float()
        x = torch.zeros(2 * L + 1, B, s.bits + 1)
        x[:L, :, : s.bits] = rows
        x[L, :, s.bits] = 1.0  # delimiter
        target = torch.zeros(2 * L + 1, B, s.bits)
        target[L + 1 :] = rows
        mask = torch.zeros(2 * L + 1, B)
        mask[L + 1 :] = 1.0
    elif s.task == "addition":
        values = torch.randint(0, s.digits, (L, B), generator=gen)
        x = torch.zeros(L + 1, B, s.digits + 1)
        x[:L, :, : s.digits] = F.one_hot(values, s.digits).float()
        x[L, :, s.digits] = 1.0  # query
        target = torch.zeros(L + 1, B, 1)
        target[L, :, 0] = values.sum(0).float() / s.target_scale
        mask = torch.zeros(L + 1, B)
        mask[L] = 1.0
    elif s.task == "sort":
        rows = torch.randint(0, 2, (L, B, s.bits), generator=gen).float()
        priority = torch.rand(L, B, generator=gen) * 2 - 1
        x = torch.zeros(2 * L + 1, B, s.bits + 2)
        x[:L, :, : s.bits] = rows
        x[:L, :, s.bits] = priority
        x[L, :, s.bits + 1] = 1.0  # delimiter
        order = priority.argsort(0, descending=True)  # (L, B)
        target = torch.zeros(2 * L + 1, B, s.bits)
        target[L + 1 :] = rows.gather(0, order.unsqueeze(-1).expand(L, B, s.bits))
        mask = torch.zeros(2 * L + 1, B)
        mask[L + 1 :] = 1.0
    else:
        raise ValueError(f"unknown task {s.task!r}; expected one of {TASKS}")
    return x, target, mask


def loss_and_error(s: Settings, y: torch.Tensor, target: torch.Tensor, mask: torch.Tensor):
    """(mean loss over the answer steps, error per sequence) — see the module docstring."""
    B = y.shape[1]
    if s.task == "addition":
        loss = ((y - target).pow(2).squeeze(-1) * mask).sum() / mask.sum()
        error = ((y - target).abs().squeeze(-1) * mask).sum() * s.target_scale / B
    else:
        bce = F.binary_cross_entropy_with_logits(y, target, reduction="none").mean(-1)
        loss = (bce * mask).sum() / mask.sum()
        error = (((y > 0).float() != target).float().sum(-1) * mask).sum() / B
    return loss, error.detach()


# ---------------------------------------------------------------------------------------------
# Models
# ---------------------------------------------------------------------------------------------
class LSTMModel(nn.Module):
    """The baseline: `nn.LSTM` and a linear output, with the DNC's `(y, state) = f(x, state)`."""

    def __init__(self, input_size: int, output_size: int, hidden_size: int):
        super().__init__()
        self.lstm = nn.LSTM(input_size, hidden_size)
        self.output = nn.Linear(hidden_size, output_size)

    def forward(self, x, state=None, memory_slots=None):
        h, state = self.lstm(x, state)
        return self.output(h), state


def make_model(s: Settings) -> nn.Module:
    X, Y = task_sizes(s)
    if s.model == "dnc":
        return DNC(X, Y, hidden_size=s.hidden_size, memory_slots=s.memory_slots, memory_width=s.memory_width,
                   read_heads=s.read_heads, sparse_k=s.sparse_k, memory_checkpoint=s.memory_checkpoint)
    return LSTMModel(X, Y, s.hidden_size)


def run_model(model: nn.Module, x: torch.Tensor, memory_slots: int | None = None) -> torch.Tensor:
    """Outputs `[T, B, Y]`; a DNC gets a zero state with `memory_slots` slots."""
    if isinstance(model, DNC) and memory_slots:
        return model(x, model.initial_state(x.shape[1], memory_slots=memory_slots, device=x.device))[0]
    return model(x)[0]


# ---------------------------------------------------------------------------------------------
# Snapshots (atomic .npz, never pickle)
# ---------------------------------------------------------------------------------------------
def _atomic_npz(path: Path, arrays: dict, settings: dict) -> None:
    """Write `arrays` and the `settings` (JSON) to `path` atomically: a temporary file, then a rename
    (dnc/ stands on its own: it imports nothing of the World Models library)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, settings=np.asarray(json.dumps(settings, sort_keys=True)), **arrays)
    os.replace(tmp, path)


def _load_npz(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    data["settings"] = json.loads(str(data["settings"]))
    return data


def _atomic_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


LOG_COLUMNS = ("iteration", "length", "loss", "error", "seconds")


def save_snapshot(path: Path, s: Settings, model, opt, gen, iteration: int, log: list) -> None:
    arrays = {f"model/{k}": v.detach().cpu().numpy() for k, v in model.state_dict().items()}
    for i, st in opt.state_dict()["state"].items():
        for k, v in st.items():
            arrays[f"optim/{i}/{k}"] = torch.as_tensor(v).cpu().numpy()
    arrays["rng"] = gen.get_state().numpy()
    arrays["iteration"] = np.asarray(iteration, dtype=np.int64)
    arrays["log"] = np.asarray(log, dtype=np.float64).reshape(-1, len(LOG_COLUMNS))
    _atomic_npz(path, arrays, dataclasses.asdict(s))


def load_snapshot(path: Path, s: Settings, model, opt, gen) -> tuple[int, list]:
    data = _load_npz(path)
    old = Settings(**data["settings"]).model_key()
    if old != s.model_key():
        diff = {k: (old.get(k), v) for k, v in s.model_key().items() if old.get(k) != v}
        raise SettingsMismatch(f"{path}: snapshot made with other settings {diff} (old, new); pass --no_resume")
    model.load_state_dict({k[6:]: torch.from_numpy(v) for k, v in data.items() if k.startswith("model/")})
    state = opt.state_dict()
    per_param: dict[int, dict] = {}
    for k, v in data.items():
        if k.startswith("optim/"):
            _, i, name = k.split("/")
            per_param.setdefault(int(i), {})[name] = torch.from_numpy(v)
    state["state"] = per_param
    opt.load_state_dict(state)
    gen.set_state(torch.from_numpy(data["rng"]))
    return int(data["iteration"]), [tuple(r) for r in data["log"].tolist()]


class SettingsMismatch(Exception):
    pass


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------
def train(s: Settings, out_dir: Path, device: torch.device, resume: bool = True, progress: bool = True):
    """Train one model on one task; resumes from `out_dir/snapshot.npz`. Returns the model."""
    torch.manual_seed(s.seed)  # parameter initialisation
    model = make_model(s).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=s.learning_rate)
    gen = torch.Generator().manual_seed(s.seed + 1)  # the data
    snapshot = out_dir / "snapshot.npz"
    start, log = 0, []
    if resume and snapshot.exists():
        start, log = load_snapshot(snapshot, s, model, opt, gen)
    _atomic_text(out_dir / "settings.json", json.dumps(dataclasses.asdict(s), indent=2, sort_keys=True) + "\n")
    t0 = time.perf_counter() - (log[-1][4] if log else 0.0)
    running = []
    bar = tqdm(range(start, s.iterations), initial=start, total=s.iterations, disable=not progress,
               desc=f"{s.task}/{s.model}", dynamic_ncols=True)
    for it in bar:
        for group in opt.param_groups:  # exponential decay, a function of the iteration alone
            group["lr"] = s.learning_rate * (s.final_learning_rate / s.learning_rate) ** (it / max(1, s.iterations - 1))
        length = int(torch.randint(s.min_length, s.max_length + 1, (1,), generator=gen))
        x, target, mask = (t.to(device) for t in sample(s, length, s.batch_size, gen))
        y = run_model(model, x)
        loss, error = loss_and_error(s, y, target, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), s.gradient_clip)
        opt.step()
        running.append((loss.item(), error.item()))
        if (it + 1) % s.log_interval == 0 or it + 1 == s.iterations:
            lo, er = np.mean(running, axis=0)
            running = []
            log.append((it + 1, length, float(lo), float(er), time.perf_counter() - t0))
            bar.set_postfix(loss=f"{lo:.4f}", error=f"{er:.3f}")
        if (it + 1) % s.snapshot_interval == 0 or it + 1 == s.iterations:
            save_snapshot(snapshot, s, model, opt, gen, it + 1, log)
            write_log(out_dir / "log.csv", log)
    bar.close()
    write_log(out_dir / "log.csv", log)
    plot_training(out_dir / f"{s.task}_{s.model}.png", s, model, log, device)
    return model


def write_log(path: Path, log: list) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(LOG_COLUMNS)
    for row in log:
        w.writerow([int(row[0]), int(row[1]), f"{row[2]:.6g}", f"{row[3]:.6g}", f"{row[4]:.2f}"])
    _atomic_text(path, buf.getvalue())


def _plt():
    import matplotlib  # lazy: matplotlib is slow to import and only the plots need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_training(path: Path, s: Settings, model, log: list, device) -> None:
    """Loss curve, and input / target / output of one test sequence of the longest training length."""
    plt = _plt()
    gen = torch.Generator().manual_seed(s.seed + 2)
    x, target, mask = sample(s, s.max_length, 1, gen)
    with torch.no_grad():
        y = run_model(model, x.to(device)).cpu()
    if s.task != "addition":
        y = torch.sigmoid(y)
    fig, ax = plt.subplots(1, 4, figsize=(16, 3.5))
    if log:
        a = np.asarray(log)
        ax[0].plot(a[:, 0], a[:, 2])
        ax[0].set_yscale("log")
    ax[0].set(title=f"{s.task} / {s.model}: training loss", xlabel="iteration")
    scale = s.target_scale if s.task == "addition" else 1.0
    for axis, data, title in ((ax[1], x, "input"), (ax[2], target * scale, "target"), (ax[3], y * scale, "output")):
        im = axis.imshow(data[:, 0].T.numpy(), aspect="auto", interpolation="nearest", cmap="viridis")
        axis.set(title=title, xlabel="step")
        fig.colorbar(im, ax=axis)
    fig.tight_layout()
    _save_fig(fig, path)
    plt.close(fig)


def _save_fig(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    fig.savefig(tmp, dpi=100)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# Generalisation (Figure A.6)
# ---------------------------------------------------------------------------------------------
def evaluate_lengths(s: Settings, model, lengths, device) -> list[float]:
    """Mean error per sequence at each length, on batches from a generator kept apart from training."""
    gen = torch.Generator().manual_seed(s.seed + 3)
    errors = []
    for L in lengths:
        total = 0.0
        for _ in range(s.test_batches):
            x, target, mask = (t.to(device) for t in sample(s, L, s.batch_size if s.batch_size > 1 else 16, gen))
            steps = x.shape[0]
            slots = s.test_memory_slots or max(s.memory_slots, steps)
            with torch.no_grad():
                y = run_model(model, x, memory_slots=slots)
            total += loss_and_error(s, y, target, mask)[1].item()
        errors.append(total / s.test_batches)
    return errors


def _error_axes(ax, s: Settings, title_end: str = "", legend_size=None) -> None:
    """The generalisation plots' axes: error against length, the training lengths shaded."""
    ax.axvspan(s.min_length, s.max_length, color="0.9", label="training lengths")
    unit = "|answer - sum|" if s.task == "addition" else "wrong bits per sequence"
    ax.set(xlabel="sequence length", ylabel=f"error ({unit})",
           title=f"{s.task}: {s.iterations} iterations, {s.hidden_size} hidden units ({s.preset}){title_end}")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.legend(fontsize=legend_size)


def generalise(s: Settings, root: Path, device, resume: bool = True, progress: bool = True) -> Path:
    """Train LSTM and DNC on lengths min..max, test up to `test_factor` x max (thesis Fig. A.6)."""
    lengths = list(range(s.min_length, s.test_factor * s.max_length + 1))
    curves = {}
    for name in MODELS:
        sm = dataclasses.replace(s, model=name)
        model = train(sm, root / name, device, resume=resume, progress=progress)
        model.eval()
        curves[name] = evaluate_lengths(sm, model, lengths, device)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["length"] + [f"{m}_error" for m in MODELS])
    for i, L in enumerate(lengths):
        w.writerow([L] + [f"{curves[m][i]:.6g}" for m in MODELS])
    _atomic_text(root / "generalise.csv", buf.getvalue())
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for m, label in (("lstm", "LSTM"), ("dnc", f"DNC ({s.memory_slots}x{s.memory_width} memory)")):
        ax.plot(lengths, curves[m], marker=".", label=label)
    _error_axes(ax, s)
    fig.tight_layout()
    _save_fig(fig, root / "generalise.png")
    plt.close(fig)
    return root / "generalise.csv"


def generalise_seeds(s: Settings, root: Path, seeds: list[int], device, resume: bool = True,
                     progress: bool = True) -> Path:
    """`generalise` once per seed, in `root/seedS/`, then the error against length over the seeds:
    `root/generalise_seeds.csv` (`length`, per model its mean, standard deviation, minimum and maximum
    over seeds, then every seed's error) and `root/generalise_seeds.png` (each seed a thin line, the
    mean a thick one in a band of plus and minus one standard deviation)."""
    runs = {}
    for seed in seeds:
        path = generalise(dataclasses.replace(s, seed=seed), root / f"seed{seed}", device, resume, progress)
        with open(path, newline="") as f:
            runs[seed] = list(csv.DictReader(f))
    lengths = [int(row["length"]) for row in runs[seeds[0]]]
    errors = {m: np.array([[float(row[f"{m}_error"]) for row in runs[seed]] for seed in seeds]) for m in MODELS}
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["length"] + [f"{m}_{what}" for m in MODELS for what in ("mean", "std", "min", "max")]
               + [f"{m}_seed{seed}" for m in MODELS for seed in seeds])
    for i, L in enumerate(lengths):
        row = [L]
        for m in MODELS:
            e = errors[m][:, i]
            row += [f"{e.mean():.6g}", f"{e.std(ddof=1) if len(seeds) > 1 else 0.0:.6g}", f"{e.min():.6g}",
                    f"{e.max():.6g}"]
        w.writerow(row + [f"{errors[m][k, i]:.6g}" for m in MODELS for k in range(len(seeds))])
    _atomic_text(root / "generalise_seeds.csv", buf.getvalue())
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for index, (m, label) in enumerate((("lstm", "LSTM"), ("dnc", f"DNC ({s.memory_slots}x{s.memory_width} memory)"))):
        mean = errors[m].mean(0)
        spread = errors[m].std(0, ddof=1) if len(seeds) > 1 else np.zeros_like(mean)
        for curve in errors[m]:
            ax.plot(lengths, curve, color=f"C{index}", alpha=0.3, linewidth=0.8)
        ax.plot(lengths, mean, color=f"C{index}", linewidth=2, label=f"{label}, mean of {len(seeds)} seeds")
        ax.fill_between(lengths, mean - spread, mean + spread, color=f"C{index}", alpha=0.15)
    _error_axes(ax, s, f", seeds {', '.join(map(str, seeds))}", legend_size=8)
    fig.tight_layout()
    _save_fig(fig, root / "generalise_seeds.png")
    plt.close(fig)
    return root / "generalise_seeds.csv"


# ---------------------------------------------------------------------------------------------
# A fast check for the test suite
# ---------------------------------------------------------------------------------------------
def quick_learning_check(iterations: int = 300, seed: int = 0) -> dict:
    """Train a small DNC on short copies; returns the loss on held-out batches before and after."""
    s = Settings(task="copy", model="dnc", iterations=iterations, batch_size=16, hidden_size=32,
                 memory_slots=8, memory_width=8, read_heads=1, learning_rate=3e-3, min_length=1,
                 max_length=3, bits=4, seed=seed)
    torch.manual_seed(seed)
    model = make_model(s)
    opt = torch.optim.Adam(model.parameters(), lr=s.learning_rate)
    gen = torch.Generator().manual_seed(seed + 1)
    held_out = [sample(s, L, 64, torch.Generator().manual_seed(seed + 10 + L)) for L in range(1, 4)]

    def held_out_loss():
        with torch.no_grad():
            return float(np.mean([loss_and_error(s, run_model(model, x), t, m)[0].item() for x, t, m in held_out]))

    initial = held_out_loss()
    for _ in range(iterations):
        length = int(torch.randint(s.min_length, s.max_length + 1, (1,), generator=gen))
        x, target, mask = sample(s, length, s.batch_size, gen)
        loss, _ = loss_and_error(s, run_model(model, x), target, mask)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), s.gradient_clip)
        opt.step()
    return dict(initial_loss=initial, final_loss=held_out_loss())


# ---------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    s, a = parse_args(argv)
    tune_allocator()
    if a.cores:
        torch.set_num_threads(a.cores)
    device = torch.device("cuda" if a.gpu and torch.cuda.is_available() else "cpu")
    if a.gpu and device.type != "cuda":
        print("warning: --gpu given but CUDA is not available; running on the CPU", file=sys.stderr)
    root = Path(a.data_dir) / "dnc" / s.task
    try:
        if a.seeds and not a.generalise:
            print("error: --seeds is for --generalise (Figure A.6's band over seeds)", file=sys.stderr)
            return 2
        if a.generalise and a.seeds:
            out = generalise_seeds(s, root, a.seeds, device, resume=not a.no_resume)
            print(f"wrote {out} and {out.with_suffix('.png')}")
        elif a.generalise:
            out = generalise(s, root, device, resume=not a.no_resume)
            print(f"wrote {out} and {out.with_suffix('.png')}")
        else:
            train(s, root / s.model, device, resume=not a.no_resume)
            print(f"wrote {root / s.model}")
    except SettingsMismatch as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    with_openmp_spincount()
    sys.exit(main())
