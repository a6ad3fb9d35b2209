"""Distil a privileged teacher (the tuned oracle) into an ECU-only student: behaviour cloning, then DAgger.

The oracle (:mod:`baselines.oracle`) regulates each axle's *true* slide to a
tuned multiple of the adhesion peak: it knows the vehicle speed and the rail,
which no ECU does.  The student is an ordinary ``train.py`` PPO policy (SB3
``MlpPolicy`` on the env's ``ecu`` observation with its history blocks,
``MultiDiscrete`` levels), so it is evaluated, fine-tuned with PPO
(``train.py --init-from RUN``) and exported like any other run.

The recipe (Ross, Gordon and Bagnell, "A Reduction of Imitation Learning and
Structured Prediction to No-Regret Online Learning", 2011; privileged
teachers as in Chen et al., "Learning by Cheating", 2019):

1. **round 0, behaviour cloning**: the teacher brakes ``runs_per_round`` runs
   of the env's randomisation (:func:`training_runs`); every ECU cycle of
   every running vehicle gives a pair (the student's observation, the
   teacher's levels);
2. **rounds 1..R, DAgger**: the student brakes new runs, except a share
   ``beta_k = beta0 ** k`` of the vehicles on which the teacher keeps driving;
   the teacher labels every cycle it sees (its own state follows the same
   observations, its levels are not applied where the student drives);
3. after each round the student is trained on all pairs so far (cross-entropy
   of the teacher's level per axle, Adam), and its agreement with the
   teacher is measured on a held-out round of the teacher's own runs.

Observation normalisation is fixed from round 0's observations (mean and
variance, as SB3's ``VecNormalize`` would have found them) and saved with the
model.  Training draws only the env's randomised runs, never the suite's.

``python -m agents.distill --rounds 4 --runs-per-round 192 --seed 1 --out runs``
writes a run folder like ``train.py``'s (``distill.yaml`` holds each round's
figures).

>>> cfg = DistillConfig(rounds=1)
>>> [round(cfg.beta(k), 3) for k in range(3)]
[1.0, 0.5, 0.25]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from envs.model.ecu import Controller, EcuObs

ENV_ID = "wsp/Coach-v0"


@dataclass(frozen=True)
class DistillConfig:
    """Settings of a distillation (all ours; see the module docstring)."""

    rounds: int = 4  # DAgger rounds after the behaviour-cloning round 0
    runs_per_round: int = 192  # randomised runs braked per round
    hard_share: float = 0.25  # share of each round's runs drawn from the very-low-adhesion ranges
    dry_share: float = 0.0  # share of each round's runs drawn from plain dry rails (baselines.tune.DRY_RANGES)
    beta0: float = 0.5  # share of teacher-driven vehicles in round k: beta0 ** k (round 0: all)
    epochs: int = 12  # passes over all pairs after each round
    batch_size: int = 4096  # pairs per gradient step
    learning_rate: float = 1e-3  # Adam
    history: int = 2  # history blocks of the student's observation
    net_arch: tuple[int, ...] = (128, 128)  # hidden layers of the student (and of its PPO critic)
    holdout_runs: int = 64  # teacher runs of the held-out agreement check
    policy: str = "mlp"  # the student's network: "mlp" (SB3's MlpPolicy) or "axle_shared" (agents.axle_shared)
    effects: tuple[str, ...] = ()  # model effects (beyond the nominal ones) randomised in the runs (Ranges.effects)
    p_effect: float = 0.5  # each listed effect is on in a run with this probability

    def beta(self, k: int) -> float:
        """Share of teacher-driven vehicles in round ``k``."""
        return 1.0 if k == 0 else float(self.beta0**k)


def training_runs(
    seed: int,
    n: int,
    hard_share: float = 0.25,
    preset: str = "coach",
    dry_share: float = 0.0,
    effects: Sequence[str] = (),
    p_effect: float = 0.5,
):
    """``n`` runs and configs: the env's own randomisation plus shares of very low adhesion and of dry rail.

    The very-low runs come from :data:`baselines.tune.HARD_RANGES` (the
    EN5-like stops, rare in the env's draw), the dry ones from
    :data:`baselines.tune.DRY_RANGES` (plain dry rails up to 176 km/h, on
    gradients: where a WSP must stay silent); every part draws from
    generators of ``seed`` alone.  ``effects``: model effects each run
    switches on with probability ``p_effect``, their parameters drawn over
    :data:`envs.model.effect_params.RANGES` (domain randomisation of the model).
    """
    from dataclasses import replace

    from baselines.tune import DRY_RANGES, HARD_RANGES
    from envs.rl.conditions import DEFAULT_RANGES, draw_runs

    n_hard = int(round(hard_share * n))
    n_dry = int(round(dry_share * n))
    # with no effects the draws are the plain ranges' (draw_run only draws effects that are listed)
    base, hard, dry = (
        replace(r, effects=tuple(effects), p_effect=p_effect) for r in (DEFAULT_RANGES, HARD_RANGES, DRY_RANGES)
    )
    pairs = (
        draw_runs(seed, n - n_hard - n_dry, preset, base)
        + draw_runs(seed + 500_000, n_hard, preset, hard)
        + draw_runs(seed + 700_000, n_dry, preset, dry)
    )
    return [r for r, _ in pairs], [c for _, c in pairs]


class EcuObserver:
    """The env's ``ecu`` observation of a batch, built from :class:`EcuObs` each cycle (history advanced)."""

    def __init__(self, n_axles: int, history: int, preset: str = "coach"):
        from agents.policy import EnvObsController
        from envs.rl.episodes import EpisodeBatch

        core = EpisodeBatch(1, preset=preset, obs_mode="ecu", history=history)
        rec = {"n_axles": n_axles, "history": history, "continuous": False, "preset": preset}
        self._builder = EnvObsController(rec, name="observer", v_scale=core.v_scale)
        self.size = int(core.obs.shape[1])

    def reset(self, n: int, n_axles: int) -> None:
        """Start ``n`` runs."""
        self._builder.reset(n, n_axles)

    def __call__(self, obs: EcuObs) -> np.ndarray:
        """``(n, size)`` float32 observations of this cycle."""
        return self._builder.observe(obs)


#: the student's network: SB3 policy name and policy_kwargs from the hidden widths
POLICIES = {
    "mlp": lambda h: ("MlpPolicy", {"net_arch": list(h)}),
    "axle_shared": lambda h: ("AxleSharedPolicy", {"hidden": list(h)}),
}


def actor_logits(policy, x):
    """Per-axle logits ``(n, n_axles, 7)`` of an SB3 MultiDiscrete policy (MLP or axle-shared) at normalised ``x``."""
    lat = policy.mlp_extractor.forward_actor(policy.extract_features(x, policy.pi_features_extractor))
    return policy.action_net(lat).reshape(len(x), -1, 7)


class Student:
    """The student's deterministic levels from raw observations (normalise, argmax per axle)."""

    def __init__(self, policy, mean: np.ndarray, var: np.ndarray, clip: float = 10.0, eps: float = 1e-8):
        from .axle_shared import AxleSharedPolicy, tie_statistics

        if isinstance(policy, AxleSharedPolicy):  # one statistic per feature, so that it tiles to any axle count
            mean, var = tie_statistics(mean, var, policy.n_axles, policy.history)
        self.policy, self.mean, self.var, self.clip = policy, mean, var, clip
        self.std = np.sqrt(var + eps)

    def normalise(self, o: np.ndarray) -> np.ndarray:
        """VecNormalize's observation normalisation with frozen statistics."""
        return np.clip((o - self.mean) / self.std, -self.clip, self.clip).astype(np.float32)

    def logits(self, o: np.ndarray):
        """Per-axle logits ``(n, n_axles, 7)`` (torch) of raw observations."""
        import torch

        with torch.no_grad():
            x = torch.as_tensor(self.normalise(o))
            return actor_logits(self.policy, x)

    def levels(self, o: np.ndarray) -> np.ndarray:
        """Levels ``(n, n_axles)`` in -3..3."""
        return self.logits(o).argmax(dim=-1).numpy().astype(np.int64) - 3


def collect(
    runs,
    configs,
    teacher: Controller,
    observer: EcuObserver,
    student: Student | None = None,
    beta: float = 1.0,
    rng: np.random.Generator | None = None,
    max_time_s: float = 200.0,
):
    """Brake ``runs``; return ``(obs, teacher_levels, stats)`` of every cycle of every running vehicle.

    Vehicles in a share ``beta`` (drawn with ``rng``) are driven by the
    teacher, the others by ``student``; with no student every vehicle is.
    ``stats`` holds the teacher/student agreement on the student-driven cycles.
    """
    from envs.model.plant import Plant

    plant = Plant.build(list(runs), list(configs))
    plant.reset()
    n, nax = plant.n, plant.n_axles
    teacher.reset(n, nax)
    observer.reset(n, nax)
    rng = rng or np.random.default_rng(0)
    by_teacher = np.ones(n, dtype=bool) if student is None else rng.random(n) < beta
    xs, ys, agree, seen = [], [], 0, 0
    for _ in range(int(np.ceil(max_time_s / plant.T_c))):
        if plant.done.all():
            break
        active = ~plant.done
        ecu = EcuObs.from_plant(plant, privileged=True)
        o = observer(ecu)
        y = np.asarray(teacher.act(ecu), dtype=np.int64)
        lv = y
        if student is not None:
            s = student.levels(o)
            mine = active & ~by_teacher
            agree += int((s[mine] == y[mine]).sum())
            seen += int(mine.sum()) * nax
            lv = np.where(by_teacher[:, None], y, s)
        xs.append(o[active])
        ys.append(y[active])
        plant.step(lv)
    stats = {
        "cycles": int(sum(len(x) for x in xs)),
        "student_agreement": agree / seen if seen else None,
        "finished": float(plant.done.mean()),
    }
    return np.concatenate(xs), np.concatenate(ys), stats


def fit(
    policy,
    student: Student,
    obs: np.ndarray,
    levels: np.ndarray,
    epochs: int,
    batch_size: int,
    optimizer,
    rng: np.random.Generator,
) -> float:
    """Train ``policy``'s actor on (obs, levels) by cross-entropy; return the last epoch's mean loss."""
    import torch

    x_all = torch.as_tensor(student.normalise(obs))
    y_all = torch.as_tensor(levels + 3, dtype=torch.long)
    n = len(x_all)
    loss_epoch = float("nan")
    for _ in range(epochs):
        perm = torch.as_tensor(rng.permutation(n))
        total = 0.0
        for i in range(0, n, batch_size):
            idx = perm[i : i + batch_size]
            logits = actor_logits(policy, x_all[idx])
            loss = torch.nn.functional.cross_entropy(logits.reshape(-1, 7), y_all[idx].reshape(-1))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += loss.item() * len(idx)
        loss_epoch = total / n
    return loss_epoch


def agreement(student: Student, obs: np.ndarray, levels: np.ndarray) -> float:
    """Share of (cycle, axle) pairs where the student's level equals the teacher's."""
    return float((student.levels(obs) == levels).mean())


def distill(
    cfg: DistillConfig = DistillConfig(),
    seed: int = 1,
    out: str | Path = "runs",
    teacher: str = "oracle",
    argv: Sequence[str] | None = None,
    log=print,
    init: str | Path | None = None,
    teacher_set: dict | None = None,
) -> Path:
    """Run the recipe of the module docstring; write and return the run folder.

    ``init``: a distilled run to go on from: its student (weights and frozen
    normalisation) and its teacher's recorded constants; the rounds are then
    all DAgger rounds (numbered on from 1), on new runs.  ``teacher_set``:
    teacher constants to change (e.g. ``{"v_cap_kmh": 20.0}`` for the oracle),
    applied after those, and recorded with them.
    """
    import torch
    from stable_baselines3 import PPO

    from baselines.registry import make

    from .callbacks import save_policy
    from .train import make_vec_env, policy_class, start_run

    torch.set_num_threads(1)  # small MLPs: more threads only contend with the kernel (as train.py)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env_kwargs = {"history": cfg.history}
    venv = make_vec_env(ENV_ID, "ppo", 8, seed, env_kwargs, normalize=True)
    if cfg.policy not in POLICIES:
        raise ValueError(f"policy {cfg.policy!r}: expected one of {sorted(POLICIES)}")
    pol_name, pol_kwargs = POLICIES[cfg.policy](cfg.net_arch)
    model = PPO(policy_class(pol_name), venv, seed=seed, device="cpu", policy_kwargs=pol_kwargs)
    policy = model.policy
    teach = make(teacher)
    student, first = None, 0
    if init is not None:
        teach, student, first = _go_on_from(Path(init), teacher, policy, venv)
    if teacher_set:
        from dataclasses import replace

        try:
            teach = type(teach)(replace(teach.params, **teacher_set))
        except (TypeError, AttributeError) as e:
            raise ValueError(f"teacher {teacher!r}: constants {sorted(teacher_set)} cannot be set ({e})") from None
    n_axles = venv.action_space.shape[0]
    observer = EcuObserver(n_axles, cfg.history)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.learning_rate)
    draw = {"dry_share": cfg.dry_share, "effects": cfg.effects, "p_effect": cfg.p_effect}
    h_runs, h_cfgs = training_runs(seed * 1000 + 999, cfg.holdout_runs, cfg.hard_share, **draw)
    h_obs, h_lv, _ = collect(h_runs, h_cfgs, teach, observer)
    X, Y, rounds = [], [], []
    t0 = time.time()
    for k in range(first, first + cfg.rounds + (1 if init is None else 0)):
        runs, cfgs = training_runs(seed * 1000 + k, cfg.runs_per_round, cfg.hard_share, **draw)
        x, y, st = collect(runs, cfgs, teach, observer, student, cfg.beta(k), rng)
        X.append(x)
        Y.append(y)
        if student is None:  # frozen normalisation from the teacher's own states
            student = Student(policy, x.mean(axis=0).astype(np.float64), x.var(axis=0).astype(np.float64))
        loss = fit(policy, student, np.concatenate(X), np.concatenate(Y), cfg.epochs, cfg.batch_size, opt, rng)
        rec = {
            "round": k,
            "beta": cfg.beta(k),
            "pairs": int(sum(len(a) for a in X)),
            "loss": round(loss, 5),
            "holdout_agreement": round(agreement(student, h_obs, h_lv), 5),
            "on_policy_agreement": None if st["student_agreement"] is None else round(st["student_agreement"], 5),
            "wall_s": round(time.time() - t0, 1),
        }
        rounds.append(rec)
        log(f"[distill] round {k}: {rec}")
    venv.obs_rms.mean = student.mean.copy()
    venv.obs_rms.var = student.var.copy()
    venv.obs_rms.count = float(len(X[0]))
    hp = {"policy": pol_name, "n_envs": 8, "normalize": True, "env_kwargs": env_kwargs, "policy_kwargs": pol_kwargs}
    args = {
        "recipe": "distill",
        "teacher": teacher,
        "seed": seed,
        "out": str(out),
        "init": None if init is None else str(init),
        "teacher_set": teacher_set,
        **asdict(cfg),
    }
    run_dir = start_run(out, ENV_ID, "ppo", seed, hp, venv, args, argv, tag="distill")
    save_policy(run_dir, model, venv)
    import yaml

    params = getattr(teach, "params", None)
    (run_dir / "distill.yaml").write_text(
        yaml.safe_dump(
            {
                "teacher": teacher,
                "config": asdict(cfg),
                "teacher_params": params.to_dict() if params else None,
                "rounds": rounds,
                "wall_s": round(time.time() - t0, 1),
            },
            sort_keys=False,
        )
    )
    venv.close()
    return run_dir


def _go_on_from(run: Path, teacher: str, policy, venv):
    """The teacher (with the constants ``run`` recorded), the student of ``run`` in ``policy``, the next round."""
    import yaml

    from baselines.registry import PARAMS, make

    from .policy import VECNORM_JSON, read_vecnormalize_json
    from .train import _policy_weights

    try:
        rec = yaml.safe_load((run / "distill.yaml").read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"{run}: not a distilled run folder ({type(e).__name__}: {e})") from None
    if rec.get("teacher") != teacher:
        raise ValueError(f"{run / 'distill.yaml'}: teacher {rec.get('teacher')!r}, not {teacher!r}")
    teach = make(teacher)
    if rec.get("teacher_params") and teacher in PARAMS:
        teach = type(teach)(PARAMS[teacher](**rec["teacher_params"]))
    policy.load_state_dict(_policy_weights(run / "model.zip")["policy"])
    stats = read_vecnormalize_json(run / VECNORM_JSON, venv.observation_space.shape)
    student = Student(policy, stats.mean.copy(), stats.var.copy())
    return teach, student, int(rec["rounds"][-1]["round"]) + 1


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    d = DistillConfig()
    ap = argparse.ArgumentParser(prog="python -m agents.distill", description=__doc__.split("\n\n")[0])
    ap.add_argument("--teacher", default="oracle", help="baseline that labels (default: the tuned oracle)")
    ap.add_argument("--rounds", type=int, default=d.rounds)
    ap.add_argument("--runs-per-round", type=int, default=d.runs_per_round)
    ap.add_argument("--epochs", type=int, default=d.epochs)
    ap.add_argument("--history", type=int, default=d.history)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--dry-share", type=float, default=d.dry_share, help="share of plain dry runs per round")
    ap.add_argument("--learning-rate", type=float, default=d.learning_rate)
    ap.add_argument("--init-from", default=None, metavar="RUN", help="go on from a distilled run (DAgger rounds)")
    ap.add_argument("--policy", choices=sorted(POLICIES), default=d.policy, help="the student's network")
    ap.add_argument(
        "--effects",
        default="",
        help="model effects randomised in the training runs, comma-separated "
        "(each on with probability --p-effect); default none: the nominal model",
    )
    ap.add_argument("--p-effect", type=float, default=d.p_effect)
    ap.add_argument(
        "--teacher-set",
        default="",
        metavar="NAME=VALUE,...",
        help="teacher constants to change, e.g. v_cap_kmh=20 (the oracle's slide-speed cap)",
    )
    ap.add_argument("--out", default="runs")
    a = ap.parse_args(argv)
    from envs.model.effects import parse_effects

    try:
        effects = tuple(sorted(parse_effects(a.effects, where="--effects")))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cfg = DistillConfig(
        rounds=a.rounds,
        runs_per_round=a.runs_per_round,
        epochs=a.epochs,
        history=a.history,
        dry_share=a.dry_share,
        learning_rate=a.learning_rate,
        policy=a.policy,
        effects=effects,
        p_effect=a.p_effect,
    )
    try:
        tset = {k.strip(): float(v) for k, v in (x.split("=", 1) for x in a.teacher_set.split(",") if x.strip())}
    except ValueError:
        print(f"error: --teacher-set {a.teacher_set!r}: expected NAME=NUMBER,...", file=sys.stderr)
        return 2
    cmd = [sys.argv[0], *(argv if argv is not None else sys.argv[1:])]
    try:
        print(distill(cfg, a.seed, a.out, a.teacher, argv=cmd, init=a.init_from, teacher_set=tset or None))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
