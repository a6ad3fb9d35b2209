"""``python evaluate.py``: run controllers through the EN 15595 suite and write the report.

With no arguments: the baselines ``none,msg1,fuzzy,oracle`` through the coach
programme, 10 repetitions each, seed 0, the nominal model, into
``out/evaluation`` (``results.json``, ``report.md``, ``figures/``).

    python evaluate.py [--controllers none,msg1,fuzzy,oracle] [--policy [NAME=]PATH ...] [--trust-pickle]
                       [--suite coach] [--tests T06,T07] [--reps N] [--seed S]
                       [--out DIR] [--effects a,-b | none] [--no-figures] [--threads auto|N] [--quiet]
                       [--ray [ADDRESS]] [--block-reps N]
    python evaluate.py --sweep SWEEP.yaml [--out DIR] [--ray [ADDRESS]] [--trust-pickle]

``--ray`` runs the campaign as Ray tasks (controller x test x block of
repetitions) on the cluster at ADDRESS (default: ``RAY_ADDRESS``, a running
local cluster, else a new local one), with the same ``results.json`` apart
from its timing (:mod:`envs.suite.distributed`, docs/ray.md); it needs the
optional extra ``ray``.  ``--sweep`` runs one campaign per effects x campaign
seed of a sweep file and tabulates them (:mod:`envs.suite.sweep`).

Bad arguments (an unknown suite, test, controller or effect, an unreadable
policy) print one clear line and exit with status 2 before any simulation.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from envs.model.effects import EFFECTS_HELP

DEFAULT_CONTROLLERS = "none,msg1,fuzzy,oracle"
DEFAULT_OUT = "out/evaluation"


def prepare_suite() -> list[str]:
    """Prepare what every suite campaign runs, in one line: the batch stepper, the reset and the oracle's search.

    The runner always simulates the oracle (the reference of the adhesion
    utilisation, suite.md §3), so ``evaluate.py`` calls this before its
    progress bar starts.  Returns the names compiled now.
    """
    import numpy as np

    from envs.model import compile_notice
    from envs.model.plant import Plant, RunSpec

    plant = Plant.build([RunSpec()] * 2, prepare=False)  # any batch of more than one runs the blocks stepper
    calls = plant.kernel_calls()
    try:
        from baselines import oracle

        a = np.ones((2, plant.n_axles))
        calls.append((oracle._peak_slide, (a, a, a, a, 1.0, 1.0, 1.0, 30)))
    except (ImportError, AttributeError):  # the oracle changed: the listener still announces its compile
        pass
    return compile_notice.prepare(calls, what="the plant kernel and the oracle for the suite")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="evaluate.py", description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--controllers",
        default=DEFAULT_CONTROLLERS,
        help=f"baselines, comma-separated (default {DEFAULT_CONTROLLERS}); '' for policies only",
    )
    ap.add_argument(
        "--policy",
        action="append",
        default=[],
        metavar="[NAME=]PATH",
        help="a policy to evaluate too: a .py file defining a Controller subclass 'Policy', an SB3 run "
        "folder or .zip (agents.policy.load_policy, data only), or an exported .onnx; repeatable; "
        "named NAME, else by the file's stem",
    )
    ap.add_argument(
        "--trust-pickle",
        action="store_true",
        help="let SB3 unpickle a policy zip and vecnormalize.pkl that cannot be read as data "
        "(this runs code stored in the files: only for files you trust)",
    )
    ap.add_argument(
        "--suite", default="coach", help="programme name (envs/suite/data/suite_<name>.yaml) or a YAML path"
    )
    ap.add_argument("--tests", default=None, help="test ids, comma-separated (default: the whole programme)")
    ap.add_argument("--reps", type=int, default=None, help="repetitions per test (default: the suite's, 10)")
    ap.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    ap.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    ap.add_argument("--effects", default=None, help=EFFECTS_HELP)
    ap.add_argument("--no-figures", action="store_true", help="write results.json and report.md only")
    ap.add_argument(
        "--threads", default="auto", help="numba threads: a number, or 'auto' (fewer on a loaded machine; default)"
    )
    ap.add_argument("--quiet", action="store_true", help="no progress bar, no summary on stdout")
    ap.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run the campaign as Ray tasks on the cluster at ADDRESS (default: RAY_ADDRESS, a running "
        "local cluster, else a new local one); needs pip install -e '.[ray]' (docs/ray.md)",
    )
    ap.add_argument(
        "--block-reps",
        type=int,
        default=None,
        metavar="N",
        help="with --ray: repetitions per task (default: all of a test)",
    )
    ap.add_argument(
        "--sweep",
        default=None,
        metavar="SWEEP.yaml",
        help="one campaign per effects x campaign seed of this file into OUT/<effects>_seed<S>/, and "
        "OUT/sweep.md (envs.suite.sweep); the file names the controllers, policies, tests, reps",
    )
    return ap


#: arguments a sweep file sets itself (given with --sweep they would be ignored, so they are refused)
_SWEEP_OWN = ("controllers", "policy", "tests", "reps", "seed", "effects")


def _submit_cells(runs: list) -> list:
    """A sweep on Ray: every cell's tasks submitted together, the longest first over all cells, so the
    cells run side by side on the cluster; each cell is collected and written in turn."""
    from .distributed import submit_campaigns

    pending = [_pending_on_ray(cell, prep) for _, cell, prep in runs]
    submit_campaigns(pending)
    return pending


def _run_sweep(a) -> int:
    """``--sweep``: check every cell's arguments, then run the cells and tabulate them.

    Locally the cells run one after another (each in parallel inside); on Ray all their tasks are
    submitted at once (:func:`_submit_cells`).
    """
    from .sweep import cell_argv, cell_name, cells, load_sweep, summarise

    ap = _parser()
    given = [k for k in _SWEEP_OWN if getattr(a, k) != ap.get_default(k)]
    try:
        if given:
            raise ValueError(f"--sweep: {', '.join('--' + k for k in given)} come(s) from the sweep file")
        sweep = load_sweep(a.sweep)
        out = Path(a.out if a.out != DEFAULT_OUT else "out/sweep")
        todo = cells(sweep)
        runs = []  # every cell's arguments checked (and its policies loaded) before anything runs
        for eff, seed in todo:
            argv = cell_argv(sweep, eff, seed, out / cell_name(eff, seed), a.ray, a.trust_pickle)
            cell = ap.parse_args(argv)
            runs.append((argv, cell, _prepare(cell)))
    except ValueError as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    started = False
    if a.ray is not None:  # one connection serves every cell
        from .distributed import connect

        try:
            started = connect(a.ray or None)
        except ValueError as e:
            print(f"evaluate.py: error: {e}", file=sys.stderr)
            return 2
    done = []
    try:
        if a.ray is not None:
            pending = _submit_cells(runs)
        for k, ((eff, seed), (argv, cell, prep)) in enumerate(zip(todo, runs)):
            if not a.quiet:
                print(f"sweep {sweep['name']}: cell {k + 1}/{len(todo)}: effects {eff}, seed {seed} -> {prep['out']}")
            if a.ray is None:
                rc = _evaluate(cell, argv, prep)
            else:
                from .distributed import collect_campaign

                camp = collect_campaign(pending[k], progress=not a.quiet)
                rc = _write(cell, argv, prep, camp, pending[k].t_start)
            if rc != 0:
                return rc
            done.append((eff, seed))
    finally:
        if done:  # what finished is tabulated even when a later cell fails
            summarise(sweep, out, done)
        if started:
            import ray

            ray.shutdown()
    if not a.quiet:
        print(f"wrote {out / 'sweep.md'} and {out / 'sweep.json'} ({len(done)} campaigns)")
    return 0


def _split(s: str | None) -> list[str] | None:
    if s is None:
        return None
    return [x.strip() for x in s.split(",") if x.strip()]


def choose_threads(spec: str) -> int:
    """Numba threads for ``--threads``: the number given, or for ``auto`` the idle cores (at least 1).

    Under contention (load average at or above the core count) parallel
    regions wait for descheduled threads, and one thread is several times
    faster than two on a 2-core machine.
    """
    import numba

    top = numba.config.NUMBA_NUM_THREADS
    if spec == "auto":
        try:
            load = os.getloadavg()[0]
        except OSError:
            load = 0.0
        ncpu = os.cpu_count() or 1
        return max(1, min(top, int(ncpu - load + 0.5)))
    try:
        n = int(spec)
    except ValueError:
        raise ValueError(f"--threads {spec!r}: expected a positive number or 'auto'") from None
    if not 1 <= n <= top:
        raise ValueError(f"--threads {n}: expected 1..{top}")
    return n


def resolve_controllers(names: Sequence[str] | Mapping[str, object]) -> tuple[dict, dict]:
    """Controllers by name, the missing references added (:data:`envs.suite.runner.REFERENCES`); and their roles.

    ``names``: baseline names (:data:`baselines.registry.CONTROLLERS`, aliases accepted) or a
    mapping name -> controller or factory (``None``: the baseline of that name).  The only place
    where the suite turns names into controllers; :func:`envs.suite.runner.run_campaign` takes the
    result.  Unknown names raise ``ValueError``.

    >>> ctrls, roles = resolve_controllers(["fuzzy_pi"])
    >>> list(ctrls), roles["fuzzy"], roles["msg1"]
    (['fuzzy', 'none', 'oracle', 'msg1'], 'requested', 'reference')
    """
    from baselines.registry import CONTROLLERS, canonical, choices

    from .runner import REFERENCES

    given = dict(names) if isinstance(names, Mapping) else {canonical(n): None for n in names}
    out, roles = {}, {}
    for n, c in given.items():
        if c is None:
            if n not in CONTROLLERS:
                raise ValueError(f"unknown controller {n!r}; expected some of {choices()}")
            c = CONTROLLERS[n]
        out[n], roles[n] = c, "requested"
    for n in REFERENCES:
        if n not in out:
            out[n], roles[n] = CONTROLLERS[n], "reference"
    return out, roles


def _prepare(a) -> dict:
    """Check every argument and load what they name; raises ValueError before any simulation."""
    from baselines.registry import CONTROLLERS, canonical, choices

    from .policy import load_policy, split_policy_arg
    from .programme import load_suite, suite_effects

    suite = load_suite(a.suite)
    tests = _split(a.tests)
    if tests is not None and not tests:
        raise ValueError("--tests: no test ids given")
    suite.select(tests)
    names = [canonical(n) for n in _split(a.controllers) or []]  # an alias runs (and reports) as its baseline
    bad = [n for n in names if n not in CONTROLLERS]
    if bad:
        raise ValueError(f"--controllers: unknown controller(s) {bad}; expected some of {choices()}")
    if len(set(names)) != len(names):
        raise ValueError(f"--controllers: a controller is named twice in {names}")
    if a.ray is not None:
        from .distributed import require_ray

        require_ray()
    if a.block_reps is not None and (a.ray is None or a.block_reps < 1):
        raise ValueError(f"--block-reps {a.block_reps}: expected a positive number, with --ray")
    ctrls: dict = {n: CONTROLLERS[n] for n in names}
    policy_paths = {}
    for p in a.policy:
        name, ctrl = load_policy(p, trust_pickle=a.trust_pickle)
        if name in ctrls or name in CONTROLLERS:
            raise ValueError(
                f"--policy {p!r}: its name {name!r} clashes with a controller's or another "
                "policy's; name it with --policy NAME=PATH"
            )
        ctrls[name] = ctrl
        policy_paths[name] = split_policy_arg(p)[1]
    if not ctrls:
        raise ValueError("nothing to evaluate: give --controllers or --policy")
    ctrls, roles = resolve_controllers(ctrls)
    if a.reps is not None and a.reps < 1:
        raise ValueError(f"--reps {a.reps}: expected a positive number")
    effects = suite_effects(a.effects)
    threads = choose_threads(a.threads)
    out = Path(a.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--out {a.out!r}: cannot be created ({e.strerror or e})") from None
    if not os.access(out, os.W_OK):
        raise ValueError(f"--out {a.out!r}: not writable")
    return {
        "suite": suite,
        "tests": tests,
        "controllers": ctrls,
        "roles": roles,
        "effects": effects,
        "threads": threads,
        "out": out,
        "policy_paths": policy_paths,
    }


def _print_table(results: dict) -> None:
    names = list(results["controllers"])
    w = 13
    print(f"{'test':<6}" + "".join(f"{n:>{w}}" for n in names))
    for i in results["tests"]:
        cells = []
        for n in names:
            T = results["controllers"][n]["tests"][i]
            s = T["mean"]["stopping_distance_m"]
            cells.append(f"{('PASS' if T['passed'] else 'FAIL')} {'' if s is None else f'{s:.0f} m':>7}")
        print(f"{i:<6}" + "".join(f"{c:>{w}}" for c in cells))
    print(
        f"{'passed':<6}"
        + "".join(
            f"{str(results['controllers'][n]['summary']['tests_passed']) + '/' + str(results['controllers'][n]['summary']['tests_run']):>{w}}"  # noqa: E501
            for n in names
        )
    )


def _ray_specs(a, prep: dict) -> dict:
    """What travels to the workers: each baseline's factory, each policy's files as bytes."""
    from .distributed import policy_files

    specs: dict = {}
    for n, c in prep["controllers"].items():
        path = prep["policy_paths"].get(n)
        specs[n] = c if path is None else policy_files(path, trust_pickle=a.trust_pickle)
    return specs


class _NoCluster(Exception):
    """The Ray cluster of ``--ray ADDRESS`` cannot be reached."""


def _pending_on_ray(a, prep: dict):
    """The campaign of parsed arguments ``a`` planned as Ray tasks (:func:`.distributed.prepare_campaign_ray`)."""
    from .distributed import RayPlan, prepare_campaign_ray

    return prepare_campaign_ray(
        prep["suite"],
        _ray_specs(a, prep),
        prep["roles"],
        tests=prep["tests"],
        reps=a.reps,
        seed=a.seed,
        effects=prep["effects"],
        keep_reps=() if a.no_figures else (0,),
        plan=RayPlan(block_reps=a.block_reps),
    )


def _run_on_ray(a, prep: dict):
    """The campaign as Ray tasks (:mod:`envs.suite.distributed`): baselines as their factories, policies as their
    files' bytes."""
    from .distributed import collect_campaign, connect, submit_campaigns

    t0 = time.perf_counter()
    try:
        started = connect(a.ray or None)
    except ValueError as e:
        raise _NoCluster(str(e)) from None
    connect_s = time.perf_counter() - t0
    try:
        pending = _pending_on_ray(a, prep)
        submit_campaigns([pending])
        camp = collect_campaign(pending, progress=not a.quiet)
        camp.timing["ray"]["connect_s"] = round(connect_s, 3)
        return camp
    finally:
        if started:
            import ray

            ray.shutdown()


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of ``evaluate.py``; returns the exit status (2 for bad arguments)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    a = _parser().parse_args(argv)
    if a.sweep is not None:
        return _run_sweep(a)
    try:
        prep = _prepare(a)
    except ValueError as e:
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        return 2
    return _evaluate(a, argv, prep)


def _evaluate(a, argv: list[str], prep: dict) -> int:
    """Run the campaign of parsed arguments ``a`` (prepared as ``prep``) and write its results and report."""
    import numba

    from .runner import run_campaign

    t0 = time.perf_counter()
    keep = () if a.no_figures else (0,)
    if a.ray is not None:
        try:
            camp = _run_on_ray(a, prep)
        except _NoCluster as e:
            print(f"evaluate.py: error: {e}", file=sys.stderr)
            return 2
    else:
        numba.set_num_threads(prep["threads"])
        prepare_suite()  # a cold cache compiles here, announced, before the progress bar
        t0 = time.perf_counter()
        camp = run_campaign(
            prep["suite"],
            prep["controllers"],
            prep["roles"],
            tests=prep["tests"],
            reps=a.reps,
            seed=a.seed,
            effects=prep["effects"],
            progress=not a.quiet,
            keep_reps=keep,
        )
    return _write(a, argv, prep, camp, t0)


def _write(a, argv: list[str], prep: dict, camp, t0: float) -> int:
    """Write a finished campaign's results, figures and report (and print its table unless ``--quiet``)."""
    from .figures import write_figures
    from .report import build_results, write_report, write_results

    try:
        load = round(os.getloadavg()[0], 2)
    except OSError:
        load = None
    results = build_results(camp, extra_timing={"threads": prep["threads"], "load_average_1min": load})
    out = prep["out"]
    figures = None
    if not a.no_figures:
        t_fig = time.perf_counter()
        figures = write_figures(camp, results, out, rep=0)
        results["timing"]["figures_s"] = round(time.perf_counter() - t_fig, 3)
    results["timing"]["total_s"] = round(time.perf_counter() - t0, 3)
    write_results(results, out / "results.json")
    command = "python evaluate.py" + ("" if not argv else " " + shlex.join(argv))
    write_report(results, out / "report.md", figures, command=command)
    if not a.quiet:
        _print_table(results)
        t = results["timing"]
        how = (
            f"{prep['threads']} numba thread(s)"
            if "ray" not in t
            else f"{t['ray']['tasks']} Ray tasks on {t['ray']['cluster_cpus']:g} CPUs"
        )
        print(
            f"{t['env_steps']:,} env-steps in {t['simulate_s']:.1f} s simulation, {t['total_s']:.1f} s in all "
            f"({how}); wrote {out / 'results.json'}, {out / 'report.md'}"
        )
    return 0
