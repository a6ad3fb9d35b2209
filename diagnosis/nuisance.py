"""The unknown adhesion of a run (``condition: null``): its contamination level and profile.

A run whose sidecar names a condition uses that condition (suite.md §1).  A
run of unknown adhesion gets a profile of two parameters: ``mu_min`` at brake
onset (``mu_a``) and at the end of the braking distance (``mu_b``), linear in
between in :data:`N_PIECES` constant pieces (``Contamination.segments``),
both within :data:`MU_BOUNDS` (soap to dry rail).  ``mu_max`` (clean rail)
matters only with ``adhesion_recovery`` on; the candidate of that effect
fits it (:mod:`diagnosis.candidates`), else it is ``max(mu_a, mu_b)``.

:func:`fit` estimates the profile of many runs at once on the
multiple-shooting loss: a coarse scan of the level, then a 3x3 pattern
search in ``log mu`` whose step halves whenever the centre is best; every
step is one batched simulation of all runs and all trial points.
:func:`profile_losses` re-optimises the level along one direction (a
common scale of ``mu_a, mu_b``) for a model variant: three points and a
parabola, so that a candidate effect is never scored with an adhesion
guessed for another model.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from envs.rail import Contamination, condition

from .engine import Job, Model, RunData, shoot
from .evidence import shoot_loss

MU_BOUNDS = (0.02, 0.40)  # [-] soap (suite.md very_low is 0.03) to dry rail
N_PIECES = 8  # constant pieces of the linear profile
LEVELS = (0.03, 0.05, 0.08, 0.12, 0.18, 0.28)  # coarse scan of the level
PROFILE_SCALES = (0.92, 1.0, 1.08)  # per-variant re-optimisation of the level


def known(d: RunData) -> bool:
    """True when the run's sidecar names its adhesion condition."""
    return d.run.meta.condition is not None


def contamination(d: RunData, phi, mu_max: float | None = None) -> Contamination:
    """The contamination of run ``d`` with nuisance ``phi = (mu_a, mu_b)`` (ignored for a known condition)."""
    if known(d):
        return condition(d.run.meta.condition)
    a, b = (float(np.clip(x, *MU_BOUNDS)) for x in phi)
    L = max(10.0, 1.1 * float(d.run.x_m[-1] if d.run.x_m is not None else np.trapezoid(d.v, d.t)))
    edges = np.linspace(0.0, L, N_PIECES + 1)
    mus = a + (b - a) * (np.arange(N_PIECES) + 0.5) / N_PIECES
    segs = tuple((float(edges[i]), float(edges[i + 1]), float(mus[i])) for i in range(N_PIECES))
    mm = max(a, b) if mu_max is None else max(float(mu_max), a, b)
    return Contamination(mu_min=b, mu_max=mm, segments=segs)


def _losses(datas: Sequence[RunData], models: Sequence[Model], phis: Sequence, mu_max=None, horizon: int = 10):
    jobs = [Job(d, m.config(d.run), contamination(d, p, mu_max)) for d, m, p in zip(datas, models, phis)]
    preds = shoot(jobs, horizon=horizon)
    return np.array([shoot_loss(d, pr) for d, pr in zip(datas, preds)])


def fit(datas: Sequence[RunData], model: Model, mu_max: float | None = None, iters: int = 4,
        horizon: int = 10, init: np.ndarray | None = None, step0: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Nuisance ``(mu_a, mu_b)`` per run for ``model`` and the loss there; known conditions are left as they are.

    Without ``init`` the level is first scanned over :data:`LEVELS`; with it the pattern search
    starts there with step ``step0`` (in ``log mu``).
    """
    n = len(datas)
    phi = np.full((n, 2), 0.08) if init is None else np.array(init, float).copy()
    loss = np.full(n, np.inf)
    idx = [i for i in range(n) if not known(datas[i])]
    if idx:
        if init is None:  # coarse scan of the level
            sub = [(i, lv) for i in idx for lv in LEVELS]
            trial = [(lv, lv) for _, lv in sub]
        else:
            sub = [(i, None) for i in idx]
            trial = [phi[i] for i in idx]
        L = _losses([datas[i] for i, _ in sub], [model] * len(sub), trial, mu_max, horizon)
        for (i, _), th, val in zip(sub, trial, L):
            if val < loss[i]:
                loss[i], phi[i] = val, th
        step = np.full(n, step0)  # in log mu
        offs = [(da, db) for da in (-1, 0, 1) for db in (-1, 0, 1) if (da, db) != (0, 0)]
        for _ in range(iters):
            sub = [(i, o) for i in idx for o in offs]
            trial = [np.clip(np.exp(np.log(phi[i]) + step[i] * np.array(o)), *MU_BOUNDS) for i, o in sub]
            L = _losses([datas[i] for i, _ in sub], [model] * len(sub), trial, mu_max, horizon)
            best = {i: (loss[i], None) for i in idx}
            for (i, _), th, val in zip(sub, trial, L):
                if val < best[i][0]:
                    best[i] = (val, th)
            for i in idx:
                if best[i][1] is None:
                    step[i] *= 0.5
                else:
                    loss[i], phi[i] = best[i]
    rest = [i for i in range(n) if known(datas[i])]
    if rest:
        L = _losses([datas[i] for i in rest], [model] * len(rest), [phi[i] for i in rest], mu_max, horizon)
        loss[rest] = L
    return phi, loss


def profile_losses(datas: Sequence[RunData], models: Sequence[Model], phis: np.ndarray,
                   mu_max: Sequence[float | None] | None = None, horizon: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Shooting loss of each (run, model) pair with its level re-optimised; returns (losses, new phis).

    ``datas[k]`` is simulated with ``models[k]`` from nuisance ``phis[k]``; for a run of unknown
    adhesion the level is scaled by :data:`PROFILE_SCALES` and the parabola through the three
    losses gives the minimum (clipped to the scanned interval).
    """
    n = len(datas)
    mm = list(mu_max) if mu_max is not None else [None] * n
    jobs, owner, scale = [], [], []
    for k, d in enumerate(datas):
        scs = PROFILE_SCALES if not known(d) else (1.0,)
        for s in scs:
            jobs.append(Job(d, models[k].config(d.run), contamination(d, np.asarray(phis[k]) * s, mm[k])))
            owner.append(k)
            scale.append(s)
    preds = shoot(jobs, horizon=horizon)
    vals = np.array([shoot_loss(j.data, p) for j, p in zip(jobs, preds)])
    owner, scale = np.array(owner), np.array(scale)
    out = np.zeros(n)
    new = np.array(phis, float).copy()
    for k in range(n):
        m = owner == k
        s, v = scale[m], vals[m]
        if len(s) == 1:
            out[k] = v[0]
            continue
        x = np.log(s)
        c2, c1, c0 = np.polyfit(x, v, 2)
        best = int(np.argmin(v))
        if c2 > 0:
            xv = float(np.clip(-c1 / (2 * c2), x.min(), x.max()))
            val = float(c0 + c1 * xv + c2 * xv * xv)
            out[k] = max(min(val, v[best]), 0.0) if val < v[best] else v[best]
            new[k] = np.clip(np.asarray(phis[k]) * np.exp(xv), *MU_BOUNDS)
        else:
            out[k] = v[best]
            new[k] = np.clip(np.asarray(phis[k]) * s[best], *MU_BOUNDS)
    return out, new
