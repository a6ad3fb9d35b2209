"""The SB3 bridge: a ``VecEnv`` over the native vector env, and a continuous view of the action.

:class:`Sb3VecEnv` lets Stable-Baselines3 train on :class:`envs.rl.vector_env.CoachVectorEnv`
directly: one kernel call per step for all envs, no ``DummyVecEnv`` and no
subprocesses.  It runs the vector env in Gymnasium's ``same_step`` autoreset
mode, which is SB3's convention: a finished env is reset in the step that
finishes it and its last observation is in ``infos[i]["terminal_observation"]``
(with ``infos[i]["TimeLimit.truncated"]``).

:class:`ContinuousLevels` (a Gymnasium ``ActionWrapper``) and
``Sb3VecEnv(continuous=True)`` give SAC its ``Box(-1, 1, (n_axles,))``: a value
``u`` maps to level index ``round(3 (u + 1))``, so -1 is U3, 0 is H and +1 is P3,
each level a bin of width 1/3.  With ``dither=True`` (training) the value is
rounded stochastically instead: ``x = 3 (u + 1)`` becomes ``floor(x)`` or
``floor(x) + 1`` with probability ``x - floor(x)``, so the expected level moves
linearly with ``u`` and a critic sees a smooth effect of the action, where
plain rounding makes every return flat inside a bin (no gradient for SAC's
actor) and steep at its edges.  The deployed policy rounds.

>>> import numpy as np
>>> venv = Sb3VecEnv(num_envs=2, conditions="low")
>>> obs = venv.reset()
>>> obs, rew, done, infos = venv.step(np.full((2, 4), 6))
>>> obs.shape, rew.dtype, len(infos)
((2, 27), dtype('float32'), 2)
>>> continuous_to_index(np.array([-1.0, -0.2, 0.0, 0.9, 1.0])).tolist()
[0, 2, 3, 6, 6]
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from envs.rl.coach_env import dtype_fault
from envs.rl.vector_env import CoachVectorEnv


def continuous_to_index(u: np.ndarray, name: str = "action") -> np.ndarray:
    """Level indices 0..6 (int64) of continuous actions in [-1, 1] (finite values outside are clipped).

    A NaN or infinite entry raises ``ValueError`` naming it (``name[i]``): cast
    to an integer it would become a meaningless index.
    """
    x = np.asarray(u, dtype=np.float64)
    bad = ~np.isfinite(x)
    if bad.any():
        j = np.unravel_index(int(np.flatnonzero(bad.reshape(-1))[0]), x.shape)
        raise ValueError(
            f"{name}[{', '.join(str(int(i)) for i in j)}] = {x[j]} is not a number in [-1, 1] "
            "(continuous action of level index round(3 (u + 1)))"
        )
    return np.clip(np.rint((x + 1.0) * 3.0), 0, 6).astype(np.int64)


def index_to_continuous(index: np.ndarray) -> np.ndarray:
    """The centre in [-1, 1] of each level index's bin (the inverse of :func:`continuous_to_index`)."""
    return (np.asarray(index, dtype=np.float32) / 3.0 - 1.0).astype(np.float32)


class ContinuousLevels(gym.ActionWrapper):
    """A single env with ``Box(-1, 1, (n_axles,))`` actions mapped to level indices (for SAC).

    >>> import gymnasium as gym, envs
    >>> env = ContinuousLevels(gym.make("wsp/Coach-v0"))
    >>> env.action_space
    Box(-1.0, 1.0, (4,), float32)
    >>> env.action(np.array([1.0, 0.0, -1.0, 0.5], dtype=np.float32)).tolist()
    [6, 3, 0, 4]
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        n = env.action_space.shape[0]
        self.action_space = spaces.Box(-1.0, 1.0, (n,), dtype=np.float32)

    def action(self, action):
        """Map ``action`` in [-1, 1] to level indices."""
        return continuous_to_index(action)


class Sb3VecEnv(VecEnv):
    """An SB3 ``VecEnv`` over :class:`CoachVectorEnv` (``same_step`` autoreset).

    ``env_id`` picks the registered spec for the time limit and the preset;
    other keyword arguments go to the vector env (``conditions``,
    ``obs_mode``, ``history``, ``reward``, ...).
    """

    def __init__(
        self,
        num_envs: int = 8,
        env_id: str = "wsp/Coach-v0",
        continuous: bool = False,
        vector_env: CoachVectorEnv | None = None,
        dither: bool = False,
        **env_kwargs,
    ):
        if vector_env is None:
            import envs  # noqa: F401  (registers the ids)

            spec = gym.spec(env_id)
            kwargs = {**spec.kwargs, **env_kwargs}
            kwargs.setdefault("max_episode_steps", spec.max_episode_steps)
            vector_env = CoachVectorEnv(num_envs=num_envs, autoreset_mode="same_step", **kwargs)
        elif vector_env.autoreset_mode.name != "SAME_STEP":
            raise ValueError("Sb3VecEnv needs a vector env in autoreset_mode='same_step'")
        self.venv = vector_env
        self.continuous = bool(continuous)
        self.dither = bool(dither)
        self._rng = np.random.default_rng(0)  # the dither's; reseeded with the envs' seeds at reset
        n_ax = vector_env.n_axles
        act = spaces.Box(-1.0, 1.0, (n_ax,), dtype=np.float32) if continuous else vector_env.single_action_space
        self.render_mode = None
        super().__init__(vector_env.num_envs, vector_env.single_observation_space, act)
        self._actions = np.zeros((self.num_envs, n_ax), dtype=np.int64)

    # --- VecEnv API ---------------------------------------------------------------------
    def reset(self):
        """Reset every env (with the seeds and options set by ``seed``/``set_options``, used once)."""
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        opts = self._options[0] if self._options and self._options[0] else None
        obs, info = self.venv.reset(seed=seeds, options=opts)
        if seeds is not None:
            self._rng = np.random.default_rng([int(s) % 2**63 for s in seeds])
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions of the next step (index arrays, or [-1, 1] values when continuous)."""
        a = np.reshape(actions, self._actions.shape)
        if self.continuous:
            self._actions[...] = continuous_to_index(a, "actions")  # checks the values too
            if self.dither:
                x = np.clip((np.asarray(a, dtype=np.float64) + 1.0) * 3.0, 0.0, 6.0)
                lo = np.floor(x)
                self._actions[...] = np.minimum(lo + (self._rng.random(x.shape) < x - lo), 6).astype(np.int64)
        elif a.dtype.kind not in "iu":  # never cast: 5.5 or NaN would silently become some level
            raise ValueError(dtype_fault(a, "actions"))
        else:
            self._actions[...] = a

    def step_wait(self) -> VecEnvStepReturn:
        """Step the vector env; finished envs carry ``terminal_observation`` and ``TimeLimit.truncated``."""
        obs, rew, term, trunc, info = self.venv.step(self._actions)
        dones = term | trunc
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            final_obs = info["final_obs"]
            final = info["final_info"]
            for k in np.flatnonzero(dones):
                infos[k]["terminal_observation"] = final_obs[k]
                infos[k]["TimeLimit.truncated"] = bool(trunc[k] and not term[k])
                infos[k]["distance_m"] = float(final["x"][k])
        return obs, rew.astype(np.float32), dones, infos

    def close(self) -> None:
        """Close the vector env."""
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the (shared) vector env, once per index."""
        if attr_name == "render_mode":
            return [None for _ in self._get_indices(indices)]
        val = getattr(self.venv, attr_name)
        return [val for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the vector env (shared by all indices)."""
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list:
        """Call a method of the vector env once and return its result per index."""
        res = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [res for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """No env is wrapped (there are no single envs)."""
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """The vector env does not render."""
        return [None for _ in range(self.num_envs)]
