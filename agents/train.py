"""Train PPO (MultiDiscrete levels) or SAC (continuous levels) on a WSP env through the SB3 bridge.

``python train.py --algo ppo --timesteps 200000 --n-envs 64 --seed 1 --out runs``
trains on the native vector env (:class:`envs.sb3_vec.Sb3VecEnv`, no
DummyVecEnv, no subprocesses) with the hyperparameters of
``agents/hyperparams.yaml`` (keyed by env id, ``default:`` for what an id
leaves out; loaded with ``yaml.safe_load``), and writes a run folder::

    <out>/<env>_<algo>_<seed>_<time>/
        model.zip          the SB3 model
        vecnormalize.pkl   observation normalisation statistics (when normalize), SB3's pickle
        vecnormalize.json  the same statistics as data: what agents.policy.load_policy reads
        env.json           the env as built (id, preset, obs_mode, history, n_axles, algo, ...):
                           what agents.policy.load_policy (evaluate.py --policy) reads
        config.yaml        the hyperparameters used (after merging)
        args.yaml          the parsed arguments
        cmd.txt            the command line

>>> hp = load_hyperparams("wsp/Coach-v0", "ppo")
>>> hp["policy"], hp["n_envs"] > 0
('MlpPolicy', True)
"""

from __future__ import annotations

import argparse
import copy
import json
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import yaml

HYPERPARAMS = Path(__file__).with_name("hyperparams.yaml")
ALGOS = ("ppo", "sac")
_OWN_KEYS = ("policy", "n_envs", "n_timesteps", "normalize", "env_kwargs", "prior_level", "prior_logit")


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def load_hyperparams(env_id: str, algo: str, path: str | Path | None = None) -> dict:
    """The hyperparameters of ``algo`` for ``env_id``: the file's ``default`` entry updated by the id's entry."""
    if algo not in ALGOS:
        raise ValueError(f"--algo {algo!r}: expected one of {list(ALGOS)}")
    data = yaml.safe_load(Path(path or HYPERPARAMS).read_text()) or {}
    if not isinstance(data, dict) or "default" not in data:
        raise ValueError(f"{path or HYPERPARAMS}: expected a mapping with a 'default:' entry")
    base = (data.get("default") or {}).get(algo, {})
    own = (data.get(env_id) or {}).get(algo, {})
    return _merge(base, own)


def make_vec_env(env_id: str, algo: str, n_envs: int, seed: int, env_kwargs: dict, normalize: bool):
    """The SB3 vector env: the native vector env behind the adapter, with VecMonitor and optional VecNormalize."""
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from envs.sb3_vec import Sb3VecEnv

    venv = Sb3VecEnv(num_envs=n_envs, env_id=env_id, continuous=(algo == "sac"), **env_kwargs)
    venv.seed(seed)
    venv = VecMonitor(venv)
    if normalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=10.0)
    return venv


def set_action_prior(model, level: int, logit: float = 3.0) -> None:
    """Bias a fresh policy towards one level on every axle (e.g. +3: start from a plain braking, no WSP).

    PPO (MultiDiscrete): ``logit`` is added to that level's logit of every
    axle (3.0 makes it about 77 % likely among 7).  SAC (continuous): the
    actor's mean starts at the centre of that level's bin.  Exploration then
    starts from a braking that only vents where the wheels slide, instead of
    from uniformly random levels (which vent or hold most of the time).
    """
    import numpy as np
    import torch

    idx = int(level) + 3
    if not 0 <= idx <= 6:
        raise ValueError(f"prior_level={level}: expected a level in -3..3")
    with torch.no_grad():
        if hasattr(model.policy, "action_net"):  # PPO
            bias = model.policy.action_net.bias
            n_axles = bias.shape[0] // 7
            for i in range(n_axles):
                bias[7 * i + idx] += float(logit)
        else:  # SAC: mean action u = tanh(mu); the bin centre of the level, kept inside (-1, 1)
            u = float(np.clip(idx / 3.0 - 1.0, -0.95, 0.95))
            model.actor.mu.bias.fill_(float(np.arctanh(u)))


def train(env_id: str = "wsp/Coach-v0", algo: str = "ppo", timesteps: int | None = None, n_envs: int | None = None,
          seed: int = 0, out: str | Path = "runs", hyperparams: str | Path | None = None, verbose: int = 0,
          argv: Sequence[str] | None = None, torch_threads: int = 1) -> Path:
    """Train and write the run folder; return its path."""
    import torch
    from stable_baselines3 import PPO, SAC

    hp = load_hyperparams(env_id, algo, hyperparams)
    if n_envs is not None:
        hp["n_envs"] = int(n_envs)
    if timesteps is not None:
        hp["n_timesteps"] = int(timesteps)
    algo_kwargs = {k: v for k, v in hp.items() if k not in _OWN_KEYS}
    if algo == "ppo":  # a rollout must hold at least one minibatch
        algo_kwargs["batch_size"] = min(int(algo_kwargs.get("batch_size", 64)),
                                        int(algo_kwargs.get("n_steps", 2048)) * hp["n_envs"])
    torch.set_num_threads(max(1, int(torch_threads)))  # small MLPs: more threads only contend with the kernel
    venv = make_vec_env(env_id, algo, hp["n_envs"], seed, hp.get("env_kwargs") or {}, bool(hp.get("normalize")))
    cls = {"ppo": PPO, "sac": SAC}[algo]
    model = cls(hp.get("policy", "MlpPolicy"), venv, seed=seed, verbose=verbose, device="cpu", **algo_kwargs)
    if hp.get("prior_level") is not None:
        set_action_prior(model, hp["prior_level"], float(hp.get("prior_logit", 3.0)))
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = Path(out) / f"{env_id.replace('/', '_')}_{algo}_{seed}_{stamp}"
    run_dir.mkdir(parents=True, exist_ok=False)
    (run_dir / "config.yaml").write_text(yaml.safe_dump({"env_id": env_id, "algo": algo, **hp}, sort_keys=False))
    from .policy import ENV_FILE, VECNORM_JSON, env_record, git_commit, write_vecnormalize_json

    rec = env_record(env_id, algo, hp.get("env_kwargs") or {}, bool(hp.get("normalize")))
    rec["commit"] = git_commit()  # the code trained with (exported policies carry it)
    if (rec["obs_size"],) != venv.observation_space.shape:  # the record describes the env trained on
        raise ValueError(f"env record {rec} does not match the training env's {venv.observation_space}")
    (run_dir / ENV_FILE).write_text(json.dumps(rec, indent=1) + "\n")
    args = {"env_id": env_id, "algo": algo, "timesteps": hp["n_timesteps"], "n_envs": hp["n_envs"], "seed": seed,
            "out": str(out), "hyperparams": str(hyperparams or HYPERPARAMS), "torch_threads": int(torch_threads)}
    (run_dir / "args.yaml").write_text(yaml.safe_dump(args, sort_keys=False))
    cmd = list(argv) if argv is not None else sys.argv
    (run_dir / "cmd.txt").write_text(" ".join(shlex.quote(a) for a in cmd) + "\n")
    t0 = time.perf_counter()
    model.learn(total_timesteps=int(hp["n_timesteps"]))
    wall = time.perf_counter() - t0
    model.save(run_dir / "model.zip")
    if hp.get("normalize"):
        venv.save(str(run_dir / "vecnormalize.pkl"))
        write_vecnormalize_json(venv, run_dir / VECNORM_JSON)  # loaded without unpickling
    (run_dir / "train.yaml").write_text(yaml.safe_dump({"wall_s": round(wall, 2), "timesteps": int(model.num_timesteps),
                                                        "fps": round(model.num_timesteps / max(wall, 1e-9), 1)}))
    venv.close()
    return run_dir


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of ``train.py``."""
    ap = argparse.ArgumentParser(prog="train.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="wsp/Coach-v0", help="registered env id")
    ap.add_argument("--algo", default="ppo", choices=list(ALGOS))
    ap.add_argument("--timesteps", type=int, default=None, help="total env steps (default: the YAML's n_timesteps)")
    ap.add_argument("--n-envs", type=int, default=None, help="envs in the native vector env (default: the YAML's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs", help="folder that receives the run folder")
    ap.add_argument("--hyperparams", default=None, help=f"YAML of hyperparameters (default {HYPERPARAMS.name})")
    ap.add_argument("--torch-threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("-v", "--verbose", type=int, default=1)
    a = ap.parse_args(argv)
    import envs

    if a.env not in envs.ENV_IDS:
        print(f"error: --env {a.env!r}: expected one of {sorted(envs.ENV_IDS)}", file=sys.stderr)
        return 2
    try:
        cmd = [sys.argv[0], *(argv if argv is not None else sys.argv[1:])]
        run_dir = train(a.env, a.algo, a.timesteps, a.n_envs, a.seed, a.out, a.hyperparams, a.verbose,
                        argv=cmd, torch_threads=a.torch_threads)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
