"""The helper process of a cold compile: its table of signatures, when it starts, and that it is waited for.

That the steppers compiled with its help compute the same numbers is checked
by every test that compares a run with a stored reference (on a fresh clone
those compile cold, with the helper process) and by
``tests/envs/model/test_cold_start.py``, which also checks that the helper's
share is not compiled again by the process that started it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from numba.core import types

from envs.model import compile_ahead

ROOT = Path(__file__).resolve().parents[3]

# The steppers of the single env, the vector env and the plant's one-vehicle stepper, stepped once; then the
# helpers' signatures as the dispatchers hold them.
RECORD = r"""
import json
import numpy as np
import gymnasium as gym
import envs
from envs.model import compile_ahead
from envs.model.params import ModelConfig
from envs.model.plant import Plant
from envs.rl.conditions import draw_runs
env = gym.make("wsp/Coach-v0")
env.reset(seed=0)
env.step(np.full(4, 6))
vec = gym.make_vec("wsp/Coach-v0", num_envs=3, vectorization_mode="vector_entry_point")
vec.reset(seed=0)
vec.step(np.full((3, 4), 6))
plant = Plant.build([r for r, _ in draw_runs(1, 1)], ModelConfig())
plant.reset()
plant.step(np.zeros((1, plant.n_axles), dtype=np.int64))
print(json.dumps(compile_ahead.recorded()))
"""


def test_the_table_holds_the_signatures_numba_infers_for_the_steppers_helpers(tmp_path):
    """Every stepper's helpers, exactly, as numba infers them compiling from an empty cache on its own.

    A fresh interpreter: this one's tests call helpers from Python with other types, and a stepper loaded
    from the cache leaves its helpers untouched.  No helper process: it would add the table's signatures.
    """
    e = {**os.environ, "WSP_COMPILE_NOTICE": "0", "NUMBA_CACHE_DIR": str(tmp_path), compile_ahead.ENV: "0"}
    r = subprocess.run([sys.executable, "-c", RECORD], cwd=ROOT, env=e, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    got = tuple(tuple(x) for x in json.loads(r.stdout.splitlines()[-1]))
    assert got == compile_ahead.SIGNATURES, (
        "envs.model.compile_ahead.SIGNATURES is out of date; the steppers now compile:\n"
        + "\n".join(f"    {e!r}," for e in got)
    )


def test_a_signature_is_written_and_read_back_the_same():
    for _, s in compile_ahead.SIGNATURES:
        sig = compile_ahead.parse(s)
        assert compile_ahead.spec(sig) == s
    assert compile_ahead.parse("i8 f8[2] b1 f4[1] u8 f8*3") == (
        types.int64,
        types.Array(types.float64, 2, "C"),
        types.boolean,
        types.Array(types.float32, 1, "C"),
        types.uint64,
        types.UniTuple(types.float64, 3),
    )
    # what the helper process could not compile the same way: no spelling
    assert compile_ahead.spec((types.Array(types.float64, 1, "A"),)) is None
    assert compile_ahead.spec((types.Array(types.float64, 1, "C", readonly=True),)) is None
    assert compile_ahead.spec((types.complex128,)) is None


def test_the_two_shares_split_the_table():
    helper = {d.py_func.__name__ for d, _ in compile_ahead.entries("helper")}
    own = {d.py_func.__name__ for d, _ in compile_ahead.entries("own")}
    assert helper == set(compile_ahead.HELPER_SHARE)
    assert not helper & own and helper | own == {f for f, _ in compile_ahead.SIGNATURES}


def test_no_helper_process_where_it_cannot_help(monkeypatch):
    monkeypatch.setattr(compile_ahead, "_cached", lambda d, s: False)
    monkeypatch.setattr(compile_ahead, "_free_cores", lambda: 1)
    assert compile_ahead.start() is None  # one core: nothing to run it on
    monkeypatch.setattr(compile_ahead, "_free_cores", lambda: 2)
    monkeypatch.setenv(compile_ahead.ENV, "0")
    assert compile_ahead.start() is None  # turned off
    monkeypatch.delenv(compile_ahead.ENV)
    monkeypatch.setattr(compile_ahead, "_cached", lambda d, s: True)
    assert compile_ahead.start() is None  # its share is cached already
    started = []
    monkeypatch.setattr(compile_ahead, "_cached", lambda d, s: False)
    monkeypatch.setattr(compile_ahead.subprocess, "Popen", lambda cmd, **kw: started.append((cmd, kw)) or "proc")
    assert compile_ahead.start() == "proc"
    ((cmd, kw),) = started
    assert cmd[1:] == ["-m", "envs.model.compile_ahead"]
    assert kw["env"][compile_ahead.ENV] == "0" and kw["env"]["WSP_COMPILE_NOTICE"] == "0"  # no grandchild, silent
    assert kw["env"]["PYTHONPATH"].split(os.pathsep)[0] == str(ROOT)  # the same package as this process's


def test_a_helper_process_that_does_not_end_is_stopped():
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    t0 = time.perf_counter()
    compile_ahead.wait(proc, timeout_s=0.5)
    assert proc.poll() is not None and time.perf_counter() - t0 < 30
    compile_ahead.wait(None)  # no helper process: nothing to wait for
    compile_ahead.stop(proc)  # stopping an ended one is harmless


@pytest.mark.parametrize("share", ["helper", "own"])
def test_every_entry_names_a_kernel_function(share):
    for disp, sig in compile_ahead.entries(share):
        assert disp.py_func.__module__ == compile_ahead.KERNEL
        assert len(sig) == disp.py_func.__code__.co_argcount, disp.py_func.__name__
