"""Training sweeps on Ray Tune: ``train.py --sweep SWEEP.yaml [--ray [ADDRESS]]`` (docs/ray.md).

Every hyperparameter set x seed of the sweep file is a Ray Tune trial that
runs :func:`agents.train.train` and writes an ordinary run folder
(``<out>/<set>/<env>_<algo>_<seed>_<time>/``: model, ``eval.jsonl``,
``best/``, checkpoints; ``evaluate.py --policy`` and ``python -m
agents.export`` take it like any other).  Each suite evaluation of the run
(:class:`agents.callbacks.SuiteEval`: the mean paired distance ratio to
MSG1 plus the share of failed runs, lower is better) is reported to Tune,
and an ASHA scheduler stops the trials that lag behind at its rungs (their
folders keep what they wrote: ``best/``, checkpoints, resumable with
``--resume``).  The summary (``<out>/summary.md``, ``<out>/sweep.json``,
printed) ranks the trials by their best figure.

The sweep file (YAML)::

    env: wsp/Coach-v0          # default wsp/Coach-v0
    algo: ppo                  # default ppo
    timesteps: 2000000         # per trial (default: the hyperparameters' n_timesteps)
    n_envs: 64                 # default: the hyperparameters'
    eval_every: 200000         # env-steps between suite evaluations (default: a tenth of the run)
    checkpoint_every: 200000   # default: eval_every
    final_check: true          # the closing check of train.py (default true)
    eval: {tests: [T06, EN5], reps: 2}   # the evaluation's tests and repetitions (default SuiteEval's)
    hyperparams: null          # base file (default agents/hyperparams.yaml)
    seeds: [0, 1, 2]           # default [0]
    grid:                      # every combination, keys of the hyperparameters (a.b for nested ones) ...
      learning_rate: [3.0e-4, 1.0e-3]
    sets:                      # ... or named sets of overrides (not both)
      - {name: small, policy_kwargs: {net_arch: [64, 64]}}
    asha: {grace_period: 1, reduction_factor: 2}   # in evaluations
    cpus_per_trial: 1

>>> sets = hyperparameter_sets({"grid": {"learning_rate": [1e-4, 1e-3], "n_epochs": [5]}})
>>> [name for name, _ in sets]
['learning_rate=0.0001_n_epochs=5', 'learning_rate=0.001_n_epochs=5']
"""

from __future__ import annotations

import itertools
import json
import math
import re
import sys
import time
from pathlib import Path

import yaml

from .train import ALGOS, HYPERPARAMS, _merge, load_hyperparams

KEYS = {
    "env",
    "algo",
    "timesteps",
    "n_envs",
    "eval_every",
    "checkpoint_every",
    "final_check",
    "hyperparams",
    "seeds",
    "grid",
    "sets",
    "asha",
    "cpus_per_trial",
    "name",
    "eval",
}
_SAFE = re.compile(r"[^A-Za-z0-9_.=+-]+")


def _nested(key: str, value) -> dict:
    out: dict = value
    for part in reversed(key.split(".")):
        out = {part: out}
    return out


def hyperparameter_sets(spec: dict) -> list[tuple[str, dict]]:
    """``(name, overrides)`` of the sweep file's ``grid`` (every combination) or ``sets``; one empty set by default."""
    grid, sets = spec.get("grid"), spec.get("sets")
    if grid and sets:
        raise ValueError("a sweep file has 'grid' or 'sets', not both")
    if grid:
        if not isinstance(grid, dict) or not all(isinstance(v, list) and v for v in grid.values()):
            raise ValueError("'grid': expected a mapping of hyperparameter -> non-empty list of values")
        keys = list(grid)
        out = []
        for values in itertools.product(*(grid[k] for k in keys)):
            over: dict = {}
            for k, v in zip(keys, values):
                over = _merge(over, _nested(k, v))
            out.append((_SAFE.sub("-", "_".join(f"{k}={v}" for k, v in zip(keys, values))), over))
        return out
    if sets:
        if not isinstance(sets, list) or not all(isinstance(s, dict) for s in sets):
            raise ValueError("'sets': expected a list of mappings (each with a 'name')")
        out = []
        for j, s in enumerate(sets):
            s = dict(s)
            name = _SAFE.sub("-", str(s.pop("name", f"set{j}")))
            out.append((name, s))
        if len({n for n, _ in out}) != len(out):
            raise ValueError("'sets': two sets have the same name")
        return out
    return [("base", {})]


def load_sweep(path: str | Path) -> dict:
    """The sweep file, checked, with its defaults and its trials (``trials``: one dict per set x seed)."""
    p = Path(path)
    try:
        spec = yaml.safe_load(p.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"--sweep {str(path)!r}: cannot be read ({type(e).__name__}: {e})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"--sweep {str(path)!r}: expected a mapping")
    bad = sorted(set(spec) - KEYS)
    if bad:
        raise ValueError(f"--sweep {str(path)!r}: unknown keys {bad}; expected some of {sorted(KEYS)}")
    env_id, algo = spec.get("env", "wsp/Coach-v0"), spec.get("algo", "ppo")
    if algo not in ALGOS:
        raise ValueError(f"--sweep: algo {algo!r}: expected one of {list(ALGOS)}")
    import envs

    if env_id not in envs.ENV_IDS:
        raise ValueError(f"--sweep: env {env_id!r}: expected one of {sorted(envs.ENV_IDS)}")
    base_file = Path(spec["hyperparams"]).resolve() if spec.get("hyperparams") else HYPERPARAMS
    base = load_hyperparams(env_id, algo, base_file)
    total = int(spec.get("timesteps") or base["n_timesteps"])
    eval_every = int(spec.get("eval_every") or max(total // 10, 1))
    seeds = spec.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) for s in seeds):
        raise ValueError("--sweep: 'seeds': expected a non-empty list of integers")
    ev = spec.get("eval") or {}
    if not isinstance(ev, dict) or set(ev) - {"tests", "reps"}:
        raise ValueError("--sweep: 'eval': expected a mapping with 'tests' (a list of test ids) and/or 'reps'")
    if "tests" in ev:
        from envs.suite.programme import load_suite

        load_suite("coach").select(list(ev["tests"]))  # an unknown test fails here
    asha = {"grace_period": 1, "reduction_factor": 2}
    asha.update(spec.get("asha") or {})
    trials = []
    for name, over in hyperparameter_sets(spec):
        hp = _merge(base, over)
        hp["n_timesteps"] = total
        if spec.get("n_envs"):
            hp["n_envs"] = int(spec["n_envs"])
        for seed in seeds:
            trials.append({"name": f"{name}_s{seed}", "set": name, "seed": int(seed), "overrides": over, "hp": hp})
    return {
        "name": str(spec.get("name") or p.stem),
        "env": env_id,
        "algo": algo,
        "timesteps": total,
        "eval_every": eval_every,
        "checkpoint_every": int(spec.get("checkpoint_every") or eval_every),
        "final_check": bool(spec.get("final_check", True)),
        "eval_tests": ev.get("tests"),
        "eval_reps": None if ev.get("reps") is None else int(ev["reps"]),
        "seeds": seeds,
        "asha": asha,
        "cpus_per_trial": float(spec.get("cpus_per_trial", 1)),
        "trials": trials,
    }


def run_trial(config: dict) -> None:
    """One Tune trial: :func:`agents.train.train` into ``<out>/<set>/``, each evaluation reported to Tune."""
    import numba
    from ray import tune

    from .train import train

    t = config["trial"]
    s = config["sweep"]
    numba.set_num_threads(max(1, min(numba.config.NUMBA_NUM_THREADS, int(s["cpus_per_trial"]))))
    out = Path(config["out"]) / t["set"]
    out.mkdir(parents=True, exist_ok=True)
    hp_file = out / f"hyperparams_s{t['seed']}.yaml"  # the set's merged hyperparameters, as train.py reads them
    hp_file.write_text(yaml.safe_dump({"default": {s["algo"]: t["hp"]}}, sort_keys=False))
    total = int(s["timesteps"])
    held: dict = {}

    def row_of(fig: dict, run_dir) -> dict:
        row = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in fig.items()}
        row["figure"] = fig["figure"] if math.isfinite(fig["figure"]) else 1e9  # the scheduler's metric
        row["run_dir"] = str(run_dir)
        return row

    def report(fig: dict) -> None:
        if fig["timesteps"] >= total:  # the last one waits until the run folder is complete: Tune ends the
            held["fig"] = fig  # trial at max_t, in the report itself
            return
        tune.report(row_of(fig, _newest_run(out, s, t["seed"])))

    run_dir = train(
        s["env"],
        s["algo"],
        s["timesteps"],
        None,
        t["seed"],
        out,
        hp_file,
        argv=config["argv"],
        eval_every=s["eval_every"],
        checkpoint_every=s["checkpoint_every"],
        progress=False,
        final_check=s["final_check"],
        on_eval=report,
        eval_tests=s["eval_tests"],
        eval_reps=s["eval_reps"],
    )
    fig = held.get("fig")
    if fig is None:  # no evaluation at the last step: the closing check, else the best one
        done = yaml.safe_load((run_dir / "train.yaml").read_text())
        fig = done.get("final_check") or {"figure": float(done.get("best_figure", math.inf)), "timesteps": total}
    tune.report(row_of({**fig, "timesteps": max(int(fig.get("timesteps", total)), total)}, run_dir))


def _newest_run(out: Path, s: dict, seed: int) -> Path | None:
    runs = sorted(out.glob(f"{s['env'].replace('/', '_')}_{s['algo']}_{seed}_*"), key=lambda p: p.stat().st_mtime)
    return runs[-1] if runs else None


def run_sweep(sweep: dict, out: str | Path, argv: list[str] | None = None, progress: bool = True) -> dict:
    """Run the trials of :func:`load_sweep`'s ``sweep`` on the connected Ray cluster; the summary (see the module)."""
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler

    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    total, every = sweep["timesteps"], sweep["eval_every"]
    sched = ASHAScheduler(
        time_attr="timesteps",
        metric="figure",
        mode="min",
        max_t=total,
        grace_period=max(1, int(sweep["asha"]["grace_period"]) * every),
        reduction_factor=float(sweep["asha"]["reduction_factor"]),
    )
    slim = {k: v for k, v in sweep.items() if k != "trials"}
    trainable = tune.with_resources(run_trial, {"cpu": sweep["cpus_per_trial"]})
    tuner = tune.Tuner(
        trainable,
        param_space={
            "trial": tune.grid_search(sweep["trials"]),
            "sweep": slim,
            "out": str(out),
            "argv": list(argv or []),
        },
        tune_config=tune.TuneConfig(
            scheduler=sched, num_samples=1, trial_name_creator=_trial_name, trial_dirname_creator=_trial_name
        ),
        run_config=tune.RunConfig(
            name=sweep["name"],
            storage_path=str(out / "tune"),
            verbose=1 if progress else 0,
            failure_config=tune.FailureConfig(max_failures=1),
        ),
    )
    grid = tuner.fit()
    rows = []
    for res in grid:
        t = res.config["trial"]
        hist = res.metrics_dataframe
        figs = [] if hist is None or "figure" not in hist else [float(x) for x in hist["figure"]]
        last = res.metrics or {}
        run_dir = last.get("run_dir")
        best = _best_of(run_dir, figs)
        steps = int(last.get("timesteps") or 0)
        if res.error is not None:
            status = f"error: {type(res.error).__name__}"
        elif steps < total and figs:
            status = f"stopped by ASHA at {steps:,}"
        else:
            status = "done"
        rows.append(
            {
                "trial": t["name"],
                "set": t["set"],
                "seed": t["seed"],
                "overrides": t["overrides"],
                "status": status,
                "evaluations": len(figs),
                "best_figure": best.get("figure"),
                "best_ratio": best.get("ratio"),
                "best_failed_share": best.get("failed_share"),
                "last_figure": figs[-1] if figs else None,
                "timesteps": steps,
                "run_dir": run_dir,
            }
        )
    rows.sort(
        key=lambda r: (r["best_figure"] is None, r["best_figure"] if r["best_figure"] is not None else 0.0, r["trial"])
    )
    for j, r in enumerate(rows, 1):
        r["rank"] = j
    summary = {"sweep": slim, "wall_s": round(time.perf_counter() - t0, 2), "trials": rows}
    (out / "sweep.json").write_text(json.dumps(summary, indent=1, default=str) + "\n")
    (out / "summary.md").write_text(summary_table(summary) + "\n")
    return summary


def _trial_name(trial) -> str:
    return trial.config["trial"]["name"]


def _best_of(run_dir: str | None, figs: list[float]) -> dict:
    """The run's best evaluation: ``best/eval.json`` of its folder where readable, else the best reported figure."""
    if run_dir:
        p = Path(run_dir) / "best" / "eval.json"
        if p.is_file():
            return json.loads(p.read_text())
    good = [f for f in figs if f < 1e9]
    return {"figure": min(good)} if good else {}


def _f(x, nd: int = 3) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def summary_table(summary: dict) -> str:
    """The ranking as a Markdown table (lower figure first)."""
    s = summary["sweep"]
    lines = [
        f"# Sweep `{s['name']}`: {s['env']} {s['algo']}, {s['timesteps']:,} env-steps per trial, "
        f"evaluation every {s['eval_every']:,}"
        + (f" on {', '.join(s['eval_tests'])}" if s.get("eval_tests") else "")
        + (f", {s['eval_reps']} repetitions" if s.get("eval_reps") else ""),
        "",
        "Figure: mean paired stopping-distance ratio to MSG1 plus the share of runs failing a criterion "
        "(agents.callbacks.SuiteEval; lower is better); best over the run's evaluations.",
        "",
        "| rank | trial | seed | best figure | ratio | failed | last figure | evaluations | status | run folder |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in summary["trials"]:
        fs = r["best_failed_share"]
        lines.append(
            f"| {r['rank']} | `{r['set']}` | {r['seed']} | {_f(r['best_figure'])} | {_f(r['best_ratio'])} | "
            f"{'–' if fs is None else f'{fs:.0%}'} | {_f(r['last_figure'])} | {r['evaluations']} | "
            f"{r['status']} | {r['run_dir'] or '–'} |"
        )
    lines += ["", f"wall time {summary['wall_s']:.1f} s"]
    return "\n".join(lines)


def main_sweep(path: str, out: str, address: str | None, argv: list[str]) -> int:
    """``train.py --sweep SWEEP.yaml [--ray [ADDRESS]] [--out DIR]``: run the sweep, print the ranking."""
    from envs.suite.distributed import connect, require_ray

    try:
        require_ray()
        sweep = load_sweep(path)
        out_dir = Path(out) / sweep["name"]
    except ValueError as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    try:
        started = connect(address or None)
    except ValueError as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    try:
        summary = run_sweep(sweep, out_dir, argv=argv)
    finally:
        if started:
            import ray

            ray.shutdown()
    print(summary_table(summary))
    print(f"wrote {out_dir / 'summary.md'}, {out_dir / 'sweep.json'}")
    return 0 if all(not r["status"].startswith("error") for r in summary["trials"]) else 1
