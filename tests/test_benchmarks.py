"""The prepared device benchmark runs: ``tools/bench_gpu.py`` CPU against CPU at its quick sizes (the device
machine is lent only now and then, so the script must not have rotted when one is)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _bench_gpu(*args):
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, str(ROOT / "tools" / "bench_gpu.py"), *args], capture_output=True,
                          text=True, env=env, timeout=600)


def test_bench_gpu_runs_every_case_and_checks_the_results():
    run = _bench_gpu("--device", "cpu", "--quick", "--repeats", "1")
    assert run.returncode == 0, run.stdout + run.stderr
    rows = run.stdout.splitlines()
    cases = ("hull 64^3", "scoring nearest", "scoring trilinear", "labelling body 64^3", "humanoid (small)")
    for case in cases:
        assert any(row.startswith(case) and " ok: " in row for row in rows), (case, run.stdout)


def test_bench_gpu_without_cuda_says_so():
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is here: the script runs on it")
    run = _bench_gpu("--device", "cuda", "--quick")
    assert run.returncode == 2 and "no CUDA device" in run.stderr
