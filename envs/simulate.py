"""Run brakings to the end with a controller and keep their traces.

``python -m envs.simulate --preset coach --v0 120 --mode R --condition dry --json``
runs one braking (no WSP unless ``--controller`` names another) and prints its
metrics and the model it used; ``--record RUN.csv`` also writes it as a
recorded run (docs/data.md) that ``python -m envs.replay`` validates.

>>> from envs.plant import RunSpec
>>> tr = simulate(RunSpec(v0_kmh=50, condition="dry"))[0]
>>> 80 < tr.stopping_distance_m < 110
True
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .effect_params import checked_effect_params, load_effect_params, params_set
from .params import KMH, ModelConfig, preset
from .plant import Plant, RunSpec
from .rail import CONDITIONS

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
    for c in range(max_cycles):
        if plant.done.all():
            break
        lv = np.asarray(levels(plant, c))
        lv_rows.append(lv.copy())
        active = ~plant.done
        t_before = plant.t.copy()
        plant.step(lv)
        tot["air"] += plant.d_air
        tot["esl"] += plant.d_slide_energy
        tot["ebr"] += plant.d_brake_energy
        tot["tl"] += plant.d_lock_time
        tot["tl30"] += plant.d_lock_time_30
        tot["nv"] += plant.d_vent_slots
        tot["wd"] += plant.watchdog
        tot["dv"] = np.maximum(tot["dv"], plant.slide_speed_max)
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
    lv_rows.append(plant.level.copy())
    E1 = plant.energy()
    stacked = {key: np.stack(val) for key, val in rows.items()}
    lv_all = np.stack(lv_rows)
    out = []
    for k in range(n):
        last = stop_cycle[k] if stop_cycle[k] >= 0 else len(stacked["t"]) - 1
        sl = slice(0, last + 1)
        tr = RunTrace(
            t=stacked["t"][sl, k], v=stacked["v"][sl, k], x=stacked["x"][sl, k],
            v_ref=stacked["v_ref"][sl, k], v_meas=stacked["v_meas"][sl, k],
            wheel_speed=stacked["wheel_speed"][sl, k], pressure=stacked["pressure"][sl, k],
            level=lv_all[sl, k], slide=stacked["slide"][sl, k], mu=stacked["mu"][sl, k],
            air_nl=tot["air"][k], slide_energy_j=tot["esl"][k], brake_energy_j=tot["ebr"][k],
            resistance_energy_j=float(eres[k]), gradient_energy_j=float(egrad[k]),
            lock_time_s=tot["tl"][k], lock_time_30_s=tot["tl30"][k], vent_slots=tot["nv"][k],
            watchdog_cycles=tot["wd"][k], slide_speed_max_ms=tot["dv"][k],
            stopping_distance_m=float(plant.stop_distance[k] if plant.done[k] else plant.x[k]),
            braking_time_s=float(plant.stop_time[k] if plant.done[k] else plant.t[k]),
            finished=bool(plant.done[k]), energy0_j=float(E0[k]), energy1_j=float(E1[k]))
        if plant.trace:
            a = np.stack(ts[k])
            tr.ts_t, tr.ts_v, tr.ts_x = a[:, 0], a[:, 1], a[:, 2]
            tr.ts_wheel, tr.ts_pressure = a[:, 3:3 + nax], a[:, 3 + nax:3 + 2 * nax]
        out.append(tr)
    return out


def controller_levels(controller) -> LevelSource:
    """A level source from a :class:`envs.ecu.Controller` (reset here)."""
    from envs.ecu import EcuObs

    def levels(plant: Plant, cycle: int) -> np.ndarray:
        if cycle == 0:
            controller.reset(plant.n, plant.n_axles)
        return controller.act(EcuObs.from_plant(plant, privileged=controller.privileged))

    return levels


def no_wsp(plant: Plant, cycle: int) -> np.ndarray:
    """Level +3 on every axle (model.md §4: a plain braked vehicle)."""
    return np.full((plant.n, plant.n_axles), 3, dtype=np.int64)


def simulate(runs: RunSpec | Sequence[RunSpec], config: ModelConfig | Sequence[ModelConfig] | None = None,
             controller=None, trace: bool = False, max_time_s: float = DEFAULT_MAX_TIME_S) -> list[RunTrace]:
    """Run brakings in one batch; ``controller`` None means no WSP."""
    runs = [runs] if isinstance(runs, RunSpec) else list(runs)
    plant = Plant.build(runs, config, trace=trace)
    src = no_wsp if controller is None else controller_levels(controller)
    return run_plant(plant, src, max_time_s=max_time_s)


def summary(tr: RunTrace, air_ref_nl: float | None = None) -> dict:
    """The metrics ``envs.simulate --json`` prints for one run."""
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


def _controller_by_name(name: str):
    """The baseline named ``name`` (an alias such as ``fuzzy_pi`` too); ``None`` for no WSP."""
    if name == "none":
        return None
    try:
        from baselines import registry
    except ImportError:
        raise ValueError(f"--controller {name!r}: the baselines package is not importable; only 'none' works") \
            from None
    if registry.canonical(name) not in registry.CONTROLLERS:
        raise ValueError(f"--controller {name!r}: expected one of {registry.choices()}")
    return registry.CONTROLLERS[registry.canonical(name)]()


def _record(path: str, tr: RunTrace, run: RunSpec, vehicle: str, controller: str, cfg: ModelConfig,
            params_file: str | None) -> dict:
    """Write ``tr`` as a recorded run at ``path`` (parents created); the keys ``main`` adds to its output."""
    from .effects import effects_spec
    from .recorded import write_run

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    params = params_set(cfg)
    extra = {"controller": controller}
    if params:
        extra["simulated_effect_params"] = params
    write_run(p, tr, run, vehicle=vehicle, effects=cfg.effects, notes="written by python -m envs.simulate --record",
              **extra)
    cmd = f"python -m envs.replay {shlex.quote(str(p))} --effects {effects_spec(cfg.effects)}"
    if params_file:
        cmd += f" --effect-params {shlex.quote(str(params_file))}"
    return {"recorded": str(p), "sidecar": str(p.with_suffix(".json")), "replay_command": cmd}


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: one braking, its metrics as text or JSON."""
    from .effects import EFFECTS_HELP, model_effects

    ap = argparse.ArgumentParser(prog="python -m envs.simulate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="coach")
    ap.add_argument("--v0", type=float, default=120.0, help="speed at brake onset [km/h]")
    ap.add_argument("--mode", default="R", choices=["R", "P"])
    ap.add_argument("--condition", default="dry", help=f"one of {sorted(CONDITIONS)}")
    ap.add_argument("--gradient", type=float, default=0.0, help="gradient [per mille], + uphill")
    ap.add_argument("--drag", type=float, default=None, help="drag test of this many seconds at v0")
    ap.add_argument("--effects", default=None, help=EFFECTS_HELP)
    ap.add_argument("--effect-params", default=None, help="YAML/JSON file {effect: {parameter: value}}")
    ap.add_argument("--controller", default="none", help="a baseline (none, msg1, fuzzy or fuzzy_pi, oracle)")
    ap.add_argument("--record", default=None, metavar="RUN.csv",
                    help="also write the braking as a recorded run (RUN.csv or RUN.parquet with its RUN.json "
                         "sidecar) at the sensor rate; missing folders are created")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    try:
        if a.record is not None and Path(a.record).suffix not in (".csv", ".parquet"):
            raise ValueError(f"--record {a.record!r}: expected a file name ending in .csv or .parquet")
        cfg = ModelConfig(vehicle=preset(a.preset), effects=model_effects(a.effects))
        if a.effect_params:
            cfg = cfg.with_effect_params(checked_effect_params(load_effect_params(a.effect_params), cfg.effects))
        if a.condition not in CONDITIONS:
            raise ValueError(f"--condition {a.condition!r}: expected one of {sorted(CONDITIONS)}")
        run = RunSpec(v0_kmh=a.v0, mode=a.mode, gradient_permille=a.gradient, condition=a.condition,
                      kind="drag" if a.drag else "stop", drag_s=a.drag or 20.0)
        ctrl = _controller_by_name(a.controller)
        Plant.build([run], cfg, prepare=False)  # validates before any work (and compiles nothing)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    trace = a.record is not None  # a recorded run is written at the sensor rate (a replay validates on it)
    if ctrl is None:  # no WSP: the run is its own air reference (one vehicle, the single env's stepper)
        tr = ref = simulate(run, cfg, trace=trace)[0]
    else:
        tr, ref = simulate(run, cfg, controller=ctrl, trace=trace)[0], simulate(run, cfg)[0]
    name = "none" if ctrl is None else ctrl.name
    out = {"preset": a.preset, "v0_kmh": a.v0, "mode": a.mode, "condition": a.condition,
           "gradient_permille": a.gradient, "controller": name, "effects": sorted(cfg.effects),
           "effect_params": params_set(cfg), **summary(tr, float(ref.air_nl.sum()))}
    if trace:
        try:
            out.update(_record(a.record, tr, run, a.preset, name, cfg, a.effect_params))
        except (OSError, ValueError) as e:
            print(f"error: --record {a.record!r}: cannot be written ({getattr(e, 'strerror', None) or e})",
                  file=sys.stderr)
            if a.json:  # what was computed is not lost
                print(json.dumps(out))
            return 2
    if a.json:
        print(json.dumps(out))
    else:
        for k, val in out.items():
            print(f"{k:>24}: {val}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
