"""Oracle: its Polach law against the plant, the peak search, slide tracking, and the tuned stopping distances."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from baselines.oracle import Oracle, OracleParams, peak_slide, polach_psi
from baselines.registry import make
from baselines.score import rollout
from envs.model.ecu import EcuObs
from envs.model.params import G_ACC, AdhesionParams
from envs.model.plant import Plant, RunSpec

AD = AdhesionParams()
Q = 48_000.0 * G_ACC / 4  # [N] coach axle load


def test_polach_psi_matches_the_plant():
    """The oracle's own Polach law gives the plant's ``psi`` from the plant's slide, speed and ``mu``."""
    plant = Plant.build([RunSpec(v0_kmh=120, condition="low")])
    plant.reset()
    ctrl = Oracle(OracleParams(k=6.0))
    ctrl.reset(1, 4)
    worst = 0.0
    for c in range(150):
        plant.step(ctrl.act(EcuObs.from_plant(plant, privileged=True)))
        if c < 2:
            continue
        v = float(plant.v[0])
        for i in range(4):
            s, mu = float(plant.slide[0, i]), float(plant.mu[0, i])
            psi = polach_psi(s * max(v, AD.v_eps), v, mu, Q, AD.c_eps, AD.v_eps, AD.A)
            worst = max(worst, abs(psi - plant.psi[0, i]) / max(abs(plant.psi[0, i]), 1e-3))
    assert worst < 5e-3


@pytest.mark.parametrize("mu", [0.02, 0.05, 0.08, 0.15, 0.30])
@pytest.mark.parametrize("v_kmh", [10.0, 60.0, 160.0])
def test_peak_slide_is_the_peak(mu, v_kmh):
    """``s_B`` agrees with a brute-force maximum over a dense slide grid, cold and warm-started."""
    v = v_kmh / 3.6
    s = np.geomspace(1e-4, 0.6, 20_001)
    psi = np.array([polach_psi(x * v, v, mu, Q, AD.c_eps, AD.v_eps, AD.A) for x in s])
    s_best = s[psi.argmax()]
    cold = float(peak_slide(np.array([v]), np.array([mu]), np.array([Q]))[0])
    warm = float(peak_slide(np.array([v]), np.array([mu]), np.array([Q]), prev=np.array([1.3 * cold]))[0])
    assert cold == pytest.approx(s_best, rel=2e-3)
    assert warm == pytest.approx(cold, rel=1e-3)
    assert s_best * 1.01 < 0.6  # an interior peak


def test_oracle_needs_privileged_observations():
    """Without the privileged fields the oracle refuses to act."""
    plant = Plant.build([RunSpec(v0_kmh=50, condition="dry")])
    plant.reset()
    ctrl = Oracle()
    ctrl.reset(1, 4)
    with pytest.raises(ValueError, match="privileged"):
        ctrl.act(EcuObs.from_plant(plant, privileged=False))


def test_oracle_tracks_its_target_slide():
    """On ``low`` from 120 km/h the leading axle's true slide stays near ``k * s_B`` (above 30 km/h).

    (Trailing axles run on rail the leading ones have cleaned: their full brake
    force may not reach the target slide, and +3 is then the right level.)
    """
    plant = Plant.build([RunSpec(v0_kmh=120, condition="low")])
    plant.reset()
    ctrl = make("oracle")
    ctrl.reset(1, 4)
    ratios = []
    for _ in range(600):
        if plant.done.all() or plant.v[0] < 30 / 3.6:
            break
        lv = ctrl.act(EcuObs.from_plant(plant, privileged=True))
        if plant.t[0] > 5.0:
            ratios.append(plant.slide[0, 0] / ctrl.target[0, 0])
        plant.step(lv)
    r = np.array(ratios)
    assert len(r) > 50
    assert np.median(np.abs(r - 1.0)) < 0.3


@lru_cache(maxsize=1)
def stops():
    """Stopping distance, lock above 30 km/h and time with slide speed above 30 km/h on low and very_low."""
    runs = [RunSpec(v0_kmh=120, condition="low"), RunSpec(v0_kmh=120, condition="very_low")]
    out = {}
    for name in ("none", "msg1", "fuzzy", "oracle"):
        tot = rollout(Plant.build(runs), make(name))
        out[name] = (tot.stop_m, tot.lock30_s.max(axis=1), tot.slide_hi_s.max(axis=1))
    return out


PROTECTION_S = 1.0  # [s] per axle: longest time with slide speed above 30 km/h a protected stop may have


@pytest.mark.parametrize("j,cond", [(0, "low"), (1, "very_low")])
def test_tuned_oracle_stops_shortest_among_protected_stops(j, cond):
    """The tuned oracle stops at least as short as every baseline that protects the wheels as well as it does.

    Wheel protection: no lock above 30 km/h (suite.md §2) and the slide speed
    ``v - omega r`` above 30 km/h (tread damage, Barna §2, suite.md §3) for
    at most :data:`PROTECTION_S` per axle, or for no longer than the oracle
    itself (the tuned oracle trades a few seconds of it on ``very_low`` for
    distance, as the tuning score lets it: docs/baselines.md).  The oracle
    never locks.  On ``very_low`` sliding deep burns through the contaminant, so
    locked wheels, or a controller that lets its wheels slide at 60 km/h below
    the vehicle for tens of seconds, can stop shorter: that is physics, and the
    protection limit is what rules such a stop out (our reading of the issue's
    "the lock criterion is what rules it out", extended to the slide speed
    that the suite reports).  The test fails if a baseline stops shorter than
    the oracle while protecting its wheels.
    """
    s = stops()
    stop, lock, hi = s["oracle"][0][j], s["oracle"][1][j], s["oracle"][2][j]
    assert lock == 0.0
    limit = max(PROTECTION_S, hi)
    info = (cond, {k: tuple(round(float(x[j]), 1) for x in v) for k, v in s.items()})
    protected = []
    for other in ("msg1", "fuzzy"):
        if s[other][1][j] == 0.0 and s[other][2][j] <= limit:
            protected.append(other)
            assert stop <= s[other][0][j] + 1e-6, info
    if cond == "low":
        assert protected == ["msg1", "fuzzy"], info  # on low both baselines protect the wheels
        assert stop < s["none"][0][j]  # locked wheels are longer on low


def _drive(runs, ctrl: Oracle, cycles: int, each) -> None:
    """Brake ``runs`` with ``ctrl`` for up to ``cycles`` ECU cycles, calling ``each(obs, plant)`` after every act."""
    plant = Plant.build(runs)
    plant.reset()
    ctrl.reset(len(runs), 4)
    for _ in range(cycles):
        if plant.done.all():
            break
        obs = EcuObs.from_plant(plant, privileged=True)
        lv = ctrl.act(obs)
        each(obs, plant)
        plant.step(lv)


def test_slide_speed_cap_bounds_the_target_and_is_off_at_zero():
    """With ``v_cap_kmh`` the target's slide speed ``v * target`` never exceeds the cap; 0 leaves the target."""
    from dataclasses import replace

    runs = [RunSpec(v0_kmh=160, condition="low"), RunSpec(v0_kmh=160, condition="very_low")]
    base = make("oracle").params
    seen = {}
    for cap in (0.0, 12.0):
        ctrl = Oracle(replace(base, v_cap_kmh=cap))
        targets = []

        def each(obs, _plant, c=ctrl, t=targets):
            t.append(c.target * np.maximum(obs.v, 1.0)[:, None] * 3.6)  # [km/h]

        _drive(runs, ctrl, 300, each)
        seen[cap] = np.array(targets)
    assert seen[12.0].max() <= 12.0 + 1e-9
    assert seen[0.0].max() > 12.0  # uncapped, the target's slide speed goes above the cap at 160 km/h


def test_reference_axle_keeps_the_ecu_reference_nearer_the_vehicle_speed():
    """``r_ref < 1`` lowers only the target of the axle the ECU measures fastest; the reference stays nearer.

    On low-adhesion stops the ECU's reference speed then stays nearer the true speed than with ``r_ref = 1``.
    """
    from dataclasses import replace

    runs = [RunSpec(v0_kmh=160, condition="low"), RunSpec(v0_kmh=120, condition="very_low")]
    base = replace(make("oracle").params, v_cap_kmh=25.0)
    drift, ratio_seen = {}, []
    for r in (1.0, 0.3):
        ctrl, full = Oracle(replace(base, r_ref=r)), Oracle(base)
        full.reset(2, 4)
        d = []

        def each(obs, plant, ctrl=ctrl, full=full, r=r, d=d):
            full.act(obs)
            if r != 1.0:
                rows, fastest = np.arange(2), np.argmax(obs.v_meas, axis=1)
                ratio_seen.append(ctrl.target[rows, fastest] / full.target[rows, fastest])
                others = np.ones_like(ctrl.target, dtype=bool)
                others[rows, fastest] = False
                assert np.array_equal(ctrl.target[others], full.target[others])
            d.append(np.where(plant.done, 0.0, plant.v - plant.v_ref))

        _drive(runs, ctrl, 1500, each)
        drift[r] = np.mean(d)
    assert np.allclose(ratio_seen, 0.3)
    assert drift[0.3] < 0.6 * drift[1.0], drift  # [m/s] mean v - v_ref
