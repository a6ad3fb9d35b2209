"""The suite programme as data and the batched runner (suite.md §1-3)."""

import numpy as np
import pytest

from envs.suite.cli import resolve_controllers
from envs.suite.programme import available_suites, load_suite, suite_from_dict
from envs.suite.runner import run_campaign

COACH_IDS = [
    "T01",
    "T02",
    "T04",
    "T06",
    "T07",
    "T09",
    "T12",
    "T18",
    "EN5",
    "EN6",
    "R12",
    "EN12",
    "EN13",
    "P06",
    "SOAP",
    "SUD",
]


@pytest.fixture(scope="module")
def camp():
    """A small campaign: dry, low and drag tests, two repetitions, MSG1 and the references."""
    return run_campaign(
        load_suite("coach"), *resolve_controllers(["none", "msg1"]), tests=["T01", "T06", "T12"], reps=2, seed=5
    )


def test_coach_programme_is_the_spec_table():
    s = load_suite("coach")
    assert s.ids == COACH_IDS and s.reps == 10 and s.preset == "coach"
    assert (s.noise_std, s.noise_corr_m, s.t_rest_rel) == (0.05, 10.0, 0.2)
    t06, t07, t12, p06 = s.test("T06"), s.test("T07"), s.test("T12"), s.test("P06")
    assert (t06.v0_kmh, t06.condition, t06.criteria.max_distance_m, t06.criteria.no_lock_above_kmh) == (
        120.0,
        "low",
        700.0,
        30.0,
    )
    assert t07.criteria.max_ratio_to == ("T02", 1.5)
    assert s.test("EN12").criteria.max_ratio_to == ("R12", 1.5) and s.test("EN12").gradient_permille == -20.0
    assert (t12.kind, t12.drag_s, t12.criteria.never_locked) == ("drag", 20.0, True)
    assert (p06.mode, p06.criteria.max_distance_m) == ("P", 730.0)
    assert all(s.test(i).criteria.silent for i in ("T01", "T02", "T04", "T18", "R12"))


def test_emu_trailer_programme_loads_within_the_kernel_limits():
    assert {"coach", "emu_trailer"} <= set(available_suites())
    s = load_suite("emu_trailer")
    assert s.preset == "emu_trailer" and max(t.v0_kmh for t in s.tests) == 250.0


def test_bad_programmes_are_rejected():
    base = {
        "suite": "x",
        "preset": "coach",
        "tests": [
            {"id": "A", "kind": "stop", "mode": "R", "v0_kmh": 100, "condition": "dry", "criteria": {"silent": True}}
        ],
    }
    suite_from_dict(base)
    bad_crit = dict(base, tests=[dict(base["tests"][0], criteria={"max_speed": 3})])
    with pytest.raises(ValueError, match="unknown criteria"):
        suite_from_dict(bad_crit)
    bad_ref = dict(base, tests=[dict(base["tests"][0], criteria={"max_ratio_to": {"test": "Z", "ratio": 1.5}})])
    with pytest.raises(ValueError, match="unknown test 'Z'"):
        suite_from_dict(bad_ref)
    with pytest.raises(ValueError, match="condition"):
        suite_from_dict(dict(base, tests=[dict(base["tests"][0], condition="ice")]))
    with pytest.raises(ValueError, match="v0_kmh"):
        suite_from_dict(dict(base, tests=[dict(base["tests"][0], v0_kmh=300)]))
    with pytest.raises(ValueError, match="unknown suite"):
        load_suite("tram")


def test_selection_adds_the_distance_references():
    s = load_suite("coach")
    assert s.select(["T07", "T06"]) == (["T02", "T06", "T07"], ["T02"])
    with pytest.raises(ValueError, match="T99"):
        s.select(["T99"])


def test_repetitions_are_seeded_by_seed_test_and_k():
    s = load_suite("coach")
    t = s.test("T06")
    r0, c0 = s.repetition(t, 0, 0)
    assert (r0, c0) == s.repetition(t, 0, 0)
    seeds = {s.repetition(t, 0, k)[0].contamination().seed for k in range(10)}
    assert len(seeds) == 10
    assert s.repetition(s.test("EN13"), 0, 0)[0].contamination().seed != r0.contamination().seed
    assert s.repetition(t, 1, 0)[0].contamination().seed != r0.contamination().seed
    t_rest = [s.repetition(t, 0, k)[1].recovery.t_rest for k in range(20)]
    assert 0.8 * 3.0 <= min(t_rest) < max(t_rest) <= 1.2 * 3.0
    assert r0.contamination().noise_std == 0.05 and r0.contamination().noise_corr_m == 10.0


def test_the_env_perturbs_a_fixed_run_as_the_suite_perturbs_a_repetition():
    """One rule: the env's perturbed fixed conditions, given the repetition's generator, give the suite's run
    and model (contamination noise, t_rest, and the sensor noise seed where that effect is on)."""
    from envs.model.effect_params import SensorParams
    from envs.model.effects import NOMINAL
    from envs.rl.conditions import FixedConditions
    from envs.suite.programme import rep_rng

    s = load_suite("coach")
    for tid, effects in (("T06", NOMINAL), ("EN5", NOMINAL | {"sensor"})):
        t = s.test(tid)
        for k in range(3):
            env_run, env_cfg = FixedConditions(run=t.run_spec(), effects=effects, perturb=True).draw(rep_rng(0, tid, k))
            assert (env_run, env_cfg) == s.repetition(t, 0, k, effects)
        if "sensor" in effects:  # the sensor's noise is reseeded by the repetition, not left at its default
            assert env_cfg.params_of("sensor").seed != SensorParams().seed


def test_campaign_is_paired_across_controllers(camp):
    assert camp.controllers == ["none", "msg1", "oracle"] and camp.roles["oracle"] == "reference"
    for i in camp.tests:
        for k in range(2):
            cond = {(camp.runs[n][i][k]["t_rest_s"], camp.runs[n][i][k]["noise_seed"]) for n in camp.controllers}
            assert len(cond) == 1
    kept = sum(len(tr.t) - 1 for tr in camp.traces.values())  # repetition 0 of every run
    assert kept < camp.env_steps == camp.timing["env_steps"] < 2.5 * kept


def test_msg1_is_silent_on_dry_rail(camp):
    for r in camp.runs["msg1"]["T01"]:
        assert r["silent"] and r["criteria"] == {"silent": True} and r["passed"]
        assert r["vent_slots"] == [0, 0, 0, 0] and r["air_rel"] == 1.0


def test_no_wsp_fails_the_lock_criterion_of_t06(camp):
    for r in camp.runs["none"]["T06"]:
        assert r["lock_above_30_s"] > 0 and r["criteria"]["no_lock_above_kmh"] is False and not r["passed"]
        assert r["air_rel"] == 1.0  # the air reference itself
    assert all(r["criteria"]["no_lock_above_kmh"] for r in camp.runs["msg1"]["T06"])
    assert not any(r["criteria"]["never_locked"] for r in camp.runs["none"]["T12"])


def test_oracle_eta_is_one_by_construction(camp):
    for i in ("T01", "T06"):
        for r in camp.runs["oracle"][i]:
            assert r["eta"] == 1.0
    for r in camp.runs["msg1"]["T06"]:
        assert r["eta"] is not None and 0.3 < r["eta"] < 1.5
    assert all(r["eta"] is None and r["stopping_distance_m"] is None for r in camp.runs["msg1"]["T12"])


def test_results_do_not_depend_on_the_rest_of_the_batch(camp):
    small = run_campaign(load_suite("coach"), *resolve_controllers(["msg1"]), tests=["T06"], reps=1, seed=5)
    a, b = small.runs["msg1"]["T06"][0], camp.runs["msg1"]["T06"][0]
    assert a == b
    assert np.array_equal(small.traces[("msg1", "T06", 0)].v, camp.traces[("msg1", "T06", 0)].v)


def test_a_controller_with_bad_levels_is_named():
    from envs.model.ecu import Controller

    class Floats(Controller):
        def act(self, obs):
            return np.full((obs.n, obs.n_axles), 2.5)

    with pytest.raises(ValueError, match="controller 'floats' returned levels of dtype float64"):
        run_campaign(load_suite("coach"), *resolve_controllers({"floats": Floats()}), tests=["EN6"], reps=1)


def test_ratio_limit_is_the_no_wsp_dry_reference():
    from envs.suite.report import build_results

    camp = run_campaign(load_suite("coach"), *resolve_controllers(["msg1"]), tests=["T07"], reps=1)
    assert camp.tests == ["T02", "T07"] and camp.added == ["T02"]
    res = build_results(camp)
    s_dry = camp.runs["none"]["T02"][0]["stopping_distance_m"]
    for n in camp.controllers:
        c = res["controllers"][n]["tests"]["T07"]["criteria"]["max_ratio_to"]
        assert c["limit_m"] == pytest.approx(1.5 * s_dry, abs=1e-3)
        r = camp.runs[n]["T07"][0]
        assert r["criteria"]["max_ratio_to"] == (r["stopping_distance_m"] <= 1.5 * s_dry)
    assert res["controllers"]["msg1"]["summary"]["tests_run"] == 1  # T02 ran only as the reference


def test_runner_takes_controllers_not_names():
    """Only the command line turns names into controllers; the runner refuses names and a campaign
    without its references, each with a line that says where names are resolved."""
    from baselines.msg1 import Msg1

    suite = load_suite("coach")
    with pytest.raises(ValueError, match="resolve_controllers"):
        run_campaign(suite, ["msg1"], tests=["EN6"], reps=1)
    with pytest.raises(ValueError, match=r"the references \['none', 'oracle'\] are missing"):
        run_campaign(suite, {"msg1": Msg1}, tests=["EN6"], reps=1)
    ctrls, roles = resolve_controllers(["msg1"])
    assert roles == {"msg1": "requested", "none": "reference", "oracle": "reference"}
    with pytest.raises(ValueError, match="unknown controller 'abs'"):
        resolve_controllers(["abs"])
