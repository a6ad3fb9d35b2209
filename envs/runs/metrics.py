"""Metrics of one braking run computed from its time series (suite.md §3, HIL-bench 2020 eqs. 11-12).

Pure numpy on plain arrays, so the same functions serve a recorded run, a
simulated trace and the suite.  Conventions, in every function:

- ``t`` [s] strictly increasing sample times, brake onset at ``t = 0``;
  samples before onset (``t < 0``) are ignored by the time-window metrics;
- ``v`` [m/s] vehicle speed, shape ``(n,)``; ``v_axles`` [m/s] circumferential
  axle speeds, shape ``(n, n_axles)``;
- **time weighting: each sample holds until the next one** (zero-order hold).
  Sample ``j`` stands for the interval ``[t_j, t_{j+1})``; the last sample
  stands for no time.  A window that ends between two samples (the time the
  vehicle speed crosses 15 km/h, say) cuts the interval that contains its end,
  so a band's share does not depend on where the samples happen to fall;
- window ends such as "down to 15 km/h" are the first time the vehicle speed
  reaches the threshold, linearly interpolated between the two samples around
  the crossing; a run that never reaches it uses its whole length.

>>> t = np.array([0.0, 1.0, 2.0, 3.0])
>>> v = np.array([30.0, 20.0, 10.0, 0.0])
>>> v_ax = np.array([[30.0], [18.0], [10.0], [0.0]])
>>> as_bands(t, v, v_ax, v_end=10.0)[0].tolist()
[50.0, 0.0, 50.0, 0.0, 0.0, 0.0]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from envs.model.layout import LOCK_SPEED, LOCK_VEH_SPEED, STOP_SPEED  # the kernel's: one copy of each
from envs.model.params import KMH

#: Slide bands of AS(n) [%]: lower edges; band ``b`` is ``[edge_b, edge_{b+1})``, the last is ``>= 40``.
AS_EDGES_PCT: tuple[float, ...] = (0.0, 5.0, 10.0, 20.0, 30.0, 40.0)
AS_LABELS: tuple[str, ...] = ("0-5", "5-10", "10-20", "20-30", "30-40", ">=40")
AS_END_SPEED = 15.0 * KMH  # [m/s] AS(n) window ends at 15 km/h, HIL-bench 2020 eq. 12
GM_END_SPEED = 60.0 * KMH  # [m/s] GM window ends at 60 km/h, HIL-WSP rig eq. 6
GM_SLIDE_PCT = 10.0  # [%] GM counts the time above this slide
SLIDE_V_FLOOR = 0.1  # [m/s] floor of the vehicle speed in the slide's denominator


def _check(t: np.ndarray, v: np.ndarray, v_axles: np.ndarray | None = None):
    t = np.asarray(t, dtype=float)
    v = np.asarray(v, dtype=float)
    if t.ndim != 1 or v.shape != t.shape:
        raise ValueError(f"t and v must be 1-D of the same length, got {t.shape} and {v.shape}")
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise ValueError("t must hold at least two strictly increasing times")
    if v_axles is None:
        return t, v, None
    va = np.asarray(v_axles, dtype=float)
    if va.ndim == 1:
        va = va[:, None]
    if va.shape[0] != t.size:
        raise ValueError(f"v_axles has {va.shape[0]} rows, t has {t.size}")
    return t, v, va


def slide_pct(v: np.ndarray, v_axles: np.ndarray) -> np.ndarray:
    """Relative slide ``s_i = |v - v_i| / v * 100`` [%] per sample and axle (HIL-bench 2020 eq. 11).

    ``v`` [m/s] shape ``(n,)``, ``v_axles`` [m/s] shape ``(n, n_axles)``; the
    denominator is floored at :data:`SLIDE_V_FLOOR` so a standstill stays finite.
    """
    v = np.asarray(v, dtype=float)
    va = np.asarray(v_axles, dtype=float)
    if va.ndim == 1:
        va = va[:, None]
    return np.abs(v[:, None] - va) / np.maximum(v, SLIDE_V_FLOOR)[:, None] * 100.0


def crossing_time(t: np.ndarray, v: np.ndarray, v_end: float) -> float:
    """[s] first time ``v`` falls to ``v_end`` (linear between samples); ``t[-1]`` if never.

    Returns ``t[0]`` when the first sample is already at or below ``v_end``.
    """
    t, v, _ = _check(t, v)
    below = np.flatnonzero(v <= v_end)
    if below.size == 0:
        return float(t[-1])
    j = int(below[0])
    if j == 0:
        return float(t[0])
    v0, v1 = v[j - 1], v[j]
    frac = (v0 - v_end) / (v0 - v1) if v0 != v1 else 1.0
    return float(t[j - 1] + frac * (t[j] - t[j - 1]))


def hold_weights(t: np.ndarray, t_start: float, t_end: float) -> np.ndarray:
    """[s] time each sample holds inside the window ``[t_start, t_end]`` (zero-order hold).

    Sample ``j`` covers ``[t_j, t_{j+1})``; the last sample covers nothing.
    """
    t = np.asarray(t, dtype=float)
    lo = np.clip(t[:-1], t_start, t_end)
    hi = np.clip(t[1:], t_start, t_end)
    return np.append(hi - lo, 0.0)


def as_bands(t: np.ndarray, v: np.ndarray, v_axles: np.ndarray, v_end: float = AS_END_SPEED) -> np.ndarray:
    """AS(n) [%] per axle and slide band, shape ``(n_axles, 6)`` (HIL-bench 2020 eq. 12, suite.md §3).

    The share of the time from brake onset (``t = 0``, or the first sample if
    later) until the vehicle speed reaches ``v_end`` [m/s] (default 15 km/h)
    that each axle spends in the slide bands of :data:`AS_EDGES_PCT`; each
    row sums to 100 unless the window is empty (then all zeros).
    """
    t, v, va = _check(t, v, v_axles)
    t0 = max(0.0, float(t[0]))
    t1 = crossing_time(t, v, v_end)
    w = hold_weights(t, t0, t1)  # [s]
    total = float(w.sum())
    out = np.zeros((va.shape[1], len(AS_EDGES_PCT)))
    if total <= 0.0:
        return out
    band = np.searchsorted(np.asarray(AS_EDGES_PCT), slide_pct(v, va), side="right") - 1  # (n, n_axles)
    for b in range(len(AS_EDGES_PCT)):
        out[:, b] = ((band == b) * w[:, None]).sum(axis=0) / total * 100.0
    return out


class GM(NamedTuple):
    """GM [%] per axle and their mean; ``NaN`` where the window is empty (``v0 <= 60 km/h``)."""

    per_axle: np.ndarray
    mean: float


def gm(
    t: np.ndarray,
    v: np.ndarray,
    v_axles: np.ndarray,
    v_end: float = GM_END_SPEED,
    slide_limit_pct: float = GM_SLIDE_PCT,
) -> GM:
    """GM [%] (HIL-WSP rig eq. 6): share of the time from onset down to ``v_end`` [m/s] with slide > 10 %.

    Per axle and the mean over axles; the window and weighting as in :func:`as_bands`.
    """
    t, v, va = _check(t, v, v_axles)
    t0 = max(0.0, float(t[0]))
    w = hold_weights(t, t0, crossing_time(t, v, v_end))  # [s]
    total = float(w.sum())
    if total <= 0.0:
        per = np.full(va.shape[1], np.nan)
        return GM(per, float("nan"))
    per = ((slide_pct(v, va) > slide_limit_pct) * w[:, None]).sum(axis=0) / total * 100.0
    return GM(per, float(per.mean()))


@dataclass(frozen=True)
class LockEvent:
    """One lock of one axle: a maximal run of samples with axle speed below 2 km/h."""

    axle: int  # 0-based axle index (axle 1 = 0)
    t_start: float  # [s] time of the first locked sample
    t_end: float  # [s] time of the first sample after the lock (or the last sample)
    above_30_s: float  # [s] lock time with the vehicle speed above 30 km/h
    below_30_s: float  # [s] lock time with the vehicle speed at or below 30 km/h

    @property
    def duration_s(self) -> float:
        """[s] whole duration of the event."""
        return self.above_30_s + self.below_30_s

    @property
    def above_30(self) -> bool:
        """True when any part of the lock happened above 30 km/h (a suite failure)."""
        return self.above_30_s > 0.0


def lock_events(
    t: np.ndarray,
    v: np.ndarray,
    v_axles: np.ndarray,
    lock_speed: float = LOCK_SPEED,
    split_speed: float = LOCK_VEH_SPEED,
) -> list[LockEvent]:
    """Lock events of every axle, each split at ``split_speed`` [m/s] (suite.md §3).

    An axle is locked while its speed [m/s] is below ``lock_speed`` (2 km/h).
    Durations use the zero-order hold: a locked sample adds the time to the
    next sample, to the above-30 part if the vehicle speed of that sample
    exceeds ``split_speed``, else to the below-30 part.  A lock that starts
    above and ends below 30 km/h is one event with both parts.
    """
    t, v, va = _check(t, v, v_axles)
    w = np.append(np.diff(t), 0.0)  # [s]
    fast = v > split_speed
    out = []
    for i in range(va.shape[1]):
        locked = va[:, i] < lock_speed
        edges = np.diff(np.concatenate([[0], locked.astype(np.int8), [0]]))
        for s, e in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            seg = slice(s, e)
            above = float((w[seg] * fast[seg]).sum())
            below = float((w[seg] * ~fast[seg]).sum())
            out.append(
                LockEvent(
                    axle=i, t_start=float(t[s]), t_end=float(t[min(e, t.size - 1)]), above_30_s=above, below_30_s=below
                )
            )
    return out


def lock_summary(events: list[LockEvent], n_axles: int) -> dict:
    """Per-axle lock counts and times [s], split at 30 km/h, from :func:`lock_events`."""
    n_above = np.zeros(n_axles, dtype=int)
    t_above = np.zeros(n_axles)
    t_below = np.zeros(n_axles)
    for ev in events:
        n_above[ev.axle] += ev.above_30
        t_above[ev.axle] += ev.above_30_s
        t_below[ev.axle] += ev.below_30_s
    return {
        "events": len(events),
        "events_above_30": int(n_above.sum()),
        "lock_time_above_30_s": t_above.tolist(),
        "lock_time_below_30_s": t_below.tolist(),
    }


def stop_index(v: np.ndarray, stop_speed: float = STOP_SPEED) -> int:
    """Index of the first sample with ``v`` [m/s] below ``stop_speed``; the last index if none."""
    idx = np.flatnonzero(np.asarray(v) < stop_speed)
    return int(idx[0]) if idx.size else len(v) - 1


def stopping_distance(
    t: np.ndarray, v: np.ndarray, x: np.ndarray | None = None, stop_speed: float = STOP_SPEED
) -> float:
    """[m] distance from brake onset to the first sample below ``stop_speed`` (0.5 km/h).

    Uses the position ``x`` [m] when given (minus its value at onset), else the
    trapezoidal integral of ``v`` [m/s] over ``t`` [s] from ``t = 0``.  A run
    that never gets below ``stop_speed`` gives its distance at the last sample.
    """
    t, v, _ = _check(t, v)
    j = stop_index(v, stop_speed)
    if x is not None:
        x = np.asarray(x, dtype=float)
        x_onset = float(np.interp(0.0, t, x)) if t[0] < 0.0 else float(x[0]) if t[0] == 0.0 else 0.0
        return float(x[j] - x_onset)
    keep = t >= 0.0
    tt, vv = t[keep], v[keep]
    j = stop_index(vv, stop_speed)
    if tt[0] > 0.0:  # onset before the first sample: hold the first speed back to t = 0
        tt, vv, j = np.insert(tt, 0, 0.0), np.insert(vv, 0, vv[0]), j + 1
    return float(np.sum(0.5 * (vv[1 : j + 1] + vv[:j]) * np.diff(tt[: j + 1])))


def braking_time(t: np.ndarray, v: np.ndarray, stop_speed: float = STOP_SPEED) -> float:
    """[s] time from onset to the first sample below ``stop_speed`` (the last sample if none)."""
    t, v, _ = _check(t, v)
    return float(t[stop_index(v, stop_speed)])
