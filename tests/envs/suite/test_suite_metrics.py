"""Suite metrics and criteria on hand-built traces with known answers (suite.md §3)."""

import numpy as np
import pytest

from envs.model.params import KMH, P_ATM, VehicleParams
from envs.model.plant import RunSpec
from envs.model.run import simulate
from envs.suite.metrics import (
    air_from_pressure,
    check_criteria,
    initial_adhesion,
    lock_time_above,
    make_trace,
    run_metrics,
    slide_speed_time_above,
    valve_states,
)
from envs.suite.programme import Criteria


def _slid(v, slides_pct):
    """Axle speeds giving the relative slides ``slides_pct`` [%] (rows: samples, columns: axles)."""
    return v[:, None] * (1.0 - np.asarray(slides_pct, dtype=float) / 100.0)


def test_as_table_known_answer():
    t = np.arange(5.0)
    v = np.array([30.0, 30.0, 30.0, 30.0, 10.0])  # never reaches 15 km/h: the window is [0, 4] s
    slides = [[0.0, 25.0], [7.0, 25.0], [15.0, 25.0], [50.0, 25.0], [0.0, 0.0]]
    m = run_metrics(make_trace(t, v, _slid(v, slides)))
    assert m["as_pct"] == [[25.0, 25.0, 25.0, 0.0, 0.0, 25.0], [0.0, 0.0, 0.0, 100.0, 0.0, 0.0]]


def test_as_window_ends_at_15_kmh():
    t = np.arange(4.0)
    v = np.array([40.0, 20.0, 15.0, 0.0]) * KMH  # 15 km/h reached at t = 2 s exactly
    m = run_metrics(make_trace(t, v, _slid(v, [[0.0], [12.0], [50.0], [0.0]])))
    assert m["as_pct"] == [[50.0, 0.0, 50.0, 0.0, 0.0, 0.0]]


def test_gm_known_answer():
    t = np.arange(6.0)
    v = np.array([100.0, 90.0, 80.0, 70.0, 60.0, 50.0]) * KMH  # GM window [0, 4] s (down to 60 km/h)
    slides = [
        [0.0, 9.9, 11.0, 30.0],
        [12.0, 9.9, 0.0, 30.0],
        [12.0, 9.9, 0.0, 30.0],
        [0.0, 9.9, 0.0, 30.0],
        [50.0, 50.0, 50.0, 50.0],
        [50.0, 50.0, 50.0, 50.0],
    ]
    m = run_metrics(make_trace(t, v, _slid(v, slides)))
    assert m["gm_pct_axles"] == [50.0, 0.0, 25.0, 100.0]  # 9.9 % is below the limit
    assert m["gm_pct"] == pytest.approx(43.75)


def test_gm_undefined_below_60_kmh():
    t = np.arange(3.0)
    v = np.array([50.0, 25.0, 0.0]) * KMH
    assert run_metrics(make_trace(t, v, _slid(v, [[20.0], [20.0], [0.0]])))["gm_pct"] is None


def test_lock_event_across_30_kmh_is_one_event_split():
    t = np.arange(6.0)
    v = np.array([50.0, 40.0, 30.0, 20.0, 10.0, 0.0]) * KMH
    w = np.array([50.0, 0.0, 0.0, 0.0, 10.0, 0.0]) * KMH  # locked at 40, 30 and 20 km/h
    tr = make_trace(t, v, np.stack([v, w], axis=1))
    m = run_metrics(tr)
    assert m["lock_events"] == 1 and m["lock_events_above_30"] == 1  # the final standstill is no lock
    assert m["lock_above_30_s"] == 1.0  # the 40 km/h sample; 30 km/h is not above 30
    assert m["lock_below_30_s"] == 2.0
    assert m["lock_above_30_axles"] == [0.0, 1.0]
    c = check_criteria(m, Criteria(no_lock_above_kmh=30.0, never_locked=True))
    assert c == {"no_lock_above_kmh": False, "never_locked": False}
    # at 45 km/h the same lock is entirely below: the criterion holds
    la = lock_time_above(tr, 45.0)
    assert la == 0.0
    assert check_criteria(m, Criteria(no_lock_above_kmh=45.0), lock_above_s=la) == {"no_lock_above_kmh": True}
    with pytest.raises(ValueError, match="lock_above_s"):
        check_criteria(m, Criteria(no_lock_above_kmh=45.0))


def test_lock_below_30_passes_no_lock_but_fails_never_locked():
    t = np.arange(5.0)
    v = np.array([40.0, 28.0, 20.0, 10.0, 0.0]) * KMH
    w = np.array([40.0, 0.0, 0.0, 10.0, 0.0]) * KMH
    m = run_metrics(make_trace(t, v, w))
    assert check_criteria(m, Criteria(no_lock_above_kmh=30.0, never_locked=True)) == {
        "no_lock_above_kmh": True,
        "never_locked": False,
    }


def test_air_of_known_pressure_history():
    p = np.array([0.0, 200e3, 100e3, 300e3, 0.0])
    assert air_from_pressure(p, 4.0)[0] == pytest.approx(4.0 * 400e3 / P_ATM)
    two = air_from_pressure(np.stack([p, 0.5 * p], axis=1), 4.0)
    assert two.tolist() == pytest.approx([4.0 * 400e3 / P_ATM, 4.0 * 200e3 / P_ATM])
    tr = make_trace(np.arange(5.0), np.full(5, 10.0), np.full((5, 1), 10.0), pressure=p)
    assert run_metrics(tr)["air_nl"] == pytest.approx(4.0 * 400e3 / P_ATM, abs=1e-4)


def test_air_from_cycle_samples_matches_the_kernel():
    from baselines.registry import CONTROLLERS

    tr = simulate(RunSpec(v0_kmh=80, condition="low"), controller=CONTROLLERS["msg1"]())[0]
    assert tr.vent_slots.sum() > 0  # the pressure went up and down
    est = air_from_pressure(tr.pressure, VehicleParams().V_c)
    assert est == pytest.approx(tr.air_nl, rel=0.01)


def test_valve_states_follow_the_patterns():
    lv = np.array([[3, 2, 1, 0, -1, -2, -3]] * 4)
    vs = valve_states(lv)
    assert vs.T.tolist() == [
        [1, 1, 1, 1],
        [1, 0, 1, 0],
        [1, 0, 0, 1],
        [0, 0, 0, 0],
        [-1, 0, 0, -1],
        [-1, 0, -1, 0],
        [-1, -1, -1, -1],
    ]
    # a new level restarts its pattern
    assert valve_states(np.array([[1], [1], [2], [2], [1]]))[:, 0].tolist() == [1, 0, 1, 0, 1]


def test_slide_speed_time_above_30():
    t = np.arange(4.0)
    v = np.full(4, 100.0) * KMH
    w = np.array([[100.0, 50.0], [60.0, 50.0], [75.0, 100.0], [0.0, 0.0]]) * KMH
    tr = make_trace(t, v, w)
    assert slide_speed_time_above(tr).tolist() == [1.0, 2.0]  # axle 1: 40 km/h for 1 s; axle 2: 50 km/h, 2 s
    m = run_metrics(tr, kind="drag")
    assert m["slide_speed_max_kmh"] == [100.0, 100.0]
    assert m["stopping_distance_m"] is None and m["braking_time_s"] is None


def _dry(levels=None):
    t = np.arange(4.0)
    v = np.array([20.0, 15.0, 10.0, 0.0])
    return make_trace(t, v, np.stack([v, v], axis=1), level=levels)


def test_silent_fails_on_any_intervention():
    assert check_criteria(run_metrics(_dry()), Criteria(silent=True)) == {"silent": True}
    hold = np.full((4, 2), 3)
    hold[1, 0] = 2  # one F-H pattern: no vent slot, but an intervention
    m = run_metrics(_dry(hold))
    assert m["vent_slots"] == [0, 0] and m["wsp_cycles"] == [1, 0]
    assert check_criteria(m, Criteria(silent=True)) == {"silent": False}
    vent = np.full((4, 2), 3)
    vent[2, 1] = -3
    m = run_metrics(_dry(vent))
    assert m["vent_slots"] == [0, 1]
    assert check_criteria(m, Criteria(silent=True)) == {"silent": False}


def test_distance_criteria_fail_when_exceeded():
    m = run_metrics(_dry())
    s = m["stopping_distance_m"]
    assert s == pytest.approx(0.5 * (20 + 15) + 0.5 * (15 + 10) + 0.5 * 10)
    assert check_criteria(m, Criteria(max_distance_m=s + 0.1)) == {"max_distance_m": True}
    assert check_criteria(m, Criteria(max_distance_m=s - 0.1)) == {"max_distance_m": False}
    c = Criteria(max_ratio_to=("T02", 1.5))
    assert check_criteria(m, c, ref_distance_m=s / 1.5 + 0.1) == {"max_ratio_to": True}
    assert check_criteria(m, c, ref_distance_m=s / 1.5 - 0.1) == {"max_ratio_to": False}
    assert check_criteria(m, c, ref_distance_m=None) == {"max_ratio_to": False}
    unfinished = dict(m, finished=False)
    assert check_criteria(unfinished, Criteria(max_distance_m=1e6)) == {"max_distance_m": False}


def test_initial_adhesion_torque_balance():
    veh = VehicleParams()
    n = 8
    t = np.arange(n) * 0.1
    p = np.full((n, 4), 200e3)
    dec = 1.0  # [m/s^2] every axle
    v = 30.0 - dec * t
    tr = make_trace(t, v, np.stack([v] * 4, axis=1), pressure=p)
    mb = veh.n_d * veh.mu_p * veh.r_b * veh.eta * veh.i_p * (200e3 * veh.A_k - veh.F_f)
    want = (mb - veh.J * dec / veh.r) / (veh.r * veh.m * 9.80665 / 4)
    mu0, limited = initial_adhesion(tr, veh)
    assert mu0 == pytest.approx(want, rel=1e-9)
    assert not limited  # no intervention, no slide: a lower bound
    lv = np.full((n, 4), 3)
    lv[5:, 2] = 0  # the WSP steps in at cycle 5: the window is cycles 0..4
    p2 = p.copy()
    p2[6:] = 300e3  # at the end of the intervention cycle 5 and later: ignored
    mu1, limited = initial_adhesion(make_trace(t, v, np.stack([v] * 4, axis=1), pressure=p2, level=lv), veh)
    assert limited and mu1 == pytest.approx(want, rel=1e-9)


def test_initial_adhesion_on_simulated_low_rail():
    from baselines.registry import CONTROLLERS

    low, dry = simulate(
        [RunSpec(v0_kmh=120, condition="low"), RunSpec(v0_kmh=120, condition="dry")], controller=CONTROLLERS["msg1"]()
    )
    mu_low, lim_low = initial_adhesion(low)
    mu_dry, lim_dry = initial_adhesion(dry)
    assert lim_low and 0.05 < mu_low < 0.075  # suite.md §1: initial adhesion about 0.06 on `low`
    assert not lim_dry and 0.12 < mu_dry < 0.16  # the dry brake demand, a lower bound
