"""The plant kernel: advance N vehicles by one ECU cycle (model.md §1-11).

Pure numba, no gymnasium.  One kernel serves the single env (N = 1), the
vector env, the suite runner and the replay: :func:`step_cycle` integrates
``n_c = T_c / dt`` physics steps per vehicle and writes the ECU's view, the
privileged values and the per-cycle increments of the run metrics.  Array
layout and indices: :mod:`envs.layout`.

Integration (why it is stable down to standstill at dt = 1 ms):

- pressures: the exact exponential update over ``dt`` with ``p_in`` held
  at its mid-step value (model.md §3; the mid-step value makes the fill
  second-order accurate in ``dt``);
- wheels: semi-implicit Euler, the adhesion force linearised in ``omega``
  (only its stabilising slope ``max(dF/dw, 0)`` enters, so the unstable side
  of the creep curve is integrated explicitly and cannot blow up); the
  vehicle speed change of the same step enters the linearisation too, so the
  wheel sees the slip it will have at the end of the step;
- vehicle: explicit Euler (its rate ``n dF/dw / m`` is far below ``1/dt``);
- energies and positions with the step-mean speeds, so the energy balance
  closes to the linearisation error.

Speed: vehicles are processed in blocks of up to :data:`BLOCK`; at the start
of a cycle a block's state is copied into axle-major scratch arrays so that
every physics step runs branch-free loops over the block's vehicles, which
LLVM vectorises.  ``exp`` and ``atan`` in those loops are the polynomial
:func:`exp_neg` and :func:`atan_pos` (libm calls do not vectorise); their
errors are below 3e-12 (relative) and 1e-14 (absolute).  Results of a vehicle
do not depend on the block it is in: every operation is element-wise.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .layout import (AX_D, AX_Q, FX, LOCK_SPEED, LOCK_VEH_SPEED, NOA, NOV, OA_AIR, OA_DVMAX,
                     OA_EBRAKE, OA_ESLIDE, OA_MU, OA_NVENT, OA_PSI, OA_SLIDE, OA_TLOCK,
                     OA_TLOCK30, OA_WDON, OV_DX, OV_EGRAD, OV_ERES, OV_NTR, P_AACC, P_ADEC,
                     P_AK, P_APOL, P_C0, P_C1, P_C2, P_CEPS, P_DRAG, P_DRAG_T, P_DT, P_DXC,
                     P_ELIM, P_EMIN, P_ETA, P_FF, P_GRAD, P_IP, P_J, P_M, P_MUDEF, P_MUMAX,
                     P_MUP, P_NAMP, P_NC, P_ND, P_NS, P_NSEG, P_NV, P_PMAX, P_R, P_RB,
                     P_TAU_IN, P_TF, P_TREST, P_TV, P_TWD, P_V0, P_VC, P_VEPS, P_WDREL, RING,
                     SA_ACC, SA_ARC, SA_CELL, SA_DEP, SA_EOTH, SA_EOWN, SA_LEVEL, SA_MUC, SA_N,
                     SA_OM, SA_P, SA_PHASE, SA_SLOT, SA_TNOF, SA_VALVE, SA_VPREV, SA_VS, SA_WD,
                     STOP_SPEED, SV_DONE, SV_PIN, SV_STEP, SV_TSTOP, SV_V, SV_VREF, SV_X,
                     SV_XSTOP, TR_FIXED, TR_V, TR_X)
from .params import G_ACC, P_ATM
from .rail import MU_FLOOR, N_FOURIER

FX_RECOVERY = FX["adhesion_recovery"]
FX_HYST = FX["lever_hysteresis"]

TWO_OVER_PI = 2.0 / math.pi
NO_CELL = -1.0e18  # ring-buffer id of a slot that holds no cell yet
BLOCK = 64  # vehicles per block of the vectorised loops

_JIT = dict(cache=True, error_model="numpy")  # no fastmath: vector and scalar paths must agree bit for bit

# Taylor coefficients 1/n! and (-1)^n/(2n+1) of the polynomial exp and atan.
_E = (1.0, 1.0, 0.5, 0.16666666666666666, 0.041666666666666664, 0.008333333333333333,
      0.001388888888888889, 0.0001984126984126984, 2.48015873015873e-05, 2.7557319223985893e-06,
      2.755731922398589e-07, 2.505210838544172e-08, 2.08767569878681e-09, 1.6059043836821613e-10)
_A = (1.0, -0.3333333333333333, 0.2, -0.14285714285714285, 0.1111111111111111,
      -0.09090909090909091, 0.07692307692307693, -0.06666666666666667, 0.058823529411764705,
      -0.05263157894736842, 0.047619047619047616, -0.043478260869565216, 0.04,
      -0.037037037037037035, 0.034482758620689655, -0.03225806451612903)
_TAN_PI_8 = math.tan(math.pi / 8.0)
_TAN_3PI_8 = math.tan(3.0 * math.pi / 8.0)


@njit(inline="always", **_JIT)
def exp_neg(y):
    """``exp(-y)`` for ``y >= 0`` (``exp(-40)`` below that): Taylor of ``exp(-y/64)``, squared 6 times."""
    z = -min(y, 40.0) * (1.0 / 64.0)
    p = _E[13]
    p = p * z + _E[12]
    p = p * z + _E[11]
    p = p * z + _E[10]
    p = p * z + _E[9]
    p = p * z + _E[8]
    p = p * z + _E[7]
    p = p * z + _E[6]
    p = p * z + _E[5]
    p = p * z + _E[4]
    p = p * z + _E[3]
    p = p * z + _E[2]
    p = p * z + _E[1]
    p = p * z + _E[0]
    for _ in range(6):
        p = p * p
    return p


@njit(inline="always", **_JIT)
def atan_pos(x):
    """``atan(x)`` for ``x >= 0``: reduced to ``|b| <= tan(pi/8)`` and a Taylor series there.

    ``atan(x) = pi/2 + atan(-1/x)`` above ``tan(3 pi/8)``, ``pi/4 + atan((x-1)/(x+1))``
    above ``tan(pi/8)``: one division whichever branch.
    """
    hi = x > _TAN_3PI_8
    mid = x > _TAN_PI_8
    num = -1.0 if hi else (x - 1.0 if mid else x)
    den = x if hi else (x + 1.0 if mid else 1.0)
    b = num / den
    b2 = b * b
    p = _A[15]
    p = p * b2 + _A[14]
    p = p * b2 + _A[13]
    p = p * b2 + _A[12]
    p = p * b2 + _A[11]
    p = p * b2 + _A[10]
    p = p * b2 + _A[9]
    p = p * b2 + _A[8]
    p = p * b2 + _A[7]
    p = p * b2 + _A[6]
    p = p * b2 + _A[5]
    p = p * b2 + _A[4]
    p = p * b2 + _A[3]
    p = p * b2 + _A[2]
    p = p * b2 + _A[1]
    p = p * b2 + _A[0]
    return b * p + (0.5 * math.pi if hi else (0.25 * math.pi if mid else 0.0))


@njit(inline="always", **_JIT)
def polach(w, inv_vv, mu, Q, c_eps, A):
    """Adhesion coefficient ``psi`` and ``d(psi Q)/dw`` [N s/m] at slip velocity ``w``.

    Polach (2005), seed 000 eq. 8, with the shape parameters of model.md §6
    linear in ``mu`` between the wet and dry sets.  ``inv_vv = 1 / max(v, v_eps)``.
    """
    s = w * inv_vv
    aw = abs(w)
    a_s = abs(s)
    kA = min(max(2.8 * mu - 0.54, 0.30), 1.00)
    kS = min(max(1.2 * mu - 0.26, 0.10), 0.40)
    B = min(max(1.6 * mu - 0.28, 0.20), 0.60)
    ex = exp_neg(B * aw)
    f = mu * ((1.0 - A) * ex + A)
    fp = -mu * (1.0 - A) * B * ex  # df/d|w|
    inv_qf = 1.0 / (Q * f)
    eps = c_eps * a_s * inv_qf
    ke = kA * eps
    inv_ke2 = 1.0 / (1.0 + ke * ke)
    ks = kS * eps
    g = ke * inv_ke2 + atan_pos(ks)
    gp = kA * (1.0 - ke * ke) * inv_ke2 * inv_ke2 + kS / (1.0 + ks * ks)
    sgn = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
    psi = sgn * TWO_OVER_PI * f * g
    deps = c_eps * inv_qf * inv_vv - eps * fp * Q * inv_qf  # d eps / d|w|
    dF = Q * TWO_OVER_PI * (fp * g + f * gp * deps)
    return psi, dF


@njit(**_JIT)
def mu_profile(x, Pk, SEGk, FOUk):
    """``mu_min`` of the contamination description at rail position ``x`` [m] (envs.rail)."""
    mu = Pk[P_MUDEF]
    for j in range(int(Pk[P_NSEG])):
        if x >= SEGk[j, 0] and x < SEGk[j, 1]:
            mu = SEGk[j, 2]
    amp = Pk[P_NAMP]
    if amp > 0.0:
        acc = 0.0
        for j in range(N_FOURIER):
            acc += math.cos(FOUk[j, 0] * x + FOUk[j, 1])
        mu *= 1.0 + amp * acc
    hi = max(Pk[P_MUMAX], mu)
    return min(max(mu, MU_FLOOR), hi)


@njit(inline="always", **_JIT)
def cleaned_mu(mu_min, mu_max, E, E_min, inv_dE):
    """Energetic cleaning law, seed 004 eq. 5 (model.md §7); ``inv_dE = 1 / (E_lim - E_min)``."""
    z = min(max((E - E_min) * inv_dE, 0.0), 1.0)
    return mu_min + (mu_max - mu_min) * z


@njit(inline="always", **_JIT)
def clamp_force(N_prev, p, A_k, F_f, n_apply, n_release, hysteresis):
    """Clamping force [N] after pressure ``p`` [Pa] (model.md §5, seed 002 eqs. 5-6).

    Piston force ``F_c = max(0, p A_k - F_f)``; with ``hysteresis`` the force
    moves only when pushed by the apply ray ``F_c * n_apply`` or the release
    ray ``F_c * n_release`` (play operator), else it is the apply ray.
    """
    Fc = max(0.0, p * A_k - F_f)
    n_app = Fc * n_apply
    n_hyst = min(max(N_prev, n_app), Fc * n_release)
    return n_hyst if hysteresis > 0.0 else n_app


@njit(inline="always", **_JIT)
def valve_state(level, phase):
    """Valve state (1 F, 0 H, -1 V) of ``level``'s pattern at slot ``phase`` (model.md §4).

    P3 F; P2 F H; P1 F H H; H H; U1 V H H; U2 V H; U3 V.
    """
    sgn = 1.0 if level > 0.0 else (-1.0 if level < 0.0 else 0.0)
    return sgn if (phase == 0.0 or abs(level) == 3.0) else 0.0


@njit(inline="always", **_JIT)
def pattern_len(level):
    """Slots in ``level``'s pattern: 1 for P3, H, U3; 2 for P2, U2; 3 for P1, U1."""
    a = abs(level)
    return 3.0 if a == 1.0 else (2.0 if a == 2.0 else 1.0)


@njit(parallel=True, **_JIT)
def reset_vehicles(P, AX, SEG, FOU, SV, SA, RE, RT, RC, mask):
    """Put every vehicle ``k`` with ``mask[k]`` at brake onset (t = 0, v = v0, all samples v0)."""
    N, nax = AX.shape[0], AX.shape[1]
    for k in prange(N):
        if not mask[k]:
            continue
        v0 = P[k, P_V0]
        SV[k, :] = 0.0
        SV[k, SV_V] = v0
        SV[k, SV_VREF] = v0
        r = P[k, P_R]
        dxc = P[k, P_DXC]
        for i in range(nax):
            for f in range(SA.shape[0]):
                SA[f, k, i] = 0.0
            SA[SA_OM, k, i] = v0 / r
            SA[SA_VS, k, i] = v0
            SA[SA_VPREV, k, i] = v0
            SA[SA_LEVEL, k, i] = 3.0
            SA[SA_VALVE, k, i] = 1.0
            c = math.floor(-AX[k, i, AX_D] / dxc)
            SA[SA_CELL, k, i] = c
            SA[SA_MUC, k, i] = mu_profile((c + 0.5) * dxc, P[k], SEG[k], FOU[k])
        for j in range(RE.shape[1]):
            RE[k, j] = 0.0
            RT[k, j] = 0.0
            RC[k, j] = NO_CELL


# Scratch of one block, flat so that every access in a loop over the block's
# vehicles j is ``base + constant + j``: LLVM then proves the accesses
# independent and vectorises without runtime alias checks.  Per-axle fields
# (state copied from SA, temporaries, accumulated outputs) live at
# ``W[i * NWB + W_f + j]``, per-vehicle fields at ``U[U_f + j]``.
(W_OM, W_P, W_N, W_EOWN, W_EOTH, W_DEP, W_ARC, W_TNOF, W_WD, W_LEVEL, W_PHASE, W_SLOT,
 W_CELL, W_MUC, W_VALVE, W_VS, W_Q, W_D, W_F0, W_KK, W_MB, W_PSI, W_MU, W_AIR, W_ESL, W_EBR,
 W_TL, W_TL30, W_NV, W_WDON, W_DVMAX, W_SL) = (f * BLOCK for f in range(32))
NW = 32
NWB = NW * BLOCK  # scratch floats per axle
(U_X, U_V, U_PIN, U_ACT, U_SUMF, U_VNEW, U_M, U_R, U_J, U_AF, U_AV, U_AIN, U_DEC, U_OWNG,
 U_PMAX, U_AK, U_FF, U_NAPP, U_NREL, U_TQ, U_AIRG, U_CEPS, U_VEPS, U_A, U_EMIN, U_ELIM, U_DXC,
 U_MUMAX, U_C0, U_C1, U_C2, U_FGRAD, U_TWD, U_WDREL, U_REC, U_HYST, U_DRAG, U_DRAGN, U_TREST,
 U_ERES, U_EGRAD, U_DX, U_NTR, U_STEP, U_IM, U_JDT, U_IVV, U_IDE, U_IDX, U_AINH) = (
    f * BLOCK for f in range(50))
NU = 50  # U_IM 1/m, U_JDT J/dt, U_IVV 1/max(v, v_eps), U_IDE 1/(E_lim - E_min), U_IDX 1/dx_c,
#          U_AINH exp(-dt / (2 tau_in))

_SA_TO_W = ((SA_OM, W_OM), (SA_P, W_P), (SA_N, W_N), (SA_EOWN, W_EOWN), (SA_EOTH, W_EOTH),
            (SA_DEP, W_DEP), (SA_ARC, W_ARC), (SA_TNOF, W_TNOF), (SA_WD, W_WD), (SA_LEVEL, W_LEVEL),
            (SA_PHASE, W_PHASE), (SA_SLOT, W_SLOT), (SA_CELL, W_CELL), (SA_MUC, W_MUC),
            (SA_VALVE, W_VALVE), (SA_VS, W_VS))
_W_TO_OA = ((W_SL, OA_SLIDE), (W_PSI, OA_PSI), (W_MU, OA_MU), (W_AIR, OA_AIR), (W_ESL, OA_ESLIDE),
            (W_EBR, OA_EBRAKE), (W_TL, OA_TLOCK), (W_TL30, OA_TLOCK30), (W_NV, OA_NVENT),
            (W_WDON, OA_WDON), (W_DVMAX, OA_DVMAX))


@njit(inline="always", **_JIT)
def _load_block(k0, nb, P, AX, SV, SA, levels, W, U):
    """Copy a block's state into the scratch, derive per-vehicle constants, apply the levels."""
    nax = AX.shape[1]
    for j in range(nb):
        k = k0 + j
        Pk = P[k]
        dt = Pk[P_DT]
        U[U_X + j], U[U_V + j], U[U_PIN + j] = SV[k, SV_X], SV[k, SV_V], SV[k, SV_PIN]
        U[U_ACT + j] = 0.0 if SV[k, SV_DONE] > 0.0 else 1.0
        U[U_M + j], U[U_R + j], U[U_J + j] = Pk[P_M], Pk[P_R], Pk[P_J]
        U[U_AF + j] = math.exp(-dt / Pk[P_TF])
        U[U_AV + j] = math.exp(-dt / Pk[P_TV])
        U[U_AIN + j] = math.exp(-dt / Pk[P_TAU_IN])
        U[U_AINH + j] = math.exp(-0.5 * dt / Pk[P_TAU_IN])
        dec = math.exp(-dt / Pk[P_TREST])
        U[U_DEC + j] = dec
        U[U_OWNG + j] = Pk[P_TREST] * (1.0 - dec)  # [s] E_own's response to e held over dt
        U[U_PMAX + j], U[U_AK + j], U[U_FF + j] = Pk[P_PMAX], Pk[P_AK], Pk[P_FF]
        U[U_NAPP + j] = Pk[P_ETA] * Pk[P_IP]
        U[U_NREL + j] = (2.0 - Pk[P_ETA]) * Pk[P_IP]
        U[U_TQ + j] = Pk[P_ND] * Pk[P_MUP] * Pk[P_RB]
        U[U_AIRG + j] = Pk[P_VC] / P_ATM  # [NL/Pa]
        U[U_CEPS + j], U[U_VEPS + j], U[U_A + j] = Pk[P_CEPS], Pk[P_VEPS], Pk[P_APOL]
        U[U_EMIN + j], U[U_ELIM + j], U[U_DXC + j] = Pk[P_EMIN], Pk[P_ELIM], Pk[P_DXC]
        U[U_MUMAX + j] = Pk[P_MUMAX]
        U[U_C0 + j], U[U_C1 + j], U[U_C2 + j] = Pk[P_C0], Pk[P_C1], Pk[P_C2]
        U[U_FGRAD + j] = Pk[P_M] * G_ACC * Pk[P_GRAD]
        U[U_TWD + j], U[U_WDREL + j] = Pk[P_TWD], Pk[P_WDREL]
        U[U_REC + j] = Pk[FX_RECOVERY]
        U[U_HYST + j] = Pk[FX_HYST]
        U[U_DRAG + j] = Pk[P_DRAG]
        U[U_DRAGN + j] = Pk[P_DRAG_T] / dt - 0.5
        U[U_TREST + j] = Pk[P_TREST]
        U[U_ERES + j] = U[U_EGRAD + j] = U[U_DX + j] = U[U_NTR + j] = 0.0
        U[U_STEP + j] = SV[k, SV_STEP]
        U[U_IM + j] = 1.0 / Pk[P_M]
        U[U_JDT + j] = Pk[P_J] / dt
        U[U_IDE + j] = 1.0 / (Pk[P_ELIM] - Pk[P_EMIN])
        U[U_IDX + j] = 1.0 / Pk[P_DXC]
        for i in range(nax):
            o = i * NWB
            for f_sa, f_w in _SA_TO_W:
                W[o + f_w + j] = SA[f_sa, k, i]
            W[o + W_Q + j] = AX[k, i, AX_Q]
            W[o + W_D + j] = AX[k, i, AX_D]
            for f_w, _ in _W_TO_OA:
                W[o + f_w + j] = 0.0
            lv = float(levels[k, i])
            if lv != W[o + W_LEVEL + j] and U[U_ACT + j] > 0.0:  # a new level restarts its pattern
                W[o + W_LEVEL + j] = lv
                W[o + W_PHASE + j] = 0.0
                W[o + W_SLOT + j] = 0.0


@njit(inline="always", **_JIT)
def _store_block(k0, nb, SV, SA, OV, OA, W, U, nax):
    """Write a block's scratch back into the state and output arrays."""
    for j in range(nb):
        k = k0 + j
        SV[k, SV_X], SV[k, SV_V], SV[k, SV_PIN] = U[U_X + j], U[U_V + j], U[U_PIN + j]
        SV[k, SV_STEP] = U[U_STEP + j]
        OV[k, OV_DX], OV[k, OV_ERES], OV[k, OV_EGRAD] = U[U_DX + j], U[U_ERES + j], U[U_EGRAD + j]
        OV[k, OV_NTR] = U[U_NTR + j]
        for i in range(nax):
            o = i * NWB
            for f_sa, f_w in _SA_TO_W:
                SA[f_sa, k, i] = W[o + f_w + j]
            for f_w, f_oa in _W_TO_OA:
                OA[f_oa, k, i] = W[o + f_w + j]


@njit(inline="always", **_JIT)
def _physics_step(nb, nax, dt, nv, W, U):
    """One physics step ``dt`` of a block (branch-free loops over its vehicles)."""
    for j in range(nb):
        U[U_SUMF + j] = 0.0
        U[U_IVV + j] = 1.0 / max(U[U_V + j], U[U_VEPS + j])
    # --- valves, cylinders, clamp, adhesion at the start of the step ---
    for i in range(nax):
        o = i * NWB
        for j in range(nb):
            act = U[U_ACT + j] > 0.0
            level, slot = W[o + W_LEVEL + j], W[o + W_SLOT + j]
            new_slot = slot == 0.0
            st = valve_state(level, W[o + W_PHASE + j])
            valve = st if new_slot else W[o + W_VALVE + j]
            W[o + W_VALVE + j] = valve
            W[o + W_NV + j] += 1.0 if (new_slot and st < 0.0 and act) else 0.0
            wd = 1.0 if (W[o + W_TNOF + j] > U[U_TWD + j] or W[o + W_WD + j] > 0.0) else 0.0  # EN 15595 §5.1.4
            state = 1.0 if wd > 0.0 else valve
            p_old = W[o + W_P + j]
            p_in = U[U_PMAX + j] - (U[U_PMAX + j] - U[U_PIN + j]) * U[U_AINH + j]  # held at mid-step
            p_new = (p_in + (p_old - p_in) * U[U_AF + j]) if state > 0.0 else (
                p_old * U[U_AV + j] if state < 0.0 else p_old)
            p_new = p_new if act else p_old
            W[o + W_TNOF + j] = 0.0 if state > 0.0 else W[o + W_TNOF + j] + dt
            W[o + W_WDON + j] = max(W[o + W_WDON + j], wd)
            W[o + W_WD + j] = 0.0 if p_new >= U[U_WDREL + j] * p_in else wd
            W[o + W_AIR + j] += max(p_new - p_old, 0.0) * U[U_AIRG + j]
            W[o + W_P + j] = p_new
            Ncl = clamp_force(W[o + W_N + j], p_new, U[U_AK + j], U[U_FF + j], U[U_NAPP + j],
                              U[U_NREL + j], U[U_HYST + j])
            W[o + W_N + j] = Ncl
            W[o + W_MB + j] = Ncl * U[U_TQ + j]  # seed 002 eq. 7
            muc = W[o + W_MUC + j]
            mu_hi = max(U[U_MUMAX + j], muc)
            mu_rec = cleaned_mu(muc, mu_hi, W[o + W_EOWN + j] + W[o + W_EOTH + j], U[U_EMIN + j],
                                U[U_IDE + j])
            mu = mu_rec if U[U_REC + j] > 0.0 else muc
            Q = W[o + W_Q + j]
            v = U[U_V + j]
            psi, dF = polach(v - W[o + W_OM + j] * U[U_R + j], U[U_IVV + j], mu, Q, U[U_CEPS + j], U[U_A + j])
            F0 = psi * Q
            W[o + W_F0 + j] = F0
            W[o + W_KK + j] = max(dF, 0.0)
            W[o + W_PSI + j] = psi
            W[o + W_MU + j] = mu
            U[U_SUMF + j] += F0
    # --- vehicle (model.md §8) ---
    for j in range(nb):
        v = U[U_V + j]
        F_res = U[U_C0 + j] + U[U_C1 + j] * v + U[U_C2 + j] * v * v
        braked = max(v - dt * (U[U_SUMF + j] + F_res + U[U_FGRAD + j]) * U[U_IM + j], 0.0)
        v_new = v if (U[U_DRAG + j] > 0.0 or U[U_ACT + j] == 0.0) else braked
        v_mid = 0.5 * (v + v_new)
        a = U[U_ACT + j] * v_mid * dt
        U[U_ERES + j] += F_res * a
        U[U_EGRAD + j] += U[U_FGRAD + j] * a
        U[U_DX + j] += a
        U[U_X + j] += a
        U[U_VNEW + j] = v_new
    # --- wheels (seed 002 eq. 10), energies, cleaning, sensors ---
    for i in range(nax):
        o = i * NWB
        for j in range(nb):
            act = U[U_ACT + j]
            r, J_dt = U[U_R + j], U[U_JDT + j]
            v, v_new = U[U_V + j], U[U_VNEW + j]
            dv = v_new - v
            v_mid = 0.5 * (v + v_new)
            om_old = W[o + W_OM + j]
            F0, kk = W[o + W_F0 + j], W[o + W_KK + j]
            om_new = om_old + (r * (F0 + kk * dv) - W[o + W_MB + j]) / (J_dt + kk * r * r)
            om_new = max(om_new, 0.0)  # wheels never turn backwards; a lock holds statically
            om_new = om_new if act > 0.0 else om_old
            dom = om_new - om_old
            F_lin = F0 + kk * (dv - r * dom)
            om_mid = 0.5 * (om_old + om_new)
            W[o + W_EBR + j] += (r * F_lin - J_dt * dom) * om_mid * dt * act
            W[o + W_ESL + j] += F0 * (v_mid - r * om_mid) * dt * act
            s = (v - om_old * r) * U[U_IVV + j]
            W[o + W_SL + j] = s
            e = abs(F0 * s) * U[U_REC + j] * act  # [J/m] seed 004 eqs. 2-3
            dec = U[U_DEC + j] if act > 0.0 else 1.0
            W[o + W_EOWN + j] = W[o + W_EOWN + j] * dec + e * U[U_OWNG + j]  # seed 004 eq. 4
            W[o + W_EOTH + j] *= dec
            W[o + W_DEP + j] = W[o + W_DEP + j] * dec + e * v_mid * dt * U[U_IDX + j]
            W[o + W_ARC + j] += r * om_mid * dt
            locked = (om_new * r < LOCK_SPEED) and act > 0.0
            W[o + W_TL + j] += dt if locked else 0.0
            W[o + W_TL30 + j] += dt if (locked and v_mid > LOCK_VEH_SPEED) else 0.0
            W[o + W_DVMAX + j] = max(W[o + W_DVMAX + j], (v_new - om_new * r) * act)
            W[o + W_OM + j] = om_new
            slot = W[o + W_SLOT + j] + act  # the pattern advances one slot every T_v
            wrap = slot >= nv
            W[o + W_SLOT + j] = 0.0 if wrap else slot
            ph = W[o + W_PHASE + j] + 1.0
            ph = 0.0 if ph >= pattern_len(W[o + W_LEVEL + j]) else ph
            W[o + W_PHASE + j] = ph if wrap else W[o + W_PHASE + j]
    for j in range(nb):
        U[U_V + j] = U[U_VNEW + j]
        p_max = U[U_PMAX + j]
        p_in = p_max - (p_max - U[U_PIN + j]) * U[U_AIN + j]  # seed 002 eq. 1, exact
        U[U_PIN + j] = p_in if U[U_ACT + j] > 0.0 else U[U_PIN + j]
        U[U_STEP + j] += U[U_ACT + j]


@njit(inline="always", **_JIT)
def _enter_cells(k0, nb, nax, dt, P, SEG, FOU, RE, RT, RC, W, U):
    """Axles that entered a new rail cell: profile and the other axles' deposits (model.md §7).

    The cell an axle leaves gets its (decayed) deposit, added to what earlier
    axles left there (decayed since their pass); the cell it enters gives it
    the others' energy, which then decays with ``t_rest`` while it is there.
    """
    for j in range(nb):
        if U[U_ACT + j] == 0.0:
            continue
        k = k0 + j
        dxc = U[U_DXC + j]
        t_now = U[U_STEP + j] * dt
        t_rest = U[U_TREST + j]
        for i in range(nax):
            o = i * NWB
            c = math.floor((U[U_X + j] - W[o + W_D + j]) / dxc)
            old = W[o + W_CELL + j]
            if c == old:
                continue
            if U[U_REC + j] > 0.0:
                slot = int(old) & (RING - 1)
                if RC[k, slot] == old:
                    RE[k, slot] = RE[k, slot] * math.exp(-(t_now - RT[k, slot]) / t_rest) + W[o + W_DEP + j]
                else:
                    RE[k, slot] = W[o + W_DEP + j]
                    RC[k, slot] = old
                RT[k, slot] = t_now
                slot = int(c) & (RING - 1)
                if RC[k, slot] == c:
                    W[o + W_EOTH + j] = RE[k, slot] * math.exp(-(t_now - RT[k, slot]) / t_rest)
                else:
                    W[o + W_EOTH + j] = 0.0
                W[o + W_DEP + j] = 0.0
            W[o + W_CELL + j] = c
            W[o + W_MUC + j] = mu_profile((c + 0.5) * dxc, P[k], SEG[k], FOU[k])


@njit(inline="always", **_JIT)
def _sample_sensors(k0, nb, nax, ns, dt, TR, trace, W, U):
    """Every T_s: each axle's exact mean circumferential speed over the window (model.md §10)."""
    for i in range(nax):
        o = i * NWB
        for j in range(nb):
            if U[U_ACT + j] > 0.0:
                W[o + W_VS + j] = W[o + W_ARC + j] / (ns * dt)
                W[o + W_ARC + j] = 0.0
    if trace:
        for j in range(nb):
            n = int(U[U_NTR + j])
            if U[U_ACT + j] > 0.0 and n < TR.shape[1]:
                k = k0 + j
                TR[k, n, TR_V] = U[U_V + j]
                TR[k, n, TR_X] = U[U_X + j]
                for i in range(nax):
                    o = i * NWB
                    TR[k, n, TR_FIXED + i] = W[o + W_VS + j]
                    TR[k, n, TR_FIXED + nax + i] = W[o + W_P + j]
                U[U_NTR + j] = n + 1


@njit(inline="always", **_JIT)
def _check_end(k0, nb, dt, SV, U):
    """Vehicles whose run ended in this step: stop below 0.5 km/h, or the drag time is over."""
    for j in range(nb):
        if U[U_ACT + j] == 0.0:
            continue
        over = U[U_STEP + j] >= U[U_DRAGN + j] if U[U_DRAG + j] > 0.0 else U[U_V + j] < STOP_SPEED
        if over:
            k = k0 + j
            U[U_ACT + j] = 0.0
            SV[k, SV_DONE] = 1.0
            SV[k, SV_TSTOP] = U[U_STEP + j] * dt
            SV[k, SV_XSTOP] = U[U_X + j]


@njit(inline="always", **_JIT)
def _cycle_block(b, bs, P, AX, SEG, FOU, SV, SA, RE, RT, RC, levels, OV, OA, TR, trace):
    """One ECU cycle of the vehicles ``b * bs ..`` (one block)."""
    N, nax = AX.shape[0], AX.shape[1]
    dt = P[0, P_DT]
    ns, nv, nc = int(P[0, P_NS]), int(P[0, P_NV]), int(P[0, P_NC])
    k0 = b * bs
    nb = min(bs, N - k0)
    W = np.empty(nax * NWB)
    U = np.empty(NU * BLOCK)
    _load_block(k0, nb, P, AX, SV, SA, levels, W, U)
    for st in range(nc):
        _physics_step(nb, nax, dt, nv, W, U)
        _enter_cells(k0, nb, nax, dt, P, SEG, FOU, RE, RT, RC, W, U)
        if (st + 1) % ns == 0:
            _sample_sensors(k0, nb, nax, ns, dt, TR, trace, W, U)
        _check_end(k0, nb, dt, SV, U)
    _store_block(k0, nb, SV, SA, OV, OA, W, U, nax)
    # --- the ECU's view at the end of the cycle (model.md §10) ---
    T_c = nc * dt
    for j in range(nb):
        k = k0 + j
        vmax = SA[SA_VS, k, 0]
        for i in range(nax):
            SA[SA_ACC, k, i] = (SA[SA_VS, k, i] - SA[SA_VPREV, k, i]) / T_c
            SA[SA_VPREV, k, i] = SA[SA_VS, k, i]
            vmax = max(vmax, SA[SA_VS, k, i])
        vref = SV[k, SV_VREF]
        SV[k, SV_VREF] = min(max(vmax, vref - P[k, P_ADEC] * T_c), vref + P[k, P_AACC] * T_c)


@njit(parallel=True, **_JIT)
def step_cycle(P, AX, SEG, FOU, SV, SA, RE, RT, RC, levels, OV, OA, TR, trace):
    """Advance every vehicle by one ECU cycle with per-axle ``levels`` in -3..3.

    Vehicles already done are left as they are (increments zero).  ``TR``
    gets one row per sensor sample when ``trace`` is true (``OV[:, OV_NTR]``
    rows).  All vehicles share ``dt``, ``T_s``, ``T_v`` and ``T_c``.  Blocks
    of vehicles run in parallel threads.
    """
    N = AX.shape[0]
    bs = min(BLOCK, max(1, (N + 1) // 2))  # at least two blocks for two threads
    for b in prange((N + bs - 1) // bs):
        _cycle_block(b, bs, P, AX, SEG, FOU, SV, SA, RE, RT, RC, levels, OV, OA, TR, trace)


@njit(**_JIT)
def step_cycle_serial(P, AX, SEG, FOU, SV, SA, RE, RT, RC, levels, OV, OA, TR, trace):
    """:func:`step_cycle` in the calling thread: for small batches (no thread wake-up cost)."""
    N = AX.shape[0]
    for b in range((N + BLOCK - 1) // BLOCK):
        _cycle_block(b, BLOCK, P, AX, SEG, FOU, SV, SA, RE, RT, RC, levels, OV, OA, TR, trace)
