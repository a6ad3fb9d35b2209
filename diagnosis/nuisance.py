"""The unknown adhesion of a run (``condition: null``): its contamination level and profile, clean rail and recovery.

A run whose sidecar names a condition uses that condition (suite.md §1).  A
run of unknown adhesion gets a nuisance vector ``phi`` of :data:`NPHI`
entries:

- ``mu_a``, ``mu_b``: ``mu_min`` at brake onset and at the end of the braking
  distance, linear in between in :data:`N_PIECES` constant pieces
  (``Contamination.segments``), both within :data:`MU_BOUNDS` (soap to dry
  rail): the level and the shape of the contamination;
- ``mu_max``: the clean-rail friction the rail recovers to
  (:data:`MU_MAX_BOUNDS`), and ``t_rest_factor``: the run's restoration time
  constant relative to the model's (:data:`T_REST_BOUNDS`; the suite's
  repetitions draw it within +-20 %).  Both only act through
  ``adhesion_recovery``: they are estimated per run when that effect is part
  of the model (the base model or a candidate that does not fit them itself);
  otherwise ``mu_max`` is the candidate's (``adhesion_recovery`` fits it,
  shared by the campaign, :mod:`diagnosis.candidates`) or ``max(mu_a, mu_b)``,
  and the factor is 1.

Without the clean rail and the restoration time in the nuisance, a model with
recovery can only reach a recording's slides with a rail that never cleans:
the fit then moves ``mu_min`` far from the truth (0.18 falling to 0.07 on a
rail uniformly at 0.08) and leaves a gap many times the noise.

:func:`fit` estimates the nuisance of many runs at once on the
multiple-shooting loss: a coarse scan of the level (and of ``mu_max`` where it
is estimated), then a pattern search in ``log`` of the entries (the 3x3
neighbours in ``mu_a, mu_b`` and one step either way in ``mu_max`` and the
factor) whose step halves whenever the centre is best; every step is one
batched simulation of all runs and all trial points.  :func:`profile_losses`
re-optimises the level along one direction (a common scale of ``mu_a, mu_b``)
for a model variant: three points and a parabola, so that a candidate effect
is never scored with an adhesion guessed for another model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from envs.model.params import ModelConfig
from envs.model.rail import Contamination, condition

from .engine import Job, Model, RunData, shoot
from .evidence import shoot_loss

MU_BOUNDS = (0.02, 0.40)  # [-] soap (suite.md very_low is 0.03) to dry rail
MU_MAX_BOUNDS = (0.10, 0.40)  # [-] clean-rail friction of a wet day (suite.md: 0.15-0.30)
T_REST_BOUNDS = (0.5, 2.0)  # [-] a run's restoration time constant relative to the model's
N_PIECES = 8  # constant pieces of the linear profile
LEVELS = (0.03, 0.05, 0.08, 0.12, 0.18, 0.28)  # coarse scan of the level
#: the level's scan where the clean rail is estimated too (12 % apart: with recovery on, the loss of a
#: wet run is a narrow valley in the level, about +-10 % wide)
LEVELS_FINE = tuple(float(x) for x in np.exp(np.arange(np.log(0.025), np.log(0.36), np.log(1.12))))
MU_MAX_SCAN = (0.15, 0.20, 0.27)  # the clean rail's scan (where it is estimated)
PROFILE_SCALES = (0.92, 1.0, 1.08)  # per-variant re-optimisation of the level
NPHI = 4  # entries of a nuisance vector: mu_a, mu_b, mu_max (nan: not estimated), t_rest_factor
NAMES = ("mu_a", "mu_b", "mu_max", "t_rest_factor")


def known(d: RunData) -> bool:
    """True when the run's sidecar names its adhesion condition."""
    return d.run.meta.condition is not None


def default_phi(n: int, mu: float = 0.08) -> np.ndarray:
    """``(n, NPHI)`` starting nuisance: level ``mu`` flat, ``mu_max`` not estimated, factor 1."""
    phi = np.empty((n, NPHI))
    phi[:, :2], phi[:, 2], phi[:, 3] = mu, np.nan, 1.0
    return phi


def as_phi(phi) -> np.ndarray:
    """A nuisance vector of :data:`NPHI` entries from one of 2 (``mu_a, mu_b``) or more."""
    p = np.asarray(phi, float).ravel()
    if p.size >= NPHI:
        return p[:NPHI].copy()
    out = default_phi(1)[0]
    out[: p.size] = p
    return out


def estimates_recovery(model: Model, mu_max: float | None = None) -> bool:
    """True when the nuisance of ``model`` includes ``mu_max`` and the restoration factor: recovery is
    on and no candidate gives the clean rail itself."""
    return "adhesion_recovery" in model.effects and mu_max is None


def contamination(d: RunData, phi, mu_max: float | None = None) -> Contamination:
    """The contamination of run ``d`` with nuisance ``phi`` (ignored for a known condition).

    The clean rail is ``mu_max`` when given (a candidate's), else ``phi``'s own when it has one,
    else ``max(mu_a, mu_b)``; never below the contaminated level.
    """
    if known(d):
        return condition(d.run.meta.condition)
    p = as_phi(phi)
    a, b = (float(np.clip(x, *MU_BOUNDS)) for x in p[:2])
    L = max(10.0, 1.1 * float(d.run.x_m[-1] if d.run.x_m is not None else np.trapezoid(d.v, d.t)))
    edges = np.linspace(0.0, L, N_PIECES + 1)
    mus = a + (b - a) * (np.arange(N_PIECES) + 0.5) / N_PIECES
    segs = tuple((float(edges[i]), float(edges[i + 1]), float(mus[i])) for i in range(N_PIECES))
    if mu_max is None and np.isfinite(p[2]):
        mu_max = float(np.clip(p[2], *MU_MAX_BOUNDS))
    mm = max(a, b) if mu_max is None else max(float(mu_max), a, b)
    return Contamination(mu_min=b, mu_max=mm, segments=segs)


def config(d: RunData, model: Model, phi, dt: float | None = None) -> ModelConfig:
    """The model configuration of run ``d`` under ``model``: its restoration time scaled by the
    nuisance's factor (a run of unknown condition with recovery on)."""
    cfg = model.config(d.run, dt=dt)
    if known(d) or "adhesion_recovery" not in cfg.effects:
        return cfg
    f = float(np.clip(as_phi(phi)[3], *T_REST_BOUNDS))
    if f == 1.0:
        return cfg
    return replace(cfg, recovery=replace(cfg.recovery, t_rest=cfg.recovery.t_rest * f))


def job(d: RunData, model: Model, phi, mu_max: float | None = None, dt: float | None = None) -> Job:
    """The simulation of run ``d`` under ``model`` with nuisance ``phi`` (and a candidate's ``mu_max``)."""
    return Job(d, config(d, model, phi, dt), contamination(d, phi, mu_max))


def losses(datas: Sequence[RunData], models: Sequence[Model], phis: Sequence, mu_max=None, horizon: int = 10):
    """The shooting loss of each run ``datas[k]`` under ``models[k]`` with nuisance ``phis[k]`` (one batch)."""
    jobs = [job(d, m, p, mu_max) for d, m, p in zip(datas, models, phis)]
    preds = shoot(jobs, horizon=horizon)
    return np.array([shoot_loss(d, pr) for d, pr in zip(datas, preds)])


_LO = np.log([MU_BOUNDS[0], MU_BOUNDS[0], MU_MAX_BOUNDS[0], T_REST_BOUNDS[0]])
_HI = np.log([MU_BOUNDS[1], MU_BOUNDS[1], MU_MAX_BOUNDS[1], T_REST_BOUNDS[1]])


def _moves(full: bool) -> list[np.ndarray]:
    """Pattern-search offsets (in units of the step, log space): the 3x3 neighbours in ``mu_a, mu_b``,
    and with ``full`` the 3x3 neighbours in ``mu_max`` and the restoration factor (the two trade
    along a diagonal valley: a cleaner rail that recovers more slowly)."""
    out = [np.array([da, db, 0.0, 0.0]) for da in (-1, 0, 1) for db in (-1, 0, 1) if (da, db) != (0, 0)]
    if full:
        out += [np.array([0.0, 0.0, dm, dt]) for dm in (-1, 0, 1) for dt in (-1, 0, 1) if (dm, dt) != (0, 0)]
    return out


def _step(phi: np.ndarray, move: np.ndarray, step: float) -> np.ndarray:
    x = np.log(np.where(np.isfinite(phi), phi, 1.0)) + step * move
    out = np.exp(np.clip(x, _LO, _HI))
    out[2] = phi[2] if not np.isfinite(phi[2]) else out[2]
    return out


def fit(
    datas: Sequence[RunData],
    model: Model,
    mu_max: float | None = None,
    iters: int | None = None,
    horizon: int = 10,
    init: np.ndarray | None = None,
    step0: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Nuisance ``(n, NPHI)`` per run for ``model`` and the loss there; known conditions are left as they are.

    Without ``init`` the level is first scanned over :data:`LEVELS` or, where the clean rail is
    estimated too, over :data:`LEVELS_FINE` x :data:`MU_MAX_SCAN`; then ``iters`` steps of the
    pattern search (default 4, or 8 with the clean rail) from step ``step0`` (in ``log``; default
    0.25, or 0.12 after the finer scan).  With ``init`` the search starts there.  ``mu_max``: a
    candidate's clean rail, which then is not estimated.
    """
    n = len(datas)
    full = estimates_recovery(model, mu_max)
    if iters is None:
        iters = 8 if full and init is None else 4
    if step0 is None:
        step0 = 0.12 if full else 0.25
    if init is None:
        phi = default_phi(n)
    else:
        phi = np.array([as_phi(p) for p in init])
    if full:
        phi[:, 2] = np.where(np.isfinite(phi[:, 2]), phi[:, 2], 0.20)
    else:
        phi[:, 2], phi[:, 3] = np.nan, 1.0
    loss = np.full(n, np.inf)
    idx = [i for i in range(n) if not known(datas[i])]
    if idx:
        if init is None:  # coarse scan of the level (and the clean rail)
            grid = [
                (lv, lv, max(mm, lv) if full else np.nan, 1.0)
                for lv in (LEVELS_FINE if full else LEVELS)
                for mm in (MU_MAX_SCAN if full else (np.nan,))
            ]
            grid = list(dict.fromkeys(grid))  # a clean rail below the level is the level: once
            sub = [(i, np.array(g)) for i in idx for g in grid]
        else:
            sub = [(i, phi[i].copy()) for i in idx]
        L = losses([datas[i] for i, _ in sub], [model] * len(sub), [th for _, th in sub], mu_max, horizon)
        for (i, th), val in zip(sub, L):
            if val < loss[i]:
                loss[i], phi[i] = val, th
        step = np.full(n, step0)  # in log
        moves = _moves(full)
        for _ in range(iters):
            sub = [(i, _step(phi[i], o, step[i])) for i in idx for o in moves]
            L = losses([datas[i] for i, _ in sub], [model] * len(sub), [th for _, th in sub], mu_max, horizon)
            best = {i: (loss[i], None) for i in idx}
            for (i, th), val in zip(sub, L):
                if val < best[i][0]:
                    best[i] = (val, th)
            for i in idx:
                if best[i][1] is None:
                    step[i] *= 0.5
                else:
                    loss[i], phi[i] = best[i]
    rest = [i for i in range(n) if known(datas[i])]
    if rest:
        L = losses([datas[i] for i in rest], [model] * len(rest), [phi[i] for i in rest], mu_max, horizon)
        loss[rest] = L
    return phi, loss


def profile_losses(
    datas: Sequence[RunData],
    models: Sequence[Model],
    phis: np.ndarray,
    mu_max: Sequence[float | None] | None = None,
    horizon: int = 10,
) -> tuple[np.ndarray, np.ndarray]:
    """Shooting loss of each (run, model) pair with its level re-optimised; returns (losses, new phis).

    ``datas[k]`` is simulated with ``models[k]`` from nuisance ``phis[k]``; for a run of unknown
    adhesion the level (``mu_a, mu_b``; the clean rail and the restoration factor stay) is scaled by
    :data:`PROFILE_SCALES` and the parabola through the three losses gives the minimum (clipped to
    the scanned interval).
    """
    n = len(datas)
    mm = list(mu_max) if mu_max is not None else [None] * n
    phis = np.array([as_phi(p) for p in phis])
    jobs, owner, scale = [], [], []
    for k, d in enumerate(datas):
        scs = PROFILE_SCALES if not known(d) else (1.0,)
        for s in scs:
            jobs.append(job(d, models[k], scaled(phis[k], s), mm[k]))
            owner.append(k)
            scale.append(s)
    preds = shoot(jobs, horizon=horizon)
    vals = np.array([shoot_loss(j.data, p) for j, p in zip(jobs, preds)])
    owner, scale = np.array(owner), np.array(scale)
    out = np.zeros(n)
    new = phis.copy()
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
            new[k] = scaled(phis[k], float(np.exp(xv)))
        else:
            out[k] = v[best]
            new[k] = scaled(phis[k], float(s[best]))
    return out, new


def scaled(phi: np.ndarray, s: float) -> np.ndarray:
    """``phi`` with its level ``mu_a, mu_b`` scaled by ``s`` (within :data:`MU_BOUNDS`)."""
    out = phi.copy()
    out[:2] = np.clip(phi[:2] * s, *MU_BOUNDS)
    return out
