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
IN_TERMS = {name: (-1.0 + (2.0 / 6.0) * (k - 1), -1.0 + (2.0 / 6.0) * k, -1.0 + (2.0 / 6.0) * (k + 1))
            for k, name in enumerate(NAMES)}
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
    from baselines.base import EcuObs
    p = fuzzy.FuzzyParams(e_scale=5.0, de_scale=1.0, c_t=5.0, q_t=0.0)
    ctrl = fuzzy.Fuzzy(p)
    ctrl.reset(3, 1)
    v = 30.0
    sig = np.array([20.0, 0.0, 5.0])  # [km/h] slide
    obs = EcuObs(t=np.zeros(3), v_ref=np.full(3, v), v_meas=(v - sig / 3.6)[:, None], acc=np.zeros((3, 1)),
                 sigma_kmh=sig[:, None], level=np.full((3, 1), 3), phase=np.zeros((3, 1), int),
                 demand=np.ones(3), done=np.zeros(3, bool))
    assert ctrl.act(obs)[:, 0].tolist() == [-3, 3, 0]


@pytest.mark.parametrize("x,y", [(-1.0, -1.0), (1.0, 1.0), (0.01, 0.01), (-0.5, 0.5)])
def test_surface_symmetry(x, y):
    """The system is odd: level(-x, -y) = -level(x, y)."""
    assert int(fuzzy.lookup(np.array(x), np.array(y))) == -int(fuzzy.lookup(np.array(-x), np.array(-y)))
