"""The env's observation: what a WSP ECU has (model.md §10), scaled to about [-1, 1].

One numba function, :func:`write_obs`, writes the observations of a batch of
vehicles straight from the plant's arrays into a preallocated float32 buffer,
so the single env and the vector env produce the same numbers and a step
allocates nothing.

Layout (``n`` axles, history length ``H``, newest cycle first).  One *block*
of ``6 n + 3`` values per cycle:

=====================  ==========  ===================================  ==========  =============
slice of a block       quantity    definition                           unit        scaled, bounds
=====================  ==========  ===================================  ==========  =============
``[0n, 1n)``           v_i         measured axle speed                  m/s         / V_s, [-0.1, 1.5]
``[1n, 2n)``           a_i         axle acceleration over the cycle     m/s^2       / 10, [-5, 5]
``[2n, 3n)``           s_i         (v_ref - v_i) / max(v_ref, 0.5)      1           [-1, 1]
``[3n, 4n)``           sigma_i     v_ref - v_i                          km/h        / 30, [-6, 6]
``[4n, 5n)``           k_i         last commanded level (-3..3)         1           / 3, [-1, 1]
``[5n, 6n)``           phase_i     pattern phase (0..2)                 1           / 2, [0, 1]
``6n``                 v_ref       ECU reference speed                  m/s         / V_s, [-0.1, 1.5]
``6n + 1``             demand      p_in / p_max                         1           [0, 1]
``6n + 2``             t           time since brake onset               s           / 100, [0, 10]
=====================  ==========  ===================================  ==========  =============

``V_s = 1.1 * V_max`` of the preset (the highest v0 the env draws).  Block
``j`` (``j = 0 .. H-1``) sits at ``[j B, (j+1) B)`` with ``B = 6 n + 3`` and is
the ECU view ``j`` cycles ago; at brake onset every block is the onset view.
``obs_mode="privileged"`` appends ``4 n + 1`` true values of the current cycle
after the ``H`` blocks:

=====================  ==========  ===================================  ==========  =============
slice after blocks     quantity    definition                           unit        scaled, bounds
=====================  ==========  ===================================  ==========  =============
``0``                  v           true vehicle speed                   m/s         / V_s, [-0.1, 1.5]
``[1, 1+n)``           s_true_i    (v - omega_i r) / max(v, 0.5)        1           [-1, 1]
``[1+n, 1+2n)``        psi_i       adhesion coefficient used            1           / 0.4, [-2.5, 2.5]
``[1+2n, 1+3n)``       mu_i        friction coefficient seen            1           / 0.4, [0, 2.5]
``[1+3n, 1+4n)``       p_i         brake-cylinder pressure              Pa          / p_max(R), [0, 1.5]
=====================  ==========  ===================================  ==========  =============

Every value is clipped to its bounds, so the observation always lies in the
space.  At brake onset the true slides and ``psi`` are 0 and ``mu`` is the
contaminated rail's ``mu_min`` under each axle.

>>> import numpy as np
>>> low, high = bounds(4, history=2, privileged=True)
>>> low.shape, float(high[-1])
((71,), 1.5)
"""

from __future__ import annotations

import numpy as np
from numba import njit

from envs.model import jit_cache  # before any @njit: the cache's stamp covers every source
from envs.model.layout import (
    OA_MU,
    OA_PSI,
    OA_SLIDE,
    P_DT,
    P_PMAX,
    SA_ACC,
    SA_LEVEL,
    SA_P,
    SA_PHASE,
    SA_VS,
    SV_PIN,
    SV_STEP,
    SV_V,
    SV_VREF,
)

V_EPS = 0.5  # [m/s] floor of the speed in the relative slide (model.md §6)
ACC_SCALE = 10.0  # [m/s^2]
SIGMA_SCALE_KMH = 30.0  # [km/h]
T_SCALE = 100.0  # [s]
MU_SCALE = 0.4  # [-]
N_AXLE_FEATURES = 6
N_GLOBAL_FEATURES = 3

# (low, high) of each per-axle feature, then of each global feature, then privileged ones.
_AXLE_BOUNDS = ((-0.1, 1.5), (-5.0, 5.0), (-1.0, 1.0), (-6.0, 6.0), (-1.0, 1.0), (0.0, 1.0))
_GLOBAL_BOUNDS = ((-0.1, 1.5), (0.0, 1.0), (0.0, 10.0))
_PRIV_BOUNDS = ((-0.1, 1.5),)  # v; then per axle: slide, psi, mu, pressure
_PRIV_AXLE_BOUNDS = ((-1.0, 1.0), (-2.5, 2.5), (0.0, 2.5), (0.0, 1.5))


def block_size(n_axles: int) -> int:
    """Values per history block: ``6 n + 3``."""
    return N_AXLE_FEATURES * n_axles + N_GLOBAL_FEATURES


def obs_size(n_axles: int, history: int = 1, privileged: bool = False) -> int:
    """Length of the observation vector."""
    return history * block_size(n_axles) + (4 * n_axles + 1 if privileged else 0)


def bounds(n_axles: int, history: int = 1, privileged: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` float32 bounds of the observation (see the module's table)."""
    lo, hi = [], []
    for a, b in _AXLE_BOUNDS:
        lo += [a] * n_axles
        hi += [b] * n_axles
    for a, b in _GLOBAL_BOUNDS:
        lo.append(a)
        hi.append(b)
    lo, hi = lo * history, hi * history
    if privileged:
        lo.append(_PRIV_BOUNDS[0][0])
        hi.append(_PRIV_BOUNDS[0][1])
        for a, b in _PRIV_AXLE_BOUNDS:
            lo += [a] * n_axles
            hi += [b] * n_axles
    return np.array(lo, dtype=np.float32), np.array(hi, dtype=np.float32)


def names(n_axles: int, history: int = 1, privileged: bool = False) -> list[str]:
    """Name every entry of the observation vector (``"v_meas[2]@-1"``: axle 2, one cycle ago)."""
    out = []
    for j in range(history):
        tag = "" if j == 0 else f"@-{j}"
        for f in ("v_meas", "acc", "slide_ref", "sigma_kmh", "level", "phase"):
            out += [f"{f}[{i}]{tag}" for i in range(n_axles)]
        out += [f"v_ref{tag}", f"demand{tag}", f"t{tag}"]
    if privileged:
        out.append("v_true")
        for f in ("slide_true", "psi", "mu", "pressure"):
            out += [f"{f}[{i}]" for i in range(n_axles)]
    return out


@njit(cache=True, inline="always")
def _clip(x, lo, hi):
    return min(max(x, lo), hi)


@njit(**jit_cache.INLINED)
def _ecu_blocks(out, r, fill, history, nax, vref, X, k, f_vs, f_acc, f_level, f_phase, demand, t, v_scale):
    """One vehicle's ECU blocks in ``out[r]``: shift the history (or, at ``fill``, copy the new block into every slot).

    The axles' speeds, accelerations, levels and phases are ``X[f_vs, k]``, ``X[f_acc, k]``, ... (the
    plant's ``SA`` for the env); ``demand`` = p_in / p_max; ``t`` [s].  The one copy of the ECU part of
    the observation: :func:`write_obs` (the env, from the plant's state) and :func:`write_obs_ecu` (a
    policy, from the ECU's view) both come here.  Everything is indexed, nothing sliced: a row's view
    (``out[r]``, ``X[f, k]``) costs two atomic reference counts, together five times the block's own
    work (0.48 against 0.09 ms for 4096 rows) and, in the vector env's two threads, on one shared count.
    """
    B = 6 * nax + 3
    if not fill:
        for j in range((history - 1) * B - 1, -1, -1):  # shift, newest block first
            out[r, j + B] = out[r, j]
    inv_ref = 1.0 / max(vref, 0.5)
    for i in range(nax):
        vi = X[f_vs, k, i]
        sig = vref - vi
        out[r, i] = _clip(vi / v_scale, -0.1, 1.5)
        out[r, nax + i] = _clip(X[f_acc, k, i] / 10.0, -5.0, 5.0)
        out[r, 2 * nax + i] = _clip(sig * inv_ref, -1.0, 1.0)
        out[r, 3 * nax + i] = _clip(sig * (3.6 / 30.0), -6.0, 6.0)
        out[r, 4 * nax + i] = X[f_level, k, i] / 3.0
        out[r, 5 * nax + i] = X[f_phase, k, i] / 2.0
    g = 6 * nax
    out[r, g] = _clip(vref / v_scale, -0.1, 1.5)
    out[r, g + 1] = _clip(demand, 0.0, 1.0)
    out[r, g + 2] = _clip(t / 100.0, 0.0, 10.0)
    if fill:
        for j in range(1, history):
            for q in range(B):
                out[r, j * B + q] = out[r, q]


@njit(**jit_cache.CALLED)
def write_obs(P, SV, SA, OA, rows, fill, history, privileged, v_scale, p_scale, out):
    """Write the observation of every vehicle ``k`` with ``rows[k]`` into ``out[k]``.

    ``fill[k]`` (a reset) writes the current block into every history slot;
    otherwise the history shifts by one block first.
    """
    for k in range(SA.shape[1]):
        if rows[k]:
            obs_row(k, P, SV, SA, OA, fill[k], history, privileged, v_scale, p_scale, out)


@njit(**jit_cache.INLINED)
def obs_row(k, P, SV, SA, OA, fill, history, privileged, v_scale, p_scale, out):
    """Vehicle ``k``'s observation into ``out[k]`` (:func:`write_obs`'s row; the vector env's step calls it too)."""
    nax = SA.shape[2]
    B = 6 * nax + 3
    _ecu_blocks(
        out,
        k,
        fill,
        history,
        nax,
        SV[k, SV_VREF],
        SA,
        k,
        SA_VS,
        SA_ACC,
        SA_LEVEL,
        SA_PHASE,
        SV[k, SV_PIN] / P[k, P_PMAX],
        SV[k, SV_STEP] * P[k, P_DT],
        v_scale,
    )
    if privileged:
        b = history * B
        v = SV[k, SV_V]
        out[k, b] = _clip(v / v_scale, -0.1, 1.5)
        for i in range(nax):
            out[k, b + 1 + i] = _clip(OA[OA_SLIDE, k, i], -1.0, 1.0)
            out[k, b + 1 + nax + i] = _clip(OA[OA_PSI, k, i] / 0.4, -2.5, 2.5)
            out[k, b + 1 + 2 * nax + i] = _clip(OA[OA_MU, k, i] / 0.4, 0.0, 2.5)
            out[k, b + 1 + 3 * nax + i] = _clip(SA[SA_P, k, i] / p_scale, 0.0, 1.5)


@njit(**jit_cache.CALLED)
def write_obs_ecu(v_ref, v_meas, acc, level, phase, demand, t, fill, history, v_scale, out):
    """The ``ecu`` observation of every vehicle from what its ECU sees (:class:`envs.model.ecu.EcuObs`).

    ``v_ref`` [m/s] ``(n,)``, ``v_meas`` [m/s] ``(n, n_axles)``, ``acc`` [m/s^2], ``level``, ``phase``,
    ``demand`` = p_in / p_max ``(n,)``, ``t`` [s] ``(n,)``; ``fill`` as in :func:`write_obs`.  The same
    numbers as :func:`write_obs` on the plant that shows this view (a policy outside the env, the
    loader of :mod:`agents.policy`, builds its input here).
    """
    n, nax = v_meas.shape
    X = np.empty((4, n, nax))  # the axles' values as the plant's SA holds them: fields 0..3
    X[0], X[1], X[2], X[3] = v_meas, acc, level, phase
    for k in range(n):
        _ecu_blocks(out, k, fill[k], history, nax, v_ref[k], X, k, 0, 1, 2, 3, demand[k], t[k], v_scale)
