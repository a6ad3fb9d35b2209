"""Suite throughput: the whole coach programme x 10 repetitions for one baseline, after JIT warm-up.

One env-step = one 100 ms ECU cycle of one vehicle.  The campaign simulates
the baseline plus the references the suite always runs (``none`` for the
relative air, ``oracle`` for eta, ``msg1`` for the paired differences), all in
one plant.  Printed: wall time of the campaign (simulation and metrics), the
env-steps simulated and their rate, the vehicle-cycles the kernel stepped
(rows x cycles: the kernel also steps vehicles whose run is over), the time of
the figures, the numba threads and the machine's load average.  On a shared
machine the wall time depends on the load; the CPU time of this process is
the steadier figure (with one numba thread the two agree on an idle machine).

    python bench/bench_suite.py [--controller msg1] [--reps 10] [--suite coach] [--threads auto] [--no-figures]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numba

from envs.suite.cli import choose_threads, resolve_controllers
from envs.suite.figures import write_figures
from envs.suite.programme import load_suite
from envs.suite.report import build_results
from envs.suite.runner import run_campaign


def main() -> None:
    """Print the figures."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--controller", default="msg1")
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--suite", default="coach")
    ap.add_argument("--threads", default="auto")
    ap.add_argument("--no-figures", action="store_true")
    a = ap.parse_args()
    load0 = os.getloadavg()[0]
    threads = choose_threads(a.threads)
    numba.set_num_threads(threads)
    suite = load_suite(a.suite)
    t0 = time.perf_counter()
    ctrls, roles = resolve_controllers([a.controller])
    run_campaign(suite, ctrls, roles, tests=[suite.ids[0]], reps=1)  # JIT warm-up of kernel and controllers
    warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    camp = run_campaign(suite, ctrls, roles, reps=a.reps)
    wall = time.perf_counter() - t0
    t = camp.timing
    print(
        f"suite {suite.name}: {len(camp.tests)} tests x {camp.reps} reps x {len(camp.controllers)} controllers "
        f"({', '.join(camp.controllers)}) = {t['runs']} runs in one plant; warm-up {warm:.1f} s"
    )
    print(
        f"campaign: {wall:.2f} s wall, {t['cpu_s']:.2f} s CPU of this process "
        f"(simulation {t['simulate_s']:.2f} s wall, metrics {t['metrics_s']:.2f} s), "
        f"{t['env_steps']:,} env-steps = {t['env_steps'] / wall:,.0f} env-steps/s; "
        f"kernel stepped {t['vehicle_cycles_stepped']:,} vehicle-cycles ({t['cycles']} cycles)"
    )
    if not a.no_figures:
        res = build_results(camp)
        with tempfile.TemporaryDirectory() as d:
            t1, c1 = time.perf_counter(), time.process_time()
            figs = write_figures(camp, res, d)
            print(
                f"figures: {len(figs)} PNG in {time.perf_counter() - t1:.2f} s wall, "
                f"{time.process_time() - c1:.2f} s CPU"
            )
    print(
        f"numba threads {threads}; load average (1 min) {load0:.2f} before, {os.getloadavg()[0]:.2f} after, "
        f"{os.cpu_count()} CPUs"
    )


if __name__ == "__main__":
    main()
