"""A learned policy inside a WSP's activation logic: passive (+3) until an axle shows a real slide.

A distilled student (:mod:`agents.distill`) brakes low-adhesion stops well
but now and then holds for a cycle on a fast dry stop, where a WSP must stay
silent.  Real WSPs run their control law inside an activation logic; this
wraps any controller in the one the fuzzy baseline uses
(:class:`baselines.ecu.SlideActivation`): the inner controller's levels are
applied on active axles only, +3 elsewhere.  The inner controller still sees
every cycle (its history stays whole).

The gate's four constants are tuned like a baseline's (CMA-ES on the
randomised tuning set of :mod:`baselines.tune`, the same score, never the
suite): ``python -m agents.gated POLICY --generations 6`` prints them and
their tuning and held-out scores and writes ``gate.json`` into the policy
folder.

>>> GateParams().to_dict()["t_release"]
1.5
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from baselines.ecu import KMH, SlideActivation
from envs.model.ecu import Controller, EcuObs

from .policy import load_policy, model_path

GATE_FILE = "gate.json"


@dataclass(frozen=True)
class GateParams:
    """The activation logic's constants (ours; see :class:`baselines.ecu.SlideActivation`).  Per-row arrays allowed."""

    c_on: float = 2.0  # [km/h] floor of the activating slide
    q_on: float = 0.02  # [-] slope of the activating slide in v_ref [km/h]
    a_on: float = -3.0  # [m/s^2] deceleration that activates an axle
    t_release: float = 1.5  # [s] quiet time before an axle is passive again

    def to_dict(self) -> dict:
        """Plain dict (JSON)."""
        return {k: float(v) for k, v in asdict(self).items()}


class GatedPolicy(Controller):
    """``inner``'s levels on active axles, +3 on passive ones."""

    def __init__(self, inner: Controller, params: GateParams | None = None, name: str | None = None):
        self.inner, self.params = inner, params or GateParams()
        self.name = name or f"{getattr(inner, 'name', 'policy')}_gated"
        self.privileged = bool(getattr(inner, "privileged", False))

    def reset(self, n: int, n_axles: int, seed: int | None = None) -> None:
        """Start ``n`` runs: every axle passive."""
        super().reset(n, n_axles, seed)
        self.inner.reset(n, n_axles, seed)
        p = self.params
        self.gate = SlideActivation(p.c_on, p.q_on, p.a_on, p.t_release)
        self.gate.reset(n, n_axles)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the runs in ``mask``."""
        self.inner.reset_some(mask)
        self.gate.reset_some(mask)

    def act(self, obs: EcuObs) -> np.ndarray:
        """The inner levels where the gate is open."""
        lv = np.asarray(self.inner.act(obs), dtype=np.int64)
        on, _ = self.gate.update(obs.sigma_kmh, obs.acc, obs.v_ref / KMH, obs.t)
        return np.where(on, lv, 3).astype(np.int64)


SPACE = [
    ("c_on", 0.5, 10.0, True),
    ("q_on", 0.005, 0.15, True),
    ("a_on", -8.0, -1.6, False),
    ("t_release", 0.2, 8.0, True),
]


def _decode(z: np.ndarray) -> dict:
    from baselines.tune import _from_unit

    z = np.atleast_2d(z)
    return {v: _from_unit(z[:, j], lo, hi, lg) for j, (v, lo, hi, lg) in enumerate(SPACE)}


def _encode(p: GateParams) -> np.ndarray:
    from baselines.tune import _to_unit

    return np.array([_to_unit(min(max(getattr(p, v), lo), hi), lo, hi, lg) for v, lo, hi, lg in SPACE])


def tune_gate(policy_path: str | Path, generations: int = 6, seed: int = 1, log=print) -> dict:
    """CMA-ES over the gate's constants with the policy at ``policy_path`` inside; the best seen and its scores."""
    import cma

    from baselines import score as sc
    from baselines.tune import HOLDOUT_SEED, TUNE_SEED, tuning_set
    from envs.model.ecu import NoWsp
    from envs.model.plant import Plant

    runs, cfgs = tuning_set(TUNE_SEED)
    h_runs, h_cfgs = tuning_set(HOLDOUT_SEED)
    ref = sc.rollout(Plant.build(runs, cfgs), NoWsp())
    inner = load_policy(policy_path)  # loaded once: every rollout resets it
    pop = 8
    plant = Plant.build(runs * pop, cfgs * pop)

    def scores(vals: dict) -> list[dict]:
        m = len(vals["c_on"])
        full = {k: np.repeat(np.concatenate([v, np.repeat(v[-1:], pop - m)]), len(runs)) for k, v in vals.items()}
        ctrl = GatedPolicy(inner, GateParams(**full))
        return sc.block_scores(sc.rollout(plant, ctrl), ref, pop)[:m]

    x0 = _encode(GateParams())
    es = cma.CMAEvolutionStrategy(x0, 0.25, {"bounds": [0.0, 1.0], "popsize": pop, "seed": seed, "verbose": -9})
    t0 = time.time()
    init = scores(_decode(x0))[0]
    best = (init["score"], x0, init)
    log(f"[gate] initial {init['score']:.4f}")
    for g in range(generations):
        xs = es.ask()
        res = scores(_decode(np.array(xs)))
        es.tell(xs, [r["score"] for r in res])
        j = int(np.argmin([r["score"] for r in res]))
        if res[j]["score"] < best[0]:
            best = (res[j]["score"], np.array(xs[j]), res[j])
        log(f"[gate] gen {g + 1}/{generations}: best {best[0]:.4f} ({time.time() - t0:.0f} s)")
    params = GateParams(**{k: float(f"{float(v[0]):.6g}") for k, v in _decode(best[1]).items()})
    h_ref = sc.rollout(Plant.build(h_runs, h_cfgs), NoWsp())
    hold = sc.score(sc.rollout(Plant.build(h_runs, h_cfgs), GatedPolicy(inner, params)), h_ref)
    return {
        "params": params.to_dict(),
        "tuning_score": best[2],
        "initial_score": init,
        "holdout_score": hold,
        "generations": generations,
        "popsize": pop,
        "cma_seed": seed,
        "wall_s": round(time.time() - t0, 1),
    }


def load_gate(folder: str | Path) -> GateParams | None:
    """The gate constants recorded in ``folder/gate.json`` (``None`` when there is none)."""
    path = Path(folder) / GATE_FILE
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
        vals = {k: float(rec["params"][k]) for k in GateParams.__dataclass_fields__}
        if not all(np.isfinite(list(vals.values()))):
            raise ValueError("a constant is not finite")
        return GateParams(**vals)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: expected {{'params': {{c_on, q_on, a_on, t_release}}}} ({e})") from None


def load_controller(path: str | Path, torch_threads: int | None = 1, trust_pickle: bool = False):
    """What ``evaluate.py --policy`` runs: :func:`load_policy`, inside its activation gate where the folder has one.

    A policy folder with ``gate.json`` (:mod:`agents.gated`) is the network
    inside the WSP activation logic; the exports (:mod:`agents.export`) hold
    both, the gate's state included.
    """
    pol = load_policy(path, torch_threads, trust_pickle)
    gate = load_gate(model_path(path).parent)
    return pol if gate is None else GatedPolicy(pol, gate, name=pol.name)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line (see the module docstring)."""
    ap = argparse.ArgumentParser(prog="python -m agents.gated", description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", help="a policy or run folder (model.zip, env.json, vecnormalize.json)")
    ap.add_argument("--generations", type=int, default=6)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    try:
        zp = model_path(a.policy)
        rec = tune_gate(zp, a.generations, a.seed)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    (zp.parent / GATE_FILE).write_text(json.dumps(rec, indent=1) + "\n")
    print(json.dumps(rec["params"]), rec["tuning_score"]["score"], rec["holdout_score"]["score"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
