"""``python evaluate.py --sweep SWEEP.yaml``: one campaign per effects x campaign seed, one table of them all.

A policy comparison across model effects and campaign seeds is many suite
campaigns; a sweep file names them once::

    name: robustness                  # optional: the summary's title
    controllers: msg1,oracle          # baselines in every campaign (default msg1: the paired ratios need it)
    policies:                         # NAME: PATH, as evaluate.py --policy NAME=PATH (optional)
      shipped: policies/distilled_refaxle_gated
    effects: [nominal, "pad_friction,pneumatic_lag,sensor"]   # --effects values; "nominal": the default model
    seeds: [0, 1, 2]                  # campaign seeds
    tests: T06,EN6                    # optional, as --tests
    reps: 10                          # optional, as --reps

Each cell (effects x seed) is an ordinary ``evaluate.py`` campaign with
every controller and policy in it (paired on the same runs), written to
``OUT/<effects>_seed<S>/`` (``results.json``, ``report.md``); with ``--ray``
each cell's tasks run on the cluster (the policies' files travel by the
object store, as for one campaign).  ``OUT/sweep.json`` and ``OUT/sweep.md``
then hold one scorecard row (:mod:`envs.suite.scorecard`) per cell and
controller.  Every cell's arguments are checked before the first one runs: a
bad file, key or value is one line, exit status 2, nothing simulated.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import yaml

from envs.model.json_safe import json_safe

KEYS = ("name", "controllers", "policies", "effects", "seeds", "tests", "reps")
NOMINAL = "nominal"


def load_sweep(path: str | Path) -> dict:
    """The sweep file as a checked dict; ``ValueError`` naming the file and the key otherwise."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ValueError(f"--sweep {path}: cannot be read ({e.strerror or e})") from None
    except yaml.YAMLError as e:
        raise ValueError(f"--sweep {path}: not YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ValueError(f"--sweep {path}: expected a mapping of {list(KEYS)}")
    bad = sorted(set(data) - set(KEYS))
    if bad:
        raise ValueError(f"--sweep {path}: unknown key(s) {bad}; expected some of {list(KEYS)}")
    pol = data.get("policies") or {}
    if not isinstance(pol, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in pol.items()):
        raise ValueError(f"--sweep {path}: 'policies' must map names to paths (NAME: PATH)")
    effects = data.get("effects", [NOMINAL])
    if (
        isinstance(effects, str)
        or not isinstance(effects, list)
        or not effects
        or not all(isinstance(e, str) for e in effects)
    ):
        raise ValueError(f"--sweep {path}: 'effects' must be a list of --effects values (or 'nominal')")
    seeds = data.get("seeds", [0])
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    ):
        raise ValueError(f"--sweep {path}: 'seeds' must be a list of integers")
    if len(set(effects)) != len(effects) or len(set(seeds)) != len(seeds):
        raise ValueError(f"--sweep {path}: an effects value or a seed is listed twice")
    reps = data.get("reps")
    if reps is not None and (not isinstance(reps, int) or isinstance(reps, bool) or reps < 1):
        raise ValueError(f"--sweep {path}: 'reps' = {reps!r}: expected a positive integer")
    return {
        "name": str(data.get("name") or p.stem),
        "controllers": str(data.get("controllers", "msg1")),
        "policies": dict(pol),
        "effects": effects,
        "seeds": seeds,
        "tests": None if data.get("tests") is None else str(data["tests"]),
        "reps": reps,
    }


def cell_name(effects: str, seed: int) -> str:
    """The folder of one cell: the effects in file-name characters, then the seed."""
    tag = re.sub(r"[^A-Za-z0-9]+", "+", effects.strip()).strip("+") or NOMINAL
    return f"{tag}_seed{seed}"


def cell_argv(sweep: dict, effects: str, seed: int, out: Path, ray: str | None, trust_pickle: bool) -> list[str]:
    """The ``evaluate.py`` arguments of one cell."""
    argv = ["--controllers", sweep["controllers"], "--seed", str(seed), "--out", str(out), "--no-figures", "--quiet"]
    for name, path in sweep["policies"].items():
        argv += ["--policy", f"{name}={path}"]
    if effects != NOMINAL:
        argv += ["--effects", effects]
    if sweep["tests"]:
        argv += ["--tests", sweep["tests"]]
    if sweep["reps"]:
        argv += ["--reps", str(sweep["reps"])]
    if ray is not None:
        argv += ["--ray", ray] if ray else ["--ray"]
    if trust_pickle:
        argv.append("--trust-pickle")
    return argv


def cells(sweep: dict) -> list[tuple[str, int]]:
    """The (effects, seed) cells, effects-major."""
    return [(e, s) for e in sweep["effects"] for s in sweep["seeds"]]


def summarise(sweep: dict, out: Path, done: Sequence[tuple[str, int]]) -> dict:
    """``sweep.json`` and ``sweep.md`` from the cells' ``results.json``."""
    from .scorecard import scorecard, table

    rows, md = [], [f"# Sweep `{sweep['name']}`", ""]
    for eff, seed in done:
        folder = out / cell_name(eff, seed)
        res = json.loads((folder / "results.json").read_text(encoding="utf-8"))
        card = scorecard(res)
        for ctrl, c in card.items():
            rows.append({"effects": eff, "seed": seed, "controller": ctrl, "folder": folder.name, **c})
        md += [f"## effects `{eff}`, campaign seed {seed} (`{folder.name}/`)", "", table(card), ""]
    summary = {"name": sweep["name"], "cells": [{"effects": e, "seed": s} for e, s in done], "rows": rows}
    (out / "sweep.json").write_text(json.dumps(json_safe(summary), indent=1, allow_nan=False) + "\n")
    (out / "sweep.md").write_text("\n".join(md))
    return summary
