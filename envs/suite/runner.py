"""The batched suite runner: every test x repetition x controller of a campaign in one plant.

One :class:`envs.model.plant.Plant` holds a row per (test, controller, repetition);
each ECU cycle every controller acts once, batched, on its own rows (an index
array into the plant), so there is no per-vehicle Python loop and the whole
campaign is one kernel call per cycle.  Repetition ``k`` of a test has the
same run and model for every controller (:meth:`Suite.repetition`), so the
comparisons are paired.  Rows are ordered by the expected length of their
run, so that the kernel's blocks of vehicles finish together.

Three reference controllers are always simulated (role ``"reference"``
when not asked for): ``none`` (the air reference: relative air =
air / air of ``none`` in the same test and repetition; and the dry
reference distance of ``max_ratio_to``: the mean over the repetitions of
``none``'s distance in the referenced test), ``oracle`` (the
adhesion utilisation ``eta = s_oracle / s``, suite.md §3) and ``msg1`` (the
baseline of the paired differences in the report).

The runner takes controller objects (or factories) and never looks a name
up: baselines sit above this package.  Names become controllers, with the
references added, in the command line's :func:`envs.suite.cli.resolve_controllers`:

>>> from envs.suite.cli import resolve_controllers
>>> from envs.suite.programme import load_suite
>>> ctrls, roles = resolve_controllers(["none"])
>>> camp = run_campaign(load_suite("coach"), ctrls, roles, tests=["EN6"], reps=1)
>>> sorted(camp.controllers), camp.runs["none"]["EN6"][0]["air_rel"]
(['msg1', 'none', 'oracle'], 1.0)
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from envs.model.params import G_ACC
from envs.model.plant import Plant
from envs.model.rail import condition
from envs.model.run import DEFAULT_MAX_TIME_S, RunTrace, run_plant

from .metrics import check_criteria, lock_time_above, run_metrics
from .programme import Suite

REF_AIR = "none"  # reference of the relative air consumption (model.md §11)
REF_ETA = "oracle"  # reference of the adhesion utilisation (suite.md §3)
REF_CMP = "msg1"  # baseline of the paired differences (the report)
REFERENCES = (REF_AIR, REF_ETA, REF_CMP)
_PRIVILEGED = ("v", "slide", "mu", "psi", "pressure", "load")


@dataclass
class Campaign:
    """What one campaign ran and measured (the input of :mod:`envs.suite.report`)."""

    suite: Suite
    tests: list[str]  # ids run, in programme order
    added: list[str]  # ids run only as the max_ratio_to reference of a requested test
    reps: int
    seed: int
    effects: frozenset
    controllers: list[str]  # names, requested first, then references
    roles: dict[str, str]  # name -> "requested" or "reference"
    runs: dict[str, dict[str, list[dict]]]  # name -> test id -> one metrics dict per repetition
    traces: dict[tuple[str, str, int], RunTrace] = field(default_factory=dict)  # (name, test, k) kept
    params: dict[str, dict] = field(default_factory=dict)  # name -> the controller's constants, where it has them
    env_steps: int = 0  # ECU cycles simulated, summed over runs
    timing: dict = field(default_factory=dict)  # [s] wall times (not reproducible)


def _expected_s(test) -> float:
    """[s] rough length of a test's run, for the row order only."""
    if test.kind == "drag":
        return test.drag_s
    a = G_ACC * min(0.14, 0.06 + 0.4 * condition(test.condition).mu_min)  # [m/s^2] fitted to the baselines
    return test.v0_kmh / 3.6 / a + 1.5


def _subset(obs, idx: np.ndarray, privileged: bool):
    """The rows ``idx`` of an :class:`envs.model.ecu.EcuObs` (privileged fields only when allowed)."""
    kw = {}
    for f in fields(obs):
        val = getattr(obs, f.name)
        if val is None or (f.name in _PRIVILEGED and not privileged):
            kw[f.name] = None
        else:
            kw[f.name] = val[idx]
    return type(obs)(**kw)


def make_controller(ctrl):
    """An instance from a controller, a controller class or a factory."""
    return ctrl() if isinstance(ctrl, type) or not hasattr(ctrl, "act") else ctrl


def check_controllers(controllers: Mapping[str, object], roles: Mapping[str, str] | None = None) -> dict[str, str]:
    """The roles of a campaign's controllers (default ``"requested"``); ``ValueError`` if it lacks a reference.

    ``controllers`` maps a name to a :class:`envs.model.ecu.Controller`, its class or a factory;
    it must hold the :data:`REFERENCES` (:func:`envs.suite.cli.resolve_controllers` adds them).
    """
    if not isinstance(controllers, Mapping) or any(isinstance(c, str) for c in controllers.values()):
        raise ValueError(
            "controllers: expected a mapping name -> controller (or factory); names are turned "
            "into controllers by envs.suite.cli.resolve_controllers"
        )
    missing = [n for n in REFERENCES if n not in controllers]
    if missing:
        raise ValueError(
            f"controllers: the references {missing} are missing (every campaign runs "
            f"{list(REFERENCES)}; envs.suite.cli.resolve_controllers adds them)"
        )
    roles = dict(roles or {})
    unknown = sorted(set(roles) - set(controllers))
    if unknown:
        raise ValueError(f"roles: {unknown} are not among the controllers")
    return {n: roles.get(n, "requested") for n in controllers}


def run_campaign(
    suite: Suite,
    controllers: Mapping[str, object],
    roles: Mapping[str, str] | None = None,
    tests: Sequence[str] | None = None,
    reps: int | None = None,
    seed: int = 0,
    effects: frozenset | None = None,
    progress: bool = False,
    keep_reps: Sequence[int] = (0,),
    max_time_s: float = DEFAULT_MAX_TIME_S,
) -> Campaign:
    """Run ``tests`` (default all) x ``reps`` x ``controllers`` of ``suite`` in one batch.

    ``controllers``: a mapping name -> :class:`envs.model.ecu.Controller` (or a factory of
    one) that holds the references of :data:`REFERENCES`; ``roles``: name ->
    ``"requested"`` or ``"reference"`` (default requested), both as
    :func:`envs.suite.cli.resolve_controllers` returns them.
    ``effects`` (default the nominal model) apply to every run.  The traces of
    the repetitions in ``keep_reps`` are kept for the figures.  Each run's
    metrics (:func:`envs.suite.metrics.run_metrics`) gain ``seed`` (the
    repetition index), ``air_rel``, ``eta``, ``t_rest_s``, ``noise_seed``,
    ``criteria`` (criterion -> met) and ``passed``.

    The campaign is :func:`simulate_block` of every run, then
    :func:`merge_blocks`; :mod:`envs.suite.distributed` runs the same two
    steps with the block split into Ray tasks.
    """
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    reps = check_reps(suite, reps)
    ids, added = suite.select(list(tests) if tests is not None else None)
    roles = check_controllers(controllers, roles)
    ctrls = dict(controllers)
    block = simulate_block(
        suite,
        ctrls,
        ids,
        range(reps),
        seed=seed,
        effects=effects,
        progress=progress,
        keep_reps=keep_reps,
        max_time_s=max_time_s,
    )
    camp = merge_blocks(suite, ids, added, reps, seed, effects, list(ctrls), roles, [block])
    t_sim, t_met = block.timing["simulate_s"], block.timing["metrics_s"] + camp.timing["merge_s"]
    wall = time.perf_counter() - t_start
    env_steps, cycles, n_runs = block.env_steps, block.timing["cycles"], len(block.rows)
    camp.timing = {
        "wall_s": round(wall, 3),
        "cpu_s": round(time.process_time() - cpu_start, 3),
        "simulate_s": round(t_sim, 3),
        "metrics_s": round(t_met, 3),
        "env_steps": env_steps,
        "runs": n_runs,
        "cycles": cycles,
        "vehicle_cycles_stepped": cycles * n_runs,
        "env_steps_per_s": round(env_steps / t_sim, 1) if t_sim > 0 else math.nan,
    }
    return camp


def check_reps(suite: Suite, reps: int | None) -> int:
    """The repetitions of a campaign: ``reps``, default the suite's; at least 1 (``ValueError`` otherwise)."""
    reps = suite.reps if reps is None else int(reps)
    if reps < 1:
        raise ValueError(f"reps={reps} must be at least 1")
    return reps


@dataclass
class Block:
    """The runs of part of a campaign (:func:`simulate_block`): metrics before the references and the criteria."""

    rows: list[tuple[str, str, int]]  # (test id, controller, repetition), in the plant's order
    metrics: list[dict]  # per row: run_metrics plus the private keys merge_blocks reads (see simulate_block)
    traces: dict[tuple[str, str, int], RunTrace]  # (name, test, k) kept
    params: dict[str, dict]  # name -> the controller's constants, where it has them
    env_steps: int
    timing: dict  # [s] simulate_s, metrics_s, cycles (not reproducible)


def simulate_block(
    suite: Suite,
    ctrls: Mapping[str, object],
    ids: Sequence[str],
    ks: Sequence[int],
    seed: int = 0,
    effects: frozenset | None = None,
    progress: bool = False,
    keep_reps: Sequence[int] = (0,),
    max_time_s: float = DEFAULT_MAX_TIME_S,
) -> Block:
    """Simulate the runs ``ids x ctrls x ks`` (tests, controllers, repetition indices) in one plant.

    ``ctrls``: name -> controller, controller class or factory (no references
    are added).  Every run is independent of the others in the plant, and
    repetition ``k`` of a test is the same for every ``ks`` it appears in, so
    a campaign may be simulated in any split into blocks.  Each row's metrics
    are :func:`envs.suite.metrics.run_metrics` plus ``_air`` (its total air),
    ``_finished``, ``_stop_m`` (stopping distance), ``t_rest_s``,
    ``noise_seed`` and ``_lock_above_crit_s``.
    """
    names = list(ctrls)
    ks = [int(k) for k in ks]
    objs = {n: make_controller(c) for n, c in ctrls.items()}
    cfg0 = suite.config(effects)
    # --- rows: (test, controller, repetition), long runs together -----------------------------
    ids = list(ids)
    order = sorted(ids, key=lambda i: (_expected_s(suite.test(i)), ids.index(i)))
    reps_of = {(i, k): suite.repetition(suite.test(i), seed, k, cfg0.effects) for i in ids for k in ks}
    rows = [(i, n, k) for i in order for n in names for k in ks]
    plant = Plant.build([reps_of[(i, k)][0] for i, _, k in rows], [reps_of[(i, k)][1] for i, _, k in rows])
    groups = {n: np.array([j for j, r in enumerate(rows) if r[1] == n]) for n in names}
    any_priv = any(getattr(o, "privileged", False) for o in objs.values())
    nax = plant.n_axles
    levels = np.full((plant.n, nax), 3, dtype=np.int64)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=plant.n, unit="run", desc=f"suite {suite.name}", leave=False)
    state = {"done": 0, "cycles": 0}

    from envs.model.ecu import EcuObs

    def source(p: Plant, cycle: int) -> np.ndarray:
        if cycle == 0:
            for n in names:
                objs[n].reset(len(groups[n]), nax, seed=seed)
        obs = EcuObs.from_plant(p, privileged=any_priv)
        for n in names:
            o = objs[n]
            lv = np.asarray(o.act(_subset(obs, groups[n], getattr(o, "privileged", False))))
            if lv.shape != (len(groups[n]), nax):
                raise ValueError(
                    f"controller {n!r} returned levels of shape {lv.shape}, expected {(len(groups[n]), nax)}"
                )
            if not np.issubdtype(lv.dtype, np.integer) or (lv.size and (lv.min() < -3 or lv.max() > 3)):
                raise ValueError(
                    f"controller {n!r} returned levels of dtype {lv.dtype} in "
                    f"{lv.min() if lv.size else 0}..{lv.max() if lv.size else 0}; "
                    "expected integers in -3..3"
                )
            levels[groups[n]] = lv
        state["cycles"] = cycle + 1
        if bar is not None:
            d = int(p.done.sum())
            if d > state["done"]:
                bar.update(d - state["done"])
                state["done"] = d
        return levels

    t_sim = time.perf_counter()
    traces = run_plant(plant, source, max_time_s=max_time_s)
    t_sim = time.perf_counter() - t_sim
    if bar is not None:
        bar.update(plant.n - state["done"])
        bar.close()
    # --- metrics of each run on its own -----------------------------------------------------
    t_met = time.perf_counter()
    veh = cfg0.vehicle
    metrics: list[dict] = []
    kept: dict[tuple[str, str, int], RunTrace] = {}
    env_steps = 0
    for j, (i, n, k) in enumerate(rows):
        tr = traces[j]
        env_steps += len(tr.t) - 1
        test = suite.test(i)
        m = run_metrics(tr, veh, test.kind)
        run, cfg = reps_of[(i, k)]
        m["_air"] = float(np.sum(tr.air_nl))
        m["_finished"] = bool(tr.finished)
        m["_stop_m"] = tr.stopping_distance_m
        m["t_rest_s"] = round(cfg.recovery.t_rest, 6)
        m["noise_seed"] = int(run.contamination().seed)
        lock_speed = test.criteria.no_lock_above_kmh
        m["_lock_above_crit_s"] = (
            None if lock_speed is None or abs(lock_speed - 30.0) < 1e-9 else lock_time_above(tr, lock_speed)
        )
        metrics.append(m)
        if k in keep_reps:
            kept[(n, i, k)] = tr
    del traces
    t_met = time.perf_counter() - t_met
    return Block(
        rows=rows,
        metrics=metrics,
        traces=kept,
        params=_params(objs),
        env_steps=env_steps,
        timing={"simulate_s": t_sim, "metrics_s": t_met, "cycles": state["cycles"]},
    )


def merge_blocks(
    suite: Suite,
    ids: Sequence[str],
    added: Sequence[str],
    reps: int,
    seed: int,
    effects: frozenset | None,
    names: Sequence[str],
    roles: Mapping[str, str],
    blocks: Sequence[Block],
) -> Campaign:
    """The campaign of ``blocks`` that together hold every run ``ids x names x range(reps)`` once.

    The references (air of ``none``, distance of ``oracle``, the mean
    distance of ``none`` in a ``max_ratio_to`` test) are read across blocks,
    then every run's criteria are checked: the same numbers whatever the split.
    ``timing`` holds ``merge_s`` only.
    """
    t_met = time.perf_counter()
    names = list(names)
    cfg0 = suite.config(effects)
    at: dict[tuple[str, str, int], dict] = {}
    kept: dict[tuple[str, str, int], RunTrace] = {}
    params: dict[str, dict] = {}
    env_steps = 0
    for b in blocks:
        for r, m in zip(b.rows, b.metrics, strict=True):
            if r in at:
                raise ValueError(f"run {r} is in two blocks")
            at[r] = m
        kept.update(b.traces)
        for n, p in b.params.items():
            params.setdefault(n, p)
        env_steps += b.env_steps
    missing = [(i, n, k) for i in ids for n in names for k in range(reps) if (i, n, k) not in at]
    if missing or len(at) != len(ids) * len(names) * reps:
        raise ValueError(f"the blocks do not hold the campaign's runs once each (missing {missing[:3]} ...)")
    runs: dict[str, dict[str, list[dict]]] = {n: {i: [] for i in ids} for n in names}
    for i in ids:
        test = suite.test(i)
        for n in names:
            for k in range(reps):
                raw = at[(i, n, k)]
                m = {
                    key: v
                    for key, v in raw.items()
                    if key not in ("_air", "_finished", "_stop_m", "t_rest_s", "noise_seed", "_lock_above_crit_s")
                }
                ref_air = at[(i, REF_AIR, k)]
                ref_eta = at[(i, REF_ETA, k)]
                air_ref = ref_air["_air"]
                m["air_rel"] = round(raw["_air"] / air_ref, 5) if air_ref > 0 else None
                if test.kind == "stop" and raw["_finished"] and ref_eta["_finished"] and raw["_stop_m"] > 0:
                    m["eta"] = round(ref_eta["_stop_m"] / raw["_stop_m"], 5)
                else:
                    m["eta"] = None
                for key in ("t_rest_s", "noise_seed", "_lock_above_crit_s"):
                    m[key] = raw[key]
                runs[n][i].append(m)
    for n in names:  # criteria, once every run is known (max_ratio_to compares with `none`'s mean distance)
        for i in ids:
            crit = suite.test(i).criteria
            ref = None
            if crit.max_ratio_to is not None:
                ds = [m["stopping_distance_m"] for m in runs[REF_AIR][crit.max_ratio_to[0]]]
                ref = float(np.mean(ds)) if ds and all(d is not None for d in ds) else None
            for k, m in enumerate(runs[n][i]):
                la = m.pop("_lock_above_crit_s")
                c = check_criteria(m, crit, ref, la)
                out = {"seed": k}
                out.update(m)
                out["criteria"] = c
                out["passed"] = bool(all(c.values()))
                runs[n][i][k] = out
    return Campaign(
        suite=suite,
        tests=list(ids),
        added=list(added),
        reps=int(reps),
        seed=int(seed),
        effects=cfg0.effects,
        controllers=names,
        roles=dict(roles),
        runs=runs,
        traces=kept,
        params={n: params[n] for n in names if n in params},
        env_steps=env_steps,
        timing={"merge_s": time.perf_counter() - t_met},
    )


def _params(objs: dict) -> dict[str, dict]:
    """The constants of each controller that keeps them in a dataclass ``params`` (JSON types)."""
    import json
    from dataclasses import asdict, is_dataclass

    out = {}
    for n, o in objs.items():
        p = getattr(o, "params", None)
        if is_dataclass(p) and not isinstance(p, type):
            out[n] = json.loads(json.dumps(asdict(p), default=str))
    return out
