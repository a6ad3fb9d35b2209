"""Flat array layout shared by the kernel and its Python callers.

The kernel takes plain float64 arrays (struct of arrays over vehicles):

- ``P[N, NP]``: per-vehicle parameters (vehicle, run, contamination, effect flags),
- ``AX[N, n_axles, NAX]``: per-axle parameters,
- ``SEG[N, MAX_SEGMENTS, 3]`` and ``FOU[N, N_FOURIER, 2]``: the contamination profile,
- ``SV[N, NSV]``: per-vehicle state, ``SA[NSA, N, n_axles]``: per-axle state
  (field first, so one vehicle's axles are contiguous and the axle loop vectorises),
- ``RE, RT, RC[N, RING]``: the rail-energy ring buffer (energy, time of last
  update, cell id),
- ``OV[N, NOV]`` and ``OA[NOA, N, n_axles]``: per-cycle outputs.

The indices are module constants (structure, frozen into the compiled kernel);
every *value* travels in the arrays, so randomising a vehicle never recompiles.
"""

from __future__ import annotations

import math

import numpy as np

from envs.model.effects import EFFECTS
from envs.model.params import G_ACC, KMH, ModelConfig
from envs.model.rail import MAX_SEGMENTS, N_FOURIER, Contamination

# --- per-vehicle parameters P ------------------------------------------------
# fmt: off
(P_M, P_R, P_J, P_ND, P_RB, P_AK, P_FF, P_ETA, P_IP, P_MUP, P_PMAX, P_TAU_IN, P_TF, P_TV,
 P_VC, P_C0, P_C1, P_C2, P_TWD, P_WDREL, P_GRAD, P_V0, P_DRAG, P_DRAG_T, P_CEPS, P_VEPS,
 P_APOL, P_TREST, P_EMIN, P_ELIM, P_DXC, P_ADEC, P_AACC, P_MUDEF, P_MUMAX, P_NAMP, P_NSEG,
 P_DT, P_NS, P_NV, P_NC) = range(41)
# fmt: on
P_FX0 = 41  # first effect flag; flag of EFFECTS[j] is P[P_FX0 + j]
FX = {name: P_FX0 + j for j, name in enumerate(EFFECTS)}
# effect parameters (envs.model.effect_params), after the flags
_E0 = P_FX0 + len(EFFECTS)
# fmt: off
(P_LT_MC, P_LT_MB, P_LT_MW, P_LT_HGC, P_LT_HGB, P_LT_HB, P_LT_HT, P_LT_I, P_LT_P,  # load_transfer
 P_PF_DV, P_PF_NV, P_PF_DN, P_PF_HOT, P_PF_FLOOR,  # pad_friction (table at P_PF_TAB)
 P_PL_DEAD, P_PL_B, P_PL_RELAY,  # pneumatic_lag
 P_SN_PITCH, P_SN_EDGE, P_SN_NOISE, P_SN_RERR, P_SN_SEED,  # sensor
 P_TC_M, P_TC_K, P_TC_C, P_TC_DEC, P_TC_ADH) = range(_E0, _E0 + 27)  # train_coupling
# fmt: on
PF_NV, PF_NN = 8, 4  # pad-friction table: speed points (at most) x clamping-force points
P_PF_TAB = _E0 + 27  # mu_p at speed a, force b: P[P_PF_TAB + a * PF_NN + b]
NP = P_PF_TAB + PF_NV * PF_NN

# --- per-axle parameters AX ---------------------------------------------------
AX_D, AX_Q, AX_RT = range(3)  # offset behind axle 1 [m], static vertical load [N], true wheel radius [m]
NAX = 3

# --- per-vehicle state SV -----------------------------------------------------
# fmt: off
(SV_STEP, SV_X, SV_V, SV_PIN, SV_VREF, SV_DONE, SV_TSTOP, SV_XSTOP, SV_DVP, SV_XT, SV_VT, SV_PINR,
 SV_FC) = range(13)
# fmt: on
NSV = 13  # SV_STEP: physics steps since onset; SV_DVP: vehicle speed change of the last step [m/s];
#           SV_XT, SV_VT: rest of train's displacement [m] and speed [m/s] (train_coupling);
#           SV_PINR: p_in after the relay valve [Pa] (pneumatic_lag); SV_FC: coupler force [N]

# --- per-axle state SA --------------------------------------------------------
# fmt: off
(SA_OM, SA_P, SA_N, SA_EOWN, SA_EOTH, SA_DEP, SA_ARC, SA_VS, SA_VPREV, SA_TNOF, SA_WD,
 SA_LEVEL, SA_PHASE, SA_SLOT, SA_CELL, SA_MUC, SA_VALVE, SA_ACC, SA_STATE, SA_PEND, SA_DEADN,
 SA_EPAD, SA_PHI, SA_TPREV, SA_Q) = range(25)
# fmt: on
NSA = 25  # SA_Q: vertical axle load in force [N] (static unless load_transfer);
#           SA_STATE: valve state in force; SA_PEND, SA_DEADN: state pending after the dead time and the
#           steps left (pneumatic_lag); SA_EPAD: work dissipated in the pads [J]; SA_PHI: angle past
#           the last tooth edge [rad]; SA_TPREV: time of the last edge before the window [s] (sensor);
#           SA_VS: latest sensor sample [m/s]; SA_VALVE: commanded valve state (1 F, 0 H, -1 V);
#           SA_SLOT: sensor samples into the current valve slot;
#           SA_TNOF: samples since the valve was in F

# --- per-cycle outputs ------------------------------------------------------------
(OV_DX, OV_ERES, OV_EGRAD, OV_NTR) = range(4)  # distance [m], resistance and gradient work [J],
NOV = 4  #                                       trace rows written this cycle
# fmt: off
(OA_SLIDE, OA_PSI, OA_MU, OA_AIR, OA_ESLIDE, OA_EBRAKE, OA_TLOCK, OA_TLOCK30, OA_NVENT,
 OA_WDON, OA_DVMAX) = range(11)
# fmt: on
NOA = 11  # slide s [-], psi [-], mu [-], air [NL], slip work [J], brake work [J],
#           lock time [s], lock time above 30 km/h [s], vent slots [-], watchdog forced F [0/1],
#           largest slide speed v - omega r this cycle [m/s]

RING = 128  # rail cells held per vehicle: 64 m at dx_c = 0.5 m
MAX_AXLES = 8  # axles per vehicle the kernel's scratch holds
LOCK_SPEED = 2.0 * KMH  # [m/s] an axle is locked below this circumferential speed (suite.md §3)
LOCK_VEH_SPEED = 30.0 * KMH  # [m/s] lock split speed (suite.md §3)
STOP_SPEED = 0.5 * KMH  # [m/s] a stop test ends below this vehicle speed (model.md §8)

# --- trace (optional, per sensor sample) ------------------------------------------
TR_V, TR_X = 0, 1  # then n_axles circumferential speeds, then n_axles pressures
TR_FIXED = 2


def pack_vehicle(
    cfg: ModelConfig,
    v0_kmh: float,
    mode: str,
    gradient_permille: float,
    contamination: Contamination,
    drag_s: float | None = None,
):
    """Flatten one vehicle's configuration into ``(P, AX, SEG, FOU)`` rows.

    What does not depend on the run or the recovery constants (the vehicle, the rates, the
    adhesion and ECU constants, the effects) comes from :func:`_config_rows`, packed and checked
    once per configuration: the vector env packs a row at every episode's start.
    """
    veh, tm, rc = cfg.vehicle, cfg.time, cfg.recovery
    P0, AX0, n_s = _config_rows(cfg)
    contamination.validate()
    v0 = float(v0_kmh) * KMH
    if not (math.isfinite(v0) and 0 < v0 <= 250.0 * KMH):
        raise ValueError(f"v0_kmh={v0_kmh} must lie in (0, 250] km/h")
    if not (math.isfinite(gradient_permille) and abs(gradient_permille) <= 50.0):
        raise ValueError(f"gradient_permille={gradient_permille} must lie within +-50")
    if v0 * 1.2 * tm.dt >= rc.dx_c:
        raise ValueError(f"dt={tm.dt} s is too long for rail cells of {rc.dx_c} m at {v0_kmh} km/h")
    if veh.axle_offsets[-1] >= (RING - n_s - 4) * rc.dx_c:  # the kernel describes n_s + 1 cells ahead
        raise ValueError(
            f"vehicle {veh.name}: axles span {veh.axle_offsets[-1]} m, the rail ring holds "
            f"{(RING - n_s - 4) * rc.dx_c} m at T_s / dt = {n_s}"
        )
    P = P0.copy()
    P[P_PMAX] = veh.p_max(mode)
    P[P_GRAD], P[P_V0] = gradient_permille / 1000.0, v0
    P[P_DRAG], P[P_DRAG_T] = (1.0, float(drag_s)) if drag_s is not None else (0.0, 0.0)
    P[P_TREST], P[P_EMIN], P[P_ELIM], P[P_DXC] = rc.t_rest, rc.E_min, rc.E_lim, rc.dx_c
    P[P_MUDEF], P[P_MUMAX], P[P_NAMP] = contamination.mu_min, contamination.mu_max, contamination.noise_amp
    P[P_NSEG] = len(contamination.segments)
    SEG = np.zeros((MAX_SEGMENTS, 3))
    for j, seg in enumerate(contamination.segments):
        SEG[j] = seg
    FOU = contamination.fourier() if contamination.noise_std > 0 else np.zeros((N_FOURIER, 2))
    return P, AX0.copy(), SEG, FOU


_CONFIG_ROWS: dict = {}  # configuration key -> (P, AX, n_s) of _config_rows; emptied when it holds 64
_CONFIG_ROWS_MAX = 64
_LAST_ROWS: list = [None]  # [(parameter objects, effect parameters, rows)] of the last configuration packed


def _config_rows(cfg: ModelConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """The rows of :func:`pack_vehicle` that the configuration alone sets, checked, and ``T_s / dt``.

    Kept for the last 64 configurations (keyed by everything they are packed from, so a changed
    value packs anew); the caller copies them.  Run fields (``p_max``, gradient, speed, drag,
    recovery constants, contamination) are left zero.
    """
    parts = (cfg.vehicle, cfg.time, cfg.adhesion, cfg.ecu, cfg.effects)
    last = _LAST_ROWS[0]
    if last is not None and all(a is b for a, b in zip(parts, last[0])) and cfg.effect_params == last[1]:
        return last[2]  # the same (frozen) parameter objects as the last call: no hashing of their fields
    try:
        key = (*parts, tuple(sorted(cfg.effect_params.items())))
        hit = _CONFIG_ROWS.get(key)
    except TypeError:  # parameters that cannot be hashed: pack them every time
        key = hit = None
    if hit is not None:
        _LAST_ROWS[0] = (parts, dict(cfg.effect_params), hit)
        return hit
    veh, tm, ad = cfg.vehicle, cfg.time, cfg.adhesion
    veh.validate()
    n_s, n_v, n_c = tm.steps()
    P = np.zeros(NP)
    P[P_M], P[P_R], P[P_J], P[P_ND], P[P_RB] = veh.m, veh.r, veh.J, veh.n_d, veh.r_b
    P[P_AK], P[P_FF], P[P_ETA], P[P_IP], P[P_MUP] = veh.A_k, veh.F_f, veh.eta, veh.i_p, veh.mu_p
    P[P_TAU_IN], P[P_TF], P[P_TV] = veh.tau_in, veh.T_F, veh.T_V
    P[P_VC], P[P_C0], P[P_C1], P[P_C2] = veh.V_c, veh.c0, veh.c1, veh.c2
    P[P_TWD], P[P_WDREL] = veh.T_wd, veh.wd_release
    P[P_CEPS], P[P_VEPS], P[P_APOL] = ad.c_eps, ad.v_eps, ad.A
    P[P_ADEC], P[P_AACC] = cfg.ecu.a_dec, cfg.ecu.a_acc
    P[P_DT], P[P_NS], P[P_NV], P[P_NC] = tm.dt, n_s, n_v, n_c
    for name in cfg.effects:
        P[FX[name]] = 1.0
    n = veh.n_axles
    if n > MAX_AXLES:
        raise ValueError(f"vehicle {veh.name}: {n} axles, the kernel holds at most {MAX_AXLES}")
    AX = np.zeros((n, NAX))
    AX[:, AX_D] = veh.axle_offsets
    AX[:, AX_Q] = veh.m * G_ACC / n  # static loads, model.md §8
    AX[:, AX_RT] = veh.r
    _pack_effects(cfg, P, AX)
    P.flags.writeable = AX.flags.writeable = False  # shared by every row of this configuration
    if key is not None:
        if len(_CONFIG_ROWS) >= _CONFIG_ROWS_MAX:
            _CONFIG_ROWS.clear()
        _CONFIG_ROWS[key] = (P, AX, n_s)
        _LAST_ROWS[0] = (parts, dict(cfg.effect_params), (P, AX, n_s))
    return P, AX, n_s


def _pack_effects(cfg: ModelConfig, P: np.ndarray, AX: np.ndarray) -> None:
    """Write the parameters of the effects that are on (model.md §9) into a vehicle's rows."""
    veh, on = cfg.vehicle, cfg.effects
    n = veh.n_axles
    # pad friction: without the effect the table is the constant mu_p (same kernel path)
    P[P_PF_DV], P[P_PF_NV], P[P_PF_DN], P[P_PF_FLOOR] = 1.0, 2.0, 1.0, 1.0
    P[P_PF_TAB : P_PF_TAB + PF_NV * PF_NN] = veh.mu_p
    if "load_transfer" in on:
        lt = cfg.params_of("load_transfer")
        d = veh.axle_offsets
        if n != 4:
            raise ValueError(f"effect load_transfer: needs two bogies of two axles, vehicle {veh.name} has {n} axles")
        m_c = veh.m - 2 * lt.m_b - 4 * lt.m_w
        if m_c <= 0:
            raise ValueError(f"effect load_transfer: bogie and wheelset masses exceed the vehicle mass {veh.m} kg")
        P[P_LT_MC], P[P_LT_MB], P[P_LT_MW] = m_c, lt.m_b, lt.m_w
        P[P_LT_HGC], P[P_LT_HGB], P[P_LT_HB], P[P_LT_HT] = lt.h_gc, lt.h_gb, lt.h_b, lt.h_t
        P[P_LT_I] = 0.5 * (d[2] + d[3]) - 0.5 * (d[0] + d[1])  # bogie distance [m]
        P[P_LT_P] = 0.5 * ((d[1] - d[0]) + (d[3] - d[2]))  # axle distance in a bogie [m]
    if "pad_friction" in on:
        pf = cfg.params_of("pad_friction")
        nv = len(pf.speed_factor)
        P[P_PF_DV], P[P_PF_NV], P[P_PF_DN] = pf.dv_kmh * KMH, nv, pf.dN
        P[P_PF_HOT], P[P_PF_FLOOR] = pf.hot_per_MJ * 1e-6, pf.hot_floor
        tab = veh.mu_p * np.outer(pf.speed_factor, pf.force_factor)
        full = np.repeat(tab[-1:], PF_NV, axis=0)
        full[:nv] = tab
        P[P_PF_TAB : P_PF_TAB + PF_NV * PF_NN] = full.ravel()
    if "pneumatic_lag" in on:
        pl = cfg.params_of("pneumatic_lag")
        dead = pl.dead_time_s / cfg.time.dt
        if abs(dead - round(dead)) > 1e-6 or pl.dead_time_s >= cfg.time.T_v:
            raise ValueError(
                f"effect pneumatic_lag: dead_time_s={pl.dead_time_s} must be a whole number of "
                f"dt={cfg.time.dt} s and shorter than T_v={cfg.time.T_v} s"
            )
        P[P_PL_DEAD], P[P_PL_B], P[P_PL_RELAY] = round(dead), pl.b_crit, pl.relay_tau_s
    if "sensor" in on:
        sn = cfg.params_of("sensor")
        P[P_SN_PITCH] = 2.0 * np.pi / round(sn.teeth)
        P[P_SN_EDGE], P[P_SN_NOISE], P[P_SN_RERR] = sn.edge_timing, sn.noise_kmh * KMH, sn.radius_error
        P[P_SN_SEED] = float(int(sn.seed) % (2**31))
    if "wheel_diameter" in on:
        wd = cfg.params_of("wheel_diameter")
        if len(wd.diameters_mm) != n:
            raise ValueError(f"effect wheel_diameter: {len(wd.diameters_mm)} diameters for {n} axles")
        AX[:, AX_RT] = np.asarray(wd.diameters_mm) / 2000.0
    if "train_coupling" in on:
        tc = cfg.params_of("train_coupling")
        P[P_TC_M], P[P_TC_K], P[P_TC_C], P[P_TC_DEC] = tc.rest_mass, tc.k, tc.c, tc.rest_decel
        P[P_TC_ADH] = tc.adhesion_use
