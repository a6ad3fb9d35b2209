"""Benchmark the env layers: single-env step against its kernel, the native vector env, SB3 PPO's env share.

``python bench/bench_env.py`` prints, in one run (a few minutes on 2 cores):

1. ``gym.make("wsp/Coach-v0")`` step time against ``gym.make("CartPole-v1")``
   (both with their registered wrappers, random actions drawn beforehand,
   resets included), the unwrapped env's step (also with
   ``privileged_info=False``) and the bare kernel step of one vehicle: the
   env's own overhead over the kernel step (target <= 3 us), and the bare
   physics of ``bench/bare_physics.py`` for one vehicle for reference;
2. the native vector env (observations, rewards and ``info``) at ``N = 4096``
   in env-steps/s as a share of the rate of its own kernel calls, timed
   inside the same steps (target >= 95 %): right after a reset, when no run
   ends, and after ``--warm`` steps (350), when about 13 runs end and restart
   a step, the steady state of a long training run; then the bare physics;
3. SB3 PPO with its default hyperparameters (``PPO("MlpPolicy", env)``: one
   env, 2048 steps per update, 10 epochs of minibatches of 64) on
   ``wsp/Coach-v0`` next to the same PPO on a constant-time stand-in env with
   the same spaces and episode length: the env's share of PPO's wall time
   (target <= 20 %).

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


def _best_interleaved(fns: dict, reps: int) -> dict:
    """The best time of each function over ``reps`` rounds that run every function once, in turn.

    On a VM whose speed drifts within seconds, two figures that are subtracted must be measured
    side by side, not one after the other.
    """
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(reps):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t)
    return best


def single_env(n_steps: int, reps: int) -> dict:
    """Microseconds per step of the coach env, CartPole and the bare one-vehicle kernel.

    Two measures of the env's own overhead over the kernel: vehicles that brake (the env's step and
    the bare kernel's, interleaved; each minus the other), and a vehicle that has stopped, where a
    cycle moves nothing and both steps are the calls and the bookkeeping alone (the overhead without
    the physics' noise on top).
    """
    import gymnasium as gym

    import envs  # noqa: F401
    from envs.model.layout import SV_DONE

    fns = {}
    for name in ("wsp/Coach-v0", "CartPole-v1"):
        env = gym.make(name)
        rng = np.random.default_rng(0)
        acts = (
            [env.action_space.sample() for _ in range(256)]
            if name == "CartPole-v1"
            else list(rng.integers(3, 7, size=(256, 4)))
        )
        env.reset(seed=0)
        env.step(acts[0])

        def run(env=env, acts=acts):
            for i in range(n_steps):
                _, _, term, trunc, _ = env.step(acts[i & 255])
                if term or trunc:
                    env.reset()

        fns[name] = run
    for name, kw in (("unwrapped", {}), ("unwrapped, privileged_info=False", {"privileged_info": False})):
        env = gym.make("wsp/Coach-v0", **kw).unwrapped
        acts = list(np.random.default_rng(0).integers(3, 7, size=(256, 4)))
        env.reset(seed=0)

        def run(env=env, acts=acts):
            for i in range(n_steps):
                _, _, term, _, _ = env.step(acts[i & 255])
                if term:
                    env.reset()

        fns[name] = run
    env = gym.make("wsp/Coach-v0").unwrapped
    env.reset(seed=0)
    c, p = env.core, env.core.plant
    step, args = c.plant._step, c.plant.step_args(c.levels)

    def bare():  # a cycle's cost does not depend on the levels: the env's last ones are kept
        for _ in range(n_steps):
            if p.SV[0, SV_DONE] > 0:
                env.reset()
            step(*args)

    fns["kernel (1 vehicle)"] = bare
    stopped = gym.make("wsp/Coach-v0", conditions="dry").unwrapped
    stopped.reset(seed=0)
    full = np.full(4, 6)
    while not stopped.step(full)[2]:  # brake to a standstill: from then on a cycle moves nothing
        pass
    s_args = stopped.core.plant.step_args(stopped.core.levels)

    def env_stopped():
        for _ in range(n_steps):
            stopped.step(full)

    def kernel_stopped():
        for _ in range(n_steps):
            step(*s_args)

    fns["unwrapped, stopped vehicle"] = env_stopped
    fns["kernel, stopped vehicle"] = kernel_stopped
    out = {k: v / n_steps * 1e6 for k, v in _best_interleaved(fns, reps).items()}
    out["bare physics (1 vehicle)"] = 1e6 / bare_physics.rate(1, max(n_steps // 10, 20))
    return out


def vector_env(n: int, n_steps: int, reps: int, warm: int) -> dict:
    """Env-steps per second of the native vector env at ``n`` vehicles, and of its own kernel calls.

    The kernel's share is timed inside the env's steps (its one kernel call a step, through the
    plant's stepper), so that both figures see the same machine and the same runs: a bare kernel
    timed beside the env would step rows the env restarts, and rows it leaves done, differently.
    Twice: right after a reset (no run ends inside the window), and after ``warm`` steps, when runs
    end and restart at their steady rate (about one in 300 a step with the default ranges).
    Best of ``reps`` rounds of ``n_steps`` steps, by the kernel's share.
    """
    from envs.rl.vector_env import CoachVectorEnv

    vec = CoachVectorEnv(num_envs=n)
    acts = np.random.default_rng(0).integers(3, 7, size=(4, n, vec.n_axles))
    plant = vec.core.plant
    stepper = plant._step
    spent = [0.0]

    def timed(*args):
        t = time.perf_counter()
        bad = stepper(*args)
        spent[0] += time.perf_counter() - t
        return bad

    plant._step = timed
    out = {}
    for phase, steps in (("fresh", 0), ("steady", warm)):
        vec.reset(seed=0)
        vec.step(acts[0])
        for i in range(steps):
            vec.step(acts[i & 3])
        best = None
        for _ in range(reps if phase == "steady" else 1):  # right after a reset: one round, before runs end
            spent[0], restarts = 0.0, 0
            t = time.perf_counter()
            for i in range(n_steps):
                restarts += int(vec._prev_done.sum())
                vec.step(acts[i & 3])
            el = time.perf_counter() - t
            if best is None or spent[0] / el > best[1] / best[0]:
                best = (el, spent[0], restarts / n_steps)
        el, k, r = best
        out[phase] = {"vector env": n * n_steps / el, "bare kernel": n * n_steps / k, "restarts per step": r}
    plant._step = stepper
    out["bare physics"] = bare_physics.rate(n, n_steps)
    return out


def _stand_in(episode: int = 300):
    import gymnasium as gym

    import envs  # noqa: F401

    coach = gym.make("wsp/Coach-v0")
    obs_space, act_space = coach.observation_space, coach.action_space

    class StandInEnv(gym.Env):
        """Returns the same observation every step; ends an episode every ``episode`` steps."""

        observation_space, action_space = obs_space, act_space

        def __init__(self):
            self._obs = np.zeros(obs_space.shape, dtype=np.float32)
            self._n = 0

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self._n = 0
            return self._obs.copy(), {}

        def step(self, action):
            self._n += 1
            return self._obs.copy(), -0.001, self._n >= episode, False, {}

    return StandInEnv()


def ppo_share(timesteps: int) -> dict:
    """SB3 PPO (default hyperparameters) frames per second on the coach env and on the constant-time stand-in."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO

    import envs  # noqa: F401

    torch.set_num_threads(1)  # small MLPs; on 2 busy cores more threads are several times slower

    def fps(env):
        model = PPO("MlpPolicy", env, device="cpu", seed=0, verbose=0)
        n = model.n_steps  # 2048: one update
        model.learn(n)  # warm-up: compilation, torch init
        best = 0.0
        for _ in range(max(1, timesteps // n)):
            t = time.perf_counter()
            model.learn(n, reset_num_timesteps=True)
            best = max(best, n / (time.perf_counter() - t))
        return best

    out = {}
    for _ in range(2):  # alternately, so that both see the same machine
        out["coach"] = max(out.get("coach", 0.0), fps(gym.make("wsp/Coach-v0")))
        out["stand-in"] = max(out.get("stand-in", 0.0), fps(_stand_in()))
    return out


def main(argv=None) -> int:
    """Run the benchmarks and print their figures."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short measurements (smoke test)")
    ap.add_argument("--skip-ppo", action="store_true")
    ap.add_argument("--n", type=int, default=4096, help="vehicles of the vector-env benchmark")
    ap.add_argument("--warm", type=int, default=350, help="vector env: steps before the steady-state figure")
    a = ap.parse_args(argv)
    import numba

    print(f"cores: {os.cpu_count()}, numba threads: {numba.get_num_threads()}")
    steps, reps = (200, 2) if a.quick else (2000, 9)
    s = single_env(steps, reps)
    coach, cart = s["wsp/Coach-v0"], s["CartPole-v1"]
    print(
        f"single env step: wsp/Coach-v0 {coach:.1f} us, CartPole-v1 {cart:.1f} us, ratio {coach / cart:.1f}x; "
        f"bare kernel, 1 vehicle: {s['kernel (1 vehicle)']:.1f} us; "
        f"bare physics, 1 vehicle: {s['bare physics (1 vehicle)']:.1f} us"
    )
    k1 = s["kernel (1 vehicle)"]
    k0, e0 = s["kernel, stopped vehicle"], s["unwrapped, stopped vehicle"]
    print(
        f"single env's own overhead over the kernel step: on a stopped vehicle {e0 - k0:.1f} us (target <= 3 us; "
        f"step {e0:.1f} us, kernel call {k0:.1f} us); braking: unwrapped {s['unwrapped'] - k1:.1f} us "
        f"(step {s['unwrapped']:.1f} us), with privileged_info=False {s['unwrapped, privileged_info=False'] - k1:.1f} "
        f"us; Gymnasium's wrappers add {coach - s['unwrapped']:.1f} us"
    )
    n = 64 if a.quick else a.n
    warm = 0 if a.quick else a.warm
    v = vector_env(n, 3 if a.quick else 15, reps, warm)
    for phase, label in (("fresh", "right after a reset"), ("steady", f"after {warm} steps")):
        f = v[phase]
        print(
            f"native vector env, N = {n}, {label} ({f['restarts per step']:.1f} runs restart a step): "
            f"{f['vector env'] / 1e6:.3f} M env-steps/s with observations, rewards and info = "
            f"{f['vector env'] / f['bare kernel']:.0%} of its kernel calls' {f['bare kernel'] / 1e6:.3f} M/s "
            f"(target >= 95 %)"
        )
    print(f"bare physics, N = {n}: {v['bare physics'] / 1e6:.3f} M env-steps/s")
    if not a.skip_ppo:
        f = ppo_share(2048 if a.quick else 3 * 2048)
        share = 1.0 - f["coach"] / f["stand-in"]
        print(
            f"SB3 PPO, default hyperparameters, one env: wsp/Coach-v0 {f['coach']:.0f} fps, constant-time stand-in "
            f"with the same spaces {f['stand-in']:.0f} fps: the env's share of PPO's wall time {share:.0%} "
            f"(target <= 20 %)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
