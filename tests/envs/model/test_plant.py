"""Whole brakings: energy balance, convergence in dt, robustness, reproducibility, batching, CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from envs.model.params import ModelConfig, TimeParams, VehicleParams, preset
from envs.model.plant import Plant, RunSpec
from envs.model.rail import Contamination, condition
from envs.model.run import run_plant, simulate


def random_levels(seed, p_change=0.3):
    """A level source that changes each axle's level at random (seeded)."""
    rng = np.random.default_rng(seed)
    state = {}

    def levels(plant, cycle):
        if cycle == 0:
            state["lv"] = np.full((plant.n, plant.n_axles), 3, dtype=np.int64)
        ch = rng.random(state["lv"].shape) < p_change
        state["lv"] = np.where(ch, rng.integers(-3, 4, state["lv"].shape), state["lv"])
        return state["lv"]

    return levels


def balance(tr):
    """Kinetic energy lost / (brake + slip + resistance + gradient work) - 1."""
    work = tr.brake_energy_j.sum() + tr.slide_energy_j.sum() + tr.resistance_energy_j + tr.gradient_energy_j
    return (tr.energy0_j - tr.energy1_j) / work - 1.0


@pytest.mark.parametrize("cond,grad", [("dry", 0.0), ("low", 0.0), ("very_low", -20.0), ("soap_patch", 20.0)])
def test_energy_balance_over_a_whole_stop(cond, grad):
    run = RunSpec(v0_kmh=140.0, condition=cond, gradient_permille=grad)
    nowsp = simulate(run)[0]
    wsp = run_plant(Plant.build([run]), random_levels(7))[0]
    for tr in (nowsp, wsp):
        assert tr.finished
        assert abs(balance(tr)) < 5e-3
    assert nowsp.slide_energy_j.sum() > 0 and wsp.brake_energy_j.sum() > 0


@pytest.mark.parametrize("cond", ["dry", "low"])
def test_halving_dt_changes_the_stopping_distance_by_less_than_0_1_percent(cond):
    runs = RunSpec(v0_kmh=120.0, condition=cond)
    coarse = simulate(runs)[0]
    fine = simulate(runs, ModelConfig(time=TimeParams(dt=5e-4)))[0]
    assert abs(fine.stopping_distance_m / coarse.stopping_distance_m - 1) < 1e-3
    for tr in (coarse, fine):
        # no oscillation down to standstill: no wheel faster than the vehicle by more
        # than creep, and over the last 5 s each wheel's speed turns at most twice
        # (a locked wheel may recover once at low speed, where friction rises)
        assert np.all(tr.wheel_speed <= tr.v[:, None] + 0.05)
        d = np.sign(np.round(np.diff(tr.wheel_speed[-50:], axis=0), 9))
        d = [row[row != 0] for row in d.T]
        assert all(np.count_nonzero(np.diff(row)) <= 2 for row in d)


def test_plausibility_dry_and_locked_stops():
    dry, locked = simulate([RunSpec(v0_kmh=120, condition="dry"), RunSpec(v0_kmh=120, condition="low")])
    # suite.md §2: a UIC coach in R from 120 km/h on dry rail stops in 440-490 m
    assert 440.0 <= dry.stopping_distance_m <= 490.0
    # locked wheels on `low` burn through the contaminant: about 690 m (independent implementation)
    assert 600.0 <= locked.stopping_distance_m <= 800.0


finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    m=st.floats(20_000, 90_000),
    mu_p=st.floats(0.2, 0.5),
    r=st.floats(0.38, 0.5),
    J=st.floats(60, 250),
    mu_min=st.floats(0.005, 0.35),
    mu_gap=st.floats(0.0, 0.3),
    noise=st.floats(0.0, 0.3),
    v0=st.floats(5.0, 240.0),
    grad=st.floats(-50.0, 50.0),
    seg=st.booleans(),
    drag=st.booleans(),
    t_rest=st.floats(0.5, 10.0),
    seed=st.integers(0, 2**31),
    mode=st.sampled_from(["R", "P"]),
)
def test_no_nan_or_inf_under_random_levels_and_parameters(
    m, mu_p, r, J, mu_min, mu_gap, noise, v0, grad, seg, drag, t_rest, seed, mode
):
    veh = replace(VehicleParams(), m=m, mu_p=mu_p, r=r, J=J)
    cfg = ModelConfig(vehicle=veh, recovery=replace(ModelConfig().recovery, t_rest=t_rest))
    cond = Contamination(
        mu_min=mu_min,
        mu_max=min(1.0, mu_min + mu_gap),
        noise_std=noise,
        seed=seed,
        segments=((30.0, 60.0, 0.01),) if seg else (),
    )
    run = RunSpec(
        v0_kmh=v0, mode=mode, gradient_permille=grad, condition=cond, kind="drag" if drag else "stop", drag_s=5.0
    )
    plant = Plant.build([run], cfg)
    tr = run_plant(plant, random_levels(seed, 0.5), max_time_s=30.0)[0]
    for name in ("v", "x", "v_ref", "v_meas", "wheel_speed", "pressure", "slide", "mu"):
        assert np.isfinite(getattr(tr, name)).all(), name
    for arr in (plant.SA, plant.SV, plant.OA, plant.OV, plant.RE):
        assert np.isfinite(arr).all()
    assert (tr.wheel_speed >= 0).all() and (tr.v >= 0).all()
    assert (tr.pressure >= 0).all() and (tr.pressure <= veh.p_max(mode) * (1 + 1e-12)).all()


RUNS = [
    RunSpec(v0_kmh=120, condition="low"),
    RunSpec(v0_kmh=160, condition=condition("sudden").with_noise(0.05, 10.0, 4)),
    RunSpec(v0_kmh=100, condition="low", kind="drag", drag_s=6.0),
    RunSpec(v0_kmh=50, condition="very_low", gradient_permille=-30.0, mode="P"),
    RunSpec(v0_kmh=176, condition=condition("soap_patch").with_noise(0.05, 10.0, 9)),
]


def traces_equal(a, b):
    for name in (
        "t",
        "v",
        "x",
        "v_ref",
        "v_meas",
        "wheel_speed",
        "pressure",
        "slide",
        "mu",
        "air_nl",
        "slide_energy_j",
        "lock_time_30_s",
        "vent_slots",
        "ts_wheel",
        "ts_pressure",
    ):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.stopping_distance_m == b.stopping_distance_m and a.braking_time_s == b.braking_time_s


def test_same_seed_bit_identical_and_batch_equals_single_runs():
    lv = random_levels(11)
    batch_plant = Plant.build(RUNS, trace=True)
    seq = []

    def recorded(plant, cycle):  # the same level sequence for batch and singles
        out = lv(plant, cycle)
        seq.append(out.copy())
        return out

    batch = run_plant(batch_plant, recorded)
    again = run_plant(Plant.build(RUNS, trace=True), lambda p, c: seq[c])
    for a, b in zip(batch, again):
        traces_equal(a, b)
    for k, run in enumerate(RUNS):
        single = run_plant(Plant.build([run], trace=True), lambda p, c: seq[c][k : k + 1])[0]
        traces_equal(batch[k], single)


def test_a_large_parallel_batch_equals_the_serial_path():
    runs = [replace(RUNS[k % len(RUNS)], v0_kmh=60.0 + k) for k in range(130)]  # > SERIAL_MAX: threads
    big = simulate(runs, max_time_s=8.0)
    for k in (0, 63, 64, 129):
        traces_equal(big[k], simulate([runs[k]], max_time_s=8.0)[0])


def test_a_masked_reset_puts_its_rows_at_onset_and_leaves_the_others_alone():
    # rows at the start, inside and at the end of a batch of more than SERIAL_MAX: each reset row's state is
    # that of a fresh plant of its run, bit for bit, and every other row keeps its state
    runs = [replace(RUNS[k % len(RUNS)], v0_kmh=60.0 + k) for k in range(130)]
    plant = Plant.build(runs)
    plant.reset()
    lv = np.full((plant.n, plant.n_axles), 2, dtype=np.int64)
    for _ in range(15):
        plant.step(lv)
    mask = np.zeros(plant.n, dtype=np.bool_)
    mask[[0, 1, 64, 77, 129]] = True
    arrays = ("SV", "SA", "OA", "OV", "RE", "RT", "RC", "RM")
    before = {a: getattr(plant, a).copy() for a in arrays}
    plant.reset(mask)
    fresh = Plant.build([runs[k] for k in np.flatnonzero(mask)])
    fresh.reset()
    for a in arrays:
        now, then, onset = getattr(plant, a), before[a], getattr(fresh, a)
        axis = 1 if a in ("SA", "OA") else 0  # SA and OA are (field, vehicle, axle)
        np.testing.assert_array_equal(np.compress(~mask, now, axis), np.compress(~mask, then, axis), err_msg=a)
        np.testing.assert_array_equal(np.compress(mask, now, axis), onset, err_msg=a)
    assert not np.array_equal(np.compress(mask, before["SV"], 0), fresh.SV)  # the reset rows had moved


def test_bad_input_is_refused_with_a_clear_message():
    plant = Plant.build([RunSpec()])
    plant.reset()
    with pytest.raises(ValueError, match="shape"):
        plant.step(np.zeros((1, 3), dtype=np.int64))
    with pytest.raises(ValueError, match="dtype"):
        plant.step(np.zeros((1, 4)))
    state = plant.SV.copy(), plant.SA.copy()
    with pytest.raises(ValueError, match=r"levels\[0, 2\] = -4: levels must lie in -3..3"):
        plant.step(np.array([[3, 0, -4, 3]]))
    np.testing.assert_array_equal(plant.SV, state[0])  # refused before anything moved
    np.testing.assert_array_equal(plant.SA, state[1])
    with pytest.raises(ValueError, match="unknown adhesion condition 'wet'"):
        Plant.build([RunSpec(condition="wet")])
    with pytest.raises(ValueError, match="unknown vehicle preset"):
        preset("tram")
    with pytest.raises(ValueError, match="v0_kmh"):
        Plant.build([RunSpec(v0_kmh=300)])
    with pytest.raises(ValueError, match="gradient"):
        Plant.build([RunSpec(gradient_permille=60)])
    with pytest.raises(ValueError, match="mu_min"):
        Plant.build([RunSpec(condition=Contamination(mu_min=float("nan")))])
    with pytest.raises(ValueError, match="unknown vehicle parameter"):
        VehicleParams().with_overrides({"mass": 1})
    with pytest.raises(ValueError, match="T_s"):
        TimeParams(T_s=0.0105).steps()


def test_emu_trailer_preset_brakes_plausibly():
    cfg = ModelConfig(vehicle=preset("emu_trailer"))
    dry, low = simulate([RunSpec(v0_kmh=200, condition="dry"), RunSpec(v0_kmh=200, condition="low")], cfg)
    assert (dry.lock_time_30_s == 0).all() and (dry.vent_slots == 0).all()
    assert 900 < dry.stopping_distance_m < 2000 and low.stopping_distance_m > dry.stopping_distance_m


def test_simulate_cli_prints_the_metrics():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "envs.runs.simulate",
            "--preset",
            "coach",
            "--v0",
            "120",
            "--mode",
            "R",
            "--condition",
            "dry",
            "--json",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    res = json.loads(out.stdout)
    assert 440 < res["stopping_distance_m"] < 490
    assert res["lock_time_above_30_s"] == [0.0] * 4 and res["air_rel"] == 1.0
    bad = subprocess.run(
        [sys.executable, "-m", "envs.runs.simulate", "--condition", "wet"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "wet" in bad.stderr
