"""MSG1: the decision table cell by cell, and the phase state machine on a synthetic slide cycle."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.msg1 import PASSIVE, Msg1, Msg1Params
from envs.model.ecu import EcuObs

KMH = 1.0 / 3.6

# Seed 002 table 1 as text (rows: slide ranges, columns: a1->a3, a3->a4, a4->a4, a4->a2, a2->a1).
TABLE_TEXT = """
H  H  P3 H  P2
U1 H  P2 H  P1
U2 H  P1 H  H
U3 U3 U3 U3 U3
"""
LEVEL = {"P3": 3, "P2": 2, "P1": 1, "H": 0, "U1": -1, "U2": -2, "U3": -3}
EXPECTED = [[LEVEL[c] for c in row.split()] for row in TABLE_TEXT.strip().splitlines()]

P = Msg1Params()  # the initial constants (ours: docs/baselines.md)
V_REF = 100.0 * KMH  # dsigma = max(c, q * 100 km/h) = 4, 8, 15 km/h
SIGMA_IN_ROW = [2.0, 6.0, 11.0, 20.0]  # [km/h] one slide inside each of the four ranges
# an acceleration that keeps each phase where it is (no transition fires)
A_STAY = [0.5 * (P.a1 + P.a3), 0.5 * (P.a3 + P.a4), P.a4 + 1.0, 0.5 * (P.a2 + P.a3), 0.5 * (P.a1 + P.a2)]


def obs_of(t, v_ref, v_meas, acc) -> EcuObs:
    """Build a synthetic ECU observation (arrays over vehicles and axles)."""
    v_meas = np.atleast_2d(np.asarray(v_meas, float))
    n, nax = v_meas.shape
    v_ref = np.broadcast_to(np.asarray(v_ref, float), (n,)).copy()
    return EcuObs(
        t=np.full(n, float(t)),
        v_ref=v_ref,
        v_meas=v_meas,
        acc=np.broadcast_to(np.asarray(acc, float), (n, nax)).copy(),
        sigma_kmh=(v_ref[:, None] - v_meas) / KMH,
        level=np.full((n, nax), 3),
        phase=np.zeros((n, nax), int),
        demand=np.ones(n),
        done=np.zeros(n, bool),
    )


def test_every_cell_of_the_decision_table():
    """Twenty vehicles, one per cell: an active axle in phase ``col`` with a slide in range ``row``."""
    cells = [(r, c) for r in range(4) for c in range(5)]
    ctrl = Msg1(P)
    ctrl.reset(len(cells), 1)
    ctrl.active[:] = True
    for k, (r, c) in enumerate(cells):
        ctrl._phase[k, 0] = c
    sigma = np.array([SIGMA_IN_ROW[r] for r, _ in cells])
    acc = np.array([A_STAY[c] for _, c in cells])
    lv = ctrl.act(obs_of(0.0, V_REF, (V_REF - sigma * KMH)[:, None], acc[:, None]))
    assert ctrl.phase[:, 0].tolist() == [c for _, c in cells]  # nothing moved
    got = lv[:, 0].reshape(4, 5).tolist()
    assert got == EXPECTED


def test_thresholds_depend_on_speed():
    """At 20 km/h the floors ``c_k`` rule, at 160 km/h the slopes ``q_k * v_ref``."""
    from baselines.msg1 import thresholds

    d = thresholds(P, np.array([20.0, 160.0]))
    assert [float(x[0, 0]) for x in d] == [2.0, 4.0, 8.0]
    assert [round(float(x[1, 0]), 6) for x in d] == [6.4, 12.8, 24.0]


def run_cycle(seq, axle_speed_ms=30.0):
    """Feed ``seq`` of (sigma [km/h], a [m/s^2]) to axle 1; axle 0 rolls at the reference speed."""
    ctrl = Msg1(P)
    ctrl.reset(1, 2)
    phases, levels = [], []
    for k, (sig, a) in enumerate(seq):
        v = np.array([[axle_speed_ms, axle_speed_ms - sig * KMH]])
        lv = ctrl.act(obs_of(0.1 * k, axle_speed_ms, v, [[0.0, a]]))
        assert ctrl.phase[0, 0] == PASSIVE and lv[0, 0] == 3  # the reference axle never acts
        phases.append(int(ctrl.phase[0, 1]))
        levels.append(int(lv[0, 1]))
    return phases, levels


def test_phase_sequence_of_a_slide_cycle():
    """Passive, detection by a < a1, a1->a3, a3->a4, a4->a4, a4->a2, a2->a1, then passive after 1.5 s quiet."""
    # v_ref = 108 km/h: dsigma = 4.32, 8.64, 16.2 km/h
    seq = [
        (0.0, 0.0),  # passive
        (1.0, -3.0),  # a < a1: detected, a1->a3, sigma < ds1: H
        (6.0, -3.0),  # a1->a3, ds1 < sigma < ds2: U1
        (10.0, 1.0),  # a > a3: a3->a4, ds2 < sigma: H
        (8.0, 2.5),  # a >= a4: a4->a4, ds1 < sigma < ds2: P2
        (5.0, 1.0),  # a < a4: a4->a2: H
        (3.0, -0.5),
    ]  # a < a2: a2->a1, sigma < ds1: P2
    seq += [(1.0, -0.5)] * 16  # quiet in a2->a1
    phases, levels = run_cycle(seq)
    assert phases[:7] == [PASSIVE, 0, 0, 1, 2, 3, 4]
    assert levels[:7] == [3, 0, -1, 0, 2, 0, 2]
    # quiet time counts from the first quiet cycle (index 6): 15 cycles of 0.1 s reach 1.5 s at index 20
    assert phases[7:20] == [4] * 13 and levels[7:20] == [2] * 13
    assert phases[20:] == [PASSIVE] * 3 and levels[20:] == [3] * 3


def test_short_cycle_and_redetection():
    """a3->a4 falls straight to a2->a1 when a < a2; a2->a1 restarts at a1->a3 when a < a1; slide detects too."""
    seq = [
        (5.0, 0.0),  # sigma >= ds1 (4.32): detected by slide, a1->a3, U1
        (5.0, 1.0),  # a > a3: a3->a4, H
        (5.0, -1.0),  # a < a2: a2->a1, P1
        (5.0, -3.0),  # a < a1: a1->a3 again, U1
        (30.0, 2.5),
    ]  # sigma > ds3: U3 whatever the phase (a > a3 then a >= a4: chained to a4->a4)
    phases, levels = run_cycle(seq)
    assert phases == [0, 1, 4, 0, 2]
    assert levels == [-1, 0, 1, -1, -3]


def test_reset_some_makes_axles_passive():
    """``reset_some`` puts the masked vehicles back to passive."""
    ctrl = Msg1(P)
    ctrl.reset(2, 1)
    ctrl.act(obs_of(0.0, V_REF, [[V_REF - 10 * KMH], [V_REF - 10 * KMH]], [[0.0], [0.0]]))
    assert (ctrl.phase == 0).all()
    ctrl.reset_some(np.array([True, False]))
    assert ctrl.phase[:, 0].tolist() == [PASSIVE, 0]


@pytest.mark.parametrize("a_dec", [2.0, 1.0])
def test_reference_speed_estimator(a_dec):
    """The controller's own estimator follows model.md §10 (defaults reproduce the plant's ``v_ref``)."""
    from envs.model.plant import Plant, RunSpec

    plant = Plant.build([RunSpec(v0_kmh=120, condition="low")])
    plant.reset()
    ctrl = Msg1(Msg1Params(a_dec=a_dec))
    ctrl.reset(1, 4)
    prev = None
    for _ in range(120):
        ctrl.act(EcuObs.from_plant(plant))
        if a_dec == 2.0:
            assert ctrl.v_ref[0] == pytest.approx(plant.v_ref[0], abs=1e-12)
        else:
            vmax = plant.v_meas[0].max()
            if prev is not None:
                assert ctrl.v_ref[0] == pytest.approx(min(max(vmax, prev - a_dec * 0.1), prev + 0.05), abs=1e-12)
        prev = ctrl.v_ref[0]
        plant.step(np.full((1, 4), 1))
