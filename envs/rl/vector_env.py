"""The native vector env of ``wsp/Coach-v0``: N vehicles in one kernel call per step.

One :class:`~envs.rl.episodes.EpisodeBatch` of ``N`` rows; every sub-env has its own
generator (seeded ``seed + i`` like Gymnasium's ``SyncVectorEnv``) and draws
its own runs, so the vector env equals ``N`` single envs step by step.
Finished sub-envs are reset per row (their parameter rows rewritten in place,
``Plant.reset(mask)``), by Gymnasium's autoreset mode of choice:

- ``"next_step"`` (default, Gymnasium's default): the step after a sub-env
  terminates or truncates resets it and returns its first observation with
  reward 0 and both flags false; the actions for it are ignored;
- ``"same_step"``: a finished sub-env is reset in the step that finishes it;
  ``info["final_obs"]`` (object array) and ``info["final_info"]`` hold its
  last observation and info (what the SB3 adapter uses);
- ``"disabled"``: no autoreset; reset rows with
  ``reset(options={"reset_mask": mask})``.

The time limit is the ``max_episode_steps`` that ``make_vec`` passes from the
registration (3000 steps).

>>> import gymnasium as gym, numpy as np, envs
>>> vec = gym.make_vec("wsp/Coach-v0", num_envs=4, vectorization_mode="vector_entry_point")
>>> obs, info = vec.reset(seed=0)
>>> obs, rew, term, trunc, info = vec.step(np.full((4, 4), 6))
>>> obs.shape, rew.shape, sorted(info["rewards"])[:3]
((4, 27), (4,), ['_air', '_distance', '_lock'])
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envs import MAX_EPISODE_STEPS
from envs.model.run import run_cycles
from envs.rl.coach_env import check_options, dtype_fault, range_fault
from envs.rl.episodes import EpisodeBatch, to_levels2d
from envs.rl.info import batch_info

#: The keys ``CoachVectorEnv.reset(options=...)`` understands.
RESET_OPTIONS = ("reset_mask", "runs")


def _mode(mode) -> AutoresetMode:
    if isinstance(mode, AutoresetMode):
        return mode
    key = str(mode).replace("_", "").lower()
    for m in AutoresetMode:
        if m.value.lower() == key or m.name.replace("_", "").lower() == key:
            return m
    raise ValueError(
        f"autoreset_mode={mode!r}: expected an AutoresetMode or one of 'next_step', 'same_step', 'disabled'"
    )


class CoachVectorEnv(VectorEnv):
    """``num_envs`` coach brakings stepped together; same spaces, observations and rewards as :class:`CoachEnv`.

    Arguments are those of :class:`envs.rl.coach_env.CoachEnv` plus ``num_envs``,
    ``max_episode_steps`` and ``autoreset_mode``.  ``info`` is batched like a
    Gymnasium vector env's (every key with its ``_key`` mask).
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        autoreset_mode="next_step",
        preset: str = "coach",
        conditions=None,
        obs_mode: str = "ecu",
        history: int = 1,
        reward=None,
        effects=None,
        render_mode: str | None = None,
    ):
        if render_mode is not None:
            raise ValueError(f"render_mode={render_mode!r}: the vector env does not render; render a single env")
        self.core = EpisodeBatch(
            num_envs,
            preset=preset,
            conditions=conditions,
            obs_mode=obs_mode,
            history=history,
            reward=reward,
            effects=effects,
        )
        self.num_envs = self.core.n
        self.n_axles = self.core.n_axles
        self.autoreset_mode = _mode(autoreset_mode)
        self.metadata = {**type(self).metadata, "autoreset_mode": self.autoreset_mode}
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.render_mode = None
        self.single_action_space = spaces.MultiDiscrete(np.full(self.n_axles, 7, dtype=np.int64))
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.single_observation_space = spaces.Box(self.core.obs_low, self.core.obs_high, dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._rngs: list[np.random.Generator] | None = None
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._prev_done = np.zeros(self.num_envs, dtype=np.bool_)
        self._all = np.ones(self.num_envs, dtype=np.bool_)
        self._started = False

    @property
    def plant(self):
        """The underlying :class:`envs.model.plant.Plant` (one row per sub-env)."""
        return self.core.plant

    @property
    def runs(self):
        """The :class:`envs.model.plant.RunSpec` of each sub-env's current episode."""
        return list(self.core.plant.runs)

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        """Reset all sub-envs (or those of ``options["reset_mask"]``); ``seed`` seeds sub-env ``i`` with ``seed + i``.

        ``options["runs"]`` may give a ``(RunSpec, ModelConfig)`` (or ``None``)
        per sub-env instead of a draw.
        """
        check_options(options, RESET_OPTIONS, "reset")
        n = self.num_envs
        if seed is not None or self._rngs is None:
            if seed is None or isinstance(seed, (int, np.integer)):
                seeds = [None if seed is None else int(seed) + i for i in range(n)]
            else:
                seeds = list(seed)
                if len(seeds) != n:
                    raise ValueError(f"reset: {len(seeds)} seeds for {n} envs")
            old = self._rngs
            self._rngs = [
                seeding.np_random(s)[0] if (s is not None or old is None) else old[i] for i, s in enumerate(seeds)
            ]
        if seed is not None:
            self._np_random, self._np_random_seed = seeding.np_random(seed if isinstance(seed, int) else None)
        mask = self._all
        runs = None
        if options:
            if "reset_mask" in options:
                mask = np.asarray(options["reset_mask"], dtype=np.bool_)
                if mask.shape != (n,):
                    raise ValueError(f"reset_mask has shape {mask.shape}, expected ({n},)")
            runs = options.get("runs")
            if runs is not None and len(runs) != n:
                raise ValueError(f"options['runs'] has {len(runs)} entries for {n} envs")
        self.core.reset_rows(mask, self._rngs, runs)
        self._steps[mask] = 0
        self._prev_done[mask] = False
        self._started = True
        return self.core.obs.copy(), self.core.info_batch()

    def step(self, actions):
        """Advance every sub-env one ECU cycle with one level index (0..6) per axle, shape ``(num_envs, n_axles)``."""
        a = actions if type(actions) is np.ndarray else np.asarray(actions)
        if a.shape != (self.num_envs, self.n_axles):
            raise ValueError(f"actions have shape {a.shape}, expected {(self.num_envs, self.n_axles)}")
        if a.dtype.kind not in "iu":
            raise ValueError(dtype_fault(a, "actions"))
        bad = to_levels2d(a, self.core.levels)
        if bad >= 0:
            k, i = divmod(bad, self.n_axles)
            raise ValueError(range_fault(f"actions[{k}, {i}]", a[k, i]))
        if not self._started:
            raise RuntimeError("call reset() before step()")
        core = self.core
        mode = self.autoreset_mode
        if mode == AutoresetMode.NEXT_STEP:
            pd = self._prev_done
            # rows finished last step are done (the kernel leaves them as they are) and restart in this step
            obs, reward, arrays = core.step_out(pd, self._rngs)
            self._steps += 1
            has_reset = bool(pd.any())
            if has_reset:
                self._steps[pd] = 0
            term = core.done
            trunc = self._truncated(term)
            if has_reset:
                term &= ~pd
                trunc &= ~pd
            core.mark_done(trunc)
            self._prev_done = term | trunc
            return obs, reward, term, trunc, batch_info(*arrays)
        obs, reward, arrays = core.step_out()
        self._steps += 1
        term = core.done
        trunc = self._truncated(term)
        if mode == AutoresetMode.DISABLED:
            core.mark_done(trunc)
            return obs, reward, term, trunc, batch_info(*arrays)
        # SAME_STEP
        finished = term | trunc
        info = batch_info(*arrays)
        if not finished.any():
            return obs, reward, term, trunc, info
        final_obs = np.full(self.num_envs, None, dtype=object)
        for k in np.flatnonzero(finished):
            final_obs[k] = obs[k].copy()
        final_info = _masked(info, finished)
        core.reset_rows(finished, self._rngs)
        self._steps[finished] = 0
        core.refresh_rows(finished, obs, None, arrays)
        info["final_obs"], info["_final_obs"] = final_obs, finished.copy()
        info["final_info"], info["_final_info"] = final_info, finished.copy()
        return obs, reward, term, trunc, info

    def _truncated(self, term: np.ndarray) -> np.ndarray:
        if self.max_episode_steps is None:
            return np.zeros(self.num_envs, dtype=np.bool_)
        return (self._steps >= self.max_episode_steps) & ~term

    def close_extras(self, **kwargs):
        """Nothing to release (no subprocesses)."""


def _masked(info: dict, mask: np.ndarray) -> dict:
    """``info`` with the rows outside ``mask`` zeroed and every ``_key`` mask set to ``mask`` (Gymnasium layout)."""
    out = {}
    for key, val in info.items():
        if key.startswith("_"):
            out[key] = mask.copy()
        elif isinstance(val, dict):
            out[key] = _masked(val, mask)
        else:
            arr = np.zeros_like(val)
            arr[mask] = val[mask]
            out[key] = arr
    return out


def run_controller(controller, runs, max_steps: int = MAX_EPISODE_STEPS, **env_kwargs) -> dict:
    """Run a :class:`envs.model.ecu.Controller` on the given ``(RunSpec, ModelConfig)`` runs, one per sub-env.

    Returns per-run arrays: ``return`` (sum of rewards), one array per reward
    part (``parts[name]``), ``distance_m``, ``steps`` and ``finished``.

    >>> from envs.model.ecu import NoWsp
    >>> from envs.rl.conditions import draw_runs
    >>> out = run_controller(NoWsp(), draw_runs(0, 3))
    >>> out["return"].shape, bool(out["finished"].all())
    ((3,), True)
    """
    from envs.model.ecu import EcuObs
    from envs.rl.reward import PARTS

    runs = list(runs)
    n = len(runs)
    env = CoachVectorEnv(num_envs=n, max_episode_steps=None, autoreset_mode="disabled", **env_kwargs)
    env.reset(seed=0, options={"runs": runs})
    controller.reset(n, env.n_axles, seed=0)
    total = np.zeros(n)
    parts = np.zeros((n, len(PARTS)))
    steps = np.zeros(n, dtype=np.int64)
    plant = env.plant
    priv = bool(getattr(controller, "privileged", False))

    def levels(p, cycle: int) -> np.ndarray:
        return np.asarray(controller.act(EcuObs.from_plant(p, privileged=priv)), dtype=np.int64)

    def step(lv: np.ndarray) -> None:  # through the env: its reward parts are what is measured
        nonlocal total, parts
        _, rew, _, _, _ = env.step(lv + 3)
        total += rew
        parts += env.core.parts

    def after(p, cycle: int, lv: np.ndarray, active: np.ndarray, t_before: np.ndarray) -> None:
        nonlocal steps
        steps += active

    run_cycles(plant, levels, max_steps, after, step=step)
    out = {
        "return": total,
        "parts": {k: parts[:, j] for j, k in enumerate(PARTS)},
        "distance_m": np.where(plant.done, plant.stop_distance, plant.x),
        "steps": steps,
        "finished": plant.done.copy(),
    }
    return out
