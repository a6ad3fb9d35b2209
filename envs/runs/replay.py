"""Replay a recorded run open loop on the model and print the EN 15595 validation metrics.

``python -m envs.runs.replay RUN.csv [--effects a,-b|none,a] [--effect-params FILE] [--adhesion FILE] [--json]``

The recorded test (sidecar: preset and ``vehicle_overrides``, ``v0_kmh``,
brake mode, gradient, condition, kind ``stop`` or ``drag``) is simulated with
the recorded ``cmd`` levels applied open loop: ECU cycle ``k`` gets the
command in force at ``t = k T_c``, i.e. that of the last recorded sample with
``t <= k T_c + CMD_TOL_S``; before the first sample and without ``cmd``
columns every axle gets +3 (no WSP); past the recording the last command is
held.  The simulation is traced at the sensor rate and compared with the
recording by :func:`envs.runs.validation.validate`.

Choices:

- ``--effects`` is the nominal model plus the effects named, ``-name``
  removes one, ``none`` is the base model and ``none,a,b`` exactly ``a`` and
  ``b`` (:func:`envs.model.effects.model_effects`, the same for every entry point);
- a recording with ``condition: null`` (adhesion not known) is replayed on
  :data:`DEFAULT_CONDITION` (``low``, the suite's wet-rail condition), and the
  output says so (``condition_assumed: true`` and a ``note``), unless
  ``--adhesion FILE`` gives the rail (what ``diagnose.py`` estimated for it);
- ``--effect-params FILE`` (YAML or JSON ``{effect: {parameter: value}}``,
  :mod:`envs.model.effect_params`): parameters of effects that are on;
- exit status 0 whenever the replay ran (``validated`` says whether it
  passed), 2 for a bad file or bad arguments (message on stderr).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from envs.model.effect_params import checked_effect_params, load_effect_params, params_set
from envs.model.effects import EFFECTS_HELP, model_effects
from envs.model.json_safe import json_safe
from envs.model.params import ModelConfig
from envs.model.plant import Plant
from envs.model.rail import Contamination
from envs.model.run import DEFAULT_MAX_TIME_S, run_plant
from envs.runs.recorded import RecordedRun, RecordedRunError, cmd_schedule, from_trace, read_run  # noqa: F401  (cmd_schedule: the replay's level schedule)

DEFAULT_CONDITION = "low"  # suite.md §1: what an unknown adhesion is replayed on


def config_for(run: RecordedRun, effects=None, effect_params: dict | None = None) -> ModelConfig:
    """Build the model configuration a replay of ``run`` uses (its vehicle, the chosen effects)."""
    eff = model_effects(effects)
    base = ModelConfig(vehicle=run.meta.vehicle_params(), effects=eff)
    return base.with_effect_params(checked_effect_params(effect_params or {}, eff))


def load_adhesion(path: str | Path) -> Contamination:
    """Read an ``--adhesion`` file: a rail's contamination as JSON or YAML (``mu_min``, ``mu_max``, ``segments``, ...).

    The keys are the fields of :class:`envs.model.rail.Contamination`; ``diagnose.py``
    writes one per run of unknown adhesion (``OUT/replay/NAME.adhesion.json``).
    """
    from envs.model.rail import contamination_from_dict
    from envs.model.textfile import read_json_or_yaml

    p = Path(path)
    data = read_json_or_yaml(p)
    if not isinstance(data, dict):
        raise ValueError(f"{p}: expected a mapping of contamination fields {{mu_min, mu_max, segments, ...}}")
    try:
        return contamination_from_dict(data, where=str(p))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{p}: {e}" if str(p) not in str(e) else str(e)) from None


def simulate_recorded(
    run: RecordedRun,
    cfg: ModelConfig,
    condition_default: str = DEFAULT_CONDITION,
    max_time_s: float = DEFAULT_MAX_TIME_S,
    adhesion: Contamination | None = None,
) -> RecordedRun:
    """Simulate ``run``'s test with its cmd open loop; the result as a :class:`RecordedRun`.

    ``adhesion`` (a contamination) replaces the rail of the sidecar's condition.
    """
    spec = run.run_spec(condition_default)
    if adhesion is not None:
        spec = replace(spec, condition=adhesion)
    plant = Plant.build([spec], cfg, trace=True)
    sched = cmd_schedule(run, plant.T_c, int(np.ceil(max_time_s / plant.T_c)) + 1)

    def levels(_plant: Plant, cycle: int) -> np.ndarray:
        return sched[min(cycle, len(sched) - 1)][None, :]

    trace = run_plant(plant, levels, max_time_s=max_time_s)[0]
    return from_trace(trace, run.meta)


def replay(
    run: RecordedRun,
    effects=None,
    effect_params: dict | None = None,
    condition_default: str = DEFAULT_CONDITION,
    adhesion: Contamination | None = None,
    adhesion_source: str | None = None,
) -> dict:
    """Replay ``run`` open loop with ``effects`` (``None`` = nominal) and return the validation metrics.

    ``adhesion`` (a :class:`envs.model.rail.Contamination`, e.g. a diagnosis's estimate
    from ``--adhesion FILE``, named by ``adhesion_source``) replaces the rail of
    the sidecar's condition.  The dict has the keys of
    :func:`envs.runs.validation.validate` plus ``file``, ``test``, ``vehicle``,
    ``effects``, ``effect_params`` (those set), ``condition``,
    ``condition_assumed``, ``adhesion`` and ``note`` (null unless the condition
    was assumed or given).
    """
    from envs.runs.validation import validate

    cfg = config_for(run, effects, effect_params)
    sim = simulate_recorded(run, cfg, condition_default, adhesion=adhesion)
    assumed = run.meta.condition is None and adhesion is None
    if adhesion is not None:
        cond = None
        note = f"adhesion given ({adhesion_source or 'a contamination'}), not the sidecar's condition"
    else:
        cond = condition_default if assumed else run.meta.condition
        note = f"adhesion condition unknown (null in the sidecar): replayed on {cond!r}" if assumed else None
    head = {
        "file": str(run.path) if run.path else None,
        "test": run.meta.test,
        "vehicle": run.meta.vehicle,
        "effects": sorted(cfg.effects),
        "effect_params": params_set(cfg),
        "condition": cond,
        "condition_assumed": assumed,
        "adhesion": None if adhesion is None else asdict(adhesion),
        "note": note,
        "cmd_recorded": run.cmd is not None,
    }
    return json_safe({**head, **validate(run, sim)})


SUMMARY_KEYS = (
    "file",
    "test",
    "effects",
    "condition",
    "note",
    "distance_real_m",
    "distance_sim_m",
    "distance_error_pct",
    "speed_error_max_kmh",
    "as_error_pct",
    "as_error_checked_pct",
    "distance_theory_m",
    "dry_error_pct",
    "validated",
)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join("-" if x is None else _fmt(x) for x in v) + "]"
    return str(v)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: replay one recorded run, print its validation metrics (text or ``--json``)."""
    ap = argparse.ArgumentParser(prog="python -m envs.runs.replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="recorded run: NAME.csv or NAME.parquet with NAME.json beside it")
    ap.add_argument("--effects", default=None, help=EFFECTS_HELP)
    ap.add_argument("--effect-params", default=None, help="YAML/JSON file of effect parameters")
    ap.add_argument(
        "--adhesion",
        default=None,
        metavar="FILE",
        help="JSON/YAML contamination of the rail (mu_min, mu_max, segments, ...) replacing the sidecar's "
        "condition, e.g. a run's estimate that diagnose.py wrote (OUT/replay/NAME.adhesion.json)",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    try:
        run = read_run(a.run)
        adh = None if a.adhesion is None else load_adhesion(a.adhesion)
        out = replay(run, a.effects, load_effect_params(a.effect_params), adhesion=adh, adhesion_source=a.adhesion)
    except (RecordedRunError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(out))
    else:
        for k in SUMMARY_KEYS:
            if out.get(k) is not None:
                print(f"{k:>22}: {_fmt(out[k])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
