"""The diagnosis of a campaign against a base model (docs/diagnosis.md): where, which effect, how far it shrinks.

Steps (docs/diagnosis.md gives the reasons):

1. *Nuisance first*: the unknown adhesion of every ``condition: null`` run is
   estimated for the base model (:func:`diagnosis.nuisance.fit`: ``mu_min``'s
   level and slope and, with recovery in the model, the clean rail ``mu_max``
   and the restoration factor), then each run's *predictability* is measured
   (the base model's own shooting predictions with the step halved, the rail's
   noise, the level +-3 % and the restoration time perturbed): the residuals'
   tolerances widen where the model cannot predict (slides), and the nuisance
   is re-fitted once on the weighted residuals.
2. *Evidence of the base model*: multiple-shooting residuals (horizon
   ``Options.horizon`` ECU cycles) by signal and the per-axle pattern,
   whole-run open-loop replays of the recorded cmd and closed-loop runs with
   the recorded controller (sidecar key ``controller``, a registry name; none
   where the sidecars do not name the WSP: the recorded ``cmd`` only),
   each run's conditioning (how far the whole run's EN metrics move under
   ``dt/2``, adhesion +-1 % and the rail's own adhesion noise), the EN 15595
   metrics and the ``where`` cells.  The per-run gap is
   ``G = S + w_open O + w_closed C`` (shooting loss plus the
   conditioning-weighted whole-run EN losses).
3. *Noise floor*: the base model's own ``G`` on synthetic replicates of each
   run (the fitted base model on another integration step, with the suite's
   adhesion noise, 5 % / 10 m, the restoration time within +-20 % where the
   nuisance has it, and the measurement noise estimated from the recording),
   each scored as the recording is (its nuisance re-estimated, warm start).
   The gap of a run is ``G - floor``.
4. *Candidates*: each effect not in the base is fitted jointly with the
   nuisance (a data-independent design in its parameter box, the nuisance
   re-fitted at the best point, the design again) and scored by grouped
   k-fold cross-validation over runs, the folds stratified by test (the
   parameters chosen on the training runs: the best design point, refined
   with ``scipy.optimize.minimize`` on an RBF surrogate; the adhesion of a
   held-out run is re-estimated on that run alone, as it must be on any new
   run).  The held-out gap closed is ``1 - sum(G_c - floor) / sum(G_base -
   floor)``, with a bootstrap 90 % interval over runs (resampled within the
   kinds of run: stated condition or unknown); when no single effect closes
   half of it, the two best are fitted as a pair.
5. *Verdict*: ``no_significant_gap`` when the base model's gap is within the
   noise (the bootstrap interval of ``sum(G_base - floor) / sum(floor)``
   reaches below :data:`Options.gap_rel_min`) and no candidate's held-out gain
   ``sum(G_base - G_c) / sum(floor)`` has its interval above it either;
   ``identified`` when the best effect (or pair) closes at least
   ``Options.identify_min`` of the held-out gap with an interval above zero,
   and leaves no evidence group open (shooting vehicle speed, axle speeds,
   pressures, per-axle pattern, whole-run metrics): every group that holds at
   least ``Options.group_share`` of the gap, or whose own gap is significant
   (the same interval test on that group alone), must be closed at least
   ``Options.group_closed_min``; else ``unexplained`` when the base gap's
   interval lies above ``Options.unexplained_min`` (the gap above the floor
   larger than the floor itself), and ``no_significant_gap`` when it reaches
   that far down (a gap at its floor, :meth:`Diagnosis.base_significant`).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from envs.model.effects import EFFECTS
from envs.model.rail import condition

from . import nuisance
from .candidates import LIBRARY, Candidate, design, estimate
from .engine import Job, Model, RunData, replay_closed, replay_open, shoot
from .evidence import (
    axle_bias,
    cell_contributions,
    conditioning_weight,
    en_summary,
    en_terms,
    noise_levels,
    predictability,
    shoot_parts,
)
from .nuisance import contamination, known
from .statistics import boot_ratio
from .statistics import folds as fold_of


@dataclass
class Options:
    """Knobs of the diagnosis (defaults as documented in docs/diagnosis.md)."""

    horizon: int = 10  # [ECU cycles] multiple-shooting horizon (1 s)
    folds: int = 4  # grouped k-fold over runs (leave-one-out when there are fewer runs)
    n_boot: int = 2000  # bootstrap resamples over runs
    replicates: int = 2  # noise-floor replicates per run
    seed: int = 0
    design_n: tuple = (1, 5, 8, 10)  # design points by number of fitted parameters (0, 1, 2, 3)
    identify_min: float = 0.5  # an effect "closes most of the gap"
    gap_rel_min: float = 0.15  # the base gap is within the noise when its interval reaches below this
    unexplained_min: float = 1.0  # a gap no candidate explains is `unexplained` only when its interval is above this
    pairs: bool = True
    stratify: bool = True  # bootstrap within the kinds of run (stated condition or unknown)
    refine_rounds: int = 2  # surrogate rounds of the fit after the design (docs/diagnosis.md)
    group_share: float = 0.2  # an evidence group holding this share of the gap ...
    group_closed_min: float = 0.25  # ... must be closed at least this far by an identified effect
    predictability: bool = True  # residual tolerances widened where the model cannot predict (docs/diagnosis.md)
    perturb_replicates: bool = True  # the floor's replicates: another step, t_rest +-20 %, the nuisance re-fitted
    log: object = None  # callable(str) for progress


MERGE_TOL = 0.005  # [unit box] points of a fit closer than this (max norm) are one point

GROUP_NAMES = {"v": "vehicle-speed", "w": "axle-speed", "p": "pressure", "a": "axle-pattern", "whole": "whole-run"}


def _log(opt: Options, msg: str) -> None:
    if opt.log:
        opt.log(msg)


def _controller(d: RunData) -> str | None:
    """The recorded controller as a registry key: its name, with its constants where the sidecar gives them."""
    from baselines.registry import CONTROLLERS, canonical, controller_key

    name = d.run.meta.extra.get("controller")
    if not (isinstance(name, str) and canonical(name) in CONTROLLERS):
        return None
    params = d.run.meta.extra.get("controller_params")
    return controller_key(canonical(name), params if isinstance(params, dict) else None)


def _scaled(cont, f: float):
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


def _whole(datas, models, phis, mumax, ctrls, keep=False):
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


def _mumax(cand_list, theta_list, n):
    mm = None
    for c, th in zip(cand_list, theta_list):
        v = c.mu_max(th)
        if v is not None:
            mm = v
    return [mm] * n


def _model(base: frozenset, cands: Sequence[Candidate], thetas, m_vehicle: float) -> Model:
    params = {}
    for c, th in zip(cands, thetas):
        params.update(c.params(th, m_vehicle))
    return Model(frozenset(base) | {c.effect for c in cands}, params)


class Diagnosis:
    """A diagnosis of ``runs`` (all of one preset) against ``base_effects`` (see the module doc)."""

    def __init__(self, runs, base_effects=(), candidates=None, options: Options | None = None):
        self.opt = options or Options()
        self.runs = list(runs)
        self.base = frozenset(base_effects)
        cands = [e for e in EFFECTS if e not in self.base] if candidates is None else list(candidates)
        for e in cands:
            if e in self.base:
                raise ValueError(f"candidate {e!r} is already in the base model")
        self.cands = [LIBRARY[e] for e in cands]
        self.datas = [RunData(r) for r in self.runs]
        self.n = len(self.datas)
        self.ctrls = [_controller(d) for d in self.datas]
        self.m_vehicle = self.runs[0].meta.vehicle_params().m
        self.timing = {}
        # the test of each run (folds) and its kind, the stated condition or unknown (bootstrap strata)
        conds = [r.meta.condition or "" for r in self.runs]
        self.test_keys = [(c == "", c, float(r.meta.v0_kmh), r.meta.brake_mode) for c, r in zip(conds, self.runs)]
        kinds = sorted(set(conds))
        self.strata = np.array([kinds.index(c) for c in conds]) if self.opt.stratify else None

    def _boot(self, num, den, seed: int) -> tuple[float, list]:
        """:func:`_boot_ratio` over the campaign's runs, stratified by kind of run (``Options.stratify``)."""
        return boot_ratio(np.asarray(num, float), np.asarray(den, float), self.opt.n_boot, seed, self.strata)

    # ------------------------------------------------------------------ base
    def _base(self):
        opt, D = self.opt, self.datas
        base = Model(self.base, {})
        t0 = time.perf_counter()
        self.phi_base, self.S_base = nuisance.fit(D, base, horizon=opt.horizon)
        _log(opt, f"nuisance of the base model: {time.perf_counter() - t0:.1f} s")
        if opt.predictability:
            self._predictability(base)
            # the nuisance again on the weighted evidence (warm start, small steps)
            self.phi_base, self.S_base = nuisance.fit(
                D, base, init=self.phi_base, iters=2, step0=0.06, horizon=opt.horizon
            )
        mm = [None] * self.n
        en_o, en_c, so, sc = _whole(D, [base] * self.n, self.phi_base, mm, self.ctrls, keep=True)
        self.base_eval = Evaluation(self.S_base, self.phi_base, en_o, en_c, so, sc)
        # conditioning: how far a whole run moves when nothing physical changes -- dt halved, the adhesion
        # scaled by 1.01 and 0.99, and the rail's own adhesion noise (the floor's replicates)
        jobs, owner = [], []
        for i, d in enumerate(D):
            cont = contamination(d, self.phi_base[i])
            cfg0 = nuisance.config(d, base, self.phi_base[i])
            for cfg, c in (
                (nuisance.config(d, base, self.phi_base[i], dt=5e-4), cont),
                (cfg0, _scaled(cont, 1.01)),
                (cfg0, _scaled(cont, 0.99)),
            ):
                jobs.append(Job(d, cfg, c))
                owner.append(i)
        self._replicate_sims()
        probes_o = list(zip(owner, replay_open(jobs)))
        probes_o += list(zip(self._rep_owner, replay_open(self._rep_jobs)))
        probes_c = []
        for name in sorted({c for c in self.ctrls if c}):
            sel = [k for k, j in enumerate(owner) if self.ctrls[j] == name]
            probes_c += [(owner[k], s) for k, s in zip(sel, replay_closed([jobs[k] for k in sel], name))]
        probes_c += [(j, s) for j, s in zip(self._rep_owner, self._rep_sims) if self.ctrls[j]]
        self.spread_open, self.cond_open = np.zeros(self.n), np.zeros(self.n)
        self.spread_closed, self.cond_closed = np.zeros(self.n), np.zeros(self.n)
        for probes, ref, spread, cond in (
            (probes_o, so, self.spread_open, self.cond_open),
            (probes_c, sc, self.spread_closed, self.cond_closed),
        ):
            for j, s in probes:
                m = en_summary(ref[j], s)  # the probe against the unperturbed run, as if it were recorded
                spread[j] = max(spread[j], m["distance_error_pct"])
                cond[j] = max(cond[j], en_terms(m))
        self.w_open = np.array([conditioning_weight(c) for c in self.cond_open])
        self.w_closed = np.array([conditioning_weight(c) if k else 0.0 for c, k in zip(self.cond_closed, self.ctrls)])
        self.G_base = self.base_eval.G(self.w_open, self.w_closed)
        # where: cells of the base model's shooting residuals
        preds = shoot([nuisance.job(d, base, self.phi_base[i]) for i, d in enumerate(D)], horizon=opt.horizon)
        self.cells = {}
        self.base_preds = preds
        self.parts_base = self._parts(preds, self.G_base - self.S_base)
        for d, p in zip(D, preds):
            for k, v in cell_contributions(d, p).items():
                self.cells[k] = self.cells.get(k, 0.0) + v
        self.timing["base_s"] = time.perf_counter() - t0

    def _predictability(self, base: Model) -> None:
        """Each run's predictability (:func:`diagnosis.evidence.predictability`): the base model's own
        shooting predictions with what is not known perturbed -- the integration step halved, the
        rail's own noise (the suite's 5 %, 10 m; two draws), the adhesion level +-3 % and, where the
        nuisance has it, the restoration time x0.8 and x1.25 -- against the fitted model's; stored as
        ``RunData.pred_sd``, it widens the residuals' tolerances where the model cannot predict."""
        opt, D = self.opt, self.datas
        t0 = time.perf_counter()
        jobs, owner = [], []
        for i, d in enumerate(D):
            phi = nuisance.as_phi(self.phi_base[i])
            cont, cfg = contamination(d, phi), nuisance.config(d, base, phi)
            todo = [Job(d, cfg, cont), nuisance.job(d, base, phi, dt=5e-4)]
            todo += [Job(d, cfg, cont.with_noise(0.05, 10.0, 7919 * (opt.seed + 1) + 31 * r + i)) for r in range(2)]
            if not known(d):
                todo += [nuisance.job(d, base, nuisance.scaled(phi, s)) for s in (0.97, 1.03)]
                if np.isfinite(phi[2]) and "adhesion_recovery" in base.effects:
                    for f in (0.8, 1.25):
                        p2 = phi.copy()
                        p2[3] *= f
                        todo.append(nuisance.job(d, base, p2))
            jobs += todo
            owner += [i] * len(todo)
        preds = shoot(jobs, horizon=opt.horizon)
        owner = np.array(owner)
        for i, d in enumerate(D):
            k = np.flatnonzero(owner == i)
            d.pred_sd = predictability(d, preds[k[0]], [preds[j] for j in k[1:]])
        self.timing["predictability_s"] = time.perf_counter() - t0
        _log(opt, f"predictability: {self.timing['predictability_s']:.1f} s")

    def _replicate_sims(self):
        """The floor's synthetic replicates of each run: the fitted base model on the fitted adhesion with
        the suite's noise (5 %, 10 m), closed loop with the recorded controller (open loop on the
        recorded cmd without one), at the sensor rate."""
        opt, D = self.opt, self.datas
        base = Model(self.base, {})
        owner, jobs, jobs_o, jobs_c = [], [], [], {}
        rng = np.random.default_rng(np.random.SeedSequence([0xF100, opt.seed]))
        for r in range(opt.replicates):
            for i, d in enumerate(D):
                seed = 1000 * (opt.seed + 1) + 37 * r + i
                phi = nuisance.as_phi(self.phi_base[i])
                if opt.perturb_replicates and np.isfinite(phi[2]):
                    phi[3] *= rng.uniform(0.8, 1.2)  # the suite's repetitions: t_rest +-20 %
                cont = contamination(d, phi).with_noise(0.05, 10.0, seed)
                job = Job(d, nuisance.config(d, base, phi, dt=5e-4 if opt.perturb_replicates else None), cont)
                if self.ctrls[i]:
                    jobs_c.setdefault(self.ctrls[i], []).append((len(owner), job))
                else:
                    jobs_o.append((len(owner), job))
                owner.append(i)
                jobs.append(job)
        sims = [None] * len(owner)
        if jobs_o:
            for (k, _), s in zip(jobs_o, replay_open([j for _, j in jobs_o], trace=True)):
                sims[k] = s
        for name, lst in jobs_c.items():
            for (k, _), s in zip(lst, replay_closed([j for _, j in lst], name, trace=True)):
                sims[k] = s
        self._rep_owner, self._rep_jobs, self._rep_sims = owner, jobs, sims

    def _floor(self):
        """Noise floor of ``G`` per run: the base model's gap on its own synthetic replicates."""
        from .synth import _measure_sigma

        opt, D = self.opt, self.datas
        base = Model(self.base, {})
        t0 = time.perf_counter()
        reps, owner, sims = [], list(self._rep_owner), self._rep_sims
        rng = np.random.default_rng(opt.seed + 99)
        for k, s in enumerate(sims):
            d = D[owner[k]]
            reps.append(_measure_sigma(s, noise_levels(d), rng, keep_pressure=d.run.p_pa is not None))
        RD = [RunData(r) for r in reps]
        for rd, i in zip(RD, owner):  # a replicate is read with its run's predictability
            if getattr(D[i], "pred_sd", None) is not None:
                rd.pred_sd = D[i].pred_sd
        phis = np.array([self.phi_base[i] for i in owner])
        if opt.perturb_replicates:  # scored as the recording is: its nuisance estimated (warm start)
            phis, _ = nuisance.fit(RD, base, init=phis, iters=3, step0=0.08, horizon=opt.horizon)
        # the adhesion profile laid over the original run's distance, or the replicate's own where its
        # nuisance was estimated on it
        geo = RD if opt.perturb_replicates else [D[i] for i in owner]
        jobs = [
            Job(rd, nuisance.config(g, base, phis[k]), contamination(g, phis[k]))
            for k, (rd, g) in enumerate(zip(RD, geo))
        ]
        preds = shoot(jobs, horizon=opt.horizon)
        from .evidence import shoot_loss

        S = np.array([shoot_loss(rd, p) for rd, p in zip(RD, preds)])
        rep_parts = [shoot_parts(rd, p) for rd, p in zip(RD, preds)]
        so = replay_open(jobs)
        Ow = np.array([en_terms(en_summary(rd.run, s)) for rd, s in zip(RD, so)])
        Cw = np.zeros(len(RD))
        for name in sorted({c for c in self.ctrls if c}):
            sel = [k for k, i in enumerate(owner) if self.ctrls[i] == name]
            for k, s in zip(sel, replay_closed([jobs[k] for k in sel], name)):
                Cw[k] = en_terms(en_summary(RD[k].run, s))
        own = np.array(owner)
        G = S + self.w_open[own] * Ow + self.w_closed[own] * Cw
        self.floor = np.array([G[own == i].mean() for i in range(self.n)])
        self.floor_S = np.array([S[own == i].mean() for i in range(self.n)])
        self.parts_floor = {}
        for g in self.parts_base:
            if g == "whole":
                vals = G - S
            else:
                vals = np.array([rp.get(g, 0.0) for rp in rep_parts])
            self.parts_floor[g] = np.array([vals[own == i].mean() for i in range(self.n)])
        self.timing["floor_s"] = time.perf_counter() - t0
        _log(opt, f"noise floor: {self.timing['floor_s']:.1f} s")

    def _parts(self, preds, whole) -> dict:
        """Per-run gap by evidence group: shooting ``v``, ``w``, ``p`` and the weighted whole-run terms."""
        rows = [shoot_parts(d, p) for d, p in zip(self.datas, preds)]
        out = {g: np.array([r.get(g, 0.0) for r in rows]) for g in ("v", "w", "p", "a") if any(g in r for r in rows)}
        out["whole"] = np.asarray(whole, float)
        return out

    def group_closure(self, parts: dict) -> dict:
        """Per evidence group: its share of the base gap, whether it is significant on its own, and the
        fraction of it that ``parts`` closes.

        A group is significant when the bootstrap 90 % interval of its gap over the campaign's noise
        floor, ``sum(base_g - floor_g) / sum(floor)``, lies above ``Options.gap_rel_min``: the same
        test as the campaign's, on that group's evidence alone.
        """
        opt = self.opt
        gaps = {g: float(np.sum(self.parts_base[g] - self.parts_floor[g])) for g in self.parts_base}
        tot = sum(max(v, 0.0) for v in gaps.values())
        out = {}
        for k, (g, gap) in enumerate(gaps.items()):
            share = max(gap, 0.0) / tot if tot > 0 else 0.0
            clo = 1.0 - float(np.sum(parts[g] - self.parts_floor[g])) / gap if gap > 0 else float("nan")
            rel, ci = self._boot(self.parts_base[g] - self.parts_floor[g], self.floor, opt.seed + 31 + k)
            out[g] = {
                "share": round(share, 4),
                "closed": round(clo, 4) if np.isfinite(clo) else None,
                "gap_rel_floor": round(rel, 4),
                "ci90": [round(x, 4) for x in ci],
                "significant": bool(np.isfinite(ci[0]) and ci[0] >= opt.gap_rel_min),
            }
        return out

    def open_groups(self, groups: dict) -> list:
        """The evidence groups an explanation leaves open (module doc): each group that holds at least
        ``Options.group_share`` of the gap or is significant on its own must be closed at least
        ``Options.group_closed_min``."""
        opt = self.opt
        return [
            g
            for g, v in groups.items()
            if (v["share"] >= opt.group_share or v["significant"]) and (v["closed"] or 0.0) < opt.group_closed_min
        ]

    # ------------------------------------------------------------- candidates
    def _archive(self, cands, thetas, phis, whole: bool = True):
        """Per-run gaps ``G[j, r]`` (profiled shooting loss + weighted whole-run EN losses) of design points.

        Returns ``(G, S, nuisance)``, one row per point of ``thetas``; the whole runs use the
        re-optimised nuisance of the shooting profile.
        """
        D = self.datas
        models, dd, ph, mm, own = [], [], [], [], []
        for j, th in enumerate(thetas):
            m = _model(self.base, cands, th, self.m_vehicle)
            mmax = _mumax(cands, th, 1)[0]
            for i, d in enumerate(D):
                models.append(m)
                dd.append(d)
                ph.append(phis[i])
                mm.append(mmax)
                own.append((j, i))
        L, newphi = nuisance.profile_losses(dd, models, np.array(ph), mm, horizon=self.opt.horizon)
        if whole:
            en_o, en_c, _, _ = _whole(dd, models, newphi, mm, [self.ctrls[i] for _, i in own])
        S = np.zeros((len(thetas), self.n))
        G = np.zeros((len(thetas), self.n))
        nphi = np.zeros((len(thetas), self.n, nuisance.NPHI))
        for k, ((j, i), v, p) in enumerate(zip(own, L, newphi)):
            S[j, i] = v
            nphi[j, i] = p
            G[j, i] = (
                v
                if not whole
                else (
                    v
                    + self.w_open[i] * en_terms(en_o[k])
                    + (self.w_closed[i] * en_terms(en_c[k]) if en_c[k] is not None else 0.0)
                )
            )
        return G, S, nphi

    def _split_thetas(self, cands, theta):
        out, k = [], 0
        for c in cands:
            out.append(np.asarray(theta[k : k + c.dim], float))
            k += c.dim
        return out

    def fit(self, cands: Sequence[Candidate], seed: int, thetas0=None) -> dict:
        """Fit ``cands`` (one effect, or a pair) jointly with the nuisance; held-out scores by grouped k-fold."""
        opt, D = self.opt, self.datas
        t0 = time.perf_counter()
        dim = sum(c.dim for c in cands)
        if thetas0 is None:
            parts = [design(c, opt.design_n[min(c.dim, 3)], seed + 17 * k) for k, c in enumerate(cands)]
            thetas = parts[0]
        else:
            thetas = np.asarray(thetas0, float)
        split = lambda th: self._split_thetas(cands, th)  # noqa: E731
        # 1. nuisance at the default point, 2. the design, 3. nuisance at the best point, 4. the design again
        m0 = _model(self.base, cands, split(thetas[0]), self.m_vehicle)
        phi0, _ = nuisance.fit(
            D,
            m0,
            mu_max=_mumax(cands, split(thetas[0]), 1)[0],
            iters=3,
            horizon=opt.horizon,
            init=self.phi_base,
            step0=0.15,
        )
        L1, _, _ = self._archive(cands, [split(t) for t in thetas], phi0, whole=False)
        jb = int(np.argmin(L1.sum(axis=1)))
        mb = _model(self.base, cands, split(thetas[jb]), self.m_vehicle)
        phi1, _ = nuisance.fit(
            D, mb, mu_max=_mumax(cands, split(thetas[jb]), 1)[0], iters=3, horizon=opt.horizon, init=phi0, step0=0.1
        )
        folds = fold_of(self.test_keys, opt.folds, opt.seed)
        K = int(folds.max()) + 1
        # which folds may choose each point: every fold a data-independent one, fold f one placed from
        # fold f's training runs only (an estimate or a surrogate proposal); a point that several folds
        # place within MERGE_TOL of each other (in the unit box) is evaluated once, for all of them
        allowed = np.ones((len(thetas), K), dtype=bool)
        lo = np.concatenate([np.asarray(c.lo, float) for c in cands]) if dim else np.zeros(0)
        span = np.concatenate([np.asarray(c.hi, float) - np.asarray(c.lo, float) for c in cands]) if dim else np.ones(0)

        def place(points, owners, thetas, allowed):
            """Merge fold-owned points: returns the new points and their fold masks (skips known ones)."""
            new, masks = [], []
            for th, f in zip(points, owners):
                u = (th - lo) / span
                if any(np.max(np.abs((t - lo) / span - u)) <= MERGE_TOL for t in thetas[allowed[:, f]]):
                    continue
                for k, t in enumerate(new):
                    if np.max(np.abs((t - lo) / span - u)) <= MERGE_TOL:
                        masks[k][f] = True
                        break
                else:
                    new.append(np.asarray(th, float))
                    masks.append(np.eye(K, dtype=bool)[f])
            return new, masks

        if thetas0 is None and len(cands) == 1:  # data-driven starting points (candidates.estimate)
            ests = [(estimate(cands[0], [D[i] for i in np.flatnonzero(folds != f)]), f) for f in range(K)]
            new, masks = place(
                [e for e, _ in ests if e is not None], [f for e, f in ests if e is not None], thetas, allowed
            )
            if new:
                thetas = np.concatenate([thetas, np.array(new)])
                allowed = np.concatenate([allowed, np.array(masks)])
        L, LS, PH = self._archive(cands, [split(t) for t in thetas], phi1)
        # surrogate rounds: each fold proposes the minimum of an RBF surrogate of its training gap over
        # the points it may use; the proposals are evaluated exactly and join the archive
        for _ in range(opt.refine_rounds if dim > 0 else 0):
            props, owners = [], []
            for f in range(K):
                ok = allowed[:, f]
                if ok.sum() <= dim + 2:
                    continue
                loss = L[ok][:, folds != f].sum(axis=1)
                props.append(self._refine(cands, thetas[ok], loss, int(np.argmin(loss))))
                owners.append(f)
            new, masks = place(props, owners, thetas, allowed)
            if not new:
                break
            Lx, LSx, PHx = self._archive(cands, [split(t) for t in new], phi1)
            thetas = np.concatenate([thetas, np.array(new)])
            allowed = np.concatenate([allowed, np.array(masks)])
            L = np.concatenate([L, Lx])
            LS = np.concatenate([LS, LSx])
            PH = np.concatenate([PH, PHx])
        held_theta = np.zeros((self.n, dim))
        held_j = np.zeros(self.n, dtype=int)
        fold_params = []
        for f in range(K):
            tr = folds != f
            ok = np.flatnonzero(allowed[:, f])
            j = int(ok[np.argmin(L[ok][:, tr].sum(axis=1))])
            held_j[folds == f] = j
            held_theta[folds == f] = thetas[j]
            fold_params.append(thetas[j].tolist())
        S_held = LS[held_j, np.arange(self.n)]
        phi_held = PH[held_j, np.arange(self.n)]
        models = [_model(self.base, cands, split(held_theta[i]), self.m_vehicle) for i in range(self.n)]
        mm = [_mumax(cands, split(held_theta[i]), 1)[0] for i in range(self.n)]
        en_o, en_c, so, sc = _whole(D, models, phi_held, mm, self.ctrls, keep=True)
        ev = Evaluation(S_held, phi_held, en_o, en_c, so, sc)
        preds = shoot([nuisance.job(d, models[i], phi_held[i], mm[i]) for i, d in enumerate(D)], horizon=opt.horizon)
        G_held = ev.G(self.w_open, self.w_closed)
        parts = self._parts(preds, G_held - S_held)
        j_all = int(np.argmin(L.sum(axis=1)))
        res = {
            "cands": cands,
            "theta_all": thetas[j_all],
            "phi_all": PH[j_all],
            "eval": ev,
            "G": G_held,
            "parts": parts,
            "archive": (thetas, L),
            "folds": folds,
            "fold_params": fold_params,
            "time_s": time.perf_counter() - t0,
        }
        _log(opt, f"  {'+'.join(c.effect for c in cands)}: {res['time_s']:.1f} s")
        return res

    def _refine(self, cands, thetas, loss, j) -> np.ndarray:
        """Minimise an RBF surrogate of the training loss over the design (scipy), from design point ``j``."""
        from scipy.interpolate import RBFInterpolator
        from scipy.optimize import minimize

        units, lo, hi = [], [], []
        for c in cands:
            lo += list(c.lo)
            hi += list(c.hi)
        lo, hi = np.array(lo), np.array(hi)
        U = (thetas - lo) / (hi - lo)
        try:
            rbf = RBFInterpolator(
                U, loss, kernel="thin_plate_spline", smoothing=1e-3 * float(np.var(loss) + 1e-12), degree=1
            )
            r = minimize(lambda u: float(rbf(u[None, :])[0]), U[j], method="L-BFGS-B", bounds=[(0, 1)] * len(lo))
            u = np.clip(r.x, 0, 1)
        except Exception:  # noqa: BLE001 - a degenerate design: keep the design point
            return thetas[j]
        del units
        return lo + u * (hi - lo)

    # ------------------------------------------------------------------ all
    def run(self, fit_map=None) -> dict:
        """Run the whole diagnosis; returns the result dict (docs/data.md §4 keys and more).

        ``fit_map(diagnosis, tasks)`` fits the candidates one by one: ``tasks`` is a list of
        ``(candidates, seed)`` pairs and the results come back in their order (default: here, in turn;
        :func:`diagnosis.cli.ray_fit_map` sends them to a Ray cluster).  Each fit reads only what
        :meth:`_base` and :meth:`_floor` left, so the order and the place do not change a result.
        """
        opt = self.opt
        t0 = time.perf_counter()
        self._base()
        self._floor()
        gap = self.G_base - self.floor
        excess, excess_ci = self._boot(gap, self.floor, opt.seed)
        self.fits = {}
        closure = {}
        tasks = [([c], opt.seed + 101 * k) for k, c in enumerate(self.cands)]
        fitted = (fit_map or _fit_here)(self, tasks)
        for k, (c, res) in enumerate(zip(self.cands, fitted, strict=True)):
            self.fits[c.effect] = res
            num = res["G"] - self.floor
            den = self.G_base - self.floor
            ratio, ci = self._boot(num, den, opt.seed + k)
            closure[c.effect] = (1.0 - ratio, [1.0 - ci[1], 1.0 - ci[0]])
        ranked = sorted(closure, key=lambda e: -closure[e][0] if np.isfinite(closure[e][0]) else 1e9)
        pair = None
        # the gap is significant when the base model's excess over its floor is, or when a candidate
        # removes a significant part of it on held-out runs (both relative to the summed floor)
        self.gain = {}
        for e in ranked:
            g, gci = self._boot(self.G_base - self.fits[e]["G"], self.floor, opt.seed + 5)
            self.gain[e] = (g, gci)
        best_gain = max((self.gain[e][1][0] for e in ranked), default=-np.inf)
        significant = bool(
            (np.isfinite(excess_ci[0]) and excess_ci[0] >= opt.gap_rel_min) or best_gain >= opt.gap_rel_min
        )
        if opt.pairs and significant and len(ranked) >= 2 and closure[ranked[0]][0] < opt.identify_min:
            pair = self._pair(ranked[0], ranked[1])
            ratio, ci = self._boot(pair["G"] - self.floor, self.G_base - self.floor, opt.seed + 77)
            pair["closure"] = (1.0 - ratio, [1.0 - ci[1], 1.0 - ci[0]])
        self.closure, self.ranked, self.pair = closure, ranked, pair
        self.excess, self.excess_ci, self.significant = excess, excess_ci, significant
        self.timing["total_s"] = time.perf_counter() - t0
        return self.result()

    def _pair(self, e1: str, e2: str) -> dict:
        """Fit the two best effects together: their best design points crossed."""
        f1, f2 = self.fits[e1], self.fits[e2]
        c1, c2 = f1["cands"][0], f2["cands"][0]

        def top(f, k=4):
            th, L = f["archive"]
            return th[np.argsort(L.sum(axis=1))[:k]]

        combos = [np.concatenate([a, b]) for a in top(f1) for b in top(f2)]
        if not combos or len(combos[0]) == 0:
            combos = [np.zeros(0)]
        res = self.fit([c1, c2], seed=self.opt.seed + 999, thetas0=np.array(combos))
        return res

    # ------------------------------------------------------------------ output
    def _gap_metrics(self, ev: Evaluation) -> dict:
        """Campaign EN metrics of an evaluation: closed loop where the controller is known, else open loop."""
        rows, w = [], []
        for i in range(self.n):
            if ev.en_closed[i] is not None:
                rows.append(ev.en_closed[i])
                w.append(max(self.w_closed[i], 0.05))
            else:
                rows.append(ev.en_open[i])
                w.append(max(self.w_open[i], 0.05))
        w = np.array(w)

        def wm(key):
            return float(np.sum(w * np.array([r[key] for r in rows])) / w.sum())

        return {
            "distance_error_pct": round(wm("distance_error_pct"), 3),
            "speed_error_max_kmh": round(wm("speed_error_max_kmh"), 3),
            "as_error_pct": round(wm("as_error_pct"), 3),
            "validated_fraction": round(float(np.mean([r["validated"] for r in rows])), 3),
        }

    def where(self, top: int = 12) -> list:
        """The cells ranked by their share of the base model's residual excess."""
        tot = sum(self.cells.values())
        items = sorted(self.cells.items(), key=lambda kv: -kv[1])[:top]
        return [
            {
                "signal": k[0],
                "axle": k[1],
                "speed_band": k[2],
                "phase": k[3],
                "share": round(v / tot, 4) if tot > 0 else 0.0,
            }
            for k, v in items
        ]

    def chosen(self):
        """The fit the verdict names (best single effect or the pair), or None."""
        if self.pair is not None and self.pair["closure"][0] > self.closure[self.ranked[0]][0]:
            return self.pair
        return self.fits[self.ranked[0]] if self.ranked else None

    def base_significant(self) -> bool:
        """True when the base model's own gap is beyond its noise floor: the 90 % interval of
        ``sum(G_base - floor) / sum(floor)`` lies above ``Options.unexplained_min``.

        A gap that no candidate explains is called ``unexplained`` only then.  Below it the gap above
        the floor is no larger than the floor itself, which is what a correct model of another but
        equivalent implementation can show (the floor's replicates cannot contain every difference
        of the truth's numerics): such a campaign reads ``no_significant_gap`` unless a candidate
        identifies something (its held-out gain significant, module doc).
        """
        lo = self.excess_ci[0]
        return bool(np.isfinite(lo) and lo > self.opt.unexplained_min)

    def nuisance_of(self, i: int) -> dict:
        """Run ``i``'s fitted nuisance under the base model (``mu_max`` and the restoration factor only
        where they were estimated)."""
        p = nuisance.as_phi(self.phi_base[i])
        out = {"mu_a": round(float(p[0]), 4), "mu_b": round(float(p[1]), 4)}
        if np.isfinite(p[2]):
            out.update(mu_max=round(float(p[2]), 4), t_rest_factor=round(float(p[3]), 4))
        return out

    def _within_floor(self) -> dict:
        """The verdict of a gap at its floor that no candidate identifies (:meth:`base_significant`)."""
        e0 = self.ranked[0] if self.ranked else None
        best = f"; best {e0} closes {self.closure[e0][0]:.2f} of it" if e0 else ""
        return {
            "status": "no_significant_gap",
            "effect": None,
            "reason": f"base-model gap {self.excess:.3f} of the noise floor (90 % CI "
            f"{self.excess_ci[0]:.3f}..{self.excess_ci[1]:.3f}) reaches the floor itself "
            f"({self.opt.unexplained_min}) and no candidate identifies it{best}",
        }

    def verdict(self) -> dict:
        """``{"status", "effect", ...}`` (module doc)."""
        opt = self.opt
        best = self.chosen()
        if not self.significant:
            return {
                "status": "no_significant_gap",
                "effect": None,
                "reason": f"base-model gap {self.excess:.3f} of the noise floor (90 % CI "
                f"{self.excess_ci[0]:.3f}..{self.excess_ci[1]:.3f}) and no candidate's held-out "
                f"gain reaches {opt.gap_rel_min} of it",
            }
        if best is not None:
            names = [c.effect for c in best["cands"]]
            clo, ci = best.get("closure") or self.closure[names[0]]
            groups = self.group_closure(best["parts"])
            left = self.open_groups(groups)
            if clo >= opt.identify_min and ci[0] > 0 and not left:
                out = {
                    "status": "identified",
                    "effect": names[0],
                    "heldout_gap_closed": round(clo, 4),
                    "ci90": [round(x, 4) for x in ci],
                    "by_evidence": groups,
                }
                if len(names) > 1:
                    out["effects"] = names
                return out
            if not self.base_significant():  # a partial explanation of a gap at its floor
                return self._within_floor()
            if clo >= opt.identify_min and ci[0] > 0:
                w = self.where(3)
                return {
                    "status": "unexplained",
                    "effect": None,
                    "partial": names,
                    "reason": f"{'+'.join(names)} closes {clo:.2f} of the held-out gap but leaves the "
                    f"{', '.join(GROUP_NAMES[g] for g in left)} gap open",
                    "by_evidence": groups,
                    "where": ", ".join(
                        f"{c['signal']} {c['phase']} {c['speed_band']} km/h ({c['share']:.0%})" for c in w
                    ),
                }
        if not self.base_significant():
            return self._within_floor()
        w = self.where(3)
        desc = ", ".join(f"{c['signal']} {c['phase']} {c['speed_band']} km/h ({c['share']:.0%})" for c in w)
        e0 = self.ranked[0] if self.ranked else None
        if e0 is None:
            reason = "no candidates"
        elif best is not None and clo >= opt.identify_min:
            reason = (
                f"{'+'.join(names)} closes {clo:.2f} of the held-out gap but its 90 % interval "
                f"{ci[0]:.2f}..{ci[1]:.2f} does not exclude zero"
            )
        else:
            reason = (
                f"no candidate closes {opt.identify_min:.0%} of the held-out gap (best {e0}: {self.closure[e0][0]:.2f})"
            )
        return {"status": "unexplained", "effect": None, "reason": reason, "where": desc}

    def result(self) -> dict:
        """The ``diagnosis.json`` content (docs/data.md §4 keys plus evidence details)."""
        ranking = []
        for e in self.ranked:
            f = self.fits[e]
            c = f["cands"][0]
            clo, ci = self.closure[e]
            ranking.append(
                {
                    "effect": e,
                    "heldout_gap_closed": round(float(clo), 4),
                    "ci90": [round(float(x), 4) for x in ci],
                    "params": {k: float(v) for k, v in zip(c.names, f["theta_all"])},
                    "fold_params": f["fold_params"],
                    "heldout_validated_fraction": self._gap_metrics(f["eval"])["validated_fraction"],
                    "fit_time_s": round(f["time_s"], 2),
                }
            )
        v = self.verdict()
        best = self.chosen()
        if v["status"] == "identified":
            after = self._gap_metrics(best["eval"])
        else:
            after = self._gap_metrics(self.base_eval)
        runs = []
        for i, d in enumerate(self.datas):
            runs.append(
                {
                    "file": str(d.run.path) if d.run.path else d.run.name,
                    "test": d.run.meta.test,
                    "v0_kmh": d.run.meta.v0_kmh,
                    "condition": d.run.meta.condition,
                    "controller": self.ctrls[i],
                    "nuisance": None if known(d) else self.nuisance_of(i),
                    "conditioning": {
                        "open_loop_spread_pct": round(float(self.spread_open[i]), 4),
                        "closed_loop_spread_pct": round(float(self.spread_closed[i]), 4) if self.ctrls[i] else None,
                        "open_loop_spread_loss": round(float(self.cond_open[i]), 4),
                        "closed_loop_spread_loss": round(float(self.cond_closed[i]), 4) if self.ctrls[i] else None,
                        "w_open": round(float(self.w_open[i]), 4),
                        "w_closed": round(float(self.w_closed[i]), 4),
                    },
                    "axle_bias": {
                        ph: [round(float(x), 3) for x in c]
                        for ph, (c, _se, _sh) in axle_bias(d, self.base_preds[i]).items()
                    },
                    "shooting_loss": round(float(self.S_base[i]), 4),
                    "gap": round(float(self.G_base[i]), 4),
                    "floor": round(float(self.floor[i]), 4),
                    "en_open": self.base_eval.en_open[i],
                    "en_closed": self.base_eval.en_closed[i],
                }
            )
        out = {
            "runs": self.n,
            "base_effects": sorted(self.base),
            "candidates": [c.effect for c in self.cands],
            "gap_before": self._gap_metrics(self.base_eval),
            "where": self.where(),
            "ranking": ranking,
            "verdict": v,
            "gap_after": after,
            "gap_relative_to_noise": {
                "value": round(float(self.excess), 4),
                "ci90": [round(float(x), 4) for x in self.excess_ci],
            },
            "heldout_gain_relative_to_noise": {
                e: {"value": round(float(g), 4), "ci90": [round(float(x), 4) for x in ci]}
                for e, (g, ci) in self.gain.items()
            },
            "pair": None
            if self.pair is None
            else {
                "effects": [c.effect for c in self.pair["cands"]],
                "heldout_gap_closed": round(float(self.pair["closure"][0]), 4),
                "ci90": [round(float(x), 4) for x in self.pair["closure"][1]],
            },
            "evidence": {
                "shooting_horizon_s": self.opt.horizon * 0.1,
                "folds": int(min(self.opt.folds, self.n)),
                "bootstrap": self.opt.n_boot,
                "floor_replicates": self.opt.replicates,
            },
            "per_run": runs,
            "timing_s": {k: round(v, 2) for k, v in self.timing.items()},
        }
        return out

    def fitted_model(self) -> Model:
        """The model the verdict hands over: the base effects plus the identified ones with their fitted parameters."""
        params = self.fitted_params()
        return Model(frozenset(self.base) | set(params), params)

    def fitted_contaminations(self) -> list:
        """Per run, the adhesion the fitted model was scored with: a :class:`envs.model.rail.Contamination`
        for a run of unknown condition (its nuisance, and the fitted ``mu_max`` of adhesion recovery),
        ``None`` where the sidecar names the condition (the replay uses that condition itself)."""
        best = self.chosen()
        if best is not None and self.verdict()["status"] == "identified":
            phis = best["phi_all"]
            mm = _mumax(best["cands"], self._split_thetas(best["cands"], best["theta_all"]), 1)[0]
        else:
            phis, mm = self.phi_base, None
        return [None if known(d) else contamination(d, phis[i], mm) for i, d in enumerate(self.datas)]

    def fitted_run_params(self) -> list:
        """Per run, the effect parameters its replay needs beyond :meth:`fitted_params`: the recovery
        with the run's own restoration time where its nuisance scales it (else ``None``)."""
        best = self.chosen()
        identified = best is not None and self.verdict()["status"] == "identified"
        phis = best["phi_all"] if identified else self.phi_base
        model = self.fitted_model()
        out = []
        for i, d in enumerate(self.datas):
            f = float(nuisance.as_phi(phis[i])[3])
            if known(d) or "adhesion_recovery" not in model.effects or f == 1.0:
                out.append(None)
                continue
            cfg = nuisance.config(d, model, phis[i])
            out.append({**model.params, "adhesion_recovery": cfg.recovery})
        return out

    def fitted_params(self) -> dict:
        """``{effect: parameter object}`` of the verdict's model fitted on all runs (empty if none)."""
        best = self.chosen()
        if best is None or self.verdict()["status"] != "identified":
            return {}
        th = self._split_thetas(best["cands"], best["theta_all"])
        params = {}
        for c, t in zip(best["cands"], th):
            params.update(c.params(t, self.m_vehicle))
        return params


def _fit_here(diag: "Diagnosis", tasks: list) -> list[dict]:
    """The candidate fits of :meth:`Diagnosis.run` in this process, in turn."""
    return [diag.fit(cands, seed=seed) for cands, seed in tasks]


def known_condition_default(d: RunData):
    """The contamination of a run with a known condition (suite.md §1)."""
    return condition(d.run.meta.condition)
