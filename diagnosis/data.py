"""A recorded run on the model's sensor grid, and the braking phases and speed bands its evidence is split by.

:class:`RunData` is what the diagnosis engine simulates against and what the
evidence reads; :func:`labels` gives every grid sample its phase
(:data:`PHASES`) and speed band (:data:`SPEED_BANDS`).  Both sides import
them from here.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from envs.model.params import KMH
from envs.model.plant import RunSpec
from envs.model.rail import Contamination
from envs.runs.metrics import slide_pct
from envs.runs.recorded import RecordedRun, cmd_schedule

EVAL_END_KMH = 3.0  # [km/h] residuals are taken while the recorded vehicle speed is above this
SPEED_BANDS = ((0.0, 40.0), (40.0, 80.0), (80.0, 120.0), (120.0, 160.0), (160.0, 400.0))  # [km/h]
PHASES = ("application", "first_slide", "modulation", "steady", "low_speed")
LOW_SPEED_KMH = 20.0  # [km/h] the low-speed phase
SLIDE_ON_PCT = 5.0  # [%] a slide begins
SLIDE_OFF_PCT = 2.0  # [%] a slide is over
APPLY_MAX_S = 4.0  # [s] the application phase ends at the first slide or after this


def _smooth(a: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over ``n`` samples along axis 0 (edges: shorter windows)."""
    if n <= 1:
        return a
    k = np.ones(n) / n
    if a.ndim == 1:
        num = np.convolve(a, k, mode="same")
        den = np.convolve(np.ones_like(a), k, mode="same")
        return num / den
    return np.stack([_smooth(a[:, i], n) for i in range(a.shape[1])], axis=1)


class RunData:
    """A recorded run resampled onto the sensor grid ``t_j = (j + 1) T_s`` of the model, with its cmd schedule."""

    def __init__(self, run: RecordedRun, T_s: float = 0.01, T_c: float = 0.1):
        self.run = run
        self.T_s, self.T_c = T_s, T_c
        self.per_cycle = int(round(T_c / T_s))
        t_end = float(run.t[-1])
        self.n_cycles = max(1, int(np.floor(t_end / T_c + 1e-9)))
        n = self.n_cycles * self.per_cycle
        self.t = T_s * np.arange(1, n + 1)
        self.v = np.interp(self.t, run.t, run.v_ms)  # [m/s]
        self.w = np.stack([np.interp(self.t, run.t, run.v_axles_ms[:, i]) for i in range(run.n_axles)], axis=1)
        self.p = (
            None
            if run.p_pa is None
            else np.stack([np.interp(self.t, run.t, run.p_pa[:, i]) for i in range(run.n_axles)], axis=1)
        )
        # restart values at the end of each cycle c (grid index (c + 1) * per_cycle - 1): lightly smoothed
        v_s, w_s = _smooth(self.v, 11), _smooth(self.w, 3)
        p_s = None if self.p is None else _smooth(self.p, 3)
        idx = np.arange(1, self.n_cycles + 1) * self.per_cycle - 1
        self.reset_v = np.concatenate([[run.meta.v0_kmh * KMH], v_s[idx]])  # state at the start of cycle c
        w0 = np.full((1, run.n_axles), run.meta.v0_kmh * KMH)
        self.reset_w = np.concatenate([w0, np.maximum(w_s[idx], 0.0)])
        self.reset_p = None if p_s is None else np.concatenate([np.zeros((1, run.n_axles)), p_s[idx]])
        self.sched = cmd_schedule(run, T_c, self.n_cycles)
        below = np.flatnonzero(self.v < EVAL_END_KMH * KMH)
        self.n_eval = int(below[0]) if below.size else n  # grid samples used by the residuals
        self.n_axles = run.n_axles

    def phase_labels(self) -> tuple[np.ndarray, np.ndarray]:
        """Braking phase and speed band of every grid sample (:func:`labels`), cached."""
        if getattr(self, "_labels", None) is None:
            self._labels = labels(self)
        return self._labels

    def spec(self, cont: Contamination) -> RunSpec:
        """The run's test on contamination ``cont``."""
        return replace(self.run.run_spec(), condition=cont)


def labels(d: RunData) -> tuple[np.ndarray, np.ndarray]:
    """Per grid sample: the braking phase (index into :data:`PHASES`) and the speed band (index)."""
    t, v = d.t, d.v
    s = slide_pct(v, d.w).max(axis=1)
    s[v < 5.0 * KMH] = 0.0
    on = np.flatnonzero(s >= SLIDE_ON_PCT)
    n = len(t)
    phase = np.full(n, PHASES.index("steady"))
    if on.size:
        j0 = int(on[0])
        app_end = min(j0, int(np.searchsorted(t, APPLY_MAX_S)))
        after = np.flatnonzero((s < SLIDE_OFF_PCT) & (t >= t[j0] + 1.0))
        j1 = int(after[0]) if after.size else n
        j1 = min(j1, int(np.searchsorted(t, t[j0] + 4.0)))
        phase[:] = PHASES.index("modulation")
        phase[j0:j1] = PHASES.index("first_slide")
        phase[:app_end] = PHASES.index("application")
    else:
        phase[: int(np.searchsorted(t, APPLY_MAX_S))] = PHASES.index("application")
    phase[(v <= LOW_SPEED_KMH * KMH) & (phase != PHASES.index("application"))] = PHASES.index("low_speed")
    vk = v / KMH
    band = np.zeros(n, dtype=int)
    for b, (lo, hi) in enumerate(SPEED_BANDS):
        band[(vk >= lo) & (vk < hi)] = b
    return phase, band


def band_label(b: int) -> str:
    """Label of speed band ``b`` [km/h]."""
    lo, hi = SPEED_BANDS[b]
    return f"{lo:g}-{hi:g}" if hi < 400 else f">={lo:g}"
