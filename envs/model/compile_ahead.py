"""A cold compile on both cores: a helper process compiles part of the kernel's helpers into the cache meanwhile.

Numba compiles on one core: a cold single env spent about 18 s on one core
of two while the other idled.  Most of that time goes to the kernel's passes
(:func:`envs.model.kernel._axles`, ``_vehicles``, ...) and the env's helpers,
which numba compiles one by one, each as a function of its own, before it
inlines them into the stepper that calls them.  Numba looks for every one of
them in its on-disk cache before it compiles it, so another process can
compile some of them meanwhile: when this process reaches them they are
loaded (a few milliseconds each) instead of compiled.

:func:`start` launches ``python -m envs.model.compile_ahead`` on the helpers
of :data:`HELPER_SHARE` with the signatures of :data:`SIGNATURES`.  The
process that launched it compiles what its caller asked for except the
steppers, then the helpers of the other share (:func:`compile_own`), waits
for the helper process (:func:`wait`) and compiles the steppers last, which
then find most of their helpers in the cache.  The machine code is the same
as compiled in one process: a cache entry holds the helper's optimised LLVM
module, which the stepper links and inlines as it would its own.

Nothing depends on the helper process: if it cannot start, fails or is slow,
this process compiles whatever is not in the cache yet.  It starts only when
two cores are free to this process, something of :data:`HELPER_SHARE` is not
cached and ``WSP_COMPILE_AHEAD`` is not ``0``.

:data:`SIGNATURES` must be those numba infers for the helpers in the
steppers; ``tests/envs/model/test_compile_ahead.py`` checks them against the
dispatchers after the steppers compiled, and :func:`recorded` writes the
table anew after a change.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import time
from pathlib import Path

from numba.core import types

from envs.model.jit_cache import is_cached

#: the env variable that turns the helper process off (``0``)
ENV = "WSP_COMPILE_AHEAD"
WAIT_S = 300.0  # [s] the longest this process waits for the helper process before it goes on alone

# A signature is written as its argument types, space separated: i8 int64, u8 uint64, f8 float64, b1 bool,
# "f8[2]" a C-contiguous 2-d float64 array (f4 float32, i8 int64, b1 bool), "f8*11" a tuple of 11 float64.
_SCALARS = {"i8": types.int64, "u8": types.uint64, "f8": types.float64, "f4": types.float32, "b1": types.boolean}
_NAMES = {v: k for k, v in _SCALARS.items()}

KERNEL = "envs.model.kernel"
#: (function of :mod:`envs.model.kernel`, signature) of every helper the steppers call, in the order the two
#: processes compile them (a helper's compile reaches the helpers it calls first); written by :func:`recorded`
# fmt: off
SIGNATURES = (
    ("_poly10", "f8 f8*11"),
    ("exp_neg", "f8"),
    ("atan_small", "f8"),
    ("atan_reduce_ratio", "f8 f8"),
    ("polach", "f8 f8 f8 f8 f8 f8"),
    ("cleaned_mu", "f8 f8 f8 f8 f8"),
    ("clamp_force", "f8 f8 f8 f8 f8 f8 f8"),
    ("pad_mu", "f8 f8 f8 f8 f8 f8 f8"),
    ("_axles", "i8 f8 f8[1]"),
    ("axle_loads", "f8 f8 f8 f8 f8 f8 f8 f8 f8 f8 f8 f8 f8"),
    ("_vehicles", "i8 i8 f8 f8[1] f8[1] b1 b1 b1"),
    ("orifice_psi", "f8 f8 f8"),
    ("_next_entry", "i8 i8 i8 f8[1] f8[1]"),
    ("_broadcast", "i8 i8 f8[1] f8[1] b1"),
    ("_load_block", "i8 i8 f8[2] f8[3] f8[2] f8[3] i8[2] f8[1] f8[1]"),
    ("_mix64", "u8"),
    ("gauss_pair", "i8 i8 i8"),
    ("_sensor_noise", "i8 i8 i8 i8 b1 f8[1] f8[1]"),
    ("_sample_sensors", "i8 i8 i8 i8 f8 f8[3] b1 f8[1] f8[1] f8[1] i8"),
    ("_enter_cells", "i8 i8 i8 f8 f8[2] f8[3] f8[3] f8[2] f8[2] f8[2] f8[2] f8[1] f8[1]"),
    ("valve_state", "f8 f8"),
    ("_valves", "i8 i8 f8[1] f8[1]"),
    ("_lag", "i8 f8 f8[1]"),
    ("_edges", "i8 f8 f8 f8[1]"),
    ("pattern_len", "f8"),
    ("_advance_slots", "i8 i8 f8[1]"),
    ("_check_end", "i8 i8 f8 f8[2] f8[1]"),
    ("_store_block", "i8 i8 i8 f8[2] f8[3] f8[2] f8[3] f8[1] f8[1]"),
    ("cos_poly", "f8"),
    ("mu_profile", "f8 f8[2] f8[3] f8[3] i8"),
    ("_fill_cells", "i8 i8 i8 i8 f8[2] f8[3] f8[3] f8[2] f8[2] f8[2] f8[2] f8[1] f8[1]"),
    ("_first_bad_level", "i8[2]"),
    ("_reset_vehicle", "i8 f8[2] f8[3] f8[3] f8[3] f8[2] f8[3] f8[2] f8[2] f8[2] f8[2] f8[2] f8[3]"),
    ("nn", "i8"),
)
# fmt: on
#: the helpers the helper process compiles: the largest passes of the cycle with the helpers only they call,
#: about three quarters of the helpers' compile time (docs/model.md, "Compile time"), so that it ends about
#: when this process has compiled the rest and its caller's other functions
HELPER_SHARE = frozenset(
    (
        "_poly10",
        "exp_neg",
        "atan_small",
        "atan_reduce_ratio",
        "polach",
        "cleaned_mu",
        "clamp_force",
        "pad_mu",
        "_axles",
        "axle_loads",
        "_vehicles",
        "orifice_psi",
        "_next_entry",
        "_broadcast",
        "_load_block",
        "_mix64",
        "gauss_pair",
        "_sensor_noise",
        "_sample_sensors",
    )
)  # fmt: skip


def parse(spec: str) -> tuple:
    """The numba argument types of a signature written as in :data:`SIGNATURES`."""
    out = []
    for tok in spec.split():
        if "*" in tok:
            name, n = tok.split("*")
            out.append(types.UniTuple(_SCALARS[name], int(n)))
        elif "[" in tok:
            name, nd = tok[:-1].split("[")
            out.append(types.Array(_SCALARS[name], int(nd), "C"))
        else:
            out.append(_SCALARS[tok])
    return tuple(out)


def spec(sig: tuple) -> str | None:
    """A signature written as in :data:`SIGNATURES`; ``None`` where a type has no spelling there."""
    out = []
    for t in sig:
        if isinstance(t, types.Array) and t.layout == "C" and t.mutable and t.aligned and t.dtype in _NAMES:
            out.append(f"{_NAMES[t.dtype]}[{t.ndim}]")
        elif isinstance(t, types.UniTuple) and t.dtype in _NAMES:
            out.append(f"{_NAMES[t.dtype]}*{t.count}")
        elif t in _NAMES:
            out.append(_NAMES[t])
        else:
            return None
    return " ".join(out)


def entries(share: str) -> list[tuple]:
    """``(dispatcher, argument types)`` of ``share``: ``"helper"`` (:data:`HELPER_SHARE`) or ``"own"`` (the rest)."""
    kernel = importlib.import_module(KERNEL)
    return [(getattr(kernel, f), parse(s)) for f, s in SIGNATURES if (f in HELPER_SHARE) == (share == "helper")]


def _cached(disp, sig) -> bool:
    return is_cached(disp, sig) is True


def _free_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def start() -> subprocess.Popen | None:
    """Launch the helper process on :data:`HELPER_SHARE` where it would help; ``None`` where it would not."""
    if os.environ.get(ENV, "1") in ("0", "off", "no") or _free_cores() < 2:
        return None
    if all(_cached(d, s) for d, s in entries("helper")):
        return None
    root = str(Path(__file__).resolve().parents[2])  # the folder holding envs/: the same package in the helper
    env = dict(os.environ, WSP_COMPILE_NOTICE="0", **{ENV: "0"})
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "envs.model.compile_ahead"],
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    except (OSError, ValueError):  # no interpreter to start (an embedded Python): compile alone
        return None


def compile_own() -> None:
    """Compile (or load) the helpers outside :data:`HELPER_SHARE`, as the steppers will call them."""
    for disp, sig in entries("own"):
        disp.compile(sig)


def wait(proc: subprocess.Popen | None, timeout_s: float = WAIT_S) -> None:
    """Wait for the helper process to end (stopping it after ``timeout_s``); what it cached is then found."""
    if proc is None:
        return
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        stop(proc)


def stop(proc: subprocess.Popen | None) -> None:
    """End the helper process if it still runs (what it has not cached this process compiles itself)."""
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait()


def recorded() -> tuple:
    """:data:`SIGNATURES` as the kernel's dispatchers hold them now (after the steppers compiled), in its order.

    The helpers are the kernel's functions that LLVM inlines (``forceinline``) and those the table names; a
    helper it does not name yet comes last.  A signature :func:`spec` cannot write is left out (the helper
    process could not compile it).
    """
    from numba.core.registry import CPUDispatcher

    kernel = importlib.import_module(KERNEL)
    known = [f for f, _ in SIGNATURES]
    out = set()
    for name, disp in vars(kernel).items():
        if not isinstance(disp, CPUDispatcher) or disp.py_func.__module__ != KERNEL:
            continue
        if not disp.targetoptions.get("forceinline", False) and name not in known:
            continue
        for sig in disp.signatures:
            if spec(sig) is not None:
                out.add((name, spec(sig)))
    rank = {f: i for i, f in enumerate(known)}
    return tuple(sorted(out, key=lambda e: (rank.get(e[0], len(rank)), e)))


def main() -> int:
    """The helper process: compile :data:`HELPER_SHARE` into the cache, in the table's order."""
    t0 = time.perf_counter()
    for disp, sig in entries("helper"):
        disp.compile(sig)
    print(f"compile_ahead: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
