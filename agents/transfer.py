"""An axle-shared policy trained on one vehicle, run on another number of axles: ``python -m agents.transfer FOLDER``.

:func:`transfer` rebuilds the policy of a folder for another preset (the
weights unchanged, the observation layout, action space and normalisation of
the new axle count); :func:`transfer_table` measures how far it holds next to
MSG1 and the oracle (docs/training.md, "Another number of axles").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .axle_shared import AxleSharedPolicy, tile_statistics
from .gated import GatedPolicy, load_gate
from .policy import ObsNormalizer, SB3Policy, load_policy, model_path, spaces_of


def transfer(folder: str | Path, preset: str, torch_threads: int | None = 1):
    """The axle-shared policy of ``folder`` (trained on one vehicle) as a controller of vehicle ``preset``.

    The weights are the trained ones, unchanged; the observation layout,
    the action space and the normalisation are those of ``preset``'s axle
    count.  A folder with ``gate.json`` is returned inside its gate.
    """
    from envs.rl.episodes import EpisodeBatch

    src = load_policy(folder, torch_threads)
    if not isinstance(src.policy, AxleSharedPolicy):
        raise ValueError(
            f"{model_path(folder)}: not an axle-shared policy ({type(src.policy).__name__}); "
            "only those run on another axle count"
        )
    H = src.policy.history
    rec = dict(src.record, preset=preset)
    core = EpisodeBatch(1, preset=preset, obs_mode="ecu", history=H)
    rec["n_axles"] = core.n_axles
    osp, asp = spaces_of(rec, core)
    pol = AxleSharedPolicy(osp, asp, lambda _: 0.0, hidden=src.policy.hidden)
    pol.load_state_dict(src.policy.state_dict(), strict=True)
    pol.set_training_mode(False)
    norm = src.vecnormalize
    if norm is not None:
        m, v = tile_statistics(norm.mean, norm.var, int(src.record["n_axles"]), core.n_axles, H)
        norm = ObsNormalizer(m, v, norm.clip_obs, norm.epsilon, norm.count)
    out = SB3Policy(pol, rec, norm, name=f"{src.name}@{preset}", v_scale=core.v_scale)
    gate = load_gate(model_path(folder).parent)
    return out if gate is None else GatedPolicy(out, gate, name=out.name)


def transfer_table(
    folder: str | Path,
    presets=("coach", "coach_2ax", "coach_6ax"),
    seed: int = 20_241,
    n: int = 48,
    n_hard: int = 16,
    n_dry: int = 8,
) -> list[dict]:
    """How far the policy of ``folder`` holds on other axle counts, next to MSG1 and the oracle.

    Per preset, on the same randomised runs (the baselines' held-out set
    make, :func:`baselines.tune.tuning_set`, of that vehicle; never the
    suite's): the mean of ``s / s_MSG1`` over the contaminated stops, the
    score of :mod:`baselines.score`, axle-seconds of lock above 30 km/h, and
    the dry runs on which the controller was not silent.
    """
    from baselines import score as sc
    from baselines.registry import make
    from baselines.tune import tuning_set
    from envs.model.ecu import NoWsp
    from envs.model.plant import Plant

    rows = []
    for preset in presets:
        runs, cfgs = tuning_set(seed, n, preset=preset, n_hard=n_hard, n_dry=n_dry)
        ref = sc.rollout(Plant.build(runs, cfgs), NoWsp())
        tots = {
            name: sc.rollout(Plant.build(runs, cfgs), ctrl)
            for name, ctrl in (("msg1", make("msg1")), ("oracle", make("oracle")), ("policy", transfer(folder, preset)))
        }
        low = ~ref.dry_run & ~ref.drag
        for name, tot in tots.items():
            ok = low & tot.finished & tots["msg1"].finished
            rows.append(
                {
                    "preset": preset,
                    "n_axles": int(tot.lock30_s.shape[1]),
                    "controller": name,
                    "ratio_msg1": float(np.mean(tot.stop_m[ok] / tots["msg1"].stop_m[ok])),
                    "score": float(sc.score(tot, ref)["score"]),
                    "lock30_axle_s": float(tot.lock30_s.sum()),
                    "dry_not_silent": int(((tot.wsp_cycles.sum(axis=1) > 0) & tot.dry_run).sum()),
                    "dry_runs": int(tot.dry_run.sum()),
                    "runs": len(runs),
                }
            )
    return rows


def main(argv=None) -> int:
    """``python -m agents.transfer FOLDER [--presets a,b]``: the transfer table of an axle-shared policy."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m agents.transfer", description=transfer_table.__doc__.split("\n")[0])
    ap.add_argument("folder", help="an axle-shared run or policy folder")
    ap.add_argument("--presets", default="coach,coach_2ax,coach_6ax")
    ap.add_argument("--seed", type=int, default=20_241, help="seed of the randomised set (default: the held-out one)")
    a = ap.parse_args(argv)
    from agents.transfer import transfer_table as table  # the module's own classes, not __main__'s copies

    try:
        rows = table(a.folder, tuple(p for p in a.presets.split(",") if p), a.seed)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(
        "| vehicle | axles | controller | s / s_MSG1 (contaminated stops) | score | lock > 30 km/h [axle-s] "
        "| dry runs not silent |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['preset']} | {r['n_axles']} | {r['controller']} | {r['ratio_msg1']:.3f} | {r['score']:.3f} | "
            f"{r['lock30_axle_s']:.1f} | {r['dry_not_silent']}/{r['dry_runs']} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
