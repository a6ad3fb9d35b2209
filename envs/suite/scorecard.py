"""One line per controller from a suite campaign's ``results.json``: what a brake engineer compares first.

``python -m envs.suite.scorecard out/evaluation/results.json [MORE.json ...]``
prints, for each file, a Markdown table with one row per controller:

- ``tests``: tests passed (every repetition meets every criterion) of those run;
- ``silent``: dry tests (those with the ``silent`` criterion) on which every
  repetition was silent, of those run;
- ``lock>30``: lock events with the vehicle above 30 km/h, summed over every
  run of every test, and the axle-seconds of lock above 30 km/h;
- ``slide>30``: axle-seconds with the slide speed ``v - v_i`` above 30 km/h,
  mean per run over the low-adhesion stop tests (:data:`LOW_TESTS`);
- ``s_low``: mean stopping distance over the low-adhesion stop tests;
- ``ratio``: mean over those tests and repetitions of the paired ratio
  ``s / s_baseline`` (same test, same repetition, so the same rail), with
  its 95 % Student-t interval over those pairs (``ratio_ci``);
- ``air``: mean relative air over the low-adhesion stop tests.

:func:`scorecard` returns the same figures as a dict per controller.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: The low-adhesion stop tests of the coach programme (every stop test that is not on a dry rail).
LOW_TESTS = ("T06", "T07", "T09", "EN5", "EN6", "EN12", "EN13", "P06", "SOAP", "SUD")


def _runs(entry: dict, tid: str) -> list[dict]:
    return entry["tests"].get(tid, {}).get("runs", [])


def _t_interval(x: Sequence[float], confidence: float = 0.95) -> list[float]:
    """Two-sided Student-t interval of the mean of ``x`` (``[nan, nan]`` for fewer than two values)."""
    from scipy import stats

    a = np.asarray(x, dtype=float)
    if a.size < 2:
        return [float("nan"), float("nan")]
    half = stats.t.ppf(0.5 + confidence / 2, a.size - 1) * a.std(ddof=1) / np.sqrt(a.size)
    return [float(a.mean() - half), float(a.mean() + half)]


def scorecard(results: dict, baseline: str = "msg1", low_tests: Sequence[str] = LOW_TESTS) -> dict[str, dict]:
    """The figures of the module docstring per controller of ``results`` (a parsed ``results.json``)."""
    ctrls = results["controllers"]
    base = ctrls.get(baseline)
    out = {}
    for name, entry in ctrls.items():
        tests = entry["tests"]
        dry = [t for t, e in tests.items() if "silent" in e.get("criteria", {})]
        low = [t for t in low_tests if t in tests]
        runs_all = [r for t in tests for r in _runs(entry, t)]
        runs_low = [r for t in low for r in _runs(entry, t)]
        ratios = []
        if base is not None:
            for t in low:
                for r, b in zip(_runs(entry, t), _runs(base, t), strict=True):
                    if r["seed"] != b["seed"]:
                        raise ValueError(f"test {t}: repetition seeds differ between {name} and {baseline}")
                    ratios.append(r["stopping_distance_m"] / b["stopping_distance_m"])
        out[name] = {
            "tests_passed": sum(bool(e["passed"]) for e in tests.values()),
            "tests_run": len(tests),
            "silent_dry": sum(all(r["criteria"]["silent"] for r in e["runs"]) for t, e in tests.items() if t in dry),
            "dry_tests": len(dry),
            "lock_events_above_30": int(sum(r["lock_events_above_30"] for r in runs_all)),
            "lock_above_30_s": float(sum(r["lock_above_30_s"] or 0.0 for r in runs_all)),
            "slide_above_30_s": float(np.mean([sum(r["slide_speed_above_30_s"]) for r in runs_low]))
            if runs_low
            else float("nan"),
            "s_low_m": float(np.mean([r["stopping_distance_m"] for r in runs_low])) if runs_low else float("nan"),
            "ratio": float(np.mean(ratios)) if ratios else float("nan"),
            "ratio_ci": _t_interval(ratios),
            "air_rel_low": float(np.mean([r["air_rel"] for r in runs_low])) if runs_low else float("nan"),
            "failed": [t for t, e in tests.items() if not e["passed"]],
        }
    return out


def table(card: dict[str, dict], baseline: str = "msg1") -> str:
    """The scorecard as a Markdown table."""
    lines = [
        f"| controller | tests | silent (dry) | lock>30 events / axle-s | slide>30 [axle-s/run] | s_low [m] | "
        f"s / s_{baseline} [95 % CI] | air (low) | failed |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, c in card.items():
        lines.append(
            f"| `{name}` | {c['tests_passed']}/{c['tests_run']} | {c['silent_dry']}/{c['dry_tests']} | "
            f"{c['lock_events_above_30']} / {c['lock_above_30_s']:.1f} | {c['slide_above_30_s']:.2f} | "
            f"{c['s_low_m']:.1f} | {c['ratio']:.3f} [{c['ratio_ci'][0]:.3f}, {c['ratio_ci'][1]:.3f}] | "
            f"{c['air_rel_low']:.2f} | "
            f"{', '.join(c['failed']) or '–'} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python -m envs.suite.scorecard", description=__doc__.split("\n\n")[0])
    ap.add_argument("results", nargs="+", help="results.json files of evaluate.py")
    ap.add_argument("--baseline", default="msg1", help="controller of the paired ratio (default msg1)")
    a = ap.parse_args(argv)
    for path in a.results:
        try:
            res = json.loads(Path(path).read_text(encoding="utf-8"))
            card = scorecard(res, a.baseline)
        except (OSError, ValueError, KeyError, TypeError) as e:
            print(f"error: {path}: not a results.json of evaluate.py ({type(e).__name__}: {e})", file=sys.stderr)
            return 2
        print(
            f"{path} (campaign seed {res.get('seed')}, {res.get('reps')} repetitions, "
            f"effects {', '.join(res.get('effects') or [])}):\n"
        )
        print(table(card, a.baseline) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
