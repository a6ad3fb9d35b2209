"""``python diagnose.py``: diagnose a campaign, or run the withheld-effect benchmark.

    python diagnose.py --runs DIR [--base-effects none|none,a,b] [--candidates LIST] --out DIR [--seed N]
        [--ray [ADDRESS]]
    python diagnose.py --benchmark --out DIR [--bench-kind classic|suite] [--bench-runs 8] [--scenarios a,b]
        [--jobs 1 | --ray [ADDRESS]] [--seed N]

Bad files are named and left out (docs/data.md §1).  Runs of different presets
(vehicle name and ``vehicle_overrides``) are diagnosed per preset, each in
``OUT/<preset>/``; ``OUT/diagnosis.json`` then lists the presets and their
verdicts.  A preset with fewer than :data:`MIN_RUNS` runs is refused (the
held-out scoring needs a run to hold out).  Exit status 0 when a diagnosis
was written, 2 when nothing could be diagnosed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from envs.model.effects import EFFECTS, model_effects, parse_effects
from envs.runs.recorded import DATA_SUFFIXES, RecordedRunError, read_campaign

MIN_RUNS = 2


def preset_key(run) -> str:
    """A name for the vehicle of a run: its preset, plus a digest of its overrides when it has some."""
    ov = run.meta.vehicle_overrides
    if not ov:
        return run.meta.vehicle
    import hashlib

    h = hashlib.sha1(json.dumps(ov, sort_keys=True).encode()).hexdigest()[:8]
    return f"{run.meta.vehicle}-{h}"


def diagnose_folder(
    runs_dir,
    out,
    base_effects=(),
    candidates=None,
    seed: int = 0,
    options=None,
    log=print,
    command: str = "",
    fit_map=None,
) -> dict:
    """Diagnose the campaign in ``runs_dir`` and write the outputs into ``out``; returns the top-level JSON.

    ``fit_map``: where the candidate fits run (:meth:`diagnosis.core.Diagnosis.run`; :func:`ray_fit_map`).
    """
    from .core import Diagnosis, Options
    from .report import write_all, write_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs, refused = read_campaign(runs_dir)
    for f, e in refused:
        log(f"refused: {e}")
    groups: dict[str, list] = {}
    for r in runs:
        groups.setdefault(preset_key(r), []).append(r)
    opt = options or Options(seed=seed, log=log)
    results = {}
    for key, rs in groups.items():
        sub = out if len(groups) == 1 else out / key
        if len(rs) < MIN_RUNS:
            msg = f"preset {key}: {len(rs)} run(s), at least {MIN_RUNS} are needed for held-out scoring"
            log(f"refused: {msg}")
            results[key] = {"error": msg, "runs": [str(r.path) for r in rs]}
            continue
        t0 = time.perf_counter()
        d = Diagnosis(rs, base_effects, candidates, opt)
        res = d.run(fit_map)
        res = write_all(d, res, sub, refused, command)
        results[key] = {
            "folder": str(sub),
            "runs": len(rs),
            "verdict": res["verdict"],
            "time_s": round(time.perf_counter() - t0, 1),
        }
        log(
            f"{key}: {res['verdict']['status']} {res['verdict'].get('effect') or ''} "
            f"({time.perf_counter() - t0:.0f} s) -> {sub}"
        )
    if len(groups) != 1 or "folder" not in next(iter(results.values())):
        # several presets, or none diagnosed: the list of what was read and refused is still written
        top = {
            "mixed_presets": len(groups) > 1,
            "presets": results,
            "refused": [{"file": f, "error": e} for f, e in refused],
        }
        write_json(out / "diagnosis.json", top)
        return top
    return json.loads((out / "diagnosis.json").read_text())


# ------------------------------------------------------------------ benchmark
def _bench_one(args) -> dict:
    sid, folder, out, seed, base, options, candidates = args
    os.environ.setdefault("MPLBACKEND", "Agg")
    t0 = time.perf_counter()
    res = diagnose_folder(folder, out, base, candidates, seed=seed, options=options, log=lambda m: None)
    v = res.get("verdict", {})
    top = res.get("ranking", [{}])[0] if res.get("ranking") else {}
    return {
        "id": sid,
        "verdict": v,
        "top1": top.get("effect"),
        "top1_closed": top.get("heldout_gap_closed"),
        "gap_before": res.get("gap_before"),
        "gap_after": res.get("gap_after"),
        "time_s": round(time.perf_counter() - t0, 1),
    }


def _folder_files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _write_files(folder: Path, files: dict[str, bytes]) -> None:
    """The inverse of :func:`_folder_files`."""
    for name, data in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)


#: outputs whose text names the folders they were written from (rewritten to the driver's folders)
_TEXT_SUFFIXES = (".json", ".md", ".txt", ".csv", ".yaml")


def _bench_one_shipped(
    sid: str, files: dict[str, bytes], seed: int, base, options, candidates, folders: tuple[str, str]
) -> tuple[dict, dict[str, bytes]]:
    """One benchmark scenario on a Ray worker: the campaign comes as bytes, the diagnosis goes back as bytes.

    No disk is shared with the driver: the campaign is written into a
    temporary folder, diagnosed there, and every output file returned, with
    the temporary folders' names in its text replaced by the driver's
    ``folders`` (campaign, output), so the files equal the local run's.
    """
    import tempfile

    with tempfile.TemporaryDirectory(prefix="wsp-bench-") as tmp:
        camp, out = Path(tmp) / "campaign", Path(tmp) / "out"
        _write_files(camp, files)
        row = _bench_one((sid, str(camp), str(out), seed, base, options, candidates))
        back = {}
        for name, data in _folder_files(out).items():
            if name.endswith(_TEXT_SUFFIXES):
                data = data.replace(str(out).encode(), folders[1].encode()).replace(
                    str(camp).encode(), folders[0].encode()
                )
            back[name] = data
    return row, back


def _fit_remote(diag, cands, seed: int):
    """One candidate fit (a FitResult) of a diagnosis: what a Ray worker runs; the diagnosis arrives by object store."""
    diag.opt = replace(diag.opt, log=lambda m: None)  # the worker's log would go nowhere useful
    return diag.fit(cands, seed=seed)


def ray_fit_map(address: str | None, log=print):
    """A ``fit_map`` for :meth:`diagnosis.core.Diagnosis.run` that fits each candidate as a Ray task.

    The diagnosis after its base model and noise floor (the recorded runs, their fitted nuisance, the
    floor replicates) goes to the object store once; each task fits one candidate (one CPU, retried if its
    worker dies) and returns the fit.  The fits are those of the local run: same seeds, same inputs.
    """
    from envs.suite.distributed import DEFAULT_MAX_RETRIES, connect, require_ray

    ray = require_ray()

    def fit_map(diag, tasks: list) -> list:
        started = connect(address or None)
        try:
            remote = ray.remote(num_cpus=1, max_retries=DEFAULT_MAX_RETRIES)(_fit_remote)
            ref = ray.put(diag)
            t0 = time.perf_counter()
            refs = [remote.remote(ref, cands, seed) for cands, seed in tasks]
            out = ray.get(refs)
            log(f"candidate fits: {len(tasks)} Ray tasks, {time.perf_counter() - t0:.1f} s")
            return out
        finally:
            if started:
                ray.shutdown()

    return fit_map


def _bench_ray(tasks: list, address: str | None, log=print) -> list[dict]:
    """Diagnose the benchmark's scenarios as Ray tasks (one CPU each, retried if a worker dies)."""
    from envs.suite.distributed import DEFAULT_MAX_RETRIES, connect, require_ray

    ray = require_ray()
    started = connect(address or None)
    try:
        remote = ray.remote(num_cpus=1, max_retries=DEFAULT_MAX_RETRIES)(_bench_one_shipped)
        refs = [
            remote.remote(sid, _folder_files(Path(folder)), seed, base, options, candidates, (folder, out))
            for sid, folder, out, seed, base, options, candidates in tasks
        ]
        rows = []
        for (sid, folder, out, *_), ref in zip(tasks, refs):
            row, files = ray.get(ref)
            _write_files(Path(out), files)
            rows.append(row)
            log(f"  {sid}: {row['verdict'].get('status')} {row['verdict'].get('effect') or ''} ({row['time_s']} s)")
        return rows
    finally:
        if started:
            ray.shutdown()


def benchmark(
    out,
    n_runs: int = 8,
    scenarios: Sequence[str] | None = None,
    seed: int = 0,
    jobs: int = 1,
    log=print,
    kind: str = "classic",
    ray_address: str | None = None,
    options=None,
    candidates: Sequence[str] | None = None,
    forms: str = "first",
    wsp: str = "msg1",
) -> dict:
    """The withheld-effect benchmark: generate sealed scenarios, diagnose each, then score (module doc).

    ``kind``: ``classic`` (campaigns of :func:`diagnosis.synth.generate` against the base model,
    the controller named) or ``suite`` (campaigns like the independent ones,
    :func:`diagnosis.synth.generate_suite`, against the nominal model; ``n_runs`` is rounded to
    whole repetitions of the six tests).  ``ray_address`` (not None; ``""``: the default cluster)
    diagnoses the scenarios as Ray tasks instead (:func:`_bench_ray`); ``options`` and ``candidates``
    are passed to every scenario's diagnosis (default: :class:`diagnosis.core.Options` of ``seed``,
    every effect outside the base).  ``forms``: the family of truths (:data:`diagnosis.synth.FORMS`),
    ``wsp``: the controller that records the suite campaigns (a registry name, never named to the
    diagnosis).
    """
    from envs.model.effects import NOMINAL

    from .report import write_json
    from .synth import FORMS, SUITE_TESTS, generate, generate_suite, suite_scenarios

    if kind not in ("classic", "suite"):
        raise ValueError(f"--bench-kind {kind!r}: expected classic or suite")
    if forms not in FORMS:
        raise ValueError(f"--bench-forms {forms!r}: expected one of {list(FORMS)}")
    if kind == "classic" and (forms != "first" or wsp != "msg1"):
        raise ValueError("--bench-forms and --bench-wsp apply to --bench-kind suite only")
    from baselines.registry import canonical, choices

    wsp = canonical(wsp)
    if wsp not in choices():
        raise ValueError(f"--bench-wsp {wsp!r}: expected one of {choices()}")
    out = Path(out)
    pool = FORMS[forms] if kind == "classic" else suite_scenarios(forms)
    names = list(scenarios) if scenarios else list(pool)
    for nm in names:
        if nm not in pool:
            raise ValueError(f"--scenarios: {nm!r} is not a {kind} scenario; expected some of {list(pool)}")
    base = frozenset() if kind == "classic" else NOMINAL
    reps = max(1, int(round(n_runs / len(SUITE_TESTS))))
    if kind == "suite":
        n_runs = reps * len(SUITE_TESTS)
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(names))
    sealed = out / "sealed"
    sealed.mkdir(parents=True, exist_ok=True)
    tasks = []
    for k, j in enumerate(order):
        sid = f"S{k:02d}"
        truth = pool[names[j]]
        folder = out / "campaigns" / sid
        if kind == "classic":
            generate(folder, truth, n_runs=n_runs, seed=seed * 100 + k)
        else:
            generate_suite(folder, truth, seed=seed * 100 + k, reps=reps, controller=wsp)
        (sealed / f"{sid}.json").write_text(
            json.dumps({"scenario": truth.name, "label": truth.label, "note": truth.note})
        )
        tasks.append((sid, str(folder), str(out / "diagnoses" / sid), seed, base, options, candidates))
    log(f"generated {len(tasks)} sealed scenarios of {n_runs} runs in {out / 'campaigns'}")
    t0 = time.perf_counter()
    if ray_address is not None:
        rows = _bench_ray(tasks, ray_address, log)
    elif jobs > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # spawn, not fork: the parent's numba/OpenMP threads must not be forked
        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
            rows = list(ex.map(_bench_one, tasks))
    else:
        rows = []
        for t in tasks:
            rows.append(_bench_one(t))
            log(
                f"  {t[0]}: {rows[-1]['verdict'].get('status')} {rows[-1]['verdict'].get('effect') or ''} "
                f"({rows[-1]['time_s']} s)"
            )
    # scoring: unseal
    labels = {sid: json.loads((sealed / f"{sid}.json").read_text()) for sid, *_ in tasks}
    cols = list(EFFECTS) + ["no_significant_gap", "unexplained"]
    conf = {n: {c: 0 for c in cols} for n in list(EFFECTS) + ["null", "outside"]}
    per, closed, n_eff, n_ok = [], [], 0, 0
    null_v, out_v = [], []
    for r in rows:
        lab = labels[r["id"]]
        v = r["verdict"]
        pred = v.get("effect") if v.get("status") == "identified" else v.get("status")
        truth = lab["label"] or lab["scenario"]
        conf[truth][pred] = conf[truth].get(pred, 0) + 1
        if lab["label"]:
            n_eff += 1
            ok = pred == lab["label"]
            n_ok += ok
            if v.get("status") == "identified":
                closed.append(v.get("heldout_gap_closed"))
        elif lab["scenario"] == "null":
            null_v.append(v.get("status"))
        else:
            out_v.append({"status": v.get("status"), "effect": v.get("effect")})
        per.append({**r, "scenario": lab["scenario"], "label": lab["label"], "predicted": pred})
    summary = {
        "scenarios": len(rows),
        "runs_per_scenario": n_runs,
        "seed": seed,
        "kind": kind,
        "forms": forms,
        "wsp": wsp,
        "base_effects": sorted(base),
        "top1_accuracy": round(n_ok / n_eff, 4) if n_eff else None,
        "effect_scenarios": n_eff,
        "correct": n_ok,
        "null_verdict": null_v,
        "outside_verdict": out_v,
        "median_heldout_gap_closed_identified": round(float(np.median(closed)), 4) if closed else None,
        "confusion": conf,
        "per_scenario": sorted(per, key=lambda r: r["scenario"]),
        "wall_s": round(time.perf_counter() - t0, 1),
        "jobs": jobs,
        "ray": ray_address is not None,
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }
    write_json(out / "benchmark.json", summary)
    _bench_md(out / "benchmark.md", summary, cols)
    return summary


def _bench_md(path: Path, s: dict, cols) -> None:
    L = [
        "# Withheld-effect benchmark",
        "",
        f"{s['scenarios']} {s.get('kind', 'classic')} scenarios of {s['runs_per_scenario']} runs (seed {s['seed']}, "
        f"base effects {s.get('base_effects') or 'none'}, truths {s.get('forms', 'first')}, recorded by "
        f"{s.get('wsp', 'msg1')}), wall {s['wall_s']} s.",
        "",
        f"- top-1 accuracy on the effect scenarios: {s['top1_accuracy']} ({s['correct']}/{s['effect_scenarios']})",
        f"- null scenario verdict: {s['null_verdict']}",
        f"- outside-vocabulary verdict: {s['outside_verdict']}",
        f"- median held-out gap closed where identified: {s['median_heldout_gap_closed_identified']}",
        "",
        "| scenario | verdict | effect | best-ranked | its held-out gap closed | time [s] |",
        "|---|---|---|---|---|---|",
    ]
    for r in s["per_scenario"]:
        v = r["verdict"]
        L.append(
            f"| {r['scenario']} | {v.get('status')} | {v.get('effect') or '-'} | {r['top1']} | "
            f"{r['top1_closed']} | {r['time_s']} |"
        )
    L += [
        "",
        "Confusion matrix (rows: truth, columns: verdict):",
        "",
        "| truth | " + " | ".join(cols) + " |",
        "|---" * (len(cols) + 1) + "|",
    ]
    for t, row in s["confusion"].items():
        if sum(row.values()):
            L.append(f"| {t} | " + " | ".join(str(row.get(c, 0)) for c in cols) + " |")
    path.write_text("\n".join(L) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (module doc)."""
    ap = argparse.ArgumentParser(prog="python diagnose.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", help="campaign folder (docs/data.md §1)")
    ap.add_argument(
        "--base-effects",
        default="none",
        help="the model the gap is measured from, in --effects' words: 'none' (default) is the base "
        "model, 'none,a,b' exactly a and b, 'a,b' the nominal model plus a and b",
    )
    ap.add_argument("--candidates", default=None, help="effects to try (default: every effect not in the base)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--benchmark", action="store_true", help="run the withheld-effect benchmark into --out")
    ap.add_argument("--bench-runs", type=int, default=8, help="runs per benchmark scenario")
    ap.add_argument("--scenarios", default=None, help="benchmark scenarios (default: all)")
    ap.add_argument("--jobs", type=int, default=1, help="benchmark scenarios diagnosed in parallel")
    ap.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run on the Ray cluster at ADDRESS (default: RAY_ADDRESS, a running local cluster, else a "
        "new local one): with --benchmark the scenarios, with --runs the candidate fits, as Ray "
        "tasks; needs pip install -e '.[ray]'",
    )
    ap.add_argument(
        "--bench-kind",
        default="classic",
        choices=("classic", "suite"),
        help="classic: the project's campaigns against the base model, controller named; suite: "
        "campaigns like the independent ones (the suite's tests, WSP unnamed, rails unknown, "
        "the truth on another step) against the nominal model",
    )
    ap.add_argument(
        "--bench-forms",
        default="first",
        choices=("first", "second"),
        help="suite benchmark: the family of truths (second: every effect in another form and value, "
        "docs/diagnosis.md)",
    )
    ap.add_argument(
        "--bench-wsp",
        default="msg1",
        help="suite benchmark: the WSP that records the campaigns, "
        "never named to the diagnosis (a controller name, e.g. msg1, fuzzy)",
    )
    a = ap.parse_args(argv)
    try:
        if a.benchmark:
            s = benchmark(
                a.out,
                a.bench_runs,
                a.scenarios.split(",") if a.scenarios else None,
                a.seed,
                a.jobs,
                kind=a.bench_kind,
                ray_address=a.ray,
                forms=a.bench_forms,
                wsp=a.bench_wsp,
            )
            print(
                json.dumps(
                    {
                        k: s[k]
                        for k in (
                            "top1_accuracy",
                            "null_verdict",
                            "outside_verdict",
                            "median_heldout_gap_closed_identified",
                            "wall_s",
                        )
                    }
                )
            )
            return 0
        if not a.runs:
            ap.error("--runs DIR is required (or --benchmark)")
        base = model_effects(a.base_effects, "--base-effects")
        cands = None if a.candidates is None else sorted(parse_effects(a.candidates, "--candidates"), key=EFFECTS.index)
        if cands is not None and set(cands) & base:
            raise ValueError(f"--candidates {sorted(set(cands) & base)} already in --base-effects")
        cmd = "python diagnose.py " + " ".join(sys.argv[1:] if argv is None else argv)
        fit_map = None if a.ray is None else ray_fit_map(a.ray)
        res = diagnose_folder(a.runs, a.out, base, cands, a.seed, command=cmd, fit_map=fit_map)
    except (RecordedRunError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if "verdict" not in res and not any("folder" in v for v in res.get("presets", {}).values()):
        print(f"error: nothing could be diagnosed: {nothing_diagnosed(a.runs, res)}", file=sys.stderr)
        return 2
    return 0


def nothing_diagnosed(runs_dir, res: dict) -> str:
    """Why a campaign gave no diagnosis, in words that say what was looked for and what was found."""
    folder = Path(runs_dir)
    data = sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix in DATA_SUFFIXES)
    looked = (
        f"looked in {folder} for recorded runs, NAME.csv or NAME.parquet each with its NAME.json sidecar (docs/data.md)"
    )
    if not data:
        others = sorted(p.name for p in folder.iterdir())
        found = (
            "the folder is empty"
            if not others
            else f"found only {len(others)} other file(s) or folder(s), e.g. {others[:3]}"
        )
        return f"{looked}; {found}"
    refused = res.get("refused", [])
    if len(refused) == len(data):
        return f"{looked}; all {len(data)} data file(s) were refused (reasons above and in diagnosis.json)"
    return (
        f"{looked}; {len(data) - len(refused)} run(s) read, but no preset has the {MIN_RUNS} runs "
        "held-out scoring needs (see diagnosis.json)"
    )


if __name__ == "__main__":
    sys.exit(main())
