"""The plant kernel: advance N vehicles by one ECU cycle (model.md §1-11).

Pure numba, no gymnasium.  One kernel serves the single env (N = 1), the
vector env, the suite runner and the replay: :func:`step_cycle` integrates
``n_c = T_c / dt`` physics steps per vehicle and writes the ECU's view, the
privileged values and the per-cycle increments of the run metrics.  Array
layout and indices: :mod:`envs.model.layout`.

Integration (why it is stable down to standstill at dt = 1 ms):

- pressures: the exact exponential update over ``dt`` with ``p_in`` held
  at its mid-step value (model.md §3; the mid-step value makes the fill
  second-order accurate in ``dt``);
- wheels: semi-implicit Euler, the adhesion force linearised in ``omega``
  (only its stabilising slope ``max(dF/dw, 0)`` enters, so the unstable side
  of the creep curve is integrated explicitly and cannot blow up); the
  vehicle's speed change (of the previous step, a second-order difference)
  enters the linearisation too, so the wheel sees the slip it will have at
  the end of the step;
- vehicle: explicit Euler (its rate ``n dF/dw / m`` is far below ``1/dt``);
- energies and positions with the step-mean speeds, so the energy balance
  closes to the linearisation error.

Speed: vehicles are processed in blocks of up to :data:`BLOCK`; at the start
of a cycle a block's state is copied into a flat scratch of axle *lanes* so
that every physics step runs one branch-free loop over all lanes, which LLVM
vectorises (a single 4-axle vehicle is one AVX vector).  ``exp`` and ``atan`` in those loops are the polynomial
:func:`exp_neg` and :func:`atan_pos` (libm calls do not vectorise); their
errors are below 1e-13 (relative) and 1e-15 (absolute).  The rail profile's
cosines are :func:`cos_poly` and are evaluated once per rail cell, outside
the physics step (:func:`_fill_cells`).  Results of a vehicle
do not depend on the block it is in: every operation is element-wise.

What keeps the loops vectorised (each checked with LLVM's vectoriser
remarks): no modulo or per-vehicle index inside a lane loop (per-vehicle
constants the valves need are copied into lanes); no choice between two
*loads* (``W[a] if c else W[b]`` becomes a pointer select that LLVM will not
vectorise: such choices are exact 0/1 blends, ``W[a] * c + W[b] * (1 - c)``);
no libm call.  Work only some vehicles need is left out of a block where
none has it (the effects' passes).  A batch of one is stepped as a block of
one (:func:`step_cycle_one`), so that LLVM drops the per-vehicle loops of
length one.

Compile time (docs/model.md, "Compile time"): the helpers are
``forceinline`` (LLVM's ``alwaysinline``), not numba's ``inline="always"``.
Numba compiles each helper once and LLVM inlines its IR into the callers,
so the vectorised loops are the same; numba's own inlining instead re-ran its
front end on a helper at every call site and re-scanned the growing caller
after each one, which cost 60 % of a 5-minute compile for two copies of the
cycle.  There are three compiled copies of the cycle, each compiled on first
use: :func:`step_cycle_one` (a block of one), :func:`step_blocks` (blocks
of :data:`BLOCK`), which both the serial and the threaded stepper run, and
the single env's step :func:`envs.rl.episodes.env_step_one` (a block of one
with the env's reward, observation and ``info`` in the same call, through
:func:`cycle_one`), which a single env compiles instead of
:func:`step_cycle_one`.  From an empty cache a helper process compiles the
largest passes on the other core meanwhile (:mod:`envs.model.compile_ahead`,
whose table holds their signatures: change a pass's arguments and
``tests/envs/model/test_compile_ahead.py`` prints the new table).
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np
from numba import njit

from envs.model import jit_cache  # before any @njit: the cache's stamp covers every source
from envs.model.layout import (
    AX_D,
    AX_Q,
    AX_RT,
    FX,
    LOCK_SPEED,
    LOCK_VEH_SPEED,
    MAX_AXLES,
    OA_AIR,
    OA_DVMAX,
    OA_EBRAKE,
    OA_ESLIDE,
    OA_MU,
    OA_NVENT,
    OA_PSI,
    OA_SLIDE,
    OA_TLOCK,
    OA_TLOCK30,
    OA_WDON,
    OV_DX,
    OV_EGRAD,
    OV_ERES,
    OV_NTR,
    P_AACC,
    P_ADEC,
    P_AK,
    P_APOL,
    P_C0,
    P_C1,
    P_C2,
    P_CEPS,
    P_DRAG,
    P_DRAG_T,
    P_DT,
    P_DXC,
    P_ELIM,
    P_EMIN,
    P_ETA,
    P_FF,
    P_GRAD,
    P_IP,
    P_J,
    P_LT_HB,
    P_LT_HGB,
    P_LT_HGC,
    P_LT_HT,
    P_LT_I,
    P_LT_MB,
    P_LT_MC,
    P_LT_MW,
    P_LT_P,
    P_M,
    P_MUDEF,
    P_MUMAX,
    P_NAMP,
    P_NC,
    P_ND,
    P_NS,
    P_NSEG,
    P_NV,
    P_PF_DN,
    P_PF_DV,
    P_PF_FLOOR,
    P_PF_HOT,
    P_PF_NV,
    P_PF_TAB,
    P_PL_B,
    P_PL_DEAD,
    P_PL_RELAY,
    P_PMAX,
    P_R,
    P_RB,
    P_SN_EDGE,
    P_SN_NOISE,
    P_SN_PITCH,
    P_SN_RERR,
    P_SN_SEED,
    P_TAU_IN,
    P_TC_ADH,
    P_TC_C,
    P_TC_DEC,
    P_TC_K,
    P_TC_M,
    P_TF,
    P_TREST,
    P_TV,
    P_TWD,
    P_V0,
    P_VC,
    P_VEPS,
    P_WDREL,
    PF_NN,
    PF_NV,
    RING,
    SA_ACC,
    SA_ARC,
    SA_CELL,
    SA_DEADN,
    SA_DEP,
    SA_EOTH,
    SA_EOWN,
    SA_EPAD,
    SA_LEVEL,
    SA_MUC,
    SA_N,
    SA_OM,
    SA_P,
    SA_PEND,
    SA_PHASE,
    SA_PHI,
    SA_Q,
    SA_SLOT,
    SA_STATE,
    SA_TNOF,
    SA_TPREV,
    SA_VALVE,
    SA_VPREV,
    SA_VS,
    SA_WD,
    STOP_SPEED,
    SV_DONE,
    SV_DVP,
    SV_FC,
    SV_PIN,
    SV_PINR,
    SV_STEP,
    SV_TSTOP,
    SV_V,
    SV_VREF,
    SV_VT,
    SV_X,
    SV_XSTOP,
    SV_XT,
    TR_FIXED,
    TR_V,
    TR_X,
)
from envs.model.params import G_ACC, P_ATM
from envs.model.rail import MU_FLOOR, N_FOURIER

FX_RECOVERY = FX["adhesion_recovery"]
FX_HYST = FX["lever_hysteresis"]
FX_LOAD = FX["load_transfer"]
FX_PAD = FX["pad_friction"]
FX_LAG = FX["pneumatic_lag"]
FX_SENSOR = FX["sensor"]
FX_COUPLING = FX["train_coupling"]

TWO_OVER_PI = 2.0 / math.pi
NO_CELL = -1.0e18  # ring-buffer id of a slot that holds no cell yet

# Only FMA contraction as fast-math: with it the vector body and the scalar remainder agree bit for bit.
# No C-callable wrapper (jit_cache.CALLED); the Python one stays on what Python calls (tests, the suite's metrics).
_JIT = dict(jit_cache.CALLED, error_model="numpy", fastmath={"contract"})
# The kernel's internal passes and helpers: inlined by LLVM into the steppers, never called from Python, so numba
# need not build the wrapper that would let Python call them (its code is compile time and nothing else).
_PASS = dict(_JIT, forceinline=True, no_cpython_wrapper=True)

# Polynomials of degree 10 for exp(-z) on [0, 40/64], atan(sqrt(t))/sqrt(t) on [0, tan(pi/8)^2] and
# cos(sqrt(t)) on [0, pi^2]: Chebyshev least-squares fits on 4000 Chebyshev nodes against mpmath
# (numpy.polynomial.chebyshev), written in monomials.  Max errors: exp(-z) 6e-16 relative, the atan
# ratio 2e-16, the cosine 2e-15 absolute.  Evaluated by Estrin's scheme (:func:`_poly10`): a short
# dependency chain, so the vectorised loops are not bound by FMA latency.
# fmt: off
_EXP = (1.0, -0.9999999999999826, 0.499999999998839, -0.16666666663837695, 0.04166666630566658,
        -0.008333330599594025, 0.0013888758543166998, -0.00019837253500994384, 2.4721601786711157e-05,
        -2.655786790941384e-06, 2.0313889029810565e-07)
# fmt: on
# fmt: off
_ATAN = (0.9999999999999999, -0.33333333333327275, 0.19999999998650594, -0.1428571416658165,
         0.11111105654968234, -0.09090761857475767, 0.07689805565409707, -0.06639013332321538,
         0.05682217036851369, -0.04330908885977888, 0.02093098577045753)
# fmt: on
# fmt: off
_COS = (1.0, -0.5000000000000013, 0.041666666666672215, -0.0013888888888950082, 2.4801587304309293e-05,
        -2.75573192640609e-07, 2.0876756127606847e-09, -1.1470699582282709e-11, 4.7786355234717734e-14,
        -1.5538348334282835e-16, 3.700462956099334e-19)
# fmt: on
_TWO_PI_HI = 6.2831853069365025  # 2 pi rounded to 33 bits: q * _TWO_PI_HI is exact for |q| < 2^20
_TWO_PI_LO = 2.430840202602477e-10  # 2 pi - _TWO_PI_HI
_INV_TWO_PI = 0.15915494309189535
_TAN_PI_8 = math.tan(math.pi / 8.0)
_TAN_3PI_8 = math.tan(3.0 * math.pi / 8.0)


@njit(**_PASS)
def _poly10(z, c):
    """``sum(c[n] z^n, n = 0..10)`` by Estrin's scheme."""
    z2 = z * z
    z4 = z2 * z2
    r0 = (c[0] + c[1] * z) + (c[2] + c[3] * z) * z2
    r1 = (c[4] + c[5] * z) + (c[6] + c[7] * z) * z2
    r2 = (c[8] + c[9] * z) + c[10] * z2
    return (r0 + r1 * z4) + r2 * (z4 * z4)


@njit(forceinline=True, **_JIT)
def exp_neg(y):
    """``exp(-y)`` for ``y >= 0`` (``exp(-40)`` above 40): the polynomial at ``y/64``, squared 6 times.

    Relative error below 1e-13 (the squarings multiply the polynomial's by 64).
    """
    p = _poly10(min(y, 40.0) * (1.0 / 64.0), _EXP)
    for _ in range(6):
        p = p * p
    return p


@njit(forceinline=True, **_JIT)
def cos_poly(th):
    """``cos(th)`` (vectorisable): Cody-Waite reduction to ``[-pi, pi]`` and a polynomial in ``r^2``.

    Absolute error below 1e-14 for ``|th| < 1e5``.
    """
    q = math.floor(th * _INV_TWO_PI + 0.5)
    r = (th - q * _TWO_PI_HI) - q * _TWO_PI_LO
    return _poly10(r * r, _COS)


@njit(**_PASS)
def atan_reduce(x):
    """For ``x >= 0``: ``(num, den, base)`` with ``atan(x) = base + atan(num / den)``, ``|num/den| <= tan(pi/8)``.

    ``atan(x) = pi/2 + atan(-1/x)`` above ``tan(3 pi/8)``, ``pi/4 + atan((x-1)/(x+1))``
    above ``tan(pi/8)``; the caller does the one division (and may share it).
    """
    hi = x > _TAN_3PI_8
    mid = x > _TAN_PI_8
    num = -1.0 if hi else (x - 1.0 if mid else x)
    den = x if hi else (x + 1.0 if mid else 1.0)
    base = 0.5 * math.pi if hi else (0.25 * math.pi if mid else 0.0)
    return num, den, base


@njit(**_PASS)
def atan_small(b):
    """``atan(b)`` for ``|b| <= tan(pi/8)``: ``b`` times a polynomial in ``b^2``."""
    return b * _poly10(b * b, _ATAN)


@njit(forceinline=True, **_JIT)
def atan_pos(x):
    """``atan(x)`` for ``x >= 0`` (vectorisable; absolute error below 1e-14)."""
    num, den, base = atan_reduce(x)
    return base + atan_small(num / den)


@njit(forceinline=True, **_JIT)
def polach(w, inv_vv, mu, Q, c_eps, A):
    """Adhesion coefficient ``psi`` and ``d(psi Q)/dw`` [N s/m] at slip velocity ``w``.

    Polach (2005), HIL-bench 2020, eq. 8, with the shape parameters of model.md §6
    linear in ``mu`` between the wet and dry sets.  ``inv_vv = 1 / max(v, v_eps)``.

    Written over the common denominators so that one division serves all:
    with ``D = Q f`` and ``X = c_eps |s|`` (so ``eps = X / D``),
    ``1 + (k eps)^2 = (D^2 + k^2 X^2) / D^2`` and ``atan(k_S eps) = atan(k_S X / D)``
    is reduced as a ratio (:func:`atan_reduce_ratio`).  Every denominator is
    positive (``D >= Q mu_floor A > 0``) and their product stays far inside
    the double range (below 1e60 for any load and slip).
    """
    s = w * inv_vv
    aw = abs(w)
    kA = min(max(2.8 * mu - 0.54, 0.30), 1.00)
    kS = min(max(1.2 * mu - 0.26, 0.10), 0.40)
    B = min(max(1.6 * mu - 0.28, 0.20), 0.60)
    ex = exp_neg(B * aw)
    f = mu * ((1.0 - A) * ex + A)
    fp = -mu * (1.0 - A) * B * ex  # df/d|w|
    D = Q * f
    X = c_eps * abs(s)
    D2 = D * D
    yA = kA * X
    yS = kS * X
    d1 = D2 + yA * yA  # 1 + (kA eps)^2 = d1 / D^2
    d2 = D2 + yS * yS  # 1 + (kS eps)^2 = d2 / D^2
    num, den, base = atan_reduce_ratio(yS, D)
    R = 1.0 / (D * d1 * d2 * den)
    inv_D = R * d1 * d2 * den
    inv_d1 = R * D * d2 * den
    inv_d2 = R * D * d1 * den
    q = num * (R * D * d1 * d2)  # num / den
    g = yA * D * inv_d1 + base + atan_small(q)
    gp = kA * (D2 - yA * yA) * D2 * inv_d1 * inv_d1 + kS * D2 * inv_d2
    sgn = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
    psi = sgn * TWO_OVER_PI * f * g
    deps = (c_eps * inv_vv - X * fp * Q * inv_D) * inv_D  # d eps / d|w|
    dF = Q * TWO_OVER_PI * (fp * g + f * gp * deps)
    return psi, dF


@njit(**_PASS)
def atan_reduce_ratio(y, x):
    """:func:`atan_reduce` of ``y / x`` (``y >= 0``, ``x > 0``) without dividing.

    ``atan(y/x) = base + atan(num/den)``.
    """
    hi = y > _TAN_3PI_8 * x
    mid = y > _TAN_PI_8 * x
    num = -x if hi else (y - x if mid else y)
    den = y if hi else (y + x if mid else x)
    base = 0.5 * math.pi if hi else (0.25 * math.pi if mid else 0.0)
    return num, den, base


@njit(**_JIT)
def mu_profile(x, P, SEG, FOU, k):
    """``mu_min`` of vehicle ``k``'s contamination description at rail position ``x`` [m] (envs.model.rail).

    Indexed, not handed row views (``P[k]``): a view costs two atomic reference counts on the array,
    shared by the threads that step other blocks of it, for every cell described.
    """
    mu = P[k, P_MUDEF]
    for j in range(int(P[k, P_NSEG])):
        if x >= SEG[k, j, 0] and x < SEG[k, j, 1]:
            mu = SEG[k, j, 2]
    amp = P[k, P_NAMP]
    if amp > 0.0:
        acc = 0.0
        for j in range(N_FOURIER):
            acc += cos_poly(FOU[k, j, 0] * x + FOU[k, j, 1])
        mu *= 1.0 + amp * acc
    hi = max(P[k, P_MUMAX], mu)
    return min(max(mu, MU_FLOOR), hi)


@njit(forceinline=True, **_JIT)
def cleaned_mu(mu_min, mu_max, E, E_min, inv_dE):
    """Energetic cleaning law, HIL-WSP rig, eq. 5 (model.md §7); ``inv_dE = 1 / (E_lim - E_min)``."""
    z = min(max((E - E_min) * inv_dE, 0.0), 1.0)
    return mu_min + (mu_max - mu_min) * z


@njit(forceinline=True, **_JIT)
def clamp_force(N_prev, p, A_k, F_f, n_apply, n_release, hysteresis):
    """Clamping force [N] after pressure ``p`` [Pa] (model.md §5, Barna, eqs. 5-6).

    Piston force ``F_c = max(0, p A_k - F_f)``; with ``hysteresis`` the force
    moves only when pushed by the apply ray ``F_c * n_apply`` or the release
    ray ``F_c * n_release`` (play operator), else it is the apply ray.
    """
    Fc = max(0.0, p * A_k - F_f)
    n_app = Fc * n_apply
    n_hyst = min(max(N_prev, n_app), Fc * n_release)
    return n_hyst if hysteresis > 0.0 else n_app


@njit(forceinline=True, **_JIT)
def pad_mu(bn, mu0, mu1, mu2, mu3, heat, floor):
    """Pad friction at clamping force ``bn`` grid steps (pad_friction, Pugi 2013, fig. 13, HIL-WSP rig, §3.2).

    Linear between the four force points of the table column ``mu0..mu3``
    (already interpolated in speed), held beyond the last, times the hot-pad
    factor ``max(floor, 1 - heat)``.  ``a + (b - a) t``: exact where flat.
    """
    bn = min(bn, 3.0)
    lo = mu0 if bn < 1.0 else (mu1 if bn < 2.0 else mu2)
    hi = mu1 if bn < 1.0 else (mu2 if bn < 2.0 else mu3)
    tb = bn - (0.0 if bn < 1.0 else (1.0 if bn < 2.0 else 2.0))
    return (lo + (hi - lo) * tb) * max(floor, 1.0 - heat)


@njit(forceinline=True, **_JIT)
def valve_state(level, phase):
    """Valve state (1 F, 0 H, -1 V) of ``level``'s pattern at slot ``phase`` (model.md §4).

    P3 F; P2 F H; P1 F H H; H H; U1 V H H; U2 V H; U3 V.
    """
    sgn = 1.0 if level > 0.0 else (-1.0 if level < 0.0 else 0.0)
    return sgn if (phase == 0.0 or abs(level) == 3.0) else 0.0


@njit(forceinline=True, **_JIT)
def pattern_len(level):
    """Slots in ``level``'s pattern: 1 for P3, H, U3; 2 for P2, U2; 3 for P1, U1."""
    a = abs(level)
    return 3.0 if a == 1.0 else (2.0 if a == 2.0 else 1.0)


@njit(**_PASS)
def orifice_psi(r, b, inv_1mb):
    """ISO 6358 flow function of a pressure ratio ``r = P_down / P_up``: 1 when choked (``r <= b``).

    ``inv_1mb = 1 / (1 - b)``, the critical ratio's constant (kept per lane).
    """
    z = (r - b) * inv_1mb
    return 1.0 if r <= b else math.sqrt(max(0.0, 1.0 - z * z))


@njit(forceinline=True, **_JIT)
def axle_loads(m_c, m_b, m_w, h_gc, h_gb, h_b, h_t, i_dist, p_dist, vdot, T_wa, T_wp, T_t):
    """Vertical wheel-rail loads [N] of axles 1-4 by HIL-WSP rig, eq. 1 (quasi-static load transfer).

    ``vdot`` is the vehicle's acceleration [m/s^2] (negative when braking);
    ``T_wa`` and ``T_wp`` the longitudinal rail force on each wheelset of the
    front and rear bogie, and ``T_t`` the force from the rest of the train,
    all signed along the running direction (braking forces are negative).
    The wheelsets' own weight ``m_w g`` is added to each axle.
    """
    g = G_ACC
    N_a = 0.5 * m_c * g - (m_c * vdot * (h_gc - h_b) + T_t * (h_t - h_b)) / i_dist
    N_p = 0.5 * m_c * g + (m_c * vdot * (h_gc - h_b) + T_t * (h_t - h_b)) / i_dist
    ma = (m_b * vdot * (h_gb - h_b) + 2.0 * T_wa * h_b) / p_dist
    mp = (m_b * vdot * (h_gb - h_b) + 2.0 * T_wp * h_b) / p_dist
    return (
        0.5 * (m_b * g + N_a) - ma + m_w * g,
        0.5 * (m_b * g + N_a) + ma + m_w * g,
        0.5 * (m_b * g + N_p) - mp + m_w * g,
        0.5 * (m_b * g + N_p) + mp + m_w * g,
    )


@njit(**_PASS)
def _mix64(z):
    """splitmix64 finaliser (a counter-based generator: results do not depend on thread or batch)."""
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(**_PASS)
def gauss_pair(seed, axle, pair):
    """Two independent standard normal numbers determined by ``(seed, axle, pair)`` (Box-Muller, both outputs)."""
    z = _mix64(
        np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15)
        + np.uint64(axle) * np.uint64(0xD1B54A32D192ED03)
        + np.uint64(pair)
        + np.uint64(1)
    )
    u1 = (float(z >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)
    z2 = _mix64(z + np.uint64(0x9E3779B97F4A7C15))
    u2 = float(z2 >> np.uint64(11)) * (1.0 / 9007199254740992.0)
    rad = math.sqrt(-2.0 * math.log(u1))
    th = 2.0 * math.pi * u2
    return rad * cos_poly(th), rad * cos_poly(th - 0.5 * math.pi)


@njit(**_PASS)
def _reset_vehicle(k, P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, OV, OA):
    """Put vehicle ``k`` at brake onset (see :func:`reset_vehicles`)."""
    nax = AX.shape[1]
    v0 = P[k, P_V0]
    SV[k, :] = 0.0
    OV[k, :] = 0.0
    for f in range(OA.shape[0]):
        for i in range(nax):
            OA[f, k, i] = 0.0
    SV[k, SV_V] = v0
    SV[k, SV_VREF] = v0
    SV[k, SV_VT] = v0
    dxc = P[k, P_DXC]
    for i in range(nax):
        for f in range(SA.shape[0]):
            SA[f, k, i] = 0.0
        SA[SA_OM, k, i] = v0 / AX[k, i, AX_RT]
        SA[SA_VS, k, i] = v0
        SA[SA_VPREV, k, i] = v0
        SA[SA_LEVEL, k, i] = 3.0
        SA[SA_VALVE, k, i] = 1.0
        SA[SA_STATE, k, i] = 1.0
        SA[SA_PEND, k, i] = 1.0
        SA[SA_TPREV, k, i] = NO_EDGE
        SA[SA_Q, k, i] = AX[k, i, AX_Q]
        c = math.floor(-AX[k, i, AX_D] / dxc)
        SA[SA_CELL, k, i] = c
        SA[SA_MUC, k, i] = mu_profile((c + 0.5) * dxc, P, SEG, FOU, k)
        OA[OA_MU, k, i] = SA[SA_MUC, k, i]
    for j in range(RE.shape[1]):
        RE[k, j] = 0.0
        RT[k, j] = 0.0
        RC[k, j] = NO_CELL
        RM[k, j] = 0.0


@njit(**_JIT)
def reset_vehicles(P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, mask, OV, OA):
    """Put every vehicle ``k`` with ``mask[k]`` at brake onset (t = 0, v = v0, all samples v0).

    Its per-cycle outputs are cleared, and the friction it sees is that of the
    rail under each axle (the rail is not yet cleaned at onset).  In the
    calling thread for every batch size: a reset costs about a microsecond per
    vehicle, less than waking threads for any batch the suite or an env resets.
    """
    # the rows first, then the resets: a loop that tests the mask and resets in its body costs 18 ns a row
    # skipped (75 us of a vector env's 4096 rows, for one reset), one that only tests it 0.4 ns
    rows = np.empty(AX.shape[0], dtype=np.int64)
    m = 0
    for k in range(AX.shape[0]):
        rows[m] = k
        m += mask[k]
    for j in range(m):
        _reset_vehicle(rows[j], P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, OV, OA)


# Scratch of one block of up to BLOCK vehicles, flat so that every access in a
# loop is ``base + constant + index``: LLVM then proves the accesses
# independent and vectorises without runtime alias checks.  Per-axle values
# live in *lanes* ``e = i * nb + j`` (axle i, vehicle j of the block's nb) at
# ``W[F_x + e]``; per-vehicle values at ``U[U_x + j]``.  Lanes also hold copies
# of their vehicle's constants and speeds, so the per-axle work of a physics
# step is one loop over all lanes: one AVX vector for a single 4-axle vehicle.
BLOCK = 8  # vehicles per block (8 measured faster than 4 or 16: a 43 KB scratch stays in L1)
LS = BLOCK * MAX_AXLES  # stride of a lane field
NO_EDGE = -1.0e9  # SA_TPREV of an axle that has seen no tooth edge yet
# fmt: off
(F_OM, F_P, F_N, F_EOWN, F_EOTH, F_DEP, F_ARC, F_TNOF, F_WD, F_LEVEL, F_PHASE, F_SLOT, F_VALVE,
 F_STATE, F_CELL, F_MUC, F_NEXT, F_VS, F_PEND, F_DEADN, F_EPAD, F_PHI, F_TPREV,
 F_R, F_RS, F_JDT, F_Q, F_D, F_AK, F_FF, F_NAPP, F_NREL, F_NDRB, F_AIRG, F_CEPS, F_A, F_EMIN, F_IDE,
 F_MUMAX, F_REC, F_HYST, F_AF, F_AV, F_DEC, F_OWNG, F_DTDX, F_R2, F_IDN, F_HOT, F_HFL, F_PL, F_KF,
 F_KV, F_B, F_DEAD, F_SN, F_PITCH, F_EDGE,
 F_V, F_IVV, F_DVP, F_PINM, F_ACT, F_PF0, F_PF1, F_PF2, F_PF3,
 F_F0, F_PSI, F_MU, F_SL, F_AIR, F_ESL, F_EBR, F_TL, F_TL30, F_NV, F_WDON, F_DVMAX, F_PCH, F_DTH, F_IB,
 F_IPITCH, F_WDREL, F_TWDN,
 F_NEDGE, F_TFIRST, F_TLAST) = (f * LS for f in range(88))
# fmt: on
NF = 88
# fmt: off
(U_X, U_V, U_PIN, U_ACT, U_SUMF, U_DVP, U_IM, U_C0, U_C1, U_C2, U_FGRAD, U_DRAG, U_DRAGN, U_STEP,
 U_ERES, U_EGRAD, U_DX, U_NTR, U_PMAX, U_AIN, U_AINH, U_VEPS, U_TWDN, U_WDREL, U_TREST, U_DXC,
 U_PINR, U_ARL, U_PL, U_XT, U_VT, U_FC, U_TC, U_TCM, U_TCK, U_TCC, U_TCD, U_GG, U_LT, U_MC, U_MB,
 U_MW, U_HGC, U_HGB, U_HB, U_HT, U_LI, U_LP, U_QS, U_PF, U_PFDV, U_PFNV, U_SEED, U_NOISE, U_TCA, U_ACT0, U_XNX, U_PINB,
 U_FILL) = (f * BLOCK for f in range(59))
# fmt: on
U_PT = 59 * BLOCK  # the pad-friction table: U[U_PT + (a * PF_NN + b) * BLOCK + j]
# The two table columns around the vehicle speed (_broadcast): their index (-1: none yet), the lower column and
# the difference to the upper one, U[U_PFLO + b * BLOCK + j]; then the speed's fraction between them
U_PFIA = U_PT + PF_NV * PF_NN * BLOCK
U_PFLO = U_PFIA + BLOCK
U_PFDF = U_PFLO + PF_NN * BLOCK
U_PFT = U_PFDF + PF_NN * BLOCK
# U_FILL: the last rail cell described (_fill_cells); U_XNX: where the next axle enters a cell;
# U_TWDN: the safety timer in sensor samples; U_AINH: exp(-dt / (2 tau_in)); U_ARL: relay decay over
# dt; U_GG: g * gradient; U_QS: static axle load
NUF = 59 + (PF_NV + 2) * PF_NN + 2

# fmt: off
_SA_TO_F = ((SA_OM, F_OM), (SA_P, F_P), (SA_N, F_N), (SA_EOWN, F_EOWN), (SA_EOTH, F_EOTH),
            (SA_DEP, F_DEP), (SA_ARC, F_ARC), (SA_TNOF, F_TNOF), (SA_WD, F_WD), (SA_LEVEL, F_LEVEL),
            (SA_PHASE, F_PHASE), (SA_SLOT, F_SLOT), (SA_CELL, F_CELL), (SA_MUC, F_MUC),
            (SA_VALVE, F_VALVE), (SA_VS, F_VS), (SA_STATE, F_STATE), (SA_PEND, F_PEND),
            (SA_DEADN, F_DEADN), (SA_EPAD, F_EPAD), (SA_PHI, F_PHI), (SA_TPREV, F_TPREV), (SA_Q, F_Q))
# fmt: on
# Plain copies of _load_block (and _store_block's way back), as tables: a loop over a constant table is typed and
# lowered once, a statement per value 50 times (the copies were half of _load_block's first compile, 2 s; the
# values are the same).
# fmt: off
_SV_TO_U = ((SV_X, U_X), (SV_V, U_V), (SV_PIN, U_PIN), (SV_DVP, U_DVP), (SV_STEP, U_STEP), (SV_XT, U_XT),
            (SV_VT, U_VT), (SV_PINR, U_PINR), (SV_FC, U_FC))
_P_TO_U = ((P_C0, U_C0), (P_C1, U_C1), (P_C2, U_C2), (P_DRAG, U_DRAG), (P_PMAX, U_PMAX), (P_VEPS, U_VEPS),
           (P_WDREL, U_WDREL), (P_TREST, U_TREST), (P_DXC, U_DXC), (FX_LAG, U_PL), (P_TC_K, U_TCK), (P_TC_C, U_TCC),
           (P_TC_DEC, U_TCD), (FX_LOAD, U_LT), (P_LT_MC, U_MC), (P_LT_MB, U_MB), (P_LT_MW, U_MW),
           (P_LT_HGC, U_HGC), (P_LT_HGB, U_HGB), (P_LT_HB, U_HB), (P_LT_HT, U_HT), (P_LT_I, U_LI), (P_LT_P, U_LP),
           (FX_PAD, U_PF), (P_PF_NV, U_PFNV), (P_SN_SEED, U_SEED))
_P_TO_F = ((P_AK, F_AK), (P_FF, F_FF), (P_CEPS, F_CEPS), (P_APOL, F_A), (P_EMIN, F_EMIN), (P_MUMAX, F_MUMAX),
           (FX_RECOVERY, F_REC), (FX_HYST, F_HYST), (P_PF_FLOOR, F_HFL), (FX_LAG, F_PL), (P_PL_B, F_B),
           (P_PL_DEAD, F_DEAD), (FX_SENSOR, F_SN), (P_SN_PITCH, F_PITCH), (P_SN_EDGE, F_EDGE))
_U_ZERO = (U_ERES, U_EGRAD, U_DX, U_NTR)
_F_ZERO = (F_NEDGE, F_TFIRST, F_TLAST)
# fmt: on
# fmt: off
_F_TO_OA = ((F_SL, OA_SLIDE), (F_PSI, OA_PSI), (F_MU, OA_MU), (F_AIR, OA_AIR), (F_ESL, OA_ESLIDE),
            (F_EBR, OA_EBRAKE), (F_TL, OA_TLOCK), (F_TL30, OA_TLOCK30), (F_NV, OA_NVENT),
            (F_WDON, OA_WDON), (F_DVMAX, OA_DVMAX))
# fmt: on


@njit(**_PASS)
def _load_block(k0, nb, P, AX, SV, SA, levels, W, U):
    """Copy a block's state into the scratch, derive the constants, apply the new levels."""
    nax = AX.shape[1]
    for j in range(nb):
        k = k0 + j
        Pk = P[k]
        dt = Pk[P_DT]
        for f_sv, f_u in _SV_TO_U:
            U[f_u + j] = SV[k, f_sv]
        for f_p, f_u in _P_TO_U:
            U[f_u + j] = Pk[f_p]
        for f_u in _U_ZERO:
            U[f_u + j] = 0.0
        act = 0.0 if SV[k, SV_DONE] > 0.0 else 1.0
        U[U_ACT + j] = act
        U[U_ACT0 + j] = act
        U[U_IM + j] = 1.0 / Pk[P_M]
        U[U_FGRAD + j] = Pk[P_M] * G_ACC * Pk[P_GRAD]
        U[U_GG + j] = G_ACC * Pk[P_GRAD]
        U[U_DRAGN + j] = Pk[P_DRAG_T] / dt - 0.5
        U[U_AIN + j] = math.exp(-dt / Pk[P_TAU_IN])
        U[U_AINH + j] = math.exp(-0.5 * dt / Pk[P_TAU_IN])
        U[U_TWDN + j] = Pk[P_TWD] / (Pk[P_NS] * dt) + 1e-9
        pl = Pk[FX_LAG]
        U[U_ARL + j] = math.exp(-dt / Pk[P_PL_RELAY]) if Pk[P_PL_RELAY] > 0.0 else 0.0
        U[U_TC + j] = Pk[FX_COUPLING] * (1.0 - Pk[P_DRAG])  # a hauled drag test is not coupled
        U[U_TCM + j] = 1.0 / Pk[P_TC_M] if Pk[P_TC_M] > 0.0 else 0.0
        U[U_TCA + j] = Pk[P_TC_ADH] * G_ACC / AX.shape[1]  # times the sum of the axles' mu
        U[U_QS + j] = AX[k, 0, AX_Q]
        U[U_PFDV + j] = 1.0 / Pk[P_PF_DV]
        U[U_PFIA + j] = -1.0
        for t in range(PF_NV * PF_NN):
            U[U_PT + t * BLOCK + j] = Pk[P_PF_TAB + t]
        U[U_NOISE + j] = Pk[P_SN_NOISE] * Pk[FX_SENSOR]
        dec = math.exp(-dt / Pk[P_TREST])
        p_max = Pk[P_PMAX]
        psi0 = orifice_psi(P_ATM / (p_max + P_ATM), Pk[P_PL_B], 1.0 / (1.0 - Pk[P_PL_B])) if pl > 0.0 else 1.0
        for i in range(nax):
            e = i * nb + j
            for f_sa, f_w in _SA_TO_F:
                W[nn(f_w + e)] = SA[f_sa, k, i]
            for f_w, _ in _F_TO_OA:
                W[nn(f_w + e)] = 0.0
            for f_p, f_w in _P_TO_F:
                W[nn(f_w + e)] = Pk[f_p]
            for f_w in _F_ZERO:
                W[nn(f_w + e)] = 0.0
            W[nn(F_NEXT + e)] = (W[nn(F_CELL + e)] + 1.0) * Pk[P_DXC]
            r = AX[k, i, AX_RT]
            W[nn(F_R + e)], W[nn(F_JDT + e)], W[nn(F_R2 + e)] = r, Pk[P_J] / dt, r * r
            W[nn(F_RS + e)] = Pk[P_R] * (1.0 + Pk[P_SN_RERR] * Pk[FX_SENSOR])  # radius the speed sensor uses
            W[nn(F_D + e)] = AX[k, i, AX_D]
            W[nn(F_NAPP + e)] = Pk[P_ETA] * Pk[P_IP]
            W[nn(F_NREL + e)] = (2.0 - Pk[P_ETA]) * Pk[P_IP]
            W[nn(F_NDRB + e)] = Pk[P_ND] * Pk[P_RB]  # Barna, eq. 7 without mu_p
            W[nn(F_AIRG + e)] = Pk[P_VC] / P_ATM  # [NL/Pa]
            W[nn(F_IDE + e)] = 1.0 / (Pk[P_ELIM] - Pk[P_EMIN])
            W[nn(F_AF + e)] = math.exp(-dt / Pk[P_TF])
            W[nn(F_AV + e)] = math.exp(-dt / Pk[P_TV])
            W[nn(F_DEC + e)] = dec
            W[nn(F_OWNG + e)] = Pk[P_TREST] * (1.0 - dec)  # [s] E_own's response to e held over dt
            W[nn(F_DTDX + e)] = dt / Pk[P_DXC]
            W[nn(F_IDN + e)] = 1.0 / Pk[P_PF_DN]
            W[nn(F_HOT + e)] = Pk[P_PF_HOT] * Pk[FX_PAD]
            W[nn(F_IB + e)] = 1.0 / (1.0 - Pk[P_PL_B])
            W[nn(F_KF + e)] = p_max / (Pk[P_TF] * (p_max + P_ATM) * psi0)  # choked-flow gains (class docstring)
            W[nn(F_KV + e)] = p_max / (Pk[P_TV] * (p_max + P_ATM) * psi0)
            W[nn(F_IPITCH + e)] = 1.0 / Pk[P_SN_PITCH] if Pk[FX_SENSOR] > 0.0 else 1.0
            W[nn(F_WDREL + e)], W[nn(F_TWDN + e)] = U[U_WDREL + j], U[U_TWDN + j]
            lv = float(levels[k, i])
            if lv != W[nn(F_LEVEL + e)] and act > 0.0:  # a new level restarts its pattern (model.md §4)
                W[nn(F_LEVEL + e)] = lv
                W[nn(F_PHASE + e)] = 0.0
                W[nn(F_SLOT + e)] = 0.0
    for j in range(nb):
        _next_entry(j, nb, nax, W, U)
        # the cells described so far: every cell up to one past the leading axle's (the last window's
        # fill reached further); at onset none, so the first fill covers all the axles from the last one
        lo = hi = W[F_CELL + j]
        for i in range(1, nax):
            lo, hi = min(lo, W[nn(F_CELL + i * nb + j)]), max(hi, W[nn(F_CELL + i * nb + j)])
        U[U_FILL + j] = lo if U[U_STEP + j] == 0.0 else hi
    _broadcast(nb, nax, W, U, nb > 0)  # pad: always (a bool, not the literal True: one compiled _broadcast)


@njit(forceinline=True, **_JIT)
def nn(k):
    """Index ``k`` (an int64 that is never negative) as unsigned: numba then leaves out its wraparound.

    Numba adds the array's length to a negative signed index; where LLVM cannot prove ``k >= 0``
    (``i * nb + j`` with a run-time ``nb``), every access pays a compare and a select, and a loop of
    them does not vectorise: the broadcast of :func:`_broadcast` took 2.3 times as long (measured).
    """
    return np.uint64(k)


@njit(**_PASS)
def _broadcast(nb, nax, W, U, pad):
    """Copy each vehicle's speed, last speed change, demand, state and pad-friction column into its lanes.

    Pad friction (effect ``pad_friction``): the table is interpolated in the
    vehicle speed here (``a + (b - a) t``, exact where the table is flat, so
    the constant ``mu_p`` of the base model comes through unchanged) and in
    the clamping force per lane in :func:`_axles`.  Without ``pad`` (no vehicle
    of the block has the effect, so every table is flat) the columns written
    when the block was loaded stay valid and are not rewritten.  The two table
    columns around each vehicle's speed (``a`` and ``b - a``) are kept in ``U``
    and copied again only when the speed crosses a table point, so that the
    interpolation runs in the vectorised copy loop instead of reading the
    table vehicle by vehicle (with the unsigned lane indices of :func:`nn`,
    the whole pass went from 15 % to 4 % of a cycle with every effect on,
    sampled with ``perf``).
    """
    for j in range(nb):
        U[U_SUMF + j] = 1.0 / max(U[U_V + j], U[U_VEPS + j])  # (scratch use: 1 / max(v, v_eps))
        pin_mid = U[U_PMAX + j] - (U[U_PMAX + j] - U[U_PIN + j]) * U[U_AINH + j]  # mid-step p_in
        U[U_PINB + j] = U[U_PINR + j] if U[U_PL + j] > 0.0 else pin_mid  # after the relay valve (pneumatic_lag)
    if pad:
        # Columns ia and ia + 1 of the table are copied only when ia changes (a few times in a run), so
        # that the interpolation, a + (b - a) t, vectorises instead of reading the table row by row.
        moved = 0
        for j in range(nb):
            a = min(U[U_V + j] * U[U_PFDV + j], U[U_PFNV + j] - 1.0)
            ia = float(min(int(a), int(U[U_PFNV + j]) - 2))
            U[U_PFT + j] = a - ia
            moved += 1 if ia != U[U_PFIA + j] else 0
        if moved > 0:
            for j in range(nb):
                a = min(U[U_V + j] * U[U_PFDV + j], U[U_PFNV + j] - 1.0)
                ia = min(int(a), int(U[U_PFNV + j]) - 2)
                if ia == U[U_PFIA + j]:
                    continue
                U[U_PFIA + j] = ia
                for b in range(PF_NN):
                    lo = U[U_PT + (ia * PF_NN + b) * BLOCK + j]
                    U[U_PFLO + b * BLOCK + j] = lo
                    U[U_PFDF + b * BLOCK + j] = U[U_PT + ((ia + 1) * PF_NN + b) * BLOCK + j] - lo
    for i in range(nax):  # axle-major, so that each copy is one contiguous run of lanes
        for j in range(nb):
            e = i * nb + j
            W[nn(F_V + e)] = U[U_V + j]
            W[nn(F_IVV + e)] = U[U_SUMF + j]
            W[nn(F_DVP + e)] = U[U_DVP + j]
            W[nn(F_PINM + e)] = U[U_PINB + j]
            W[nn(F_ACT + e)] = U[U_ACT + j]
            if pad:  # the column interpolated per lane, in the same pass (LLVM takes the test out of the loop)
                t = U[U_PFT + j]
                W[nn(F_PF0 + e)] = U[U_PFLO + j] + U[U_PFDF + j] * t
                W[nn(F_PF1 + e)] = U[U_PFLO + BLOCK + j] + U[U_PFDF + BLOCK + j] * t
                W[nn(F_PF2 + e)] = U[U_PFLO + 2 * BLOCK + j] + U[U_PFDF + 2 * BLOCK + j] * t
                W[nn(F_PF3 + e)] = U[U_PFLO + 3 * BLOCK + j] + U[U_PFDF + 3 * BLOCK + j] * t


@njit(**_PASS)
def _store_block(k0, nb, nax, SV, SA, OV, OA, W, U):
    """Write a block's scratch back into the state and output arrays."""
    for j in range(nb):
        k = k0 + j
        for f_sv, f_u in _SV_TO_U:
            SV[k, f_sv] = U[f_u + j]
        OV[k, OV_DX], OV[k, OV_ERES], OV[k, OV_EGRAD] = U[U_DX + j], U[U_ERES + j], U[U_EGRAD + j]
        OV[k, OV_NTR] = U[U_NTR + j]
        for i in range(nax):
            e = i * nb + j
            for f_sa, f_w in _SA_TO_F:
                SA[f_sa, k, i] = W[f_w + e]
            for f_w, f_oa in _F_TO_OA:
                OA[f_oa, k, i] = W[f_w + e]


@njit(**_PASS)
def _valves(nl, nb, W, U):
    """At the start of a sensor window: each lane's valve command (model.md §4) and the watchdog.

    A level's pattern gives the state of each valve slot; the WSP safety timer
    (EN 15595 §5.1.4) forces F once the valve has not been in F for more than
    ``T_wd`` and holds it until ``p >= wd_release * p_in``.  Both run at the
    sensor rate ``T_s`` (our choice: the timer is ECU software; at 10 ms the
    release overshoots 0.9 p_in by at most 0.3 %).  With ``pneumatic_lag`` a
    changed command waits ``dead_time`` before the valve follows
    (in :func:`_axles`).
    """
    for e in range(nl):  # branch-free, lane constants only: vectorises
        act = W[F_ACT + e] > 0.0
        new_slot = W[F_SLOT + e] == 0.0
        st = valve_state(W[F_LEVEL + e], W[F_PHASE + e])
        valve = st if new_slot else W[F_VALVE + e]
        W[F_VALVE + e] = valve
        W[F_NV + e] += 1.0 if (new_slot and st < 0.0 and act) else 0.0
        release = W[F_P + e] >= W[F_WDREL + e] * W[F_PINM + e]
        wd = 1.0 if (W[F_TNOF + e] > W[F_TWDN + e] or (W[F_WD + e] > 0.0 and not release)) else 0.0
        W[F_WD + e] = wd
        W[F_WDON + e] = max(W[F_WDON + e], wd)
        state = 1.0 if wd > 0.0 else valve
        lag = W[F_PL + e] > 0.0
        changed = lag and state != W[F_PEND + e]
        c = 1.0 if changed else 0.0  # exact blends (a select of two loads does not vectorise)
        W[F_DEADN + e] = W[F_DEAD + e] * c + W[F_DEADN + e] * (1.0 - c)
        W[F_PEND + e] = state
        ln = 1.0 if lag else 0.0
        W[F_STATE + e] = W[F_STATE + e] * ln + state * (1.0 - ln)
        W[F_TNOF + e] = 0.0 if state > 0.0 else W[F_TNOF + e] + (1.0 if act else 0.0)


@njit(**_PASS)
def _advance_slots(nl, nvs, W):
    """At the end of a sensor window: the patterns advance one slot every T_v."""
    for e in range(nl):
        slot = W[F_SLOT + e] + W[F_ACT + e]
        wrap = slot >= nvs
        W[F_SLOT + e] = 0.0 if wrap else slot
        ph = W[F_PHASE + e] + 1.0
        ph = 0.0 if ph >= pattern_len(W[F_LEVEL + e]) else ph
        W[F_PHASE + e] = ph if wrap else W[F_PHASE + e]


@njit(**_PASS)
def _axles(nl, dt, W):
    """One physics step of every lane: cylinder, clamp, adhesion, wheel, energies, cleaning.

    The wheel is integrated semi-implicitly with the vehicle's speed change
    of the previous step standing in for this step's (it enters only the
    linearisation, a second-order effect).  The parts of the effects
    (pad friction over clamping force, the orifice pressure, the tooth wheel's
    rotation) run in every block: a copy of the loop without them was 5 %
    faster for the base model but doubled the compile time.
    """
    for e in range(nl):
        act = W[F_ACT + e]
        state = W[F_STATE + e]
        p_old = W[F_P + e]
        p_in = W[F_PINM + e]
        # --- cylinder (model.md §3): exact exponential update with p_in held ---
        p_lin = (
            (p_in + (p_old - p_in) * W[F_AF + e]) if state > 0.0 else (p_old * W[F_AV + e] if state < 0.0 else p_old)
        )
        p_new = W[F_PCH + e] if W[F_PL + e] > 0.0 else p_lin  # pneumatic_lag: the orifice law
        p_new = p_new if act > 0.0 else p_old
        W[F_AIR + e] += max(p_new - p_old, 0.0) * W[F_AIRG + e]
        W[F_P + e] = p_new
        # --- clamp and brake torque (model.md §5); pad friction over force and energy ---
        Ncl = clamp_force(W[F_N + e], p_new, W[F_AK + e], W[F_FF + e], W[F_NAPP + e], W[F_NREL + e], W[F_HYST + e])
        W[F_N + e] = Ncl
        mu_p = pad_mu(
            Ncl * W[F_IDN + e],
            W[F_PF0 + e],
            W[F_PF1 + e],
            W[F_PF2 + e],
            W[F_PF3 + e],
            W[F_HOT + e] * W[F_EPAD + e],
            W[F_HFL + e],
        )
        Mb = Ncl * W[F_NDRB + e] * mu_p
        # --- adhesion (model.md §6-7) ---
        muc = W[F_MUC + e]
        mu_rec = cleaned_mu(muc, max(W[F_MUMAX + e], muc), W[F_EOWN + e] + W[F_EOTH + e], W[F_EMIN + e], W[F_IDE + e])
        mu = mu_rec if W[F_REC + e] > 0.0 else muc
        Q, r = W[F_Q + e], W[F_R + e]
        v, ivv, dv = W[F_V + e], W[F_IVV + e], W[F_DVP + e]
        om_old = W[F_OM + e]
        w = v - om_old * r
        psi, dF = polach(w, ivv, mu, Q, W[F_CEPS + e], W[F_A + e])
        F0 = psi * Q
        kk = max(dF, 0.0)
        # --- wheel (Barna, eq. 10), semi-implicit ---
        om_new = om_old + (r * (F0 + kk * dv) - Mb) / (W[F_JDT + e] + kk * W[F_R2 + e])
        om_new = max(om_new, 0.0)  # wheels never turn backwards; a lock holds statically
        om_new = om_new if act > 0.0 else om_old
        dom = om_new - om_old
        F_lin = F0 + kk * (dv - r * dom)
        om_mid = 0.5 * (om_old + om_new)
        v_mid = v + 0.5 * dv
        brake_work = (r * F_lin - W[F_JDT + e] * dom) * om_mid * dt * act
        W[F_EBR + e] += brake_work
        W[F_EPAD + e] += brake_work if W[F_HOT + e] > 0.0 else 0.0  # the pads' heat, where hot pads act
        W[F_ESL + e] += F0 * (v_mid - r * om_mid) * dt * act
        s = w * ivv
        W[F_SL + e] = s
        # --- own conditioning and rail deposit (HIL-WSP rig, eqs. 2-4) ---
        en = abs(F0 * s) * W[F_REC + e] * act  # [J/m]
        dec = W[F_DEC + e] if act > 0.0 else 1.0
        W[F_EOWN + e] = W[F_EOWN + e] * dec + en * W[F_OWNG + e]
        W[F_EOTH + e] *= dec
        W[F_DEP + e] = W[F_DEP + e] * dec + en * v_mid * W[F_DTDX + e]
        # --- sensor arc (at the radius the sensor assumes), lock, outputs ---
        W[F_DTH + e] = om_mid * dt * act
        W[F_ARC + e] += W[F_RS + e] * om_mid * dt
        locked = (om_new * r < LOCK_SPEED) and act > 0.0
        W[F_TL + e] += dt if locked else 0.0
        W[F_TL30 + e] += dt if (locked and v > LOCK_VEH_SPEED) else 0.0
        W[F_DVMAX + e] = max(W[F_DVMAX + e], (v - om_new * r) * act)
        W[F_OM + e] = om_new
        W[F_F0 + e] = F0
        W[F_PSI + e] = psi
        W[F_MU + e] = mu


@njit(**_PASS)
def _lag(nl, dt, W):
    """Effect ``pneumatic_lag``: the valve's dead time and the orifice flow, into ``F_PCH``.

    The valve takes up a changed command exactly ``dead_time`` later.  The
    cylinder fills and vents through orifices (ISO 6358): from ``p_in``,
    ``dp/dt = K_F P_u psi(P_d / P_u)`` with absolute ``P_u = p_in + p_atm``,
    ``P_d = p + p_atm``; to atmosphere, ``dp/dt = -K_V P_u psi(p_atm / P_u)``
    with ``P_u = p + p_atm``: choked (constant) flow at high pressure ratios,
    falling to zero as the pressures meet; explicit Euler (rates are far below
    ``1/dt``), clipped at the ends.  One orifice per lane: the fill's when
    filling, else the vent's.
    """
    for e in range(nl):
        lag = W[F_PL + e] > 0.0
        n = W[F_DEADN + e]
        take = 1.0 if (lag and n <= 0.0) else 0.0
        st0 = W[F_STATE + e]
        st = st0 + (W[F_PEND + e] - st0) * take  # small integers: exact (a select of two loads does not vectorise)
        W[F_STATE + e] = st
        W[F_DEADN + e] = n - 1.0 if (lag and n > 0.0 and W[F_ACT + e] > 0.0) else n
        p = W[F_P + e]
        p_in = W[F_PINM + e]
        filling = st > 0.0
        Pu = p_in + P_ATM if filling else p + P_ATM
        Pd = p + P_ATM if filling else P_ATM
        b = W[F_B + e]
        z = (Pd - b * Pu) * W[F_IB + e]  # Pu * psi(Pd / Pu) = sqrt(Pu^2 - z^2) unchoked: no division
        Pu_psi = Pu if Pd <= b * Pu else math.sqrt(max(0.0, Pu * Pu - z * z))
        fl = 1.0 if filling else 0.0
        flow = (W[F_KF + e] * fl + W[F_KV + e] * (1.0 - fl)) * Pu_psi * dt  # exact blend, as above
        fill = min(p + flow, max(p_in, p))
        vent = max(p - flow, 0.0)
        W[F_PCH + e] = fill if filling else (vent if st < 0.0 else p)


@njit(**_PASS)
def _edges(nl, dt, t0, W):
    """Effect ``sensor``: tooth edges passed in this step, with their times inside the window.

    An edge passes each ``2 pi / teeth`` of wheel rotation; the rotation is
    linear over the step, so edge times are interpolated exactly.  ``t0`` is
    the step's start within the sensor window [s].
    """
    for e in range(nl):  # branch-free, so that it vectorises; lanes without the effect keep their values
        sn = W[F_SN + e] > 0.0
        pitch = W[F_PITCH + e] if sn else 1.0
        dth = W[F_DTH + e]
        phi0 = W[F_PHI + e]
        phi = phi0 + dth
        n = math.floor(phi * W[F_IPITCH + e])
        hit = sn and n >= 1.0
        idt = dt / max(dth, 1e-300)  # dth > 0 wherever an edge passed (phi0 < pitch)
        W[F_TFIRST + e] = t0 + (pitch - phi0) * idt if (hit and W[F_NEDGE + e] == 0.0) else W[F_TFIRST + e]
        W[F_TLAST + e] = t0 + (n * pitch - phi0) * idt if hit else W[F_TLAST + e]
        W[F_NEDGE + e] += n if hit else 0.0
        W[F_PHI + e] = phi - n * pitch if sn else phi0


@njit(**_PASS)
def _vehicles(nb, nax, dt, W, U, coupled, lag, load):
    """One physics step of every vehicle (model.md §8): translation, resistance, gradient, demand.

    Effects: ``train_coupling`` adds the coupler force between the vehicle and
    the rest of the train (HIL-bench 2020, eq. 7: spring and damper; the rest brakes
    with ``rest_decel * p_in / p_max``, at most ``adhesion_use * g`` times the
    mean friction this vehicle's axles see), integrated with the vehicle's
    explicit step; ``load_transfer`` sets the next step's axle loads from this
    step's deceleration and rail forces (HIL-WSP rig, eq. 1, :func:`axle_loads`);
    ``pneumatic_lag`` passes ``p_in`` through the relay's first-order lag.

    Only blocks with a vehicle that has an effect run its loop (``coupled``,
    ``lag``, ``load``); the translation itself is one branch-free loop over
    the block's vehicles.  Returns how many runs end in this step (standstill,
    or a drag test's time over: :func:`_check_end`'s test), so that the
    stepper runs :func:`_check_end`'s scalar loop only then.
    """
    for j in range(nb):
        U[U_SUMF + j] = 0.0
    for i in range(nax):
        for j in range(nb):
            U[U_SUMF + j] += W[nn(F_F0 + i * nb + j)]
    if coupled:  # branch-free over the block; uncoupled vehicles keep F_c = 0 and the train's state
        for j in range(nb):
            U[U_FC + j] = 0.0  # (scratch use: the sum of the axles' mu)
        for i in range(nax):
            for j in range(nb):
                U[U_FC + j] += W[nn(F_MU + i * nb + j)]
        for j in range(nb):
            on = U[U_TC + j] > 0.0 and U[U_ACT + j] > 0.0
            v = U[U_V + j]
            vt = U[U_VT + j]
            F_c = U[U_TCK + j] * (U[U_XT + j] - U[U_X + j]) + U[U_TCC + j] * (vt - v)
            demand = U[U_PIN + j] / U[U_PMAX + j]
            a_rest = min(U[U_TCD + j] * demand, U[U_TCA + j] * U[U_FC + j])
            vt_new = max(vt - dt * (a_rest + U[U_GG + j] + F_c * U[U_TCM + j]), 0.0)
            U[U_XT + j] = U[U_XT + j] + 0.5 * (vt + vt_new) * dt if on else U[U_XT + j]
            U[U_VT + j] = vt_new if on else vt
            U[U_FC + j] = F_c if on else 0.0
    if lag:  # relay valve: first-order lag, input (the mid-step p_in) held over the step
        for j in range(nb):
            p_max = U[U_PMAX + j]
            pin_mid = p_max - (p_max - U[U_PIN + j]) * U[U_AINH + j]
            relay = pin_mid + (U[U_PINR + j] - pin_mid) * U[U_ARL + j]
            U[U_PINR + j] = relay if (U[U_PL + j] > 0.0 and U[U_ACT + j] > 0.0) else U[U_PINR + j]
    ending = 0  # vehicles whose run ends in this step (the test of _check_end, branch-free here)
    for j in range(nb):  # branch-free: vectorises over the block
        act = U[U_ACT + j]
        v = U[U_V + j]
        F_res = U[U_C0 + j] + U[U_C1 + j] * v + U[U_C2 + j] * v * v
        braked = max(v - dt * (U[U_SUMF + j] + F_res + U[U_FGRAD + j] - U[U_FC + j]) * U[U_IM + j], 0.0)
        v_new = v if (U[U_DRAG + j] > 0.0 or act == 0.0) else braked
        a = act * 0.5 * (v + v_new) * dt
        U[U_ERES + j] += F_res * a
        U[U_EGRAD + j] += U[U_FGRAD + j] * a
        U[U_DX + j] += a
        U[U_X + j] += a
        U[U_DVP + j] = v_new - v
        U[U_V + j] = v_new
        p_max = U[U_PMAX + j]
        p_in = p_max - (p_max - U[U_PIN + j]) * U[U_AIN + j]  # Barna, eq. 1, exact
        U[U_PIN + j] = p_in if act > 0.0 else U[U_PIN + j]
        step = U[U_STEP + j] + act
        U[U_STEP + j] = step
        over = step >= U[U_DRAGN + j] if U[U_DRAG + j] > 0.0 else v_new < STOP_SPEED
        ending += 1 if (over and act > 0.0) else 0
    if load:
        for j in range(nb):  # branch-free over the block (vectorises); other vehicles keep their loads
            on = U[U_LT + j] > 0.0 and U[U_ACT + j] > 0.0
            vdot = U[U_DVP + j] / dt
            Twa = -0.5 * (W[F_F0 + j] + W[nn(F_F0 + nb + j)])  # rail force on each front wheelset, along motion
            Twp = -0.5 * (W[nn(F_F0 + 2 * nb + j)] + W[nn(F_F0 + 3 * nb + j)])
            q1, q2, q3, q4 = axle_loads(
                U[U_MC + j],
                U[U_MB + j],
                U[U_MW + j],
                U[U_HGC + j],
                U[U_HGB + j],
                U[U_HB + j],
                U[U_HT + j],
                U[U_LI + j],
                U[U_LP + j],
                vdot,
                Twa,
                Twp,
                U[U_FC + j],
            )
            q_min = 0.01 * U[U_QS + j]  # a wheel never lifts off in this quasi-static model
            W[F_Q + j] = max(q1, q_min) if on else W[F_Q + j]
            W[nn(F_Q + nb + j)] = max(q2, q_min) if on else W[nn(F_Q + nb + j)]
            W[nn(F_Q + 2 * nb + j)] = max(q3, q_min) if on else W[nn(F_Q + 2 * nb + j)]
            W[nn(F_Q + 3 * nb + j)] = max(q4, q_min) if on else W[nn(F_Q + 3 * nb + j)]
    return ending


@njit(**_PASS)
def _enter_cells(k0, nb, nax, dt, P, SEG, FOU, RE, RT, RC, RM, W, U):
    """Axles that entered a new rail cell: profile and the other axles' deposits (model.md §7).

    The cell an axle leaves gets its (decayed) deposit, added to what earlier
    axles left there (decayed since their pass); the cell it enters gives it
    the others' energy, which then decays with ``t_rest`` while it is there.
    Axles move less than a cell per step (checked when the run is packed).
    """
    for j in range(nb):
        x = U[U_X + j]
        if U[U_ACT + j] == 0.0 or x < U[U_XNX + j]:  # no axle of the vehicle reached its next cell
            continue
        for i in range(nax):
            e = i * nb + j
            if x - W[nn(F_D + e)] < W[nn(F_NEXT + e)]:
                continue
            k = nn(k0 + j)
            dxc = U[U_DXC + j]
            t_now = U[U_STEP + j] * dt
            t_rest = U[U_TREST + j]
            old = W[nn(F_CELL + e)]
            c = old + 1.0
            mu_old = W[nn(F_MUC + e)]
            W[nn(F_MUC + e)] = RM[k, int(c) & (RING - 1)]  # written by _fill_cells
            if W[nn(F_REC + e)] > 0.0:  # decay by exp_neg: past 40 t_rest a deposit keeps exp(-40) of itself
                slot = int(old) & (RING - 1)
                if RC[k, slot] == old:
                    RE[k, slot] = RE[k, slot] * exp_neg((t_now - RT[k, slot]) / t_rest) + W[nn(F_DEP + e)]
                else:  # the cell the axle stood in at onset: nobody entered it in the run
                    RE[k, slot] = W[nn(F_DEP + e)]
                    RC[k, slot] = old
                    RM[k, slot] = mu_old
                RT[k, slot] = t_now
                slot = int(c) & (RING - 1)
                if RC[k, slot] == c:
                    W[nn(F_EOTH + e)] = RE[k, slot] * exp_neg((t_now - RT[k, slot]) / t_rest)
                else:
                    W[nn(F_EOTH + e)] = 0.0
                W[nn(F_DEP + e)] = 0.0
            W[nn(F_CELL + e)] = c
            W[nn(F_NEXT + e)] = (c + 1.0) * dxc
        _next_entry(j, nb, nax, W, U)


@njit(**_PASS)
def _next_entry(j, nb, nax, W, U):
    """``U_XNX``: a vehicle position below which no axle of vehicle ``j`` has reached its next cell.

    Lowered by a margin far above the rounding of ``x - d`` (positions are
    below 1e6 m), so that skipping a vehicle is exact; the per-axle test decides.
    """
    xn = W[F_NEXT + j] + W[F_D + j]
    for i in range(1, nax):
        xn = min(xn, W[nn(F_NEXT + i * nb + j)] + W[nn(F_D + i * nb + j)])
    U[U_XNX + j] = xn - 1e-6


@njit(**_PASS)
def _fill_cells(k0, nb, nax, ahead, P, SEG, FOU, RE, RT, RC, RM, W, U):
    """The rail cells any axle can reach in the next ``ahead - 1`` steps get their ``mu_min``.

    A cell is described once per vehicle, when it first comes within reach of
    any axle, as the ring record ``(RC, RM)`` with no deposit yet (``RE = 0``,
    so the first deposit ``0 exp(.) + dep`` is exact); the axles then read it
    in :func:`_enter_cells`.  This keeps the profile's cosines out of the
    physics step (in it, the code alone slowed the whole step down) and
    evaluates each cell once instead of once per axle.  Axles move less than
    a cell per step (checked when the run is packed), so ``ahead = T_s / dt + 1``
    cells past the leading axle, refilled every sensor window, always cover
    what they reach.  The cells are described as one run from ``U_FILL + 1``
    (the last one described): the trailing axles' reach lies inside it, and
    the ring holds the whole vehicle's span (checked when the run is packed),
    so only the leading axle's few new cells are looked at per window.
    """
    for j in range(nb):
        if U[U_ACT + j] == 0.0:
            continue
        k = k0 + j
        dxc = U[U_DXC + j]
        top = W[F_CELL + j]
        for i in range(1, nax):
            top = max(top, W[nn(F_CELL + i * nb + j)])
        top += ahead
        c = U[U_FILL + j] + 1.0
        while c <= top:
            slot = int(c) & (RING - 1)
            if RC[k, slot] != c:
                RM[k, slot] = mu_profile((c + 0.5) * dxc, P, SEG, FOU, k)
                RC[k, slot] = c
                RE[k, slot] = 0.0
                RT[k, slot] = 0.0
            c += 1.0
        U[U_FILL + j] = max(U[U_FILL + j], top)


@njit(**_PASS)
def _sample_sensors(k0, nb, nax, ns, dt, TR, trace, W, U, Z, w):
    """At the end of a sensor window: each axle's speed sample (model.md §10).

    Base model: the exact mean circumferential speed over the window.  Effect
    ``sensor`` (WSP Simulink model, §2.4.1): the tooth edges seen in the window give
    ``(n - 1)`` pitches over the time between the first and last edge (or,
    without edge timing, ``n`` pitches over ``T_s``); with one edge, the time
    since the previous edge; with none, the speed can be no higher than one
    pitch over the time since the last edge.  Then Gaussian noise, and the
    radius the ECU assumes.
    """
    T_s = ns * dt
    inv_T = 1.0 / T_s
    for e in range(nax * nb):
        act = W[F_ACT + e] > 0.0
        W[F_VS + e] = W[F_ARC + e] * inv_T if act else W[F_VS + e]
        W[F_ARC + e] = 0.0 if act else W[F_ARC + e]
    for e in range(nax * nb):
        if W[F_SN + e] == 0.0 or W[F_ACT + e] == 0.0:
            continue
        j = e % nb
        i = e // nb
        n = W[F_NEDGE + e]
        step = W[F_PITCH + e] * W[F_RS + e]  # [m] of tread per tooth
        seen = W[F_TPREV + e] > 0.5 * NO_EDGE
        vm = W[F_VS + e]
        if W[F_EDGE + e] == 0.0:
            vm = n * step * inv_T
        elif n >= 2.0:
            vm = (n - 1.0) * step / (W[F_TLAST + e] - W[F_TFIRST + e])
        elif n == 1.0 and seen:
            vm = step / (W[F_TLAST + e] - W[F_TPREV + e])
        elif seen:
            vm = min(vm, step / (T_s - W[F_TPREV + e]))
        W[F_TPREV + e] = (W[F_TLAST + e] if n >= 1.0 else W[F_TPREV + e]) - T_s if (n >= 1.0 or seen) else NO_EDGE
        W[F_NEDGE + e] = 0.0
        vm += U[U_NOISE + j] * Z[w * LS + e]  # zero without noise
        W[F_VS + e] = max(vm, 0.0)
    if trace:
        for j in range(nb):
            n = int(U[U_NTR + j])
            if U[U_ACT + j] > 0.0 and n < TR.shape[1]:
                k = k0 + j
                TR[k, n, TR_V] = U[U_V + j]
                TR[k, n, TR_X] = U[U_X + j]
                for i in range(nax):
                    TR[k, n, TR_FIXED + i] = W[F_VS + i * nb + j]
                    TR[k, n, TR_FIXED + nax + i] = W[F_P + i * nb + j]
                U[U_NTR + j] = n + 1


@njit(**_PASS)
def _sensor_noise(nb, nax, ns, nw, sensor, W, U):
    """The speed-sensor noise of each lane's ``nw`` samples in this cycle (effect ``sensor``): ``Z[w * LS + e]``.

    Drawn before the physics steps (the normal numbers need libm, which slows
    a loop it sits in); sample ``w`` of the cycle is the run's sample number
    ``step // ns + w + 1``, so the numbers depend on the run alone.
    """
    Z = np.zeros((nw if sensor else 1) * LS)
    if not sensor:
        return Z
    for j in range(nb):
        if U[U_NOISE + j] > 0.0 and U[U_ACT + j] > 0.0:
            seed = int(U[U_SEED + j])
            n0 = int(U[U_STEP + j]) // ns + 1
            for i in range(nax):
                c = s = 0.0
                for w in range(nw):
                    n = n0 + w
                    if w == 0 or n % 2 == 0:  # one Box-Muller pair serves samples 2m and 2m + 1
                        c, s = gauss_pair(seed, i, n // 2)
                    Z[w * LS + i * nb + j] = c if n % 2 == 0 else s
    return Z


@njit(**_PASS)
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


# Inlined by numba, not LLVM, into each stepper (its only callers, one call each): as a function of its own it
# was one more library that LLVM optimised with every pass linked in, before the stepper's library did the same
# again (1.5 s of LLVM in each stepper's first compile, measured).  Numba's inlining is cheap for one call site
# (for the passes, at many sites in one caller, it was not: see the module docstring).
@njit(inline="always", **_JIT)
def _cycle_block(b, bs, P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace):
    """One ECU cycle of the vehicles ``b * bs ..`` (one block)."""
    N, nax = AX.shape[0], AX.shape[1]
    dt = P[0, P_DT]
    ns, nv, nc = int(P[0, P_NS]), int(P[0, P_NV]), int(P[0, P_NC])
    nvs = nv // ns  # sensor windows per valve slot
    k0 = b * bs
    nb = min(bs, N - k0)
    nl = nax * nb
    # Effects whose loops only run where a vehicle has them.  The flags start from vehicle k0's values, typed
    # bool: from the literal False numba would also compile each pass that takes one for that literal.
    lag, sensor, pad = P[k0, FX_LAG] > 0.0, P[k0, FX_SENSOR] > 0.0, P[k0, FX_PAD] > 0.0
    coupled, load, running = P[k0, FX_COUPLING] > 0.0, P[k0, FX_LOAD] > 0.0, SV[k0, SV_DONE] == 0.0
    for k in range(k0 + 1, k0 + nb):
        lag = lag or P[k, FX_LAG] > 0.0
        sensor = sensor or P[k, FX_SENSOR] > 0.0
        pad = pad or P[k, FX_PAD] > 0.0
        coupled = coupled or P[k, FX_COUPLING] > 0.0
        load = load or P[k, FX_LOAD] > 0.0
        running = running or SV[k, SV_DONE] == 0.0
    if not running:  # every run of the block is over: nothing moves, no increments
        for k in range(k0, k0 + nb):
            OV[k, :] = 0.0
            for f in range(OA.shape[0]):
                for i in range(nax):
                    OA[f, k, i] = 0.0
        return
    W = np.empty(NF * LS)
    U = np.empty(NUF * BLOCK)
    _load_block(k0, nb, P, AX, SV, SA, levels, W, U)
    Z = _sensor_noise(nb, nax, ns, nc // ns, sensor, W, U)
    for st in range(nc):
        if st % ns == 0:
            _fill_cells(k0, nb, nax, ns + 1, P, SEG, FOU, RE, RT, RC, RM, W, U)
            _valves(nl, nb, W, U)
        if lag:
            _lag(nl, dt, W)
        _axles(nl, dt, W)
        if sensor:
            _edges(nl, dt, (st % ns) * dt, W)
        ending = _vehicles(nb, nax, dt, W, U, coupled, lag, load)
        _enter_cells(k0, nb, nax, dt, P, SEG, FOU, RE, RT, RC, RM, W, U)
        if (st + 1) % ns == 0:
            _sample_sensors(k0, nb, nax, ns, dt, TR, trace, W, U, Z, st // ns)
            _advance_slots(nl, nvs, W)
        if ending > 0:  # the scalar loop only in the step a run ends (_vehicles counts them)
            _check_end(k0, nb, dt, SV, U)
        _broadcast(nb, nax, W, U, pad)
    _store_block(k0, nb, nax, SV, SA, OV, OA, W, U)
    # --- the ECU's view at the end of the cycle (model.md §10) ---
    T_c = nc * dt
    for j in range(nb):
        if U[U_ACT0 + j] == 0.0:  # a run that was over before this cycle keeps its last view
            continue
        k = k0 + j
        vmax = SA[SA_VS, k, 0]
        for i in range(nax):
            SA[SA_ACC, k, i] = (SA[SA_VS, k, i] - SA[SA_VPREV, k, i]) / T_c
            SA[SA_VPREV, k, i] = SA[SA_VS, k, i]
            vmax = max(vmax, SA[SA_VS, k, i])
        vref = SV[k, SV_VREF]
        SV[k, SV_VREF] = min(max(vmax, vref - P[k, P_ADEC] * T_c), vref + P[k, P_AACC] * T_c)


@njit(**_PASS)
def _first_bad_level(levels):
    """Flat index of the first level outside -3..3, or -1."""
    flat = levels.ravel()
    for n in range(flat.size):
        if flat[n] < -3 or flat[n] > 3:
            return n
    return -1


@njit(nogil=True, **_JIT)
def step_blocks(b0, b1, stride, P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace):
    """Advance the vehicles of blocks ``b0, b0 + stride, ... < b1`` (of :data:`BLOCK` each) by one ECU cycle.

    Per-axle ``levels`` in -3..3.  Vehicles already done are left as they
    are (increments zero).  ``TR`` gets one row per sensor sample when
    ``trace`` is true (``OV[:, OV_NTR]`` rows).  All vehicles share ``dt``,
    ``T_s``, ``T_v`` and ``T_c``.  Returns -1, or, without stepping anything,
    the flat index of the first level outside -3..3.  Releases the GIL, so
    that :func:`step_cycle` can run disjoint block sets in threads: one
    compiled copy of the cycle serves the serial and the threaded stepper.
    """
    bad = _first_bad_level(levels)
    if bad >= 0:
        return bad
    for b in range(b0, b1, stride):
        _cycle_block(b, BLOCK, P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace)
    return -1


def n_blocks(n: int) -> int:
    """Blocks of :data:`BLOCK` vehicles in a batch of ``n``."""
    return (n + BLOCK - 1) // BLOCK


def step_cycle_serial(P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace):
    """Advance every vehicle by one ECU cycle in the calling thread (:func:`step_blocks` over all blocks)."""
    return step_blocks(0, n_blocks(AX.shape[0]), 1, P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace)


def stepper_threads(n: int) -> int:
    """Threads :func:`step_cycle` runs a batch of ``n`` vehicles on: numba's thread count, at most one per block."""
    return min(numba.get_num_threads(), n_blocks(n))


_pool: list = []  # [executor, pid]: the worker threads of step_cycle, made on first use (and after a fork)


def worker_pool(workers: int):
    """The kernel's thread pool with at least ``workers`` threads, made on first use and again after a fork.

    The threaded stepper runs its blocks there, and the vector env the rows of its reward and
    observation pass (:meth:`envs.rl.episodes.EpisodeBatch.step_out`): functions compiled with
    ``nogil=True``, so the threads run in parallel.
    """
    pid = os.getpid()
    if not _pool or _pool[1] != pid or _pool[0]._max_workers < workers:  # a forked child has none of its threads
        from concurrent.futures import ThreadPoolExecutor

        _pool[:] = [ThreadPoolExecutor(max_workers=workers, thread_name_prefix="wsp-kernel"), pid]
    return _pool[0]


def step_cycle(P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace):
    """:func:`step_cycle_serial` with the blocks spread over ``numba.get_num_threads()`` threads.

    Thread ``t`` steps blocks ``t, t + threads, ...``: the suite orders its
    rows by the expected length of their runs, so each thread gets short and
    long ones alike.  The blocks are independent (every operation is
    element-wise), so the results are those of the serial stepper.  Threads of
    a pool rather than numba's ``parallel=True``: the threaded stepper then
    needs no compile of its own (a parfor copy of the cycle cost 40 % of the
    first stepper's compile on top).
    """
    nb = n_blocks(AX.shape[0])
    nt = stepper_threads(AX.shape[0])
    args = (P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace)
    if nt <= 1:
        return step_blocks(0, nb, 1, *args)
    pool = worker_pool(nt - 1)
    futures = [pool.submit(step_blocks, t, nb, nt, *args) for t in range(1, nt)]
    bad = step_blocks(0, nb, nt, *args)
    for f in futures:  # every part checks the levels before it steps: all agree on ``bad``
        f.result()
    return bad


@njit(inline="always", **_JIT)
def cycle_one(P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace):
    """The cycle of :func:`step_cycle_one`, for a stepper that does more in the same compiled call.

    Inlined by numba into its caller, so that a caller that adds work after
    the cycle (the single env's step, :func:`envs.rl.episodes.env_step_one`:
    reward, observation and ``info`` in the same numba dispatch) is compiled
    instead of :func:`step_cycle_one`, not beside it, and steps the same
    numbers.  Numba's inlining, not LLVM's as for the passes: a function of
    its own would be one more library that LLVM optimises with the whole
    cycle linked in (5 s more of each stepper's first compile, measured);
    inlined at numba's level this small body costs nothing.
    """
    if AX.shape[0] != 1:  # so that LLVM knows N = 1 below (without it the single env's step was 7-15 % slower)
        raise ValueError("step_cycle_one steps a batch of one vehicle")
    bad = _first_bad_level(levels)
    if bad >= 0:
        return bad
    _cycle_block(0, 1, P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace)
    return -1


@njit(**_JIT)
def step_cycle_one(P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace):
    """:func:`step_cycle` of a batch of one vehicle, as a block of one (:func:`cycle_one`).

    LLVM then drops the per-vehicle loops of length one (30 % of the single
    env's kernel time).  A stepper of its own, so that one vehicle compiles
    one copy of the cycle and a batch another, each on first use.  Its results
    are those of the other steppers (every operation is element-wise).
    """
    return cycle_one(P, AX, SEG, FOU, SV, SA, RE, RT, RC, RM, levels, OV, OA, TR, trace)
