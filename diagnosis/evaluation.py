"""A model's evidence on a campaign's runs: the model of a set of fitted candidates, its whole runs.

What the candidate search, the floor and the base model share (:mod:`diagnosis.core`,
:mod:`diagnosis.search`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from . import nuisance
from .candidates import Candidate
from .engine import Model, RunData, replay_closed, replay_open
from .evidence import en_summary, en_terms


def recorded_controller(d: RunData) -> str | None:
    """The recorded controller as a registry key: its name, with its constants where the sidecar gives them."""
    from baselines.registry import CONTROLLERS, canonical, controller_key

    name = d.run.meta.extra.get("controller")
    if not (isinstance(name, str) and canonical(name) in CONTROLLERS):
        return None
    params = d.run.meta.extra.get("controller_params")
    return controller_key(canonical(name), params if isinstance(params, dict) else None)


def scaled_contamination(cont, f: float):
    """A contamination with its contaminated level scaled by ``f`` (conditioning probe)."""
    segs = tuple((a, b, min(1.0, mu * f)) for a, b, mu in cont.segments)
    return replace(cont, mu_min=min(1.0, cont.mu_min * f), segments=segs)


@dataclass
class Evaluation:
    """A model's evidence on every run."""

    S: np.ndarray  # shooting loss per run
    phi: np.ndarray  # nuisance per run
    en_open: list  # EN summary per run (open-loop replay)
    en_closed: list  # EN summary per run or None (closed loop)
    sims_open: list = field(default_factory=list)
    sims_closed: list = field(default_factory=list)

    def G(self, w_open: np.ndarray, w_closed: np.ndarray) -> np.ndarray:
        """The per-run gap ``S + w_open O + w_closed C``."""
        lo = np.array([en_terms(s) for s in self.en_open])
        lc = np.array([en_terms(s) if s is not None else 0.0 for s in self.en_closed])
        return self.S + w_open * lo + w_closed * lc


def whole_runs(datas, models, phis, mumax, ctrls, keep=False):
    """EN summaries of whole-run open-loop and closed-loop runs of each (run, model)."""
    jobs = [nuisance.job(d, m, p, mm) for d, m, p, mm in zip(datas, models, phis, mumax)]
    so = replay_open(jobs)
    en_o = [en_summary(d.run, s) for d, s in zip(datas, so)]
    en_c, sc = [None] * len(jobs), [None] * len(jobs)
    for name in sorted({c for c in ctrls if c}):
        idx = [i for i, c in enumerate(ctrls) if c == name]
        for i, s in zip(idx, replay_closed([jobs[i] for i in idx], name)):
            en_c[i], sc[i] = en_summary(datas[i].run, s), s
    return en_o, en_c, (so if keep else []), (sc if keep else [])


def mu_max_of(cand_list, theta_list, n):
    """The clean-rail friction the candidates set (adhesion recovery only; else None), for ``n`` runs."""
    mm = None
    for c, th in zip(cand_list, theta_list):
        v = c.mu_max(th)
        if v is not None:
            mm = v
    return [mm] * n


def model_of(base: frozenset, cands: Sequence[Candidate], thetas, m_vehicle: float) -> Model:
    """The base model plus the candidates at ``thetas``."""
    params = {}
    for c, th in zip(cands, thetas):
        params.update(c.params(th, m_vehicle))
    return Model(frozenset(base) | {c.effect for c in cands}, params)
