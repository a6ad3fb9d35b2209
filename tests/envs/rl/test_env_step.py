"""The single env's compiled step (:func:`envs.rl.episodes.env_step_one`): the plant stepper's numbers, one type."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401
from envs.rl.episodes import env_step_one
from envs.rl.info import snapshot_size, write_snapshot

STATE = ("SV", "SA", "OA", "OV")


@pytest.mark.parametrize("effects", [None, "all"])
def test_the_env_step_is_the_plant_stepper_then_reward_and_observation_bit_for_bit(effects):
    """Against the batch's general path: levels set, the plant's ``step_cycle_one``, then ``finish_step``."""
    from envs.model.effects import EFFECTS

    kw = {"conditions": "low", "effects": None if effects is None else tuple(EFFECTS)}
    a_env = gym.make("wsp/Coach-v0", **kw).unwrapped
    b_env = gym.make("wsp/Coach-v0", **kw).unwrapped
    a_env.reset(seed=4)
    b_env.reset(seed=4)
    b = b_env.core
    snap = np.empty(snapshot_size(b.n_axles))
    rng = np.random.default_rng(0)
    steps = 0
    for _ in range(2000):
        act = rng.integers(1, 7, size=4)  # every level, more often filling: the vehicle stops
        obs, r, term, _, info = a_env.step(act)
        b.set_levels(act[None] - 3)
        b.step()  # the plant's own stepper (kernel.step_cycle_one) and finish_step
        done = write_snapshot(b.plant.P, b.plant.SV, b.plant.SA, b.plant.OA, b.plant.AX, b.parts, 0, snap)
        np.testing.assert_array_equal(obs, b.obs[0])
        assert r == b.reward[0] and term == done
        np.testing.assert_array_equal(a_env.core.snap, snap)
        for name in STATE:
            np.testing.assert_array_equal(getattr(a_env.core.plant, name), getattr(b.plant, name), err_msg=name)
        steps += 1
        if term:
            break
    assert steps > 20 and term, "the episode ended too early or not at all: the comparison saw too little"


def test_every_integer_action_steps_the_one_compiled_type():
    """int32, uint8, strided, read-only actions and lists step as int64 does, and compile nothing new."""
    env = gym.make("wsp/Coach-v0", conditions="low").unwrapped
    ref = gym.make("wsp/Coach-v0", conditions="low").unwrapped
    env.reset(seed=1)
    ref.reset(seed=1)
    n_sigs = len(env_step_one.signatures)
    strided = np.zeros(8, dtype=np.int64)
    readonly = np.full(4, 5, dtype=np.int64)
    readonly.flags.writeable = False
    for i, act in enumerate(
        [
            np.array([6, 5, 4, 3], dtype=np.int32),
            np.array([2, 6, 6, 1], dtype=np.uint8),
            strided[::2],
            readonly,
            [3, 4, 5, 6],
            np.array([6, 6, 6, 6], dtype=np.uint64),
        ]
    ):
        if i == 2:
            strided[::2] = [5, 6, 5, 6]
        got = env.step(act)
        want = ref.step(np.asarray(act).astype(np.int64))
        np.testing.assert_array_equal(got[0], want[0])
        assert got[1] == want[1]
    assert len(env_step_one.signatures) == n_sigs, env_step_one.signatures
    with pytest.raises(ValueError, match=r"action\[1\] = 18446744073709551615 is outside 0\.\.6"):
        env.step(np.array([3, 2**64 - 1, 3, 3], dtype=np.uint64))
    with pytest.raises(ValueError, match=r"action\[0\] = 7 is outside 0\.\.6"):
        env.step(np.array([7, 3, 3, 3], dtype=np.int16))
    with pytest.raises(ValueError, match="dtype float64"):
        env.step(np.full(4, 3.0))


def test_an_env_pickled_before_the_compiled_step_steps_after_unpickling():
    """A pickle of a core without the snapshot and bound arguments (as pickled before them) gets both."""
    import pickle

    env = gym.make("wsp/Coach-v0", conditions="low").unwrapped
    env.reset(seed=0)
    state = env.__dict__.copy()
    del state["_step_one"]
    core = state["core"]
    old = core.__dict__.copy()
    del old["snap"], old["one_args"]
    blob = pickle.dumps((old, state))
    old2, state2 = pickle.loads(blob)
    core2 = object.__new__(type(core))
    core2.__setstate__(old2)
    state2["core"] = core2
    env2 = object.__new__(type(env))
    env2.__setstate__(state2)
    a = env.step(np.full(4, 5))
    b = env2.step(np.full(4, 5))
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1] and b[4]["pressure"].tolist() == a[4]["pressure"].tolist()
