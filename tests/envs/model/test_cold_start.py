"""Cold start: a compile is announced on stderr before it starts, once; a second process reuses the cache.

The end-to-end test runs fresh interpreters on an empty ``NUMBA_CACHE_DIR``
(so it pays one compile of the single env's step and one of the plant's
one-vehicle stepper); the others check the two parts of
:mod:`envs.model.compile_notice` on small functions of their own.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from numba import njit

from envs.model import compile_ahead, compile_notice

ROOT = Path(__file__).resolve().parents[3]
NOTICE = "numba is compiling"

# One episode prefix of the single env, digested: what a user's first script does.
SCRIPT = r"""
import hashlib, sys
import numpy as np
import gymnasium as gym
from numba.core import event
compiled = []  # the functions this process compiles (not those it loads from the cache)
class Compiled(event.Listener):
    def on_start(self, ev): compiled.append(ev.data["dispatcher"].py_func.__name__)
    def on_end(self, ev): pass
event.register("numba:compile", Compiled())
import envs
env = gym.make("wsp/Coach-v0", conditions="low")
print("made", file=sys.stderr, flush=True)
obs, info = env.reset(seed=5)
h = hashlib.sha256(obs.tobytes())
rng = np.random.default_rng(0)
for _ in range(40):
    obs, r, term, trunc, info = env.step(rng.integers(2, 7, size=4))
    h.update(obs.tobytes()); h.update(np.float64(r).tobytes()); h.update(info["pressure"].tobytes())
print(h.hexdigest())
print("compiled here:", *compiled, file=sys.stderr)
"""


def _run(args, cache: Path, **env):
    e = {**os.environ, "NUMBA_CACHE_DIR": str(cache), **env}
    e.pop("WSP_COMPILE_NOTICE", None)
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=e, capture_output=True, text=True, timeout=1200)


def test_fresh_interpreter_announces_the_compile_then_a_second_one_reuses_the_cache(tmp_path):
    cache = tmp_path / "numba"
    first = _run(["-c", SCRIPT], cache)
    assert first.returncode == 0, first.stderr
    lines = first.stderr.splitlines()
    notes = [i for i, s in enumerate(lines) if NOTICE in s]
    assert len(notes) == 1, first.stderr  # one line, not one per function
    note = lines[notes[0]]
    assert "env_step_one" in note and "once" in note and " s " in note, note  # the env's step holds the cycle
    assert notes[0] < lines.index("made"), first.stderr  # announced and done inside gym.make, before any step
    assert any(cache.rglob("*.nbi")), "nothing was cached"
    here = set(lines[-1].split()[2:])
    assert "env_step_one" in here and "reset_vehicles" in here, lines[-1]
    if compile_ahead._free_cores() >= 2:  # the helper process compiled its share, which this one then loaded
        assert not here & {"_axles", "_vehicles", "_load_block", "_sensor_noise"}, lines[-1]

    second = _run(["-c", SCRIPT], cache)
    assert second.returncode == 0, second.stderr
    assert NOTICE not in second.stderr, second.stderr
    assert second.stdout == first.stdout  # same numbers from the cached code

    # another entry point announces its own kernel variant (the plant's one-vehicle stepper), and finds it the
    # next time
    args = ["-m", "envs.runs.simulate", "--v0", "80", "--condition", "low", "--json"]
    sim = _run(args, cache)
    assert sim.returncode == 0, sim.stderr
    assert sim.stderr.count(NOTICE) == 1 and "step_cycle_one" in sim.stderr, sim.stderr
    again = _run(args, cache)
    assert again.returncode == 0 and NOTICE not in again.stderr, again.stderr
    assert again.stdout == sim.stdout


def test_prepare_announces_only_what_is_not_compiled_and_once(capsys):
    @njit  # no cache: cold in every process
    def twice(x):
        return 2.0 * x

    names = compile_notice.prepare([(twice, (1.0,))], what="a test function")
    err = capsys.readouterr().err
    assert names and names[0].endswith("twice"), names
    assert err.count(NOTICE) == 1 and "a test function (twice)" in err, err
    assert twice.signatures, "prepare did not compile"
    assert compile_notice.prepare([(twice, (3.0,))]) == []  # same types: nothing to do, nothing said
    assert capsys.readouterr().err == ""
    compile_notice.prepare([(twice, (np.arange(3.0),))])  # new argument types compile again, announced
    assert capsys.readouterr().err.count(NOTICE) == 1


def test_cache_check_tells_a_cached_kernel_from_a_missing_one(tmp_path):
    from envs.model import kernel
    from envs.model.plant import Plant, RunSpec

    plant = Plant.build([RunSpec(v0_kmh=50, condition="dry")])  # compiles or loads step_cycle_one
    (disp, args), _ = plant.kernel_calls()
    sig = tuple(disp.typeof_pyval(a) for a in args)
    assert disp is kernel.step_cycle_one and compile_notice.is_cached(disp, sig) is True
    other = tuple(disp.typeof_pyval(a) for a in (*args[:-1], 1.5))  # a signature never compiled
    assert compile_notice.is_cached(disp, other) is False


def test_listener_announces_an_unprepared_compile_of_the_projects_code(capsys, monkeypatch):
    def thrice(x):
        return 3.0 * x

    thrice.__module__ = "envs._test_only"  # as if it were one of the package's functions
    f = njit(thrice)
    f(1.0)
    err = capsys.readouterr().err
    assert err.count(NOTICE) == 1 and "thrice" in err, err

    monkeypatch.setenv("WSP_COMPILE_NOTICE", "0")
    f(np.arange(2.0))  # compiles, silently when asked
    assert capsys.readouterr().err == ""

    def own(x):  # a user's function outside the package: not ours to announce
        return x + 1.0

    monkeypatch.delenv("WSP_COMPILE_NOTICE")
    njit(own)(1.0)
    assert capsys.readouterr().err == ""


# A jitted function in the copy that reads a constant of another module at compile time, as the kernel reads
# envs/model/layout.py and envs/model/params.py; numba alone would stamp its cache with envs/_probe.py only.
PROBE = """
from numba import njit

from envs.model import jit_cache  # noqa: F401
from envs.model.params import KMH


@njit(cache=True)
def kmh():
    return KMH
"""
PROBE_SCRIPT = (
    "from envs._probe import kmh; import envs.model.kernel as k; print(repr(kmh())); "
    "print(type(k.step_cycle_one._cache._impl.locator).__name__)"
)


def test_editing_a_constant_another_module_reads_recompiles_the_cached_function(tmp_path):
    """Edit ``KMH`` in a copy of ``envs/model/params.py``: the cached probe (in another file) sees the new value."""
    import shutil

    pkg = tmp_path / "pkg"
    for name in ("envs", "baselines"):
        shutil.copytree(ROOT / name, pkg / name, ignore=shutil.ignore_patterns("__pycache__"))
    (pkg / "envs" / "_probe.py").write_text(PROBE)
    cache = tmp_path / "numba"

    def probe():
        e = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(pkg), "WSP_COMPILE_NOTICE": "0"}
        r = subprocess.run(
            [sys.executable, "-c", PROBE_SCRIPT], cwd=pkg, env=e, capture_output=True, text=True, timeout=600
        )
        assert r.returncode == 0, r.stderr
        value, locator = r.stdout.split()
        return float(value), locator

    value, locator = probe()
    assert value == 1.0 / 3.6 and locator == "ProjectUserLocator"
    assert any(cache.rglob("_probe*.nbi")), "the probe was not cached"
    params = pkg / "envs" / "model" / "params.py"
    src = params.read_text()
    assert src.count("KMH = 1.0 / 3.6") == 1
    params.write_text(src.replace("KMH = 1.0 / 3.6", "KMH = 1.0 / 3.5"))
    assert probe()[0] == 1.0 / 3.5  # numba's own stamp (envs/_probe.py unchanged) would load 1/3.6
    params.write_text(src)
    assert probe()[0] == 1.0 / 3.6
