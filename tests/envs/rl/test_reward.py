"""The reward means what it says: parts, weights, and the ranking of controllers on 30 randomised episodes."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from envs.model.ecu import Controller, NoWsp
from envs.model.params import KMH
from envs.model.plant import RunSpec
from envs.rl.coach_env import CoachEnv
from envs.rl.conditions import draw_runs
from envs.rl.reward import DEFAULT_WEIGHTS, PARTS, RewardConfig
from envs.rl.vector_env import run_controller

RANKING_SEED = 0  # the 30 randomised episodes of the ranking (docs/env.md)
N_EPISODES = 30
#: "Inside the wheel-protection limit" (docs/env.md): over-slide (the slide part's raw cost) at most 0.5 % of the
#: axle-braking time, i.e. no excursion beyond the limit worth mentioning.
INSIDE_LIMIT = 0.005
CLEARLY_SHORTER = 0.95  # mean stopping distance at most 95 % of the other's


class SlideRegulator(Controller):
    """Privileged: regulate each axle's slide speed at ``frac`` of the wheel-protection limit (with hysteresis).

    The error is that of a one-cycle look-ahead ``dv + kd (dv - dv_prev)``
    against the target; a band of ``band`` (relative) around it holds, beyond
    it U1/P1, far beyond it U3/P3.
    """

    privileged = True

    def __init__(self, frac: float, kd: float = 1.0, band=(0.4, 0.1), limits: RewardConfig | None = None):
        self.frac, self.kd, self.band = frac, kd, band
        self.lim = (limits or RewardConfig()).limits()
        self.name = f"slide_reg_{frac:g}"

    def reset(self, n, n_axles, seed=None):
        """Forget the previous slide speeds."""
        super().reset(n, n_axles, seed)
        self.prev = None

    def act(self, obs):
        """Levels from the look-ahead slide-speed error."""
        v = obs.v[:, None]
        dv = obs.slide * np.maximum(v, 0.5)
        prev = dv if self.prev is None else self.prev
        self.prev = dv.copy()
        target = self.frac * np.clip(self.lim[0] * v, self.lim[1], self.lim[2])
        e = (dv + self.kd * (dv - prev) - target) / target
        hi, lo = self.band
        return np.select([e > hi, e > lo, e > -lo, e > -hi], [-3, -1, 0, 1], 3).astype(np.int64)


class PeakSlideRegulator(Controller):
    """Privileged: regulate the true relative slide near the adhesion peak (4 %): long, air-hungry stops."""

    privileged = True
    name = "peak_reg"

    def act(self, obs):
        """Levels from the relative slide error against 4 %."""
        e = (obs.slide - 0.04) / 0.04
        return np.select([e > 0.5, e > 0.15, e > -0.15, e > -0.5], [-3, -1, 0, 1], 3).astype(np.int64)


class OverVent(Controller):
    """A deliberately nervous WSP: at 1 km/h of slide or -1.5 m/s^2 it vents for 0.6 s, otherwise P1."""

    name = "over_vent"

    def reset(self, n, n_axles, seed=None):
        """No axle venting."""
        super().reset(n, n_axles, seed)
        self.hold = np.zeros((n, n_axles), dtype=np.int64)

    def act(self, obs):
        """U3 while a trigger is recent, else P1."""
        trig = (obs.sigma_kmh > 1.0) | (obs.acc < -1.5)
        self.hold = np.where(trig, 6, np.maximum(self.hold - 1, 0))
        return np.where(self.hold > 0, -3, 1).astype(np.int64)


def _controllers() -> list[Controller]:
    out = [NoWsp(), SlideRegulator(0.7), SlideRegulator(0.5), SlideRegulator(1.6), PeakSlideRegulator(), OverVent()]
    try:
        from baselines.registry import CONTROLLERS
    except ImportError:
        return out
    return out + [CONTROLLERS["msg1"]()]


@functools.lru_cache(maxsize=1)
def ranking() -> dict:
    """Per controller: mean return, distance, lock time, over-slide share and relative air on the 30 episodes."""
    runs = draw_runs(RANKING_SEED, N_EPISODES)
    w = DEFAULT_WEIGHTS
    out = {}
    for c in _controllers():
        o = run_controller(c, runs)
        assert o["finished"].sum() >= N_EPISODES - 3, c.name
        axle_time = 4 * o["steps"].sum() * 0.1
        out[c.name] = {
            "return": float(o["return"].mean()),
            "distance_m": float(o["distance_m"].mean()),
            "lock_s": float(-o["parts"]["lock"].sum() / w["lock"]) + 0.0,  # + 0.0: no "-0.00"
            "over": float(-o["parts"]["slide"].sum() / w["slide"] / axle_time) + 0.0,
            "air": float(-o["parts"]["air"].mean() / w["air"]),
        }
    return out


def test_protected_stops_score_above_unprotected():
    r = ranking()
    assert r["none"]["lock_s"] > 100
    for name in r:
        if name != "none" and r[name]["lock_s"] < 1.0:
            assert r[name]["return"] > r["none"]["return"] + 10, name


def _qualifies(a: dict, b: dict) -> bool:
    """``a`` stops clearly shorter than ``b`` without locks, inside the limit, with no more air."""
    return (
        a["distance_m"] <= CLEARLY_SHORTER * b["distance_m"]
        and a["lock_s"] == 0.0
        and a["over"] <= INSIDE_LIMIT
        and a["air"] <= b["air"]
    )


def test_shorter_protected_thrifty_stop_scores_above_a_longer_one():
    r = ranking()
    pairs = [(a, b) for a in r for b in r if a != b and _qualifies(r[a], r[b])]
    assert ("slide_reg_0.7", "slide_reg_0.5") in pairs and ("slide_reg_0.7", "peak_reg") in pairs
    for a, b in pairs:
        assert r[a]["return"] > r[b]["return"], (a, b, r[a], r[b])


def test_msg1_ranks_below_the_regulator_inside_the_limit():
    r = ranking()
    if "msg1" not in r:
        pytest.skip("baselines.msg1 is not there")
    if _qualifies(r["slide_reg_0.7"], r["msg1"]):
        assert r["slide_reg_0.7"]["return"] > r["msg1"]["return"]
    assert r["msg1"]["return"] > r["over_vent"]["return"]


def test_trading_treads_for_metres_does_not_pay():
    r = ranking()
    far, near = r["slide_reg_1.6"], r["slide_reg_0.7"]
    assert far["distance_m"] < near["distance_m"] and far["air"] < near["air"]  # it does buy metres and air ...
    assert far["over"] > 10 * INSIDE_LIMIT  # ... by sliding beyond the limit
    assert far["return"] < near["return"]


def test_over_venting_scores_below_a_sound_wsp():
    r = ranking()
    ov = r["over_vent"]
    for name in ("slide_reg_0.7", "slide_reg_0.5"):
        assert ov["air"] > r[name]["air"] and ov["distance_m"] > r[name]["distance_m"]
        assert ov["return"] < r[name]["return"]


# --- parts and weights --------------------------------------------------------------------------------------


def _episode(env, policy, seed=0, max_steps=3000):
    obs, info = env.reset(seed=seed)
    parts = {k: 0.0 for k in PARTS}
    total = 0.0
    for t in range(max_steps):
        obs, rew, term, trunc, info = env.step(policy(t, obs))
        assert rew == sum(info["rewards"].values())  # the parts sum to the reward, in order, exactly
        total += rew
        for k in PARTS:
            parts[k] += info["rewards"][k]
        if term:
            break
    return total, parts, info


def test_parts_sum_to_reward_and_weights_scale_them():
    run = RunSpec(v0_kmh=120, condition="low")
    p3 = lambda t, obs: np.full(4, 6)
    tot, parts, _ = _episode(CoachEnv(conditions=run), p3)
    assert parts["lock"] < 0 and parts["slide"] < 0 and parts["air"] < 0 and parts["distance"] < 0
    assert parts["switch"] == 0.0
    assert np.isclose(tot, sum(parts.values()))
    assert np.isclose(parts["air"], -DEFAULT_WEIGHTS["air"] * 1.0, rtol=0.01)  # one plain fill: relative air 1
    half = {k: v / 2 for k, v in DEFAULT_WEIGHTS.items()}
    tot2, parts2, _ = _episode(CoachEnv(conditions=run, reward=half), p3)
    for k in PARTS:
        assert np.isclose(parts2[k], parts[k] / 2)
    _, parts0, _ = _episode(CoachEnv(conditions=run, reward={"slide": 0.0, "lock": 0.0}), p3)
    assert parts0["slide"] == 0.0 and parts0["lock"] == 0.0 and parts0["distance"] == parts["distance"]


def test_distance_part_is_stopping_distance_over_the_reference():
    _, parts, info = _episode(CoachEnv(conditions=RunSpec(v0_kmh=100, condition="dry")), lambda t, o: np.full(4, 6))
    d_ref = (100 * KMH) ** 2 / 2.0
    assert np.isclose(parts["distance"], -info["x"] / d_ref)
    assert parts["slide"] == 0.0 and parts["lock"] == 0.0  # no WSP needed, none penalised


def test_venting_on_dry_rail_costs_air_and_distance():
    run = RunSpec(v0_kmh=120, condition="dry")
    plain, p_plain, _ = _episode(CoachEnv(conditions=run), lambda t, o: np.full(4, 6))
    nervous, p_nerv, _ = _episode(CoachEnv(conditions=run), lambda t, o: np.full(4, 0 if t % 20 == 10 else 6))
    assert nervous < plain and p_nerv["air"] < p_plain["air"] and p_nerv["distance"] < p_plain["distance"]


def test_changing_level_every_cycle_is_visible():
    """Alternating U1/U2 vents every slot (plain vent); steady U1 vents a third of them: the switch part shows it."""
    run = RunSpec(v0_kmh=120, condition="dry")

    def steady(t, obs):
        return np.full(4, 6 if t < 25 or t >= 40 else 2)  # fill, U1 for 1.5 s, fill

    def flicker(t, obs):
        return np.full(4, 6 if t < 25 or t >= 40 else (2 if t % 2 else 1))  # U1, U2, U1, ...: always V

    env = CoachEnv(conditions=run, obs_mode="privileged")
    _, p_steady, _ = _episode(env, steady)
    _, p_flick, _ = _episode(env, flicker)
    assert p_steady["switch"] == 0.0 and p_flick["switch"] < 0.0
    assert p_flick["air"] < p_steady["air"]  # the plain vent it really was must be refilled
    obs, _ = env.reset(seed=0)
    for t in range(26):
        obs, *_ = env.step(flicker(t, obs))
    assert obs[5 * 4] == 0.5  # the phase after one slot of a fresh pattern: the restart is in the observation


def test_reward_config_checks():
    with pytest.raises(ValueError, match="speed"):
        RewardConfig.from_weights({"speed": 1.0})
    with pytest.raises(ValueError):
        RewardConfig.from_weights(None, s_lim=-1.0)
    assert RewardConfig().weight_vector().shape == (len(PARTS),)


def print_ranking() -> None:
    """The table of docs/env.md: ``python -m tests.envs.rl.test_reward`` (a report, not a test)."""
    for name, r in sorted(ranking().items(), key=lambda kv: -kv[1]["return"]):
        print(
            f"{name:14s} return {r['return']:8.3f}  distance {r['distance_m']:7.1f} m  lock>30 {r['lock_s']:7.2f} "
            f"axle-s  over-slide {100 * r['over']:6.2f} %  air {r['air']:5.2f} x"
        )


if __name__ == "__main__":
    print_ranking()
