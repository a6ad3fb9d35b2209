"""Results of a campaign: ``results.json`` (reproducible) and ``report.md`` (for an engineer).

:func:`build_results` turns a :class:`envs.suite.runner.Campaign` into plain
JSON types.  Everything in it is a function of the suite, the controllers,
the seed, the repetitions and the effects, except the ``"timing"`` key (wall
times, machine load), which :func:`strip_timing` drops; two campaigns with the
same inputs write the same bytes otherwise.

Statistics: means and sample standard deviations (``ddof = 1``; 0 for one
repetition) over the repetitions.  Paired differences to the comparison
baseline (MSG1): ``d_k = x_k - x_msg1,k`` over the repetitions ``k`` that both
ran on the same conditions, with a two-sided 95 % Student-t confidence
interval ``mean(d) +- t_{0.975, n-1} * sd(d) / sqrt(n)`` (None for ``n < 2``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from envs.runs.metrics import AS_LABELS

from .runner import REF_AIR, REF_CMP, Campaign

#: Per-run keys of the results file, in order (the brief's, then the rest of suite.md §3).
RUN_KEYS = (
    "seed",
    "passed",
    "criteria",
    "stopping_distance_m",
    "braking_time_s",
    "distance_m",
    "finished",
    "gm_pct",
    "gm_pct_axles",
    "as_pct",
    "lock_above_30_s",
    "lock_below_30_s",
    "lock_events",
    "lock_events_above_30",
    "lock_above_30_axles",
    "lock_time_s",
    "vent_slots",
    "wsp_cycles",
    "silent",
    "air_nl",
    "air_rel",
    "eta",
    "initial_adhesion",
    "initial_adhesion_limited",
    "slide_speed_max_kmh",
    "slide_speed_above_30_s",
    "t_rest_s",
    "noise_seed",
)
#: Scalar per-run metrics averaged over the repetitions (lists are reduced first, see :func:`_scalar`).
MEAN_KEYS = (
    "stopping_distance_m",
    "braking_time_s",
    "gm_pct",
    "lock_above_30_s",
    "lock_below_30_s",
    "lock_events",
    "lock_events_above_30",
    "vent_slots",
    "air_rel",
    "eta",
    "initial_adhesion",
    "slide_speed_max_kmh",
    "slide_speed_above_30_s",
)
#: Metrics of the paired comparison with MSG1.
PAIRED_KEYS = ("stopping_distance_m", "gm_pct", "air_rel", "eta")
CONFIDENCE = 0.95


def _scalar(m: dict, key: str):
    """Per-run scalar of ``key``: sums over axles for counts, max over axles for slide speeds."""
    v = m.get(key)
    if isinstance(v, list):
        vals = [a for a in v if a is not None]
        if not vals:
            return None
        return float(sum(vals)) if key == "vent_slots" else float(max(vals))
    return None if v is None else float(v)


def _r(x, nd: int = 4):
    if x is None:
        return None
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def mean_std(values) -> tuple[float | None, float | None]:
    """Mean and sample std (``ddof = 1``; 0 for one value) of the non-None ``values``; None when empty."""
    vals = np.array([v for v in values if v is not None], dtype=float)
    if vals.size == 0:
        return None, None
    return float(vals.mean()), float(vals.std(ddof=1)) if vals.size > 1 else 0.0


def paired_diff(x, y, confidence: float = CONFIDENCE) -> dict:
    """Mean of ``x_k - y_k`` over the pairs where both exist, with its Student-t confidence interval.

    >>> d = paired_diff([10.0, 12.0, 14.0], [9.0, 10.0, 11.0])
    >>> d["mean"], d["n"], [round(c, 3) for c in d["ci"]]
    (2.0, 3, [-0.484, 4.484])
    """
    from scipy import stats

    d = np.array([a - b for a, b in zip(x, y) if a is not None and b is not None], dtype=float)
    n = int(d.size)
    if n == 0:
        return {"mean": None, "ci": None, "n": 0}
    mean = float(d.mean())
    if n < 2:
        return {"mean": _r(mean), "ci": None, "n": n}
    half = float(stats.t.ppf(0.5 + confidence / 2.0, n - 1)) * float(d.std(ddof=1)) / math.sqrt(n)
    return {"mean": _r(mean), "ci": [_r(mean - half), _r(mean + half)], "n": n}


def _criteria_summary(test, runs: list[dict], ref_mean: float | None) -> dict:
    crit = test.criteria
    out = {}
    for name in crit.names():
        frac = float(np.mean([r["criteria"][name] for r in runs]))
        entry: dict = {"pass_fraction": _r(frac)}
        if name == "max_distance_m":
            entry["limit_m"] = crit.max_distance_m
        elif name == "max_ratio_to":
            entry.update(
                {
                    "test": crit.max_ratio_to[0],
                    "ratio": crit.max_ratio_to[1],
                    "limit_m": _r(None if ref_mean is None else crit.max_ratio_to[1] * ref_mean, 3),
                }
            )
        elif name == "no_lock_above_kmh":
            entry["speed_kmh"] = crit.no_lock_above_kmh
        out[name] = entry
    return out


def build_results(camp: Campaign, extra_timing: dict | None = None) -> dict:
    """The results dictionary of a campaign (see the module docstring; JSON types only)."""
    suite = camp.suite
    res: dict = {
        "suite": suite.name,
        "preset": suite.preset,
        "reps": camp.reps,
        "seed": camp.seed,
        "effects": sorted(camp.effects),
        "tests": list(camp.tests),
        "tests_added_as_reference": list(camp.added),
        "programme": {i: suite.test(i).to_dict() for i in camp.tests},
        "repetition": {
            "noise_std": suite.noise_std,
            "noise_corr_m": suite.noise_corr_m,
            "t_rest_rel": suite.t_rest_rel,
        },
        "references": {"air": "none", "eta": "oracle", "comparison": REF_CMP},
        "as_bands_pct": list(AS_LABELS),
        "controllers": {},
    }
    for n in camp.controllers:
        tests_out = {}
        for i in camp.tests:
            test = suite.test(i)
            runs = camp.runs[n][i]
            ref_mean = None
            if test.criteria.max_ratio_to is not None:
                ref_mean, _ = mean_std(
                    r["stopping_distance_m"] for r in camp.runs[REF_AIR][test.criteria.max_ratio_to[0]]
                )
            mean, std = {}, {}
            for key in MEAN_KEYS:
                mu, sd = mean_std(_scalar(r, key) for r in runs)
                mean[key], std[key] = _r(mu), _r(sd)
            as_mean = np.mean(np.array([r["as_pct"] for r in runs], dtype=float), axis=0)
            mean["as_pct"] = [[_r(a, 3) for a in row] for row in as_mean]
            passed = [r["passed"] for r in runs]
            tests_out[i] = {
                "passed": bool(all(passed)),
                "pass_fraction": _r(float(np.mean(passed))),
                "criteria": _criteria_summary(test, runs, ref_mean),
                "mean": mean,
                "std": std,
                "runs": [{k: r[k] for k in RUN_KEYS if k in r} for r in runs],
            }
        stop_ids = [i for i in camp.tests if suite.test(i).kind == "stop"]
        etas = [tests_out[i]["mean"]["eta"] for i in stop_ids if tests_out[i]["mean"]["eta"] is not None]
        airs = [tests_out[i]["mean"]["air_rel"] for i in camp.tests if tests_out[i]["mean"]["air_rel"] is not None]
        judged = [i for i in camp.tests if i not in camp.added]
        summary = {
            "tests_passed": sum(tests_out[i]["passed"] for i in judged),
            "tests_run": len(judged),
            "passed_all": bool(all(tests_out[i]["passed"] for i in judged)),
            "failed": [i for i in judged if not tests_out[i]["passed"]],
            "runs_passed_fraction": _r(float(np.mean([r["passed"] for i in judged for r in camp.runs[n][i]]))),
            "mean_eta": _r(float(np.mean(etas))) if etas else None,
            "mean_air_rel": _r(float(np.mean(airs))) if airs else None,
            "lock_events_above_30": int(sum(r["lock_events_above_30"] for i in judged for r in camp.runs[n][i])),
        }
        res["controllers"][n] = {
            "role": camp.roles[n],
            "params": camp.params.get(n),
            "tests": tests_out,
            "summary": summary,
        }
    comp: dict = {
        "baseline": REF_CMP,
        "confidence": CONFIDENCE,
        "method": "paired differences over repetitions, two-sided Student-t interval",
        "controllers": {},
    }
    for n in camp.controllers:
        if n == REF_CMP:
            continue
        comp["controllers"][n] = {
            i: {
                key: paired_diff(
                    [_scalar(r, key) for r in camp.runs[n][i]], [_scalar(r, key) for r in camp.runs[REF_CMP][i]]
                )
                for key in PAIRED_KEYS
            }
            for i in camp.tests
        }
    res["comparison"] = comp
    timing = dict(camp.timing)
    timing.update(extra_timing or {})
    res["timing"] = timing
    return res


def strip_timing(results: dict) -> dict:
    """A copy of ``results`` without its ``"timing"`` key (what must be reproducible)."""
    return {k: v for k, v in results.items() if k != "timing"}


def write_results(results: dict, path: str | Path) -> None:
    """Write ``results`` as indented JSON (NaN never appears: missing values are null)."""
    Path(path).write_text(json.dumps(results, indent=1, allow_nan=False) + "\n")


# --- report.md -------------------------------------------------------------------------------
def _fmt(x, nd: int = 1) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def _pm(mean, std, nd: int = 1) -> str:
    if mean is None:
        return "–"
    return f"{mean:.{nd}f} ± {std:.{nd}f}" if std else f"{mean:.{nd}f}"


_METRIC_FMT = {
    "stopping_distance_m": ("stopping distance [m]", 1),
    "gm_pct": ("GM [%]", 1),
    "air_rel": ("relative air [-]", 3),
    "eta": ("adhesion utilisation eta [-]", 3),
}


def write_report(results: dict, path: str | Path, figures: dict | None = None, command: str | None = None) -> None:
    """Write ``report.md``: pass/fail per controller, a side-by-side comparison, then the figures.

    ``figures`` maps ``"summary"`` and test ids to PNG paths relative to the report.
    """
    R = results
    names = list(R["controllers"])
    lines = [f"# WSP evaluation: suite `{R['suite']}` (preset `{R['preset']}`)", ""]
    lines += [
        f"- repetitions: {R['reps']} per test, campaign seed {R['seed']}; model effects: "
        f"{', '.join(R['effects']) or 'none (base model)'}",
        "- controllers: "
        + ", ".join(f"`{n}`" + (" (reference)" if R["controllers"][n]["role"] == "reference" else "") for n in names),
        "- repetition k of a test runs the same conditions for every controller (paired): smooth noise on "
        f"mu_min (relative std {R['repetition']['noise_std']:g}, correlation "
        f"{R['repetition']['noise_corr_m']:g} m), t_rest x (1 ± {R['repetition']['t_rest_rel']:g})",
        "- references: relative air = air / air of `none` on the same run; eta = s(`oracle`) / s on the same "
        "run; paired differences against `msg1`",
    ]
    if command:
        lines.append(f"- command: `{command}`")
    if R["tests_added_as_reference"]:
        lines.append(f"- run only as distance references: {', '.join(R['tests_added_as_reference'])}")
    t = R.get("timing", {})
    if t:
        lines.append(
            f"- simulated {t.get('env_steps', 0):,} env-steps (ECU cycles of one vehicle) in "
            f"{t.get('simulate_s', 0):.1f} s; whole campaign {t.get('wall_s', 0):.1f} s"
        )
    lines.append("")
    lines += [
        "## Summary",
        "",
        "| controller | tests passed | runs passed | mean eta (stop tests) | mean air rel | "
        "lock events > 30 km/h | failed |",
        "|---|---|---|---|---|---|---|",
    ]
    for n in names:
        s = R["controllers"][n]["summary"]
        lines.append(
            f"| `{n}` | {s['tests_passed']}/{s['tests_run']} | {_fmt(100 * s['runs_passed_fraction'], 0)} % "
            f"| {_fmt(s['mean_eta'], 3)} | {_fmt(s['mean_air_rel'], 3)} | {s['lock_events_above_30']} | "
            f"{', '.join(s['failed']) or '–'} |"
        )
    lines.append("")
    if figures and "summary" in figures:
        lines += [f"![stopping distance per test and controller]({figures['summary']})", ""]
    lines += [
        "## Pass/fail per controller",
        "",
        "A test passes when every repetition meets every criterion. Columns: mean ± std over the repetitions; "
        "lock time summed over the axles; vent slots summed over the axles; mu_0 the initial adhesion "
        "estimated from the axle decelerations before the first WSP intervention (HIL-WSP rig §3.4).",
        "",
    ]
    for n in names:
        C = R["controllers"][n]
        lines += [
            f"### `{n}`",
            "",
            "| test | run | criteria: runs meeting it | result | runs passed | s [m] | t [s] | GM [%] | "
            "lock > 30 km/h [axle-s] | vent slots | air rel | eta | mu_0 |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for i, T in C["tests"].items():
            p = R["programme"][i]
            run = f"{p['kind']} {p['mode']} {p['v0_kmh']:g} km/h {p['condition']} {p['gradient_permille']:+g} ‰"
            crit = []
            for cname, c in T["criteria"].items():
                lim = f" ({c['limit_m']:.0f} m)" if c.get("limit_m") is not None else ""
                crit.append(f"{cname}{lim}: {_fmt(100 * c['pass_fraction'], 0)} %")
            m, sd = T["mean"], T["std"]
            lines.append(
                f"| {i} | {run} | {p['note'] if not crit else '; '.join(crit)} | "
                f"{'**PASS**' if T['passed'] else '**FAIL**'} | {_fmt(100 * T['pass_fraction'], 0)} % | "
                f"{_pm(m['stopping_distance_m'], sd['stopping_distance_m'])} | "
                f"{_pm(m['braking_time_s'], sd['braking_time_s'])} | "
                f"{_pm(m['gm_pct'], sd['gm_pct'])} | {_pm(m['lock_above_30_s'], sd['lock_above_30_s'], 2)} | "
                f"{_fmt(m['vent_slots'], 0)} | {_pm(m['air_rel'], sd['air_rel'], 3)} | {_pm(m['eta'], sd['eta'], 3)} | "
                f"{_fmt(m['initial_adhesion'], 3)} |"
            )
        lines.append("")
    lines += [
        "## Side by side",
        "",
        "Mean ± sample std over the repetitions; the last columns give the paired difference to `msg1` "
        "(mean over the repetitions of the difference on the same conditions, and its 95 % Student-t "
        "confidence interval).",
        "",
    ]
    others = [n for n in names if n != REF_CMP]
    for key, (label, nd) in _METRIC_FMT.items():
        lines += [
            f"### {label}",
            "",
            "| test | "
            + " | ".join(f"`{n}`" for n in names)
            + " | "
            + " | ".join(f"`{n}` − `msg1` [95 % CI]" for n in others)
            + " |",
            "|---|" + "---|" * (len(names) + len(others)),
        ]
        for i in R["tests"]:
            cells = [
                _pm(R["controllers"][n]["tests"][i]["mean"][key], R["controllers"][n]["tests"][i]["std"][key], nd)
                for n in names
            ]
            for n in others:
                d = R["comparison"]["controllers"][n][i][key]
                if d["mean"] is None:
                    cells.append("–")
                elif d["ci"] is None:
                    cells.append(f"{d['mean']:+.{nd}f}")
                else:
                    cells.append(f"{d['mean']:+.{nd}f} [{d['ci'][0]:+.{nd}f}, {d['ci'][1]:+.{nd}f}]")
            lines.append(f"| {i} | " + " | ".join(cells) + " |")
        lines.append("")
    if figures:
        lines += [
            "## Figures",
            "",
            "One repetition per test (the first): vehicle speed, v_ref and axle speeds; cylinder pressures; "
            "commanded valve states per axle (F fill, H hold, V vent; the safety timer's forced fill not "
            "shown); AS(n) per axle.",
            "",
        ]
        for i in R["tests"]:
            if i in figures:
                lines += [f"### {i}", "", f"![{i}]({figures[i]})", ""]
    Path(path).write_text("\n".join(lines) + "\n")
