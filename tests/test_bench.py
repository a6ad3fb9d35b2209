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


@pytest.mark.parametrize(
    "args, pattern",
    [
        (
            ("bench/bench_kernel.py", "--cycles", "2", "--sizes", "1,16"),
            r"kernel N=   16: +\d+\.\d+ M env-steps/s.*bare physics \d+\.\d+ M/s, kernel = \d+% of it",
        ),
        (
            ("bench/bench_env.py", "--quick", "--skip-ppo", "--n", "32"),
            r"single env step: wsp/Coach-v0 \d+\.\d us, CartPole-v1 \d+\.\d us",
        ),
        (("bench/bench_suite.py", "--reps", "1", "--no-figures"), r"campaign: \d+\.\d+ s wall"),
        (
            ("bench/dt_sensitivity.py", "--speeds", "120", "--conditions", "dry"),
            r"msg1: v0 \+ 0\.001 km/h at dt = 1 ms: \d+\.\d+ %",
        ),
    ],
)
def test_benchmark_scripts_run(args, pattern):
    assert re.search(pattern, _run(*args)), f"{args[0]} did not print {pattern!r}"


@pytest.mark.parametrize("cond", ["dry", "low"])
def test_the_bare_physics_reference_brakes_like_the_kernels_base_model(cond):
    """The speed reference does the plant's work: with no WSP on rail of constant mu (the base model has no
    cleaning), its stop matches the kernel's to 1e-4 (measured 2e-5 and 3.5e-5), so it is not a cheaper fake."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        from bare_physics import BarePhysics
    finally:
        sys.path.remove(str(ROOT / "bench"))
    from envs.model.params import ModelConfig
    from envs.model.plant import RunSpec
    from envs.model.rail import condition
    from envs.model.run import simulate

    run = RunSpec(v0_kmh=120.0, condition=cond)
    kernel = simulate(run, ModelConfig(effects=frozenset()))[0]
    x, t = BarePhysics(run, 3, condition(cond).mu_min).stop()
    assert abs(x / kernel.stopping_distance_m - 1) < 1e-4
    assert abs(t - kernel.braking_time_s) <= 2e-3
