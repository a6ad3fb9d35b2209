"""One controller interface for learned and hand-written WSP controllers (docs/baselines.md).

It lives in ``envs`` beside the plant it reads, below every user of it (the
vector env, the suite runner, the baselines, the learned policies);
``baselines.base`` re-exports it for controller files written against that
name.

Every ECU cycle a controller gets an :class:`EcuObs` of a batch of ``n``
vehicles and returns an integer level in -3..3 per axle, shape
``(n, n_axles)``.  It keeps its own state per vehicle, and is reset per run
with the number of vehicles and a seed.  The same object drives the single
env, the vector env, the suite runner and the SIL export.

>>> import numpy as np
>>> from envs.model.plant import Plant, RunSpec
>>> plant = Plant.build([RunSpec(v0_kmh=50, condition="dry")] * 2)
>>> plant.reset()
>>> obs = EcuObs.from_plant(plant)
>>> obs.sigma_kmh.shape
(2, 4)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class EcuObs:
    """What a WSP ECU sees each cycle (model.md §10), batched over vehicles.

    Privileged fields (true values, for oracles and critics) are ``None``
    unless asked for.
    """

    t: np.ndarray  # [s] (n,) time since brake onset
    v_ref: np.ndarray  # [m/s] (n,) reference speed
    v_meas: np.ndarray  # [m/s] (n, n_axles) sampled circumferential speeds
    acc: np.ndarray  # [m/s^2] (n, n_axles) circumferential accelerations
    sigma_kmh: np.ndarray  # [km/h] (n, n_axles) absolute slide v_ref - v_i
    level: np.ndarray  # (n, n_axles) last commanded level -3..3
    phase: np.ndarray  # (n, n_axles) pattern phase
    demand: np.ndarray  # [-] (n,) p_in / p_max
    done: np.ndarray  # (n,) vehicles whose run is over (their action is ignored)
    # privileged ----------------------------------------------------------------
    v: np.ndarray | None = None  # [m/s] (n,) true vehicle speed
    slide: np.ndarray | None = None  # [-] (n, n_axles) true relative slide
    mu: np.ndarray | None = None  # [-] (n, n_axles) friction coefficient seen
    psi: np.ndarray | None = None  # [-] (n, n_axles) adhesion used
    pressure: np.ndarray | None = None  # [Pa] (n, n_axles)
    load: np.ndarray | None = None  # [N] (n, n_axles) vertical axle loads

    @classmethod
    def from_plant(cls, plant, privileged: bool = False) -> "EcuObs":
        """The ECU view of a :class:`envs.model.plant.Plant` (copies, safe to keep)."""
        obs = cls(
            t=plant.t.copy(),
            v_ref=plant.v_ref.copy(),
            v_meas=plant.v_meas.copy(),
            acc=plant.acc.copy(),
            sigma_kmh=plant.sigma_kmh,
            level=plant.level,
            phase=plant.phase,
            demand=plant.demand,
            done=plant.done.copy(),
        )
        if privileged:
            from envs.model.layout import AX_Q

            obs.v = plant.v.copy()
            obs.slide = plant.slide.copy()
            obs.mu = plant.mu.copy()
            obs.psi = plant.psi.copy()
            obs.pressure = plant.pressure.copy()
            obs.load = plant.AX[:, :, AX_Q].copy()
        return obs

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return self.v_meas.shape[0]

    @property
    def n_axles(self) -> int:
        """Number of axles per vehicle."""
        return self.v_meas.shape[1]


class Controller:
    """Base class: subclasses set :attr:`name` and implement :meth:`act`.

    ``privileged = True`` means :meth:`act` needs the privileged fields of
    :class:`EcuObs` (the oracle); the runner then builds them.
    """

    name: str = "controller"
    privileged: bool = False

    def reset(self, n: int, n_axles: int, seed: int | None = None) -> None:
        """Start ``n`` new runs (state per vehicle)."""
        self.n, self.n_axles = n, n_axles

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the runs of the vehicles in ``mask`` (vector-env autoreset)."""

    def act(self, obs: EcuObs) -> np.ndarray:
        """Levels in -3..3, integer array of shape ``(n, n_axles)``."""
        raise NotImplementedError


class NoWsp(Controller):
    """No WSP: level +3 on every axle at every cycle (docs/baselines.md, `none`)."""

    name = "none"

    def act(self, obs: EcuObs) -> np.ndarray:
        """Always P3."""
        return np.full((obs.n, obs.n_axles), 3, dtype=np.int64)
