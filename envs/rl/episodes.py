"""The episode core shared by the single env and the native vector env.

:class:`EpisodeBatch` holds one :class:`~envs.model.plant.Plant` of ``n`` rows and
everything an env adds to it: the per-row run conditions, the observation
buffer (:mod:`envs.rl.observation`), the reward parts (:mod:`envs.rl.reward`) and
the per-row normalisations.  Resetting rows redraws their runs with their own
generators and rewrites their parameter rows in place; a step is one kernel
call for all rows plus one numba call for the reward and the
observation (:meth:`EpisodeBatch.step`), and the single env's step
(``n = 1``) is the same cycle, reward and observation in one compiled call
(:func:`env_step_one`), so both compute the same numbers, bit for bit, and
a step allocates nothing but what it returns.

>>> import numpy as np
>>> b = EpisodeBatch(2, conditions="low")
>>> b.reset_rows(np.ones(2, bool), [np.random.default_rng(0), np.random.default_rng(1)])
>>> b.set_levels(np.full((2, 4), 3)); b.step()
>>> b.obs.shape, bool(np.all(b.reward < 0))
((2, 27), True)
"""

from __future__ import annotations

import sys
import threading
from dataclasses import replace

import numpy as np
from numba import njit

from envs.model import (
    compile_notice,
    jit_cache,  # before any @njit: the cache's stamp covers every source
)
from envs.model.effects import model_effects
from envs.model.kernel import cycle_one, worker_pool
from envs.model.layout import SA_LEVEL, SA_PHASE
from envs.model.params import KMH, ModelConfig
from envs.model.params import preset as get_preset
from envs.model.plant import Plant, RunSpec
from envs.rl.conditions import make_conditions
from envs.rl.info import (
    LeanStepInfo,
    StepInfo,
    batch_info,
    info_arrays,
    info_row,
    snapshot_size,
    step_info,
    write_info,
    write_snapshot,
)
from envs.rl.observation import bounds, obs_row, obs_size, write_obs
from envs.rl.reward import PARTS, RewardConfig, air_ref, compute_reward, distance_ref, reward_row

OBS_MODES = ("ecu", "privileged")


def _refcounts(arrays: tuple) -> list[int]:
    """``sys.getrefcount`` of each array of a tuple (the tuple's, the loop's and the call's references included)."""
    return [sys.getrefcount(a) for a in arrays]


# What _refcounts gives an array that only its tuple holds, measured here (not assumed) for this interpreter
_HELD_REFS = _refcounts((np.empty(0),))[0]


@njit(**jit_cache.CALLED)
def finish_step(
    P,
    SV,
    SA,
    OA,
    OV,
    prev,
    rows,
    fill,
    dref,
    aref,
    w,
    lim,
    T_c,
    parts,
    reward,
    history,
    privileged,
    v_scale,
    p_scale,
    obs,
):
    """:func:`envs.rl.reward.compute_reward` and then :func:`envs.rl.observation.write_obs`, in one call.

    One call instead of two saves a numba dispatch (about 0.6 us, a tenth of
    a single env's step); the numbers are those of the two functions.
    """
    compute_reward(SV, SA, OA, OV, prev, rows, dref, aref, w, lim, T_c, parts, reward)
    write_obs(P, SV, SA, OA, rows, fill, history, privileged, v_scale, p_scale, obs)


@njit(nogil=True, **jit_cache.CALLED)
def finish_rows(
    t,
    nt,
    skip,
    P,
    SV,
    SA,
    OA,
    OV,
    AX,
    prev,
    dref,
    aref,
    w,
    lim,
    T_c,
    parts,
    reward,
    history,
    privileged,
    v_scale,
    p_scale,
    obs,
    obs_out,
    reward_out,
    G,
    A,
    Wd,
    R,
):
    """The vector env's :func:`finish_step` of part ``t`` of ``nt`` of the rows, with what the step returns.

    Per row: the reward (:func:`envs.rl.reward.reward_row`), the observation
    (:func:`envs.rl.observation.obs_row`, history shifted), then copies of
    both into the fresh ``obs_out`` and ``reward_out`` and the row's ``info``
    values (:func:`envs.rl.info.info_row`).  One pass over the plant's rows
    instead of four (reward, observation, copies, ``info``), each of which
    read the whole batch's state again.  The numbers are those of
    :func:`finish_step` and :func:`envs.rl.info.write_info`.  Releases the
    GIL: thread ``t`` of ``nt`` takes the ``t``-th of ``nt`` contiguous runs
    of rows.  Not the kernel's interleaved blocks: the rows' outputs are a
    few bytes each (a reward, a watchdog flag), so two threads writing
    alternate blocks of eight rows shared nearly every cache line they
    wrote, and two threads took longer than one (1.0 ms against 0.75 ms at
    4096 rows; 0.5 ms in contiguous halves).  Rows with ``skip[k]`` are
    left as they are: they restart meanwhile (:meth:`EpisodeBatch.step_out`).
    """
    n = SV.shape[0]
    shift = n < 0  # False (shift the history, never fill it) as a run-time bool: a literal False would compile
    # a second obs_row beside write_obs's (0.8 s of a cold start)
    for k in range(n * t // nt, n * (t + 1) // nt):
        if skip[k]:
            continue
        reward_row(k, SV, SA, OA, OV, prev, dref, aref, w, lim, T_c, parts, reward)
        obs_row(k, P, SV, SA, OA, shift, history, privileged, v_scale, p_scale, obs)
        for q in range(obs.shape[1]):
            obs_out[k, q] = obs[k, q]
        reward_out[k] = reward[k]
        info_row(k, P, SV, SA, OA, AX, parts, G, A, Wd, R)


@njit(**jit_cache.CALLED)
def env_step_one(
    action,
    P,
    AX,
    SEG,
    FOU,
    SV,
    SA,
    RE,
    RT,
    RC,
    RM,
    levels,
    OV,
    OA,
    TR,
    trace,
    prev,
    rows,
    fill,
    dref,
    aref,
    w,
    lim,
    T_c,
    parts,
    reward,
    history,
    privileged,
    v_scale,
    p_scale,
    obs,
    snap,
):
    """The single env's step as one numba call: level indices, the kernel's cycle, reward, observation, ``info``.

    ``action`` holds one level index 0..6 per axle; ``levels`` ``(1, n_axles)``
    gets ``action - 3``.  Then the cycle of :func:`envs.model.kernel.cycle_one`,
    :func:`finish_step` and the row's ``info`` snapshot into ``snap``
    (:func:`envs.rl.info.write_snapshot`).  Returns ``(bad, reward, done)``:
    ``bad`` the index of the first action outside 0..6 (nothing written,
    nothing stepped) or -1.  One dispatch instead of four (levels, kernel,
    reward and observation, snapshot): each costs the single env about 60 ns
    per array argument (docs/env.md, "Performance").  Compiled in place of
    :func:`envs.model.kernel.step_cycle_one`, which the single env then never
    calls.
    """
    for i in range(action.shape[0]):  # every index checked before anything is written
        if action[i] < 0 or action[i] > 6:
            return i, 0.0, False
    to_levels(action, levels[0])
    cycle_one(P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace)
    finish_step(
        P,
        SV,
        SA,
        OA,
        OV,
        prev,
        rows,
        fill,
        dref,
        aref,
        w,
        lim,
        T_c,
        parts,
        reward,
        history,
        privileged,
        v_scale,
        p_scale,
        obs,
    )
    # Row 0 as a run-time int: a literal 0 would compile a second copy of write_snapshot (0.5 s of a cold start)
    # beside the one the env's reset calls with an int64.
    row = reward.shape[0] - 1
    done = write_snapshot(P, SV, SA, OA, AX, parts, row, snap)
    return -1, reward[row], done


@njit(**jit_cache.CALLED)
def to_levels(action, out):
    """Write ``action - 3`` into ``out``; return the index of the first value outside 0..6, or -1."""
    for i in range(action.shape[0]):
        a = action[i]
        if a < 0 or a > 6:
            return i
        out[i] = a - 3
    return -1


@njit(**jit_cache.CALLED)
def to_levels2d(actions, out):
    """Write ``actions - 3`` into ``out``; return the flat index of the first value outside 0..6, or -1."""
    n, m = actions.shape
    for k in range(n):
        for i in range(m):
            a = actions[k, i]
            if a < 0 or a > 6:
                return k * m + i
            out[k, i] = a - 3
    return -1


def reward_config(reward) -> RewardConfig:
    """Build a :class:`RewardConfig` from ``None``, a config, or a dict of weights and limit fields."""
    if reward is None:
        return RewardConfig()
    if isinstance(reward, RewardConfig):
        return reward
    if isinstance(reward, dict):
        d = dict(reward)
        limits = {k: d.pop(k) for k in ("s_lim", "dv_floor_kmh", "dv_cap_kmh") if k in d}
        weights = d.pop("weights", None)
        if weights is None:
            weights = d
        elif d:
            raise ValueError(f"reward: unknown key(s) {sorted(d)} next to 'weights'")
        return RewardConfig.from_weights(weights, **limits)
    raise ValueError(f"reward: {reward!r}: expected None, a RewardConfig or a dict of weights")


class EpisodeBatch:
    """``n`` braking episodes over one plant: reset rows, step all, read obs and rewards."""

    def __init__(
        self,
        n: int,
        preset: str = "coach",
        conditions=None,
        obs_mode: str = "ecu",
        history: int = 1,
        reward=None,
        effects=None,
    ):
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode={obs_mode!r}: expected one of {list(OBS_MODES)}")
        if not (isinstance(history, (int, np.integer)) and 1 <= history <= 64):
            raise ValueError(f"history={history!r}: expected an integer in 1..64")
        if not (isinstance(n, (int, np.integer)) and n >= 1):
            raise ValueError(f"number of envs {n!r}: expected a positive integer")
        self.n = int(n)
        self.preset = preset
        self.vehicle = get_preset(preset)
        self.conditions = make_conditions(conditions, preset)
        self.effects = None if effects is None else model_effects(effects, where="effects")
        self.obs_mode, self.history = obs_mode, int(history)
        self.privileged = obs_mode == "privileged"
        self.reward_cfg = reward_config(reward)
        self.n_axles = self.vehicle.n_axles
        cfg0 = ModelConfig(vehicle=self.vehicle)
        run0 = RunSpec(v0_kmh=min(120.0, self.vehicle.v_max_kmh))
        self.plant = Plant.build([run0] * self.n, cfg0, prepare=False)  # prepared below, with the env's functions
        self.T_c = self.plant.T_c
        self.v_scale = 1.1 * self.vehicle.v_max_kmh * KMH
        self.p_scale = self.vehicle.p_max_R
        self.obs_low, self.obs_high = bounds(self.n_axles, self.history, self.privileged)
        self.obs = np.zeros((self.n, obs_size(self.n_axles, self.history, self.privileged)), dtype=np.float32)
        self.prev = np.zeros((2, self.n, self.n_axles))
        self.parts = np.zeros((self.n, len(PARTS)))
        self.reward = np.zeros(self.n)
        self.dref = np.ones(self.n)
        self.aref = np.ones(self.n)
        self.w = self.reward_cfg.weight_vector()
        self.lim = self.reward_cfg.limits()
        self.levels = np.full((self.n, self.n_axles), 3, dtype=np.int64)
        self._all = np.ones(self.n, dtype=np.bool_)
        self._none = np.zeros(self.n, dtype=np.bool_)
        self._row_index = np.arange(self.n)
        self._outputs: list[tuple] = []  # sets of arrays step_out returned, reused once nothing else holds them
        self._bind_one()
        self.prepare()

    def _bind_one(self) -> None:
        """The single env's info snapshot and :func:`env_step_one`'s arguments after the action, bound once.

        Every array in the tuple is allocated once and never rebound, and pickle keeps the tuple's
        arrays the batch's own.
        """
        self.snap = np.zeros(snapshot_size(self.n_axles))
        self.one_args = self.plant.step_args(self.levels) + self._finish_tail() + (self.snap,)

    def __getstate__(self):
        """The batch's state for pickle, without the sets of arrays :meth:`step_out` returned earlier."""
        state = self.__dict__.copy()
        state["_outputs"] = []
        return state

    def __setstate__(self, state):
        """Restore a pickled batch (one pickled before the single env's compiled step gets its arguments)."""
        self.__dict__.update(state)
        if "_row_index" not in state:
            self._row_index = np.arange(self.n)
        self._outputs = []
        if "one_args" not in state:
            self._bind_one()

    def prepare(self) -> None:
        """Compile (or load from the cache) every numba function a reset and a step call, after one line on stderr.

        A batch of one compiles :func:`env_step_one`, which holds the kernel's cycle, instead of the
        plant's one-vehicle stepper: the single env never calls that.
        """
        p = self.plant
        rows = (self._all, self._all, self.history, self.privileged, self.v_scale, self.p_scale, self.obs)
        step_call, reset_call = p.kernel_calls()
        calls = [
            reset_call,
            (write_obs, (p.P, p.SV, p.SA, p.OA, *rows)),
            (finish_step, (p.P, p.SV, p.SA, p.OA, p.OV, *self._finish_tail())),
        ]
        if self.n == 1:
            # finish_step and to_levels too, although env_step_one holds them: compile_notice.prepare compiles
            # them while the helper process compiles the kernel's helpers, not after it, in env_step_one's compile
            calls += [
                (to_levels, (self.levels[0], self.levels[0])),
                (env_step_one, (self.levels[0], *self.one_args)),
                (write_snapshot, (p.P, p.SV, p.SA, p.OA, p.AX, self.parts, 0, self.snap)),
            ]
        else:
            arrays = info_arrays(self.n, self.n_axles, len(PARTS))
            calls += [
                step_call,
                (write_info, (p.P, p.SV, p.SA, p.OA, p.AX, self.parts, self._row_index, *arrays)),
                (to_levels2d, (self.levels, self.levels)),
                (finish_rows, (0, 1, self._none, *self._rows_args(), self.obs, self.reward, *arrays)),
            ]
        which = "one vehicle" if self.n == 1 else f"{self.n} vehicles"
        compile_notice.prepare(calls, what=f"the plant kernel and the env's observation and reward for {which}")

    def compiled_step_one(self):
        """:func:`env_step_one`'s compiled function for this batch's argument types, called without dispatch.

        A numba dispatcher types every argument of every call to pick the compiled function (about
        30 ns an array, 1 us of the single env's 32 arguments); the single env's arguments are of
        fixed types (:func:`envs.rl.coach_env.check_action` makes the action an int64 array), so it
        calls the function that dispatch would pick.  ``Dispatcher.compile`` returns it (compiled by
        :meth:`prepare` already); the dispatcher itself where a numba version does not.
        """
        sig = compile_notice.signature(env_step_one, (self.levels[0], *self.one_args))
        fn = env_step_one.compile(sig)
        return fn if callable(fn) else env_step_one

    def _finish_tail(self) -> tuple:
        """The env's own arguments of :func:`finish_step` (after the plant's ``P, SV, SA, OA, OV``)."""
        return (
            self.prev,
            self._all,
            self._none,
            self.dref,
            self.aref,
            self.w,
            self.lim,
            self.T_c,
            self.parts,
            self.reward,
            self.history,
            self.privileged,
            self.v_scale,
            self.p_scale,
            self.obs,
        )

    # --- episodes ---------------------------------------------------------------------
    def load(self, k: int, run: RunSpec, cfg: ModelConfig) -> None:
        """Write run ``run`` with model ``cfg`` into row ``k`` (takes effect at the row's reset)."""
        if self.effects is not None:
            cfg = replace(cfg, effects=self.effects)
        self.plant.load_row(k, run, cfg)
        self.dref[k] = distance_ref(run.v0_kmh, run.kind)
        self.aref[k] = air_ref(self.n_axles, cfg.vehicle.V_c, float(self.plant.p_max[k]))

    def reset_rows(self, mask: np.ndarray, rngs, runs=None) -> None:
        """Start new episodes in the rows of ``mask``, each drawn with ``rngs[k]`` (or given in ``runs[k]``)."""
        idx = np.flatnonzero(mask)
        for k in idx:
            run, cfg = runs[k] if runs is not None and runs[k] is not None else self.conditions.draw(rngs[k])
            self.load(int(k), run, cfg)
        m = np.asarray(mask, dtype=np.bool_)
        p = self.plant
        p.reset(m)
        # the reward's memory of the last level and phase (whole numbers in float: as p.level and p.phase give them)
        self.prev[0, idx] = p.SA[SA_LEVEL, idx]
        self.prev[1, idx] = p.SA[SA_PHASE, idx]
        self.parts[idx] = 0.0
        self.reward[idx] = 0.0
        write_obs(p.P, p.SV, p.SA, p.OA, m, m, self.history, self.privileged, self.v_scale, self.p_scale, self.obs)

    # --- stepping ---------------------------------------------------------------------
    def set_levels(self, levels: np.ndarray) -> None:
        """Copy checked integer levels ``(n, n_axles)`` in -3..3 into the level buffer."""
        self.levels[...] = levels

    def step(self) -> None:
        """Advance one ECU cycle for every row not yet done (done rows stay as they are, reward 0)."""
        p = self.plant
        p.advance(self.levels)  # the one kernel call (nothing stepped when a level is out of range)
        finish_step(p.P, p.SV, p.SA, p.OA, p.OV, *self._finish_tail())

    def step_out(self, restart: np.ndarray | None = None, rngs=None) -> tuple[np.ndarray, np.ndarray, tuple]:
        """:meth:`step`, returning fresh copies of the observation and the reward and the ``info`` arrays.

        The arrays are :func:`envs.rl.info.info_arrays`'s (``batch_info`` makes the ``info`` dict);
        everything after the kernel is one pass over the rows (:func:`finish_rows`).  After a reset
        of some rows, :meth:`refresh_rows` writes their new values into what this returned.

        ``restart`` (bool per row, with their generators ``rngs``): rows that were done before the
        step (the kernel left them as they are) and start new episodes instead of being finished,
        with the numbers of :meth:`reset_rows` and then :meth:`refresh_rows` after the step.  With
        two threads or more the restarts (Python, holding the GIL) run in this thread while the
        workers finish the other rows (compiled, without the GIL): the restarts took most of what
        a step adds to the kernel in the steady state of a large batch, and a second thread on the
        finishing pass saved less than running the restarts beside it does.
        """
        p = self.plant
        p.advance(self.levels)
        out = self._free_outputs()
        has_restart = restart is not None and bool(restart.any())
        args = (restart if has_restart else self._none, *self._rows_args(), *out)
        nt = p.threads()  # as many threads as the kernel's stepper, each on its own rows (the rows are independent)
        if nt <= 1:
            finish_rows(0, 1, *args)
            if has_restart:
                self.reset_rows(restart, rngs)
        elif has_restart:
            workers = nt - 1
            started = [threading.Event() for _ in range(workers)]

            def finish(t):
                started[t].set()  # a worker waits for the GIL to start; this thread gives it up until then
                finish_rows(t, workers, *args)  # which releases it

            futures = [worker_pool(workers).submit(finish, t) for t in range(workers)]
            for e in started:
                e.wait()
            try:
                self.reset_rows(restart, rngs)
            finally:  # the workers write into the batch's arrays: never return before they are done
                for f in futures:
                    f.result()
        else:
            futures = [worker_pool(nt - 1).submit(finish_rows, t, nt, *args) for t in range(1, nt)]
            finish_rows(0, nt, *args)
            for f in futures:
                f.result()
        if has_restart:
            self.refresh_rows(restart, out[0], out[1], out[2:])
        return out[0], out[1], out[2:]

    def _free_outputs(self) -> tuple:
        """Arrays for :meth:`step_out` to return: a set returned before that nothing references any more, or new ones.

        Fresh arrays of a large batch cost the step its page faults (about 1 ms at 4096 rows, a
        few per cent of the step).  A set is reused only when the batch holds the sole reference to
        each of its arrays: whoever keeps an observation, a reward, an ``info`` value (a view of its
        array) or anything made from them without a copy keeps its set from being reused.
        """
        for out in self._outputs:
            if all(c == _HELD_REFS for c in _refcounts(out)):
                return out
        out = (np.empty_like(self.obs), np.empty(self.n), *info_arrays(self.n, self.n_axles, len(PARTS)))
        if len(self._outputs) < 4:
            self._outputs.append(out)
        return out

    def refresh_rows(self, mask: np.ndarray, obs: np.ndarray, reward: np.ndarray | None, arrays: tuple) -> None:
        """Write the rows of ``mask`` (just reset) into what :meth:`step_out` returned: observation, reward, ``info``.

        ``reward=None`` keeps the step's rewards (Gymnasium's same-step autoreset returns them).
        """
        rows = np.flatnonzero(mask)
        obs[rows] = self.obs[rows]
        if reward is not None:
            reward[rows] = self.reward[rows]
        p = self.plant
        write_info(p.P, p.SV, p.SA, p.OA, p.AX, self.parts, rows, *arrays)

    def _rows_args(self) -> tuple:
        """:func:`finish_rows`'s arguments after the row range and before the returned arrays."""
        p = self.plant
        return (
            p.P,
            p.SV,
            p.SA,
            p.OA,
            p.OV,
            p.AX,
            self.prev,
            self.dref,
            self.aref,
            self.w,
            self.lim,
            self.T_c,
            self.parts,
            self.reward,
            self.history,
            self.privileged,
            self.v_scale,
            self.p_scale,
            self.obs,
        )

    @property
    def done(self) -> np.ndarray:
        """Rows whose run is over (standstill, or a drag test's time)."""
        return self.plant.done

    def mark_done(self, mask: np.ndarray) -> None:
        """Stop the rows of ``mask`` (cut by a time limit) so that the kernel no longer steps them."""
        self.plant.mark_done(mask)

    # --- info -------------------------------------------------------------------------
    def info_row(self, k: int, privileged: bool = True) -> StepInfo:
        """Return row ``k``'s values and reward parts now, as a single env's ``info`` (:mod:`envs.rl.info`).

        ``v`` [m/s], ``x`` [m], ``t`` [s], per axle ``slide``, ``psi``, ``mu``, ``pressure`` [Pa],
        ``wheel_speed`` [m/s] and ``watchdog``, then ``rewards``; ``privileged=False`` leaves out the
        true values (``v`` ... ``wheel_speed``) and keeps ``t``, ``watchdog`` and ``rewards``.
        """
        p = self.plant
        snap = np.empty(snapshot_size(self.n_axles))
        write_snapshot(p.P, p.SV, p.SA, p.OA, p.AX, self.parts, k, snap)
        return step_info(StepInfo if privileged else LeanStepInfo, snap)

    def info_batch(self) -> dict:
        """Return the same values for all rows, batched as a Gymnasium vector env's ``info`` (with ``_key`` masks)."""
        p = self.plant
        arrays = info_arrays(self.n, self.n_axles, len(PARTS))
        write_info(p.P, p.SV, p.SA, p.OA, p.AX, self.parts, self._row_index, *arrays)
        return batch_info(*arrays)
