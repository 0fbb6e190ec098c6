"""The toy tasks (thesis appendix A.3): their data, the command line, snapshots and resuming."""

import csv
import json

import numpy as np
import pytest
import torch

from dnc import tasks
from worldmodels.core.errors import UserError

TINY = ["--hidden_size", "8", "--memory_slots", "5", "--memory_width", "4", "--read_heads", "1",
        "--batch_size", "3", "--max_length", "3", "--log_interval", "5"]


def settings(task, **kw):
    return tasks.Settings(task=task, bits=5, digits=7, **kw)


@pytest.mark.parametrize("task", tasks.TASKS)
def test_sample_shapes_match_the_task_sizes(task):
    s = settings(task)
    X, Y = tasks.task_sizes(s)
    x, target, mask = tasks.sample(s, 4, 3, torch.Generator().manual_seed(0))
    T = 5 if task == "addition" else 9
    assert x.shape == (T, 3, X) and target.shape == (T, 3, Y) and mask.shape == (T, 3)


def test_copy_target_repeats_the_input_after_the_delimiter():
    s = settings("copy")
    x, target, mask = tasks.sample(s, 4, 2, torch.Generator().manual_seed(1))
    assert torch.equal(target[5:], x[:4, :, :5]) and (x[4, :, 5] == 1).all()
    assert mask[:5].sum() == 0 and (mask[5:] == 1).all()


def test_addition_target_is_the_sum_of_the_row_values():
    s = settings("addition")
    x, target, mask = tasks.sample(s, 6, 4, torch.Generator().manual_seed(2))
    values = x[:6, :, :7].argmax(-1).sum(0).float()  # (B,)
    assert torch.allclose(target[6, :, 0] * s.target_scale, values)
    assert (mask[6] == 1).all() and mask[:6].sum() == 0


def test_sort_target_orders_rows_by_descending_priority():
    s = settings("sort")
    x, target, _ = tasks.sample(s, 5, 2, torch.Generator().manual_seed(3))
    for b in range(2):
        order = sorted(range(5), key=lambda i: -x[i, b, 5].item())
        for k, i in enumerate(order):
            assert torch.equal(target[6 + k, b], x[i, b, :5])


def test_cli_writes_log_snapshot_plot_and_resumes(tmp_path):
    args = ["copy", "--model", "dnc", "--data_dir", str(tmp_path), "--snapshot_interval", "10"] + TINY
    assert tasks.main(args + ["--iterations", "20"]) == 0
    out = tmp_path / "dnc" / "copy" / "dnc"
    for name in ("settings.json", "snapshot.npz", "log.csv", "copy_dnc.png"):
        assert (out / name).is_file(), name
    with np.load(out / "snapshot.npz", allow_pickle=False) as f:
        assert int(f["iteration"]) == 20
    assert tasks.main(args + ["--iterations", "30"]) == 0  # resumes at 20
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert [int(r["iteration"]) for r in rows] == [5, 10, 15, 20, 25, 30]
    assert tasks.main(args + ["--iterations", "30", "--learning_rate", "0.5"]) == 2  # other settings


def test_resumed_run_equals_an_uninterrupted_one(tmp_path):
    # a constant step size: the decay is spread over --iterations, which this test extends
    base = ["addition", "--model", "lstm", "--snapshot_interval", "5", "--final_learning_rate", "0.001"] + TINY
    tasks.main(base + ["--data_dir", str(tmp_path / "a"), "--iterations", "10"])
    tasks.main(base + ["--data_dir", str(tmp_path / "a"), "--iterations", "20"])
    tasks.main(base + ["--data_dir", str(tmp_path / "b"), "--iterations", "20"])
    with np.load(tmp_path / "a/dnc/addition/lstm/snapshot.npz", allow_pickle=False) as a, \
         np.load(tmp_path / "b/dnc/addition/lstm/snapshot.npz", allow_pickle=False) as b:
        for k in a.files:
            if k.startswith(("model/", "optim/")) or k == "rng":
                np.testing.assert_allclose(a[k], b[k], rtol=1e-6, atol=1e-7, err_msg=k)


def test_memory_checkpoint_trains_to_the_same_weights_and_may_resume_either_way(tmp_path):
    """`--memory_checkpoint` changes what backward keeps, not what it computes: the same weights bit
    for bit; it is not part of the snapshot's identity, so a run started without it resumes with it."""
    base = ["copy", "--model", "dnc", "--snapshot_interval", "5", "--final_learning_rate", "0.001",
            *TINY, "--max_length", "6"]  # the later --max_length wins: sequences longer than S = 3

    def weights(name):
        with np.load(tmp_path / name / "dnc/copy/dnc/snapshot.npz", allow_pickle=False) as f:
            assert int(f["iteration"]) == 20
            return {k: f[k] for k in f.files if k.startswith(("model/", "optim/"))}

    tasks.main(base + ["--data_dir", str(tmp_path / "plain"), "--iterations", "20"])
    tasks.main(base + ["--data_dir", str(tmp_path / "checkpointed"), "--iterations", "20", "--memory_checkpoint", "3"])
    tasks.main(base + ["--data_dir", str(tmp_path / "resumed"), "--iterations", "10"])
    tasks.main(base + ["--data_dir", str(tmp_path / "resumed"), "--iterations", "20", "--memory_checkpoint", "3"])
    plain, checkpointed, resumed = weights("plain"), weights("checkpointed"), weights("resumed")
    for k, v in plain.items():
        np.testing.assert_array_equal(v, checkpointed[k], err_msg=k)
        np.testing.assert_allclose(v, resumed[k], rtol=1e-6, atol=1e-7, err_msg=k)  # as an uninterrupted run


def test_generalise_writes_csv_and_png_for_both_models(tmp_path):
    args = ["addition", "--generalise", "--iterations", "10", "--test_factor", "2", "--test_batches", "1",
            "--data_dir", str(tmp_path)] + TINY
    assert tasks.main(args) == 0
    root = tmp_path / "dnc" / "addition"
    rows = list(csv.DictReader(open(root / "generalise.csv")))
    assert [int(r["length"]) for r in rows] == list(range(2, 7))
    assert all(float(r["dnc_error"]) >= 0 and float(r["lstm_error"]) >= 0 for r in rows)
    assert (root / "generalise.png").is_file()


def test_generalise_over_seeds_writes_each_seed_and_their_band(tmp_path, capsys):
    args = ["addition", "--generalise", "--seeds", "0", "1", "--iterations", "10", "--test_factor", "2",
            "--test_batches", "1", "--data_dir", str(tmp_path)] + TINY
    assert tasks.main(args) == 0
    root = tmp_path / "dnc" / "addition"
    per_seed = {seed: list(csv.DictReader(open(root / f"seed{seed}" / "generalise.csv"))) for seed in (0, 1)}
    assert per_seed[0] != per_seed[1]  # other seeds, other models
    rows = list(csv.DictReader(open(root / "generalise_seeds.csv")))
    assert [int(r["length"]) for r in rows] == list(range(2, 7))
    for i, row in enumerate(rows):
        for m in tasks.MODELS:
            errors = [float(per_seed[seed][i][f"{m}_error"]) for seed in (0, 1)]
            assert float(row[f"{m}_mean"]) == pytest.approx(np.mean(errors), rel=1e-5)
            assert float(row[f"{m}_std"]) == pytest.approx(np.std(errors, ddof=1), rel=1e-4, abs=1e-9)
            assert float(row[f"{m}_min"]) <= float(row[f"{m}_mean"]) <= float(row[f"{m}_max"])
            assert [float(row[f"{m}_seed{seed}"]) for seed in (0, 1)] == pytest.approx(errors, rel=1e-5)
    assert (root / "generalise_seeds.png").is_file()
    snapshots = {p: p.stat().st_mtime_ns for p in root.rglob("snapshot.npz")}
    assert len(snapshots) == 4
    assert tasks.main(args) == 0  # resumed: trained already, nothing trains again
    assert {p: p.stat().st_mtime_ns for p in root.rglob("snapshot.npz")} == snapshots
    assert tasks.main(["addition", "--seeds", "0", "--data_dir", str(tmp_path)] + TINY) == 2
    assert "--seeds is for --generalise" in capsys.readouterr().err

    # the comparison over seeds (python -m worldmodels.generalisation), against Welch's test by hand
    from worldmodels import generalisation
    from worldmodels.core.stats import student_t_quantile

    report = generalisation.main([str(root)])
    assert report["seeds"] == [0, 1] and report["trained_max_length"] == 3 and report["highlight"] == [3, 6]
    for i, row in enumerate(report["rows"]):
        d, lo = ([float(per_seed[seed][i][f"{m}_error"]) for seed in (0, 1)] for m in ("dnc", "lstm"))
        assert row["length"] == i + 2 and row["trained"] == (i + 2 <= 3)
        assert row["dnc"]["estimate"] == pytest.approx(np.mean(d), rel=1e-5)
        va, vb = np.var(d, ddof=1) / 2, np.var(lo, ddof=1) / 2
        dof = (va + vb) ** 2 / (va ** 2 + vb ** 2)
        half = student_t_quantile(0.975, dof) * np.sqrt(va + vb)
        w = row["difference"]
        assert w["difference"] == pytest.approx(np.mean(d) - np.mean(lo), rel=1e-5)
        assert (w["low"], w["high"]) == pytest.approx((w["difference"] - half, w["difference"] + half), rel=1e-4)
    assert (root / "generalise_report.md").read_text().count("(trained)") == 2
    assert json.loads((root / "generalise_report.json").read_text())["seeds"] == [0, 1]
    (root / "seed0" / "dnc" / "settings.json").unlink()
    with pytest.raises(UserError, match="seed0/dnc/settings.json: cannot read the trained max_length"):
        generalisation.main([str(root)])
    with pytest.raises(UserError, match="generalise_seeds.csv: not found; run python -m dnc.tasks"):
        generalisation.main([str(tmp_path)])


@pytest.mark.slow
@pytest.mark.parametrize("task", tasks.TASKS)
def test_each_task_learns_with_the_dnc(tmp_path, task):
    """About a minute each: the training loss falls well below its first logged value (to under half;
    priority sort, the hardest, to under three quarters)."""
    s = tasks.Settings(task=task, model="dnc", iterations=1500, hidden_size=32, memory_slots=16, memory_width=8,
                       read_heads=1, max_length=4, bits=4, digits=5, log_interval=100, snapshot_interval=1500,
                       learning_rate=1e-3, final_learning_rate=1e-3)
    tasks.train(s, tmp_path, torch.device("cpu"), progress=False)
    rows = list(csv.DictReader(open(tmp_path / "log.csv")))
    factor = 0.75 if task == "sort" else 0.5
    assert float(rows[-1]["loss"]) < factor * float(rows[0]["loss"]), rows


def test_the_cli_restarts_itself_with_the_openmp_spincount_and_keeps_an_explicit_one(tmp_path):
    """`python -m dnc.tasks` needs GOMP_SPINCOUNT before torch loads (dnc/fast/perf.py), so it restarts
    itself with it; a value the user exported is kept as it is."""
    import os
    import subprocess
    import sys

    script = tmp_path / "show.py"
    script.write_text("import os, sys\nfrom dnc.fast.perf import with_openmp_spincount\n"
                      "print('started')\nwith_openmp_spincount()\n"
                      "print(os.environ.get('GOMP_SPINCOUNT'), sys.argv[1:], sys.flags.optimize)\n")
    env = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"}
    out = subprocess.run([sys.executable, "-O", str(script), "a", "b"], env=env, capture_output=True, text=True,
                         check=True)  # the restart keeps the arguments and the interpreter's -O
    assert out.stdout.split("\n")[:3] == ["started", "started", "10000 ['a', 'b'] 1"]
    out = subprocess.run([sys.executable, str(script), "first"], env=env | {"GOMP_SPINCOUNT": "300000"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["started", "300000 ['first'] 0"]
