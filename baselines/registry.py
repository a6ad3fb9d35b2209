"""The named baselines and their tuned constants (docs/baselines.md).

:data:`CONTROLLERS` maps ``"none"``, ``"msg1"``, ``"fuzzy"`` and ``"oracle"``
to factories; each factory builds its controller with the constants that
:mod:`baselines.tune` recorded in ``baselines/data/tuned.json`` (the initial
constants of docs/baselines.md where that file has none).
``python -m envs.runs.simulate --controller msg1`` looks the name up here.

>>> sorted(CONTROLLERS)
['fuzzy', 'msg1', 'none', 'oracle']
>>> CONTROLLERS["msg1"]().name
'msg1'
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

from envs.model.ecu import Controller, NoWsp

from .fuzzy import Fuzzy, FuzzyParams
from .msg1 import Msg1, Msg1Params
from .oracle import Oracle, OracleParams

TUNED_PATH = Path(__file__).with_name("data") / "tuned.json"

#: Parameter dataclass of each tunable baseline.
PARAMS = {"msg1": Msg1Params, "fuzzy": FuzzyParams, "oracle": OracleParams}


def load_tuned(path: Path | str | None = None) -> dict:
    """Return the contents of ``tuned.json`` (empty dict when there is none)."""
    p = Path(path) if path is not None else TUNED_PATH
    if not p.exists():
        return {}
    return json.loads(p.read_text())


def load_params(name: str, path: Path | str | None = None):
    """Return the tuned parameter dataclass of baseline ``name`` (defaults where untuned)."""
    cls = PARAMS[name]
    entry = load_tuned(path).get("controllers", {}).get(name, {})
    values = entry.get("params", {})
    names = {f.name for f in fields(cls)}
    bad = sorted(set(values) - names)
    if bad:
        raise ValueError(f"{TUNED_PATH.name}: {name} has unknown constant(s) {bad}; expected some of {sorted(names)}")
    return cls(**values)


def make(name: str, path: Path | str | None = None, params: dict | None = None) -> Controller:
    """Build baseline ``name`` with its tuned constants, or with the constants ``params`` (a dict) where given."""
    name = canonical(name)
    if name == "none":
        return NoWsp()
    if name not in PARAMS:
        raise ValueError(f"unknown baseline {name!r}; expected one of {sorted(CONTROLLERS)}")
    if params is None:
        p = load_params(name, path)
    else:
        names = {f.name for f in fields(PARAMS[name])}
        bad = sorted(set(params) - names)
        if bad:
            raise ValueError(f"{name}: unknown constant(s) {bad}; expected some of {sorted(names)}")
        p = PARAMS[name](**{k: float(v) for k, v in params.items()})
    return {"msg1": Msg1, "fuzzy": Fuzzy, "oracle": Oracle}[name](p)


def controller_key(name: str, params: dict | None = None) -> str:
    """A hashable name of a baseline with given constants: ``name``, or ``name`` and the constants as JSON."""
    return name if not params else f"{name} {json.dumps(params, sort_keys=True)}"


def make_keyed(key: str) -> Controller:
    """The controller of a :func:`controller_key`."""
    name, _, blob = key.partition(" ")
    return make(name, params=json.loads(blob) if blob else None)


CONTROLLERS: dict[str, Callable[[], Controller]] = {
    name: (lambda name=name: make(name)) for name in ("none", "msg1", "fuzzy", "oracle")
}

#: Other names users write for a baseline (the README calls the fuzzy controller "fuzzy PI").
ALIASES: dict[str, str] = {"fuzzy_pi": "fuzzy"}


def canonical(name: str) -> str:
    """The :data:`CONTROLLERS` name of ``name`` (an alias is resolved; an unknown name is returned as is).

    >>> canonical("fuzzy_pi"), canonical("msg1")
    ('fuzzy', 'msg1')
    """
    return ALIASES.get(name, name)


def choices() -> list[str]:
    """Every accepted controller name, each once: the baselines, then the aliases."""
    return sorted(CONTROLLERS) + sorted(set(ALIASES) - set(CONTROLLERS))
