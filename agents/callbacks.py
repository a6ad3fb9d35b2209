"""What a training run does besides learning: checkpoints, a suite-based evaluation, a progress bar.

- :class:`Checkpoints` saves the model and its normalisation every
  ``every`` env-steps into ``<run>/checkpoints/`` and records the newest in
  ``checkpoints/latest.json`` (``train.py --resume RUN`` starts from it);
- :class:`SuiteEval` runs the current policy, deterministic, through a few
  low-adhesion tests of the coach programme with repetition seeds of their
  own (:data:`EVAL_SEED`, never the campaign seeds of ``evaluate.py``'s
  reports), next to MSG1 on the same runs; its figure (lower is better) is
  the mean paired ratio ``s / s_MSG1`` plus the share of runs that fail a
  criterion.  The best policy so far is written to ``<run>/best/`` (a
  policy folder ``evaluate.py --policy`` takes), every evaluation to
  ``<run>/eval.jsonl`` and to TensorBoard;
- :class:`FreezeActor` keeps the actor fixed during a critic warm-up;
- :class:`Progress` is a tqdm bar with the env-steps per second and the
  latest evaluation.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

EVAL_TESTS = ("T06", "T07", "EN5", "SUD")  # low-adhesion tests of the training-time evaluation (ours)
EVAL_REPS = 2  # repetitions of each
EVAL_SEED = 9_001  # repetition seeds of the training-time evaluation: never a reporting campaign's seed


def save_policy(folder: Path, model, venv, files_from: Path | None = None) -> Path:
    """Write ``model.zip`` and its normalisation (``vecnormalize.json``/``.pkl``) into ``folder``.

    ``files_from``: a run folder whose ``env.json`` (and ``config.yaml``) are
    copied beside, so that ``folder`` is a policy folder on its own.
    """
    from stable_baselines3.common.vec_env import VecNormalize

    from .policy import ENV_FILE, VECNORM_FILE, VECNORM_JSON, write_vecnormalize_json

    folder.mkdir(parents=True, exist_ok=True)
    model.save(folder / "model.zip")
    vn = venv if isinstance(venv, VecNormalize) else None
    if vn is not None:
        write_vecnormalize_json(vn, folder / VECNORM_JSON)
        vn.save(str(folder / VECNORM_FILE))
    if files_from is not None:
        for name in (ENV_FILE, "config.yaml"):
            if (files_from / name).is_file():
                shutil.copyfile(files_from / name, folder / name)
    return folder


class Checkpoints(BaseCallback):
    """Save ``checkpoints/step_<N>/`` every ``every`` env-steps; ``checkpoints/latest.json`` names the newest."""

    def __init__(self, run_dir: Path, every: int, keep: int = 3):
        super().__init__()
        self.run_dir, self.every, self.keep = Path(run_dir), int(every), int(keep)
        self._next = None

    def _on_training_start(self) -> None:
        self._next = (self.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.every > 0 and self.num_timesteps >= self._next:
            self.save()
            self._next += self.every
        return True

    def save(self) -> Path:
        """Write a checkpoint now and return its folder."""
        root = self.run_dir / "checkpoints"
        folder = save_policy(
            root / f"step_{self.num_timesteps}", self.model, self.training_env, files_from=self.run_dir
        )  # a policy folder of its own (evaluate.py --policy)
        (root / "latest.json").write_text(
            json.dumps({"timesteps": int(self.num_timesteps), "folder": folder.name}) + "\n"
        )
        old = sorted((p for p in root.glob("step_*") if p.is_dir()), key=lambda p: int(p.name.split("_")[1]))
        for p in old[: -self.keep]:
            shutil.rmtree(p, ignore_errors=True)
        return folder


def paired_figure(runs_policy: dict, runs_base: dict) -> dict:
    """The evaluation's figures from per-test run lists: mean paired ratio, failed share, and their sum."""
    ratios, failed, total, vents = [], 0, 0, 0
    for tid, runs in runs_policy.items():
        for r, b in zip(runs, runs_base[tid], strict=True):
            total += 1
            failed += not r["passed"]
            vents += int(sum(r["vent_slots"]))
            if r["stopping_distance_m"] is not None and b["stopping_distance_m"]:
                ratios.append(r["stopping_distance_m"] / b["stopping_distance_m"])
    ratio = float(np.mean(ratios)) if ratios else float("nan")
    share = failed / max(total, 1)
    return {"ratio": ratio, "failed_share": share, "figure": ratio + share, "vent_slots": vents}


class SuiteEval(BaseCallback):
    """Every ``every`` env-steps: the policy through :data:`EVAL_TESTS`, the best kept (see the module docstring)."""

    def __init__(self, run_dir: Path, every: int, tests=EVAL_TESTS, reps: int = EVAL_REPS, seed: int = EVAL_SEED):
        super().__init__()
        self.run_dir, self.every = Path(run_dir), int(every)
        self.tests, self.reps, self.seed = list(tests), int(reps), int(seed)
        self.best = float("inf")
        self.last: dict | None = None
        self._next = None
        self._record = None

    def _on_training_start(self) -> None:
        from envs.rl.episodes import EpisodeBatch

        from .policy import read_env_record

        self._record, _ = read_env_record(self.run_dir / "model.zip")
        rec = self._record
        self._v_scale = EpisodeBatch(1, preset=rec["preset"], obs_mode="ecu", history=rec["history"]).v_scale
        self._next = (self.num_timesteps // self.every + 1) * self.every if self.every > 0 else None
        best = self.run_dir / "best" / "eval.json"
        if best.is_file():  # a resumed run keeps its best
            self.best = float(json.loads(best.read_text())["figure"])

    def _on_step(self) -> bool:
        if self._next is not None and self.num_timesteps >= self._next:
            self.evaluate()
            self._next += self.every
        return True

    def controller(self):
        """The current policy as a suite controller (frozen copy of the normalisation)."""
        from .policy import ObsNormalizer, SB3Policy

        norm = ObsNormalizer.of(self.training_env) if hasattr(self.training_env, "obs_rms") else None
        return SB3Policy(self.model, self._record, norm, name="policy", v_scale=self._v_scale)

    def evaluate(self) -> dict:
        """Run the evaluation now; write its line, the TensorBoard scalars and the best policy."""
        from envs.suite.cli import resolve_controllers
        from envs.suite.programme import load_suite
        from envs.suite.runner import run_campaign

        t0 = time.perf_counter()
        ctrls, roles = resolve_controllers({"policy": self.controller()})
        camp = run_campaign(
            load_suite("coach"), ctrls, roles, tests=self.tests, reps=self.reps, seed=self.seed, keep_reps=()
        )
        fig = paired_figure(camp.runs["policy"], camp.runs["msg1"])
        fig.update({"timesteps": int(self.num_timesteps), "wall_s": round(time.perf_counter() - t0, 2)})
        for k in ("ratio", "failed_share", "figure"):
            self.logger.record(f"suite/{k}", fig[k])
        with (self.run_dir / "eval.jsonl").open("a") as fh:
            fh.write(json.dumps(fig) + "\n")
        if fig["figure"] < self.best:
            self.best = fig["figure"]
            folder = save_policy(self.run_dir / "best", self.model, self.training_env, files_from=self.run_dir)
            (folder / "eval.json").write_text(json.dumps(fig, indent=1) + "\n")
        self.last = fig
        return fig


class FreezeActor(BaseCallback):
    """Keep a PPO actor's weights fixed for the first ``steps`` env-steps (a critic warm-up after ``--init-from``)."""

    def __init__(self, steps: int):
        super().__init__()
        self.steps = int(steps)

    def _on_rollout_start(self) -> None:
        self.set(self.model, self.num_timesteps < self.steps)

    def _on_step(self) -> bool:
        return True

    @staticmethod
    def set(model, frozen: bool) -> None:
        """Freeze (or free) the actor's own layers of a PPO policy."""
        pol = model.policy
        for mod in (pol.action_net, pol.mlp_extractor.policy_net):
            for prm in mod.parameters():
                prm.requires_grad_(not frozen)


class Progress(BaseCallback):
    """A tqdm bar over the run's env-steps, with fps and the latest suite evaluation."""

    def __init__(self, total: int, evaluator: SuiteEval | None = None):
        super().__init__()
        self.total, self.evaluator = int(total), evaluator
        self.bar = None

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self.bar = tqdm(
            total=self.total,
            initial=int(self.num_timesteps),
            unit="step",
            unit_scale=True,
            desc="train",
            dynamic_ncols=True,
        )
        self._seen = int(self.num_timesteps)

    def _on_step(self) -> bool:
        self.bar.update(int(self.num_timesteps) - self._seen)
        self._seen = int(self.num_timesteps)
        last = self.evaluator.last if self.evaluator is not None else None
        if last is not None:
            self.bar.set_postfix_str(
                f"suite ratio {last['ratio']:.3f}, failed {last['failed_share']:.0%}", refresh=False
            )
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()
