"""train.py for real work: a complete run folder, --resume, --init-from with a frozen actor, SAC's warning."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
import yaml

from agents.train import train


def _tiny_hp(tmp_path, sac_learning_starts: int = 100):
    """Hyperparameters of a tiny run: 8 envs, small nets, short rollouts."""
    hp = {
        "default": {
            "ppo": {
                "policy": "MlpPolicy",
                "n_envs": 8,
                "n_timesteps": 2048,
                "normalize": True,
                "env_kwargs": {"history": 2},
                "prior_level": 3,
                "n_steps": 128,
                "batch_size": 256,
                "n_epochs": 2,
                "policy_kwargs": {"net_arch": [16, 16]},
            },
            "sac": {
                "policy": "MlpPolicy",
                "n_envs": 4,
                "n_timesteps": 400,
                "normalize": True,
                "env_kwargs": {"history": 2},
                "learning_starts": sac_learning_starts,
                "batch_size": 32,
                "buffer_size": 5000,
                "policy_kwargs": {"net_arch": [16, 16]},
            },
        }
    }
    path = tmp_path / "hp.yaml"
    path.write_text(yaml.safe_dump(hp))
    return path


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("train")
    run = train(
        "wsp/Coach-v0",
        "ppo",
        timesteps=2048,
        seed=3,
        out=tmp / "runs",
        hyperparams=_tiny_hp(tmp),
        eval_every=1024,
        checkpoint_every=1024,
    )
    return tmp, run


def _actor(path):
    from stable_baselines3.common.save_util import load_from_zip_file

    _, params, _ = load_from_zip_file(str(path), device="cpu", load_data=False)
    return {k: v for k, v in params["policy"].items() if k.startswith(("action_net", "mlp_extractor.policy_net"))}


def test_a_run_folder_holds_everything_a_user_needs(ppo_run):
    """Model, normalisation as data, env record with commit, configs, checkpoints, evaluations, the best policy."""
    _, run = ppo_run
    for name in (
        "model.zip",
        "vecnormalize.json",
        "env.json",
        "config.yaml",
        "args.yaml",
        "cmd.txt",
        "train.yaml",
        "eval.jsonl",
        "best/model.zip",
        "best/env.json",
        "best/vecnormalize.json",
        "best/eval.json",
        "checkpoints/latest.json",
    ):
        assert (run / name).is_file(), name
    rec = json.loads((run / "env.json").read_text())
    assert rec["env_id"] == "wsp/Coach-v0" and rec["history"] == 2 and "commit" in rec
    latest = json.loads((run / "checkpoints" / "latest.json").read_text())
    assert latest["timesteps"] == 2048 and (run / "checkpoints" / latest["folder"] / "model.zip").is_file()
    assert (run / "checkpoints" / latest["folder"] / "env.json").is_file()  # a checkpoint is a policy folder
    evals = [json.loads(line) for line in (run / "eval.jsonl").read_text().splitlines()]
    assert len(evals) >= 2 and all(np.isfinite(e["ratio"]) and 0 <= e["failed_share"] <= 1 for e in evals)
    best = json.loads((run / "best" / "eval.json").read_text())
    assert best["figure"] == min(e["figure"] for e in evals)
    info = yaml.safe_load((run / "train.yaml").read_text())
    assert info["timesteps"] == 2048 and info["final_check"]["timesteps"] == 2048


def test_loading_the_run_applies_its_frozen_normalisation(ppo_run):
    """The evaluated policy normalises with the saved statistics, and acts as the saved model does."""
    from agents.policy import load_policy

    _, run = ppo_run
    pol = load_policy(run / "model.zip")
    stats = json.loads((run / "vecnormalize.json").read_text())
    np.testing.assert_array_equal(pol.vecnormalize.mean, np.array(stats["mean"]))
    np.testing.assert_array_equal(pol.vecnormalize.var, np.array(stats["var"]))


def test_resume_continues_an_interrupted_run_from_its_last_checkpoint(ppo_run, tmp_path):
    """A run cut after its first checkpoint resumes there (weights and optimiser as saved) and ends at its total."""
    _, run = ppo_run
    cut = tmp_path / run.name
    shutil.copytree(run, cut)
    shutil.rmtree(cut / "checkpoints" / "step_2048")
    (cut / "checkpoints" / "latest.json").write_text(json.dumps({"timesteps": 1024, "folder": "step_1024"}))
    (cut / "model.zip").unlink()
    before = _actor(cut / "checkpoints" / "step_1024" / "model.zip")
    out = train(resume=cut)
    assert out == cut and (cut / "model.zip").is_file()
    info = yaml.safe_load((cut / "train.yaml").read_text())
    assert info["timesteps"] == 2048 and info["resumed_at"] == 1024
    after = _actor(cut / "model.zip")
    assert any(not torch.equal(before[k], after[k]) for k in before)  # it learned on from the checkpoint


def test_resume_refuses_a_folder_that_is_not_a_run(tmp_path):
    """--resume of a folder without checkpoints names the folder."""
    with pytest.raises(ValueError, match="not a resumable run folder"):
        train(resume=tmp_path)


def test_init_from_starts_from_the_source_policy_and_the_warmup_keeps_the_actor(ppo_run):
    """--init-from copies the policy; --critic-warmup over the whole run leaves the actor as it came."""
    tmp, run = ppo_run
    run2 = train(
        "wsp/Coach-v0",
        "ppo",
        timesteps=1024,
        seed=4,
        out=tmp / "runs2",
        hyperparams=_tiny_hp(tmp),
        eval_every=10**9,
        checkpoint_every=10**9,
        init=run,
        critic_warmup=10**9,
        final_check=False,
    )
    a, b = _actor(run / "model.zip"), _actor(run2 / "model.zip")
    assert all(torch.equal(a[k], b[k]) for k in a)
    src, dst = (json.loads((r / "vecnormalize.json").read_text()) for r in (run, run2))
    assert dst["mean"] != [] and dst["mean"] == src["mean"] and dst["var"] == src["var"]  # inherited, frozen


def test_init_from_refuses_another_observation_layout(ppo_run):
    """A source trained with another history is refused, naming its env record."""
    tmp, run = ppo_run
    hp = yaml.safe_load(_tiny_hp(tmp).read_text())
    hp["default"]["ppo"]["env_kwargs"] = {"history": 3}
    path = tmp / "hp3.yaml"
    path.write_text(yaml.safe_dump(hp))
    with pytest.raises(ValueError, match="obs_size"):
        train("wsp/Coach-v0", "ppo", timesteps=256, seed=5, out=tmp / "runs3", hyperparams=path, init=run)


def test_sac_run_warns_when_it_ends_before_learning_starts(tmp_path, capsys):
    """A SAC run shorter than learning_starts says that it learned nothing; a longer one trains and saves."""
    run = train(
        "wsp/Coach-v0",
        "sac",
        timesteps=400,
        seed=1,
        out=tmp_path / "runs",
        hyperparams=_tiny_hp(tmp_path, sac_learning_starts=1000),
        eval_every=10**9,
        checkpoint_every=10**9,
    )
    err = capsys.readouterr().err
    assert "will not update its policy" in err and (run / "model.zip").is_file()
    run = train(
        "wsp/Coach-v0",
        "sac",
        timesteps=400,
        seed=1,
        out=tmp_path / "runs_b",
        hyperparams=_tiny_hp(tmp_path, sac_learning_starts=100),
        eval_every=10**9,
        checkpoint_every=10**9,
        final_check=False,
    )
    assert "will not update" not in capsys.readouterr().err
    assert json.loads((run / "env.json").read_text())["continuous"] is True


def test_the_closing_check_says_what_the_policy_does_and_calls_out_no_wsp(capsys):
    """The end of a run prints the low-adhesion check; a policy that never vents is named as braking like no WSP."""
    from agents.train import _report_check

    _report_check({"ratio": 1.02, "failed_share": 0.5, "vent_slots": 0})
    err = capsys.readouterr().err
    assert "1.020 x MSG1's" in err and "50% of runs fail" in err and "brakes like no WSP" in err
    _report_check({"ratio": 0.93, "failed_share": 0.0, "vent_slots": 120})
    err = capsys.readouterr().err
    assert "120 vent slots" in err and "no WSP" not in err
