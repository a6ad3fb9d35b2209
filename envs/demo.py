"""Demonstration brakings: the coach from 120 km/h in R on the suite's conditions, no WSP."""

from __future__ import annotations

import json

from .plant import RunSpec
from .simulate import simulate, summary

DEMO_CONDITIONS = ("dry", "low", "very_low")


def main() -> int:
    """Run the demo brakings in one batch and print one JSON line of metrics each."""
    runs = [RunSpec(v0_kmh=120.0, mode="R", condition=c) for c in DEMO_CONDITIONS]
    traces = simulate(runs)
    for cond, tr in zip(DEMO_CONDITIONS, traces):
        print(json.dumps({"preset": "coach", "v0_kmh": 120.0, "mode": "R", "condition": cond,
                          "controller": "none", **summary(tr)}))
    return 0
