"""Train PPO (MultiDiscrete levels) or SAC (continuous levels) on a WSP env through the SB3 bridge.

``python train.py --algo ppo --timesteps 200000 --n-envs 64 --seed 1 --out runs``
trains on the native vector env (:class:`envs.rl.sb3_vec.Sb3VecEnv`, no
DummyVecEnv, no subprocesses) with the hyperparameters of
``agents/hyperparams.yaml`` (keyed by env id, ``default:`` for what an id
leaves out; loaded with ``yaml.safe_load``), and writes a run folder::

    <out>/<env>_<algo>_<seed>_<time>/
        model.zip          the SB3 model (the final one)
        vecnormalize.pkl   observation normalisation statistics (when normalize), SB3's pickle
        vecnormalize.json  the same statistics as data: what agents.policy.load_policy reads
        env.json           the env as built (id, preset, obs_mode, history, n_axles, algo, ..., commit):
                           what agents.policy.load_policy (evaluate.py --policy) reads
        config.yaml        the hyperparameters used (after merging)
        args.yaml          the parsed arguments
        cmd.txt            the command line
        train.yaml         wall time, env-steps, fps, the final low-adhesion check
        eval.jsonl         one line per suite evaluation (agents.callbacks.SuiteEval)
        best/              the policy with the best evaluation figure (a policy folder of its own)
        checkpoints/       step_<N>/ policy folders and latest.json (what --resume reads)
        tb/                TensorBoard logs (when tensorboard is installed)

Every ``--eval-every`` env-steps the policy runs, deterministic, through a few
low-adhesion suite tests on repetition seeds of their own, next to MSG1
(:class:`agents.callbacks.SuiteEval`); ``--resume RUN`` continues an
interrupted run from its newest checkpoint (weights, optimiser state and
normalisation, all read as data; a SAC replay buffer is not kept, and the
resumed run draws new episodes, so it is not bit-identical to an
uninterrupted one); ``--init-from RUN`` starts from another run's policy
(for example a distilled one, :mod:`agents.distill`), with
``--critic-warmup N`` env-steps of critic-only updates first.

>>> hp = load_hyperparams("wsp/Coach-v0", "ppo")
>>> hp["policy"], hp["n_envs"] > 0
('MlpPolicy', True)
"""

from __future__ import annotations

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
_OWN_KEYS = (
    "policy",
    "n_envs",
    "n_timesteps",
    "normalize",
    "env_kwargs",
    "prior_level",
    "prior_logit",
    "prior_log_std",
    "target_entropy_per_axle",
    "dither",
)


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


def make_vec_env(
    env_id: str, algo: str, n_envs: int, seed: int, env_kwargs: dict, normalize: bool, dither: bool = False
):
    """The SB3 vector env: the native vector env behind the adapter, with VecMonitor and optional VecNormalize.

    ``dither`` (SAC): continuous actions are rounded to levels stochastically (:class:`envs.rl.sb3_vec.Sb3VecEnv`).
    """
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from envs.rl.sb3_vec import Sb3VecEnv

    venv = Sb3VecEnv(
        num_envs=n_envs, env_id=env_id, continuous=(algo == "sac"), dither=dither and algo == "sac", **env_kwargs
    )
    venv.seed(seed)
    venv = VecMonitor(venv)
    if normalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=10.0)
    return venv


def policy_class(name: str):
    """SB3's policy name (``MlpPolicy``) as is, or the project's axle-shared policy class for its name."""
    from .axle_shared import POLICY_NAME, AxleSharedPolicy

    return AxleSharedPolicy if name == POLICY_NAME else name


def set_action_prior(model, level: int, logit: float = 3.0, log_std: float | None = None) -> None:
    """Bias a fresh policy towards one level on every axle (e.g. +3: start from a plain braking, no WSP).

    PPO (MultiDiscrete): ``logit`` is added to that level's logit of every
    axle (3.0 makes it about 77 % likely among 7).  SAC (continuous): the
    actor's mean starts at the centre of that level's bin and, with
    ``log_std``, its pre-squash standard deviation at ``exp(log_std)`` (SB3
    starts it near 1, which at the +3 bin's centre puts a quarter of the
    samples in other bins: a vent or hold on every axle every second cycle).  Exploration then
    starts from a braking that only vents where the wheels slide, instead of
    from uniformly random levels (which vent or hold most of the time).
    """
    import numpy as np
    import torch

    idx = int(level) + 3
    if not 0 <= idx <= 6:
        raise ValueError(f"prior_level={level}: expected a level in -3..3")
    with torch.no_grad():
        from .axle_shared import AxleSharedPolicy

        if isinstance(model.policy, AxleSharedPolicy):  # its one 7-logit head serves every axle
            model.policy.mlp_extractor.policy_net[-1].bias[idx] += float(logit)
        elif hasattr(model.policy, "action_net"):  # PPO
            bias = model.policy.action_net.bias
            n_axles = bias.shape[0] // 7
            for i in range(n_axles):
                bias[7 * i + idx] += float(logit)
        else:  # SAC: mean action u = tanh(mu); the bin centre of the level, kept inside (-1, 1)
            u = float(np.clip(idx / 3.0 - 1.0, -0.99, 0.99))
            model.actor.mu.bias.fill_(float(np.arctanh(u)))
            if log_std is not None and hasattr(model.actor, "log_std"):
                model.actor.log_std.weight.mul_(0.1)  # the spread starts (nearly) the same in every state
                model.actor.log_std.bias.fill_(float(log_std))


def start_run(
    out: str | Path,
    env_id: str,
    algo: str,
    seed: int,
    hp: dict,
    venv,
    args: dict,
    argv: Sequence[str] | None = None,
    tag: str | None = None,
) -> Path:
    """Create the run folder and write what describes it: ``config.yaml``, ``env.json``, ``args.yaml``, ``cmd.txt``."""
    from .policy import ENV_FILE, env_record, git_commit

    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = Path(out) / f"{env_id.replace('/', '_')}_{tag or algo}_{seed}_{stamp}"
    run_dir.mkdir(parents=True, exist_ok=False)
    (run_dir / "config.yaml").write_text(yaml.safe_dump({"env_id": env_id, "algo": algo, **hp}, sort_keys=False))
    rec = env_record(env_id, algo, hp.get("env_kwargs") or {}, bool(hp.get("normalize")))
    rec["commit"] = git_commit()  # the code trained with (exported policies carry it)
    if (rec["obs_size"],) != venv.observation_space.shape:  # the record describes the env trained on
        raise ValueError(f"env record {rec} does not match the training env's {venv.observation_space}")
    (run_dir / ENV_FILE).write_text(json.dumps(rec, indent=1) + "\n")
    (run_dir / "args.yaml").write_text(yaml.safe_dump(args, sort_keys=False))
    cmd = list(argv) if argv is not None else sys.argv
    (run_dir / "cmd.txt").write_text(" ".join(shlex.quote(a) for a in cmd) + "\n")
    return run_dir


def _algo_kwargs(algo: str, hp: dict, n_axles: int | None = None) -> dict:
    kw = {k: v for k, v in hp.items() if k not in _OWN_KEYS}
    if algo == "ppo":  # a rollout must hold at least one minibatch
        kw["batch_size"] = min(int(kw.get("batch_size", 64)), int(kw.get("n_steps", 2048)) * hp["n_envs"])
    if algo == "sac" and hp.get("target_entropy_per_axle") is not None and n_axles:
        # SB3's default target (-1 per action dimension) is far above the entropy of a policy that brakes
        # plainly (+3 sits at the squashed edge, where tanh flattens): the entropy term would push it
        # towards the middle levels, which hold and vent, all run long
        kw["target_entropy"] = float(hp["target_entropy_per_axle"]) * n_axles
    return kw


def _tensorboard_dir(run_dir: Path) -> str | None:
    try:
        import tensorboard  # noqa: F401
    except ImportError:  # TensorBoard logging is optional: without the package the run logs to eval.jsonl only
        return None
    return str(run_dir / "tb")


def _load_statistics(venv, folder: Path) -> None:
    """Put the normalisation statistics of policy folder ``folder`` into ``venv`` (a VecNormalize)."""
    from .policy import VECNORM_JSON, read_vecnormalize_json

    stats = read_vecnormalize_json(folder / VECNORM_JSON, venv.observation_space.shape)
    venv.obs_rms.mean = stats.mean.copy()
    venv.obs_rms.var = stats.var.copy()
    venv.obs_rms.count = float(stats.count or 1.0)


def _policy_weights(zip_path: Path) -> dict:
    """The ``policy`` state dict of an SB3 zip, read as data (``torch.load(weights_only=True)``, no unpickling)."""
    from stable_baselines3.common.save_util import load_from_zip_file

    _, params, _ = load_from_zip_file(str(zip_path), device="cpu", load_data=False)
    if "policy" not in params:
        raise ValueError(f"{zip_path}: holds no policy weights (entries {sorted(params)})")
    return params


def init_from(model, venv, source: str | Path, env_id: str, algo: str) -> Path:
    """Start ``model`` from the policy (weights and normalisation) of the run or policy folder ``source``.

    The source must have been trained on the same env, algorithm and observation
    layout; only the policy's weights are taken (a new optimiser, no counters).
    """
    from .policy import model_path, read_env_record

    zp = model_path(source)
    rec, rec_path = read_env_record(zp)
    if rec["env_id"] != env_id or rec["algo"] != algo:
        raise ValueError(f"{rec_path}: trained on {rec['env_id']} with {rec['algo']}, not {env_id} with {algo}")
    if (int(rec.get("obs_size", -1)),) != venv.observation_space.shape:
        raise ValueError(
            f"{rec_path}: 'obs_size' {rec.get('obs_size')} differs from the env's "
            f"{venv.observation_space.shape[0]} (other history or axle count)"
        )
    try:
        model.set_parameters({"policy": _policy_weights(zp)["policy"]}, exact_match=False, device="cpu")
    except (RuntimeError, KeyError) as e:
        raise ValueError(f"{zp}: its policy does not fit this run's network ({type(e).__name__}: {e})") from None
    if rec["normalize"]:
        _load_statistics(venv, zp.parent)
    return zp


def train(
    env_id: str = "wsp/Coach-v0",
    algo: str = "ppo",
    timesteps: int | None = None,
    n_envs: int | None = None,
    seed: int = 0,
    out: str | Path = "runs",
    hyperparams: str | Path | None = None,
    verbose: int = 0,
    argv: Sequence[str] | None = None,
    torch_threads: int = 1,
    eval_every: int | None = None,
    checkpoint_every: int | None = None,
    progress: bool = False,
    init: str | Path | None = None,
    critic_warmup: int = 0,
    resume: str | Path | None = None,
    final_check: bool = True,
    on_eval=None,
    eval_tests: Sequence[str] | None = None,
    eval_reps: int | None = None,
) -> Path:
    """Train and write the run folder; return its path (see the module docstring).

    ``final_check=False`` skips the closing low-adhesion check (for tests that
    only need a model; the command line always runs it).

    ``on_eval``: called with the figures of each suite evaluation during
    training, after :class:`agents.callbacks.SuiteEval` wrote them (the sweep's
    report to Ray Tune, :mod:`agents.sweep`); the closing check is not passed.
    ``eval_tests``/``eval_reps``: the evaluation's tests and repetitions
    instead of :data:`agents.callbacks.EVAL_TESTS` x ``EVAL_REPS`` (recorded in
    ``args.yaml`` when given; a sweep's cheaper or wider check).

    ``resume``: an interrupted run folder; training goes on from its newest
    checkpoint with its own configuration up to its total of env-steps.
    """
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import CallbackList

    from .callbacks import Checkpoints, FreezeActor, Progress, SuiteEval, save_policy

    done = 0
    if resume is not None:
        run_dir = Path(resume)
        try:
            cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
            args = yaml.safe_load((run_dir / "args.yaml").read_text())
            latest = json.loads((run_dir / "checkpoints" / "latest.json").read_text())
        except (OSError, ValueError, yaml.YAMLError) as e:
            raise ValueError(f"--resume {run_dir}: not a resumable run folder ({type(e).__name__}: {e})") from None
        env_id, algo, seed = cfg.pop("env_id"), cfg.pop("algo"), int(args["seed"])
        hp = cfg
        done = int(latest["timesteps"])
        ckpt = run_dir / "checkpoints" / latest["folder"]
        eval_every = args.get("eval_every") if eval_every is None else eval_every
        checkpoint_every = args.get("checkpoint_every") if checkpoint_every is None else checkpoint_every
    else:
        hp = load_hyperparams(env_id, algo, hyperparams)
        if n_envs is not None:
            hp["n_envs"] = int(n_envs)
        if timesteps is not None:
            hp["n_timesteps"] = int(timesteps)
    total = int(hp["n_timesteps"])
    eval_every = int(eval_every if eval_every is not None else max(total // 10, 1))
    checkpoint_every = int(checkpoint_every if checkpoint_every is not None else max(total // 10, 1))
    torch.set_num_threads(max(1, int(torch_threads)))  # small MLPs: more threads only contend with the kernel
    # a resumed run draws new episodes: its env seed moves on with the steps already done
    venv = make_vec_env(
        env_id,
        algo,
        hp["n_envs"],
        seed + done,
        hp.get("env_kwargs") or {},
        bool(hp.get("normalize")),
        bool(hp.get("dither")),
    )
    if resume is None:
        args = {
            "env_id": env_id,
            "algo": algo,
            "timesteps": total,
            "n_envs": hp["n_envs"],
            "seed": seed,
            "out": str(out),
            "hyperparams": str(hyperparams or HYPERPARAMS),
            "torch_threads": int(torch_threads),
            "eval_every": eval_every,
            "checkpoint_every": checkpoint_every,
            "init_from": None if init is None else str(init),
            "critic_warmup": int(critic_warmup),
        }
        if eval_tests is not None:
            args["eval_tests"] = list(eval_tests)
        if eval_reps is not None:
            args["eval_reps"] = int(eval_reps)
        run_dir = start_run(out, env_id, algo, seed, hp, venv, args, argv)
    cls = {"ppo": PPO, "sac": SAC}[algo]
    model = cls(
        policy_class(hp.get("policy", "MlpPolicy")),
        venv,
        seed=seed + done,
        verbose=verbose,
        device="cpu",
        tensorboard_log=_tensorboard_dir(run_dir),
        **_algo_kwargs(algo, hp, int(venv.action_space.shape[0])),
    )
    if resume is not None:
        model.set_parameters(str(ckpt / "model.zip"), exact_match=True, device="cpu")  # weights and optimiser
        if hp.get("normalize"):
            _load_statistics(venv, ckpt)
        model.num_timesteps = done
    elif init is not None:
        init_from(model, venv, init, env_id, algo)
    elif hp.get("prior_level") is not None:
        set_action_prior(model, hp["prior_level"], float(hp.get("prior_logit", 3.0)), hp.get("prior_log_std"))
    if hp.get("normalize") and (init is not None or args.get("init_from")):
        # an inherited policy keeps the observation statistics it was trained with: updating them would
        # move its inputs under it (even while its actor is frozen) and untie an axle-shared one's
        venv.training = False
    if algo == "sac" and total <= int(hp.get("learning_starts", 100)):
        print(
            f"warning: --timesteps {total} <= learning_starts {hp.get('learning_starts', 100)}: SAC will not "
            "update its policy in this run (the saved model is the untrained one)",
            file=sys.stderr,
        )
    ev_kw = {k: v for k, v in (("tests", args.get("eval_tests")), ("reps", args.get("eval_reps"))) if v is not None}
    evaluator = SuiteEval(run_dir, eval_every, **ev_kw)
    cbs = [Checkpoints(run_dir, checkpoint_every), evaluator]
    warm = int(args.get("critic_warmup") or 0)
    if algo == "ppo" and warm > done:
        cbs.append(FreezeActor(warm))
    if on_eval is not None:
        cbs.append(_on_eval(evaluator, on_eval))
    if progress:
        cbs.append(Progress(total, evaluator))
    t0 = time.perf_counter()
    model.learn(
        total_timesteps=max(total - done, 0),
        callback=CallbackList(cbs),
        reset_num_timesteps=resume is None,
        tb_log_name="tb",
    )
    wall = time.perf_counter() - t0
    if algo == "ppo":
        FreezeActor.set(model, False)
    save_policy(run_dir, model, venv)
    final = evaluator.evaluate() if final_check else None  # the final policy through the check; it may become the best
    prev = yaml.safe_load((run_dir / "train.yaml").read_text()) if (run_dir / "train.yaml").is_file() else {}
    wall_total = float(prev.get("wall_s", 0.0)) + wall if resume is not None else wall
    (run_dir / "train.yaml").write_text(
        yaml.safe_dump(
            {
                "wall_s": round(wall_total, 2),
                "timesteps": int(model.num_timesteps),
                "fps": round((model.num_timesteps - done) / max(wall, 1e-9), 1),
                "resumed_at": done if resume else None,
                "final_check": final,
                "best_figure": evaluator.best,
            },
            sort_keys=False,
        )
    )
    if final is not None:
        _report_check(final, evaluator.tests, evaluator.reps)
    venv.close()
    return run_dir


def _on_eval(evaluator, fn):
    """An SB3 callback passing each new evaluation of ``evaluator`` (a SuiteEval) to ``fn`` in the step that made it."""
    from stable_baselines3.common.callbacks import BaseCallback

    class OnEval(BaseCallback):
        seen = None

        def _on_step(self) -> bool:
            last = evaluator.last
            if last is not None and last is not self.seen:
                self.seen = last
                fn(dict(last))
            return True

    return OnEval()


def _report_check(fig: dict, tests=None, reps: int | None = None) -> None:
    """Print what the trained policy does on the low-adhesion check, and warn where it learned nothing useful."""
    from .callbacks import EVAL_REPS, EVAL_TESTS

    tests, reps = tests or EVAL_TESTS, reps or EVAL_REPS
    print(
        f"low-adhesion check ({', '.join(tests)}, {reps} repetitions): stopping distance "
        f"{fig['ratio']:.3f} x MSG1's, {fig['failed_share']:.0%} of runs fail a criterion, "
        f"{fig['vent_slots']} vent slots",
        file=sys.stderr,
    )
    if fig["vent_slots"] == 0:
        print(
            "warning: the policy never vents on low adhesion: it brakes like no WSP (train longer, or start "
            "from a distilled policy: python -m agents.distill, then --init-from)",
            file=sys.stderr,
        )
