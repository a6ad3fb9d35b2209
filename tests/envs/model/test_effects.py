"""The switchable effects of model.md §9, each against an analytic or independent check."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from envs.model import kernel
from envs.model.effect_params import PARAMS, draw_effect_params, effect_params, load_effect_params, to_dict
from envs.model.effects import EFFECTS, NOMINAL
from envs.model.layout import SA_Q
from envs.model.params import G_ACC, KMH, ModelConfig, VehicleParams
from envs.model.plant import Plant, RunSpec
from envs.model.rail import Contamination
from envs.model.run import run_plant, simulate
from tests.envs.model.test_plant import random_levels, traces_equal

VEH = VehicleParams()


def cfg_with(*effects, base=NOMINAL, **params):
    """Nominal model plus ``effects``, with parameter overrides ``name={field: value}``."""
    cfg = ModelConfig(effects=frozenset(base) | set(effects))
    return cfg.with_effect_params({k: effect_params(k, v) for k, v in params.items()})


def test_every_effect_off_is_bit_identical_to_the_base_model():
    odd = draw_effect_params(np.random.default_rng(5), PARAMS)  # parameters set, effects off
    runs = [RunSpec(v0_kmh=120, condition="low"), RunSpec(v0_kmh=80, condition="dry", gradient_permille=-20)]
    for effects in (frozenset(), NOMINAL):
        plain = ModelConfig(effects=effects)
        loaded = replace(plain, effect_params={k: v for k, v in odd.items() if k != "adhesion_recovery"})
        a = run_plant(Plant.build(runs, plain, trace=True), random_levels(3))
        b = run_plant(Plant.build(runs, loaded, trace=True), random_levels(3))
        for x, y in zip(a, b):
            traces_equal(x, y)


def test_a_block_mixing_effects_gives_each_vehicle_its_own_run():
    """The kernel leaves effect work out of blocks where no vehicle has it; mixed blocks must not leak.

    One batch (one block) with the base model, every effect and single effects
    side by side, against each run alone (a block of one, where only its own
    effects run), bit for bit.
    """
    run = RunSpec(v0_kmh=140, condition="low")
    cfgs = [
        ModelConfig(effects=frozenset()),
        ModelConfig(effects=EFFECTS),
        cfg_with(),
        cfg_with("pad_friction"),
        cfg_with("pneumatic_lag"),
        cfg_with("sensor", "load_transfer"),
    ]
    seq = []
    lv = random_levels(21)
    batch = run_plant(
        Plant.build([run] * len(cfgs), cfgs, trace=True),
        lambda p, c: seq[c] if c < len(seq) else seq.append(lv(p, c).copy()) or seq[c],
    )
    for k, cfg in enumerate(cfgs):
        alone = run_plant(Plant.build([run], cfg, trace=True), lambda p, c: seq[c][k : k + 1])[0]
        traces_equal(batch[k], alone)


# --- load transfer (HIL-WSP rig eq. 1) -------------------------------------------------------


def test_axle_loads_match_seed_004_eq_1_by_hand():
    # m_c 36 t, m_b 3.2 t, m_w 1.4 t, h_gc 1.8, h_gb 0.6, h_b 0.8, h_t 1.06, i = 19 m, p = 2.5 m,
    # braking at 1.2 m/s^2 with 14 kN per front and 13 kN per rear wheelset, no coupler force.
    g, vdot, Ta, Tp = G_ACC, -1.2, -14e3, -13e3
    N_a = 36e3 * g / 2 - (36e3 * vdot * (1.8 - 0.8)) / 19.0  # = 176 519.7 + 2 273.7
    N_p = 36e3 * g / 2 + (36e3 * vdot * (1.8 - 0.8)) / 19.0
    assert N_a == pytest.approx(178_793.4, abs=0.1) and N_p == pytest.approx(174_246.0, abs=0.1)
    dfront = (3.2e3 * vdot * (0.6 - 0.8) + 2 * Ta * 0.8) / 2.5  # = (768 - 22 400) / 2.5
    dback = (3.2e3 * vdot * (0.6 - 0.8) + 2 * Tp * 0.8) / 2.5
    hand = [
        (3.2e3 * g + N_a) / 2 - dfront + 1.4e3 * g,
        (3.2e3 * g + N_a) / 2 + dfront + 1.4e3 * g,
        (3.2e3 * g + N_p) / 2 - dback + 1.4e3 * g,
        (3.2e3 * g + N_p) / 2 + dback + 1.4e3 * g,
    ]
    got = kernel.axle_loads(36e3, 3.2e3, 1.4e3, 1.8, 0.6, 0.8, 1.06, 19.0, 2.5, vdot, Ta, Tp, 0.0)
    np.testing.assert_allclose(got, hand, rtol=1e-12)
    assert hand[0] - hand[1] == pytest.approx(2 * 8652.8, abs=0.5)  # leading axle of each bogie loaded
    assert sum(got) == pytest.approx(48e3 * g, rel=1e-12)  # vertical equilibrium
    assert got[0] > got[2] > got[3] and got[0] > got[1]


def test_load_transfer_in_a_dry_stop_loads_the_leading_axle():
    cfg = cfg_with("load_transfer")
    plant = Plant.build([RunSpec(v0_kmh=120, condition="dry")], cfg)
    plant.reset()
    for _ in range(80):  # 8 s: full brake, steady deceleration
        plant.step(np.full((1, 4), 3, dtype=np.int64))
    Q = plant.SA[SA_Q, 0]
    assert Q.sum() == pytest.approx(VEH.m * G_ACC, rel=1e-9)
    assert Q[0] > Q[1] and Q[2] > Q[3] and Q[0] > Q[3]
    assert 0.01 < (Q[0] - Q[3]) / Q.mean() < 0.2


# --- pad friction -------------------------------------------------------------------------------


def test_pad_friction_interpolates_the_table_at_and_between_points():
    pf = effect_params("pad_friction")
    tab = VEH.mu_p * np.outer(pf.speed_factor, pf.force_factor)
    cols = tab[3]  # at 120 km/h exactly
    for b in range(4):
        assert kernel.pad_mu(float(b), *cols, 0.0, 0.6) == pytest.approx(cols[b], rel=1e-15)
    assert kernel.pad_mu(1.25, *cols, 0.0, 0.6) == pytest.approx(0.75 * cols[1] + 0.25 * cols[2], rel=1e-14)
    assert kernel.pad_mu(7.0, *cols, 0.0, 0.6) == pytest.approx(cols[3])  # held beyond the table
    assert kernel.pad_mu(0.5, *cols, 0.2, 0.6) == pytest.approx(0.8 * 0.5 * (cols[0] + cols[1]))
    assert kernel.pad_mu(0.5, *cols, 0.9, 0.6) == pytest.approx(0.6 * 0.5 * (cols[0] + cols[1]))


def test_pad_friction_speed_dependence_shortens_the_dry_stop_from_120():
    base, pad = (
        simulate([RunSpec(v0_kmh=120, condition="dry")] * 1, ModelConfig())[0],
        simulate(RunSpec(v0_kmh=120, condition="dry"), cfg_with("pad_friction", pad_friction={"hot_per_MJ": 0}))[0],
    )
    hot = simulate(RunSpec(v0_kmh=120, condition="dry"), cfg_with("pad_friction", pad_friction={"hot_per_MJ": 0.03}))[0]
    # the table is >= nominal below 120 km/h at the coach's clamping force: stronger brake
    assert pad.stopping_distance_m < base.stopping_distance_m - 5
    assert hot.stopping_distance_m > pad.stopping_distance_m + 5
    assert (pad.vent_slots == 0).all()


# --- pneumatic lag ----------------------------------------------------------------------------------


def pressure_after_vent_command(dead_s):
    veh = replace(VEH, tau_in=1e-4)  # p_in = p_max at once, so only the valve timing differs
    cfg = replace(cfg_with("pneumatic_lag", pneumatic_lag={"dead_time_s": dead_s, "relay_tau_s": 0.0}), vehicle=veh)
    plant = Plant.build([RunSpec(v0_kmh=100, condition="dry", kind="drag", drag_s=30.0)], cfg, trace=True)
    tr = run_plant(plant, lambda p, c: np.full((1, 4), 3 if c < 30 else -3, dtype=np.int64), max_time_s=4.0)[0]
    return tr.ts_t, tr.ts_pressure[:, 0]


def test_dead_time_shifts_the_pressure_response_by_exactly_its_value():
    t, p0 = pressure_after_vent_command(0.0)
    _, p2 = pressure_after_vent_command(0.020)  # two sensor samples
    k = int(np.argmin(np.abs(t - 3.0)))  # the vent command at t = 3.0 s
    assert p0[k] == p2[k] == pytest.approx(VEH.p_max_R)
    assert p0[k + 1] < p0[k] and p2[k + 2] == p2[k]  # still full for 20 ms
    np.testing.assert_array_equal(p2[k + 2 : k + 60], p0[k : k + 58])


def test_choked_vent_starts_at_the_base_rate_and_is_slower_at_low_pressure():
    t, p = pressure_after_vent_command(0.0)
    k = int(np.argmin(np.abs(t - 3.0)))
    rate0 = (p[k] - p[k + 1]) / 0.01
    assert rate0 == pytest.approx(VEH.p_max_R / VEH.T_V, rel=0.05)  # calibrated to the base at p_max
    # the exponential base law would reach 5 % of p_max after T_V ln 20 = 0.9 s; the orifice law is
    # faster at first (choked) and then slower (the pressure ratio falls to 1)
    i5 = k + int(np.argmax(p[k:] < 0.05 * VEH.p_max_R))
    assert (t[i5] - 3.0) != pytest.approx(VEH.T_V * math.log(20), abs=0.02)
    assert (p[k:] >= 0).all() and np.all(np.diff(p[k : k + 300]) <= 0)


def test_relay_lag_delays_the_brake_demand():
    fast = simulate(RunSpec(v0_kmh=120, condition="dry"), cfg_with("pneumatic_lag", pneumatic_lag={"relay_tau_s": 0.0}))
    slow = simulate(RunSpec(v0_kmh=120, condition="dry"), cfg_with("pneumatic_lag", pneumatic_lag={"relay_tau_s": 0.5}))
    # a first-order lag of 0.5 s on p_in costs about v0 * 0.5 s of distance at full pressure
    extra = slow[0].stopping_distance_m - fast[0].stopping_distance_m
    assert 0.3 * 33.3 * 0.5 < extra < 1.2 * 33.3 * 0.5


# --- sensor --------------------------------------------------------------------------------------------


def sensor_samples(**sensor):
    cfg = cfg_with("sensor", sensor=sensor)
    plant = Plant.build([RunSpec(v0_kmh=72.0, condition="dry", kind="drag", drag_s=30.0)], cfg, trace=True)
    tr = run_plant(plant, lambda p, c: np.full((1, 4), -3, dtype=np.int64), max_time_s=3.0)[0]  # brakes off
    return tr.ts_wheel[20:, 0], 20.0  # [m/s]; 72 km/h = 20 m/s


def test_sensor_quantisation_step_without_edge_timing():
    v, true = sensor_samples(teeth=100, edge_timing=0, noise_kmh=0.0)
    step = 2 * math.pi / 100 * VEH.r / 0.01  # one tooth pitch per window: 2.89 m/s
    q = v / step
    np.testing.assert_allclose(q, np.round(q), atol=1e-9)  # multiples of the step
    assert set(np.round(q).astype(int)) <= {int(true // step), int(true // step) + 1}
    assert abs(v.mean() - true) < 0.05 * step  # unbiased on average


def test_sensor_with_edge_timing_is_exact_at_constant_speed_and_noise_has_its_std():
    v, true = sensor_samples(teeth=100, edge_timing=1, noise_kmh=0.0)
    np.testing.assert_allclose(v, true, rtol=1e-6)
    noisy, _ = sensor_samples(teeth=100, edge_timing=1, noise_kmh=0.5, seed=7)
    assert np.std(noisy - v) / KMH == pytest.approx(0.5, rel=0.2)
    again, _ = sensor_samples(teeth=100, edge_timing=1, noise_kmh=0.5, seed=7)
    np.testing.assert_array_equal(noisy, again)
    scaled, _ = sensor_samples(teeth=100, edge_timing=1, noise_kmh=0.0, radius_error=0.01)
    np.testing.assert_allclose(scaled, true * 1.01, rtol=1e-6)


def test_wheel_diameters_scale_the_speeds_the_ecu_sees():
    d = (920.0, 900.0, 880.0, 860.0)
    cfg = cfg_with("wheel_diameter", wheel_diameter={"diameters_mm": d})
    plant = Plant.build([RunSpec(v0_kmh=72.0, condition="dry", kind="drag", drag_s=30.0)], cfg)
    plant.reset()
    for _ in range(20):
        plant.step(np.full((1, 4), -3, dtype=np.int64))
    np.testing.assert_allclose(plant.v_meas[0] / plant.v[0], 920.0 / np.array(d), rtol=1e-4)
    np.testing.assert_allclose(plant.wheel_speed[0], plant.v[0], rtol=1e-4)  # true rolling speed


# --- train coupling -------------------------------------------------------------------------------------------


def test_coupler_mode_frequency_is_sqrt_k_over_m_eff():
    veh = replace(VEH, F_f=1e9, c0=0.0, c1=0.0, c2=0.0, tau_in=1e-3)  # no brake, no resistance
    tc = {"rest_mass": 200_000.0, "k": 3.0e6, "c": 0.0, "rest_decel": 0.3}
    cfg = replace(cfg_with("train_coupling", train_coupling=tc), vehicle=veh)
    tr = simulate(RunSpec(v0_kmh=100.0, condition="dry"), cfg, trace=True, max_time_s=30.0)[0]
    t, v = tr.ts_t, tr.ts_v
    sel = t > 1.0
    resid = v[sel] - np.polyval(np.polyfit(t[sel], v[sel], 1), t[sel])
    spec = np.abs(np.fft.rfft(resid * np.hanning(len(resid)), n=16 * len(resid)))
    f = np.fft.rfftfreq(16 * len(resid), d=t[1] - t[0])
    f_peak = f[np.argmax(spec[1:]) + 1]
    m_v = veh.m + 4 * veh.J / veh.r**2  # the wheelsets' inertia moves with the vehicle
    m_eff = m_v * tc["rest_mass"] / (m_v + tc["rest_mass"])
    assert f_peak == pytest.approx(math.sqrt(tc["k"] / m_eff) / (2 * math.pi), rel=0.02)
    assert 1.0 < f_peak < 2.0  # Pugi 2013 §5.1


# --- robustness, parameters ---------------------------------------------------------------------------------------


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31),
    mu_min=st.floats(0.01, 0.3),
    v0=st.floats(10.0, 240.0),
    grad=st.floats(-50.0, 50.0),
    drag=st.booleans(),
)
def test_no_nan_or_inf_with_all_effects_under_random_levels_and_parameters(seed, mu_min, v0, grad, drag):
    rng = np.random.default_rng(seed)
    cfg = ModelConfig(effects=frozenset(EFFECTS)).with_effect_params(draw_effect_params(rng, EFFECTS))
    cond = Contamination(mu_min=mu_min, mu_max=min(1.0, mu_min + 0.15), noise_std=0.1, seed=seed)
    run = RunSpec(v0_kmh=v0, gradient_permille=grad, condition=cond, kind="drag" if drag else "stop", drag_s=5.0)
    plant = Plant.build([run], cfg, trace=True)
    tr = run_plant(plant, random_levels(seed, 0.5), max_time_s=25.0)[0]
    for arr in (plant.SA, plant.SV, plant.OA, plant.OV, plant.RE, tr.ts_wheel, tr.ts_pressure):
        assert np.isfinite(arr).all()
    assert (tr.v >= 0).all() and (tr.pressure >= 0).all() and (tr.v_meas >= 0).all()


def test_effect_params_files_round_trip_and_bad_ones_are_named(tmp_path):
    import json

    params = draw_effect_params(np.random.default_rng(2), EFFECTS)
    f = tmp_path / "fx.json"
    f.write_text(json.dumps(to_dict(params)))
    assert load_effect_params(f) == params
    y = tmp_path / "fx.yaml"
    y.write_text("pneumatic_lag:\n  dead_time_s: 0.5\n")
    with pytest.raises(ValueError, match="fx.yaml.*pneumatic_lag"):
        load_effect_params(y)
    y.write_text("sensor: [1, 2]\n")
    with pytest.raises(ValueError, match="fx.yaml: expected a mapping"):
        load_effect_params(y)
    with pytest.raises(ValueError, match="whole number of dt"):
        Plant.build([RunSpec()], cfg_with("pneumatic_lag", pneumatic_lag={"dead_time_s": 0.0105}))
    with pytest.raises(ValueError, match="3 diameters for 4 axles"):
        Plant.build([RunSpec()], cfg_with("wheel_diameter", wheel_diameter={"diameters_mm": (900, 900, 900)}))
