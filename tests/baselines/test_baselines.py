"""The baselines together: registry, silence on dry rail, no lock on low, batching, rollout, CLI, tuning helpers."""

from __future__ import annotations

import contextlib
import io
import json
import time
from functools import lru_cache

import numpy as np
import pytest

from baselines.msg1 import Msg1, Msg1Params
from baselines.registry import CONTROLLERS, PARAMS, load_params, load_tuned, make
from baselines.score import block_scores, rollout, score
from envs.model.ecu import EcuObs, NoWsp
from envs.model.plant import Plant, RunSpec
from envs.model.run import simulate

NAMES = ("none", "msg1", "fuzzy", "oracle")
RUNS = [RunSpec(v0_kmh=120, condition="dry"), RunSpec(v0_kmh=120, condition="low")]


@lru_cache(maxsize=None)
def traces(name: str):
    """Dry and low brakings from 120 km/h of a tuned baseline (one batch)."""
    return simulate(RUNS, controller=make(name))


def test_registry_names_and_factories():
    """Every name builds a fresh controller of that name; the tuned constants load."""
    assert sorted(CONTROLLERS) == sorted(NAMES)
    for name in NAMES:
        a, b = CONTROLLERS[name](), CONTROLLERS[name]()
        assert a.name == name and a is not b
    for name in PARAMS:
        load_params(name)
    data = load_tuned()
    if data:  # tuned.json records the set, the score and every controller's constants
        assert data["tuning_set"]["source"].startswith("baselines.tune.tuning_set")
        assert data["tuning_set"]["n_hard"] > 0 and data["tuning_set"]["n_dry"] > 0
        assert set(data["controllers"]) == set(PARAMS)
        for name, entry in data["controllers"].items():
            assert entry["tuning_score"]["score"] <= entry["initial_score"]["score"]
            assert load_params(name) == PARAMS[name](**entry["params"])


@pytest.mark.parametrize("name", ["msg1", "fuzzy", "oracle"])
def test_silent_on_dry_rail(name):
    """No vent slot on a dry stop from 120 km/h, and the same stop as no WSP."""
    tr = traces(name)[0]
    ref = traces("none")[0]
    assert tr.vent_slots.sum() == 0
    assert tr.stopping_distance_m == pytest.approx(ref.stopping_distance_m, rel=1e-3)


@pytest.mark.parametrize("name", ["msg1", "fuzzy", "oracle"])
def test_no_lock_above_30_on_low(name):
    """On ``low`` from 120 km/h no axle locks above 30 km/h, where no WSP locks them all."""
    assert (traces("none")[1].lock_time_30_s > 1.0).all()
    tr = traces(name)[1]
    assert tr.lock_time_30_s.max() == 0.0
    assert tr.finished


def test_rollout_matches_simulate():
    """The lean rollout's totals equal the recorded braking's."""
    runs = [RunSpec(v0_kmh=80, condition="low"), RunSpec(v0_kmh=60, condition="dry")]
    tr = simulate(runs, controller=make("msg1"))
    tot = rollout(Plant.build(runs), make("msg1"))
    for k in range(2):
        assert tot.stop_m[k] == pytest.approx(tr[k].stopping_distance_m, rel=1e-12)
        assert tot.air_nl[k] == pytest.approx(tr[k].air_nl.sum(), rel=1e-9)
        np.testing.assert_allclose(tot.lock30_s[k], tr[k].lock_time_30_s)
        np.testing.assert_allclose(tot.vent_slots[k], tr[k].vent_slots)


def test_per_row_constants_equal_separate_runs():
    """One plant with two parameter sets (per-row arrays) gives each set's separate result."""
    run = RunSpec(v0_kmh=100, condition="low")
    pa, pb = Msg1Params(), Msg1Params(c1=3.0, q1=0.06, a1=-1.5)
    both = Msg1Params(**{k: np.array([getattr(pa, k), getattr(pb, k)]) for k in pa.__dataclass_fields__})
    tot = rollout(Plant.build([run, run]), Msg1(both))
    for j, p in enumerate((pa, pb)):
        one = rollout(Plant.build([run]), Msg1(p))
        assert tot.stop_m[j] == one.stop_m[0]
        np.testing.assert_array_equal(tot.vent_slots[j], one.vent_slots[0])
    assert tot.stop_m[0] != tot.stop_m[1]


def test_score_prefers_wsp_on_low_and_blocks_split():
    """The score ranks no WSP (locks) far behind MSG1 on ``low``; block scores equal the single scores."""
    runs = [RunSpec(v0_kmh=80, condition="low")]
    ref = rollout(Plant.build(runs), NoWsp())
    s_none = score(ref, ref)
    s_msg1 = score(rollout(Plant.build(runs), make("msg1")), ref)
    assert s_none["distance"] == pytest.approx(1.0) and s_none["lock"] > 10
    assert s_msg1["score"] < s_none["score"] and s_msg1["lock"] == 0.0
    two = rollout(Plant.build(runs * 2), make("msg1"))
    for b in block_scores(two, ref, 2):
        assert b["score"] == pytest.approx(s_msg1["score"])


def test_tune_encode_decode_round_trip():
    """Search vectors map back onto the same constants (inside the box)."""
    from baselines.tune import CLASSES, SPACES, decode, encode

    for name in SPACES:
        p = CLASSES[name][1]()
        if name == "oracle":
            p = CLASSES[name][1](c_E=1.0)
        if name == "fuzzy":  # its defaults switch the lost-reference slope off (0), outside the searched box
            p = CLASSES[name][1](a_lost=0.5, r_ref=0.3)
        z = encode(name, p)
        assert ((z >= 0) & (z <= 1)).all()
        back = decode(name, z[None, :])
        for k, v in back.items():
            assert float(v[0]) == pytest.approx(float(getattr(p, k)), rel=1e-9), (name, k)


def test_tune_evaluator_scores_each_candidate_like_a_single_run():
    """A population in one plant scores each candidate as evaluating it alone does."""
    from baselines.fuzzy import FuzzyParams
    from baselines.tune import Evaluator, decode, encode, evaluate_params
    from envs.model.params import ModelConfig

    runs = [RunSpec(v0_kmh=60, condition="low"), RunSpec(v0_kmh=50, condition="dry")]
    cfgs = [ModelConfig()] * 2
    ev = Evaluator("fuzzy", runs, cfgs, popsize=2)
    vals = decode("fuzzy", np.stack([encode("fuzzy", FuzzyParams()), encode("fuzzy", FuzzyParams(e_scale=3.0))]))
    got = ev.scores(vals)
    for j in range(2):
        alone = evaluate_params("fuzzy", FuzzyParams(**{k: float(v[j]) for k, v in vals.items()}), runs, cfgs)
        assert got[j]["score"] == pytest.approx(alone["score"], rel=1e-12)


def test_cli_runs_one_braking_per_controller():
    """``python -m envs.runs.simulate --controller NAME --json`` works for every baseline."""
    from envs.runs.simulate import main

    for name in NAMES:
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = main(["--v0", "60", "--condition", "low", "--controller", name, "--json"])
        assert rc == 0
        out = json.loads(buf.getvalue())
        assert out["controller"] == name and out["finished"]


@pytest.mark.parametrize("name", ["msg1", "fuzzy"])
def test_controller_is_cheap_next_to_the_plant(name):
    """Acting on 512 vehicles costs less than stepping them one ECU cycle."""
    plant = Plant.build([RunSpec(v0_kmh=120, condition="low")] * 512)
    plant.reset()
    ctrl = make(name)
    ctrl.reset(plant.n, plant.n_axles)
    lv = ctrl.act(EcuObs.from_plant(plant))
    plant.step(lv)
    t_act = t_step = 0.0
    for _ in range(10):
        t0 = time.perf_counter()
        lv = ctrl.act(EcuObs.from_plant(plant))
        t1 = time.perf_counter()
        plant.step(lv)
        t_act, t_step = t_act + t1 - t0, t_step + time.perf_counter() - t1
    assert t_act < t_step


@lru_cache(maxsize=None)
def _random_set(kind: str):
    """Eight randomised runs the tuning never saw (seed 7): plain dry rail, or very low adhesion at speed."""
    from baselines.tune import DRY_RANGES, HARD_RANGES
    from envs.rl.conditions import draw_runs

    pairs = draw_runs(7, 8, "coach", DRY_RANGES if kind == "dry" else HARD_RANGES)
    return [r for r, _ in pairs], [c for _, c in pairs]


@pytest.mark.parametrize("name", ["msg1", "fuzzy", "oracle"])
def test_tuned_baseline_is_silent_on_random_dry_runs(name):
    """On randomised dry runs (speeds, gradients, both modes) a tuned baseline never holds or vents."""
    from baselines.score import is_dry_run

    runs, cfgs = _random_set("dry")
    assert all(is_dry_run(r) for r in runs)
    tot = rollout(Plant.build(runs, cfgs), make(name))
    assert tot.finished.all()
    assert tot.vent_slots.sum() == 0 and tot.wsp_cycles.sum() == 0


@pytest.mark.parametrize("name", ["msg1", "fuzzy", "oracle"])
def test_tuned_baseline_never_locks_above_30_on_random_very_low_runs(name):
    """On randomised very-low-adhesion stops (mu_min 0.02-0.05, patches, steps) no axle locks above 30 km/h."""
    runs, cfgs = _random_set("very_low")
    ref = rollout(Plant.build(runs, cfgs), NoWsp())
    assert (ref.lock30_s.sum(axis=1) > 1.0).all()  # unprotected, these runs lock
    tot = rollout(Plant.build(runs, cfgs), make(name))
    assert tot.finished.all()
    assert tot.lock30_s.max() == 0.0, tot.lock30_s.sum(axis=1)


def test_score_counts_a_broken_criterion_as_a_violation():
    """A dry run with one held cycle, or a lock above 30 km/h, is a violation; plain braking on dry is not."""
    from baselines.score import W_VIOLATION, score_parts
    from envs.model.ecu import Controller

    class HoldOnce(Controller):
        def act(self, obs):
            lv = np.full((obs.n, obs.n_axles), 3, dtype=np.int64)
            lv[:, 0] = np.where(np.abs(obs.t - 1.0) < 1e-9, 0, 3)
            return lv

    runs = [RunSpec(v0_kmh=60, condition="dry"), RunSpec(v0_kmh=80, condition="low")]
    ref = rollout(Plant.build(runs), NoWsp())
    assert score_parts(ref, ref)["violation"].tolist() == [0.0, 1.0]  # no WSP locks on low
    dry_ref = rollout(Plant.build(runs[:1]), NoWsp())
    held = rollout(Plant.build(runs[:1]), HoldOnce())
    assert held.wsp_cycles.sum() == 1 and held.vent_slots.sum() == 0
    assert score_parts(held, dry_ref)["violation"].tolist() == [1.0]
    assert score(held, dry_ref)["violation"] == pytest.approx(W_VIOLATION)
