"""Soak test of the native vector env: many env-steps, random everything, no NaN, flat memory.

    python bench/soak.py [--steps 10000000] [--num-envs 1024] [--seed 0] [--reset-every 5000] [--json]

Runs :class:`envs.rl.vector_env.CoachVectorEnv` for ``--steps`` env-steps (one
env-step is one sub-env advanced one ECU cycle) with uniformly random level
indices, the env's random run conditions (dry and contaminated rails,
patches, sudden changes, noise, gradients, drag tests, both brake modes) and
every effect beyond the nominal model switched on per episode with
probability 1/2 and drawn parameters (domain randomisation), finished
episodes reset by the env (``next_step`` autoreset, the 3000-step time
limit), and every ``--reset-every`` steps a full reset with a new seed.

It checks every observation and reward, and every 100 steps the privileged
``info`` arrays, for NaN and inf, and samples the process's resident memory
(``/proc/self/statm``). After a warm-up (the first 10 % of the steps, where
numba compiles and the arrays reach their size) the resident memory must not
grow by 1 % or more. It prints the figures (``--json``: one JSON object) and
exits with status 0 when both hold, 1 when not. Not part of CI (10^7
env-steps take minutes); ``tests/envs/rl/test_soak.py`` runs a short version.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

GROWTH_LIMIT_PCT = 1.0  # [%] resident memory growth allowed after the warm-up
WARMUP_FRAC = 0.1  # [-] share of the steps before memory is measured against
INFO_EVERY = 100  # steps between checks of the info arrays
INFO_KEYS = ("v", "x", "slide", "psi", "mu", "pressure", "wheel_speed")


def rss_bytes() -> int:
    """Resident memory of this process [bytes] (Linux ``/proc/self/statm``; the peak elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def first_non_finite(arrays: dict) -> str | None:
    """The name and index of the first NaN or inf among ``arrays`` (name -> array), or ``None``.

    >>> first_non_finite({"obs": np.zeros((2, 3)), "reward": np.array([0.0, np.inf])})
    'reward[1] = inf'
    >>> first_non_finite({"obs": np.ones(3)}) is None
    True
    """
    for name, a in arrays.items():
        a = np.asarray(a, dtype=float)
        bad = ~np.isfinite(a)
        if bad.any():
            j = np.unravel_index(int(np.flatnonzero(bad.reshape(-1))[0]), a.shape)
            return f"{name}[{', '.join(str(int(i)) for i in j)}] = {a[j]}"
    return None


def soak_conditions() -> dict:
    """The env's default random conditions with every non-nominal effect drawn per episode (p = 1/2)."""
    from envs.model.effects import EFFECTS, NOMINAL

    return {"mode": "random", "effects": [e for e in EFFECTS if e not in NOMINAL], "p_effect": 0.5}


def soak(steps: int, num_envs: int = 1024, seed: int = 0, reset_every: int = 5000, samples: int = 50, log=None) -> dict:
    """Run the soak for about ``steps`` env-steps; return its figures (see the module doc)."""
    from envs.rl.vector_env import CoachVectorEnv

    env = CoachVectorEnv(num_envs=num_envs, conditions=soak_conditions())
    rng = np.random.default_rng(seed)
    n_steps = max(1, int(np.ceil(steps / num_envs)))  # vector steps
    warm = max(1, int(WARMUP_FRAC * n_steps))
    sample_every = max(1, (n_steps - warm) // max(1, samples))
    obs, info = env.reset(seed=seed)
    fault = first_non_finite({"obs": obs})
    episodes = 0
    rss_warm, rss = None, []
    t0 = time.perf_counter()
    k = 0
    for k in range(1, n_steps + 1):
        actions = rng.integers(0, 7, size=(num_envs, env.n_axles))
        obs, reward, term, trunc, info = env.step(actions)
        episodes += int(term.sum() + trunc.sum())
        fault = fault or first_non_finite({"obs": obs, "reward": reward})
        if k % INFO_EVERY == 0 and fault is None:
            fault = first_non_finite({f"info[{key!r}]": info[key] for key in INFO_KEYS})
        if reset_every and k % reset_every == 0:
            obs, info = env.reset(seed=seed + k)
            episodes += num_envs
        if fault is not None:
            break
        if k == warm:
            rss_warm = rss_bytes()
        elif k > warm and (k - warm) % sample_every == 0:
            rss.append(rss_bytes())
            if log:
                log(
                    f"{k * num_envs:>12,} env-steps, {rss[-1] / 2**20:8.1f} MiB resident, "
                    f"{k * num_envs / (time.perf_counter() - t0) / 1e6:.3f} M env-steps/s"
                )
    wall = time.perf_counter() - t0
    if rss_warm is None:
        rss_warm = rss_bytes()
    rss_end = rss[-1] if rss else rss_bytes()
    growth = max([0.0] + [(r - rss_warm) / rss_warm * 100.0 for r in rss])
    return {
        "env_steps": k * num_envs,
        "num_envs": num_envs,
        "vector_steps": k,
        "episodes_ended_or_reset": episodes,
        "seed": seed,
        "wall_s": round(wall, 2),
        "env_steps_per_s": round(k * num_envs / wall),
        "non_finite": fault,
        "rss_after_warmup_mib": round(rss_warm / 2**20, 2),
        "rss_end_mib": round(rss_end / 2**20, 2),
        "rss_growth_max_pct": round(growth, 3),
        "rss_samples": len(rss),
        "ok": fault is None and growth < GROWTH_LIMIT_PCT,
    }


def main(argv=None) -> int:
    """Command line (module doc)."""
    ap = argparse.ArgumentParser(prog="python bench/soak.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=float, default=1e7, help="env-steps in all (default 1e7)")
    ap.add_argument("--num-envs", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reset-every", type=int, default=5000, help="vector steps between full resets (0: never)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the progress")
    a = ap.parse_args(argv)
    if a.steps < 1 or a.num_envs < 1 or a.reset_every < 0:
        print("error: --steps and --num-envs must be positive, --reset-every >= 0", file=sys.stderr)
        return 2
    res = soak(int(a.steps), a.num_envs, a.seed, a.reset_every, log=None if a.json else print)
    if a.json:
        print(json.dumps(res))
    else:
        print(
            f"soak: {res['env_steps']:,} env-steps in {res['wall_s']} s ({res['env_steps_per_s']:,}/s), "
            f"{res['episodes_ended_or_reset']:,} episodes ended or reset; non-finite: {res['non_finite']}; "
            f"resident {res['rss_after_warmup_mib']} -> {res['rss_end_mib']} MiB after warm-up "
            f"(largest growth {res['rss_growth_max_pct']} %, limit {GROWTH_LIMIT_PCT} %): "
            f"{'OK' if res['ok'] else 'FAILED'}"
        )
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
