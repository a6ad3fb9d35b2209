"""Batched simulations of recorded runs: multiple shooting, open-loop replay, closed loop.

Every simulation of the diagnosis goes through here, many model variants of
many runs in one kernel batch (:class:`envs.model.plant.Plant`), so that one kernel
call advances all of them.

- :func:`shoot`: multiple shooting.  The recorded ``cmd`` sequence is applied
  open loop and every ``horizon`` ECU cycles the model's state is restarted
  from the recorded one (vehicle speed, each axle's speed, each cylinder
  pressure when recorded); the prediction over each horizon is kept.  Hidden
  states (clamp force in the hysteresis band, rail energies, relay and
  coupler states, pad energy) carry over from the model itself (the rest of
  the train of ``train_coupling`` is shifted with the restarted vehicle
  speed: the coupler keeps the model's extension and relative speed).  Each
  prediction starts from measured values, so an error cannot grow beyond one
  horizon: this is the well-conditioned evidence;
- :func:`replay_open`: the whole run with the recorded ``cmd`` open loop
  (:func:`envs.runs.replay.cmd_schedule`), as :func:`envs.runs.replay.replay` does;
- :func:`replay_closed`: the whole run closed loop with a controller model
  (a name of :data:`baselines.registry.CONTROLLERS`).

Recorded signals are resampled once onto the sensor grid ``t = j T_s``
(:class:`RunData`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from envs.model.params import KMH, ModelConfig, TimeParams
from envs.model.plant import Plant
from envs.model.rail import Contamination
from envs.model.run import controller_levels, run_plant
from envs.runs.recorded import RecordedRun, cmd_schedule, from_trace

from .data import EVAL_END_KMH, RunData  # noqa: F401  (RunData: engine's input, in diagnosis.data)

BATCH_MAX = 192  # vehicles per kernel batch


@dataclass
class Model:
    """A model variant: the effects that are on and their parameter objects (envs.model.effect_params)."""

    effects: frozenset
    params: dict

    def config(self, run: RecordedRun, dt: float | None = None) -> ModelConfig:
        """The model configuration of this variant for ``run`` (its vehicle); ``dt`` overrides the step."""
        cfg = ModelConfig(vehicle=run.meta.vehicle_params(), effects=frozenset(self.effects))
        cfg = cfg.with_effect_params({k: v for k, v in self.params.items() if k in self.effects})
        if dt is not None:
            cfg = replace(cfg, time=TimeParams(dt=dt))
        return cfg


@dataclass
class Job:
    """One simulation: run ``data`` on model configuration ``cfg`` and contamination ``cont``."""

    data: RunData
    cfg: ModelConfig
    cont: Contamination


def _batches(jobs: Sequence[Job]) -> list[list[int]]:
    """Job indices grouped by run length (similar lengths share a batch) and by time step."""
    order = sorted(range(len(jobs)), key=lambda i: (jobs[i].cfg.time.dt, jobs[i].data.n_cycles))
    out, cur = [], []
    for i in order:
        if cur and (len(cur) >= BATCH_MAX or jobs[cur[0]].cfg.time.dt != jobs[i].cfg.time.dt):
            out.append(cur)
            cur = []
        cur.append(i)
    if cur:
        out.append(cur)
    return out


def shoot(jobs: Sequence[Job], horizon: int = 10, stride: int = 5) -> list[dict]:
    """Multiple shooting of every job: restart from the recorded state every ``horizon`` ECU cycles.

    Returns per job ``{"idx": grid indices kept, "v": (n,), "w": (n, nax), "p": (n, nax)}`` of the
    model's predictions [m/s, Pa] at every ``stride``-th sensor sample up to the job's ``n_eval``.
    """
    out: list[dict | None] = [None] * len(jobs)
    for bidx in _batches(jobs):
        bj = [jobs[i] for i in bidx]
        N = len(bj)
        nax = bj[0].data.n_axles
        plant = Plant.build([j.data.spec(j.cont) for j in bj], [j.cfg for j in bj], trace=True)
        pc = bj[0].data.per_cycle
        if int(round(plant.T_c / plant.T_s)) != pc:
            raise ValueError("the run grid and the model's T_s/T_c disagree")
        ncyc = np.array([j.data.n_cycles for j in bj])
        C = int(ncyc.max())
        lv = np.full((N, C, nax), 3, dtype=np.int64)
        rv = np.zeros((N, C + 1))
        rw = np.zeros((N, C + 1, nax))
        rp = np.full((N, C + 1, nax), np.nan)
        r_s = np.zeros((N, nax))
        for k, j in enumerate(bj):
            d = j.data
            lv[k, : d.n_cycles] = d.sched
            lv[k, d.n_cycles :] = d.sched[-1]
            rv[k, : d.n_cycles + 1] = d.reset_v
            rw[k, : d.n_cycles + 1] = d.reset_w
            if d.reset_p is not None:
                rp[k, : d.n_cycles + 1] = d.reset_p
            err = j.cfg.params_of("sensor").radius_error if "sensor" in j.cfg.effects else 0.0
            r_s[k] = j.cfg.vehicle.r * (1.0 + err)
        tc = np.array(["train_coupling" in j.cfg.effects for j in bj])
        keep = np.arange(stride - 1, pc, stride)
        rows = np.zeros((N, C, len(keep), plant.TR.shape[2]))
        plant.reset()
        for c in range(C):
            if c > 0 and c % horizon == 0:
                ks = np.flatnonzero(c < ncyc)
                if ks.size:
                    # the rest of the train (train_coupling) moves with the restarted vehicle: the
                    # coupler keeps the model's own extension and relative speed
                    # (the recorded pressures where the runs have them: NaN rows keep the model's)
                    plant.restart(
                        ks,
                        rv[ks, c],
                        rw[ks, c],
                        r_s[ks],
                        pressure=rp[ks, c],
                        move_train=tc[ks],
                        stopped_below=0.6 * KMH,
                    )
            plant.step(lv[:, c])
            rows[:, c] = plant.TR[:, keep, :]
        for k, j in enumerate(bj):
            d = j.data
            flat = rows[k].reshape(C * len(keep), -1)
            gidx = (np.arange(C)[:, None] * pc + keep[None, :]).ravel()
            m = gidx < d.n_eval
            out[bidx[k]] = {
                "idx": gidx[m],
                "v": flat[m, 0],
                "w": flat[m, 2 : 2 + nax],
                "p": flat[m, 2 + nax : 2 + 2 * nax],
            }
    return out


def _max_time(d: RunData) -> float:
    return min(400.0, 1.6 * float(d.run.t[-1]) + 20.0)


def replay_open(jobs: Sequence[Job], trace: bool = False) -> list[RecordedRun]:
    """Whole-run open-loop replays of the recorded cmd, one :class:`RecordedRun` per job.

    Cycle-rate rows (10 Hz) unless ``trace`` (sensor rate): the EN metrics need no more, and
    the sensor-rate trace costs a Python loop per sample.
    """
    out: list[RecordedRun | None] = [None] * len(jobs)
    for bidx in _batches(jobs):
        bj = [jobs[i] for i in bidx]
        plant = Plant.build([j.data.spec(j.cont) for j in bj], [j.cfg for j in bj], trace=trace)
        T_max = max(_max_time(j.data) for j in bj)
        C = int(np.ceil(T_max / plant.T_c)) + 1
        lv = np.stack([cmd_schedule(j.data.run, plant.T_c, C) for j in bj])

        def levels(_p, c, lv=lv):
            return lv[:, min(c, C - 1)]

        for k, tr in enumerate(run_plant(plant, levels, max_time_s=T_max)):
            out[bidx[k]] = from_trace(tr, bj[k].data.run.meta)
    return out


def replay_closed(jobs: Sequence[Job], controller: str, trace: bool = False) -> list[RecordedRun]:
    """Whole-run closed-loop runs with the controller model ``controller`` (a registry name or
    :func:`baselines.registry.controller_key`: a name with the recorded constants).

    Rows as :func:`replay_open`.
    """
    from baselines.registry import make_keyed

    out: list[RecordedRun | None] = [None] * len(jobs)
    for bidx in _batches(jobs):
        bj = [jobs[i] for i in bidx]
        plant = Plant.build([j.data.spec(j.cont) for j in bj], [j.cfg for j in bj], trace=trace)
        T_max = max(_max_time(j.data) for j in bj)
        ctrl = make_keyed(controller)
        for k, tr in enumerate(run_plant(plant, controller_levels(ctrl), max_time_s=T_max)):
            out[bidx[k]] = from_trace(tr, bj[k].data.run.meta)
    return out
