"""``python -m envs.runs.simulate``: one braking, its metrics, and optionally a recorded run of it.

``python -m envs.runs.simulate --preset coach --v0 120 --mode R --condition dry --json``
runs one braking (no WSP unless ``--controller`` names another) and prints its
metrics and the model it used; ``--record RUN.csv`` also writes it as a
recorded run (docs/data.md) that ``python -m envs.runs.replay`` validates.
The simulation itself is :mod:`envs.model.run`; this command line sits in the
runs wing because it writes recorded runs, and names baselines only here.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from envs.model.effect_params import checked_effect_params, load_effect_params, params_set
from envs.model.params import ModelConfig, preset
from envs.model.plant import Plant, RunSpec
from envs.model.rail import CONDITIONS
from envs.model.run import RunTrace, simulate, summary


def _controller_by_name(name: str):
    """The baseline named ``name`` (an alias such as ``fuzzy_pi`` too); ``None`` for no WSP."""
    if name == "none":
        return None
    try:
        from baselines import registry
    except ImportError:
        raise ValueError(f"--controller {name!r}: the baselines package is not importable; only 'none' works") from None
    if registry.canonical(name) not in registry.CONTROLLERS:
        raise ValueError(f"--controller {name!r}: expected one of {registry.choices()}")
    return registry.CONTROLLERS[registry.canonical(name)]()


def _record(
    path: str, tr: RunTrace, run: RunSpec, vehicle: str, controller: str, cfg: ModelConfig, params_file: str | None
) -> dict:
    """Write ``tr`` as a recorded run at ``path`` (parents created); the keys ``main`` adds to its output."""
    from envs.model.effects import effects_spec
    from envs.runs.recorded import write_run

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    params = params_set(cfg)
    extra = {"controller": controller}
    if params:
        extra["simulated_effect_params"] = params
    write_run(
        p,
        tr,
        run,
        vehicle=vehicle,
        effects=cfg.effects,
        notes="written by python -m envs.runs.simulate --record",
        **extra,
    )
    cmd = f"python -m envs.runs.replay {shlex.quote(str(p))} --effects {effects_spec(cfg.effects)}"
    if params_file:
        cmd += f" --effect-params {shlex.quote(str(params_file))}"
    return {"recorded": str(p), "sidecar": str(p.with_suffix(".json")), "replay_command": cmd}


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: one braking, its metrics as text or JSON."""
    from envs.model.effects import EFFECTS_HELP, model_effects

    ap = argparse.ArgumentParser(prog="python -m envs.runs.simulate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="coach")
    ap.add_argument("--v0", type=float, default=120.0, help="speed at brake onset [km/h]")
    ap.add_argument("--mode", default="R", choices=["R", "P"])
    ap.add_argument("--condition", default="dry", help=f"one of {sorted(CONDITIONS)}")
    ap.add_argument("--gradient", type=float, default=0.0, help="gradient [per mille], + uphill")
    ap.add_argument("--drag", type=float, default=None, help="drag test of this many seconds at v0")
    ap.add_argument("--effects", default=None, help=EFFECTS_HELP)
    ap.add_argument("--effect-params", default=None, help="YAML/JSON file {effect: {parameter: value}}")
    ap.add_argument("--controller", default="none", help="a baseline (none, msg1, fuzzy or fuzzy_pi, oracle)")
    ap.add_argument(
        "--record",
        default=None,
        metavar="RUN.csv",
        help="also write the braking as a recorded run (RUN.csv or RUN.parquet with its RUN.json "
        "sidecar) at the sensor rate; missing folders are created",
    )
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
        run = RunSpec(
            v0_kmh=a.v0,
            mode=a.mode,
            gradient_permille=a.gradient,
            condition=a.condition,
            kind="drag" if a.drag else "stop",
            drag_s=a.drag or 20.0,
        )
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
    out = {
        "preset": a.preset,
        "v0_kmh": a.v0,
        "mode": a.mode,
        "condition": a.condition,
        "gradient_permille": a.gradient,
        "controller": name,
        "effects": sorted(cfg.effects),
        "effect_params": params_set(cfg),
        **summary(tr, float(ref.air_nl.sum())),
    }
    if trace:
        try:
            out.update(_record(a.record, tr, run, a.preset, name, cfg, a.effect_params))
        except (OSError, ValueError) as e:
            print(
                f"error: --record {a.record!r}: cannot be written ({getattr(e, 'strerror', None) or e})",
                file=sys.stderr,
            )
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
