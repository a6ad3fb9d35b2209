"""The SB3 bridge: the VecEnv adapter against DummyVecEnv, the continuous wrapper, training and train.py."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import yaml
from stable_baselines3.common.vec_env import DummyVecEnv

import envs  # noqa: F401
from envs.rl.sb3_vec import ContinuousLevels, Sb3VecEnv, continuous_to_index, index_to_continuous

SHORT = {"mode": "random", "v0_min_kmh": 30.0, "v0_max_rel": 0.3}


def _dummy(n, continuous=False, **kw):
    def make():
        env = gym.make("wsp/Coach-v0", **kw)
        return ContinuousLevels(env) if continuous else env

    return DummyVecEnv([make] * n)


@pytest.mark.parametrize("continuous", [False, True])
def test_adapter_equals_dummy_vec_env(continuous):
    n, kw = 4, {"conditions": SHORT, "max_episode_steps": 40}
    ours = Sb3VecEnv(num_envs=n, continuous=continuous, **kw)
    ref = _dummy(n, continuous, **kw)
    assert ours.observation_space == ref.observation_space and ours.action_space == ref.action_space
    ours.seed(5)
    ref.seed(5)
    assert np.array_equal(ours.reset(), ref.reset())
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(150):
        a = rng.uniform(-0.2, 1.0, size=(n, 4)).astype(np.float32) if continuous else rng.integers(3, 7, (n, 4))
        o1, r1, d1, i1 = ours.step(a)
        o2, r2, d2, i2 = ref.step(a)
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and r1.dtype == r2.dtype
        assert np.array_equal(d1, d2)
        for k in np.flatnonzero(d1):
            assert np.array_equal(i1[k]["terminal_observation"], i2[k]["terminal_observation"])
            assert i1[k]["TimeLimit.truncated"] == i2[k]["TimeLimit.truncated"]
        ends += int(d1.sum())
    assert ends >= 2 * n


def test_adapter_vec_env_api():
    venv = Sb3VecEnv(num_envs=3)
    assert venv.get_attr("n_axles") == [4, 4, 4] and venv.env_is_wrapped(gym.Wrapper) == [False] * 3
    assert venv.get_attr("render_mode", indices=[0]) == [None]
    assert venv.get_images() == [None] * 3
    venv.reset()
    venv.close()


def test_continuous_mapping_round_trip():
    idx = np.arange(7)
    assert np.array_equal(continuous_to_index(index_to_continuous(idx)), idx)
    assert continuous_to_index(np.array([-5.0, 5.0])).tolist() == [0, 6]


def test_ppo_and_sac_train_through_the_adapter():
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import VecMonitor

    venv = VecMonitor(Sb3VecEnv(num_envs=8, conditions=SHORT))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=128, n_epochs=2, device="cpu", seed=0)
    model.learn(256)
    assert model.num_timesteps >= 256
    act, _ = model.predict(venv.reset(), deterministic=True)
    assert act.shape == (8, 4) and act.min() >= 0 and act.max() <= 6
    venv = VecMonitor(Sb3VecEnv(num_envs=4, continuous=True, conditions=SHORT))
    sac = SAC(
        "MlpPolicy",
        venv,
        learning_starts=64,
        batch_size=32,
        buffer_size=2000,
        device="cpu",
        seed=0,
        policy_kwargs={"net_arch": [32, 32]},
    )
    sac.learn(200)
    assert sac.num_timesteps >= 200


def test_train_script_smoke(tmp_path):
    from stable_baselines3 import PPO

    from agents.train import load_hyperparams
    from agents.train_cli import main

    hp = {
        "default": {
            "ppo": {
                "policy": "MlpPolicy",
                "n_envs": 4,
                "n_timesteps": 10,
                "normalize": True,
                "env_kwargs": {"history": 2, "conditions": SHORT},
                "n_steps": 32,
                "batch_size": 64,
                "n_epochs": 1,
                "policy_kwargs": {"net_arch": [16]},
            }
        }
    }
    path = tmp_path / "hp.yaml"
    path.write_text(yaml.safe_dump(hp))
    assert load_hyperparams("wsp/Coach-v0", "ppo", path)["n_steps"] == 32
    rc = main(
        [
            "--algo",
            "ppo",
            "--timesteps",
            "256",
            "--n-envs",
            "4",
            "--seed",
            "3",
            "--out",
            str(tmp_path / "runs"),
            "--hyperparams",
            str(path),
            "-v",
            "0",
        ]
    )
    assert rc == 0
    (run,) = (tmp_path / "runs").iterdir()
    for name in ("model.zip", "vecnormalize.pkl", "config.yaml", "args.yaml", "cmd.txt", "train.yaml"):
        assert (run / name).is_file(), name
    args = yaml.safe_load((run / "args.yaml").read_text())
    assert args["seed"] == 3 and args["n_envs"] == 4 and args["algo"] == "ppo"
    assert "--timesteps 256" in (run / "cmd.txt").read_text()
    model = PPO.load(run / "model.zip", device="cpu")
    assert model.observation_space.shape == (2 * 27,)
    assert main(["--env", "wsp/Nope-v0"]) == 2


def test_default_hyperparams_cover_every_registered_id():
    from agents.train import load_hyperparams

    for env_id in envs.ENV_IDS:
        for algo in ("ppo", "sac"):
            hp = load_hyperparams(env_id, algo)
            assert hp["policy"] == "MlpPolicy" and hp["n_envs"] >= 1 and hp["n_timesteps"] > 0
    with pytest.raises(ValueError, match="algo"):
        load_hyperparams("wsp/Coach-v0", "dqn")


def test_action_prior_starts_from_plain_braking():
    from stable_baselines3 import PPO

    from agents.train import set_action_prior

    venv = Sb3VecEnv(num_envs=4)
    obs = venv.reset()
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=64, device="cpu", seed=0)
    set_action_prior(model, 3)
    acts = np.concatenate([model.predict(obs)[0] for _ in range(40)])
    assert (acts == 6).mean() > 0.6
    with pytest.raises(ValueError, match="prior_level"):
        set_action_prior(model, 5)


def test_dithered_continuous_actions_average_to_the_value_and_repeat_with_the_seed():
    """With dither the level index is floor(x) or floor(x)+1, x = 3 (u + 1), averaging to x; a seed repeats it."""

    def draw(seed, u, n=400):
        venv = Sb3VecEnv(num_envs=2, continuous=True, dither=True)
        venv.seed(seed)
        venv.reset()
        out = []
        for _ in range(n):
            venv.step_async(np.full((2, 4), u, dtype=np.float32))
            out.append(venv._actions.copy())
        return np.array(out)

    a = draw(5, 0.5)
    assert set(np.unique(a)) == {4, 5} and abs(a.mean() - 4.5) < 0.05
    np.testing.assert_array_equal(a, draw(5, 0.5))
    assert not np.array_equal(a, draw(6, 0.5))
    assert set(np.unique(draw(5, 1.0, 20))) == {6} and set(np.unique(draw(5, -1.0, 20))) == {0}
    venv = Sb3VecEnv(num_envs=2, continuous=True, dither=True)
    venv.reset()
    with pytest.raises(ValueError, match="not a number"):
        venv.step_async(np.full((2, 4), np.nan, dtype=np.float32))
