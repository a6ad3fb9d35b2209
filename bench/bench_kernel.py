"""Kernel throughput: env-steps per second at N = 1, 64, 4096, against the bare physics in the same run.

One env-step = one 100 ms ECU cycle of one vehicle (100 physics steps of 1 ms),
base model with ``adhesion_recovery`` on, coach on ``low`` with smooth noise,
no WSP; then the same with every effect of model.md §9 on.  Two references
run in the same process, so that the figures can be read as ratios on a
noisy machine: gymnasium's ``CartPole-v1`` ``step()`` time, and the bare
physics of ``bench/bare_physics.py`` (cylinder, clamp, Polach, wheel and
translation in the kernel's layout, nothing else: what the machine can do at
all) at the same N, timed alternately with the kernel.  The targets are
ratios against that reference: the base model within 2x the bare physics'
time at N = 64 on one thread, and every effect on at >= 70 % of the base
model's rate.

    python bench/bench_kernel.py [--cycles 40] [--sizes 1,64,4096]
"""

from __future__ import annotations

import argparse
import time

import bare_physics  # noqa: E402  (bench/ is the script's directory)
import gymnasium as gym
import numba
import numpy as np

from envs.model.effects import EFFECTS
from envs.model.params import ModelConfig
from envs.model.plant import SERIAL_MAX, Plant, RunSpec
from envs.model.rail import condition


def cartpole_step_us(n: int = 20_000) -> float:
    """Mean time of one ``CartPole-v1`` step [us] (reset when done)."""
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    a = env.action_space.sample()
    t0 = time.perf_counter()
    for _ in range(n):
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return (time.perf_counter() - t0) / n * 1e6


def kernel_rate(N: int, cycles: int, effects=frozenset({"adhesion_recovery"})) -> float:
    """Env-steps per second of the bare kernel for N vehicles (all running)."""
    cond = condition("low").with_noise(0.05, 10.0, seed=1)
    cfg = ModelConfig(effects=frozenset(effects))
    plant = Plant.build([RunSpec(v0_kmh=160.0, condition=cond)] * N, cfg)
    lv = np.full((N, plant.n_axles), 3, dtype=np.int64)
    plant.reset()
    plant.step(lv)  # compile / warm
    best = 0.0
    for _ in range(3):
        plant.reset()
        t0 = time.perf_counter()
        for _ in range(cycles):
            plant.step(lv)
        el = time.perf_counter() - t0
        assert not plant.done.any(), "benchmark runs must not end inside the timed window"
        best = max(best, N * cycles / el)
    return best


def main() -> None:
    """Print the figures."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=40)
    ap.add_argument("--sizes", default="1,64,4096")
    a = ap.parse_args()
    cp = cartpole_step_us()
    print(f"CartPole-v1 step: {cp:.2f} us  ({1e6 / cp / 1e6:.3f} M steps/s)")
    for N in (int(s) for s in a.sizes.split(",")):
        r, ref = 0.0, 0.0
        for _ in range(2):  # alternately, so that both see the same machine
            r, ref = max(r, kernel_rate(N, a.cycles)), max(ref, bare_physics.rate(N, a.cycles))
        print(
            f"kernel N={N:5d}: {r / 1e6:7.3f} M env-steps/s  ({1e6 / r:8.3f} us per env-step, "
            f"{r * cp / 1e6:6.1f}x CartPole steps/s); bare physics {ref / 1e6:.3f} M/s, kernel = {r / ref:.0%} of it"
        )
        if N == 64:
            print(f"  N = 64, one thread: the base model takes {ref / r:.2f}x the bare physics' time (target <= 2x)")
    for N in sorted({64, max(int(s) for s in a.sizes.split(","))}):
        base = full = 0.0
        for _ in range(2):  # alternately, as above
            base, full = max(base, kernel_rate(N, a.cycles)), max(full, kernel_rate(N, a.cycles, EFFECTS))
        threads = "one thread" if N <= SERIAL_MAX else f"{numba.get_num_threads()} threads"
        print(
            f"all effects of model.md §9 on, N={N} ({threads}): {full / 1e6:.3f} M env-steps/s = {full / base:.0%} of "
            f"the base model's {base / 1e6:.3f} M/s (target >= 70 %)"
        )


if __name__ == "__main__":
    main()
