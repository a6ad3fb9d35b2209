"""The command line of ``train.py``: one training run (:func:`agents.train.train`) or a Ray sweep (:mod:`agents.sweep`).

It sits above both, so that the sweep can run trainings without the trainer
knowing of sweeps.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from . import train as trainer
from .sweep import main_sweep
from .train import ALGOS, HYPERPARAMS, train


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of ``train.py``."""
    ap = argparse.ArgumentParser(prog="train.py", description=trainer.__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="wsp/Coach-v0", help="registered env id")
    ap.add_argument("--algo", default="ppo", choices=list(ALGOS))
    ap.add_argument("--timesteps", type=int, default=None, help="total env steps (default: the YAML's n_timesteps)")
    ap.add_argument("--n-envs", type=int, default=None, help="envs in the native vector env (default: the YAML's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs", help="folder that receives the run folder")
    ap.add_argument("--hyperparams", default=None, help=f"YAML of hyperparameters (default {HYPERPARAMS.name})")
    ap.add_argument("--torch-threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument(
        "--eval-every", type=int, default=None, help="env-steps between suite evaluations (default: a tenth of the run)"
    )
    ap.add_argument(
        "--checkpoint-every", type=int, default=None, help="env-steps between checkpoints (default: a tenth of the run)"
    )
    ap.add_argument(
        "--init-from",
        default=None,
        metavar="RUN",
        help="start from the policy of this run or policy folder (e.g. a distilled one)",
    )
    ap.add_argument(
        "--critic-warmup",
        type=int,
        default=0,
        help="PPO: env-steps with the actor frozen at the start (after --init-from)",
    )
    ap.add_argument(
        "--resume", default=None, metavar="RUN", help="continue an interrupted run from its last checkpoint"
    )
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("-v", "--verbose", type=int, default=0)
    ap.add_argument(
        "--sweep",
        default=None,
        metavar="SWEEP.yaml",
        help="run the seeds x hyperparameter sets of this file as Ray Tune trials with ASHA into "
        "OUT/<sweep name>/ (agents.sweep, docs/ray.md); needs pip install -e '.[ray]'",
    )
    ap.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="with --sweep: the Ray cluster (default: RAY_ADDRESS, a running local cluster, else a new local one)",
    )
    a = ap.parse_args(argv)
    if a.sweep is not None:
        return main_sweep(a.sweep, a.out, a.ray, [sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    if a.ray is not None:
        print("train.py: error: --ray runs a sweep: give --sweep SWEEP.yaml", file=sys.stderr)
        return 2
    import envs

    if a.env not in envs.ENV_IDS:
        print(f"error: --env {a.env!r}: expected one of {sorted(envs.ENV_IDS)}", file=sys.stderr)
        return 2
    try:
        cmd = [sys.argv[0], *(argv if argv is not None else sys.argv[1:])]
        run_dir = train(
            a.env,
            a.algo,
            a.timesteps,
            a.n_envs,
            a.seed,
            a.out,
            a.hyperparams,
            a.verbose,
            argv=cmd,
            torch_threads=a.torch_threads,
            eval_every=a.eval_every,
            checkpoint_every=a.checkpoint_every,
            progress=not a.no_progress,
            init=a.init_from,
            critic_warmup=a.critic_warmup,
            resume=a.resume,
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
