"""The Gymnasium environment ``wsp/Coach-v0``: one braking of a coach, one step per ECU cycle.

A thin layer over :class:`envs.rl.episodes.EpisodeBatch` (one row), which holds the
plant, the observation buffer and the reward parts; the physics is the numba
kernel of :mod:`envs.model.kernel`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envs.rl.episodes import EpisodeBatch, to_levels
from envs.rl.info import LeanStepInfo, StepInfo, step_info
from envs.rl.reward import PARTS

#: The keys ``CoachEnv.reset(options=...)`` understands.
RESET_OPTIONS = ("run", "config")


def check_options(options, allowed: tuple[str, ...], where: str) -> None:
    """Refuse ``options`` that are not a dict or hold keys outside ``allowed`` (a typo would be ignored)."""
    if options is None:
        return
    if not isinstance(options, dict):
        raise ValueError(f"{where}(options={options!r}): expected a dict with keys from {list(allowed)}")
    bad = sorted(set(options) - set(allowed), key=str)
    if bad:
        raise ValueError(f"{where}(options=...): unknown key(s) {bad}; expected some of {list(allowed)}")


def dtype_fault(a: np.ndarray, name: str) -> str:
    """Why ``a`` (not of an integer dtype) is no action: its first NaN or non-integer entry by index, or its dtype.

    Actions are never cast: a float that is silently rounded or a NaN cast to
    an integer would hide a bug in the policy that produced it.

    >>> dtype_fault(np.array([6.0, np.nan]), "action")
    'action[1] = nan is not an integer level index 0..6 (dtype float64; actions are never cast)'
    >>> dtype_fault(np.array([[6.0, 6.0]]), "actions")
    'actions have dtype float64, expected integers (index k + 3 of level k in -3..3)'
    """
    if a.dtype.kind in "fc":
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(a) | (a != np.round(a))
        if bad.any():
            j = np.unravel_index(int(np.flatnonzero(bad.reshape(-1))[0]), a.shape)
            return (
                f"{name}[{', '.join(str(int(i)) for i in j)}] = {a[j]} is not an integer level index 0..6 "
                f"(dtype {a.dtype}; actions are never cast)"
            )
    verb = "has" if name == "action" else "have"
    return f"{name} {verb} dtype {a.dtype}, expected integers (index k + 3 of level k in -3..3)"


def range_fault(where: str, value) -> str:
    """The message for a level index outside 0..6 at ``where`` (``action[2]``, ``actions[0, 1]``)."""
    return f"{where} = {value} is outside 0..6 (index k + 3 of level k in -3..3)"


_INT64 = np.dtype(np.int64)


def check_action(action, n_axles: int) -> np.ndarray:
    """Return ``action`` as an int64 array of shape ``(n_axles,)``; raise ``ValueError`` naming what is wrong.

    Any integer array (or sequence) is taken; one that is not a contiguous, writeable int64 array
    is cast (an unsigned value beyond int64 becomes negative: still outside 0..6).  The env's
    compiled step then sees one type only (:meth:`envs.rl.episodes.EpisodeBatch.compiled_step_one`):
    numba would compile it anew, the kernel's cycle with it, for each dtype and memory layout.
    """
    a = action if type(action) is np.ndarray else np.asarray(action)
    if a.shape != (n_axles,):
        raise ValueError(f"action has shape {a.shape}, expected ({n_axles},): one index 0..6 per axle")
    if a.dtype is _INT64 and a.flags.carray:  # C-contiguous, aligned and writeable: the compiled type
        return a
    if a.dtype.kind not in "iu":
        raise ValueError(dtype_fault(a, "action"))
    return a.astype(np.int64)


class CoachEnv(gym.Env):
    r"""Wheel slide protection of one braked coach: choose a valve level per axle every ECU cycle.

    ## Description

    A railway coach brakes from ``v0`` (brake mode R or P, on a gradient, on
    a rail whose adhesion the episode draws) until it stands still.  Every ECU
    cycle (``T_c = 0.1 s``) the agent, acting as the WSP controller, picks for
    each axle one of the seven pressure-change levels of model.md §4 (P3
    fill ... U3 vent), each a valve pattern applied one state per valve slot.
    Braking too hard on low adhesion makes the wheels slide and lock;
    releasing too much lengthens the stop.  Sliding beyond the adhesion peak
    cleans the rail (adhesion recovery, model.md §7) and shortens the stop,
    which the reward allows up to a wheel-protection limit.  The plant is the
    nominal model of model.md (adhesion recovery and lever hysteresis on).

    ## Action Space

    ``MultiDiscrete([7] * n_axles)``: index ``k + 3`` per axle for level ``k``
    in -3..3, so ``6`` = P3 (fill), ``5`` = P2 (F H), ``4`` = P1 (F H H),
    ``3`` = H (hold), ``2`` = U1 (V H H), ``1`` = U2 (V H), ``0`` = U3 (vent).
    A new level restarts its pattern; ``all 6`` is a plain braking without WSP.
    The WSP safety timer forces fill after 5 s without it (``info["watchdog"]``).
    A wrong shape, a non-integer dtype (the first NaN or fractional value is
    named; actions are never cast) or a value outside 0..6 raises
    ``ValueError``.

    ## Observation Space

    ``Box(float32)`` of ``history * (6 n + 3)`` values (``+ 4 n + 1`` with
    ``obs_mode="privileged"``), scaled to about [-1, 1] with finite bounds;
    the full table with units is in :mod:`envs.rl.observation`:

    | entry (per cycle, newest first) | unit | scaling |
    |---|---|---|
    | measured axle speeds ``v_i`` | m/s | / (1.1 V_max) |
    | axle accelerations ``a_i`` | m/s^2 | / 10 |
    | relative slide against ``v_ref`` | 1 | as is |
    | absolute slide ``sigma_i = v_ref - v_i`` | km/h | / 30 |
    | last level ``k_i`` | 1 | / 3 |
    | pattern phase | 1 | / 2 |
    | reference speed ``v_ref`` | m/s | / (1.1 V_max) |
    | brake demand ``p_in / p_max`` | 1 | as is |
    | time since brake onset | s | / 100 |

    Privileged mode appends the true vehicle speed, true slides, ``psi``,
    ``mu`` and cylinder pressures.  ``info`` carries the privileged values
    (unless ``privileged_info=False``): ``v`` [m/s], ``x`` [m], ``t`` [s], ``slide``, ``psi``, ``mu``,
    ``pressure`` [Pa], ``wheel_speed`` [m/s], ``watchdog`` and ``rewards``.

    ## Rewards

    The sum of the named parts of :mod:`envs.rl.reward`, ``-weight * cost`` each
    (``info["rewards"]`` holds them): ``distance`` (distance run / ``v0^2/2``),
    ``slide`` (axle-seconds and slip work above the wheel-protection limit
    ``clip(0.25 v, 10, 30) km/h`` of slide speed), ``air`` (air drawn per plain
    fill of all cylinders), ``lock`` (axle-seconds locked above 30 km/h) and
    ``switch`` (patterns cut short by a level change).  Defaults
    ``distance 1, slide 0.1, air 0.01, lock 0.5, switch 0.0005``; see
    docs/env.md for the trade-off.

    ## Starting State

    Brake onset: every wheel rolls at ``v0``, cylinders empty, the brake
    demand rising from zero.  ``v0``, mode, gradient and rail are fixed by
    ``conditions`` or drawn from its ranges with the env's ``np_random``
    (:mod:`envs.rl.conditions`): dry rail and contaminated rails with
    ``mu_min`` in 0.02-0.15, patches, sudden changes, smooth noise,
    recovery constants, ``v0`` up to ``1.1 V_max``, mode R/P, gradient within
    ±50 ‰, drag tests.  ``reset(options={"run": RunSpec, "config": ModelConfig})``
    runs one given episode instead; any other option key raises ``ValueError``.

    ## Episode End

    Terminated at standstill (``v < 0.5 km/h``) or when a drag test's
    duration is over.  Truncated by the ``TimeLimit`` wrapper that
    ``register`` adds (3000 steps = 300 s).

    ## Arguments

    ``gymnasium.make("wsp/Coach-v0", preset="coach", conditions=None,
    obs_mode="ecu", history=1, reward=None, effects=None, render_mode=None, privileged_info=True)``

    - ``preset``: vehicle preset (``"coach"``, ``"emu_trailer"``).
    - ``conditions``: ``None``/``"random"``, a condition name, a ``RunSpec``,
      ``Ranges`` or a dict (see :func:`envs.rl.conditions.make_conditions`).
    - ``obs_mode``: ``"ecu"`` (default) or ``"privileged"``.
    - ``history``: number of ECU cycles in the observation (newest first).
    - ``reward``: a dict of weights (keys of :data:`envs.rl.reward.PARTS`) and
      optionally ``s_lim``, ``dv_floor_kmh``, ``dv_cap_kmh``.
    - ``effects``: the model's effects in the words of model.md §9, a string or a list:
      ``"pad_friction"`` is the nominal model plus it, ``"-lever_hysteresis"`` the nominal
      model without it, ``"none,pad_friction"`` exactly it (default: the conditions' own set).
    - ``render_mode``: ``None`` or ``"rgb_array"`` (speeds, pressures, levels so far).
    - ``privileged_info``: ``False`` leaves the true values out of ``info`` (it keeps ``t``,
      ``watchdog`` and ``rewards``): a cheaper step for training that does not read them.

    ## Version History

    - v0: initial version.

    ## Examples

    >>> import gymnasium as gym, envs
    >>> env = gym.make("wsp/Coach-v0", conditions="low")
    >>> obs, info = env.reset(seed=1)
    >>> obs.shape, env.action_space
    ((27,), MultiDiscrete([7 7 7 7]))
    >>> obs, reward, terminated, truncated, info = env.step(np.full(4, 6))
    >>> bool(np.isclose(reward, sum(info["rewards"].values())))
    True
    >>> env.step(np.full(4, 7))
    Traceback (most recent call last):
    ...
    ValueError: action[0] = 7 is outside 0..6 (index k + 3 of level k in -3..3)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        preset: str = "coach",
        conditions=None,
        obs_mode: str = "ecu",
        history: int = 1,
        reward=None,
        effects=None,
        render_mode: str | None = None,
        privileged_info: bool = True,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.privileged_info = bool(privileged_info)
        self._info_cls = StepInfo if self.privileged_info else LeanStepInfo
        self.core = EpisodeBatch(
            1, preset=preset, conditions=conditions, obs_mode=obs_mode, history=history, reward=reward, effects=effects
        )
        self.n_axles = self.core.n_axles
        self.action_space = spaces.MultiDiscrete(np.full(self.n_axles, 7, dtype=np.int64))
        self.observation_space = spaces.Box(self.core.obs_low, self.core.obs_high, dtype=np.float32)
        self._link()
        self._mask = np.ones(1, dtype=np.bool_)
        self._history: list | None = None
        self._started = False

    def __setstate__(self, state):
        """Restore a pickled env and re-link the views into its core's arrays (pickle copies views)."""
        self.__dict__.update(state)
        self.__dict__.setdefault("privileged_info", True)  # pickled before the option existed
        self._info_cls = StepInfo if self.privileged_info else LeanStepInfo
        self._link()

    def _link(self) -> None:
        """Views into the core's arrays, and the compiled step's arguments (the core's, bound once)."""
        self._levels = self.core.levels[0]
        self._obs = self.core.obs[0]
        self._snap = self.core.snap
        self._one_args = self.core.one_args
        self._step_one = self.core.compiled_step_one()

    def __getstate__(self):
        """Pickle without the compiled step (made again from the core on unpickling)."""
        state = self.__dict__.copy()
        del state["_step_one"]
        return state

    @property
    def plant(self):
        """The underlying :class:`envs.model.plant.Plant` (one row)."""
        return self.core.plant

    @property
    def run(self):
        """The :class:`envs.model.plant.RunSpec` of the current episode."""
        return self.core.plant.runs[0]

    @property
    def model_config(self):
        """The :class:`envs.model.params.ModelConfig` of the current episode."""
        return self.core.plant.configs[0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start a braking: draw its run (or take ``options["run"]``/``options["config"]``)."""
        check_options(options, RESET_OPTIONS, "reset")
        super().reset(seed=seed)
        runs = None
        if options and "config" in options and "run" not in options:
            raise ValueError("reset(options={'config': ...}) needs options['run'] too: the run to simulate with it")
        if options and "run" in options:
            from envs.model.params import ModelConfig

            cfg = options.get("config") or ModelConfig(vehicle=self.core.vehicle)
            runs = [(options["run"], cfg)]
        self.core.reset_rows(self._mask, [self.np_random], runs)
        self._started = True
        if self.render_mode is not None:
            self._history = []
            self._record()
        return self.core.obs[0].copy(), self.core.info_row(0, self.privileged_info)

    def step(self, action):
        """Advance one ECU cycle with one level index (0..6) per axle."""
        a = check_action(action, self.n_axles)
        if not self._started:
            bad = to_levels(a, self._levels)  # a bad index is named before the missing reset
            if bad >= 0:
                raise ValueError(range_fault(f"action[{bad}]", action[bad]))
            raise gym.error.ResetNeeded("call reset() before step()")
        # Levels, kernel, reward, observation and info: one compiled call (envs.rl.episodes.env_step_one).
        bad, reward, done = self._step_one(a, *self._one_args)
        if bad >= 0:
            raise ValueError(range_fault(f"action[{bad}]", action[bad]))
        if self._history is not None:
            self._record()
        return self._obs.copy(), reward, done, False, step_info(self._info_cls, self._snap.copy())

    # --- rendering ----------------------------------------------------------------------
    def _record(self) -> None:
        p = self.core.plant
        self._history.append(
            (
                float(p.t[0]),
                float(p.v[0]),
                float(p.v_ref[0]),
                p.v_meas[0].copy(),
                p.pressure[0].copy(),
                p.level[0].copy(),
            )
        )

    def render(self):
        """Draw the run so far (speeds, pressures, levels) as an RGB array (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; make the env with render_mode='rgb_array'")
            return None
        from envs.rl.render import draw_run

        return draw_run(self._history or [], title=_title(self.run))

    def close(self):
        """Release the figure cache of the renderer."""
        self._history = None


def _title(run) -> str:
    cond = run.condition if isinstance(run.condition, str) else f"mu_min {run.contamination().mu_min:.3f}"
    return f"{run.kind} {run.mode} from {run.v0_kmh:.0f} km/h, {cond}, {run.gradient_permille:+.0f} permille"


__all__ = ["CoachEnv", "PARTS", "check_action"]
