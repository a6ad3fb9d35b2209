"""Evidence of the gap: residuals, measurement noise, conditioning, the ``where`` cells, the per-run gap.

- Multiple-shooting residuals (:func:`shoot_parts`, :func:`shoot_loss`): per
  signal (vehicle speed, each axle's speed, each pressure when recorded) the
  robust loss ``log(1 + (e / tol)^2)`` averaged over the samples, tolerances
  :data:`TOL_V_KMH`, :data:`TOL_W_KMH`, :data:`TOL_P_KPA` (axles and
  pressures averaged within their group).  With a one-cycle horizon the same
  residuals are the equation errors of each sub-model on the recorded
  signals (each axle's torque balance from its recorded speed and pressure,
  the pressure response to the recorded command, the axle-to-vehicle speed
  ratio while rolling).
- The per-axle pattern (:func:`axle_bias`, :func:`axle_bias_loss`): per
  braking phase, each axle's mean speed residual with the vehicle's common
  mode removed, against its block standard error and :data:`TOL_BIAS_KMH`.
  Whatever acts on the whole vehicle (the unknown adhesion above all) drops
  out of it; an axle-dependent cause (normal loads, wheel radii, cleaning by
  the leading axles) does not.  The four groups (``v``, ``w``, ``p``, ``a``)
  are summed into the shooting loss.
- Whole-run EN 15595 metrics (:func:`en_terms`) of open-loop and closed-loop
  runs, turned into a loss with the same robust form over the EN limits
  (5 %, 3 km/h, 20 %).
- Conditioning (:func:`conditioning_weight`): how far a whole run's EN
  metrics move when nothing physical changes (dt halved, adhesion +-1 %, the
  rail's own adhesion noise), as the whole-run loss between the run and each
  probe; the whole-run terms of a run are weighted by
  ``1 / (1 + (spread / COND_TOL_LOSS)^2)``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from envs.model.params import KMH
from envs.runs.validation import DRY_LIMIT_PCT, distance_error_pct, theoretical_distance, validate

from .data import (  # noqa: F401  (the phase labels and their constants live in diagnosis.data)
    APPLY_MAX_S,
    LOW_SPEED_KMH,
    PHASES,
    SLIDE_OFF_PCT,
    SLIDE_ON_PCT,
    SPEED_BANDS,
    RunData,
    band_label,
    labels,
)

TOL_V_KMH = 0.5  # [km/h] vehicle-speed residual scale (radar noise 0.2 km/h, EN limit 3 km/h)
TOL_W_KMH = 1.0  # [km/h] axle-speed residual scale
TOL_P_KPA = 10.0  # [kPa] pressure residual scale
COND_TOL_PCT = 0.5  # [%] a probe that moves the EN metrics as much as this distance change gets weight 1/2
TOL_BIAS_KMH = 0.5  # [km/h] scale of a systematic per-axle bias of the axle-speed predictions
BIAS_BLOCK_S = 1.0  # [s] blocks for the standard error of a per-axle bias (one shooting horizon)
BIAS_MIN_BLOCKS = 3  # a phase needs this many blocks for its per-axle pattern to count


def rho(e: np.ndarray) -> np.ndarray:
    """Robust loss ``log(1 + e^2)`` of residuals ``e`` already divided by their tolerance."""
    return np.log1p(e * e)


def residuals(d: RunData, pred: dict, weighted: bool = True) -> dict:
    """Normalised residuals ``(model - recorded) / tol`` of one shooting prediction, per signal.

    With ``weighted`` and a run whose predictability is measured (``d.pred_sd``, :func:`predictability`),
    each sample's tolerance is ``sqrt(tol^2 + sd^2)``: evidence the model itself cannot predict
    (deep in a slide) counts by how predictable it is.
    """
    i = pred["idx"]
    sd = getattr(d, "pred_sd", None) if weighted else None

    def tol(key, t0):
        if sd is None or key not in sd:
            return t0
        s = sd[key][np.minimum(i, len(sd[key]) - 1)]
        return np.sqrt(t0 * t0 + s * s)

    out = {"v": (pred["v"] - d.v[i]) / KMH / tol("v", TOL_V_KMH), "w": (pred["w"] - d.w[i]) / KMH / tol("w", TOL_W_KMH)}
    if d.p is not None:
        out["p"] = (pred["p"] - d.p[i]) / 1e3 / tol("p", TOL_P_KPA)
    return out


PRED_SMOOTH_S = 0.5  # [s] window of the running mean of a run's predictability variance


def predictability(d: RunData, ref: dict, probes: list) -> dict:
    """How far the model's own shooting predictions of run ``d`` move when nothing known changes.

    ``ref``: the prediction of the fitted model; ``probes``: predictions of the same model with what
    is not known perturbed (another integration step, the rail's own noise, the restoration time, the
    adhesion level).  Per signal the root of the mean squared difference over the probes, smoothed by
    a running mean of the variance over :data:`PRED_SMOOTH_S`, on the run's whole grid (held beyond
    the last sample) [km/h, kPa]: the ``sd`` of :func:`residuals`.
    """
    i = ref["idx"]
    n = len(d.t)
    out = {}
    if len(i) == 0 or not probes:
        return out
    step = max(1, int(i[1] - i[0])) if len(i) > 1 else 1
    win = max(1, int(round(PRED_SMOOTH_S / (d.T_s * step))))
    for key, unit in (("v", KMH), ("w", KMH), ("p", 1e3)):
        if key == "p" and d.p is None:
            continue
        var = np.mean([((pr[key] - ref[key]) / unit) ** 2 for pr in probes], axis=0)
        var = (
            np.stack([_running_mean(c, win) for c in np.atleast_2d(var.T)], axis=-1)
            if var.ndim > 1
            else _running_mean(var, win)
        )
        grid = np.arange(n)
        if var.ndim == 1:
            out[key] = np.sqrt(np.interp(grid, i, var))
        else:
            out[key] = np.sqrt(np.stack([np.interp(grid, i, var[:, a]) for a in range(var.shape[1])], axis=1))
    return out


def _running_mean(x: np.ndarray, w: int) -> np.ndarray:
    if w <= 1 or len(x) < 2:
        return x
    k = np.ones(w) / w
    return np.convolve(x, k, mode="same") / np.convolve(np.ones_like(x), k, mode="same")


def shoot_loss(d: RunData, pred: dict) -> float:
    """The multiple-shooting loss of one run: the sum of its :func:`shoot_parts`."""
    if pred["idx"].size == 0:
        return 0.0
    return float(sum(shoot_parts(d, pred).values()))


def shoot_parts(d: RunData, pred: dict) -> dict:
    """The shooting loss of one run by evidence group.

    ``v``, ``w`` (axle speeds), ``p`` (pressures, when recorded): the mean robust loss of the
    residuals; ``a``: the per-axle pattern (:func:`axle_bias_loss`).
    """
    r = residuals(d, pred)
    out = {k: float(rho(e).mean()) if e.size else 0.0 for k, e in r.items()}
    # the per-axle pattern has its own scale (its block standard error): unweighted residuals
    ew = residuals(d, pred, weighted=False)["w"] if getattr(d, "pred_sd", None) else r["w"]
    out["a"] = axle_bias_loss(axle_bias(d, pred, ew))
    return out


def axle_bias(d: RunData, pred: dict, ew: np.ndarray | None = None) -> dict:
    """Per braking phase: each axle's mean speed residual with the vehicle's common mode removed.

    ``ew``: the normalised axle-speed residuals of ``pred`` (computed when not given).  Returns
    ``{phase: (c, se, share)}``: ``c[a]`` the mean over the phase's samples of axle ``a``'s residual
    minus the mean over the axles [in units of ``TOL_W_KMH``], ``se[a]`` its standard error from the
    means of the :data:`BIAS_BLOCK_S` blocks (shooting residuals are correlated within a horizon),
    ``share`` the phase's share of the run's samples.  Phases with fewer than
    :data:`BIAS_MIN_BLOCKS` blocks are left out.

    Anything that acts on the whole vehicle alike (the rail's adhesion level and profile, a brake
    demand, a coupler force) moves every axle's residual together and drops out of ``c``; an
    axle-dependent cause (normal loads under load transfer, wheel radii, the rail cleaned by the
    leading axles) leaves a systematic pattern in ``c`` that shows over a run while a slide's
    mistiming averages out.
    """
    if ew is None:
        ew = residuals(d, pred, weighted=False)["w"]
    i = pred["idx"]
    if ew.ndim != 2 or ew.shape[1] < 2 or len(i) == 0:
        return {}
    x = ew - ew.mean(axis=1, keepdims=True)
    out = {}
    for name, sel, inv, nb, share in _bias_index(d, i):
        xm = x[sel]
        cnt = np.bincount(inv, minlength=nb).astype(float)
        bm = np.stack([np.bincount(inv, weights=xm[:, a], minlength=nb) for a in range(x.shape[1])], axis=1)
        bm /= cnt[:, None]
        c = xm.mean(axis=0)
        se = bm.std(axis=0, ddof=1) / np.sqrt(nb)
        out[name] = (c, se, share)
    return out


def _bias_index(d: RunData, i: np.ndarray) -> list:
    """Per phase of the samples ``i`` of run ``d``: (name, sample indices, block of each, blocks, share); cached."""
    cache = d.__dict__.setdefault("_bias_cache", {})
    key = (len(i), int(i[0]), int(i[-1]))
    if key not in cache:
        phase = d.phase_labels()[0][i]
        blk = (i // max(1, int(round(BIAS_BLOCK_S / d.T_s)))).astype(np.int64)
        rows = []
        for ph in np.unique(phase):
            sel = np.flatnonzero(phase == ph)
            ub, inv = np.unique(blk[sel], return_inverse=True)
            if len(ub) >= BIAS_MIN_BLOCKS:
                rows.append((PHASES[int(ph)], sel, inv, len(ub), len(sel) / len(i)))
        cache[key] = rows
    return cache[key]


def axle_bias_loss(bias: dict) -> float:
    """Loss of a run's per-axle pattern: per phase the mean over axles of ``log(1 + c^2 / (tau^2 + se^2))``,
    weighted by the phase's share of the run (``tau`` = :data:`TOL_BIAS_KMH`; see :func:`axle_bias`)."""
    tau = TOL_BIAS_KMH / TOL_W_KMH
    tot = 0.0
    for c, se, share in bias.values():
        tot += share * float(np.mean(np.log1p(c * c / (tau * tau + se * se))))
    return tot


def noise_levels(d: RunData) -> dict:
    """Measurement-noise std of the recorded signals [m/s, Pa] from robust second differences."""

    def sd(x):
        x = np.asarray(x)
        dd = x[2:] - 2 * x[1:-1] + x[:-2]
        return float(np.median(np.abs(dd), axis=0).mean() / 0.6745 / np.sqrt(6.0)) if dd.size else 0.0

    # at the sensor grid of the model, resampled; use the raw recording where possible
    r = d.run
    out = {"v": sd(r.v_ms), "w": sd(r.v_axles_ms)}
    out["p"] = sd(r.p_pa) if r.p_pa is not None else None
    return out


def cell_contributions(d: RunData, pred: dict) -> dict:
    """Robust-loss sums per (signal, axle, speed band, phase) cell of one run's shooting residuals."""
    r = residuals(d, pred)
    phase, band = d.phase_labels()
    i = pred["idx"]
    ph, bd = phase[i], band[i]
    n = max(len(i), 1)
    out = {}

    def add(sig, axle, e):
        c = rho(e) / n
        for p in np.unique(ph):
            for b in np.unique(bd[ph == p]):
                m = (ph == p) & (bd == b)
                key = (sig, axle, band_label(int(b)), PHASES[int(p)])
                out[key] = out.get(key, 0.0) + float(c[m].sum())

    add("v", None, r["v"])
    nax = r["w"].shape[1]
    for a in range(nax):
        add(f"v{a + 1}", a + 1, r["w"][:, a] / nax)
    if "p" in r:
        for a in range(nax):
            add(f"p{a + 1}", a + 1, r["p"][:, a] / nax)
    return out


@lru_cache(maxsize=4096)
def _theory(veh, mode: str, v0_kmh: float, grad: float) -> float:
    return theoretical_distance(veh, mode, v0_kmh, grad)


def en_summary(real, sim) -> dict:
    """The EN 15595 validation metrics of ``sim`` against ``real`` (suite.md §4) that the diagnosis keeps.

    The dry-rail check (HIL-bench 2020 §5.1.1) is that of :func:`envs.runs.validation.validate` with the
    theoretical distance of each test computed once.
    """
    m = validate(real, sim, dry=False)
    meta = real.meta
    if meta.condition == "dry" and meta.kind == "stop":
        s_th = _theory(meta.vehicle_params(), meta.brake_mode, float(meta.v0_kmh), float(meta.gradient_permille))
        dry_ok = distance_error_pct(s_th, m["distance_sim_m"]) < DRY_LIMIT_PCT
        m["validated"] = bool(m["validated"] and dry_ok)
    as_err = [e for e in m["as_error_checked_pct"] if e is not None]
    return {
        "distance_error_pct": float(m["distance_error_pct"]),
        "speed_error_max_kmh": float(m["speed_error_max_kmh"]),
        "as_error_pct": float(np.mean(as_err)) if as_err else 0.0,
        "validated": bool(m["validated"]),
        "distance_sim_m": float(m["distance_sim_m"]),
        "distance_real_m": float(m["distance_real_m"]),
    }


def en_terms(s: dict) -> float:
    """Whole-run loss of one EN summary: robust over the EN limits (5 %, 3 km/h, 20 %; AS at half weight)."""
    return float(
        np.log1p((s["distance_error_pct"] / 5.0) ** 2)
        + np.log1p((s["speed_error_max_kmh"] / 3.0) ** 2)
        + 0.5 * np.log1p((s["as_error_pct"] / 20.0) ** 2)
    )


#: the whole-run loss (:func:`en_terms`) of a distance error of :data:`COND_TOL_PCT` alone
COND_TOL_LOSS = float(np.log1p((COND_TOL_PCT / 5.0) ** 2))


def conditioning_weight(spread_loss: float) -> float:
    """Weight of a run's whole-run evidence from its conditioning (module doc).

    ``spread_loss``: the largest whole-run loss (:func:`en_terms`) between the run and its probes
    (the same run with ``dt`` halved, the adhesion scaled by 1.01 and 0.99, and on the rail's own
    adhesion noise); ``1 / (1 + (spread_loss / COND_TOL_LOSS)^2)``: a probe that moves the EN metrics
    as much as a 0.5 % change of the stopping distance gives weight 1/2.
    """
    return float(1.0 / (1.0 + (spread_loss / COND_TOL_LOSS) ** 2))
