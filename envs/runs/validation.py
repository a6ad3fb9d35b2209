"""EN 15595 simulator validation: a simulated run against a recorded one (suite.md §4, HIL-bench 2020 §5.1).

:func:`validate` compares two :class:`envs.runs.recorded.RecordedRun` (the
simulation is turned into one with :func:`envs.runs.recorded.from_trace`, so both
sides go through the very same metric code) and returns a JSON-ready dict.
The criteria, each computed by a small function here:

- stopping distance, HIL-bench 2020 eq. 9: ``|s_real - s_sim| / s_real * 100 < 5``.
  ``s`` is :func:`envs.runs.metrics.stopping_distance` (the position at the first
  sample below 0.5 km/h, model.md §8's end of a stop test);
- speed profile, HIL-bench 2020 eq. 10: ``|v_real - v_sim| < 3 km/h`` at every
  recorded sample from brake onset (``t >= 0``) until the recorded speed first
  reaches 15 km/h; the simulated speed is interpolated linearly onto the
  recorded times (held at its last value past its end);
- amount of sliding, HIL-bench 2020 eqs. 12-14: per axle ``n`` and band,
  ``|AS_real - AS_sim| / AS_real * 100``, averaged over axles, ``< 20`` in each
  band.  An axle with ``AS_real = 0`` in a band is reported (``None``), never
  divided, and the band's mean is over the other axles; a band where no axle
  of the recording has any time is ``None`` (suite.md §4).
  **Guard (our choice; neither HIL-bench 2020 nor the EN 15595 text quoted there
  sets a floor):** small bands are noise.  Seed 000 tables 3-5 show it
  already: axles with 0.5-1 % of the braking in a band get 40-52 % errors
  on a bench that matches elsewhere, and the band means pass (18.7 %, 19.0 %)
  only because four axles are averaged; at 0.1 % (0.03 s of a 30 s braking,
  three 10 ms samples) one slide excursion decides the band.  So an axle's
  error enters the pass/fail only where its ``AS_real`` is at least
  :data:`AS_FLOOR_PCT` (0.5 % of the window, 0.15 s of a 30 s braking); every
  axle with ``AS_real > 0`` is still reported in ``as_error_pct`` and
  ``as_error_axle_pct``.  ``as_error_checked_pct`` is the per-band mean over
  the axles at or above the floor (``None`` where none is), and only it
  decides ``as_ok``.  ``as_floor_pct=0`` restores the plain HIL-bench 2020 rule;
- dry rail, HIL-bench 2020 §5.1.1 (only when the recording's condition is ``dry``
  and it is a stop test): the simulated distance within 5 % of the
  theoretical one.  **Our choice of the theory:** the target deceleration is
  the full-application brake force at ``p_max`` of the brake mode, with no
  slip, over the effective mass ``m + n J / r^2``
  (:func:`target_deceleration`); the theoretical distance
  (:func:`theoretical_distance`) integrates that deceleration switched in by
  the brake-demand and cylinder-fill lags (``tau_in``, ``T_F``, the piston
  spring offset), plus the running resistance and the gradient.  The
  resistance is not optional: at 160 km/h in P it alone changes the distance
  by 6-7 %, more than the criterion allows.

A run ``validated`` when every criterion that applies holds.
"""

from __future__ import annotations

import math

import numpy as np

from envs.model.params import G_ACC, KMH, VehicleParams
from envs.runs.metrics import AS_END_SPEED, AS_LABELS, as_bands, crossing_time, stopping_distance

DISTANCE_LIMIT_PCT = 5.0  # [%] HIL-bench 2020 eq. 9
SPEED_LIMIT_KMH = 3.0  # [km/h] HIL-bench 2020 eq. 10
AS_LIMIT_PCT = 20.0  # [%] HIL-bench 2020 eq. 14
DRY_LIMIT_PCT = 5.0  # [%] HIL-bench 2020 §5.1.1
AS_FLOOR_PCT = 0.5  # [% of the AS window] our guard: smaller AS_real shares are reported, not checked


def distance_error_pct(s_real: float, s_sim: float) -> float:
    """``|s_real - s_sim| / s_real * 100`` [%] (HIL-bench 2020 eq. 9); distances [m]."""
    return abs(s_real - s_sim) / s_real * 100.0 if s_real > 0 else float("inf")


def speed_errors_kmh(
    t_real: np.ndarray, v_real: np.ndarray, t_sim: np.ndarray, v_sim: np.ndarray, v_end: float = AS_END_SPEED
) -> tuple[np.ndarray, np.ndarray]:
    """Return recorded times [s] and ``|v_real - v_sim|`` [km/h] from onset until ``v_real`` reaches ``v_end``.

    Speeds in [m/s]; ``v_sim`` is interpolated linearly onto the recorded times.
    """
    t_end = crossing_time(t_real, v_real, v_end)
    keep = (t_real >= 0.0) & (t_real <= t_end)
    tt = t_real[keep]
    err = np.abs(v_real[keep] - np.interp(tt, t_sim, v_sim)) / KMH
    return tt, err


def as_errors(as_real: np.ndarray, as_sim: np.ndarray, floor_pct: float = AS_FLOOR_PCT) -> dict:
    """Per-axle and per-band AS errors [%] (HIL-bench 2020 eqs. 13-14) with the floor guard of the module doc.

    ``as_real``, ``as_sim``: AS(n) [%], shape ``(n_axles, n_bands)``.  Returns
    ``as_error_axle_pct`` (``None`` where ``AS_real = 0``), ``as_error_pct``
    (band mean over the axles with ``AS_real > 0``), ``as_error_checked_pct``
    (band mean over the axles with ``AS_real >= floor_pct``) and ``as_ok``
    (per band: ``None`` where nothing is checked, else the criterion).
    """
    real, sim = np.asarray(as_real, float), np.asarray(as_sim, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.abs(real - sim) / real * 100.0
    defined = real > 0.0
    checked = defined & (real >= floor_pct)

    def band_mean(mask):
        return [float(err[mask[:, b], b].mean()) if mask[:, b].any() else None for b in range(real.shape[1])]

    per_band = band_mean(defined)
    per_band_checked = band_mean(checked)
    return {
        "as_error_axle_pct": [[float(e) if d else None for e, d in zip(er, de)] for er, de in zip(err, defined)],
        "as_error_pct": per_band,
        "as_error_checked_pct": per_band_checked,
        "as_ok": [None if e is None else e < AS_LIMIT_PCT for e in per_band_checked],
    }


def full_brake_force(veh: VehicleParams, mode: str) -> float:
    """[N] brake force at the rail of the whole vehicle at ``p_max`` (apply ray, no slip; model.md §5)."""
    clamp = max(0.0, veh.p_max(mode) * veh.A_k - veh.F_f) * veh.eta * veh.i_p  # [N] per axle
    return veh.n_axles * veh.n_d * veh.mu_p * veh.r_b * clamp / veh.r


def effective_mass(veh: VehicleParams) -> float:
    """[kg] ``m + n J / r^2``: the vehicle mass with its wheelsets' rotational inertia."""
    return veh.m + veh.n_axles * veh.J / veh.r**2


def target_deceleration(veh: VehicleParams, mode: str) -> float:
    """[m/s^2] deceleration the brake alone gives at full application, level track, no resistance."""
    return full_brake_force(veh, mode) / effective_mass(veh)


def build_up(veh: VehicleParams, mode: str, t: float) -> float:
    """[-] brake force at time ``t`` [s] over its full value: demand lag ``tau_in`` then cylinder ``T_F``.

    ``p(t)/p_max = 1 - (tau e^{-t/tau} - T_F e^{-t/T_F}) / (tau - T_F)`` for the
    two first-order lags in series (model.md §3, valve in F), then the piston
    spring offset ``F_f`` (model.md §5).
    """
    tau, tf = veh.tau_in, veh.T_F
    if abs(tau - tf) < 1e-9:
        frac = 1.0 - (1.0 + t / tau) * math.exp(-t / tau)
    else:
        frac = 1.0 - (tau * math.exp(-t / tau) - tf * math.exp(-t / tf)) / (tau - tf)
    p_max = veh.p_max(mode)
    full = p_max * veh.A_k - veh.F_f
    return max(0.0, p_max * frac * veh.A_k - veh.F_f) / full if full > 0 else 0.0


def theoretical_distance(veh: VehicleParams, mode: str, v0_kmh: float, gradient_permille: float = 0.0) -> float:
    """[m] stopping distance from the target deceleration (HIL-bench 2020 §5.1.1; our theory, see module doc).

    Integrates ``m_eff dv/dt = -F_b * build_up(t) - F_res(v) - m g grad`` from
    ``v0`` [km/h] to standstill; ``inf`` if the vehicle would never stop.
    """
    from scipy.integrate import solve_ivp

    m_eff, f_b = effective_mass(veh), full_brake_force(veh, mode)
    f_grad = veh.m * G_ACC * gradient_permille / 1000.0  # [N]

    def rhs(t, y):
        v = max(y[0], 0.0)
        f_res = veh.c0 + veh.c1 * v + veh.c2 * v * v  # [N]
        return [-(f_b * build_up(veh, mode, t) + f_res + f_grad) / m_eff, v]

    def stopped(t, y):
        return y[0]

    stopped.terminal, stopped.direction = True, -1
    sol = solve_ivp(rhs, (0.0, 3600.0), [v0_kmh * KMH, 0.0], events=stopped, rtol=1e-9, atol=1e-9, max_step=0.05)
    if not sol.t_events[0].size:
        return float("inf")
    return float(sol.y_events[0][0][1])


def dry_check(
    sim_distance_m: float, veh: VehicleParams, mode: str, v0_kmh: float, gradient_permille: float = 0.0
) -> dict:
    """Seed 000 §5.1.1: the simulated distance [m] against :func:`theoretical_distance`."""
    s_th = theoretical_distance(veh, mode, v0_kmh, gradient_permille)
    err = distance_error_pct(s_th, sim_distance_m)
    return {
        "target_deceleration_ms2": target_deceleration(veh, mode),
        "distance_theory_m": s_th,
        "dry_error_pct": err,
        "dry_ok": bool(err < DRY_LIMIT_PCT),
    }


def validate(real, sim, as_floor_pct: float = AS_FLOOR_PCT, dry: bool | None = None) -> dict:
    """EN 15595 validation metrics of ``sim`` against ``real`` (both :class:`envs.runs.recorded.RecordedRun`).

    ``dry`` forces the dry-rail check on or off; by default it applies when the
    recording's condition is ``dry`` and it is a stop test.  Distances [m],
    speed error [km/h], AS values and errors [%].  See the module doc.
    """
    s_real = stopping_distance(real.t, real.v_ms, real.x_m)
    s_sim = stopping_distance(sim.t, sim.v_ms, sim.x_m)
    d_err = distance_error_pct(s_real, s_sim)
    tt, sp = speed_errors_kmh(real.t, real.v_ms, sim.t, sim.v_ms)
    j = int(np.argmax(sp)) if sp.size else None
    as_real = as_bands(real.t, real.v_ms, real.v_axles_ms)
    as_sim = as_bands(sim.t, sim.v_ms, sim.v_axles_ms)
    out = {
        "distance_real_m": s_real,
        "distance_sim_m": s_sim,
        "distance_error_pct": d_err,
        "distance_ok": bool(d_err < DISTANCE_LIMIT_PCT),
        "speed_error_max_kmh": float(sp[j]) if j is not None else 0.0,
        "speed_error_at_s": float(tt[j]) if j is not None else None,
        "speed_ok": bool(sp.size == 0 or sp.max() < SPEED_LIMIT_KMH),
        "as_bands": list(AS_LABELS),
        "as_real": as_real.tolist(),
        "as_sim": as_sim.tolist(),
        "as_floor_pct": as_floor_pct,
        **as_errors(as_real, as_sim, as_floor_pct),
    }
    if dry is None:
        dry = real.meta.condition == "dry" and real.meta.kind == "stop"
    out["dry_check"] = bool(dry)
    out.update({"target_deceleration_ms2": None, "distance_theory_m": None, "dry_error_pct": None, "dry_ok": None})
    if dry:
        out.update(
            dry_check(
                s_sim, real.meta.vehicle_params(), real.meta.brake_mode, real.meta.v0_kmh, real.meta.gradient_permille
            )
        )
    ok = out["distance_ok"] and out["speed_ok"] and all(b is not False for b in out["as_ok"])
    out["validated"] = bool(ok and (out["dry_ok"] if dry else True))
    return out
