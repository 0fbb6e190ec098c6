"""bench/gpu_check.py, the GPU path's one script: its CPU-only run (so that it does not rot before a
GPU runs it), its kernel counter (so that the zero it requires on CUDA cannot pass vacuously) and its
failure handling (one check's failure is its own row)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from dnc import DNC
from dnc.fast import addressing as fast_addressing
from dnc.fast import threads as fast_threads
from tests.conftest import ROOT
from worldmodels.memory import sampler

CUDA_ONLY = {"cuda_tests"}  # the checks that have no CPU part


@pytest.fixture(scope="module")
def gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", ROOT / "bench" / "gpu_check.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["gpu_check"] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    yield module
    del sys.modules["gpu_check"]


def table_rows(out: str) -> dict[str, list[str]]:
    """The printed table's rows by check: `[device, result, seconds, figure]`."""
    lines = [line for line in out.splitlines() if line.startswith("| ")][1:]  # past the header
    cells = [[cell.strip() for cell in line.strip("|").split(" | ")] for line in lines]
    return {row[0]: row[1:] for row in cells}


def cpu_only_run(gpu_check, checks: list[str]) -> dict[str, list[str]]:
    """`bench/gpu_check.py --cpu_only --only CHECKS`: its table's rows, every CPU check passed and every
    CUDA-only one skipped, exit status 0."""
    done = subprocess.run([sys.executable, "bench/gpu_check.py", "--cpu_only", "--only", *checks], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    rows = table_rows(done.stdout)
    assert list(rows) == checks, done.stdout + done.stderr
    for check, (device, result, _seconds, _figure) in rows.items():
        if check in CUDA_ONLY:
            assert result == "skipped (no CUDA)" and device == "cuda", (check, result)
        else:
            assert result == "pass" and device == "cpu", (check, result, done.stderr[-2000:])
    assert done.returncode == 0
    return rows


def test_the_cpu_only_run_passes_its_cpu_checks_and_skips_the_cuda_ones(gpu_check):
    # The smoke pipeline with --gpu is left to the slow test below: tests/test_run.py runs that pipeline.
    rows = cpu_only_run(gpu_check, [c for c in gpu_check.CHECKS if c != "pipeline"])
    assert "test_dnc.py::test_cuda_matches_cpu" in rows["cuda_tests"][3]


@pytest.mark.slow
def test_the_whole_cpu_only_run_passes(gpu_check):
    rows = cpu_only_run(gpu_check, list(gpu_check.CHECKS))
    assert "no-CUDA warnings: 1" in rows["pipeline"][3]  # one line, for the Vision and the Model together


@pytest.mark.skipif(fast_threads.kernels is None, reason="needs Numba's kernels")
def test_the_kernel_counter_sees_the_cpu_kernels_and_none_with_them_off(gpu_check):
    torch.manual_seed(0)
    model = DNC(8, 8, hidden_size=16, memory_slots=8, memory_width=4, read_heads=2)
    x = torch.randn(3, 2, 8, generator=torch.Generator().manual_seed(0))
    originals = fast_threads.run, fast_addressing.run, dict(fast_threads.kernels.KERNELS), sampler._sample
    with gpu_check.counting_kernel_calls() as counts:
        y, _ = model(x)
        y.sum().backward()
        rng = np.random.default_rng(0)
        sampler.sample_mixture(*rng.standard_normal((3, 1, 2, 3)), *sampler.draw(rng, 1, 2))
    assert counts["run"] > 0 and counts["kernel"] >= counts["run"] and counts["sampler"] == 1
    assert (fast_threads.run, fast_addressing.run, fast_threads.kernels.KERNELS, sampler._sample) == originals
    with gpu_check.kernels_off(), gpu_check.counting_kernel_calls() as off:
        y_off, _ = model(x)  # the torch operations of the CUDA path
        y_off.sum().backward()
    assert gpu_check.dnc_kernel_calls(off) == 0
    torch.testing.assert_close(y_off, y, **gpu_check.DNC_TOLERANCE)
    assert fast_threads.use_kernels(x)  # switched back on


def test_a_failing_or_overrunning_check_is_its_own_row(gpu_check, monkeypatch, capsys):
    def broken(_ctx):
        raise ValueError("first\nsecond")

    def slow(_ctx):
        time.sleep(30)

    monkeypatch.setitem(gpu_check.CHECKS, "broken", (broken, 60))
    monkeypatch.setitem(gpu_check.CHECKS, "slow", (slow, 0.2))
    monkeypatch.setitem(gpu_check.CHECKS, "fine", (lambda _ctx: ("cpu", "42"), 60))
    start = time.perf_counter()
    assert gpu_check.main(["--cpu_only", "--only", "broken", "slow", "fine"]) == 1
    assert time.perf_counter() - start < 10
    rows = table_rows(capsys.readouterr().out)
    assert rows["broken"][1] == "FAIL: ValueError: first"
    assert rows["slow"][1] == "FAIL: over its 0.2 s cap"
    assert rows["fine"][1:4:2] == ["pass", "42"]
