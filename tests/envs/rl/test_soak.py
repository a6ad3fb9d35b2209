"""The soak benchmark's short version: random actions, conditions, effects and resets; no NaN, flat memory.

``python bench/soak.py`` runs 10^7 env-steps (minutes, not in CI); here about
30 000 env-steps, enough to cross hundreds of episode ends and a dozen full
resets with every effect drawn.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "bench"))
try:
    import soak
finally:
    sys.path.remove(str(ROOT / "bench"))


def test_short_soak_stays_finite_with_flat_memory():
    res = soak.soak(steps=30_000, num_envs=64, seed=3, reset_every=40, samples=20)
    assert res["non_finite"] is None
    assert res["env_steps"] >= 30_000 and res["episodes_ended_or_reset"] > 64 * 10
    assert res["rss_samples"] >= 10
    assert res["rss_growth_max_pct"] < soak.GROWTH_LIMIT_PCT, res
    assert res["ok"] is True


def test_soak_reports_the_first_non_finite_value(monkeypatch):
    """The check can fail: a NaN slipped into one reward is found and named, and the soak is not ok."""
    from envs.rl.vector_env import CoachVectorEnv

    real_step = CoachVectorEnv.step
    calls = {"n": 0}

    def step(self, actions):
        obs, rew, term, trunc, info = real_step(self, actions)
        calls["n"] += 1
        if calls["n"] == 7:
            rew = rew.copy()
            rew[2] = np.nan
        return obs, rew, term, trunc, info

    monkeypatch.setattr(CoachVectorEnv, "step", step)
    res = soak.soak(steps=4 * 20, num_envs=4, seed=0, reset_every=0)
    assert res["non_finite"] == "reward[2] = nan" and res["ok"] is False and res["vector_steps"] == 7


def test_soak_draws_effects_beyond_the_nominal_model():
    from envs.model.effects import NOMINAL
    from envs.rl.conditions import make_conditions

    cond = make_conditions(soak.soak_conditions())
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(40):
        seen |= set(cond.draw(rng)[1].effects)
    assert NOMINAL < seen and len(seen - NOMINAL) >= 5


@pytest.mark.parametrize(
    "arrays, expected",
    [
        ({"a": np.zeros(3)}, None),
        ({"a": np.array([[0.0, -np.inf]])}, "a[0, 1] = -inf"),
        ({"a": np.zeros(2), "b": np.array([np.nan])}, "b[0] = nan"),
    ],
)
def test_first_non_finite(arrays, expected):
    assert soak.first_non_finite(arrays) == expected
