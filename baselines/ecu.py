"""Helpers the hand-written ECU controllers share: their own reference speed and per-row constants.

A real WSP computes its reference speed itself; :class:`RefSpeed` is the
default estimator of model.md §10 with its two slopes as *parameters*, so that
a controller may tune them (a WSP's reference estimator is its own: tuning may find
a better one of the same kind, docs/baselines.md, "Tuning").  With the defaults ``a_dec = 2.0``, ``a_acc = 0.5``
m/s^2 it reproduces the plant's ``v_ref`` exactly.

Every constant of a baseline may be a scalar or an array with one value per
vehicle (row) of the batch: the tuner runs a whole CMA population in one plant,
one candidate per block of rows.  :func:`column` turns either into a ``(n, 1)``
column that broadcasts against ``(n, n_axles)``.

>>> import numpy as np
>>> column(2.0, 3).ravel().tolist()
[2.0, 2.0, 2.0]
>>> column(np.array([1.0, 2.0]), 2).shape
(2, 1)
"""

from __future__ import annotations

import numpy as np

from envs.model.ecu import EcuObs
from envs.model.params import KMH  # noqa: F401  [m/s per km/h], the one copy; the controllers import it from here


def column(value, n: int) -> np.ndarray:
    """Return a scalar or a length-``n`` array of per-row constants as a float ``(n, 1)`` column."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        return np.full((n, 1), float(a))
    a = a.reshape(-1)
    if a.size != n:
        raise ValueError(f"per-row constant has {a.size} values for a batch of {n} vehicles")
    return a[:, None].copy()


class RefSpeed:
    """The ECU's reference-speed estimator (model.md §10) with tunable slopes, batched.

    ``v_ref(k) = clip(max_i v_i(k), v_ref(k-1) - a_dec * dt, v_ref(k-1) + a_acc * dt)``
    where ``dt`` is the time since the previous call (``T_c``; zero for a
    finished run, whose estimate then stays).  A fresh row starts from the
    observation's own ``v_ref`` (``v0`` at brake onset).
    """

    def __init__(self, a_dec=2.0, a_acc=0.5):
        self.a_dec, self.a_acc = a_dec, a_acc

    def reset(self, n: int) -> None:
        """Start ``n`` new runs."""
        self.n = n
        self.dec = column(self.a_dec, n)[:, 0]
        self.acc = column(self.a_acc, n)[:, 0]
        self.v = np.zeros(n)
        self.t = np.zeros(n)
        self.fresh = np.ones(n, dtype=bool)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the rows in ``mask``."""
        self.fresh |= np.asarray(mask, dtype=bool)

    def update(self, obs: EcuObs, a_dec: np.ndarray | None = None) -> np.ndarray:
        """[m/s] the reference speed of this cycle, shape ``(n,)``; ``a_dec`` ``(n,)`` overrides this cycle's fall."""
        vmax = obs.v_meas.max(axis=1)
        dt = np.maximum(obs.t - self.t, 0.0)
        lo = self.v - (self.dec if a_dec is None else a_dec) * dt
        hi = self.v + self.acc * dt
        v = np.minimum(np.maximum(vmax, lo), hi)
        self.v = np.where(self.fresh, obs.v_ref, v)
        self.t = obs.t.copy()
        self.fresh[:] = False
        return self.v


class SlideActivation:
    """Per-axle activation and release of a WSP, batched: passive (plain braking) until a real slide shows.

    A real WSP does not regulate on dry rail: its ECU watches each axle and
    only intervenes once the slide or the wheel's deceleration shows the axle
    leaving the adhesion peak.  The published fuzzy WSP controllers (Barna,
    "Matlab Simulink Model of a Braked Rail Vehicle and Its Applications", §4)
    give only the fuzzy block; MSG1 here has the same passive/active split,
    and this class gives it to the fuzzy controller.  Our logic (the constants are ours,
    all tuned by :mod:`baselines.tune`):

    - an axle becomes **active** when its slide ``sigma >= max(c_on, q_on * v_ref)``
      [km/h] or its circumferential acceleration ``a < a_on`` [m/s^2];
    - an active axle counts **quiet** time while ``sigma`` is back below that
      threshold and ``a >= a_on``; after ``t_release`` [s] of it the axle is
      passive again (quiet time restarts at any non-quiet cycle).

    The thresholds sit well above what the speed sensor's noise makes of a
    rolling wheel (0.05 km/h per 10 ms sample: about 0.1 km/h of slide and
    0.2 m/s^2 of acceleration; ``tests/baselines/test_fuzzy.py`` checks both sides).
    :meth:`update` returns the mask of axles that are active this cycle and
    the mask of those that have just become so (a controller resets its
    memory there).

    >>> import numpy as np
    >>> act = SlideActivation(c_on=2.0, q_on=0.03, a_on=-3.0, t_release=1.0)
    >>> act.reset(1, 2)
    >>> on, new = act.update(np.array([[0.1, 4.0]]), np.array([[-0.2, -1.0]]), np.array([100.0]), np.array([0.0]))
    >>> on.tolist(), new.tolist()
    ([[False, True]], [[False, True]])
    """

    def __init__(self, c_on=2.0, q_on=0.03, a_on=-3.0, t_release=1.0):
        self.c_on, self.q_on, self.a_on, self.t_release = c_on, q_on, a_on, t_release

    def reset(self, n: int, n_axles: int) -> None:
        """Start ``n`` new runs: every axle passive."""
        self.n = n
        self._c, self._q, self._a, self._t_rel = (
            column(x, n) for x in (self.c_on, self.q_on, self.a_on, self.t_release)
        )
        self.active = np.zeros((n, n_axles), dtype=bool)
        self.quiet = np.zeros((n, n_axles))
        self._t = np.zeros(n)
        self._fresh = np.ones(n, dtype=bool)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the rows in ``mask`` (passive again)."""
        m = np.asarray(mask, dtype=bool)
        self.active[m] = False
        self.quiet[m] = 0.0
        self._fresh |= m

    def threshold(self, v_ref_kmh: np.ndarray) -> np.ndarray:
        """[km/h] the activating slide at reference speed ``v_ref_kmh`` ``(n,)``, shape ``(n, 1)``."""
        return np.maximum(self._c, self._q * np.asarray(v_ref_kmh, dtype=float).reshape(self.n, 1))

    def update(
        self, sigma_kmh: np.ndarray, acc: np.ndarray, v_ref_kmh: np.ndarray, t: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance to time ``t`` [s] ``(n,)``; return ``(active, newly_active)``, each ``(n, n_axles)``.

        The quiet time grows by the time since the previous call (none at a
        run's first cycle, nor for a finished run whose time stands still).
        """
        t = np.asarray(t, dtype=float)
        dt = np.where(self._fresh, 0.0, np.maximum(t - self._t, 0.0))
        self._t = t.copy()
        self._fresh[:] = False
        slide = (sigma_kmh >= self.threshold(v_ref_kmh)) | (acc < self._a)
        new = ~self.active & slide
        self.active |= new
        quiet = self.active & ~slide
        self.quiet = np.where(quiet, self.quiet + dt.reshape(self.n, 1), 0.0)
        self.active &= self.quiet < self._t_rel - 1e-9  # summed cycles land a rounding below t_release
        self.quiet = np.where(self.active, self.quiet, 0.0)
        return self.active.copy(), new
