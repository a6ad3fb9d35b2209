"""Fuzzy PI WSP: a Mamdani controller per axle (WSP Simulink model §2.5, Barna §4 and §6.3), via a control surface.

How we read the sources (docs/model.md, "Sources", names them):

- triggered every ECU cycle (Barna §4: a triggered subsystem every 100 ms);
  inputs per axle: the slide error ``e = sigma_target(v_ref) - sigma`` [km/h]
  and its first difference ``de = e(k) - e(k-1)`` [km/h per cycle] (the WSP Simulink model paper,
  §2.5: "wheels slide estimate and first order difference of wheel speeds";
  ``de`` equals ``T_c`` times the axle's acceleration relative to the
  reference speed's, plus the target's own change);
- the inputs are scaled, ``x = clip(e / e_scale, -1, 1)``,
  ``y = clip(de / de_scale, -1, 1)``, and fuzzified with seven triangular
  terms NB NM NS ZE PS PM PB centred at ``-1, -2/3, ..., 1`` (half-width 1/3;
  clipping makes the outer terms shoulders);
- rule base: Mac Vicar-Whelan (Barna §6.3; Yager & Filev 1995), output
  term ``clip(i + j - 3, 0, 6)`` for input terms ``i, j``; min for AND and for
  the implication, max for the aggregation (Mamdani);
- output: seven triangular terms centred at the levels ``-3..3`` (half-width
  1) on the universe ``[-3, 3]``, centroid defuzzification, rounded to the
  nearest level (Barna §4: "an integer in the range from -3 to 3"); the
  level is a pressure *change*, so the controller is a PI on pressure;
- activation (ours, :class:`baselines.ecu.SlideActivation`): an axle is
  passive (+3, plain braking) until its slide passes ``max(c_on, q_on * v_ref)``
  or its deceleration passes ``a_on``, and passive again after ``t_release``
  of quiet; the fuzzy block acts only on active axles and starts each
  activation with ``de = 0``.  So the controller is silent on dry rail and
  does not answer the speed sensor's noise.
- the reference speed (ours): the ECU's estimator (``max`` of the wheel
  speeds, falling at most ``a_dec``) with two rules for the moment the wheels
  stop telling the vehicle's speed.  While all axles but ``k_passive`` are
  active the reference is *lost*: it falls at ``a_lost`` (a deceleration a
  very low rail allows) instead of ``a_dec`` (which must follow a dry stop);
  and while every axle is active the fastest one, the **reference axle**,
  aims at ``r_ref`` of the slide target, so that one wheel runs near the
  vehicle's speed and brings the reference back.  The sources give the
  reference-speed subsystem (Barna, Fig. 8; the WSP Simulink model paper) but
  not these rules: both are ours, with their constants tuned.
  Without them a fuzzy controller that regulates a slide large enough to use
  the rail's adhesion (and to clean it) lets its reference fall with the
  sliding wheels and locks them on a very low rail.

Run time: :func:`surface` evaluates that Mamdani system once on a
``GRID x GRID`` grid of the scaled inputs; :class:`Fuzzy` looks the nearest
grid point up (numpy fancy indexing over the whole batch).  ``tests/baselines/test_fuzzy.py``
checks the surface against an independent slow Mamdani implementation.

Constants that are ours (the sources give none): the grid, ``e_scale``,
``de_scale``, the slide target ``sigma_target(v) = max(c_t, q_t * v)``, the
activation constants, the reference-speed slopes and the reference-axle share; all are tuned by :mod:`baselines.tune`
(``baselines/data/tuned.json``).

>>> lv = surface()
>>> lv.shape, int(lv[0, 0]), int(lv[-1, -1]), int(lv[GRID // 2, GRID // 2])
((100, 100), -3, 3, 0)
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from envs.model.ecu import Controller, EcuObs

from .ecu import KMH, RefSpeed, SlideActivation, column

GRID = 100  # grid points per scaled input on [-1, 1] (even: no grid point lies on a rounding tie)
N_OUT = 1201  # points of the output universe [-3, 3] for the centroid (step 0.005)
TERMS = ("NB", "NM", "NS", "ZE", "PS", "PM", "PB")
IN_CENTRES = np.linspace(-1.0, 1.0, 7)  # scaled-input term centres, half-width 1/3
OUT_CENTRES = np.arange(-3.0, 4.0)  # output term centres (levels), half-width 1


def rule_table() -> np.ndarray:
    """Mac Vicar-Whelan rule base: output term index ``clip(i + j - 3, 0, 6)``, shape ``(7, 7)``."""
    i, j = np.meshgrid(np.arange(7), np.arange(7), indexing="ij")
    return np.clip(i + j - 3, 0, 6)


def memberships(x: np.ndarray, centres: np.ndarray, half_width: float) -> np.ndarray:
    """Triangular membership degrees of ``x`` in each term, shape ``x.shape + (7,)``."""
    return np.clip(1.0 - np.abs(np.asarray(x)[..., None] - centres) / half_width, 0.0, 1.0)


def centroid(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Centre of gravity (trapezoidal) of the membership functions ``y[..., :]`` over the grid ``x``."""
    w = np.full(x.shape, x[1] - x[0])
    w[0] = w[-1] = 0.5 * (x[1] - x[0])
    area = (y * w).sum(axis=-1)
    return (y * (w * x)).sum(axis=-1) / np.maximum(area, 1e-300)


def mamdani(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Crisp (unrounded) output in ``[-3, 3]`` of the fuzzy system at scaled inputs ``x, y`` (same shape)."""
    x, y = np.broadcast_arrays(np.clip(np.asarray(x, float), -1, 1), np.clip(np.asarray(y, float), -1, 1))
    mx = memberships(x, IN_CENTRES, 1.0 / 3.0)  # (..., 7)
    my = memberships(y, IN_CENTRES, 1.0 / 3.0)
    fire = np.minimum(mx[..., :, None], my[..., None, :])  # (..., 7, 7) rule strengths
    rules = rule_table()
    alpha = np.stack([np.where(rules == o, fire, 0.0).max(axis=(-2, -1)) for o in range(7)], axis=-1)
    u = np.linspace(-3.0, 3.0, N_OUT)
    mu_out = memberships(u, OUT_CENTRES, 1.0)  # (N_OUT, 7)
    agg = np.zeros(x.shape + (N_OUT,))
    for o in range(7):  # min implication, max aggregation
        np.maximum(agg, np.minimum(alpha[..., o, None], mu_out[:, o]), out=agg)
    return centroid(u, agg)


@lru_cache(maxsize=1)
def _surface() -> np.ndarray:
    g = np.linspace(-1.0, 1.0, GRID)
    x, y = np.meshgrid(g, g, indexing="ij")
    out = np.empty((GRID, GRID))
    for r in range(0, GRID, 20):  # rows in chunks keep the (.., N_OUT) array small
        out[r : r + 20] = mamdani(x[r : r + 20], y[r : r + 20])
    lv = np.clip(np.rint(out), -3, 3).astype(np.int64)
    lv.setflags(write=False)
    return lv


def surface() -> np.ndarray:
    """Levels on the grid: ``surface()[i, j]`` at ``x = -1 + 2 i / (GRID-1)``, ``y`` likewise (read-only)."""
    return _surface()


def lookup(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Level at scaled inputs ``x, y`` from the nearest grid point of :func:`surface`."""
    h = 0.5 * (GRID - 1)
    i = np.rint((np.clip(x, -1.0, 1.0) + 1.0) * h).astype(np.int64)
    j = np.rint((np.clip(y, -1.0, 1.0) + 1.0) * h).astype(np.int64)
    return _surface()[i, j]


@dataclass(frozen=True)
class FuzzyParams:
    """Free constants of the fuzzy PI (all ours, all tuned).  Fields may be per-row arrays."""

    e_scale: float = 6.0  # [km/h] slide error mapped to +-1 (NB/PB)
    de_scale: float = 1.5  # [km/h per cycle] error difference mapped to +-1
    c_t: float = 3.0  # [km/h] floor of the slide target
    q_t: float = 0.06  # [-] slide target slope: sigma_target = max(c_t, q_t * v_ref)
    c_on: float = 2.0  # [km/h] floor of the activating slide (SlideActivation)
    q_on: float = 0.03  # [-] slope of the activating slide in v_ref [km/h]
    a_on: float = -3.0  # [m/s^2] circumferential deceleration that activates an axle
    t_release: float = 1.0  # [s] quiet time before an active axle is passive again
    a_dec: float = 2.0  # [m/s^2] reference-speed estimator, model.md §10
    a_acc: float = 0.5  # [m/s^2]
    a_lost: float = 0.0  # [m/s^2] the reference's fall while the axles slide (0: a_dec, none of its own)
    r_ref: float = 1.0  # [-] the reference axle's share of the slide target while every axle is active (1: none)

    def to_dict(self) -> dict:
        """Plain dict (JSON)."""
        return {k: float(v) for k, v in asdict(self).items()}


class Fuzzy(Controller):
    """Mamdani fuzzy PI WSP per axle, run time by the precomputed control surface.

    Attributes after :meth:`act`: ``e`` and ``de`` [km/h, km/h per cycle],
    ``active`` (the axles the fuzzy block drives this cycle).
    """

    name = "fuzzy"
    #: the reference counts as lost (it falls at ``a_lost``) while all axles but this many are active:
    #: one passive axle on a very low rail slides as well, at full pressure, and drags the reference down
    k_passive = 1

    def __init__(self, params: FuzzyParams | None = None):
        self.params = params or FuzzyParams()
        _surface()

    def reset(self, n: int, n_axles: int, seed: int | None = None) -> None:
        """Start ``n`` new runs."""
        super().reset(n, n_axles, seed)
        p = self.params
        self.ref = RefSpeed(p.a_dec, p.a_acc)
        self.ref.reset(n)
        self._k = [column(v, n) for v in (p.e_scale, p.de_scale, p.c_t, p.q_t, p.r_ref)]
        a_lost, a_dec = column(p.a_lost, n)[:, 0], column(p.a_dec, n)[:, 0]
        self._a_lost = np.where(a_lost > 0.0, np.minimum(a_lost, a_dec), a_dec)
        self.activation = SlideActivation(p.c_on, p.q_on, p.a_on, p.t_release)
        self.activation.reset(n, n_axles)
        self.e = np.zeros((n, n_axles))
        self.de = np.zeros((n, n_axles))
        self.active = np.zeros((n, n_axles), dtype=bool)
        self.fresh = np.ones(n, dtype=bool)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the runs in ``mask``."""
        m = np.asarray(mask, dtype=bool)
        self.ref.reset_some(m)
        self.activation.reset_some(m)
        self.fresh |= m

    def act(self, obs: EcuObs) -> np.ndarray:
        """Levels from the control surface at the scaled slide error and its difference; +3 where passive."""
        e_scale, de_scale, c_t, q_t, r_ref = self._k
        # while all axles but k_passive were active last cycle no wheel shows the vehicle's speed: the
        # reference falls at a_lost (a plausible deceleration on a low rail), not at a_dec
        lost = (self.active.sum(axis=1) >= self.active.shape[1] - self.k_passive) & ~self.fresh
        v_ref = self.ref.update(obs, np.where(lost, self._a_lost, self.ref.dec))
        sigma = (v_ref[:, None] - obs.v_meas) / KMH
        active, new = self.activation.update(sigma, obs.acc, v_ref / KMH, obs.t)
        target = np.maximum(c_t, q_t * (v_ref[:, None] / KMH))
        # the reference axle: while every axle is active, the fastest one (the one that sets v_ref) aims at
        # r_ref of the target, so that one wheel stays near the vehicle's speed and the reference stays true
        fastest = np.arange(obs.v_meas.shape[1]) == obs.v_meas.argmax(axis=1)[:, None]
        ref_axle = fastest & active.all(axis=1, keepdims=True)
        target = np.where(ref_axle, r_ref * target, target)
        e = target - sigma
        de = np.where(self.fresh[:, None] | new, 0.0, e - self.e)
        self.e, self.de, self.active = e, de, active
        self.fresh[:] = False
        return np.where(active, lookup(e / e_scale, de / de_scale), 3).astype(np.int64)
