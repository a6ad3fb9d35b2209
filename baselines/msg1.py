"""MSG1: the knowledge-based WSP of Knorr-Bremse (Boiteux 1999), as Barna §6.3 table 1 gives it.

How we read the source:

- inputs per axle: the absolute slide ``sigma = v_ref - v_i`` [km/h] and the
  circumferential acceleration ``a_i`` [m/s^2] of the ECU (model.md §10);
- three speed-dependent slide thresholds ``dsigma_k(v_ref) = max(c_k, q_k * v_ref)``
  (Barna fig. 24 shows them only as curves; the max-of-constant-and-line
  form is ours) split the slide into the four rows of the decision table
  (:data:`TABLE`, Barna table 1, verbatim);
- the five columns are the phases of a slide cycle between the acceleration
  thresholds ``a1 < a2 < a3 < a4`` (Barna fig. 25 pictures them only);
  our state machine per axle:

  ======  ==========  ===========================================
  index   phase       leaves to
  ======  ==========  ===========================================
  0       a1->a3      1 when ``a > a3``
  1       a3->a4      2 when ``a >= a4``; 4 when ``a < a2``
  2       a4->a4      3 when ``a < a4``
  3       a4->a2      4 when ``a < a2``
  4       a2->a1      0 when ``a < a1``
  ======  ==========  ===========================================

  transitions fire until none does (at most four per cycle: the chain always
  stops in phase 0 or 2, whose exits contradict the conditions that led there);
- passive/active (ours): before the first detection (``sigma >= dsigma1`` or
  ``a < a1``) the WSP is passive and commands +3; detection makes the axle
  active in phase a1->a3; an active axle that has stayed in phase a2->a1 with
  ``sigma < dsigma1`` for ``t_quiet`` (1.5 s) becomes passive again.  So MSG1
  is silent on dry rail.

Constants that are ours (the source gives none): the initial thresholds,
``t_quiet``, and the reference-speed slopes (model.md §10
defaults).  All of them are tuned by :mod:`baselines.tune`; the tuned values
live in ``baselines/data/tuned.json`` and :func:`baselines.registry.load_params`
loads them.

>>> import numpy as np
>>> from envs.model.plant import RunSpec
>>> from envs.model.run import simulate
>>> tr = simulate(RunSpec(v0_kmh=80, condition="dry"), controller=Msg1())[0]
>>> int(tr.vent_slots.sum())
0
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from envs.model.ecu import Controller, EcuObs

from .ecu import KMH, RefSpeed, column

#: Seed 002 table 1: level by slide row (0..3) and phase column (0..4).
#: H = 0, P1..P3 = +1..+3, U1..U3 = -1..-3.
TABLE = np.array(
    [
        # a1->a3  a3->a4  a4->a4  a4->a2  a2->a1
        [0, 0, 3, 0, 2],  # sigma < dsigma1
        [-1, 0, 2, 0, 1],  # dsigma1 < sigma < dsigma2
        [-2, 0, 1, 0, 0],  # dsigma2 < sigma < dsigma3
        [-3, -3, -3, -3, -3],  # dsigma3 < sigma
    ],
    dtype=np.int64,
)

PHASE_NAMES = ("a1->a3", "a3->a4", "a4->a4", "a4->a2", "a2->a1")
PASSIVE = -1  # phase value reported for a passive axle


@dataclass(frozen=True)
class Msg1Params:
    """MSG1's free constants (initial values ours, every one tuned: docs/baselines.md).

    Any field may also be an array with one value per vehicle of the batch.
    """

    c1: float = 2.0  # [km/h] floor of dsigma1
    q1: float = 0.04  # [-] slope of dsigma1 in v_ref
    c2: float = 4.0  # [km/h]
    q2: float = 0.08  # [-]
    c3: float = 8.0  # [km/h]
    q3: float = 0.15  # [-]
    a1: float = -2.5  # [m/s^2] deceleration that starts a slide cycle
    a2: float = 0.0  # [m/s^2]
    a3: float = 0.5  # [m/s^2]
    a4: float = 2.0  # [m/s^2] strong re-acceleration
    t_quiet: float = 1.5  # [s] quiet time in a2->a1 below dsigma1 before going passive
    a_dec: float = 2.0  # [m/s^2] reference-speed estimator, model.md §10
    a_acc: float = 0.5  # [m/s^2]

    def to_dict(self) -> dict:
        """Plain dict (JSON)."""
        return {k: float(v) for k, v in asdict(self).items()}


def thresholds(p: Msg1Params, v_ref_kmh: np.ndarray, n: int | None = None) -> tuple[np.ndarray, ...]:
    """``dsigma_1..3`` [km/h] at ``v_ref_kmh`` (shape ``(n,)``), each ``(n, 1)``."""
    n = len(v_ref_kmh) if n is None else n
    v = np.asarray(v_ref_kmh, dtype=float).reshape(n, 1)
    return tuple(np.maximum(column(c, n), column(q, n) * v) for c, q in ((p.c1, p.q1), (p.c2, p.q2), (p.c3, p.q3)))


def slide_row(sigma: np.ndarray, d1: np.ndarray, d2: np.ndarray, d3: np.ndarray) -> np.ndarray:
    """Row of :data:`TABLE` (0..3) for slide ``sigma`` against the thresholds."""
    return (sigma >= d1).astype(np.int64) + (sigma >= d2) + (sigma >= d3)


def next_phase(phase: np.ndarray, a: np.ndarray, a1, a2, a3, a4) -> np.ndarray:
    """Apply the phase transitions of the state machine once (see the module docstring)."""
    return np.select(
        [
            (phase == 0) & (a > a3),
            (phase == 1) & (a >= a4),
            (phase == 1) & (a < a2),
            (phase == 2) & (a < a4),
            (phase == 3) & (a < a2),
            (phase == 4) & (a < a1),
        ],
        [1, 2, 4, 3, 4, 0],
        default=phase,
    )


class Msg1(Controller):
    """MSG1 decision-table WSP, batched over vehicles and axles (numpy, no per-vehicle loop).

    Attributes after :meth:`act`: ``phase`` (``(n, n_axles)``, 0..4, or
    :data:`PASSIVE`), ``sigma`` [km/h] and ``v_ref`` [m/s] of the last cycle.
    """

    name = "msg1"

    def __init__(self, params: Msg1Params | None = None):
        self.params = params or Msg1Params()

    def reset(self, n: int, n_axles: int, seed: int | None = None) -> None:
        """Start ``n`` new runs: every axle passive."""
        super().reset(n, n_axles, seed)
        p = self.params
        self.ref = RefSpeed(p.a_dec, p.a_acc)
        self.ref.reset(n)
        self._a = [column(x, n) for x in (p.a1, p.a2, p.a3, p.a4)]
        self._t_quiet = column(p.t_quiet, n)
        self.active = np.zeros((n, n_axles), dtype=bool)
        self._phase = np.zeros((n, n_axles), dtype=np.int64)
        self.quiet = np.zeros((n, n_axles))
        self._t = np.zeros(n)
        self.sigma = np.zeros((n, n_axles))
        self.v_ref = np.zeros(n)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the runs in ``mask`` (passive again)."""
        m = np.asarray(mask, dtype=bool)
        self.ref.reset_some(m)
        self.active[m] = False
        self._phase[m] = 0
        self.quiet[m] = 0.0
        self._t[m] = 0.0

    @property
    def phase(self) -> np.ndarray:
        """Phase index 0..4 per axle, :data:`PASSIVE` (-1) where passive."""
        return np.where(self.active, self._phase, PASSIVE)

    def act(self, obs: EcuObs) -> np.ndarray:
        """Levels from the decision table; +3 on passive axles."""
        a1, a2, a3, a4 = self._a
        v_ref = self.ref.update(obs)
        dt = np.maximum(obs.t - self._t, 0.0)[:, None]
        self._t = obs.t.copy()
        sigma = (v_ref[:, None] - obs.v_meas) / KMH
        a = obs.acc
        d1, d2, d3 = thresholds(self.params, v_ref / KMH, self.n)
        # detection: a passive axle becomes active, in phase a1->a3
        new = ~self.active & ((sigma >= d1) | (a < a1))
        self._phase[new] = 0
        self.quiet[new] = 0.0
        self.active |= new
        ph = self._phase
        for _ in range(4):
            nxt = next_phase(ph, a, a1, a2, a3, a4)
            if np.array_equal(nxt, ph):
                break
            ph = nxt
        self._phase = np.where(self.active, ph, 0)
        quiet = self.active & (self._phase == 4) & (sigma < d1)
        self.quiet = np.where(quiet, self.quiet + dt, 0.0)
        self.active &= self.quiet < self._t_quiet
        level = TABLE[slide_row(sigma, d1, d2, d3), self._phase]
        self.sigma, self.v_ref = sigma, v_ref
        return np.where(self.active, level, 3).astype(np.int64)
