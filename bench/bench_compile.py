"""Cold start: what numba compiles from an empty cache, how long it takes, and what a second process pays.

``python bench/bench_compile.py`` runs fresh interpreters on empty cache
directories (``NUMBA_CACHE_DIR``; the working tree's ``__pycache__`` is never
touched) and prints, each next to the compile of a fixed reference function
timed in the same interpreter (so that a busy machine reads as a ratio):

1. the single env: ``import envs`` to the end of the first
   ``gym.make("wsp/Coach-v0")`` ``env.step()`` (target 15 s on this 2-core
   machine), then the same in a second interpreter (the cache reused), then
   again from an empty cache without the helper process that compiles part
   of the kernel on the other core (:mod:`envs.model.compile_ahead`; its CPU
   time is not in the figure's CPU time);
2. the kernel's two compiled steppers and its reset, one after the other in
   one interpreter (the first pays for the helpers they share), with the
   LLVM part of each compile, then the env's own functions;
3. with ``--evaluate``: the README's main command (``python evaluate.py``)
   from an empty cache and again from the filled one; the difference is its
   compile share (target 30 s).

The load average is printed with every figure: compile times measured on a
busy machine are longer, the ratios to the reference much less so.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# A fixed reference for the machine's compile speed: Polach's law with libm and a small integration loop
# (about the size of one of the kernel's passes), defined here so that no change to the package moves it.
REFERENCE = r"""
import math, time
from numba import njit

def reference_compile_s():
    @njit(error_model="numpy", fastmath={"contract"})
    def ref(w, v, mu, Q, n):
        acc = 0.0
        for i in range(n):
            s = w / max(v, 0.1)
            kA = min(max(2.8 * mu - 0.54, 0.30), 1.00)
            kS = min(max(1.2 * mu - 0.26, 0.10), 0.40)
            B = min(max(1.6 * mu - 0.28, 0.20), 0.60)
            f = mu * (0.6 * math.exp(-B * abs(w)) + 0.4)
            eps = 8e8 * abs(s) / (Q * f)
            ke = kA * eps
            g = ke / (1.0 + ke * ke) + math.atan(kS * eps)
            acc += (2.0 / math.pi) * f * g
            w = 0.5 * w + 0.001 * acc
        return acc
    t0 = time.perf_counter()
    ref(0.1, 30.0, 0.1, 8e4, 10)
    return time.perf_counter() - t0
"""

SINGLE_ENV = (
    REFERENCE
    + r"""
import json, os, sys
import numpy as np
ref = reference_compile_s()
t0 = time.perf_counter(); c0 = time.process_time()
import envs
import gymnasium as gym
env = gym.make("wsp/Coach-v0")
env.reset(seed=0)
env.step(np.full(4, 6))
print(json.dumps({"ref_s": ref, "first_step_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                  "load": os.getloadavg()[0]}))
"""
)

STEPPERS = (
    REFERENCE
    + r"""
import json, os
import numpy as np
ref = reference_compile_s()
from envs.model import kernel
from envs.model.plant import Plant, RunSpec
out = {"ref_s": ref, "load0": os.getloadavg()[0], "stages": []}
for n in (1, 8):  # the block-of-one stepper, then the blocks stepper (serial and threaded batches alike)
    plant = Plant.build([RunSpec(v0_kmh=120, condition="low")] * n, prepare=False)
    for disp, args in plant.kernel_calls():
        if disp.overloads:  # the reset, compiled with the first stepper
            continue
        t0 = time.perf_counter(); c0 = time.process_time()
        disp.compile(tuple(disp.typeof_pyval(a) for a in args))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        llvm = sum(c.metadata.get("timers", {}).get("llvm_lock", 0.0) for c in disp.overloads.values())
        out["stages"].append({"name": disp.py_func.__name__, "wall_s": wall, "cpu_s": cpu, "llvm_s": llvm})
from envs.rl.episodes import EpisodeBatch
t0 = time.perf_counter(); c0 = time.process_time()
EpisodeBatch(1)  # prepares the env's own functions (the kernel's are loaded by now)
out["stages"].append({"name": "env functions", "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                      "llvm_s": float("nan")})
out["load1"] = os.getloadavg()[0]
print(json.dumps(out))
"""
)


def _py(code: str, cache: str, **extra) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache, "WSP_COMPILE_NOTICE": "0", **extra}
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def _cmd(args: list[str], cache: str) -> float:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache, "WSP_COMPILE_NOTICE": "0"}
    t0 = time.perf_counter()
    subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    """Run the cold-start measurements and print their figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--evaluate", action="store_true", help="also time the README's main command cold and warm")
    a = ap.parse_args(argv)
    print(f"cores: {os.cpu_count()}, load average at start: {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as cache:
        cold = _py(SINGLE_ENV, cache)
        warm = _py(SINGLE_ENV, cache)
    print(
        f"single env, empty cache: import envs -> first env.step() {cold['first_step_s']:.1f} s wall, "
        f"{cold['cpu_s']:.1f} s CPU (target <= 15 s) = {cold['first_step_s'] / cold['ref_s']:.0f}x the reference "
        f"compile of the same interpreter ({cold['ref_s']:.2f} s); load {cold['load']:.2f}"
    )
    print(f"single env, second interpreter (cache reused): {warm['first_step_s']:.2f} s; load {warm['load']:.2f}")
    with tempfile.TemporaryDirectory() as cache:
        alone = _py(SINGLE_ENV, cache, WSP_COMPILE_AHEAD="0")
    print(
        f"single env, empty cache, without the helper process (WSP_COMPILE_AHEAD=0): {alone['first_step_s']:.1f} s "
        f"wall = {alone['first_step_s'] / alone['ref_s']:.0f}x the reference ({alone['ref_s']:.2f} s); with it "
        f"{cold['first_step_s'] / alone['first_step_s']:.2f}x this time; load {alone['load']:.2f}"
    )
    with tempfile.TemporaryDirectory() as cache:
        st = _py(STEPPERS, cache)
    print(
        f"kernel from an empty cache, one interpreter, in this order (reference compile {st['ref_s']:.2f} s; "
        f"load {st['load0']:.2f} -> {st['load1']:.2f}):"
    )
    for s in st["stages"]:
        print(
            f"  {s['name']:<22} {s['wall_s']:6.1f} s wall, {s['cpu_s']:6.1f} s CPU, of it LLVM {s['llvm_s']:5.1f} s "
            f"({s['wall_s'] / st['ref_s']:5.1f}x the reference)"
        )
    if a.evaluate:
        with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
            args = ["evaluate.py", "--no-figures", "--quiet", "--out", out]
            t_cold = _cmd(args, cache)
            t_warm = _cmd(args, cache)
        print(
            f"python evaluate.py --no-figures: empty cache {t_cold:.1f} s, cache reused {t_warm:.1f} s: compile "
            f"share {t_cold - t_warm:.1f} s (target <= 30 s); load {os.getloadavg()[0]:.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
