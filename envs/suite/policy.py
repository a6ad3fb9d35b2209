"""Load a trained or hand-written policy for the suite (``evaluate.py --policy PATH``).

Two kinds of file:

- a Python file defining a :class:`baselines.base.Controller` subclass named
  ``Policy`` (built with no arguments);
- an SB3 ``.zip``: handed to ``agents.policy.load_policy(path)``, which must
  return a :class:`baselines.base.Controller` (the agents package owns how a
  model, its normalisation statistics and its action mapping become one).

The policy's name in the results is the file's stem.  Anything that cannot be
loaded raises ``ValueError`` with the reason, before any simulation.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path


def _check(obj, where: str):
    if not (callable(getattr(obj, "act", None)) and callable(getattr(obj, "reset", None))):
        raise ValueError(f"{where}: got {type(obj).__name__}, which is not a Controller (needs reset() and act())")
    return obj


def load_policy(path: str | Path):
    """``(name, controller)`` for the policy file ``path`` (see the module docstring)."""
    from baselines.base import Controller

    p = Path(path)
    where = f"--policy {str(path)!r}"
    if not p.is_file():
        raise ValueError(f"{where}: no such file")
    try:
        with p.open("rb") as fh:
            fh.read(1)
    except OSError as e:
        raise ValueError(f"{where}: cannot be read ({e.strerror or e})") from None
    name = p.stem
    if p.suffix == ".py":
        mod_name = f"_wsp_policy_{abs(hash(str(p.resolve())))}"
        try:
            spec = importlib.util.spec_from_file_location(mod_name, p)
            mod = importlib.util.module_from_spec(spec)
            sys.modules[mod_name] = mod
            spec.loader.exec_module(mod)
        except Exception as e:  # a broken file: say why
            raise ValueError(f"{where}: importing it failed: {type(e).__name__}: {e}") from None
        cls = getattr(mod, "Policy", None)
        if not (isinstance(cls, type) and issubclass(cls, Controller)):
            raise ValueError(f"{where}: must define a baselines.base.Controller subclass named 'Policy'")
        try:
            ctrl = cls()
        except Exception as e:
            raise ValueError(f"{where}: Policy() failed: {type(e).__name__}: {e}") from None
        return name, _check(ctrl, where)
    if p.suffix == ".zip":
        try:
            mod = importlib.import_module("agents.policy")
        except ModuleNotFoundError as e:
            if e.name not in ("agents", "agents.policy"):
                raise ValueError(f"{where}: agents.policy cannot be imported: {e}") from None
            raise ValueError(f"{where}: an SB3 .zip needs agents/policy.py with load_policy(path) -> Controller, "
                             "which this checkout does not have; pass a .py file defining a Controller "
                             "subclass 'Policy' instead") from None
        fn = getattr(mod, "load_policy", None)
        if not callable(fn):
            raise ValueError(f"{where}: agents/policy.py has no load_policy(path) -> Controller")
        try:
            ctrl = fn(str(p))
        except Exception as e:
            raise ValueError(f"{where}: agents.policy.load_policy failed: {type(e).__name__}: {e}") from None
        return name, _check(ctrl, where)
    raise ValueError(f"{where}: expected a .py file (a Controller subclass 'Policy') or an SB3 .zip")
