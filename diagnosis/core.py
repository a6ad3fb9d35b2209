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

import numpy as np

from envs.model.effects import EFFECTS

from . import nuisance
from .candidates import LIBRARY
from .engine import Job, Model, RunData, replay_closed, replay_open, shoot
from .evaluation import Evaluation, mu_max_of, recorded_controller, scaled_contamination, whole_runs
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
from .options import GROUP_NAMES, Options, log
from .search import CandidateSearch, FitResult
from .statistics import boot_ratio
from .verdict import VerdictRules

__all__ = ["Diagnosis", "FitResult", "GROUP_NAMES", "Options"]


class Diagnosis(CandidateSearch, VerdictRules):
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
        self.ctrls = [recorded_controller(d) for d in self.datas]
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
        log(opt, f"nuisance of the base model: {time.perf_counter() - t0:.1f} s")
        if opt.predictability:
            self._predictability(base)
            # the nuisance again on the weighted evidence (warm start, small steps)
            self.phi_base, self.S_base = nuisance.fit(
                D, base, init=self.phi_base, iters=2, step0=0.06, horizon=opt.horizon
            )
        mm = [None] * self.n
        en_o, en_c, so, sc = whole_runs(D, [base] * self.n, self.phi_base, mm, self.ctrls, keep=True)
        self.base_eval = Evaluation(self.S_base, self.phi_base, en_o, en_c, so, sc)
        # conditioning: how far a whole run moves when nothing physical changes -- dt halved, the adhesion
        # scaled by 1.01 and 0.99, and the rail's own adhesion noise (the floor's replicates)
        jobs, owner = [], []
        for i, d in enumerate(D):
            cont = contamination(d, self.phi_base[i])
            cfg0 = nuisance.config(d, base, self.phi_base[i])
            for cfg, c in (
                (nuisance.config(d, base, self.phi_base[i], dt=5e-4), cont),
                (cfg0, scaled_contamination(cont, 1.01)),
                (cfg0, scaled_contamination(cont, 0.99)),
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
        log(opt, f"predictability: {self.timing['predictability_s']:.1f} s")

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
        log(opt, f"noise floor: {self.timing['floor_s']:.1f} s")

    def _parts(self, preds, whole) -> dict:
        """Per-run gap by evidence group: shooting ``v``, ``w``, ``p`` and the weighted whole-run terms."""
        rows = [shoot_parts(d, p) for d, p in zip(self.datas, preds)]
        out = {g: np.array([r.get(g, 0.0) for r in rows]) for g in ("v", "w", "p", "a") if any(g in r for r in rows)}
        out["whole"] = np.asarray(whole, float)
        return out

    # ------------------------------------------------------------- candidates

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
            num = res.G - self.floor
            den = self.G_base - self.floor
            ratio, ci = self._boot(num, den, opt.seed + k)
            closure[c.effect] = (1.0 - ratio, [1.0 - ci[1], 1.0 - ci[0]])
        ranked = sorted(closure, key=lambda e: -closure[e][0] if np.isfinite(closure[e][0]) else 1e9)
        pair = None
        # the gap is significant when the base model's excess over its floor is, or when a candidate
        # removes a significant part of it on held-out runs (both relative to the summed floor)
        self.gain = {}
        for e in ranked:
            g, gci = self._boot(self.G_base - self.fits[e].G, self.floor, opt.seed + 5)
            self.gain[e] = (g, gci)
        best_gain = max((self.gain[e][1][0] for e in ranked), default=-np.inf)
        significant = bool(
            (np.isfinite(excess_ci[0]) and excess_ci[0] >= opt.gap_rel_min) or best_gain >= opt.gap_rel_min
        )
        if opt.pairs and significant and len(ranked) >= 2 and closure[ranked[0]][0] < opt.identify_min:
            pair = self._pair(ranked[0], ranked[1])
            ratio, ci = self._boot(pair.G - self.floor, self.G_base - self.floor, opt.seed + 77)
            pair.closure = (1.0 - ratio, [1.0 - ci[1], 1.0 - ci[0]])
        self.closure, self.ranked, self.pair = closure, ranked, pair
        self.excess, self.excess_ci, self.significant = excess, excess_ci, significant
        self.timing["total_s"] = time.perf_counter() - t0
        return self.result()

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

    def nuisance_of(self, i: int) -> dict:
        """Run ``i``'s fitted nuisance under the base model (``mu_max`` and the restoration factor only
        where they were estimated)."""
        p = nuisance.as_phi(self.phi_base[i])
        out = {"mu_a": round(float(p[0]), 4), "mu_b": round(float(p[1]), 4)}
        if np.isfinite(p[2]):
            out.update(mu_max=round(float(p[2]), 4), t_rest_factor=round(float(p[3]), 4))
        return out

    def result(self) -> dict:
        """The ``diagnosis.json`` content (docs/data.md §4 keys plus evidence details)."""
        ranking = []
        for e in self.ranked:
            f = self.fits[e]
            c = f.cands[0]
            clo, ci = self.closure[e]
            ranking.append(
                {
                    "effect": e,
                    "heldout_gap_closed": round(float(clo), 4),
                    "ci90": [round(float(x), 4) for x in ci],
                    "params": {k: float(v) for k, v in zip(c.names, f.theta_all)},
                    "fold_params": f.fold_params,
                    "heldout_validated_fraction": self._gap_metrics(f.evaluation)["validated_fraction"],
                    "fit_time_s": round(f.time_s, 2),
                }
            )
        v = self.verdict()
        best = self.chosen()
        if v["status"] == "identified":
            after = self._gap_metrics(best.evaluation)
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
                "effects": [c.effect for c in self.pair.cands],
                "heldout_gap_closed": round(float(self.pair.closure[0]), 4),
                "ci90": [round(float(x), 4) for x in self.pair.closure[1]],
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
            phis = best.phi_all
            mm = mu_max_of(best.cands, self._split_thetas(best.cands, best.theta_all), 1)[0]
        else:
            phis, mm = self.phi_base, None
        return [None if known(d) else contamination(d, phis[i], mm) for i, d in enumerate(self.datas)]

    def fitted_run_params(self) -> list:
        """Per run, the effect parameters its replay needs beyond :meth:`fitted_params`: the recovery
        with the run's own restoration time where its nuisance scales it (else ``None``)."""
        best = self.chosen()
        identified = best is not None and self.verdict()["status"] == "identified"
        phis = best.phi_all if identified else self.phi_base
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
        th = self._split_thetas(best.cands, best.theta_all)
        params = {}
        for c, t in zip(best.cands, th):
            params.update(c.params(t, self.m_vehicle))
        return params


def _fit_here(diag: "Diagnosis", tasks: list) -> list[FitResult]:
    """The candidate fits of :meth:`Diagnosis.run` in this process, in turn."""
    return [diag.fit(cands, seed=seed) for cands, seed in tasks]
