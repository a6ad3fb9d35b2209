"""Benchmark the env layers: single-env step against CartPole, the native vector env, SB3 PPO fps.

``python bench/bench_env.py`` prints, in one run (about a minute on 2 cores):

1. ``gym.make("wsp/Coach-v0")`` step time against ``gym.make("CartPole-v1")``
   (both with their registered wrappers, random actions drawn beforehand,
   resets included), with the bare kernel step of one vehicle and the bare
   physics of ``bench/bare_physics.py`` for one vehicle for reference;
2. the native vector env (observations and rewards) at ``N = 4096`` in
   env-steps/s, next to the bare kernel and the bare physics at the same ``N``;
3. SB3 PPO fps through the adapter at 8 and 64 envs next to PPO on
   CartPole-v1 in a DummyVecEnv of 8 envs.

``--quick`` shortens every measurement (for a smoke test); ``--skip-ppo``
leaves part 3 out.  Timings are the best of a few repetitions.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import bare_physics  # noqa: E402  (bench/ is the script's directory)


def _best(fn, reps: int) -> float:
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def single_env(n_steps: int, reps: int) -> dict:
    """Microseconds per step of the coach env, CartPole and the bare one-vehicle kernel."""
    import gymnasium as gym

    import envs  # noqa: F401
    from envs.layout import SV_DONE

    out = {}
    for name in ("wsp/Coach-v0", "CartPole-v1"):
        env = gym.make(name)
        rng = np.random.default_rng(0)
        acts = [env.action_space.sample() for _ in range(256)] if name == "CartPole-v1" else \
            list(rng.integers(3, 7, size=(256, 4)))
        env.reset(seed=0)
        env.step(acts[0])

        def run(env=env, acts=acts):
            for i in range(n_steps):
                _, _, term, trunc, _ = env.step(acts[i & 255])
                if term or trunc:
                    env.reset()

        out[name] = _best(run, reps) / n_steps * 1e6
    env = gym.make("wsp/Coach-v0").unwrapped
    env.reset(seed=0)
    c, p = env.core, env.core.plant
    step = c.kernel_step

    def bare():
        for _ in range(n_steps):
            if p.SV[0, SV_DONE] > 0:
                env.reset()
            step(p.P, p.AX, p.SEG, p.FOU, p.SV, p.SA, p.RE, p.RT, p.RC, p.RM, c.levels, p.OV, p.OA, p.TR, p.trace)

    out["kernel (1 vehicle)"] = _best(bare, reps) / n_steps * 1e6
    out["bare physics (1 vehicle)"] = 1e6 / bare_physics.rate(1, max(n_steps // 10, 20))
    return out


def vector_env(n: int, n_steps: int, reps: int) -> dict:
    """Env-steps per second of the native vector env and of the bare kernel at ``n`` vehicles."""
    from envs.vector_env import CoachVectorEnv

    vec = CoachVectorEnv(num_envs=n)
    vec.reset(seed=0)
    acts = np.random.default_rng(0).integers(3, 7, size=(4, n, vec.n_axles))
    vec.step(acts[0])

    def run():
        for i in range(n_steps):
            vec.step(acts[i & 3])

    t_env = _best(run, reps)
    c, p = vec.core, vec.core.plant

    def bare():
        for _ in range(n_steps):
            c.kernel_step(p.P, p.AX, p.SEG, p.FOU, p.SV, p.SA, p.RE, p.RT, p.RC, p.RM, c.levels, p.OV, p.OA, p.TR,
                          p.trace)

    vec.reset(seed=0)
    t_k = _best(bare, reps)
    return {"vector env": n * n_steps / t_env, "bare kernel": n * n_steps / t_k,
            "bare physics": bare_physics.rate(n, n_steps)}


def ppo_fps(timesteps: int) -> dict:
    """SB3 PPO frames per second (collection and training) through the adapter and on CartPole."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from envs.sb3_vec import Sb3VecEnv

    torch.set_num_threads(1)  # small MLPs; on 2 busy cores more threads are several times slower
    out = {}

    def fps(venv, n_envs):
        n_steps = max(16, timesteps // n_envs)
        model = PPO("MlpPolicy", venv, n_steps=n_steps, batch_size=min(256, n_steps * n_envs), n_epochs=4,
                    device="cpu", seed=0, verbose=0)
        model.learn(n_steps * n_envs)  # warm-up: compilation, torch init
        t = time.perf_counter()
        model.learn(n_steps * n_envs, reset_num_timesteps=True)
        return n_steps * n_envs / (time.perf_counter() - t)

    for n in (8, 64):
        out[f"wsp/Coach-v0 adapter, {n} envs"] = fps(VecMonitor(Sb3VecEnv(num_envs=n)), n)
    out["CartPole-v1 DummyVecEnv, 8 envs"] = fps(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 8), 8)
    return out


def main(argv=None) -> int:
    """Run the benchmarks and print their figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short measurements (smoke test)")
    ap.add_argument("--skip-ppo", action="store_true")
    ap.add_argument("--n", type=int, default=4096, help="vehicles of the vector-env benchmark")
    a = ap.parse_args(argv)
    import numba

    print(f"cores: {os.cpu_count()}, numba threads: {numba.get_num_threads()}")
    steps, reps = (200, 2) if a.quick else (3000, 5)
    s = single_env(steps, reps)
    coach, cart = s["wsp/Coach-v0"], s["CartPole-v1"]
    print(f"single env step: wsp/Coach-v0 {coach:.1f} us, CartPole-v1 {cart:.1f} us, ratio {coach / cart:.1f}x "
          f"(target <= 1.5x); bare kernel, 1 vehicle: {s['kernel (1 vehicle)']:.1f} us; "
          f"bare physics, 1 vehicle: {s['bare physics (1 vehicle)']:.1f} us")
    n = 64 if a.quick else a.n
    v = vector_env(n, 3 if a.quick else 15, reps)
    print(f"native vector env, N = {n}: {v['vector env'] / 1e6:.3f} M env-steps/s with observations and rewards "
          f"(target >= 0.8 M/s); bare kernel {v['bare kernel'] / 1e6:.3f} M/s; "
          f"bare physics {v['bare physics'] / 1e6:.3f} M/s")
    if not a.skip_ppo:
        for k, val in ppo_fps(512 if a.quick else 8192).items():
            print(f"SB3 PPO fps, {k}: {val:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
