"""The native vector env against single envs, step by step, in every autoreset mode."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numba
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import envs  # noqa: F401
from envs.model.plant import RunSpec
from envs.rl.vector_env import CoachVectorEnv

SHORT = {"mode": "random", "v0_min_kmh": 30.0, "v0_max_rel": 0.35}  # short runs: several autoresets per test


def _same(a, b, where=""):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), (where, set(a) ^ set(b))
        for k in a:
            _same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, tuple):
        assert len(a) == len(b), where
        for j, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{j}]")
    elif isinstance(a, np.ndarray) and a.dtype == object:
        for x, y in zip(a, b):
            assert (x is None and y is None) or np.array_equal(x, y), where
    else:
        assert np.array_equal(a, b), (where, a, b)
        assert np.asarray(a).dtype == np.asarray(b).dtype, (where, np.asarray(a).dtype, np.asarray(b).dtype)


def _compare(n, mode, steps, seed=3, **kw):
    native = gym.make_vec(
        "wsp/Coach-v0", num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode=mode.value, **kw
    )
    assert isinstance(native, CoachVectorEnv) and native.metadata["autoreset_mode"] == mode
    sync = gym.make_vec(
        "wsp/Coach-v0", num_envs=n, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode}, **kw
    )
    _same(native.reset(seed=seed), sync.reset(seed=seed), "reset")
    rng = np.random.default_rng(seed)
    ends = 0
    for t in range(steps):
        a = rng.integers(3, 7, size=(n, 4))
        r1, r2 = native.step(a), sync.step(a)
        for j, name in enumerate(("obs", "reward", "terminated", "truncated", "info")):
            _same(r1[j], r2[j], f"step {t} {name}")
        ends += int((r1[2] | r1[3]).sum())
    return ends


@pytest.mark.parametrize("n", [1, 8])
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_equals_single_envs(n, mode):
    ends = _compare(n, mode, steps=260, conditions=SHORT)
    assert ends >= n  # every sub-env finished at least once: autoreset was exercised


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_truncation_equals_time_limit_wrapper(mode):
    assert _compare(4, mode, steps=70, max_episode_steps=30, obs_mode="privileged", history=2) >= 8


def test_vector_env_equals_single_envs_with_effects_randomised():
    effects = ["load_transfer", "pad_friction", "pneumatic_lag", "sensor", "wheel_diameter", "train_coupling"]
    assert (
        _compare(
            3,
            AutoresetMode.NEXT_STEP,
            steps=200,
            conditions={**SHORT, "effects": effects, "p_effect": 0.6},
            obs_mode="privileged",
        )
        >= 2
    )


def test_per_env_randomisation_and_seeding():
    vec = CoachVectorEnv(num_envs=6)
    vec.reset(seed=10)
    v0 = [r.v0_kmh for r in vec.runs]
    assert len(set(v0)) == 6
    single = gym.make("wsp/Coach-v0")
    single.reset(seed=12)
    assert single.unwrapped.run == vec.runs[2]
    vec.reset()  # no seed: the generators go on
    assert [r.v0_kmh for r in vec.runs] != v0
    vec.reset(seed=10)
    assert [r.v0_kmh for r in vec.runs] == v0


def test_disabled_mode_and_reset_mask():
    vec = CoachVectorEnv(num_envs=3, autoreset_mode="disabled", conditions=RunSpec(v0_kmh=30, condition="dry"))
    obs0, _ = vec.reset(seed=0)
    done = np.zeros(3, bool)
    for _ in range(200):
        obs, rew, term, trunc, _ = vec.step(np.full((3, 4), 6))
        done |= term
        assert np.all(rew[done & ~term] == 0.0)  # finished rows stay finished, reward 0
        if done.all():
            break
    assert done.all()
    obs, _ = vec.reset(options={"reset_mask": np.array([True, False, False])})
    assert np.array_equal(obs[0], obs0[0]) and not np.array_equal(obs[1], obs0[1])


def test_vector_env_rejects_bad_actions_and_pickles():
    vec = CoachVectorEnv(num_envs=2)
    vec.reset(seed=0)
    for bad, what in (
        (np.full((2, 3), 6), "shape"),
        (np.full((2, 4), 6.0), "dtype"),
        (np.array([[6, 6, 6, 6], [6, 9, 6, 6]]), r"actions\[1, 1\]"),
    ):
        with pytest.raises(ValueError, match=what):
            vec.step(bad)
    for _ in range(5):
        vec.step(np.full((2, 4), 5))
    clone = pickle.loads(pickle.dumps(vec))
    a = np.full((2, 4), 4)
    _same(vec.step(a), clone.step(a))
    with pytest.raises(ValueError, match="autoreset_mode"):
        CoachVectorEnv(num_envs=2, autoreset_mode="sometimes")


def test_a_batch_stepped_in_threads_equals_single_envs():
    """More than SERIAL_MAX rows: the kernel and the reward and observation pass run on the kernel's threads."""
    from envs.model.plant import SERIAL_MAX

    n = SERIAL_MAX + 2 * 8 + 3  # past the serial stepper, a last block that is not full
    assert CoachVectorEnv(num_envs=n).plant.threads() == min(numba.get_num_threads(), -(-n // 8))
    assert _compare(n, AutoresetMode.NEXT_STEP, steps=120, conditions=SHORT) >= 10  # resets between threaded steps


def test_what_a_step_returned_stays_as_it_was_while_anything_holds_it():
    """The step's arrays are reused only once nothing references them: kept values never change under the caller."""
    vec = CoachVectorEnv(num_envs=5, conditions=SHORT)
    vec.reset(seed=4)
    rng = np.random.default_rng(4)
    acts = [rng.integers(3, 7, size=(5, 4)) for _ in range(120)]
    kept = {}  # step -> what the caller keeps: the observation, a reward, an info value (a view), the whole info
    copies = {}
    for t, a in enumerate(acts):
        obs, rew, term, trunc, info = vec.step(a)
        if t % 10 == 0:
            kept[t] = (obs, rew, info["slide"], info["rewards"]["distance"], info)
            copies[t] = (obs.copy(), rew.copy(), info["slide"].copy(), info["rewards"]["distance"].copy())
            copies[t] += (pickle.loads(pickle.dumps(info)),)
        del obs, rew, term, trunc, info
    for t, held in kept.items():
        for j, (x, y) in enumerate(zip(held, copies[t])):
            _same(x, y, f"step {t} value {j}")
    # nothing held: the sets are reused, and their numbers are those of fresh arrays (the comparisons above)
    assert len(vec.core._outputs) <= 4
    kept.clear()
    n_sets = len(vec.core._outputs)
    for a in acts[:20]:
        obs = vec.step(a)[0]
        assert any(obs is out[0] for out in vec.core._outputs)  # a set of earlier steps, not a new one
        del obs
    assert len(vec.core._outputs) == n_sets
