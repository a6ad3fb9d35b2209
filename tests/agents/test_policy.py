"""agents.policy: a model trained by train.py acts in the suite exactly as it acts in the gym env.

Tiny models are trained with train.py's own ``train`` (a few hundred steps,
seconds; uniform initial policy, so the levels vary with the observation),
loaded from data only (weights, JSON records; nothing unpickled),
then run twice on the same suite repetitions: through ``load_policy`` in the
suite runner (``run_plant``), and in ``gymnasium.make`` of the recorded env,
with the model loaded by SB3 on its own, VecNormalize's statistics through
``VecNormalize.load`` and SAC's actions through ``ContinuousLevels``.  The
comparison is bit for bit: both paths feed the same plant state through the
same ``write_obs`` and the same kernel, so every observation, every level and
the stopping distance must be identical, not merely close.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

import envs  # noqa: F401
from agents.policy import ENV_FILE, VECNORM_FILE, VECNORM_JSON, load_policy, read_env_record
from agents.train import train
from envs.suite.cli import main, resolve_controllers
from envs.suite.programme import load_suite
from envs.suite.runner import run_campaign

ROOT = Path(__file__).resolve().parents[2]
TINY = {"policy": "MlpPolicy", "policy_kwargs": {"net_arch": [16]}}
HP = {
    "ppo": {
        **TINY,
        "n_envs": 4,
        "n_timesteps": 256,
        "n_steps": 64,
        "batch_size": 64,
        "n_epochs": 1,
        "normalize": False,
        "env_kwargs": {"history": 3},
    },
    "ppo_norm": {
        **TINY,
        "n_envs": 4,
        "n_timesteps": 256,
        "n_steps": 64,
        "batch_size": 64,
        "n_epochs": 1,
        "normalize": True,
        "env_kwargs": {"history": 2},
    },
    "sac": {
        **TINY,
        "n_envs": 2,
        "n_timesteps": 128,
        "learning_starts": 64,
        "batch_size": 32,
        "normalize": True,
        "env_kwargs": {"history": 1},
    },
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run folders of train.py: PPO (history 3), PPO with VecNormalize (history 2), SAC with VecNormalize."""
    out = {}
    for key, hp in HP.items():
        d = tmp_path_factory.mktemp(key)
        algo = key.split("_")[0]
        (d / "hp.yaml").write_text(yaml.safe_dump({"default": {algo: hp}}))
        out[key] = train(
            "wsp/Coach-v0",
            algo,
            seed=1,
            out=d / "runs",
            hyperparams=d / "hp.yaml",
            eval_every=10**9,
            checkpoint_every=10**9,
            final_check=False,
        )  # no evaluations during these few steps
    return out


def env_reference(run_dir: Path, run, cfg):
    """Observations, levels and stopping distance of the model in the gym env on ``(run, cfg)``."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from envs.rl.sb3_vec import ContinuousLevels

    rec = json.loads((run_dir / ENV_FILE).read_text())
    env = gym.make(rec["env_id"], **rec["env_kwargs"])
    if rec["continuous"]:
        env = ContinuousLevels(env)
    model = {"ppo": PPO, "sac": SAC}[rec["algo"]].load(run_dir / "model.zip", device="cpu")
    vn = None
    if rec["normalize"]:
        vn = VecNormalize.load(
            str(run_dir / VECNORM_FILE), DummyVecEnv([lambda: gym.make(rec["env_id"], **rec["env_kwargs"])])
        )
        vn.training = False
    obs, _ = env.reset(seed=0, options={"run": run, "config": cfg})
    seen, levels = [], []
    while True:
        seen.append(obs)
        action, _ = model.predict(vn.normalize_obs(obs) if vn else obs, deterministic=True)
        obs, _, term, trunc, _ = env.step(action)
        levels.append(env.unwrapped.core.levels[0].copy())  # what the env commanded (its own mapping)
        if term or trunc:
            break
    assert term and not trunc
    return np.array(seen), np.array(levels), float(env.unwrapped.plant.stop_distance[0])


def recording(ctrl):
    """Keep a copy of every observation the controller builds."""
    seen = []
    observe = ctrl.observe

    def rec(obs):
        o = observe(obs)
        seen.append(o.copy())
        return o

    ctrl.observe = rec
    return seen


@pytest.mark.parametrize("key", ["ppo", "ppo_norm", "sac"])
def test_policy_in_the_suite_is_the_policy_in_the_env(runs, key):
    suite, seed, reps = load_suite("coach"), 5, 2
    ctrl = load_policy(runs[key] / "model.zip")
    assert ctrl.name == "model" and (ctrl.vecnormalize is not None) == HP[key]["normalize"]
    seen = recording(ctrl)
    camp = run_campaign(
        suite, *resolve_controllers({"pol": ctrl}), tests=["EN6"], reps=reps, seed=seed, keep_reps=range(reps)
    )
    cfg0 = suite.config(None)
    ends = set()
    for k in range(reps):  # the policy's rows are repetition 0 and 1 of EN6, in that order
        run, cfg = suite.repetition(suite.test("EN6"), seed, k, cfg0.effects)
        ref_obs, ref_levels, ref_s = env_reference(runs[key], run, cfg)
        n = len(ref_levels)
        ours = np.array([o[k] for o in seen[:n]])
        assert ours.shape == ref_obs.shape and ours.dtype == np.float32
        assert np.array_equal(ours, ref_obs)  # every observation, bit for bit (history blocks included)
        tr = camp.traces[("pol", "EN6", k)]
        assert len(tr.level) == n + 1 and np.array_equal(tr.level[:n], ref_levels)
        assert tr.stopping_distance_m == ref_s
        assert camp.runs["pol"]["EN6"][k]["stopping_distance_m"] == pytest.approx(ref_s, abs=0.01)
        assert len(np.unique(ref_levels)) >= 4  # the model's levels vary: the comparison has teeth
        ends.add(n)
    assert len(ends) == 2  # one row ran on, done, while the other still stepped


def test_the_legacy_config_yaml_gives_the_same_record(runs, tmp_path):
    d = tmp_path / "old"
    shutil.copytree(runs["ppo_norm"], d)
    rec = json.loads((d / ENV_FILE).read_text())
    assert len(rec.pop("commit")) >= 40  # train.py records the code it trained with; config.yaml cannot
    (d / ENV_FILE).unlink()
    got, path = read_env_record(d / "model.zip")
    assert path.name == "config.yaml" and got == rec
    assert load_policy(d / "model.zip").history == 2


def _edit(field, value):
    def f(d: Path):
        rec = json.loads((d / ENV_FILE).read_text())
        if value is _DROP:
            del rec[field]
        else:
            rec[field] = value
        (d / ENV_FILE).write_text(json.dumps(rec))

    return f


_DROP = object()


def _rm(*names):
    def f(d: Path):
        for n in names:
            (d / n).unlink()

    return f


def _write(name, data: bytes):
    def f(d: Path):
        (d / name).write_bytes(data)

    return f


def _foreign_vecnormalize(runs):
    def f(d: Path):
        shutil.copy(runs["ppo_norm"] / VECNORM_JSON, d / VECNORM_JSON)  # statistics of a history-2 observation
        _edit("normalize", True)(d)

    return f


BAD = [
    ("no env.json", _rm(ENV_FILE, "config.yaml"), [ENV_FILE, "missing"]),
    ("env.json not JSON", _write(ENV_FILE, b"{history: 3"), [ENV_FILE, "cannot be read as JSON"]),
    ("field missing", _edit("history", _DROP), [ENV_FILE, "field 'history' is missing"]),
    ("field of wrong type", _edit("history", "3"), [ENV_FILE, "field 'history' = '3': expected int"]),
    ("privileged", _edit("obs_mode", "privileged"), [ENV_FILE, "'obs_mode' = 'privileged'", "no ECU"]),
    ("wrong history", _edit("history", 1), ["the model observes", "'history' 1", "(27,)"]),
    ("wrong axles", _edit("n_axles", 2), [ENV_FILE, "field 'n_axles' = 2", "4 axles"]),
    ("wrong algo", _edit("algo", "sac"), [ENV_FILE, "field 'continuous' = False"]),
    (
        "wrong algo and continuous",
        lambda d: (_edit("algo", "sac")(d), _edit("continuous", True)(d)),
        [
            "cannot be loaded as an SB3 SAC model",
            "ActorCriticPolicy",
            "expects stable_baselines3.sac.policies.SACPolicy",
        ],
    ),
    ("no vecnormalize.json", _edit("normalize", True), [VECNORM_JSON, "missing", "'normalize' true"]),
    (
        "broken model",
        _write("model.zip", b"PK\x03\x04 not a zip at all"),
        ["cannot be loaded as an SB3 PPO model", "not a readable zip"],
    ),
]


@pytest.mark.parametrize("what, damage, msgs", BAD, ids=[b[0] for b in BAD])
def test_unusable_model_folders_raise_a_clear_value_error(runs, tmp_path, what, damage, msgs):
    d = tmp_path / "run"
    shutil.copytree(runs["ppo"], d)
    damage(d)
    with pytest.raises(ValueError) as e:
        load_policy(d / "model.zip")
    for m in msgs:
        assert m in str(e.value)


def test_foreign_statistics_and_a_vehicle_of_other_axles_are_refused(runs, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(runs["ppo"], d)
    _foreign_vecnormalize(runs)(d)
    with pytest.raises(ValueError, match=r"vecnormalize.json: observation statistics of shape \(54,\).*\(81,\)"):
        load_policy(d / "model.zip")
    ctrl = load_policy(runs["ppo"] / "model.zip")
    with pytest.raises(ValueError, match="trained on 4 axles"):
        ctrl.reset(3, 2)


def test_evaluate_exits_2_on_a_broken_zip(runs, tmp_path, capsys):
    d = tmp_path / "run"
    shutil.copytree(runs["ppo"], d)
    broken = d / "broken.zip"
    broken.write_bytes(b"\x00" * 64)
    assert main(["--policy", str(broken), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("evaluate.py: error:") and "cannot be loaded as an SB3 PPO model" in err
    _rm(ENV_FILE, "config.yaml")(d)
    p = subprocess.run(
        [sys.executable, "evaluate.py", "--policy", str(broken), "--out", str(tmp_path / "out")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 2 and f"{d / ENV_FILE}: missing" in p.stderr and p.stdout == ""
    assert not (tmp_path / "out").exists()


def test_evaluate_a_trained_model_end_to_end(runs, tmp_path):
    d = runs["ppo_norm"]
    zipf = d / "tiny_ppo.zip"
    shutil.copy(d / "model.zip", zipf)
    out = tmp_path / "out"
    assert (
        main(
            [
                "--policy",
                str(zipf),
                "--tests",
                "T06",
                "--reps",
                "1",
                "--seed",
                "0",
                "--quiet",
                "--no-figures",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    r = json.loads((out / "results.json").read_text())
    assert list(r["controllers"]) == ["none", "msg1", "fuzzy", "oracle", "tiny_ppo"]
    assert r["controllers"]["tiny_ppo"]["role"] == "requested" and r["tests"] == ["T06"]
    got = r["controllers"]["tiny_ppo"]["tests"]["T06"]["runs"][0]
    suite = load_suite("coach")
    run, cfg = suite.repetition(suite.test("T06"), 0, 0, suite.config(None).effects)
    _, _, ref_s = env_reference(d, run, cfg)
    assert got["stopping_distance_m"] == pytest.approx(ref_s, abs=0.01)  # results.json rounds
    assert "tiny_ppo" in (out / "report.md").read_text()


# --- loading runs no code from the files (issue 17) -------------------------------------------------------------


class _Payload:
    """Unpickling this writes ``marker``: what a malicious pickle could do instead."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('ran')",))


def _rewrite_zip(src: Path, dst: Path, replace: dict) -> Path:
    """A copy of the zip ``src`` at ``dst`` with the members of ``replace`` (name -> bytes) swapped."""
    import zipfile

    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            zout.writestr(item, replace.get(item.filename, zin.read(item.filename)))
    return dst


def _with_data(run: Path, d: Path, edit) -> Path:
    import zipfile

    shutil.copytree(run, d)
    data = json.loads(zipfile.ZipFile(run / "model.zip").read("data"))
    edit(data)
    (d / "model.zip").unlink()
    return _rewrite_zip(run / "model.zip", d / "model.zip", {"data": json.dumps(data).encode()})


def test_a_zip_whose_data_carry_a_payload_is_refused_without_running_it(runs, tmp_path, capsys):
    import base64
    import pickle

    marker = tmp_path / "ran.txt"
    blob = pickle.dumps(_Payload(marker))
    pickle.loads(blob)  # the payload is live: unpickling it runs it
    assert marker.read_text() == "ran"
    marker.unlink()
    evil = {":type:": "<class 'function'>", ":serialized:": base64.b64encode(blob).decode()}
    zp = _with_data(runs["ppo"], tmp_path / "run", lambda data: data.__setitem__("lr_schedule", evil))
    with pytest.raises(ValueError) as e:
        load_policy(zp)
    msg = str(e.value)
    assert msg.startswith(str(zp)) and "'lr_schedule'" in msg and "builtins.exec" in msg and "--trust-pickle" in msg
    assert main(["--policy", str(zp), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(zp) in err and "builtins.exec" in err and len(err.strip().splitlines()) == 1
    assert not marker.exists()  # nothing ran
    load_policy(zp, trust_pickle=True)  # what --trust-pickle means: SB3 unpickles the payload, which runs
    assert marker.read_text() == "ran"


def test_a_policy_pth_that_holds_more_than_tensors_is_refused(runs, tmp_path):
    import io

    import torch

    marker = tmp_path / "ran.txt"
    buf = io.BytesIO()
    torch.save({"mlp_extractor.policy_net.0.weight": _Payload(marker)}, buf)
    d = tmp_path / "run"
    shutil.copytree(runs["ppo"], d)
    (d / "model.zip").unlink()
    zp = _rewrite_zip(runs["ppo"] / "model.zip", d / "model.zip", {"policy.pth": buf.getvalue()})
    with pytest.raises(ValueError, match=r"member 'policy.pth' holds more than tensors.*--trust-pickle"):
        load_policy(zp)
    assert not marker.exists()


def test_policy_kwargs_that_only_a_pickle_holds_are_refused(runs, tmp_path):
    import base64
    import pickle

    kw = {
        ":type:": "<class 'dict'>",
        ":serialized:": base64.b64encode(pickle.dumps({"net_arch": [16]})).decode(),
        "net_arch": [16],
    }
    zp = _with_data(runs["ppo"], tmp_path / "run", lambda data: data.__setitem__("policy_kwargs", kw))
    with pytest.raises(ValueError, match="'policy_kwargs' are a pickle"):
        load_policy(zp)
    assert load_policy(zp, trust_pickle=True).history == 3  # trusted: SB3 reads it


def test_a_run_with_only_vecnormalize_pkl_needs_trust_and_then_acts_the_same(runs, tmp_path):
    from envs.rl.observation import bounds

    d = tmp_path / "run"
    shutil.copytree(runs["ppo_norm"], d)
    (d / VECNORM_JSON).unlink()
    with pytest.raises(ValueError, match=r"vecnormalize.json: missing; the run folder has only vecnormalize.pkl"):
        load_policy(d)
    old, new = load_policy(d, trust_pickle=True), load_policy(runs["ppo_norm"])
    lo, hi = bounds(4, 2, False)
    obs = np.random.default_rng(0).uniform(lo, hi, size=(2000, lo.size)).astype(np.float32)
    a, b = old.vecnormalize.normalize_obs(obs), new.vecnormalize.normalize_obs(obs)
    assert a.dtype == b.dtype == np.float32 and np.array_equal(a, b)  # the JSON statistics, bit for bit
    assert np.array_equal(old.model.predict(a, deterministic=True)[0], new.model.predict(b, deterministic=True)[0])
    stats = json.loads((runs["ppo_norm"] / VECNORM_JSON).read_text())
    assert sorted(stats) == ["clip_obs", "count", "epsilon", "mean", "norm_obs", "shape", "var"]


def test_evaluate_compares_two_runs_named_in_one_call(runs, tmp_path, capsys):
    out = tmp_path / "out"
    a, b = runs["ppo"], runs["ppo_norm"]
    assert (
        main(["--policy", str(a / "model.zip"), "--policy", str(b / "model.zip"), "--out", str(out), "--quiet"]) == 2
    )  # both are "model"
    err = capsys.readouterr().err
    assert "clashes" in err and "NAME=PATH" in err
    assert (
        main(
            [
                "--controllers",
                "",
                "--policy",
                f"h3={a}",
                "--policy",
                f"h2={b / 'model.zip'}",
                "--tests",
                "EN6",
                "--reps",
                "1",
                "--quiet",
                "--no-figures",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    r = json.loads((out / "results.json").read_text())
    assert [n for n, c in r["controllers"].items() if c["role"] == "requested"] == ["h3", "h2"]
    suite = load_suite("coach")
    run, cfg = suite.repetition(suite.test("EN6"), 0, 0, suite.config(None).effects)
    for name, d in (("h3", a), ("h2", b)):
        got = r["controllers"][name]["tests"]["EN6"]["runs"][0]["stopping_distance_m"]
        assert got == pytest.approx(env_reference(d, run, cfg)[2], abs=0.01)
