"""The withheld-effect benchmark of the diagnosis (docs/diagnosis.md), and the 12-run campaign timing.

    python bench/bench_diagnosis.py --out out/bench_diagnosis [--bench-runs 8] [--jobs 2] [--timing]

Scenarios: each effect of model.md §9 withheld from the diagnosis in another
functional form or value, a null scenario and one outside the vocabulary
(brake demand 10 % low).  ``--timing`` also diagnoses a 12-run campaign with
all 8 candidates and prints its wall time and the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from diagnosis.cli import benchmark, diagnose_folder  # noqa: E402
from diagnosis.synth import generate  # noqa: E402


def main() -> None:
    """Run the benchmark (and the timing) and print the figures."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="out/bench_diagnosis")
    ap.add_argument("--bench-runs", type=int, default=8)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenarios", default=None)
    ap.add_argument("--timing", action="store_true")
    a = ap.parse_args()
    out = Path(a.out)
    if a.timing:
        camp = out / "timing_campaign"
        generate(camp, "pad_friction", n_runs=12, seed=a.seed + 5)
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        res = diagnose_folder(camp, out / "timing_diagnosis", (), None, seed=a.seed, log=lambda m: None)
        el = time.perf_counter() - t0
        print(
            json.dumps(
                {
                    "timing_12_runs_8_candidates_s": round(el, 1),
                    "load_before": load0,
                    "load_after": os.getloadavg(),
                    "cpus": os.cpu_count(),
                    "verdict": res["verdict"],
                }
            )
        )
    s = benchmark(out, a.bench_runs, a.scenarios.split(",") if a.scenarios else None, a.seed, a.jobs)
    print(
        json.dumps(
            {
                k: s[k]
                for k in (
                    "top1_accuracy",
                    "correct",
                    "effect_scenarios",
                    "null_verdict",
                    "outside_verdict",
                    "median_heldout_gap_closed_identified",
                    "wall_s",
                )
            }
        )
    )


if __name__ == "__main__":
    main()
