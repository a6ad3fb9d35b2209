"""The tuning score of the baselines and the lean batched rollout it is computed from.

:func:`rollout` runs a :class:`envs.model.ecu.Controller` over one
:class:`envs.model.plant.Plant` (many rows) to the end and keeps only totals (no
per-cycle trace), so that a whole CMA population times the tuning set fits in
one plant.  Its totals equal those of :func:`envs.model.run.simulate`
(``tests/baselines/test_baselines.py`` checks it).

:func:`score` is the one definition of what tuning minimises (lower is
better), per run ``k`` of the tuning set, against no WSP on the same run::

    J = mean_stop( s_k / s_none_k )                       distance, stop runs only
      + W_LOCK  * mean( sum_i lock_i )                     [axle-s] lock above 30 km/h
                                                           (drag runs: any lock)
      + W_SLIDE * mean( sum_i t(v - omega_i r > SLIDE_LIMIT_KMH) )   [axle-s] wheel protection
      + W_AIR   * mean( air_k / air_none_k )               relative air (model.md §11)
      + W_UNFINISHED * share of stop runs not at standstill within the time limit
      + W_VIOLATION * share of runs that break a suite criterion

The last term makes the suite's pass/fail criteria constraints of the
tuning, not only small weights: a run breaks a criterion when it is a dry
run (``dry_run``: no contamination at all) on which the WSP is not silent
(any vented slot or any cycle below +3 on any axle, suite.md §2), when any
axle locks above 30 km/h (drag runs: locks at all), or when a stop does not
finish.  One such run in a tuning set of 136 costs about 7 % of stopping
distance, more than any tuning gains on the rest.  The time with a slide
speed above 30 km/h stays a weighted term, not a constraint: as a
constraint (more than 10 s on one axle breaks a run) it made the tuned
MSG1 brake 15-20 % longer on the whole set, because on very low rails at
speed (``mu_min`` 0.02-0.04) every controller of MSG1's form slides that
fast for a while (docs/baselines.md).

The weights are ours: one axle-second of lock above 30 km/h costs as much
as a stop 100 % longer (locks are what the suite fails on, suite.md §2); an
axle-second of slide speed above 30 km/h (tread damage risk, suite.md §3)
costs as much as 3 % of distance (at 0.1, with the very-low runs in the
set, the tuned MSG1 traded 10 % longer stops on the whole set for a third of
the slide time); air is a tie-breaker (relative air 3 costs as much as
1.5 % distance).

>>> from envs.model.plant import Plant, RunSpec
>>> from envs.model.run import simulate
>>> from envs.model.ecu import NoWsp
>>> run = RunSpec(v0_kmh=50, condition="dry")
>>> tot = rollout(Plant.build([run]), NoWsp())
>>> bool(tot.finished[0]) and float(tot.stop_m[0]) == simulate(run)[0].stopping_distance_m
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from envs.model.ecu import Controller, EcuObs
from envs.model.params import KMH  # the one copy of the unit
from envs.model.run import run_cycles

W_LOCK = 1.0  # [1 / axle-s] lock above 30 km/h
W_SLIDE = 0.03  # [1 / axle-s] slide speed above SLIDE_LIMIT_KMH
W_AIR = 0.005  # [-] per unit of relative air
W_UNFINISHED = 2.0  # [-] per unfinished stop (share)
W_VIOLATION = 10.0  # [-] per run that breaks a suite criterion (share of the set)
SLIDE_LIMIT_KMH = 30.0  # [km/h] wheel-protection limit on the slide speed v - omega r (suite.md §3)
GM_SPEED_KMH = 60.0  # [km/h] GM counts from brake onset down to this speed (suite.md §3, the HIL-WSP rig paper eq. 6)
GM_SLIDE = 0.10  # [-] GM counts time with slide above this
MAX_TIME_S = 200.0  # [s] a run still going then is cut and counted unfinished


@dataclass
class Totals:
    """Whole-run totals of every row of a plant (all per-axle arrays ``(n, n_axles)``)."""

    stop_m: np.ndarray  # [m] stopping distance (distance run when unfinished)
    time_s: np.ndarray  # [s] braking time
    finished: np.ndarray  # bool
    drag: np.ndarray  # bool: drag test
    lock_s: np.ndarray  # [s] any lock
    lock30_s: np.ndarray  # [s] lock with the vehicle above 30 km/h
    slide_hi_s: np.ndarray  # [s] slide speed above SLIDE_LIMIT_KMH (cycle-sampled)
    gm_hi_s: np.ndarray  # [s] slide above GM_SLIDE while v > GM_SPEED_KMH (cycle-sampled)
    gm_t_s: np.ndarray  # [s] (n,) time with v > GM_SPEED_KMH
    air_nl: np.ndarray  # [NL] (n,) whole vehicle
    vent_slots: np.ndarray  # valve slots in V
    wsp_cycles: np.ndarray  # ECU cycles commanded below +3 (hold or release) while the run lasts
    dry_run: np.ndarray  # bool (n,): a dry rail with no contamination anywhere (the WSP must be silent)

    @property
    def gm_pct(self) -> np.ndarray:
        """GM per row [%]: mean over axles of the share of time above 60 km/h with slide > 10 %."""
        return 100.0 * (self.gm_hi_s / np.maximum(self.gm_t_s, 1e-9)[:, None]).mean(axis=1)


def rollout(plant, controller: Controller, max_time_s: float = MAX_TIME_S, seed: int | None = None) -> Totals:
    """Reset ``plant`` and ``controller``, run every row to its end, return the totals.

    Slide-speed and GM times are sampled once per ECU cycle (end-of-cycle
    values times ``T_c``).
    """
    plant.reset()
    n, nax = plant.n, plant.n_axles
    controller.reset(n, nax, seed)
    z = lambda: np.zeros((n, nax))
    lock, lock30, hi, gm_hi, nvent, nwsp = z(), z(), z(), z(), z(), z()
    gm_t, air = np.zeros(n), np.zeros(n)
    Tc = plant.T_c

    def levels(plant, cycle: int) -> np.ndarray:
        return np.asarray(controller.act(EcuObs.from_plant(plant, privileged=controller.privileged)), dtype=np.int64)

    def after(plant, cycle: int, lv: np.ndarray, active: np.ndarray, t_before: np.ndarray) -> None:
        nonlocal lock, lock30, hi, gm_hi, nvent, nwsp, gm_t, air
        nwsp += active[:, None] & (lv < 3)
        lock += plant.d_lock_time
        lock30 += plant.d_lock_time_30
        nvent += plant.d_vent_slots
        air += plant.d_air.sum(axis=1)
        v = plant.v[:, None]
        act = active[:, None]
        hi += Tc * (act & (v - plant.wheel_speed > SLIDE_LIMIT_KMH * KMH))
        fast = active & (plant.v > GM_SPEED_KMH * KMH)
        gm_t += Tc * fast
        gm_hi += Tc * (fast[:, None] & (plant.slide > GM_SLIDE))

    run_cycles(plant, levels, int(np.ceil(max_time_s / Tc)), after)
    done = plant.done.copy()
    drag = np.array([r.kind == "drag" for r in plant.runs])
    return Totals(
        stop_m=np.where(done, plant.stop_distance, plant.x),
        time_s=np.where(done, plant.stop_time, plant.t),
        finished=done,
        drag=drag,
        lock_s=lock,
        lock30_s=lock30,
        slide_hi_s=hi,
        gm_hi_s=gm_hi,
        gm_t_s=gm_t,
        air_nl=air,
        vent_slots=nvent,
        wsp_cycles=nwsp,
        dry_run=np.array([is_dry_run(r) for r in plant.runs]),
    )


def is_dry_run(run) -> bool:
    """Whether ``run`` brakes on a dry rail with no contamination anywhere (where a WSP must stay silent)."""
    from envs.model.rail import Contamination, condition

    c = run.condition if isinstance(run.condition, Contamination) else condition(run.condition)
    return not c.segments and c.mu_min >= c.mu_max


def score_parts(tot: Totals, ref: Totals) -> dict[str, np.ndarray]:
    """Per-run terms of :func:`score` (before the weights), each ``(n,)``; ``ref`` is no WSP on the same runs."""
    stop = ~tot.drag
    dist = np.where(stop, tot.stop_m / np.maximum(ref.stop_m, 1e-9), np.nan)
    lock = np.where(stop, tot.lock30_s.sum(axis=1), tot.lock_s.sum(axis=1))
    slide = tot.slide_hi_s.sum(axis=1)
    unfinished = stop & ~tot.finished
    loud = tot.dry_run & ((tot.vent_slots.sum(axis=1) > 0) | (tot.wsp_cycles.sum(axis=1) > 0))
    broken = loud | (lock > 0.0) | unfinished
    return {
        "distance": dist,
        "lock": lock,
        "slide": slide,
        "air": tot.air_nl / np.maximum(ref.air_nl, 1e-9),
        "unfinished": np.where(stop, unfinished.astype(float), np.nan),
        "violation": broken.astype(float),
    }


def score(tot: Totals, ref: Totals) -> dict[str, float]:
    """Return the tuning score ``J`` (key ``"score"``, lower is better) and its weighted terms."""
    p = score_parts(tot, ref)
    terms = {
        "distance": float(np.nanmean(p["distance"])),
        "lock": W_LOCK * float(p["lock"].mean()),
        "slide": W_SLIDE * float(p["slide"].mean()),
        "air": W_AIR * float(p["air"].mean()),
        "unfinished": W_UNFINISHED * float(np.nanmean(p["unfinished"])),
        "violation": W_VIOLATION * float(p["violation"].mean()),
    }
    return {"score": sum(terms.values()), **terms}


def block_scores(tot: Totals, ref: Totals, blocks: int) -> list[dict[str, float]]:
    """Return :func:`score` of each of ``blocks`` equal consecutive blocks of rows (one candidate each).

    ``ref`` holds no WSP on one block's runs (the runs every block repeats).
    """
    n = len(tot.stop_m) // blocks
    out = []
    for b in range(blocks):
        sl = slice(b * n, (b + 1) * n)
        part = Totals(**{k: getattr(tot, k)[sl] for k in tot.__dataclass_fields__})
        out.append(score(part, ref))
    return out
