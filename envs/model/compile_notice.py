"""One line on stderr before numba compiles the model's code, and the warm-up that puts the compile first.

Numba compiles a jitted function on its first call with new argument types
and caches the machine code under the package's ``__pycache__`` (or
``NUMBA_CACHE_DIR``), keyed by the source file's time stamp; a later process
loads it in a fraction of a second.  A fresh machine, a fresh cache or an
updated kernel source compiles again, which takes seconds to tens of seconds
and would otherwise look like a hang.  Two parts:

- :func:`prepare` takes ``(dispatcher, args)`` pairs, finds those neither
  compiled in this process nor in the cache, prints **one** line naming them
  with the time to expect, and compiles them at once, so that whatever
  follows (a progress bar, the first ``env.step()``) starts after the compile.
  :class:`envs.model.plant.Plant` and :class:`envs.rl.episodes.EpisodeBatch` call it when
  they are built, for the steppers and env functions they will use, so every
  entry point (``gym.make``, ``evaluate.py``, ``envs.model.run``,
  ``envs.runs.replay``, ``diagnose.py``, ``train.py``) gets it.
- a listener on numba's ``numba:compile`` event prints one line when any
  other compile of the project's own code begins (a function no constructor
  prepares, such as a baseline's, or argument types not foreseen).

A stepper compiled from an empty cache is compiled with a helper process on
the second core (:mod:`envs.model.compile_ahead`), which :func:`prepare`
starts, waits for and stops.

``WSP_COMPILE_NOTICE=0`` silences both (the compile itself still happens).
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Iterable, Sequence

from numba.core import event

from envs.model import compile_ahead
from envs.model.jit_cache import is_cached

#: [s] compile time of each dispatcher (its helpers included) on this project's 2-core machine with the other jobs
#: done, from an empty cache (``python bench/bench_compile.py``, 2026-12-18; docs/model.md "Compile time"); the
#: helpers are shared, so the first stepper of a process pays most of the time and a second one little.
ESTIMATE_S = {
    "envs.model.kernel.step_cycle_one": 15.0,
    "envs.model.kernel.step_blocks": 15.0,
    "envs.rl.episodes.env_step_one": 16.0,
    "envs.model.kernel.reset_vehicles": 1.0,
    "envs.rl.episodes.finish_step": 1.5,
    "envs.rl.episodes.finish_rows": 2.0,  # 2026-12-22
    "envs.rl.info.write_info": 0.7,  # 2026-12-22
    "envs.rl.observation.write_obs": 1.0,
    "envs.rl.episodes.to_levels": 0.5,
    "envs.rl.episodes.to_levels2d": 0.5,
    "baselines.oracle._peak_slide": 2.5,
}
FIRST_HELPERS_S = 11.0  # [s] of a first stepper's estimate that a second stepper in the same process saves
AHEAD_SAVES_S = 6.0  # [s] of a first stepper's estimate that the helper process saves (2026-12-22)
STEPPERS = ("step_cycle_one", "step_blocks", "env_step_one")  # the compiled copies of the cycle
OWN_PACKAGES = ("envs", "baselines", "agents", "diagnosis")  # whose compiles the listener announces

_lock = threading.Lock()
_state = {"prepared": set(), "quiet": 0, "depth": 0, "steppers": 0}


def enabled() -> bool:
    """False when ``WSP_COMPILE_NOTICE=0`` asks for silence."""
    return os.environ.get("WSP_COMPILE_NOTICE", "1") not in ("0", "off", "no")


def _name(disp) -> str:
    f = disp.py_func
    return f"{f.__module__}.{f.__qualname__}"


def signature(disp, args: Sequence) -> tuple:
    """The numba argument types ``disp`` gives ``args`` (what it compiles, or finds compiled, for them)."""
    return tuple(disp.typeof_pyval(a) for a in args)


def _load() -> str:
    try:
        load = os.getloadavg()[0]
    except OSError:
        return ""
    ncpu = os.cpu_count() or 1
    return f"; longer now, the machine is busy (load {load:.1f} on {ncpu} cores)" if load > 0.8 * ncpu else ""


def _estimate(names: Iterable[str], ahead: bool = False) -> float:
    """[s] to expect for compiling ``names``; ``ahead``: with the helper process of :mod:`envs.model.compile_ahead`."""
    total = 0.0
    first = _state["steppers"] == 0
    for n in names:
        s = ESTIMATE_S.get(n, 2.0)
        if n.endswith(STEPPERS):
            if not first:
                s = max(s - FIRST_HELPERS_S, 2.0)
            elif ahead:
                s -= AHEAD_SAVES_S
            first = False
        total += s
    return total


def _say(what: str, seconds: float) -> None:
    where = os.environ.get("NUMBA_CACHE_DIR") or "__pycache__"
    line = (
        f"wsp-gym: numba is compiling {what}: once, then cached in {where} for later runs; about "
        f"{seconds:.0f} s on a quiet 2-core machine{_load()}"
    )
    _write(line)


def _write(line: str) -> None:
    tq = sys.modules.get("tqdm")
    bars = getattr(getattr(tq, "tqdm", None), "_instances", None) if tq is not None else None
    if bars:  # a bar is on the terminal: write above it instead of through it
        tq.tqdm.write(line, file=sys.stderr)
    else:
        print(line, file=sys.stderr, flush=True)


def prepare(items: Iterable[tuple[object, Sequence]], what: str | None = None) -> list[str]:
    """Compile the ``(dispatcher, args)`` pairs not yet compiled or cached, after one line on stderr.

    ``args`` are example arguments of the types the caller will pass (only
    their numba types matter; nothing is run).  Returns the names compiled
    now.  Pairs prepared before in this process cost one set look-up.
    """
    todo = []
    for disp, args in items:
        sig = signature(disp, args)
        key = (id(disp), sig)
        if key in _state["prepared"]:
            continue
        todo.append((disp, sig, key))
    if not todo:
        return []
    cold = [(d, s, k) for d, s, k in todo if is_cached(d, s) is not True]
    names = [_name(d) for d, _, _ in cold]
    # a stepper to compile: a helper process compiles part of its helpers meanwhile (envs.model.compile_ahead)
    helper = compile_ahead.start() if any(n.endswith(STEPPERS) for n in names) else None
    if cold and enabled():
        short = ", ".join(n.rsplit(".", 1)[1] for n in names)
        label = f"{what} ({short})" if what else short
        _say(label, _estimate(names, ahead=helper is not None))
    steppers = [t for t in todo if _name(t[0]).endswith(STEPPERS)]
    with _lock:
        _state["quiet"] += 1
    try:
        for t in [t for t in todo if t not in steppers]:
            _compile(*t)
        if helper is not None:  # the steppers last, once the helper process has cached its part
            compile_ahead.compile_own()
            compile_ahead.wait(helper)
        for t in steppers:
            _compile(*t)
    finally:
        compile_ahead.stop(helper)
        with _lock:
            _state["quiet"] -= 1
    return names


def _compile(disp, sig: tuple, key: tuple) -> None:
    disp.compile(sig)  # loads the cache entry where there is one
    _state["prepared"].add(key)
    if _name(disp).endswith(STEPPERS):
        _state["steppers"] += 1


class _Listener(event.Listener):
    """Announce the outermost compile of the project's own code that :func:`prepare` did not."""

    def on_start(self, ev):
        with _lock:
            _state["depth"] += 1
            outer = _state["depth"] == 1 and _state["quiet"] == 0
        if not outer or not enabled():
            return
        disp = ev.data.get("dispatcher") if isinstance(ev.data, dict) else None
        py = getattr(disp, "py_func", None)
        if py is None or not str(py.__module__).startswith(OWN_PACKAGES):
            return
        _say(_name(disp).split(".", 1)[1], ESTIMATE_S.get(_name(disp), 2.0))

    def on_end(self, ev):
        with _lock:
            _state["depth"] -= 1


_listener = _Listener()
event.register("numba:compile", _listener)
