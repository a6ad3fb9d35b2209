"""The suite scorecard: figures recomputed by hand from a small synthetic results.json."""

from __future__ import annotations

import json

import numpy as np
import pytest

from envs.suite.scorecard import main, scorecard


def _run(seed, s, passed=True, silent=True, lock_ev=0, slide=(0.0, 0.0), air=2.0):
    return {
        "seed": seed,
        "stopping_distance_m": s,
        "passed": passed,
        "criteria": {"silent": silent},
        "lock_events_above_30": lock_ev,
        "lock_above_30_s": 1.5 * lock_ev,
        "slide_speed_above_30_s": list(slide),
        "air_rel": air,
    }


def _results():
    def test(runs, silent_crit=False):
        return {
            "passed": all(r["passed"] for r in runs),
            "criteria": {"silent": {}} if silent_crit else {},
            "runs": runs,
        }

    msg1 = {
        "tests": {
            "T01": test([_run(0, 450.0), _run(1, 450.0)], True),
            "T06": test([_run(0, 600.0, air=6.0), _run(1, 650.0, lock_ev=1, passed=False, air=7.0)]),
            "EN5": test([_run(0, 1000.0, slide=(2.0, 1.0)), _run(1, 900.0)]),
        }
    }
    pol = {
        "tests": {
            "T01": test([_run(0, 450.0), _run(1, 450.0, silent=False, passed=False)], True),
            "T06": test([_run(0, 540.0, air=3.0), _run(1, 585.0, air=3.0)]),
            "EN5": test([_run(0, 950.0), _run(1, 900.0, slide=(0.5, 0.0))]),
        }
    }
    return {"seed": 0, "reps": 2, "effects": ["adhesion_recovery"], "controllers": {"msg1": msg1, "policy": pol}}


def test_scorecard_figures_equal_a_hand_computation():
    """Paired ratios, silent dry tests, locks, slide time and air as computed by hand."""
    card = scorecard(_results())
    p, m = card["policy"], card["msg1"]
    ratios = [540 / 600, 585 / 650, 950 / 1000, 900 / 900]
    assert p["ratio"] == pytest.approx(np.mean(ratios)) and m["ratio"] == pytest.approx(1.0)
    assert p["ratio_ci"][0] < p["ratio"] < p["ratio_ci"][1]
    assert (p["silent_dry"], p["dry_tests"], m["silent_dry"]) == (0, 1, 1)
    assert (p["tests_passed"], m["tests_passed"]) == (2, 2) and p["failed"] == ["T01"] and m["failed"] == ["T06"]
    assert m["lock_events_above_30"] == 1 and m["lock_above_30_s"] == pytest.approx(1.5)
    assert m["slide_above_30_s"] == pytest.approx(3.0 / 4) and p["slide_above_30_s"] == pytest.approx(0.5 / 4)
    assert p["air_rel_low"] == pytest.approx(np.mean([3.0, 3.0, 2.0, 2.0]))
    assert p["s_low_m"] == pytest.approx(np.mean([540, 585, 950, 900]))


def test_scorecard_refuses_unpaired_repetitions_and_bad_files(tmp_path, capsys):
    """Repetitions that are not the same runs are refused; a file that is no results.json exits 2 naming it."""
    r = _results()
    r["controllers"]["policy"]["tests"]["T06"]["runs"][0]["seed"] = 7
    with pytest.raises(ValueError, match="repetition seeds differ"):
        scorecard(r)
    bad = tmp_path / "x.json"
    bad.write_text(json.dumps({"nothing": 1}))
    assert main([str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err
    good = tmp_path / "r.json"
    good.write_text(json.dumps(_results()))
    assert main([str(good)]) == 0 and "`policy`" in capsys.readouterr().out
