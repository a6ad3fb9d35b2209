"""Each sub-model of the plant alone, against closed forms (model.md §3-7).

As a HIL rig verifies its library: pneumatics (fill, vent, hold), the level
patterns and their phase reset, the watchdog, the clamp hysteresis, the
Polach curve and its peak, the cleaning law and the carry-over of cleaning
to a trailing axle, and translation under a constant force.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import minimize_scalar

from envs.model import kernel
from envs.model.layout import SA_EOTH, SA_EOWN
from envs.model.params import G_ACC, KMH, ModelConfig, VehicleParams
from envs.model.plant import Plant, RunSpec
from envs.model.rail import Contamination, condition

VEH = VehicleParams()


def run_levels(seq, run=None, cfg=None):
    """Step a single vehicle through ``seq`` (per-cycle level, all axles); return the plant per cycle."""
    plant = Plant.build([run or RunSpec(v0_kmh=80.0, condition="dry")], cfg)
    plant.reset()
    rows = []
    for lv in seq:
        plant.step(np.full((1, plant.n_axles), lv, dtype=np.int64))
        rows.append(
            dict(
                t=plant.t[0],
                p=plant.pressure[0].copy(),
                phase=plant.phase[0].copy(),
                wd=plant.watchdog[0].copy(),
                air=plant.d_air[0].copy(),
                vent=plant.d_vent_slots[0].copy(),
                pin=plant.demand[0] * VEH.p_max_R,
            )
        )
    return rows


def p_in(t):
    """Brake demand pressure, Barna eq. 1."""
    return VEH.p_max_R * (1.0 - math.exp(-t / VEH.tau_in))


# --- pneumatics (model.md §3) ----------------------------------------------------------


def test_fill_follows_the_first_order_lag_of_p_in():
    rows = run_levels([3] * 40)
    tau, TF, pm = VEH.tau_in, VEH.T_F, VEH.p_max_R
    for r in rows[::5]:
        t = r["t"]
        # dp/dt = (p_in - p)/T_F with p_in = pm (1 - exp(-t/tau)), p(0) = 0
        exact = pm * (1.0 - (tau * math.exp(-t / tau) - TF * math.exp(-t / TF)) / (tau - TF))
        assert r["p"] == pytest.approx(np.full(4, exact), rel=2e-3)


def test_vent_is_an_exact_exponential_and_hold_is_flat():
    rows = run_levels([3] * 30 + [-3] * 10 + [0] * 10)
    p0 = rows[29]["p"]
    for k in range(30, 40):
        dt = rows[k]["t"] - rows[29]["t"]
        np.testing.assert_allclose(rows[k]["p"], p0 * math.exp(-dt / VEH.T_V), rtol=1e-9)
    for k in range(40, 50):
        np.testing.assert_array_equal(rows[k]["p"], rows[39]["p"])
        assert rows[k]["air"].sum() == 0.0


# --- levels and patterns (model.md §4) ----------------------------------------------------

PATTERNS = {3: "F", 2: "FH", 1: "FHH", 0: "H", -1: "VHH", -2: "VH", -3: "V"}


@pytest.mark.parametrize("level", sorted(PATTERNS))
def test_each_level_applies_its_pattern_slot_by_slot(level):
    # Half-fill first so that fill, hold and vent all change the pressure visibly.
    rows = run_levels([3] * 4 + [0] * 1 + [level] * 6)
    pattern = PATTERNS[level]
    for n in range(6):  # T_v == T_c: cycle n of the level is slot n of the pattern
        prev, cur = rows[4 + n]["p"][0], rows[5 + n]["p"][0]
        want = pattern[n % len(pattern)]
        if want == "F":
            assert cur > prev
        elif want == "V":
            assert cur < prev
        else:
            assert cur == prev
        assert rows[5 + n]["vent"][0] == (1.0 if want == "V" else 0.0)


def test_phase_advances_per_slot_and_restarts_on_a_level_change():
    rows = run_levels([1, 1, 1, 1, 2, 2, 2, -1, -1])
    phases = [int(r["phase"][0]) for r in rows]
    # P1 (3 slots): 1, 2, 0, 1; change to P2 restarts: 1, 0, 1; change to U1: 1, 2
    assert phases == [1, 2, 0, 1, 1, 0, 1, 1, 2]
    assert [r["phase"][0] for r in run_levels([1, 1])] == [1, 2]


def test_watchdog_forces_fill_after_five_seconds_without_fill():
    rows = run_levels([3] * 30 + [-3] * 80)  # vent from t = 3 s on
    first = next(r["t"] for r in rows if r["wd"].any())
    assert 3.0 + VEH.T_wd < first <= 3.0 + VEH.T_wd + 0.1 + 1e-9
    k = next(i for i, r in enumerate(rows) if r["wd"].any())
    # forced F until p >= 0.9 p_in, then the vent command applies again
    after = [r for r in rows[k:] if not r["wd"].any()]
    assert after, "the watchdog must release"
    release = rows[k + next(i for i, r in enumerate(rows[k:]) if not r["wd"].any()) - 1]
    assert release["p"][0] >= 0.9 * release["pin"] * (1 - 1e-9) or rows[k]["p"][0] > rows[k - 1]["p"][0]
    assert after[1]["p"][0] < after[0]["p"][0]


def test_watchdog_keeps_quiet_while_the_valve_fills():
    assert not any(r["wd"].any() for r in run_levels([3] * 80))


# --- clamp hysteresis (model.md §5) ------------------------------------------------------------


def clamp(Nprev, p, hyst=1.0):
    return kernel.clamp_force(Nprev, p, VEH.A_k, VEH.F_f, VEH.eta * VEH.i_p, (2 - VEH.eta) * VEH.i_p, hyst)


def test_clamp_follows_apply_ray_up_stays_then_release_ray_down():
    ps = np.concatenate([np.linspace(0, 385e3, 200), np.linspace(385e3, 0, 200)])
    N, out = 0.0, []
    for p in ps:
        N = clamp(N, p)
        out.append(N)
    out = np.array(out)
    Fc = np.maximum(0.0, ps * VEH.A_k - VEH.F_f)
    up, down = slice(0, 200), slice(200, 400)
    np.testing.assert_allclose(out[up], Fc[up] * VEH.eta * VEH.i_p, rtol=1e-12)
    top = out[199]
    release = Fc[down] * (2 - VEH.eta) * VEH.i_p
    np.testing.assert_allclose(out[down], np.minimum(top, release), rtol=1e-12)
    assert (out[down][release > top] == top).all() and (release > top).sum() > 5  # the flat part of the loop
    assert clamp(5e4, 385e3, hyst=0.0) == pytest.approx((385e3 * VEH.A_k - VEH.F_f) * VEH.eta * VEH.i_p)
    assert clamp(0.0, 1e3) == 0.0  # the return spring wins at low pressure


# --- Polach adhesion (model.md §6) ----------------------------------------------------------------

C_EPS = 8.4e10 * math.pi * 6e-3 * 6e-3 * 4.31 / 4.0
Q = 48_000.0 * G_ACC / 4


def polach_ref(w, v, mu):
    """Independent evaluation of model.md §6 with libm functions."""
    kA = np.clip(2.8 * mu - 0.54, 0.30, 1.00)
    kS = np.clip(1.2 * mu - 0.26, 0.10, 0.40)
    B = np.clip(1.6 * mu - 0.28, 0.20, 0.60)
    s = w / max(v, 0.5)
    f = mu * ((1 - 0.4) * math.exp(-B * abs(w)) + 0.4)
    eps = C_EPS * abs(s) / (Q * f)
    return (
        math.copysign(1.0, s) * (2 * f / math.pi) * (kA * eps / (1 + (kA * eps) ** 2) + math.atan(kS * eps))
        if s != 0
        else 0.0
    )


def polach_k(w, v, mu):
    return kernel.polach(w, 1.0 / max(v, 0.5), mu, Q, C_EPS, 0.4)


@pytest.mark.parametrize("mu", [0.03, 0.08, 0.2, 0.3, 0.42, 0.6])
@pytest.mark.parametrize("v", [0.1, 3.0, 33.3, 66.7])
def test_polach_matches_an_independent_evaluation(mu, v):
    for s in (-0.5, -0.01, 0.0, 1e-4, 0.003, 0.02, 0.1, 0.4, 1.0):
        w = s * max(v, 0.5)
        psi, dF = polach_k(w, v, mu)
        assert psi == pytest.approx(polach_ref(w, v, mu), rel=1e-10, abs=1e-14)
        h = 1e-6 * max(v, 0.5)
        fd = Q * (polach_ref(w + h, v, mu) - polach_ref(w - h, v, mu)) / (2 * h)
        if abs(w) > 2 * h:  # |w| is not differentiable at 0
            assert dF == pytest.approx(fd, rel=1e-4, abs=1e-3)


@pytest.mark.parametrize("mu", [0.06, 0.2, 0.3])
def test_polach_peak_is_where_the_slope_vanishes(mu):
    v = 30.0
    res = minimize_scalar(
        lambda s: -polach_ref(s * v, v, mu), bounds=(1e-5, 0.5), method="bounded", options={"xatol": 1e-10}
    )
    s_peak = res.x
    assert 0.0 < s_peak < 0.1
    _, slope = polach_k(s_peak * v, v, mu)
    _, slope0 = polach_k(1e-6, v, mu)
    assert abs(slope) < 1e-4 * slope0
    assert polach_k(0.5 * s_peak * v, v, mu)[1] > 0 > polach_k(2 * s_peak * v, v, mu)[1]
    assert -res.fun < mu  # the peak lies below the friction coefficient


def test_polynomial_exp_atan_and_cos_are_accurate():
    for y in np.linspace(0, 40, 4001):
        assert kernel.exp_neg(y) == pytest.approx(math.exp(-y), rel=1e-13)
    for x in np.concatenate([np.linspace(0, 5, 5001), np.logspace(-9, 9, 400)]):
        assert kernel.atan_pos(x) == pytest.approx(math.atan(x), abs=1e-15)
    for th in np.concatenate([np.linspace(-7, 7, 1401), np.linspace(-9e4, 9e4, 4001)]):
        assert kernel.cos_poly(th) == pytest.approx(math.cos(th), abs=1e-14)
    assert kernel.exp_neg(0.0) == 1.0 and kernel.cos_poly(0.0) == 1.0  # no slip: f = mu exactly


# --- adhesion recovery (model.md §7) ------------------------------------------------------------


def test_cleaning_law_closed_form():
    E_min, E_lim = 1000.0, 7500.0
    inv = 1.0 / (E_lim - E_min)
    assert kernel.cleaned_mu(0.05, 0.2, 500.0, E_min, inv) == 0.05
    assert kernel.cleaned_mu(0.05, 0.2, 9000.0, E_min, inv) == 0.2
    assert kernel.cleaned_mu(0.05, 0.2, 4250.0, E_min, inv) == pytest.approx(0.125)


def drag_lock(cond, seconds=3.0, v0=60.0):
    plant = Plant.build([RunSpec(v0_kmh=v0, condition=cond, kind="drag", drag_s=20.0)])
    plant.reset()
    for _ in range(int(seconds / plant.T_c)):
        plant.step(np.full((1, 4), 3, dtype=np.int64))
    return plant


def test_trailing_axle_sees_the_decayed_deposit_of_the_leading_axle():
    # Hauled at constant speed with the brakes on: axles 1-2 lock; the rail
    # energy at the cell axle 2 enters is what axle 1 left 2.5 m earlier.
    cond = Contamination(mu_min=0.05, mu_max=0.06)
    plant = drag_lock(cond, seconds=18.0)
    v = plant.v[0]
    e1 = abs(plant.psi[0, 0] * Q * plant.slide[0, 0])  # axle 1's dissipation per metre [J/m]
    assert plant.slide[0, 0] > 0.99  # locked
    assert plant.SA[SA_EOWN, 0, 0] == pytest.approx(e1 * 3.0, rel=1e-2)  # E_own -> e t_rest
    dt_2 = 2.5 / v
    # the cell's deposit is decayed from its pass and then since the axle entered it
    lo, hi = e1 * math.exp(-(dt_2 + 0.5 / v) / 3.0), e1 * math.exp(-(dt_2 - 0.5 / v) / 3.0)
    assert lo * 0.99 < plant.SA[SA_EOTH, 0, 1] < hi * 1.01
    assert plant.SA[SA_EOTH, 0, 0] == 0.0  # nobody runs ahead of axle 1


def test_no_recovery_means_the_contaminated_friction():
    cfg = ModelConfig(effects=frozenset({"lever_hysteresis"}))
    plant = Plant.build([RunSpec(v0_kmh=60.0, condition="low", kind="drag")], cfg)
    plant.reset()
    for _ in range(30):
        plant.step(np.full((1, 4), 3, dtype=np.int64))
    np.testing.assert_array_equal(plant.mu[0], np.full(4, 0.08))
    nominal = drag_lock("low")
    assert (nominal.mu[0] > 0.08).all()


def test_kernel_profile_matches_the_description():
    cond = Contamination(
        mu_min=0.08,
        mu_max=0.2,
        segments=((10.0, 30.0, 0.03), (20.0, 25.0, 0.5)),
        noise_std=0.1,
        noise_corr_m=5.0,
        seed=3,
    )
    from envs.model.layout import pack_vehicle

    P, AX, SEG, FOU = pack_vehicle(ModelConfig(), 100.0, "R", 0.0, cond)
    xs = np.linspace(-30, 200, 777)
    got = np.array([kernel.mu_profile(x, P[None], SEG[None], FOU[None], 0) for x in xs])
    np.testing.assert_allclose(got, cond.mu_min_at(xs), rtol=1e-12)
    assert np.std(cond.mu_min_at(np.linspace(1000, 5000, 4000)) / 0.08 - 1) == pytest.approx(0.1, rel=0.25)


# --- translation (model.md §8) -------------------------------------------------------------------


def test_constant_force_stop_distance_is_v2_over_2a():
    # No brake (a return spring no pressure overcomes), no resistance, 50 per
    # mille uphill: a = m g grad / (m + n J / r^2).
    veh = replace(VEH, c0=0.0, c1=0.0, c2=0.0, F_f=1e9)
    cfg = ModelConfig(vehicle=veh)
    run = RunSpec(v0_kmh=60.0, gradient_permille=50.0, condition="dry")
    plant = Plant.build([run], cfg)
    plant.reset()
    while not plant.done[0]:
        plant.step(np.full((1, 4), 3, dtype=np.int64))
    a = veh.m * G_ACC * 0.05 / (veh.m + 4 * veh.J / veh.r**2)
    v0, v1 = 60.0 * KMH, plant.v[0]
    assert plant.stop_distance[0] == pytest.approx((v0**2 - v1**2) / (2 * a), rel=1e-4)
    assert plant.stop_time[0] == pytest.approx((v0 - v1) / a, abs=2e-3)


def test_low_adhesion_locks_unprotected_wheels_and_dry_does_not():
    from envs.model.run import simulate

    dry, low = simulate([RunSpec(v0_kmh=120, condition="dry"), RunSpec(v0_kmh=120, condition=condition("low"))])
    assert (dry.lock_time_30_s == 0).all() and (low.lock_time_30_s > 5).all()
