"""Helpers the hand-written ECU controllers share: their own reference speed and per-row constants.

A real WSP computes its reference speed itself; :class:`RefSpeed` is the
default estimator of model.md §10 with its two slopes as *parameters*, so that
a controller may tune them (controllers.md §2: "unless tuning finds a better
one of the same kind").  With the defaults ``a_dec = 2.0``, ``a_acc = 0.5``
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

from .base import EcuObs

KMH = 1.0 / 3.6  # [m/s per km/h]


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

    def update(self, obs: EcuObs) -> np.ndarray:
        """[m/s] the reference speed of this cycle, shape ``(n,)``."""
        vmax = obs.v_meas.max(axis=1)
        dt = np.maximum(obs.t - self.t, 0.0)
        lo = self.v - self.dec * dt
        hi = self.v + self.acc * dt
        v = np.minimum(np.maximum(vmax, lo), hi)
        self.v = np.where(self.fresh, obs.v_ref, v)
        self.t = obs.t.copy()
        self.fresh[:] = False
        return self.v
