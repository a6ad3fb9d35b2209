"""The plant kernel: advance N vehicles by one ECU cycle (model.md §1-11).

Pure numba, no gymnasium.  One kernel serves the single env (N = 1), the
vector env, the suite runner and the replay: :func:`step_cycle` integrates
``n_c = T_c / dt`` physics steps per vehicle, in parallel over vehicles, and
writes the ECU's view, the privileged values and the per-cycle increments of
the run metrics.  Array layout and indices: :mod:`envs.layout`.

Integration (why it is stable down to standstill at dt = 1 ms):

- pressures: the exact exponential update over ``dt`` with ``p_in`` held
  (model.md §3);
- wheels: semi-implicit Euler, the adhesion force linearised in ``omega``
  (only its stabilising slope ``max(dF/dw, 0)`` enters, so the unstable side
  of the creep curve is integrated explicitly and cannot blow up); the
  vehicle speed change of the same step enters the linearisation too, so the
  wheel sees the slip it will have at the end of the step;
- vehicle: explicit Euler (its rate ``n dF/dw / m`` is far below ``1/dt``);
- energies and positions with the step-mean speeds, so the energy balance
  closes to the linearisation error.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .layout import (AX_D, AX_Q, LOCK_SPEED, LOCK_VEH_SPEED, NOA, NOV, OA_AIR, OA_DVMAX,
                     OA_EBRAKE, OA_ESLIDE, OA_MU, OA_NVENT, OA_PSI, OA_SLIDE, OA_TLOCK,
                     OA_TLOCK30, OA_WDON, OV_DX, OV_EGRAD, OV_ERES, OV_NTR, P_AACC, P_ADEC,
                     P_AK, P_APOL, P_C0, P_C1, P_C2, P_CEPS, P_DRAG, P_DRAG_T, P_DT, P_DXC,
                     P_ELIM, P_EMIN, P_ETA, P_FF, P_GRAD, P_IP, P_J, P_M, P_MUDEF, P_MUMAX,
                     P_MUP, P_NAMP, P_NC, P_ND, P_NS, P_NSEG, P_NV, P_PMAX, P_R, P_RB,
                     P_TAU_IN, P_TF, P_TREST, P_TV, P_TWD, P_V0, P_VC, P_VEPS, P_WDREL, RING,
                     SA_ACC, SA_ARC, SA_CELL, SA_DEP, SA_EOTH, SA_EOWN, SA_LEVEL, SA_MUC, SA_N,
                     SA_OM, SA_P, SA_PHASE, SA_SLOT, SA_TNOF, SA_VALVE, SA_VPREV, SA_VS, SA_WD,
                     STOP_SPEED, SV_DONE, SV_PIN, SV_SSTEP, SV_STEP, SV_TSTOP, SV_V, SV_VREF,
                     SV_X, SV_XSTOP, TR_FIXED, TR_V, TR_X, FX)
from .params import G_ACC, P_ATM
from .rail import MU_FLOOR, N_FOURIER

FX_RECOVERY = FX["adhesion_recovery"]
FX_HYST = FX["lever_hysteresis"]

# Valve state per slot of each level's pattern (model.md §4), row = level + 3.
# 1 = F (fill), 0 = H (hold), -1 = V (vent).
PATTERN = np.array([
    [-1, -1, -1],  # U3: V
    [-1, 0, -1],   # U2: V H
    [-1, 0, 0],    # U1: V H H
    [0, 0, 0],     # H : H
    [1, 0, 0],     # P1: F H H
    [1, 0, 1],     # P2: F H
    [1, 1, 1],     # P3: F
], dtype=np.int64)
PATTERN_LEN = np.array([1, 2, 3, 1, 3, 2, 1], dtype=np.int64)

TWO_OVER_PI = 2.0 / math.pi
NO_CELL = -1.0e18  # ring-buffer id of a slot that holds no cell yet

_JIT = dict(cache=True, error_model="numpy", fastmath={"nsz", "arcp", "contract", "afn", "reassoc"})


@njit(**_JIT)
def polach(w, v, mu, Q, c_eps, v_eps, A):
    """Adhesion coefficient ``psi`` and ``d(psi Q)/dw`` [N s/m] at slip velocity ``w``.

    Polach (2005), seed 000 eq. 8, with the shape parameters of model.md §6
    linear in ``mu`` between the wet and dry sets.
    """
    vv = max(v, v_eps)
    s = w / vv
    aw = abs(w)
    a_s = abs(s)
    kA = min(max(2.8 * mu - 0.54, 0.30), 1.00)
    kS = min(max(1.2 * mu - 0.26, 0.10), 0.40)
    B = min(max(1.6 * mu - 0.28, 0.20), 0.60)
    ex = math.exp(-B * aw)
    f = mu * ((1.0 - A) * ex + A)
    fp = -mu * (1.0 - A) * B * ex  # df/d|w|
    qf = Q * f
    eps = c_eps * a_s / qf
    ke = kA * eps
    ke2 = 1.0 + ke * ke
    ks = kS * eps
    g = ke / ke2 + math.atan(ks)
    gp = kA * (2.0 - ke2) / (ke2 * ke2) + kS / (1.0 + ks * ks)
    sgn = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
    psi = sgn * TWO_OVER_PI * f * g
    deps = c_eps / (qf * vv) - eps * fp / f  # d eps / d|w|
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


@njit(**_JIT)
def cleaned_mu(mu_min, mu_max, E, E_min, E_lim):
    """Energetic cleaning law, seed 004 eq. 5 (model.md §7)."""
    z = min(max((E - E_min) / (E_lim - E_min), 0.0), 1.0)
    return mu_min + (mu_max - mu_min) * z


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


@njit(parallel=True, **_JIT)
def step_cycle(P, AX, SEG, FOU, SV, SA, RE, RT, RC, levels, OV, OA, TR, trace):
    """Advance every vehicle by one ECU cycle with per-axle ``levels`` in -3..3.

    Vehicles already done are left as they are (outputs zero).  ``TR`` gets
    one row per sensor sample when ``trace`` is true (``OV[:, OV_NTR]`` rows).
    """
    N, nax = AX.shape[0], AX.shape[1]
    for k in prange(N):
        for f in range(NOV):
            OV[k, f] = 0.0
        for f in range(NOA):
            for i in range(nax):
                OA[f, k, i] = 0.0
        if SV[k, SV_DONE] > 0.0:
            continue
        Pk = P[k]
        dt = Pk[P_DT]
        ns, nv, nc = int(Pk[P_NS]), int(Pk[P_NV]), int(Pk[P_NC])
        m, r, J = Pk[P_M], Pk[P_R], Pk[P_J]
        a_fill = math.exp(-dt / Pk[P_TF])
        a_vent = math.exp(-dt / Pk[P_TV])
        a_in = math.exp(-dt / Pk[P_TAU_IN])
        t_rest = Pk[P_TREST]
        dec = math.exp(-dt / t_rest)
        own_gain = t_rest * (1.0 - dec)  # [s]: E_own's response to e held over dt (1 s window unit)
        p_max, Ak, Ff = Pk[P_PMAX], Pk[P_AK], Pk[P_FF]
        n_apply = Pk[P_ETA] * Pk[P_IP]
        n_release = (2.0 - Pk[P_ETA]) * Pk[P_IP]
        torque_gain = Pk[P_ND] * Pk[P_MUP] * Pk[P_RB]
        air_gain = Pk[P_VC] / P_ATM  # [NL/Pa]
        c_eps, v_eps, A = Pk[P_CEPS], Pk[P_VEPS], Pk[P_APOL]
        E_min, E_lim, dxc = Pk[P_EMIN], Pk[P_ELIM], Pk[P_DXC]
        mu_max = Pk[P_MUMAX]
        c0, c1, c2 = Pk[P_C0], Pk[P_C1], Pk[P_C2]
        F_grad = m * G_ACC * Pk[P_GRAD]
        T_wd, wd_rel = Pk[P_TWD], Pk[P_WDREL]
        recovery = Pk[FX_RECOVERY] > 0.0
        hysteresis = Pk[FX_HYST] > 0.0
        drag = Pk[P_DRAG] > 0.0
        drag_steps = Pk[P_DRAG_T] / dt
        om, pc, Ncl = SA[SA_OM, k], SA[SA_P, k], SA[SA_N, k]
        E_own, E_oth, dep = SA[SA_EOWN, k], SA[SA_EOTH, k], SA[SA_DEP, k]
        arc, vs = SA[SA_ARC, k], SA[SA_VS, k]
        t_nof, wd = SA[SA_TNOF, k], SA[SA_WD, k]
        level, phase, slot = SA[SA_LEVEL, k], SA[SA_PHASE, k], SA[SA_SLOT, k]
        cell, muc, valve = SA[SA_CELL, k], SA[SA_MUC, k], SA[SA_VALVE, k]
        o_slide, o_psi, o_mu = OA[OA_SLIDE, k], OA[OA_PSI, k], OA[OA_MU, k]
        o_air, o_esl, o_ebr = OA[OA_AIR, k], OA[OA_ESLIDE, k], OA[OA_EBRAKE, k]
        o_tl, o_tl30, o_nv = OA[OA_TLOCK, k], OA[OA_TLOCK30, k], OA[OA_NVENT, k]
        o_wd, o_dv = OA[OA_WDON, k], OA[OA_DVMAX, k]
        F0 = np.empty(nax)
        kk = np.empty(nax)
        Mb = np.empty(nax)
        for i in range(nax):
            lv = float(levels[k, i])
            if lv != level[i]:  # a new level restarts its pattern (model.md §4)
                level[i] = lv
                phase[i] = 0.0
                slot[i] = 0.0
        step = SV[k, SV_STEP]
        x, v, p_in = SV[k, SV_X], SV[k, SV_V], SV[k, SV_PIN]
        sstep = int(SV[k, SV_SSTEP])
        ntr = 0
        for _ in range(nc):
            # --- valves, cylinders, clamp, adhesion at the start of the step ---
            sumF = 0.0
            for i in range(nax):
                row = int(level[i]) + 3
                if slot[i] == 0.0:
                    valve[i] = PATTERN[row, int(phase[i])]
                    if valve[i] < 0.0:
                        o_nv[i] += 1.0
                if t_nof[i] > T_wd:
                    wd[i] = 1.0  # WSP safety timer (EN 15595 §5.1.4)
                state = 1.0 if wd[i] > 0.0 else valve[i]
                p_old = pc[i]
                if state > 0.0:
                    p_new = p_in + (p_old - p_in) * a_fill
                    t_nof[i] = 0.0
                elif state < 0.0:
                    p_new = p_old * a_vent
                    t_nof[i] += dt
                else:
                    p_new = p_old
                    t_nof[i] += dt
                if wd[i] > 0.0:
                    o_wd[i] = 1.0
                    if p_new >= wd_rel * p_in:
                        wd[i] = 0.0
                o_air[i] += max(p_new - p_old, 0.0) * air_gain
                pc[i] = p_new
                Fc = max(0.0, p_new * Ak - Ff)
                if hysteresis:  # play operator between apply and release rays, seed 002 eqs. 5-6
                    Ncl[i] = min(max(Ncl[i], Fc * n_apply), Fc * n_release)
                else:
                    Ncl[i] = Fc * n_apply
                Mb[i] = Ncl[i] * torque_gain  # seed 002 eq. 7
                if recovery:
                    mu = cleaned_mu(muc[i], max(mu_max, muc[i]), E_own[i] + E_oth[i], E_min, E_lim)
                else:
                    mu = muc[i]
                Q = AX[k, i, AX_Q]
                psi, dF = polach(v - om[i] * r, v, mu, Q, c_eps, v_eps, A)
                F0[i] = psi * Q
                kk[i] = max(dF, 0.0)
                o_psi[i] = psi
                o_mu[i] = mu
                sumF += F0[i]
            # --- vehicle (model.md §8) ---
            F_res = c0 + c1 * v + c2 * v * v
            if drag:
                v_new = v
            else:
                v_new = max(v - dt * (sumF + F_res + F_grad) / m, 0.0)
            dv = v_new - v
            v_mid = 0.5 * (v + v_new)
            # --- wheels (seed 002 eq. 10), energies, cleaning, sensors ---
            for i in range(nax):
                om_old = om[i]
                om_new = om_old + (r * (F0[i] + kk[i] * dv) - Mb[i]) / (J / dt + kk[i] * r * r)
                om_new = max(om_new, 0.0)  # wheels never turn backwards; a lock holds statically
                dom = om_new - om_old
                F_lin = F0[i] + kk[i] * (dv - r * dom)
                om_mid = 0.5 * (om_old + om_new)
                o_ebr[i] += (r * F_lin - J * dom / dt) * om_mid * dt
                w_mid = v_mid - r * om_mid
                o_esl[i] += F0[i] * w_mid * dt
                s = (v - om_old * r) / max(v, v_eps)
                o_slide[i] = s
                if recovery:
                    e = abs(F0[i] * s)  # [J/m] seed 004 eqs. 2-3
                    E_own[i] = E_own[i] * dec + e * own_gain  # seed 004 eq. 4, exponential window
                    E_oth[i] *= dec
                    dep[i] = dep[i] * dec + e * v_mid * dt / dxc
                arc[i] += r * om_mid * dt
                if om_new * r < LOCK_SPEED:
                    o_tl[i] += dt
                    if v_mid > LOCK_VEH_SPEED:
                        o_tl30[i] += dt
                o_dv[i] = max(o_dv[i], v_new - om_new * r)
                om[i] = om_new
                slot[i] += 1.0
                if slot[i] >= nv:
                    slot[i] = 0.0
                    phase[i] = float((int(phase[i]) + 1) % PATTERN_LEN[int(level[i]) + 3])
            OV[k, OV_ERES] += F_res * v_mid * dt
            OV[k, OV_EGRAD] += F_grad * v_mid * dt
            OV[k, OV_DX] += v_mid * dt
            x += v_mid * dt
            v = v_new
            p_in = p_max - (p_max - p_in) * a_in  # seed 002 eq. 1, exact
            step += 1.0
            t_now = step * dt
            # --- rail cells: a new cell gets the profile and the others' deposits (model.md §7) ---
            for i in range(nax):
                c = math.floor((x - AX[k, i, AX_D]) / dxc)
                if c != cell[i]:
                    if recovery:
                        j = int(cell[i]) & (RING - 1)
                        if RC[k, j] == cell[i]:
                            RE[k, j] = RE[k, j] * math.exp(-(t_now - RT[k, j]) / t_rest) + dep[i]
                        else:
                            RE[k, j] = dep[i]
                            RC[k, j] = cell[i]
                        RT[k, j] = t_now
                        j = int(c) & (RING - 1)
                        if RC[k, j] == c:
                            E_oth[i] = RE[k, j] * math.exp(-(t_now - RT[k, j]) / t_rest)
                        else:
                            E_oth[i] = 0.0
                        dep[i] = 0.0
                    cell[i] = c
                    muc[i] = mu_profile((c + 0.5) * dxc, Pk, SEG[k], FOU[k])
            # --- speed sensors: exact mean circumferential speed over T_s (model.md §10) ---
            sstep += 1
            if sstep == ns:
                sstep = 0
                for i in range(nax):
                    vs[i] = arc[i] / (ns * dt)
                    arc[i] = 0.0
                if trace and ntr < TR.shape[1]:
                    TR[k, ntr, TR_V] = v
                    TR[k, ntr, TR_X] = x
                    for i in range(nax):
                        TR[k, ntr, TR_FIXED + i] = vs[i]
                        TR[k, ntr, TR_FIXED + nax + i] = pc[i]
                    ntr += 1
            if drag:
                if step >= drag_steps - 0.5:
                    SV[k, SV_DONE] = 1.0
            elif v < STOP_SPEED:
                SV[k, SV_DONE] = 1.0
            if SV[k, SV_DONE] > 0.0:
                SV[k, SV_TSTOP] = t_now
                SV[k, SV_XSTOP] = x
                break
        SV[k, SV_STEP] = step
        SV[k, SV_X], SV[k, SV_V], SV[k, SV_PIN] = x, v, p_in
        SV[k, SV_SSTEP] = float(sstep)
        OV[k, OV_NTR] = ntr
        # --- the ECU's view at t = (k+1) T_c (model.md §10) ---
        T_c = nc * dt
        vmax = vs[0]
        for i in range(nax):
            SA[SA_ACC, k, i] = (vs[i] - SA[SA_VPREV, k, i]) / T_c
            SA[SA_VPREV, k, i] = vs[i]
            vmax = max(vmax, vs[i])
        vref = SV[k, SV_VREF]
        SV[k, SV_VREF] = min(max(vmax, vref - Pk[P_ADEC] * T_c), vref + Pk[P_AACC] * T_c)
