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


def _read_every_way(make):
    """Each way of reading an ``info`` (on a fresh, unread one each time) and what it gives, as plain data."""
    import copy
    import json

    def plain(d):
        return {
            k: (plain(v) if isinstance(v, dict) else v.tolist() if isinstance(v, np.ndarray) else v)
            for k, v in d.items()
        }

    ways = {
        "items": lambda i: plain(dict(i.items())),
        "iter and []": lambda i: plain({k: i[k] for k in i}),
        "keys and values": lambda i: plain(dict(zip(i.keys(), i.values()))),
        "dict()": lambda i: plain(dict(i)),
        "{**}": lambda i: plain({**i}),
        "f(**)": lambda i: plain((lambda **kw: kw)(**i)),
        "copy": lambda i: plain(i.copy()),
        "copy.copy": lambda i: plain(copy.copy(i)),
        "deepcopy": lambda i: plain(copy.deepcopy(i)),
        "pickle": lambda i: plain(pickle.loads(pickle.dumps(i))),
        "json": lambda i: json.loads(json.dumps(i, default=lambda a: a.tolist())),
        "json, indent": lambda i: json.loads(json.dumps(i, indent=1, default=lambda a: a.tolist())),
        "repr": lambda i: repr(i),
        "|": lambda i: plain(i | {}),
    }
    return {name: way(make()) for name, way in ways.items()}


def test_an_info_reads_the_same_every_way_and_builds_nothing_for_other_keys():
    """The single env's ``info`` (:class:`envs.rl.info.StepInfo`) against the plant's values, by every read path."""
    from envs.rl.info import StepInfo

    env = gym.make("wsp/Coach-v0", conditions="low").unwrapped
    env.reset(seed=2)
    for _ in range(30):
        *_, info = env.step(np.full(4, 6))
    ref = _reference(env.core)
    snap = env.core.snap.copy()

    def make():
        from envs.rl.info import step_info

        return step_info(StepInfo, snap.copy())

    got = _read_every_way(make)
    expected = _read_every_way(lambda: ref)
    for name in got:
        assert got[name] == expected[name], name
    _same(info, ref)

    fresh = make()  # what SB3 asks of every step's info: answered without building the values
    assert "episode" not in fresh and fresh.get("episode") is None and len(fresh) == len(ref)
    assert "pressure" in fresh and fresh._snap is not None, "a key's presence built the values"
    try:
        fresh["episode"]
    except KeyError:
        pass
    else:
        raise AssertionError("an info returned a key it does not hold")
    assert fresh._snap is not None
    fresh["terminal_observation"] = 1.0  # a wrapper's write keeps every value
    assert list(fresh)[:-1] == list(ref) and fresh["terminal_observation"] == 1.0
    assert fresh["pressure"].tolist() == ref["pressure"].tolist() and make() != {} and make() != ref.keys()
    other = make()
    assert other == dict(other) and other == other.copy()  # values compared as the same objects
    assert type(make().copy()) is dict and type(pickle.loads(pickle.dumps(make()))) is dict
    try:
        StepInfo(snap)
    except TypeError:
        pass
    else:
        raise AssertionError("StepInfo(snap) made an info without its snapshot")
