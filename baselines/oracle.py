"""Reference (oracle) controller: regulates each axle's true slide to ``k * s_B`` (docs/baselines.md, `oracle`).

How we read the source: the reference controllers of Barna §6.3
(figs. 22-23) take two signals a real WSP never has, the true vehicle speed
``v_T`` and the optimal relative slide ``s_B`` of the current adhesion curve,
and regulate the slide to it with the seven levels.  Ours, per axle and ECU
cycle, from the privileged fields of :class:`envs.model.ecu.EcuObs`:

- ``s_B`` = the slide of the peak of the Polach curve (model.md §6,
  :func:`polach_psi`, the plant's law) at the axle's current friction
  coefficient ``mu_i`` (after adhesion recovery), the true speed ``v`` and the
  axle load ``Q_i`` (:func:`peak_slide`: golden-section search in ``log s``);
- the target ``s* = k * s_B``: with adhesion recovery on, sliding beyond the
  peak cleans the rail and shortens the stop (the HIL-WSP rig paper §3.3 fig. 10), so
  ``k`` is tuned, well above 1;
- a cleaning floor (ours, off at ``c_E = 0``): on very low adhesion
  ``k * s_B`` dissipates too little to clean the rail (model.md §7: a
  steady dissipation ``e = psi Q s`` conditions the wheel to ``e * t_rest``,
  which must pass ``E_min``), so the target is
  ``max(k * s_B, c_E * E_min / (t_rest * psi_B * Q))`` with the nominal
  ``E_min``, ``t_rest`` (:class:`envs.model.params.RecoveryParams`), capped at
  :data:`S_TARGET_MAX`;
- the law (ours): relative error ``err = (s - s*) / s*`` of the true slide
  ``s``, level ``= clip(rint(-(kp * err + kd * (err - err_prev))), -3, 3)``.
  The level is a pressure rate, so ``kp`` acts as the integral gain of a PI
  on pressure and ``kd`` as its proportional gain.  With ``kp >= 3`` an axle
  far below its target gets +3: the oracle is silent on dry rail.

Constants that are ours: the law, the floor, ``kp``, ``kd``, ``c_E`` and ``k`` (all tuned by
:mod:`baselines.tune`, ``baselines/data/tuned.json``) and the search bracket.
The Polach contact constants are those of :class:`envs.model.params.AdhesionParams`
(the oracle knows the plant; pass others if the plant's differ).

>>> round(float(peak_slide(np.array([120 / 3.6]), np.array([0.08]), np.array([117_680.0]))[0]), 4)
0.033
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit, prange

from envs.model import jit_cache  # before any @njit: the cache's stamp covers every source
from envs.model.ecu import Controller, EcuObs
from envs.model.params import AdhesionParams, RecoveryParams
from envs.model.rail import MU_FLOOR

from .ecu import column

S_LO, S_HI = 1e-4, 0.6  # [-] bracket of the peak search
WARM_BRACKET = 1.5  # [-] factor around the previous peak of a warm-started search
S_TARGET_MAX = 0.5  # [-] the target slide never exceeds this (ours)
_GOLD = 0.5 * (math.sqrt(5.0) - 1.0)


@njit(**jit_cache.CALLED)
def polach_psi(w, v, mu, Q, c_eps, v_eps, A):
    """Adhesion coefficient ``psi`` of model.md §6 (Polach 2005; HIL-bench 2020, eq. 8) at slip velocity ``w`` [m/s].

    The same law as the plant's :func:`envs.model.kernel.polach` (written here
    again so that the oracle does not depend on the kernel's call signature;
    ``tests/baselines/test_oracle.py`` checks it against the plant's own ``psi``).
    """
    s = w / max(v, v_eps)
    kA = min(max(2.8 * mu - 0.54, 0.30), 1.00)
    kS = min(max(1.2 * mu - 0.26, 0.10), 0.40)
    B = min(max(1.6 * mu - 0.28, 0.20), 0.60)
    f = mu * ((1.0 - A) * math.exp(-B * abs(w)) + A)
    eps = c_eps * abs(s) / (Q * f)
    ke = kA * eps
    g = ke / (1.0 + ke * ke) + math.atan(kS * eps)
    sgn = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
    return sgn * (2.0 / math.pi) * f * g


@njit(**jit_cache.CALLED)
def _golden(vk, v, mu, Q, c_eps, v_eps, A, lo, hi, iters):
    """Golden-section maximum of psi over ``log s`` in ``[lo, hi]``; returns the log-slide."""
    x1 = hi - _GOLD * (hi - lo)
    x2 = lo + _GOLD * (hi - lo)
    f1 = polach_psi(math.exp(x1) * vk, v, mu, Q, c_eps, v_eps, A)
    f2 = polach_psi(math.exp(x2) * vk, v, mu, Q, c_eps, v_eps, A)
    for _ in range(iters):
        if f1 < f2:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + _GOLD * (hi - lo)
            f2 = polach_psi(math.exp(x2) * vk, v, mu, Q, c_eps, v_eps, A)
        else:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - _GOLD * (hi - lo)
            f1 = polach_psi(math.exp(x1) * vk, v, mu, Q, c_eps, v_eps, A)
    return 0.5 * (lo + hi)


@njit(parallel=True, **jit_cache.CALLED)
def _peak_slide(v, mu, Q, prev, c_eps, v_eps, A, iters):
    fv, fm, fq, fp = v.ravel(), mu.ravel(), Q.ravel(), prev.ravel()
    out = np.empty(fv.size)
    psi = np.empty(fv.size)
    full_lo, full_hi = math.log(S_LO), math.log(S_HI)
    width = math.log(WARM_BRACKET)
    for k in prange(fv.size):
        vk = max(fv[k], v_eps)
        x = 0.0
        ok = False
        if fp[k] > 0.0:  # warm start: a narrow bracket around the previous peak
            c = math.log(fp[k])
            lo, hi = max(c - width, full_lo), min(c + width, full_hi)
            x = _golden(vk, fv[k], fm[k], fq[k], c_eps, v_eps, A, lo, hi, iters // 2)
            ok = (x - lo) > 0.02 * width and (hi - x) > 0.02 * width
        if not ok:
            x = _golden(vk, fv[k], fm[k], fq[k], c_eps, v_eps, A, full_lo, full_hi, iters)
        out[k] = math.exp(x)
        psi[k] = polach_psi(out[k] * vk, fv[k], fm[k], fq[k], c_eps, v_eps, A)
    return out.reshape(v.shape), psi.reshape(v.shape)


def peak_slide(
    v: np.ndarray,
    mu: np.ndarray,
    Q: np.ndarray,
    adhesion: AdhesionParams | None = None,
    iters: int = 30,
    prev: np.ndarray | None = None,
) -> np.ndarray:
    """Optimal relative slide ``s_B`` (peak of the Polach curve) at speed ``v`` [m/s], ``mu``, load ``Q`` [N].

    Arrays broadcast together.  A golden-section search in ``log s`` over
    ``[S_LO, S_HI]`` (30 steps: ``s_B`` to about 0.05 %); with ``prev`` (the
    last cycle's ``s_B``, 0 where unknown) it searches ``prev / WARM_BRACKET``
    to ``prev * WARM_BRACKET`` in half the steps, and falls back to the full
    bracket when the peak lies at its edge.
    """
    ad = adhesion or AdhesionParams()
    v, mu, Q = (np.ascontiguousarray(a, dtype=float) for a in np.broadcast_arrays(v, mu, Q))
    pv = np.zeros(v.shape) if prev is None else np.ascontiguousarray(np.broadcast_to(prev, v.shape), dtype=float)
    return _peak_slide(v, mu, Q, pv, ad.c_eps, ad.v_eps, ad.A, iters)[0]


def peak(
    v: np.ndarray,
    mu: np.ndarray,
    Q: np.ndarray,
    adhesion: AdhesionParams | None = None,
    iters: int = 30,
    prev: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(s_B, psi_B)``: the optimal slide as :func:`peak_slide` and the adhesion coefficient there."""
    ad = adhesion or AdhesionParams()
    v, mu, Q = (np.ascontiguousarray(a, dtype=float) for a in np.broadcast_arrays(v, mu, Q))
    pv = np.zeros(v.shape) if prev is None else np.ascontiguousarray(np.broadcast_to(prev, v.shape), dtype=float)
    return _peak_slide(v, mu, Q, pv, ad.c_eps, ad.v_eps, ad.A, iters)


@dataclass(frozen=True)
class OracleParams:
    """Free constants of the oracle (ours, tuned).  Fields may be per-row arrays."""

    k: float = 4.0  # [-] slide target as a multiple of the optimal slide s_B
    kp: float = 6.0  # [levels] per unit relative slide error
    kd: float = 6.0  # [levels] per unit change of the relative error per cycle
    c_E: float = 0.0  # [-] cleaning floor: the slide whose own dissipation conditions the wheel
    #                   to c_E * E_min (0: off, the plain k * s_B target of docs/baselines.md, `oracle`)
    v_cap_kmh: float = 0.0  # [km/h] cap on the slide speed v * target (tread protection; 0: off, not tuned)
    r_ref: float = 1.0  # [-] the reference axle's share of the target: the axle the ECU measures fastest
    #                     aims at r_ref * target, so the ECU's reference speed stays near the vehicle's
    #                     (a teacher an ECU-only student can follow; 1: off, not tuned)

    def to_dict(self) -> dict:
        """Plain dict (JSON)."""
        return {k: float(v) for k, v in asdict(self).items()}


class Oracle(Controller):
    """Privileged reference controller (true slide, true speed, current ``mu``).

    Attributes after :meth:`act`: ``s_B`` and ``target`` (``(n, n_axles)``).
    """

    name = "oracle"
    privileged = True

    def __init__(
        self,
        params: OracleParams | None = None,
        adhesion: AdhesionParams | None = None,
        recovery: RecoveryParams | None = None,
    ):
        self.params = params or OracleParams()
        self.adhesion = adhesion or AdhesionParams()
        self.recovery = recovery or RecoveryParams()

    def reset(self, n: int, n_axles: int, seed: int | None = None) -> None:
        """Start ``n`` new runs."""
        super().reset(n, n_axles, seed)
        p = self.params
        self._k = [column(v, n) for v in (p.k, p.kp, p.kd, p.c_E)]
        self._v_cap = column(p.v_cap_kmh, n)
        self._r_ref = column(p.r_ref, n)
        self.err = np.zeros((n, n_axles))
        self.s_B = np.zeros((n, n_axles))
        self.fresh = np.ones(n, dtype=bool)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the runs in ``mask``."""
        self.fresh |= np.asarray(mask, dtype=bool)

    def act(self, obs: EcuObs) -> np.ndarray:
        """Levels that drive the true slide towards ``k * s_B``."""
        if obs.slide is None:
            raise ValueError("the oracle needs privileged observations (EcuObs.from_plant(..., privileged=True))")
        k, kp, kd, c_E = self._k
        # before the first physics step the plant reports mu = 0: any positive mu does (slide is 0, err = -1)
        mu = np.maximum(obs.mu, MU_FLOOR)
        self.s_B, psi_B = peak(
            np.broadcast_to(obs.v[:, None], mu.shape),
            mu,
            obs.load,
            self.adhesion,
            prev=np.where(self.fresh[:, None], 0.0, self.s_B),
        )
        rc = self.recovery
        s_clean = c_E * rc.E_min / (rc.t_rest * np.maximum(psi_B, 1e-6) * obs.load)  # e = psi Q s, E_own = e t_rest
        self.target = np.minimum(np.maximum(k * self.s_B, s_clean), S_TARGET_MAX)
        cap = self._v_cap / 3.6 / np.maximum(obs.v, 1.0)[:, None]  # the relative slide of v_cap at this speed
        self.target = np.where(self._v_cap > 0.0, np.minimum(self.target, cap), self.target)
        norm = self.target  # the error is relative to the axle's own target, the reference axle's too
        if np.any(self._r_ref != 1.0):  # the reference axle: the one that sets max_i v_meas, as the ECU's v_ref does
            fastest = np.arange(obs.n_axles)[None, :] == np.argmax(obs.v_meas, axis=1)[:, None]
            self.target = np.where(fastest, self._r_ref * self.target, self.target)
        err = (obs.slide - self.target) / norm
        d = np.where(self.fresh[:, None], 0.0, err - self.err)
        self.err = err
        self.fresh[:] = False
        u = -(kp * err + kd * d)
        return np.clip(np.rint(u), -3, 3).astype(np.int64)
