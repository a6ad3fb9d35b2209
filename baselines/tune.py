"""Tune the baselines' free constants with CMA-ES on a tuning set of randomised runs (docs/baselines.md).

``python -m baselines.tune`` reproduces ``baselines/data/tuned.json``:

- the tuning set is ``envs.rl.conditions.draw_runs(TUNE_SEED, N_TUNE, "coach")``,
  the env's own randomisation (dry rails with and without sudden patches,
  contaminated rails with ``mu_min`` 0.02-0.15, patches, steps, noise, v0 up
  to 176 km/h, both brake modes, gradients, a few drag tests), plus
  ``N_HARD`` runs drawn from :data:`HARD_RANGES` (very low adhesion,
  ``mu_min`` 0.02-0.05 at 90-176 km/h, with patches and sudden changes: the
  stops where a WSP locks axles, which the env's draw holds only a few of)
  and ``N_DRY`` runs from :data:`DRY_RANGES` (dry rail, no patch: where a WSP
  must stay silent), each from its own seed; a held-out set drawn the same
  way from ``HOLDOUT_SEED`` is scored too, never tuned on.  The suite's
  runs are never in either set: the suite stays the held-out judge;
- the objective is :func:`baselines.score.score` (stopping distance relative
  to no WSP on the same run, air, and the suite's criteria as constraints:
  any activity on a dry run, any lock above 30 km/h, an unfinished stop;
  the time with slide speed above 30 km/h is weighted);
- every candidate of a CMA generation runs in one :class:`envs.model.plant.Plant`
  together (``popsize x N_TUNE`` rows, each controller constant a per-row
  array), so a generation costs one batched braking of the whole set;
- each search variable lives in ``[0, 1]`` and maps linearly or
  logarithmically onto its range (:data:`SPACES`); orderings such as
  ``dsigma1 < dsigma2 < dsigma3`` and ``a1 < a2 < a3 < a4`` are kept by
  searching ratios and increments;
- the best candidate seen (not CMA's mean) is kept.

``python -m baselines.tune --quick`` runs a small set for a few generations
and prints the result without writing (``--out PATH`` writes it anyway);
``--only msg1,fuzzy`` tunes some controllers and keeps the others' entries;
``--from-tuned --generations N`` goes on from the constants already recorded
(the file then lists every command that contributed, in order);
``--start-from FILE --start-set q_t=0.05,...`` starts from another file's
constants with some of them changed; ``--report`` prints the suite-style table (T06, T07, EN5) of the tuned
baselines without tuning.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import fields, replace

import cma
import numpy as np

from envs.model.ecu import NoWsp
from envs.model.plant import Plant, RunSpec
from envs.rl.conditions import DEFAULT_RANGES, draw_runs

from . import score as sc
from .fuzzy import Fuzzy, FuzzyParams
from .msg1 import Msg1, Msg1Params
from .oracle import Oracle, OracleParams
from .registry import TUNED_PATH, load_tuned

TUNE_SEED = 20_240  # seed of the tuning set (envs.rl.conditions.draw_runs)
HOLDOUT_SEED = 20_241  # seed of the held-out set
N_TUNE = 96  # runs in the tuning set
N_HOLDOUT = 96  # runs in the held-out set
N_HARD = 32  # very-low-adhesion runs added to each set (HARD_RANGES)
N_DRY = 8  # plain dry runs added to each set (DRY_RANGES)
HARD_SEED_OFFSET = 1_000  # the hard runs of set seed s are drawn with seed s + this
DRY_SEED_OFFSET = 2_000  # the dry runs likewise
PRESET = "coach"


#: Very low adhesion at speed, with patches and sudden changes (the EN5-like stops; ours).
HARD_RANGES = replace(
    DEFAULT_RANGES,
    p_dry=0.0,
    mu_min=(0.02, 0.05),
    mu_max=(0.15, 0.22),
    v0_min_kmh=90.0,
    p_drag=0.0,
    p_patch=0.5,
    p_step=0.4,
    p_mode_P=0.2,
)
#: Dry rail without patches: a WSP must stay silent on every one (ours).
DRY_RANGES = replace(DEFAULT_RANGES, p_dry=1.0, p_dry_patch=0.0, v0_min_kmh=60.0, p_drag=0.0)

# The reference speed may never fall slower than the coach brakes on dry rail (about 1.5 m/s^2 in R),
# or it lags the vehicle there and a controller vents on a dry stop (where a WSP must be silent).
A_DEC_MIN = 1.8  # [m/s^2] lowest a_dec searched
# (variable, lo, hi, log) per controller; see decode() for the derived constants.
SPACES: dict[str, list[tuple[str, float, float, bool]]] = {
    "msg1": [
        ("c1", 0.5, 8.0, True),
        ("q1", 0.005, 0.15, True),
        ("rc2", 1.1, 5.0, True),
        ("rq2", 1.1, 5.0, True),
        ("rc3", 1.1, 5.0, True),
        ("rq3", 1.1, 5.0, True),
        ("a1", -8.0, -0.3, False),
        ("a2", -2.0, 1.0, False),
        ("da3", 0.05, 3.0, True),
        ("da4", 0.1, 6.0, True),
        ("t_quiet", 0.2, 8.0, True),
        ("a_dec", A_DEC_MIN, 3.0, False),
    ],
    "fuzzy": [
        ("e_scale", 0.05, 40.0, True),
        ("de_scale", 0.05, 10.0, True),
        ("c_t", 0.3, 20.0, True),
        ("q_t", 0.001, 0.4, True),
        ("a_dec", A_DEC_MIN, 3.0, False),
        ("c_on", 0.5, 10.0, True),
        ("q_on", 0.005, 0.15, True),
        ("a_on", -8.0, -1.6, False),
        ("t_release", 0.2, 8.0, True),
        ("a_lost", 0.2, 2.0, True),
        ("r_ref", 0.0, 1.0, False),
    ],
    "oracle": [("k", 1.0, 30.0, True), ("kp", 3.0, 60.0, True), ("kd", 0.1, 60.0, True), ("c_E", 0.0, 6.0, False)],
}
CLASSES = {"msg1": (Msg1, Msg1Params), "fuzzy": (Fuzzy, FuzzyParams), "oracle": (Oracle, OracleParams)}
GENERATIONS = {"msg1": 24, "fuzzy": 20, "oracle": 12}  # CMA generations of a full run


def _to_unit(val: float, lo: float, hi: float, log: bool) -> float:
    if log:
        return (math.log(val) - math.log(lo)) / (math.log(hi) - math.log(lo))
    return (val - lo) / (hi - lo)


def _from_unit(z, lo: float, hi: float, log: bool):
    z = np.clip(z, 0.0, 1.0)
    if log:
        return np.exp(math.log(lo) + z * (math.log(hi) - math.log(lo)))
    return lo + z * (hi - lo)


def decode(name: str, z: np.ndarray) -> dict[str, np.ndarray]:
    """Return the controller constants of unit search vectors ``z`` ``(m, d)``: one ``(m,)`` array per field."""
    z = np.atleast_2d(z)
    var = {v: _from_unit(z[:, j], lo, hi, lg) for j, (v, lo, hi, lg) in enumerate(SPACES[name])}
    if name == "msg1":
        c2, q2 = var["c1"] * var["rc2"], var["q1"] * var["rq2"]
        a3 = var["a2"] + var["da3"]
        return {
            "c1": var["c1"],
            "q1": var["q1"],
            "c2": c2,
            "q2": q2,
            "c3": c2 * var["rc3"],
            "q3": q2 * var["rq3"],
            "a1": np.minimum(var["a1"], var["a2"] - 0.05),
            "a2": var["a2"],
            "a3": a3,
            "a4": a3 + var["da4"],
            "t_quiet": var["t_quiet"],
            "a_dec": var["a_dec"],
        }
    return var


def encode(name: str, p) -> np.ndarray:
    """Return the unit search vector of a parameter dataclass (inverse of :func:`decode`, clipped to the box)."""
    d = {f.name: float(getattr(p, f.name)) for f in fields(p)}
    if name == "msg1":
        d = {
            "c1": d["c1"],
            "q1": d["q1"],
            "rc2": d["c2"] / d["c1"],
            "rq2": d["q2"] / d["q1"],
            "rc3": d["c3"] / d["c2"],
            "rq3": d["q3"] / d["q2"],
            "a1": d["a1"],
            "a2": d["a2"],
            "da3": d["a3"] - d["a2"],
            "da4": d["a4"] - d["a3"],
            "t_quiet": d["t_quiet"],
            "a_dec": d["a_dec"],
        }
    z = []
    for v, lo, hi, lg in SPACES[name]:
        z.append(_to_unit(min(max(d[v], lo), hi), lo, hi, lg))
    return np.array(z)


def params_of(name: str, values: dict, repeat: int = 1):
    """Return a parameter dataclass whose fields are ``values`` repeated ``repeat`` times each (per-row arrays)."""
    cls = CLASSES[name][1]
    kw = {k: np.repeat(np.asarray(v, dtype=float), repeat) for k, v in values.items()}
    return cls(**kw)


def tuning_set(seed: int = TUNE_SEED, n: int = N_TUNE, preset: str = PRESET, n_hard: int = N_HARD, n_dry: int = N_DRY):
    """Return the runs and model configs of a tuning (or held-out) set, from the env's randomisation.

    ``n`` runs of the env's own draw, then ``n_hard`` from :data:`HARD_RANGES`
    and ``n_dry`` from :data:`DRY_RANGES` (see the module docstring).
    """
    pairs = (
        draw_runs(seed, n, preset=preset)
        + draw_runs(seed + HARD_SEED_OFFSET, n_hard, preset, HARD_RANGES)
        + draw_runs(seed + DRY_SEED_OFFSET, n_dry, preset, DRY_RANGES)
    )
    return [r for r, _ in pairs], [c for _, c in pairs]


def set_record(seed: int, n: int, n_hard: int, n_dry: int) -> dict:
    """What ``tuned.json`` records of a tuning or held-out set (enough to draw it again)."""
    return {
        "source": "baselines.tune.tuning_set (envs.rl.conditions.draw_runs)",
        "preset": PRESET,
        "seed": seed,
        "n": n,
        "n_hard": n_hard,
        "hard_seed": seed + HARD_SEED_OFFSET,
        "n_dry": n_dry,
        "dry_seed": seed + DRY_SEED_OFFSET,
    }


class Evaluator:
    """Scores whole CMA populations of one controller on one run set, each population in one plant."""

    def __init__(self, name: str, runs: Sequence[RunSpec], configs, popsize: int):
        self.name, self.runs, self.configs, self.popsize = name, list(runs), list(configs), popsize
        self.n = len(self.runs)
        self.ref = sc.rollout(Plant.build(self.runs, self.configs), NoWsp())
        self.plant = Plant.build(self.runs * popsize, self.configs * popsize)
        self._single = None

    def scores(self, values: dict) -> list[dict[str, float]]:
        """Score ``m <= popsize`` candidates given as ``{field: (m,) array}``."""
        m = len(next(iter(values.values())))
        if m > self.popsize:
            raise ValueError(f"{m} candidates for a plant of {self.popsize}")
        vals = {
            k: np.concatenate([np.asarray(v, float), np.repeat(np.asarray(v, float)[-1:], self.popsize - m)])
            for k, v in values.items()
        }
        ctrl = CLASSES[self.name][0](params_of(self.name, vals, self.n))
        tot = sc.rollout(self.plant, ctrl)
        return sc.block_scores(tot, self.ref, self.popsize)[:m]


def evaluate_params(name: str, p, runs, configs) -> dict[str, float]:
    """Return :func:`baselines.score.score` of one parameter set on a run set."""
    ref = sc.rollout(Plant.build(runs, configs), NoWsp())
    tot = sc.rollout(Plant.build(runs, configs), CLASSES[name][0](p))
    return sc.score(tot, ref)


def tune_one(name: str, runs, configs, generations: int, seed: int = 1, log=print, start=None) -> dict:
    """Run CMA-ES over :data:`SPACES` ``[name]`` from ``start`` (default: the initial constants of docs/baselines.md).

    Returns the best candidate seen, its score and the initial constants' score.
    """
    d = len(SPACES[name])
    popsize = 4 + int(3 * math.log(d))
    x0 = encode(name, start if start is not None else CLASSES[name][1]())
    es = cma.CMAEvolutionStrategy(
        x0, 0.25, {"bounds": [0.0, 1.0], "popsize": popsize, "seed": seed, "verbose": -9, "maxiter": generations}
    )
    ev = Evaluator(name, runs, configs, popsize)
    t0 = time.time()
    init = ev.scores(decode(name, x0[None, :]))[0]
    log(f"[{name}] initial score {init['score']:.4f} ({_fmt(init)})")
    best = (init["score"], x0, init)
    n_eval = 1
    for g in range(generations):
        xs = es.ask()
        res = ev.scores(decode(name, np.array(xs)))
        n_eval += len(xs)
        es.tell(xs, [r["score"] for r in res])
        j = int(np.argmin([r["score"] for r in res]))
        if res[j]["score"] < best[0]:
            best = (res[j]["score"], np.array(xs[j]), res[j])
        log(
            f"[{name}] gen {g + 1:2d}/{generations}: best {best[0]:.4f} gen-best {res[j]['score']:.4f} "
            f"({_fmt(best[2])}) {time.time() - t0:.0f} s"
        )
    vals = {k: float(v[0]) for k, v in decode(name, best[1][None, :]).items()}
    return {
        "params": _rounded(vals),
        "tuning_score": best[2],
        "initial_score": init,
        "generations": generations,
        "popsize": popsize,
        "evaluations": n_eval,
        "wall_s": round(time.time() - t0, 1),
    }


def _inside(name: str, p) -> bool:
    """Whether parameters ``p`` lie inside the search box of :data:`SPACES` (encode/decode round trip)."""
    back = decode(name, encode(name, p)[None, :])
    return all(
        abs(float(v[0]) - float(getattr(p, k))) <= 1e-9 * max(1.0, abs(float(getattr(p, k)))) for k, v in back.items()
    )


def _rounded(d: dict) -> dict:
    return {k: float(f"{v:.6g}") for k, v in d.items()}


def _fmt(s: dict) -> str:
    return " ".join(f"{k}={v:.4f}" for k, v in s.items() if k != "score")


REPORT_TESTS = (("T06", 120.0, "low"), ("T07", 160.0, "low"), ("EN5", 120.0, "very_low"))


def report(names=("none", "msg1", "fuzzy", "oracle"), tests=REPORT_TESTS, path=None) -> list[dict]:
    """Suite-style numbers of the tuned baselines (mode R, nominal model): distance, lock, GM, relative air."""
    from .registry import make

    runs = [RunSpec(v0_kmh=v0, mode="R", condition=c) for _, v0, c in tests]
    ref = sc.rollout(Plant.build(runs), NoWsp())
    rows = []
    for name in names:
        tot = sc.rollout(Plant.build(runs), make(name, path))
        for j, (tid, _, _) in enumerate(tests):
            rows.append(
                {
                    "test": tid,
                    "controller": name,
                    "stop_m": round(float(tot.stop_m[j]), 1),
                    "lock30_s": round(float(tot.lock30_s[j].sum()), 2),
                    "gm_pct": round(float(tot.gm_pct[j]), 1),
                    "air_rel": round(float(tot.air_nl[j] / ref.air_nl[j]), 2),
                    "vent_slots": int(tot.vent_slots[j].sum()),
                }
            )
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python -m baselines.tune", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small set, few generations, no write unless --out")
    ap.add_argument("--only", default="msg1,fuzzy,oracle", help="controllers to tune, comma-separated")
    ap.add_argument("--out", default=None, help=f"where to write (default {TUNED_PATH} unless --quick)")
    ap.add_argument("--report", action="store_true", help="print the T06/T07/EN5 table of the tuned baselines")
    ap.add_argument("--seed", type=int, default=1, help="CMA seed")
    ap.add_argument("--generations", type=int, default=None, help="CMA generations (default: GENERATIONS)")
    ap.add_argument("--from-tuned", action="store_true", help="start from the constants already in the output file")
    ap.add_argument(
        "--start-from",
        default=None,
        metavar="TUNED_JSON",
        help="start each search from the constants recorded in this file (a fresh record, unlike "
        "--from-tuned: its scores are not carried over)",
    )
    ap.add_argument(
        "--start-set",
        default="",
        metavar="K=V,...",
        help="override some start constants (after --start-from), e.g. q_t=0.05,a_lost=0.5",
    )
    a = ap.parse_args(argv)
    try:
        overrides = {k.strip(): float(v) for k, v in (kv.split("=", 1) for kv in a.start_set.split(",") if kv.strip())}
    except ValueError:
        print(f"error: --start-set {a.start_set!r}: expected NAME=NUMBER,...", file=sys.stderr)
        return 2
    if a.report:
        rows = report()
        print(f"{'test':5} {'controller':10} {'stop_m':>8} {'lock30_s':>9} {'GM_%':>6} {'air_rel':>8} {'vents':>6}")
        for r in rows:
            print(
                f"{r['test']:5} {r['controller']:10} {r['stop_m']:8.1f} {r['lock30_s']:9.2f} {r['gm_pct']:6.1f} "
                f"{r['air_rel']:8.2f} {r['vent_slots']:6d}"
            )
        return 0
    names = [s for s in a.only.split(",") if s]
    bad = sorted(set(names) - set(SPACES))
    if bad:
        print(f"error: --only {bad}: expected some of {sorted(SPACES)}", file=sys.stderr)
        return 2
    n_tune, n_hold, n_hard, n_dry = (16, 16, 4, 2) if a.quick else (N_TUNE, N_HOLDOUT, N_HARD, N_DRY)
    runs, cfgs = tuning_set(TUNE_SEED, n_tune, n_hard=n_hard, n_dry=n_dry)
    h_runs, h_cfgs = tuning_set(HOLDOUT_SEED, n_hold, n_hard=n_hard, n_dry=n_dry)
    out_path = a.out if a.out else (None if a.quick else str(TUNED_PATH))
    data = load_tuned(out_path) if out_path else {}
    data.setdefault("controllers", {})
    data["tuning_set"] = set_record(TUNE_SEED, n_tune, n_hard, n_dry)
    data["holdout_set"] = set_record(HOLDOUT_SEED, n_hold, n_hard, n_dry)
    data["score"] = {
        "definition": "baselines.score.score",
        "W_LOCK": sc.W_LOCK,
        "W_SLIDE": sc.W_SLIDE,
        "W_AIR": sc.W_AIR,
        "W_UNFINISHED": sc.W_UNFINISHED,
        "W_VIOLATION": sc.W_VIOLATION,
        "SLIDE_LIMIT_KMH": sc.SLIDE_LIMIT_KMH,
        "MAX_TIME_S": sc.MAX_TIME_S,
    }
    cmd = "python -m baselines.tune " + " ".join(argv if argv is not None else sys.argv[1:])
    if "command" in data:
        data.setdefault("commands", []).insert(0, data.pop("command"))
    data.setdefault("commands", []).append(cmd.strip())
    for name in names:
        gens = a.generations or (3 if a.quick else GENERATIONS[name])
        prev = data["controllers"].get(name) if a.from_tuned else None
        start = load_params_from(name, prev["params"]) if prev else None
        if a.start_from and not prev:
            start = load_params_from(name, load_tuned(a.start_from)["controllers"][name]["params"])
        if overrides:
            base = start if start is not None else CLASSES[name][1]()
            known = {f.name for f in fields(base)}
            if set(overrides) - known:
                print(
                    f"error: --start-set {sorted(set(overrides) - known)}: not constants of {name} "
                    f"(expected some of {sorted(known)})",
                    file=sys.stderr,
                )
                return 2
            start = replace(base, **overrides)
        entry = tune_one(name, runs, cfgs, gens, seed=a.seed, start=start)
        if (a.start_from or overrides) and not prev:
            entry["start"] = {
                "from": " ".join(x for x in (a.start_from or "", a.start_set and f"with {a.start_set}") if x),
                "params": start.to_dict(),
            }
        if prev:  # the search went on from an earlier one: keep the better, and the first initial score
            if prev["tuning_score"]["score"] < entry["tuning_score"]["score"] and _inside(name, start):
                entry.update({k: prev[k] for k in ("params", "tuning_score")})
            entry["initial_score"] = prev["initial_score"]
            entry["generations"] += prev["generations"]
            entry["evaluations"] += prev["evaluations"]
            entry["wall_s"] = round(entry["wall_s"] + prev["wall_s"], 1)
            entry["runs"] = prev.get("runs", [{"cma_seed": prev.get("cma_seed"), "generations": prev["generations"]}])
            entry["runs"].append({"cma_seed": a.seed, "generations": gens, "from_tuned": True})
        p = load_params_from(name, entry["params"])
        entry["holdout_score"] = evaluate_params(name, p, h_runs, h_cfgs)
        entry["holdout_initial_score"] = evaluate_params(name, CLASSES[name][1](), h_runs, h_cfgs)
        entry["cma_seed"] = a.seed
        data["controllers"][name] = entry
        for e in data["controllers"].values():
            e.pop("unit_vector", None)  # params are the record; unit vectors depend on SPACES' bounds
        print(f"[{name}] tuned {json.dumps(entry['params'])}")
        t, h = entry["tuning_score"]["score"], entry["holdout_score"]["score"]
        t0, h0 = entry["initial_score"]["score"], entry["holdout_initial_score"]["score"]
        print(f"[{name}] tuning {t:.4f} (initial {t0:.4f}), held-out {h:.4f} (initial {h0:.4f})")
        if out_path:
            with open(out_path, "w") as f:
                json.dump(data, f, indent=1)
                f.write("\n")
    if out_path:
        rows = report(path=out_path)
        data["report"] = rows
        with open(out_path, "w") as f:
            json.dump(data, f, indent=1)
            f.write("\n")
        print(f"wrote {out_path}")
    return 0


def load_params_from(name: str, values: dict):
    """Return a parameter dataclass of controller ``name`` from a dict of tuned constants."""
    return CLASSES[name][1](**values)


if __name__ == "__main__":
    sys.exit(main())
