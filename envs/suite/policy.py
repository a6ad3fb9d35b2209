"""Load a trained, exported or hand-written policy for the suite (``evaluate.py --policy [NAME=]PATH``).

Kinds of ``PATH``:

- a Python file defining a :class:`envs.model.ecu.Controller` subclass named
  ``Policy`` (built with no arguments): this runs the file, by intent;
- an SB3 run folder of ``train.py`` or its ``model.zip``: handed to
  ``agents.policy.load_policy``, which reads the model as data only (weights
  and JSON records, nothing unpickled) unless ``trust_pickle`` is given;
- an exported ONNX policy (``.onnx``, ``python -m agents.export``): handed to
  ``agents.export.onnx_policy.load_onnx_policy`` (onnxruntime; an ONNX file holds
  no code).

The policy's name in the results is ``NAME`` when given (``NAME=PATH``, so two
runs' ``model.zip`` can be compared in one call), else the file's stem (a
folder's name).  Anything that cannot be loaded raises ``ValueError`` with the
reason, before any simulation.

>>> split_policy_arg("ppo_a=runs/a/model.zip")
('ppo_a', 'runs/a/model.zip')
>>> split_policy_arg("runs/a/model.zip")
(None, 'runs/a/model.zip')
"""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
from pathlib import Path

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.+-]*")


def split_policy_arg(arg: str) -> tuple[str | None, str]:
    """``(NAME, PATH)`` of ``NAME=PATH``, ``(None, arg)`` when ``arg`` names no policy (or is an existing path)."""
    name, sep, rest = str(arg).partition("=")
    if sep and rest and _NAME.fullmatch(name) and not Path(arg).exists():
        return name, rest
    return None, str(arg)


def _check(obj, where: str):
    if not (callable(getattr(obj, "act", None)) and callable(getattr(obj, "reset", None))):
        raise ValueError(f"{where}: got {type(obj).__name__}, which is not a Controller (needs reset() and act())")
    return obj


def _agents_fn(module: str, fn_name: str, where: str, what: str):
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name is None or not module.startswith(e.name):
            raise ValueError(f"{where}: {module} cannot be imported: {e}") from None
        raise ValueError(
            f"{where}: {what} needs {module}, which this checkout does not have; pass a .py file "
            "defining a Controller subclass 'Policy' instead"
        ) from None
    fn = getattr(mod, fn_name, None)
    if not callable(fn):
        raise ValueError(f"{where}: {module} has no {fn_name}(path) -> Controller")
    return fn


def load_policy(arg: str | Path, trust_pickle: bool = False):
    """``(name, controller)`` for ``--policy`` ``arg`` (``[NAME=]PATH``, see the module docstring)."""
    from envs.model.ecu import Controller

    name, path = split_policy_arg(str(arg))
    p = Path(path)
    where = f"--policy {str(arg)!r}"
    if p.is_dir():
        name = name or p.name
        if not (p / "model.zip").is_file():
            raise ValueError(
                f"{where}: the folder has no model.zip (a run folder of train.py holds model.zip and env.json)"
            )
        p = p / "model.zip"
    elif not p.is_file():
        raise ValueError(f"{where}: no such file")
    try:
        with p.open("rb") as fh:
            fh.read(1)
    except OSError as e:
        raise ValueError(f"{where}: cannot be read ({e.strerror or e})") from None
    name = name or p.stem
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
            raise ValueError(f"{where}: must define a envs.model.ecu.Controller subclass named 'Policy'")
        try:
            ctrl = cls()
        except Exception as e:
            raise ValueError(f"{where}: Policy() failed: {type(e).__name__}: {e}") from None
        return name, _check(ctrl, where)
    if p.suffix == ".zip":
        fn = _agents_fn("agents.gated", "load_controller", where, "an SB3 .zip")
        try:
            ctrl = fn(str(p), trust_pickle=trust_pickle)
        except Exception as e:
            raise ValueError(f"{where}: agents.policy.load_policy failed: {type(e).__name__}: {e}") from None
        ctrl.name = name
        return name, _check(ctrl, where)
    if p.suffix == ".onnx":
        fn = _agents_fn("agents.export.onnx_policy", "load_onnx_policy", where, "an exported .onnx policy")
        try:
            ctrl = fn(str(p))
        except Exception as e:
            raise ValueError(f"{where}: {type(e).__name__}: {e}") from None
        ctrl.name = name
        return name, _check(ctrl, where)
    raise ValueError(
        f"{where}: expected a .py file (a Controller subclass 'Policy'), an SB3 run folder or "
        ".zip, or an exported .onnx"
    )
