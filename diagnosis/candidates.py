"""The candidate library: for each effect of model.md §9, a few fittable parameters with physical bounds.

Each :class:`Candidate` maps a parameter vector ``theta`` (inside its box) to
the effect's parameter object of :mod:`envs.model.effect_params`.  Bounds use or
narrow :data:`envs.model.effect_params.RANGES` where it has them, and stay in the
physical range where it has none; every other parameter keeps its default.

- ``adhesion_recovery``: ``t_rest`` 1.5-6 s and ``E_lim`` 3-15 kJ/m; the
  clean-rail friction ``mu_max`` and the restoration factor of each run of
  unknown condition are its nuisance (:mod:`diagnosis.nuisance`), as when the
  base model has recovery: a campaign's rails need not share one clean rail
  (with one ``mu_max`` for the campaign the fit could not reach a run whose
  rail cleaned to another, docs/diagnosis.md);
- ``load_transfer``: the carbody's centre-of-gravity height ``h_gc``
  1.3-2.3 m and the carbody-bogie pivot height ``h_b`` 0.6-1.1 m, the two
  heights that set the transfer (HIL-WSP rig eq. 1): between the bogies
  ``m_c a (h_gc - h_b) / i``, within a bogie ``(2 T h_b + m_b a (h_gb - h_b)) / p``,
  where the rail force term ``2 T h_b`` is ~10 times the bogie-mass term, so
  ``h_gb`` (default 0.6 m) is left alone: fitted, it could move the
  within-bogie transfer by only ~5 %;
- ``pad_friction``: the amplitudes ``amp_low`` and ``amp_high`` 0-2.5 of the
  library's speed shape below and above 120 km/h (``speed_factor = 1 + amp
  (default - 1)``: 1 is the default table, 0 a constant ``mu_p``; the
  factor at 120 km/h stays 1, so a pure level change of the brake force is
  *not* reachable) and ``hot_per_MJ`` 0-0.03.  Two amplitudes, because the
  low-speed rise of a pad's friction and its high-speed fall are of
  independent size (Pugi 2013 fig. 13 shows the curve, not a law tying them);
  with one, the fit has to trade the high-speed part that decides a 160 km/h
  dry stop against the low-speed part that decides wet modulation, and the
  hot-pad term then compensates along a valley;
- ``pneumatic_lag``: ``dead_time_s`` 0-60 ms (whole ms), ``b_crit`` 0.2-0.6,
  ``relay_tau_s`` 0-0.5 s;
- ``lever_hysteresis``: no parameter (the band is set by ``eta``);
- ``sensor``: ``radius_error`` -2..+2 % (noise and quantisation are not
  fitted: they are not reproducible sample by sample);
- ``wheel_diameter``: one diameter per axle, 850-920 mm (worn limit to new): wheels wear axle by
  axle (EN 15595 §5.1.6 tests a worn axle against new ones), and with one diameter per bogie the
  fit could not reach two axles of a bogie that differ (a campaign with 918/878 and 904/866 mm
  closed 0.39 of its gap that way, docs/diagnosis.md);
- ``train_coupling``: ``rest_mass`` 50-800 t, ``rest_decel`` 0.5-1.6 m/s^2,
  the mode frequency 0.8-2.5 Hz (stiffness from it, 10 % damping).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from envs.model.effect_params import PadFrictionParams, effect_params
from envs.model.params import RecoveryParams

PAD_PIVOT_KMH = 120.0  # [km/h] the pad-friction shape is 1 here; its amplitudes below and above are fitted


@dataclass(frozen=True)
class Candidate:
    """One effect's fittable parameters: names, bounds, and the default point."""

    effect: str
    names: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    default: tuple[float, ...]

    @property
    def dim(self) -> int:
        """Number of fitted parameters."""
        return len(self.names)

    def clip(self, theta) -> np.ndarray:
        """``theta`` clipped into the box."""
        return np.clip(np.asarray(theta, float), self.lo, self.hi)

    def to_unit(self, theta) -> np.ndarray:
        """``theta`` scaled to ``[0, 1]^d``."""
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return (np.asarray(theta, float) - lo) / (hi - lo)

    def from_unit(self, u) -> np.ndarray:
        """Inverse of :meth:`to_unit` (clipped)."""
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return self.clip(lo + np.clip(np.asarray(u, float), 0, 1) * (hi - lo))

    def params(self, theta, m_vehicle: float = 48_000.0) -> dict:
        """``{effect: parameter object}`` for ``theta`` (empty for an effect without parameters)."""
        th = dict(zip(self.names, (float(x) for x in self.clip(theta))))
        e = self.effect
        if e == "adhesion_recovery":
            return {e: RecoveryParams(t_rest=th["t_rest"], E_lim=th["E_lim"])}
        if e == "pad_friction":
            d = PadFrictionParams()
            v = d.dv_kmh * np.arange(len(d.speed_factor))
            sf = tuple(
                1.0 + (th["amp_low"] if vk <= PAD_PIVOT_KMH else th["amp_high"]) * (s - 1.0)
                for vk, s in zip(v, d.speed_factor)
            )
            return {e: effect_params(e, {"speed_factor": sf, "hot_per_MJ": th["hot_per_MJ"]})}
        if e == "pneumatic_lag":
            return {
                e: effect_params(
                    e,
                    {
                        "dead_time_s": round(th["dead_time_s"], 3),
                        "b_crit": th["b_crit"],
                        "relay_tau_s": th["relay_tau_s"],
                    },
                )
            }
        if e == "load_transfer":
            return {e: effect_params(e, {"h_gc": th["h_gc"], "h_b": th["h_b"]})}
        if e == "sensor":
            return {e: effect_params(e, {"radius_error": th["radius_error"]})}
        if e == "wheel_diameter":
            return {e: effect_params(e, {"diameters_mm": tuple(th[n] for n in self.names)})}
        if e == "train_coupling":
            M = th["rest_mass"]
            m_eff = m_vehicle * M / (m_vehicle + M)
            k = (2 * math.pi * th["freq_hz"]) ** 2 * m_eff
            return {
                e: effect_params(
                    e, {"rest_mass": M, "k": k, "c": 2 * 0.1 * math.sqrt(k * m_eff), "rest_decel": th["rest_decel"]}
                )
            }
        return {}

    def mu_max(self, theta) -> float | None:
        """The clean-rail friction ``theta`` sets for runs of unknown condition, where it has one (else None)."""
        if "mu_max" not in self.names:
            return None
        return float(self.clip(theta)[self.names.index("mu_max")])


#: effect -> its candidate (model.md §9 order)
LIBRARY: dict[str, Candidate] = {
    "adhesion_recovery": Candidate(
        "adhesion_recovery", ("t_rest", "E_lim"), (1.5, 3000.0), (6.0, 15000.0), (3.0, 7500.0)
    ),
    "load_transfer": Candidate("load_transfer", ("h_gc", "h_b"), (1.3, 0.6), (2.3, 1.1), (1.8, 0.8)),
    "pad_friction": Candidate(
        "pad_friction", ("amp_low", "amp_high", "hot_per_MJ"), (0.0, 0.0, 0.0), (2.5, 2.5, 0.03), (1.0, 1.0, 0.01)
    ),
    "pneumatic_lag": Candidate(
        "pneumatic_lag", ("dead_time_s", "b_crit", "relay_tau_s"), (0.0, 0.2, 0.0), (0.06, 0.6, 0.5), (0.02, 0.45, 0.15)
    ),
    "lever_hysteresis": Candidate("lever_hysteresis", (), (), (), ()),
    "sensor": Candidate("sensor", ("radius_error",), (-0.02,), (0.02,), (0.0,)),
    "wheel_diameter": Candidate(
        "wheel_diameter",
        ("d1_mm", "d2_mm", "d3_mm", "d4_mm"),
        (850.0,) * 4,
        (920.0,) * 4,
        (920.0, 920.0, 885.0, 885.0),
    ),
    "train_coupling": Candidate(
        "train_coupling", ("rest_mass", "rest_decel", "freq_hz"), (5e4, 0.5, 0.8), (8e5, 1.6, 2.5), (4e5, 1.2, 1.5)
    ),
}


ROLL_MIN_KMH = 20.0  # [km/h] samples above this speed give the rolling speed ratios
ROLL_QUANTILE = 0.2  # a slide only lowers an axle's speed: the rolling ratio is a low quantile of v / v_i


def rolling_ratios(datas) -> np.ndarray | None:
    """Each axle's rolling speed ratio ``v / v_i`` (recorded vehicle over recorded axle speed), or None.

    Per run and axle the :data:`ROLL_QUANTILE` quantile of the ratio over the samples above
    :data:`ROLL_MIN_KMH` after the first 0.5 s (a slide raises the ratio, so the low quantile is the
    rolling one as long as an axle rolls a fifth of the time), then the smallest over the runs (a
    wet run may slide most of its time; the run that rolls most gives the rolling ratio).  This is
    the sub-model residual "axle-to-vehicle speed ratio while rolling" read as an estimate.
    """
    rows = []
    for d in datas:
        m = (d.v > ROLL_MIN_KMH / 3.6) & (d.t > 0.5)
        if m.sum() < 50:
            continue
        ratio = d.v[m, None] / np.maximum(d.w[m], 0.1)
        rows.append(np.quantile(ratio, ROLL_QUANTILE, axis=0))
    return np.min(np.array(rows), axis=0) if rows else None


def estimate(cand: Candidate, datas) -> np.ndarray | None:
    """A data-driven starting point of ``cand`` from the recorded signals alone (no simulation), or None.

    ``wheel_diameter``: each axle's ``d_nominal * v / v_i`` while rolling (a worn wheel turns
    faster, and the recording converts with the nominal radius); ``sensor``: ``radius_error`` from the
    mean ``v_i / v`` while rolling (the ECU, and the recording, convert with ``r (1 + radius_error)``).
    Both are :func:`rolling_ratios`; creep (0.1-0.5 % under braking) biases them slightly, so they
    enter the design as points, not as the answer.
    """
    if cand.effect not in ("wheel_diameter", "sensor") or not datas:
        return None
    q = rolling_ratios(datas)
    if q is None:
        return None
    if cand.effect == "sensor":
        return cand.clip([float(np.mean(1.0 / q)) - 1.0])
    if len(q) != cand.dim:
        return None
    d_nom = 2000.0 * datas[0].run.meta.vehicle_params().r  # [mm]
    return cand.clip(d_nom * q)


def design(cand: Candidate, n: int, seed: int) -> np.ndarray:
    """A space-filling design of ``n`` points in the candidate's box (data-independent), its default first."""
    if cand.dim == 0:
        return np.zeros((1, 0))
    if cand.dim == 1:
        pts = np.linspace(0.0, 1.0, n)[:, None]
    else:
        import warnings

        from scipy.stats import qmc

        with warnings.catch_warnings():  # balance needs a power of 2; a few points cover the box well enough
            warnings.simplefilter("ignore", UserWarning)
            pts = qmc.Sobol(cand.dim, scramble=True, seed=seed).random(n)
    th = np.array([cand.from_unit(u) for u in pts])
    return np.concatenate([np.asarray(cand.default, float)[None, :], th])
