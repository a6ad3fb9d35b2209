"""The single env wsp/Coach-v0 (and wsp/EmuTrailer-v0): API checks, determinism, pickling, spaces, conditions."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.model.params import KMH
from envs.model.plant import RunSpec
from envs.model.rail import condition
from envs.rl import observation
from envs.rl.coach_env import CoachEnv
from envs.rl.conditions import (
    DEFAULT_RANGES,
    FixedConditions,
    RandomConditions,
    Ranges,
    draw_run,
    draw_runs,
    make_conditions,
)

#: Warnings that check_env may emit and that we accept (docs/env.md, "check_env allow-list"): none so far.
ALLOWED_WARNINGS: tuple[str, ...] = ()

IDS = sorted(envs.ENV_IDS)


def _check_no_warnings(fn, *args, **kwargs):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    bad = [str(w.message) for w in caught if not any(a in str(w.message) for a in ALLOWED_WARNINGS)]
    assert not bad, bad


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("kwargs", [{}, {"obs_mode": "privileged", "history": 3, "render_mode": "rgb_array"}])
def test_gymnasium_check_env(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    _check_no_warnings(check_env, env.unwrapped)


def test_sb3_check_env_single_and_continuous():
    from stable_baselines3.common.env_checker import check_env as sb3_check

    from envs.rl.sb3_vec import ContinuousLevels

    _check_no_warnings(sb3_check, CoachEnv(), warn=True)
    _check_no_warnings(sb3_check, ContinuousLevels(CoachEnv()), warn=True)


def test_registration_is_idempotent_and_has_time_limit():
    envs.register_envs()
    envs.register_envs()
    env = gym.make("wsp/Coach-v0")
    assert env.spec.max_episode_steps == envs.MAX_EPISODE_STEPS
    assert isinstance(env.unwrapped, CoachEnv)
    env = gym.make("wsp/EmuTrailer-v0", max_episode_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        _, _, term, trunc, _ = env.step(np.full(4, 6))
    assert trunc and not term
    assert env.unwrapped.model_config.vehicle.name == "emu_trailer"


def _rollout(env, seed, n, act_seed=0):
    rng = np.random.default_rng(act_seed)
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, False, False, info)]
    for _ in range(n):
        res = env.step(rng.integers(3, 7, size=4))
        out.append(res)
        if res[2] or res[3]:
            out.append(env.reset())
    return out


def _same(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y)
    else:
        assert np.array_equal(a, b), (a, b)


def test_seeded_rollouts_are_bit_identical():
    kw = dict(conditions={"mode": "random", "v0_min_kmh": 30.0, "v0_max_rel": 0.3})  # short runs: several resets
    a = _rollout(gym.make("wsp/Coach-v0", **kw), seed=11, n=400)
    b = _rollout(gym.make("wsp/Coach-v0", **kw), seed=11, n=400)
    _same(a, b)
    c = _rollout(gym.make("wsp/Coach-v0", **kw), seed=12, n=5)
    assert not np.array_equal(a[0][0], c[0][0]) or a[0][4]["mu"][0] != c[0][4]["mu"][0]
    assert sum(1 for r in a if len(r) == 2) >= 2  # resets happened inside the rollout


def test_pickle_round_trip_continues_identically():
    env = gym.make("wsp/Coach-v0", conditions="low")
    env.reset(seed=3)
    rng = np.random.default_rng(1)
    for _ in range(30):
        env.step(rng.integers(0, 7, size=4))
    clone = pickle.loads(pickle.dumps(env))
    acts = rng.integers(0, 7, size=(40, 4))
    _same([env.step(a) for a in acts], [clone.step(a) for a in acts])
    _same(env.reset(seed=9), clone.reset(seed=9))


@pytest.mark.parametrize(
    "action, what",
    [
        (np.full(3, 6), "shape"),
        (np.full((1, 4), 6), "shape"),
        (np.full(4, 6.0), "dtype"),
        (np.array([6, 6, 7, 6]), "outside"),
        (np.array([6, -1, 6, 6]), "outside"),
    ],
)
def test_bad_actions_raise_value_error(action, what):
    env = CoachEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=what):
        env.step(action)


def test_lists_and_other_integer_dtypes_are_accepted():
    env = CoachEnv()
    env.reset(seed=0)
    o1 = env.step([6, 6, 6, 6])[0]
    env.reset(seed=0)
    o2 = env.step(np.full(4, 6, dtype=np.int8))[0]
    assert np.array_equal(o1, o2)


def test_info_and_privileged_observation_match_the_plant():
    env = CoachEnv(obs_mode="privileged", history=2, conditions="low")
    obs, info = env.reset(seed=0)
    n = 4
    p = env.plant
    for k in range(60):
        obs, rew, term, trunc, info = env.step(np.array([6, 5, 4, 2]) if k % 7 else np.full(4, 0))
        assert env.observation_space.contains(obs)
        assert info["v"] == p.v[0] and info["x"] == p.x[0] and info["t"] == p.t[0]
        for key in ("slide", "psi", "mu", "pressure", "wheel_speed", "watchdog"):
            assert np.array_equal(info[key], getattr(p, key)[0]), key
        priv = obs[-(4 * n + 1) :]
        vs = env.core.v_scale
        assert priv[0] == np.float32(np.clip(p.v[0] / vs, -0.1, 1.5))
        assert np.array_equal(priv[1 : 1 + n], np.clip(p.slide[0], -1, 1).astype(np.float32))
        assert np.array_equal(priv[1 + n : 1 + 2 * n], np.clip(p.psi[0] / 0.4, -2.5, 2.5).astype(np.float32))
        assert np.array_equal(priv[1 + 2 * n : 1 + 3 * n], np.clip(p.mu[0] / 0.4, 0, 2.5).astype(np.float32))
        assert np.allclose(priv[1 + 3 * n :], p.pressure[0] / p.configs[0].vehicle.p_max_R, atol=1e-6)
        # the ECU block of this cycle
        B = observation.block_size(n)
        assert np.allclose(obs[:n], p.v_meas[0] / vs, atol=1e-6)
        assert np.allclose(obs[3 * n : 4 * n], np.clip(p.sigma_kmh[0] / 30.0, -6, 6), atol=1e-5)
        assert np.array_equal(obs[4 * n : 5 * n], (p.level[0] / 3.0).astype(np.float32))
        assert np.array_equal(obs[5 * n : 6 * n], (p.phase[0] / 2.0).astype(np.float32))
        assert obs[6 * n + 1] == np.float32(p.demand[0])
        if k:
            assert np.array_equal(obs[B : 2 * B], prev[:B])  # history: last cycle's block  # noqa: F821
        prev = obs.copy()  # noqa: F841
    assert np.isclose(info["v"], p.v[0]) and obs.dtype == np.float32


def test_observation_stays_in_bounds_under_extreme_actions():
    env = CoachEnv(obs_mode="privileged", conditions={"mode": "random", "p_dry": 0.0, "mu_min": (0.02, 0.04)})
    space = env.observation_space
    assert np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))
    assert space.high.max() <= 10 and space.low.min() >= -6
    for seed, act in ((0, np.full(4, 6)), (1, np.full(4, 0)), (2, np.array([0, 6, 3, 1]))):
        obs, _ = env.reset(seed=seed)
        for _ in range(300):
            obs, _, term, _, _ = env.step(act)
            assert space.contains(obs), obs
            if term:
                break


def test_names_and_layout_agree():
    for h, priv in ((1, False), (3, True)):
        names = observation.names(4, h, priv)
        assert len(names) == observation.obs_size(4, h, priv) == len(observation.bounds(4, h, priv)[0])
    assert observation.names(4)[observation.block_size(4) - 3] == "v_ref"


def test_terminated_at_standstill_and_after_a_drag_test():
    env = CoachEnv(conditions=RunSpec(v0_kmh=40, condition="dry"))
    env.reset(seed=0)
    for k in range(400):
        _, _, term, _, info = env.step(np.full(4, 6))
        if term:
            break
    assert term and info["v"] < 0.5 * KMH and 40 < info["x"] < 90
    env = CoachEnv(conditions=RunSpec(v0_kmh=100, condition="low", kind="drag", drag_s=3.0))
    env.reset(seed=0)
    steps = 0
    while True:
        steps += 1
        _, rew, term, _, info = env.step(np.full(4, 4))
        if term:
            break
    assert steps == 30 and abs(info["v"] - 100 * KMH) < 1e-9
    assert info["rewards"]["distance"] == 0.0  # a drag test's distance is fixed


def test_render_rgb_array():
    env = gym.make("wsp/Coach-v0", render_mode="rgb_array", conditions="low")
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.full(4, 6))
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3 and img.std() > 0


def test_reset_with_a_given_run():
    env = CoachEnv()
    run = RunSpec(v0_kmh=77.0, condition="sudden", gradient_permille=-20.0)
    env.reset(seed=0, options={"run": run})
    assert env.run == run and env.plant.v[0] == pytest.approx(77.0 * KMH)


# --- conditions --------------------------------------------------------------------------------------------


def test_draw_run_uses_only_its_generator_and_covers_the_ranges():
    a = draw_runs(5, 400)
    b = draw_runs(5, 400)
    assert a == b
    runs = [r for r, _ in a]
    conts = [r.contamination() for r in runs]
    dry = [c for c in conts if c.mu_min == c.mu_max]
    wet = [c for c in conts if c.mu_min != c.mu_max]
    assert 0.15 < len(dry) / len(runs) < 0.35
    assert all(0.02 <= c.mu_min <= 0.15 for c in wet) and min(c.mu_min for c in wet) < 0.03
    assert max(c.mu_min for c in wet) > 0.14
    assert any(c.segments for c in dry) and any(c.segments for c in wet)
    assert any(c.noise_std > 0 for c in conts)
    stops = [r for r in runs if r.kind == "stop"]
    assert max(r.v0_kmh for r in stops) <= 176.0 + 1e-9 and max(r.v0_kmh for r in stops) > 165
    assert {r.mode for r in runs} == {"R", "P"} and any(r.kind == "drag" for r in runs)
    grads = [r.gradient_permille for r in runs]
    assert max(abs(g) for g in grads) <= 50 and min(grads) < -40 and max(grads) > 40
    t_rest = [c.recovery.t_rest for _, c in a]
    assert 2.4 <= min(t_rest) < 2.6 and 3.4 < max(t_rest) <= 3.6
    e = [(c.recovery.E_min, c.recovery.E_lim) for _, c in a]
    assert all(lo < hi for lo, hi in e) and len({x for x, _ in e}) > 100


def test_draws_are_packable_for_both_presets():
    from envs.model.plant import Plant

    for preset in ("coach", "emu_trailer"):
        rs = draw_runs(0, 200, preset=preset)
        Plant.build([r for r, _ in rs], [c for _, c in rs])


def test_make_conditions_forms():
    assert make_conditions(None).ranges == DEFAULT_RANGES
    assert isinstance(make_conditions("low"), FixedConditions)
    fixed = make_conditions({"mode": "fixed", "v0_kmh": 160, "brake_mode": "P", "condition": "sudden", "perturb": True})
    r1, c1 = fixed.draw(np.random.default_rng(0))
    r2, c2 = fixed.draw(np.random.default_rng(0))
    assert r1 == r2 and c1 == c2 and r1.mode == "P"
    assert r1.contamination().noise_std == 0.05 and r1.contamination().segments == condition("sudden").segments
    assert 2.4 <= c1.recovery.t_rest <= 3.6
    rnd = make_conditions({"mode": "random", "p_dry": 1.0, "mu_min": [0.05, 0.06]})
    assert isinstance(rnd, RandomConditions) and rnd.ranges.mu_min == (0.05, 0.06)
    run, _ = draw_run(np.random.default_rng(1), rnd.ranges)
    assert run.contamination().mu_min >= 0.25
    for bad in (
        {"mode": "random", "p_dry": 2.0},
        {"mode": "random", "nope": 1},
        {"mode": "sometimes"},
        {"mode": "fixed", "speed": 3},
        "not_a_condition",
        3.5,
    ):
        with pytest.raises(ValueError):
            make_conditions(bad)
    with pytest.raises(ValueError, match="mu_min"):
        Ranges(mu_min=(0.2, 0.1)).validate()


def test_effects_can_be_randomised_per_episode():
    ranges = make_conditions({"mode": "random", "effects": ["sensor", "pneumatic_lag"], "p_effect": 0.5}).ranges
    seen = set()
    for run, cfg in draw_runs(2, 40, ranges=ranges):
        seen |= cfg.effects
        assert {"adhesion_recovery", "lever_hysteresis"} <= cfg.effects
        if "sensor" in cfg.effects:
            assert 60 <= cfg.params_of("sensor").teeth <= 120
    assert {"sensor", "pneumatic_lag"} <= seen
    assert draw_runs(2, 5) == draw_runs(2, 5, ranges=DEFAULT_RANGES)  # the nominal draws are untouched
    with pytest.raises(ValueError):
        make_conditions({"mode": "random", "effects": ["adhesion_recovery"]})
    with pytest.raises(ValueError):
        make_conditions({"mode": "random", "effects": ["warp_drive"]})


def test_bad_env_arguments():
    for kw in (
        {"obs_mode": "true"},
        {"history": 0},
        {"render_mode": "human"},
        {"reward": {"speed": 1.0}},
        {"preset": "tram"},
        {"effects": ["warp_drive"]},
    ):
        with pytest.raises(ValueError):
            CoachEnv(**kw)
