"""The single env's ``info``: the values it always held, fresh arrays each step, and the lean variant."""

from __future__ import annotations

import pickle

import gymnasium as gym
import numpy as np

import envs  # noqa: F401
from envs.model.layout import AX_RT, OA_MU, OA_PSI, OA_SLIDE, OA_WDON, SA_OM, SA_P, SV_STEP, SV_V, SV_X
from envs.rl.reward import PARTS


def _reference(core, k=0):
    """``info`` as it was built before the cached views: by indexing the plant each time."""
    p = core.plant
    return {
        "v": float(p.SV[k, SV_V]),
        "x": float(p.SV[k, SV_X]),
        "t": float(p.SV[k, SV_STEP] * p.dt),
        "slide": p.OA[OA_SLIDE, k].copy(),
        "psi": p.OA[OA_PSI, k].copy(),
        "mu": p.OA[OA_MU, k].copy(),
        "pressure": p.SA[SA_P, k].copy(),
        "wheel_speed": p.SA[SA_OM, k] * p.AX[k, :, AX_RT],
        "watchdog": p.OA[OA_WDON, k] > 0,
        "rewards": dict(zip(PARTS, core.parts[k].tolist())),
    }


def _same(a, b):
    assert list(a) == list(b)
    for key in a:
        if isinstance(a[key], np.ndarray):
            assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        else:
            assert type(a[key]) is type(b[key]) and a[key] == b[key], key


def test_info_holds_what_it_always_held_in_fresh_arrays():
    env = gym.make("wsp/Coach-v0", conditions="very_low")
    core = env.unwrapped.core
    obs, info = env.reset(seed=3)
    _same(info, _reference(core))
    kept, wd = [], False
    for i in range(300):  # a plain fill on very low adhesion locks the wheels; venting trips the watchdog
        a = np.full(4, 6) if i < 40 else np.full(4, 0)
        obs, r, term, trunc, info = env.step(a)
        _same(info, _reference(core))
        wd |= bool(info["watchdog"].any())
        kept.append((info, {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in info.items()}))
        if term or trunc:
            break
    assert wd, "the run never tripped the watchdog: the test does not see that value"
    for info, snap in kept:  # later steps did not change an earlier info
        for key in snap:
            if isinstance(snap[key], np.ndarray):
                np.testing.assert_array_equal(info[key], snap[key])
    info["pressure"][:] = -1.0  # nor does an info alias the plant
    info["slide"][:] = -1.0
    _same(env.unwrapped.core.info_row(0), _reference(core))


def test_lean_info_keeps_time_watchdog_and_rewards_and_the_env_pickles():
    env = gym.make("wsp/Coach-v0", conditions="low", privileged_info=False)
    _, info = env.reset(seed=1)
    assert sorted(info) == ["rewards", "t", "watchdog"]
    _, r, *_, info = env.step(np.full(4, 6))
    full = _reference(env.unwrapped.core)
    assert info["t"] == full["t"] and info["rewards"] == full["rewards"]
    np.testing.assert_array_equal(info["watchdog"], full["watchdog"])
    assert np.isclose(r, sum(info["rewards"].values()))
    env2 = pickle.loads(pickle.dumps(env.unwrapped))
    a = env2.step(np.full(4, 5))[-1]
    b = env.unwrapped.step(np.full(4, 5))[-1]
    assert sorted(a) == sorted(b) and a["rewards"] == b["rewards"]
