"""Fuzzy PI: the precomputed control surface against an independent slow Mamdani evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from baselines import fuzzy

NAMES = ["NB", "NM", "NS", "ZE", "PS", "PM", "PB"]


def tri(x, a, b, c):
    """Triangle with feet ``a, c`` and peak ``b`` (scalars or arrays ``x``)."""
    x = np.asarray(x, float)
    left = np.where(b > a, (x - a) / (b - a + 1e-300), 1.0)
    right = np.where(c > b, (c - x) / (c - b + 1e-300), 1.0)
    return np.clip(np.minimum(left, right), 0.0, 1.0)


# Inputs: seven terms on [-1, 1], outer ones as shoulders (inputs are clipped first).
IN_TERMS = {
    name: (-1.0 + (2.0 / 6.0) * (k - 1), -1.0 + (2.0 / 6.0) * k, -1.0 + (2.0 / 6.0) * (k + 1))
    for k, name in enumerate(NAMES)
}
# Output: seven terms centred at the levels -3..3.
OUT_TERMS = {name: (k - 4.0, k - 3.0, k - 2.0) for k, name in enumerate(NAMES)}
# Mac Vicar-Whelan: the output term of (e term i, de term j) is i + j - 3, saturated.
RULES = [(NAMES[i], NAMES[j], NAMES[min(max(i + j - 3, 0), 6)]) for i in range(7) for j in range(7)]
U = np.linspace(-3.0, 3.0, 3001)  # a finer output grid than the module's


OUT_MF = {name: tri(U, *abc) for name, abc in OUT_TERMS.items()}


def tri1(x: float, a: float, b: float, c: float) -> float:
    """Scalar triangle membership (shoulder where a foot coincides with the peak)."""
    if x <= a:
        return 1.0 if a == b else 0.0
    if x >= c:
        return 1.0 if b == c else 0.0
    return (x - a) / (b - a) if x < b else (c - x) / (c - b)


def reference(e: float, de: float) -> float:
    """Slow Mamdani: min AND, min implication, max aggregation, centroid on a fine grid (scalar inputs)."""
    e, de = min(max(e, -1.0), 1.0), min(max(de, -1.0), 1.0)
    strength = dict.fromkeys(NAMES, 0.0)
    for te, tde, tout in RULES:  # rule by rule, scalar
        w = min(tri1(e, *IN_TERMS[te]), tri1(de, *IN_TERMS[tde]))
        strength[tout] = max(strength[tout], w)
    agg = np.zeros_like(U)
    for tout, w in strength.items():
        if w > 0.0:
            agg = np.maximum(agg, np.minimum(w, OUT_MF[tout]))
    return float(np.trapezoid(agg * U, U) / np.trapezoid(agg, U))


def ref_level(e: float, de: float) -> int:
    """Return the reference level: the centroid rounded to the nearest of -3..3."""
    return int(np.clip(np.floor(reference(e, de) + 0.5), -3, 3))


def test_rule_base_is_mac_vicar_whelan():
    """Spot checks of the rule table: diagonal ZE, corners NB/PB, saturation."""
    r = fuzzy.rule_table()
    assert r[3, 3] == 3 and r[0, 0] == 0 and r[6, 6] == 6 and r[0, 6] == 3 and r[1, 0] == 0 and r[6, 5] == 6
    assert all(r[i, j] == min(max(i + j - 3, 0), 6) for i in range(7) for j in range(7))


def test_surface_equals_reference_at_every_grid_point():
    """Identical levels at all GRID x GRID points of the precomputed surface."""
    g = np.linspace(-1.0, 1.0, fuzzy.GRID)
    surf = fuzzy.surface()
    ref = np.array([[ref_level(x, y) for y in g] for x in g])
    assert surf.shape == ref.shape
    bad = np.argwhere(surf != ref)
    assert bad.size == 0, f"{len(bad)} grid points differ, e.g. {bad[:5].tolist()}"


def test_lookup_between_grid_points_within_one_level():
    """Off the grid the nearest-point lookup is never more than one level from the reference."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(-1.1, 1.1, size=(400, 2))
    got = fuzzy.lookup(pts[:, 0], pts[:, 1])
    ref = np.array([ref_level(x, y) for x, y in pts])
    assert np.abs(got - ref).max() <= 1
    assert (got == ref).mean() > 0.9


def test_vectorised_mamdani_matches_reference_crisp_output():
    """The module's crisp output agrees with the reference to the grid resolution."""
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1.0, 1.0, size=(50, 2))
    got = fuzzy.mamdani(pts[:, 0], pts[:, 1])
    ref = np.array([reference(x, y) for x, y in pts])
    assert np.abs(got - ref).max() < 2e-3


def test_controller_directions():
    """Large slide vents (U3), no slide with a target fills (P3), on target and steady holds (H)."""
    from envs.model.ecu import EcuObs

    p = fuzzy.FuzzyParams(e_scale=5.0, de_scale=1.0, c_t=5.0, q_t=0.0)
    ctrl = fuzzy.Fuzzy(p)
    ctrl.reset(3, 1)
    v = 30.0
    sig = np.array([20.0, 0.0, 5.0])  # [km/h] slide
    obs = EcuObs(
        t=np.zeros(3),
        v_ref=np.full(3, v),
        v_meas=(v - sig / 3.6)[:, None],
        acc=np.zeros((3, 1)),
        sigma_kmh=sig[:, None],
        level=np.full((3, 1), 3),
        phase=np.zeros((3, 1), int),
        demand=np.ones(3),
        done=np.zeros(3, bool),
    )
    assert ctrl.act(obs)[:, 0].tolist() == [-3, 3, 0]


@pytest.mark.parametrize("x,y", [(-1.0, -1.0), (1.0, 1.0), (0.01, 0.01), (-0.5, 0.5)])
def test_surface_symmetry(x, y):
    """The system is odd: level(-x, -y) = -level(x, y)."""
    assert int(fuzzy.lookup(np.array(x), np.array(y))) == -int(fuzzy.lookup(np.array(-x), np.array(-y)))


# --- the activation logic (baselines.ecu.SlideActivation) ------------------------------------------------------

from baselines.ecu import SlideActivation  # noqa: E402

T_C = 0.1  # [s] ECU cycle


def _drive(act, sigma, acc, v_kmh=100.0):
    """Feed per-cycle (n_cycles, n_axles) slide and acceleration to a fresh one-vehicle activation."""
    sigma, acc = np.atleast_2d(sigma), np.atleast_2d(acc)
    act.reset(1, sigma.shape[1])
    on = []
    for k in range(sigma.shape[0]):
        a, _ = act.update(sigma[k][None, :], acc[k][None, :], np.array([v_kmh]), np.array([(k + 1) * T_C]))
        on.append(a[0].copy())
    return np.array(on)


def test_activation_triggers_on_a_slide_step_and_releases_after_quiet():
    """A step in slide above the threshold activates the axle that cycle; quiet for t_release releases it."""
    act = SlideActivation(c_on=2.0, q_on=0.03, a_on=-3.0, t_release=1.0)
    n = 40
    sigma = np.zeros((n, 2))
    sigma[10:15, 1] = 5.0  # 5 km/h > max(2, 0.03 * 100) = 3 km/h on axle 1, for 0.5 s
    acc = np.full((n, 2), -1.2)
    on = _drive(act, sigma, acc)
    assert not on[:10].any() and not on[:, 0].any()
    assert on[10:15, 1].all()
    # quiet from cycle 15: after 10 quiet cycles (1.0 s) the axle is passive again
    quiet_cycles = np.flatnonzero(~on[15:, 1])
    assert quiet_cycles[0] == 9, on[:, 1]  # active during cycles 15..23 (0.9 s quiet), passive at 24
    assert not on[24:, 1].any()


def test_activation_triggers_on_deceleration_and_a_short_break_restarts_the_quiet_time():
    """A deceleration below a_on activates; one non-quiet cycle restarts the quiet count."""
    act = SlideActivation(c_on=2.0, q_on=0.03, a_on=-3.0, t_release=1.0)
    acc = np.full((40, 1), -1.0)
    acc[5] = -4.0
    acc[12] = -3.5  # 7 quiet cycles, then another slide sign
    on = _drive(act, np.zeros((40, 1)), acc)[:, 0]
    assert not on[:5].any() and on[5:12].all()
    assert on[12:22].all() and not on[23:].any()


def test_activation_stays_passive_under_the_sensor_noise():
    """Noise of the size the speed sensor makes (0.05 km/h per 10 ms sample) never activates an axle.

    The ECU's speed is a 10 ms sample, its acceleration the difference of two over one
    cycle: a std of 0.05 km/h on the speed gives sqrt(2) * 0.05 / 3.6 / 0.1 = 0.2 m/s^2
    on the acceleration.  Over 30 minutes of cycles at four sigma and more the thresholds
    of the tuned fuzzy controller must not be crossed.
    """
    from baselines.registry import load_params

    p = load_params("fuzzy")
    act = SlideActivation(p.c_on, p.q_on, p.a_on, p.t_release)
    rng = np.random.default_rng(5)
    n, nax = 18_000, 4
    v_noise = 0.05 * rng.standard_normal((n + 1, nax))  # [km/h] one sample per cycle and axle
    sigma = v_noise.max(axis=1, keepdims=True)[1:] - v_noise[1:]  # v_ref follows the fastest axle
    acc = -1.5 + np.diff(v_noise, axis=0) / 3.6 / T_C  # [m/s^2] a dry braking's deceleration plus noise
    for v_kmh in (20.0, 120.0):
        assert not _drive(act, sigma, acc, v_kmh).any()
    assert _drive(act, sigma + max(p.c_on, p.q_on * 120.0) + 0.1, acc, 120.0).any()  # the same, shifted, does


def test_fuzzy_passive_axles_brake_plainly_and_active_ones_regulate():
    """On ``low`` the tuned fuzzy controller activates and vents; before the first slide it commands +3."""
    from baselines.registry import make
    from envs.model.plant import RunSpec
    from envs.model.run import simulate

    tr = simulate(RunSpec(v0_kmh=120, condition="low"), controller=make("fuzzy"))[0]
    first = int(np.flatnonzero((tr.level < 3).any(axis=1))[0])
    assert first > 0 and (tr.level[:first] == 3).all()
    assert tr.vent_slots.sum() > 0


def _ecu_obs(t: float, v_ref: float, v_axles, acc=None):
    from envs.model.ecu import EcuObs

    v = np.asarray(v_axles, float)[None, :]
    na = v.shape[1]
    return EcuObs(
        t=np.array([t]),
        v_ref=np.array([v_ref]),
        v_meas=v,
        acc=np.zeros((1, na)) if acc is None else np.asarray(acc, float)[None, :],
        sigma_kmh=(v_ref - v) / fuzzy.KMH,
        level=np.full((1, na), 3),
        phase=np.zeros((1, na), int),
        demand=np.ones(1),
        done=np.zeros(1, bool),
    )


def _fuzzy(**kw):
    base = dict(
        e_scale=1.0,
        de_scale=1.0,
        c_t=0.5,
        q_t=0.05,
        c_on=2.0,
        q_on=0.02,
        a_on=-3.0,
        t_release=1.0,
        a_dec=2.0,
        a_acc=0.5,
    )
    ctrl = fuzzy.Fuzzy(fuzzy.FuzzyParams(**{**base, **kw}))
    ctrl.reset(1, 4)
    return ctrl


def test_reference_axle_aims_lower_only_while_every_axle_is_active():
    """While all four axles slide, the fastest one's slide error is measured from ``r_ref`` of the target."""
    v0 = 100.0 * fuzzy.KMH
    for r_ref in (1.0, 0.25, 0.0):
        ctrl = _fuzzy(r_ref=r_ref)
        ctrl.act(_ecu_obs(0.0, v0, [v0] * 4))
        # cycle 2: every axle 8-14 km/h below the reference (all activate), axle 2 the fastest
        sig = np.array([12.0, 14.0, 8.0, 10.0])
        ctrl.act(_ecu_obs(0.1, v0, v0 - sig * fuzzy.KMH))
        assert ctrl.active.all()
        v_ref = ctrl.ref.v[0] / fuzzy.KMH
        target = max(0.5, 0.05 * v_ref)
        sigma = v_ref - (v0 / fuzzy.KMH - sig)
        expect = target - sigma
        expect[2] = r_ref * target - sigma[2]
        np.testing.assert_allclose(ctrl.e[0], expect, rtol=0, atol=1e-9)
    # three of four active: nobody is the reference axle, every target the same
    ctrl = _fuzzy(r_ref=0.0)
    ctrl.act(_ecu_obs(0.0, v0, [v0] * 4))
    sig = np.array([12.0, 14.0, 0.0, 10.0])
    ctrl.act(_ecu_obs(0.1, v0, v0 - sig * fuzzy.KMH))
    assert ctrl.active.tolist() == [[True, True, False, True]]
    target = max(0.5, 0.05 * ctrl.ref.v[0] / fuzzy.KMH)
    np.testing.assert_allclose(ctrl.e[0], target - (ctrl.ref.v[0] / fuzzy.KMH - (v0 / fuzzy.KMH - sig)), atol=1e-9)


@pytest.mark.parametrize("a_lost", [0.0, 0.5])
def test_lost_reference_falls_at_a_lost_while_every_axle_is_active(a_lost):
    """Every axle far below the reference: it falls at ``a_lost`` per second (``a_dec`` when 0), not at ``a_dec``."""
    v0 = 100.0 * fuzzy.KMH
    ctrl = _fuzzy(a_lost=a_lost)
    ctrl.act(_ecu_obs(0.0, v0, [v0] * 4))
    ctrl.act(_ecu_obs(0.1, v0, [v0 - 5.0] * 4))  # all slide by 18 km/h: activated this cycle, a_dec still
    assert ctrl.active.all()
    np.testing.assert_allclose(ctrl.ref.v[0], v0 - 2.0 * 0.1, atol=1e-12)
    for k in range(2, 7):
        ctrl.act(_ecu_obs(0.1 * k, v0, [v0 - 5.0] * 4))
    fall = a_lost if a_lost > 0 else 2.0
    np.testing.assert_allclose(ctrl.ref.v[0], v0 - 2.0 * 0.1 - fall * 0.5, atol=1e-9)
    # three of four axles active (k_passive = 1): lost too; two of four: the reference follows a_dec
    for n_sliding, expect in ((3, fall), (2, 2.0)):
        ctrl = _fuzzy(a_lost=a_lost)
        ctrl.act(_ecu_obs(0.0, v0, [v0] * 4))
        v = np.array([v0 - 5.0] * n_sliding + [v0 - 0.3] * (4 - n_sliding))  # the rest within 0.4 km/h: passive
        ctrl.act(_ecu_obs(0.1, v0, v))
        assert ctrl.active.sum() == n_sliding
        v_1 = ctrl.ref.v[0]
        ctrl.act(_ecu_obs(0.2, v0, v - 1.0))
        np.testing.assert_allclose(v_1 - ctrl.ref.v[0], expect * 0.1, atol=1e-9)


def test_tuned_fuzzy_keeps_a_true_reference_on_a_very_low_rail():
    """On EN5's rail at 120 km/h the tuned fuzzy controller's own reference stays within 20 km/h of the vehicle's.

    Without the two rules (``a_lost = 0``, ``r_ref = 1``, the rest as tuned) the same constants let it
    fall far below: that is what locked the axles of a fuzzy controller with a large slide target.
    """
    from dataclasses import replace

    from baselines.registry import load_params
    from envs.model.plant import RunSpec
    from envs.model.run import simulate

    class Recording(fuzzy.Fuzzy):
        privileged = True  # only to log the true speed beside the controller's own reference

        def act(self, obs):
            out = super().act(obs)
            self.log.append((float(obs.v[0]), float(self.ref.v[0])))
            return out

    gaps = []
    for p in (load_params("fuzzy"), replace(load_params("fuzzy"), a_lost=0.0, r_ref=1.0)):
        ctrl = Recording(p)
        ctrl.log = []
        tr = simulate(RunSpec(v0_kmh=120, condition="very_low"), controller=ctrl)[0]
        v, v_ref = np.array(ctrl.log).T
        moving = v > 30.0 * fuzzy.KMH
        assert moving.sum() > 100
        gaps.append(float(((v - v_ref)[moving] / fuzzy.KMH).max()))
    assert tr is not None and gaps[0] < 20.0 < 50.0 < gaps[1], gaps  # measured: 14 and 86 km/h
