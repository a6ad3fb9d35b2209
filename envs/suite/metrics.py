"""Metrics of one suite run and the pass criteria (suite.md §3).

Everything here works on a :class:`envs.model.run.RunTrace` (cycle-rate
samples plus the kernel's physics-rate totals), so a simulated run, a
hand-built trace (:func:`make_trace`) and a recorded run go through the same
code.  The sample conventions are those of :mod:`envs.runs.metrics` (zero-order
hold: sample ``j`` stands for ``[t_j, t_{j+1})``).

Where a metric has two sources the physics-rate one wins: lock times above
and below 30 km/h, vent slots, air and the largest slide speed are the
kernel's totals at ``dt``; lock *events* (their number) and the time with a
slide speed above 30 km/h come from the cycle samples.

The initial-adhesion estimate (HIL-WSP rig §3.4, :func:`initial_adhesion`) is the
wheelset torque balance of model.md §5-6 solved for the adhesion coefficient,
from the measured axle decelerations and cylinder pressures before the first
WSP intervention::

    psi_i(k) = (M_b,i(k) - J * a_i(k) / r) / (r * Q_i)
    a_i(k)   = -(v_i(k) - v_i(k-1)) / T_c            measured axle deceleration [m/s^2]
    M_b,i(k) = n_d * mu_p * r_b * eta * i_p * max(0, p_i * A_k - F_f)   (apply ray, p rising)
    mu_0     = mean_i max_{k <= k_w} psi_i(k)

with ``p_i`` the cycle's mean cylinder pressure and ``Q_i = m g / n``.  The
window ends at the first cycle in which any axle is commanded below +3 (the
first WSP intervention) or, for a controller that never intervenes, at the
first cycle where an axle's ECU slide ``(v_ref - v_i) / v_ref`` exceeds 10 %
(past any adhesion peak).  Where neither happens the adhesion never limited the
brake: the estimate is then the brake demand (a lower bound) and
``initial_adhesion_limited`` is false.

>>> import numpy as np
>>> t = np.arange(6) * 1.0
>>> v = np.array([20.0, 16.0, 12.0, 8.0, 4.0, 0.0])
>>> tr = make_trace(t, v, np.stack([v, [20.0, 8.0, 0.0, 0.0, 4.0, 0.0]], axis=1))
>>> m = run_metrics(tr)
>>> m["gm_pct_axles"], m["lock_events"], m["lock_above_30_s"], m["lock_below_30_s"]
([0.0, 0.0], 1, 1.0, 1.0)
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from envs.model.params import G_ACC, KMH, P_ATM, VehicleParams
from envs.model.run import RunTrace
from envs.runs import metrics as M

from .programme import Criteria

SLIDE_SPEED_LIMIT = 30.0 * KMH  # [m/s] slide speed above which tread damage is a risk, Barna §2
INIT_SLIDE_LIMIT = 0.10  # [-] ECU relative slide that ends the initial-adhesion window without WSP


@lru_cache(maxsize=1)
def patterns() -> dict[int, tuple[int, ...]]:
    """Valve pattern of each level (model.md §4), 1 F, 0 H, -1 V per slot: the kernel's own rule.

    Read from :func:`envs.model.kernel.valve_state` and :func:`envs.model.kernel.pattern_len`, so the
    patterns the metrics replay are the ones the plant runs.

    >>> patterns()[1], patterns()[-2]
    ((1, 0, 0), (-1, 0))
    """
    from envs.model.kernel import pattern_len, valve_state

    return {
        L: tuple(int(valve_state(float(L), float(ph))) for ph in range(int(pattern_len(float(L)))))
        for L in range(-3, 4)
    }


def air_from_pressure(pressure: np.ndarray, V_c_l: float) -> np.ndarray:
    """[NL] air drawn per axle from a sampled pressure history (model.md §11).

    ``pressure`` [Pa] gauge, shape ``(n,)`` or ``(n, n_axles)``; every rise
    between two samples adds ``V_c * dp / p_atm`` (``V_c`` [L]).  Exact when the
    pressure is monotone between samples (one valve state per sample).

    >>> air_from_pressure(np.array([0.0, 101_325.0, 50_000.0, 151_325.0]), 4.0).tolist()
    [8.0]
    """
    p = np.asarray(pressure, dtype=float)
    if p.ndim == 1:
        p = p[:, None]
    rise = np.clip(np.diff(p, axis=0), 0.0, None)
    return rise.sum(axis=0) * V_c_l / P_ATM


def valve_states(levels: np.ndarray, slots_per_cycle: int = 1) -> np.ndarray:
    """Valve state per slot and axle (1 F, 0 H, -1 V) from the commanded levels (model.md §4).

    ``levels`` shape ``(n_cycles, n_axles)``: the level of each cycle.  Each
    axle's pattern phase advances one slot per ``T_v`` and restarts at 0 when
    the level changes.  The safety timer's forced F is not shown.

    >>> valve_states(np.array([[2], [2], [2], [-1], [-1]]))[:, 0].tolist()
    [1, 0, 1, -1, 0]
    """
    lv = np.asarray(levels, dtype=np.int64)
    if lv.ndim == 1:
        lv = lv[:, None]
    n, nax = lv.shape
    out = np.zeros((n * slots_per_cycle, nax), dtype=np.int8)
    phase = np.zeros(nax, dtype=np.int64)
    prev = np.full(nax, 99)
    pats = {k: np.array(v) for k, v in patterns().items()}
    for c in range(n):
        for i in range(nax):
            L = int(lv[c, i])
            if L != prev[i]:
                phase[i] = 0
                prev[i] = L
            pat = pats[L]
            for s in range(slots_per_cycle):
                out[c * slots_per_cycle + s, i] = pat[phase[i] % len(pat)]
                phase[i] = (phase[i] + 1) % len(pat)
    return out


def make_trace(
    t,
    v,
    wheel_speed,
    pressure=None,
    level=None,
    v_ref=None,
    v_meas=None,
    x=None,
    V_c_l: float = 4.0,
    finished: bool = True,
) -> RunTrace:
    """A :class:`RunTrace` from samples alone, its totals derived from them (zero-order hold).

    For hand-built checks and recorded runs: ``t`` [s], ``v`` [m/s],
    ``wheel_speed`` [m/s] ``(n, n_axles)``; ``pressure`` [Pa] (default 0),
    ``level`` (default +3), ``v_ref`` (default ``v``), ``v_meas`` (default
    ``wheel_speed``), ``x`` [m] (default the trapezoidal integral of ``v``).
    Lock times come from :func:`envs.runs.metrics.lock_events`, air from
    :func:`air_from_pressure`, vent slots from :func:`valve_states`, the
    stopping distance and braking time from the first sample below 0.5 km/h.
    """
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    ws = np.asarray(wheel_speed, dtype=float)
    if ws.ndim == 1:
        ws = ws[:, None]
    n, nax = ws.shape
    p = np.zeros((n, nax)) if pressure is None else np.asarray(pressure, dtype=float).reshape(n, nax)
    lv = np.full((n, nax), 3, dtype=np.int64) if level is None else np.asarray(level, dtype=np.int64).reshape(n, nax)
    if x is None:
        x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    x = np.asarray(x, dtype=float)
    ev = M.lock_events(t, v, ws)
    tl = np.zeros(nax)
    tl30 = np.zeros(nax)
    for e in ev:
        tl[e.axle] += e.duration_s
        tl30[e.axle] += e.above_30_s
    vent = (valve_states(lv[:-1]) == -1).sum(axis=0).astype(float)
    j = M.stop_index(v)
    dv = np.clip(v[:, None] - ws, 0.0, None).max(axis=0)
    return RunTrace(
        t=t,
        v=v,
        x=x,
        v_ref=v.copy() if v_ref is None else np.asarray(v_ref, dtype=float),
        v_meas=ws.copy() if v_meas is None else np.asarray(v_meas, dtype=float).reshape(n, nax),
        wheel_speed=ws,
        pressure=p,
        level=lv,
        slide=(v[:, None] - ws) / np.maximum(v, 0.5)[:, None],
        mu=np.full((n, nax), np.nan),
        air_nl=air_from_pressure(p, V_c_l),
        slide_energy_j=np.zeros(nax),
        brake_energy_j=np.zeros(nax),
        resistance_energy_j=0.0,
        gradient_energy_j=0.0,
        lock_time_s=tl,
        lock_time_30_s=tl30,
        vent_slots=vent,
        watchdog_cycles=np.zeros(nax),
        slide_speed_max_ms=dv,
        stopping_distance_m=float(x[j] - x[0]),
        braking_time_s=float(t[j]),
        finished=finished,
        energy0_j=0.0,
        energy1_j=0.0,
    )


def initial_adhesion(tr: RunTrace, vehicle: VehicleParams | None = None) -> tuple[float, bool]:
    """Initial adhesion estimate ``mu_0`` and whether the adhesion limited the brake (HIL-WSP rig §3.4).

    The torque balance of the module docstring, over the cycles before the
    first WSP intervention (or, without one, before an ECU slide above 10 %).
    Returns ``(nan, False)`` for a run too short to hold one cycle.
    """
    veh = vehicle or VehicleParams()
    t, vm, p, lv = tr.t, tr.v_meas, tr.pressure, tr.level
    n = len(t)
    if n < 2:
        return float("nan"), False
    nax = vm.shape[1]
    act = np.flatnonzero((lv[: n - 1] < 3).any(axis=1))  # cycle c runs from row c to row c + 1
    vr = np.maximum(tr.v_ref, 0.1)[:, None]
    slid = np.flatnonzero((((tr.v_ref[:, None] - vm) / vr) > INIT_SLIDE_LIMIT).any(axis=1))
    ends = []
    if act.size:
        ends.append(int(act[0]))  # cycles 0 .. act[0]-1 were unprotected; their end rows 1 .. act[0]
    if slid.size:
        ends.append(max(int(slid[0]) - 1, 0))
    limited = bool(ends)
    k_w = min(ends) if ends else n - 1
    if k_w < 1:
        return float("nan"), limited
    dt = np.diff(t[: k_w + 1])
    dec = -(vm[1 : k_w + 1] - vm[:k_w]) / dt[:, None]  # [m/s^2] measured axle deceleration per cycle
    pm = 0.5 * (p[1 : k_w + 1] + p[:k_w])  # [Pa] cycle-mean cylinder pressure
    Fc = np.maximum(0.0, pm * veh.A_k - veh.F_f)
    Mb = veh.n_d * veh.mu_p * veh.r_b * veh.eta * veh.i_p * Fc  # [N m] apply ray (model.md §5)
    Q = veh.m * G_ACC / nax
    psi = (Mb - veh.J * dec / veh.r) / (veh.r * Q)
    return float(psi.max(axis=0).mean()), limited


def slide_speed_time_above(tr: RunTrace, limit: float = SLIDE_SPEED_LIMIT) -> np.ndarray:
    """[s] time per axle with the slide speed ``v - v_i`` above ``limit`` [m/s] (cycle samples, ZOH)."""
    w = np.append(np.diff(tr.t), 0.0)
    over = (tr.v[:, None] - tr.wheel_speed) > limit
    return (over * w[:, None]).sum(axis=0)


def _f(x, nd: int = 4):
    """A float rounded for the results file; NaN and inf become None."""
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def run_metrics(tr: RunTrace, vehicle: VehicleParams | None = None, kind: str = "stop") -> dict:
    """Every suite.md §3 metric of one run that needs no other run (plain JSON types).

    ``air_rel`` and ``eta`` need the reference runs; the runner adds them.
    Keys: ``stopping_distance_m``, ``braking_time_s`` (None in a drag test),
    ``distance_m``, ``finished``, ``as_pct`` (per axle, six bands),
    ``gm_pct`` (mean; None when ``v0 <= 60 km/h``) and ``gm_pct_axles``,
    ``lock_events``, ``lock_events_above_30`` (:func:`lock_events`),
    ``lock_above_30_s`` (kernel) and ``lock_below_30_s`` (samples, between 2
    and 30 km/h), sums over axles, and ``lock_above_30_axles``;
    ``lock_time_s`` (kernel, per axle, includes the final crawl below 2 km/h),
    ``vent_slots`` and ``wsp_cycles`` (per axle), ``silent``,
    ``air_nl``, ``slide_speed_max_kmh`` (per axle), ``slide_speed_above_30_s``
    (per axle), ``initial_adhesion``, ``initial_adhesion_limited``.
    """
    t, v, ws = tr.t, tr.v, tr.wheel_speed
    ev = lock_events(tr)
    as_pct = M.as_bands(t, v, ws)
    g = M.gm(t, v, ws)
    wsp = (tr.level[: max(len(t) - 1, 1)] < 3).sum(axis=0)
    mu0, limited = initial_adhesion(tr, vehicle)
    lock30 = np.asarray(tr.lock_time_30_s, dtype=float)
    lock = np.asarray(tr.lock_time_s, dtype=float)
    stop = kind == "stop"
    return {
        "stopping_distance_m": _f(tr.stopping_distance_m, 3) if stop else None,
        "braking_time_s": _f(tr.braking_time_s, 3) if stop else None,
        "distance_m": _f(tr.stopping_distance_m, 3),
        "finished": bool(tr.finished),
        "as_pct": [[_f(a, 3) for a in row] for row in as_pct],
        "gm_pct": _f(g.mean, 3),
        "gm_pct_axles": [_f(a, 3) for a in g.per_axle],
        "lock_events": len(ev),
        "lock_events_above_30": sum(1 for e in ev if e.above_30),
        "lock_above_30_s": _f(lock30.sum()),
        "lock_below_30_s": _f(sum(e.below_30_s for e in ev)),
        "lock_above_30_axles": [_f(a) for a in lock30],
        "lock_time_s": [_f(a) for a in lock],
        "vent_slots": [int(a) for a in tr.vent_slots],
        "wsp_cycles": [int(a) for a in wsp],
        "silent": bool(np.sum(tr.vent_slots) == 0 and int(wsp.sum()) == 0),
        "air_nl": _f(np.sum(tr.air_nl)),
        "slide_speed_max_kmh": [_f(a / KMH, 3) for a in tr.slide_speed_max_ms],
        "slide_speed_above_30_s": [_f(a, 3) for a in slide_speed_time_above(tr)],
        "initial_adhesion": _f(mu0, 5),
        "initial_adhesion_limited": limited,
    }


def lock_events(tr: RunTrace, split_kmh: float = 30.0) -> list[M.LockEvent]:
    """Lock events of a run from its cycle samples, split at ``split_kmh``.

    An axle is locked while its circumferential speed is below 2 km/h and the
    vehicle runs faster than 2 km/h (a wheel rolling at the vehicle's final
    crawl is not locked).
    """
    ws = np.where(tr.v[:, None] > M.LOCK_SPEED, tr.wheel_speed, np.maximum(tr.wheel_speed, M.LOCK_SPEED))
    return M.lock_events(tr.t, tr.v, ws, split_speed=split_kmh * KMH)


def lock_time_above(tr: RunTrace, speed_kmh: float) -> float:
    """[s] lock time, summed over axles, with the vehicle faster than ``speed_kmh``.

    At 30 km/h the kernel's physics-rate total; at other speeds the cycle
    samples (zero-order hold, :func:`envs.runs.metrics.lock_events`).
    """
    if abs(speed_kmh - 30.0) < 1e-9:
        return float(np.sum(tr.lock_time_30_s))
    return float(sum(e.above_30_s for e in lock_events(tr, speed_kmh)))


def check_criteria(
    m: dict, criteria: Criteria, ref_distance_m: float | None = None, lock_above_s: float | None = None
) -> dict[str, bool]:
    """Each criterion of ``criteria`` met (True) or not by run metrics ``m`` (:func:`run_metrics`).

    ``ref_distance_m`` is the mean stopping distance of the ``max_ratio_to``
    test with no WSP (the dry reference of the vehicle); ``lock_above_s`` the lock time above the
    ``no_lock_above_kmh`` speed (default: ``m["lock_above_30_s"]``).  A stop
    that did not finish fails its distance criteria.
    """
    out: dict[str, bool] = {}
    s = m.get("stopping_distance_m")
    ok_stop = m.get("finished", True) and s is not None
    if criteria.silent:
        out["silent"] = bool(m["silent"])
    if criteria.max_distance_m is not None:
        out["max_distance_m"] = bool(ok_stop and s <= criteria.max_distance_m)
    if criteria.max_ratio_to is not None:
        lim = None if ref_distance_m is None else criteria.max_ratio_to[1] * ref_distance_m
        out["max_ratio_to"] = bool(ok_stop and lim is not None and s <= lim)
    if criteria.no_lock_above_kmh is not None:
        if lock_above_s is None:
            if abs(criteria.no_lock_above_kmh - 30.0) > 1e-9:
                raise ValueError(
                    "check_criteria: no_lock_above_kmh other than 30 needs lock_above_s (see lock_time_above)"
                )
            out["no_lock_above_kmh"] = bool(m["lock_above_30_s"] == 0.0 and m["lock_events_above_30"] == 0)
        else:
            out["no_lock_above_kmh"] = bool(lock_above_s == 0.0)
    if criteria.never_locked:
        out["never_locked"] = bool(m["lock_above_30_s"] == 0.0 and m["lock_events"] == 0)
    return out
