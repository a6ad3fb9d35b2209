"""The benchmark scripts run and print their figures (smoke tests; the figures themselves are not judged here)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str) -> str:
    out = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


@pytest.mark.parametrize("args, pattern", [
    (("bench/bench_kernel.py", "--cycles", "2", "--sizes", "1,16"), r"kernel N=   16: +\d+\.\d+ M env-steps/s"),
    (("bench/bench_env.py", "--quick", "--skip-ppo", "--n", "32"),
     r"single env step: wsp/Coach-v0 \d+\.\d us, CartPole-v1 \d+\.\d us"),
    (("bench/bench_suite.py", "--reps", "1", "--no-figures"), r"campaign: \d+\.\d+ s wall"),
])
def test_benchmark_scripts_run(args, pattern):
    assert re.search(pattern, _run(*args)), f"{args[0]} did not print {pattern!r}"
