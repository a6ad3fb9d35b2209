"""The candidate search: each effect fitted jointly with the nuisance, scored on held-out runs.

A data-independent design in the candidate's parameter box, the nuisance re-fitted at the best
point, the design again, the data-driven estimates (:func:`diagnosis.candidates.estimate`) and two
surrogate rounds, chosen per fold on its training runs (docs/diagnosis.md, "Candidates, fit and
held-out score").  :class:`CandidateSearch` is a part of :class:`diagnosis.core.Diagnosis`: it
reads the base model's evidence and the floor that the diagnosis has measured.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import nuisance
from .candidates import Candidate, design, estimate
from .engine import shoot
from .evaluation import Evaluation, model_of, mu_max_of, whole_runs
from .evidence import en_terms
from .options import log
from .statistics import folds as fold_of

MERGE_TOL = 0.005  # [unit box] points of a fit closer than this (max norm) are one point


@dataclass
class FitResult:
    """One candidate's (or a pair's) fit and its held-out evidence."""

    cands: list  # the fitted candidates (one, or a pair)
    theta_all: np.ndarray  # the parameters best on all runs (the report's and the fitted model's)
    phi_all: np.ndarray  # per run: the nuisance at theta_all
    evaluation: Evaluation  # the held-out evidence: each run scored with its fold's parameters
    G: np.ndarray  # per run: the held-out gap
    parts: dict  # per run: the held-out gap by evidence group
    archive: tuple  # (points, per-run gaps G[j, r]) of every point evaluated
    folds: np.ndarray  # per run: its fold
    fold_params: list  # per fold: the parameters its training runs chose
    time_s: float  # [s] wall time of the fit
    closure: tuple | None = None  # a pair's held-out gap closed and its interval (set by the diagnosis)

    @property
    def effects(self) -> list[str]:
        """The fitted effects' names."""
        return [c.effect for c in self.cands]


class CandidateSearch:
    """The fits of :class:`diagnosis.core.Diagnosis` (a mixin: it uses the diagnosis' runs, base and floor)."""

    def _archive(self, cands, thetas, phis, whole: bool = True):
        """Per-run gaps ``G[j, r]`` (profiled shooting loss + weighted whole-run EN losses) of design points.

        Returns ``(G, S, nuisance)``, one row per point of ``thetas``; the whole runs use the
        re-optimised nuisance of the shooting profile.
        """
        D = self.datas
        models, dd, ph, mm, own = [], [], [], [], []
        for j, th in enumerate(thetas):
            m = model_of(self.base, cands, th, self.m_vehicle)
            mmax = mu_max_of(cands, th, 1)[0]
            for i, d in enumerate(D):
                models.append(m)
                dd.append(d)
                ph.append(phis[i])
                mm.append(mmax)
                own.append((j, i))
        L, newphi = nuisance.profile_losses(dd, models, np.array(ph), mm, horizon=self.opt.horizon)
        if whole:
            en_o, en_c, _, _ = whole_runs(dd, models, newphi, mm, [self.ctrls[i] for _, i in own])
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

    def fit(self, cands: Sequence[Candidate], seed: int, thetas0=None) -> FitResult:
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
        m0 = model_of(self.base, cands, split(thetas[0]), self.m_vehicle)
        mm0 = mu_max_of(cands, split(thetas[0]), 1)[0]
        # a candidate that adds recovery to a base without it estimates each run's clean rail and
        # restoration factor from scratch (the base's nuisance compensated the missing cleaning with a
        # higher level, too far away for a warm start); otherwise the base's nuisance is the start
        fresh = nuisance.estimates_recovery(m0, mm0) and "adhesion_recovery" not in self.base
        phi0, _ = nuisance.fit(
            D,
            m0,
            mu_max=mm0,
            iters=None if fresh else 3,
            horizon=opt.horizon,
            init=None if fresh else self.phi_base,
            step0=None if fresh else 0.15,
        )
        L1, _, _ = self._archive(cands, [split(t) for t in thetas], phi0, whole=False)
        jb = int(np.argmin(L1.sum(axis=1)))
        mb = model_of(self.base, cands, split(thetas[jb]), self.m_vehicle)
        phi1, _ = nuisance.fit(
            D, mb, mu_max=mu_max_of(cands, split(thetas[jb]), 1)[0], iters=3, horizon=opt.horizon, init=phi0, step0=0.1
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
        models = [model_of(self.base, cands, split(held_theta[i]), self.m_vehicle) for i in range(self.n)]
        mm = [mu_max_of(cands, split(held_theta[i]), 1)[0] for i in range(self.n)]
        en_o, en_c, so, sc = whole_runs(D, models, phi_held, mm, self.ctrls, keep=True)
        ev = Evaluation(S_held, phi_held, en_o, en_c, so, sc)
        preds = shoot([nuisance.job(d, models[i], phi_held[i], mm[i]) for i, d in enumerate(D)], horizon=opt.horizon)
        G_held = ev.G(self.w_open, self.w_closed)
        parts = self._parts(preds, G_held - S_held)
        j_all = int(np.argmin(L.sum(axis=1)))
        res = FitResult(
            cands=list(cands),
            theta_all=thetas[j_all],
            phi_all=PH[j_all],
            evaluation=ev,
            G=G_held,
            parts=parts,
            archive=(thetas, L),
            folds=folds,
            fold_params=fold_params,
            time_s=time.perf_counter() - t0,
        )
        log(opt, f"  {'+'.join(c.effect for c in cands)}: {res.time_s:.1f} s")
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

    def _pair(self, e1: str, e2: str) -> FitResult:
        """Fit the two best effects together: their best design points crossed."""
        f1, f2 = self.fits[e1], self.fits[e2]
        c1, c2 = f1.cands[0], f2.cands[0]

        def top(f, k=4):
            th, L = f.archive
            return th[np.argsort(L.sum(axis=1))[:k]]

        combos = [np.concatenate([a, b]) for a in top(f1) for b in top(f2)]
        if not combos or len(combos[0]) == 0:
            combos = [np.zeros(0)]
        res = self.fit([c1, c2], seed=self.opt.seed + 999, thetas0=np.array(combos))
        return res
