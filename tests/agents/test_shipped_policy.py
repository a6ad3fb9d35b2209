"""The shipped policies under policies/: they load from data, and their evaluation reproduces the committed figures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = (
    sorted(p for p in (ROOT / "policies").glob("*") if (p / "suite.json").is_file())
    if (ROOT / "policies").is_dir()
    else []
)
TESTS = ("T04", "EN5")  # a fast dry stop (silence) and the very-low stop (locks), every repetition


@pytest.mark.skipif(not SHIPPED, reason="no shipped policy under policies/")
@pytest.mark.parametrize("folder", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_policy_reproduces_its_committed_report(folder):
    """The same campaign on two tests gives the committed stopping distances, vent slots and air exactly."""
    from envs.suite.cli import resolve_controllers
    from envs.suite.policy import load_policy
    from envs.suite.programme import load_suite
    from envs.suite.runner import run_campaign

    ref = json.loads((folder / "suite.json").read_text())
    name, ctrl = load_policy(str(folder))
    camp = run_campaign(
        load_suite("coach"),
        *resolve_controllers({name: ctrl}),
        tests=list(TESTS),
        reps=ref["reps"],
        seed=ref["seed"],
        keep_reps=(),
    )
    for t in TESTS:
        runs = camp.runs[name][t]
        assert [r["stopping_distance_m"] for r in runs] == ref["tests"][t]["stopping_distance_m"], t
        assert [sum(r["vent_slots"]) for r in runs] == ref["tests"][t]["vent_slots"], t
        assert [r["air_rel"] for r in runs] == ref["tests"][t]["air_rel"], t
        assert all(r["passed"] for r in runs) == ref["tests"][t]["passed"]


@pytest.mark.skipif(not SHIPPED, reason="no shipped policy under policies/")
def test_shipped_policy_is_refused_when_its_env_record_does_not_match(tmp_path):
    """A copy of the shipped folder whose env.json names another history is refused, naming the file."""
    import shutil

    from envs.suite.policy import load_policy

    dst = tmp_path / "p"
    shutil.copytree(SHIPPED[0], dst)
    rec = json.loads((dst / "env.json").read_text())
    rec["history"] = 3
    rec["obs_size"] = 81
    (dst / "env.json").write_text(json.dumps(rec))
    with pytest.raises(ValueError, match="env.json|observ"):
        load_policy(str(dst))
