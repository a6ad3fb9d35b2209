"""Run brakings to the end with a controller and keep their traces.

:func:`run_plant` steps a :class:`envs.model.plant.Plant` to the end of every
run with a level source and returns one :class:`RunTrace` per vehicle;
:func:`simulate` does it for a list of runs.  The command line that runs one
braking and records it is ``python -m envs.runs.simulate``.

>>> from envs.model.plant import RunSpec
>>> tr = simulate(RunSpec(v0_kmh=50, condition="dry"))[0]
>>> 80 < tr.stopping_distance_m < 110
True
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from envs.model.params import KMH, ModelConfig
from envs.model.plant import Plant, RunSpec

DEFAULT_MAX_TIME_S = 400.0  # [s] a braking still running then is cut (and flagged)


@dataclass
class RunTrace:
    """One vehicle's braking: per-cycle samples (index 0 = brake onset) and totals.

    Cycle arrays have ``n_cycles + 1`` rows; per-axle ones are ``(rows, n_axles)``.
    The sensor-rate arrays (``ts_*``) exist when the run was traced.
    """

    t: np.ndarray  # [s]
    v: np.ndarray  # [m/s] true vehicle speed
    x: np.ndarray  # [m]
    v_ref: np.ndarray  # [m/s]
    v_meas: np.ndarray  # [m/s] ECU speed per axle
    wheel_speed: np.ndarray  # [m/s] true omega r per axle
    pressure: np.ndarray  # [Pa]
    level: np.ndarray  # level applied during the cycle that starts at this row
    slide: np.ndarray  # [-] true slide
    mu: np.ndarray  # [-]
    air_nl: np.ndarray  # [NL] per axle, whole run
    slide_energy_j: np.ndarray  # [J] per axle
    brake_energy_j: np.ndarray  # [J] per axle
    resistance_energy_j: float
    gradient_energy_j: float
    lock_time_s: np.ndarray  # [s] per axle
    lock_time_30_s: np.ndarray  # [s] per axle, vehicle above 30 km/h
    vent_slots: np.ndarray  # per axle
    watchdog_cycles: np.ndarray  # per axle, cycles in which the safety timer forced F
    slide_speed_max_ms: np.ndarray  # [m/s] per axle
    stopping_distance_m: float
    braking_time_s: float
    finished: bool  # False when cut at the time limit
    energy0_j: float
    energy1_j: float
    ts_t: np.ndarray | None = None  # [s] sensor-rate rows
    ts_v: np.ndarray | None = None  # [m/s]
    ts_x: np.ndarray | None = None  # [m]
    ts_wheel: np.ndarray | None = None  # [m/s] sampled axle speeds
    ts_pressure: np.ndarray | None = None  # [Pa]
    extra: dict = field(default_factory=dict)


LevelSource = Callable[[Plant, int], np.ndarray]
#: ``after(plant, cycle, levels, active, t_before)``: called after each step of :func:`run_cycles`
AfterStep = Callable[[Plant, int, np.ndarray, np.ndarray, np.ndarray], None]


def run_cycles(
    plant: Plant,
    levels: LevelSource,
    max_cycles: int,
    after: AfterStep | None = None,
    step: Callable[[np.ndarray], object] | None = None,
) -> int:
    """The one rollout loop: step ``plant`` cycle by cycle until every vehicle is done; the cycles run.

    Each cycle: ``levels(plant, cycle)`` gives the ``(n, n_axles)`` levels, ``step`` applies them
    (default :meth:`Plant.step`; the vector env steps through its own ``step``), then
    ``after(plant, cycle, levels, active, t_before)`` reads what the cycle did (``active``: the
    rows not done before it, ``t_before`` their time).  At most ``max_cycles`` cycles.  The plant
    is not reset here: :func:`run_plant`, :func:`baselines.score.rollout` and the vector env's
    :func:`envs.rl.vector_env.run_controller` reset what they run and then come here.
    """
    step = plant.step if step is None else step
    for c in range(int(max_cycles)):
        if plant.done.all():
            return c
        active = ~plant.done
        t_before = plant.t  # a fresh array (step count times dt)
        lv = np.asarray(levels(plant, c))
        step(lv)
        if after is not None:
            after(plant, c, lv, active, t_before)
    return int(max_cycles)


def run_plant(plant: Plant, levels: LevelSource, max_time_s: float = DEFAULT_MAX_TIME_S) -> list[RunTrace]:
    """Reset ``plant``, step it until every vehicle is done, return one trace per vehicle.

    ``levels(plant, cycle)`` gives the ``(n, n_axles)`` levels of each cycle.
    """
    plant.reset()
    n, nax = plant.n, plant.n_axles
    max_cycles = int(np.ceil(max_time_s / plant.T_c))
    E0 = plant.energy()
    rows = {k: [] for k in ("t", "v", "x", "v_ref", "v_meas", "wheel_speed", "pressure", "slide", "mu")}
    lv_rows = []
    tot = {k: np.zeros((n, nax)) for k in ("air", "esl", "ebr", "tl", "tl30", "nv", "wd", "dv")}
    eres = np.zeros(n)
    egrad = np.zeros(n)
    ts = [[] for _ in range(n)]
    stop_cycle = np.full(n, -1)

    def record():
        for key in rows:
            rows[key].append(np.array(getattr(plant, key), dtype=float, copy=True))

    record()
    if plant.trace:
        for k in range(n):
            ts[k].append(np.concatenate([[0.0, plant.v[k], 0.0], plant.v_meas[k], plant.pressure[k]]))

    def after(plant: Plant, c: int, lv: np.ndarray, active: np.ndarray, t_before: np.ndarray) -> None:
        lv_rows.append(lv.copy())
        tot["air"] += plant.d_air
        tot["esl"] += plant.d_slide_energy
        tot["ebr"] += plant.d_brake_energy
        tot["tl"] += plant.d_lock_time
        tot["tl30"] += plant.d_lock_time_30
        tot["nv"] += plant.d_vent_slots
        tot["wd"] += plant.watchdog
        tot["dv"] = np.maximum(tot["dv"], plant.slide_speed_max)
        nonlocal eres, egrad
        eres += plant.d_resistance_energy
        egrad += plant.d_gradient_energy
        record()
        if plant.trace:
            for k in np.flatnonzero(active):
                tr = plant.trace_rows(k)
                tt = t_before[k] + plant.T_s * np.arange(1, len(tr) + 1)
                for j, row in enumerate(tr):
                    ts[k].append(np.concatenate([[tt[j]], row]))
        stop_cycle[(stop_cycle < 0) & plant.done] = c + 1

    run_cycles(plant, levels, max_cycles, after)
    lv_rows.append(plant.level.copy())
    E1 = plant.energy()
    stacked = {key: np.stack(val) for key, val in rows.items()}
    lv_all = np.stack(lv_rows)
    out = []
    for k in range(n):
        last = stop_cycle[k] if stop_cycle[k] >= 0 else len(stacked["t"]) - 1
        sl = slice(0, last + 1)
        tr = RunTrace(
            t=stacked["t"][sl, k],
            v=stacked["v"][sl, k],
            x=stacked["x"][sl, k],
            v_ref=stacked["v_ref"][sl, k],
            v_meas=stacked["v_meas"][sl, k],
            wheel_speed=stacked["wheel_speed"][sl, k],
            pressure=stacked["pressure"][sl, k],
            level=lv_all[sl, k],
            slide=stacked["slide"][sl, k],
            mu=stacked["mu"][sl, k],
            air_nl=tot["air"][k],
            slide_energy_j=tot["esl"][k],
            brake_energy_j=tot["ebr"][k],
            resistance_energy_j=float(eres[k]),
            gradient_energy_j=float(egrad[k]),
            lock_time_s=tot["tl"][k],
            lock_time_30_s=tot["tl30"][k],
            vent_slots=tot["nv"][k],
            watchdog_cycles=tot["wd"][k],
            slide_speed_max_ms=tot["dv"][k],
            stopping_distance_m=float(plant.stop_distance[k] if plant.done[k] else plant.x[k]),
            braking_time_s=float(plant.stop_time[k] if plant.done[k] else plant.t[k]),
            finished=bool(plant.done[k]),
            energy0_j=float(E0[k]),
            energy1_j=float(E1[k]),
        )
        if plant.trace:
            a = np.stack(ts[k])
            tr.ts_t, tr.ts_v, tr.ts_x = a[:, 0], a[:, 1], a[:, 2]
            tr.ts_wheel, tr.ts_pressure = a[:, 3 : 3 + nax], a[:, 3 + nax : 3 + 2 * nax]
        out.append(tr)
    return out


def controller_levels(controller) -> LevelSource:
    """A level source from a :class:`envs.model.ecu.Controller` (reset here)."""
    from envs.model.ecu import EcuObs

    def levels(plant: Plant, cycle: int) -> np.ndarray:
        if cycle == 0:
            controller.reset(plant.n, plant.n_axles)
        return controller.act(EcuObs.from_plant(plant, privileged=controller.privileged))

    return levels


def no_wsp(plant: Plant, cycle: int) -> np.ndarray:
    """Level +3 on every axle (model.md §4: a plain braked vehicle)."""
    return np.full((plant.n, plant.n_axles), 3, dtype=np.int64)


def simulate(
    runs: RunSpec | Sequence[RunSpec],
    config: ModelConfig | Sequence[ModelConfig] | None = None,
    controller=None,
    trace: bool = False,
    max_time_s: float = DEFAULT_MAX_TIME_S,
) -> list[RunTrace]:
    """Run brakings in one batch; ``controller`` None means no WSP."""
    runs = [runs] if isinstance(runs, RunSpec) else list(runs)
    plant = Plant.build(runs, config, trace=trace)
    src = no_wsp if controller is None else controller_levels(controller)
    return run_plant(plant, src, max_time_s=max_time_s)


def summary(tr: RunTrace, air_ref_nl: float | None = None) -> dict:
    """The metrics ``envs.model.run --json`` prints for one run."""
    air = float(tr.air_nl.sum())
    return {
        "stopping_distance_m": round(tr.stopping_distance_m, 3),
        "braking_time_s": round(tr.braking_time_s, 3),
        "finished": tr.finished,
        "lock_time_above_30_s": [round(float(a), 3) for a in tr.lock_time_30_s],
        "lock_time_s": [round(float(a), 3) for a in tr.lock_time_s],
        "vent_slots": [int(a) for a in tr.vent_slots],
        "air_nl": round(air, 3),
        "air_rel": round(air / air_ref_nl, 4) if air_ref_nl else 1.0,
        "max_slide_speed_kmh": [round(float(a) / KMH, 2) for a in tr.slide_speed_max_ms],
    }
