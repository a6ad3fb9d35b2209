"""Parameters of the switchable effects of model.md §9, their defaults, sources and ranges.

Each effect has a frozen dataclass with defaults (units and sources in the
comments), and :data:`RANGES` gives the per-episode randomisation ranges the
env can draw from (domain randomisation).  :func:`load_effect_params` reads a
YAML or JSON file ``{effect: {field: value}}`` (the ``--effect-params`` of
``envs.model.run`` and ``envs.runs.replay``); :func:`draw_effect_params` draws a
set from the ranges with a given generator.

The equations live next to their code in :mod:`envs.model.kernel`; this module only
holds numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class RecoveryParams:
    """Energetic adhesion recovery (model.md §7, HIL-WSP rig eqs. 2-5)."""

    t_rest: float = 3.0  # [s] restoration / conditioning time constant, HIL-WSP rig eq. 4
    E_min: float = 1_000.0  # [J/m] energy below which the rail is not cleaned, HIL-WSP rig eq. 5
    E_lim: float = 7_500.0  # [J/m] energy above which the rail is clean, HIL-WSP rig eq. 5
    dx_c: float = 0.5  # [m] rail cell length


@dataclass(frozen=True)
class LoadTransferParams:
    """Quasi-static vertical load transfer, HIL-WSP rig eq. 1 (two bogies of two axles).

    Bogie and axle distances come from the vehicle's axle offsets.  Masses and
    heights are ours, typical of a UIC coach (the masses add up to ``m``
    with the carbody taking the rest).
    """

    m_b: float = 3_200.0  # [kg] bogie frame (sprung on the primary suspension), ours
    m_w: float = 1_400.0  # [kg] wheelset with discs (unsprung), ours
    h_gc: float = 1.80  # [m] carbody centre of gravity above rail, ours
    h_gb: float = 0.60  # [m] bogie centre of gravity above rail, ours
    h_b: float = 0.80  # [m] carbody-bogie pivot above rail, ours
    h_t: float = 1.06  # [m] draw-gear height, UIC 1060 mm


@dataclass(frozen=True)
class PadFrictionParams:
    """Pad friction ``mu_p(v, N)`` from a table, times a hot-pad factor (Pugi 2013 fig. 13, HIL-WSP rig §3.2).

    The table is ``mu_p * speed_factor[a] * force_factor[b]`` on uniform grids
    of vehicle speed (``0 .. dv_kmh * (len - 1)``) and clamping force
    (``0 .. dN * (len - 1)``), interpolated bilinearly and held outside.  The
    shape follows Pugi 2013 fig. 13: friction falls with speed (about 25 % from
    standstill to 120 km/h) and is higher at lower clamping force.  Hot pads:
    ``mu_p *= max(hot_floor, 1 - hot_per_MJ * E_pad)`` with ``E_pad`` the work
    dissipated in that axle's pads since onset [MJ].
    """

    dv_kmh: float = 40.0  # [km/h] speed grid step (8 points: 0..280 km/h)
    speed_factor: tuple[float, ...] = (1.25, 1.12, 1.04, 1.00, 0.97, 0.95, 0.94, 0.94)  # [-] Pugi 2013 fig. 13 shape
    dN: float = 20_000.0  # [N] clamping-force grid step (4 points: 0..60 kN)
    force_factor: tuple[float, ...] = (1.08, 1.03, 1.00, 0.97)  # [-] Pugi 2013 fig. 13: VOM above CE
    hot_per_MJ: float = 0.01  # [1/MJ] loss of friction per MJ dissipated in the pads, ours
    hot_floor: float = 0.6  # [-] the hot-pad factor never falls below this, ours


@dataclass(frozen=True)
class PneumaticLagParams:
    """Valve dead time, choked-flow fill and vent, relay-valve lag (WSP Simulink model; HIL-WSP rig §3.4).

    Flow through the fill and vent orifices follows the ISO 6358 law: mass
    flow ``~ P_up * psi(P_down / P_up)`` with ``psi = 1`` below the critical
    ratio ``b`` (choked) and ``sqrt(1 - ((r - b) / (1 - b))^2)`` above; the
    gains are set so that the first instant of a fill from 0 to ``p_max``
    and of a vent from ``p_max`` match the base model's ``p_max / T_F`` and
    ``p_max / T_V``.  ``p_in`` reaches the valve through a relay with a
    first-order lag.
    """

    dead_time_s: float = 0.020  # [s] solenoid valve dead time on a state change, WSP Simulink model §2.4 (ours: 20 ms)
    b_crit: float = 0.45  # [-] critical pressure ratio of the orifices (0.528 ideal nozzle), ours
    relay_tau_s: float = 0.15  # [s] relay-valve lag on p_in, ours


@dataclass(frozen=True)
class SensorParams:
    """Tooth-wheel speed sensor (WSP Simulink model §2.4.1).

    ``teeth`` per revolution; each sample is the speed from the edges seen in
    the window (with ``edge_timing``: (edges - 1) tooth pitches over the time
    between the first and last edge, else edges x pitch / T_s), plus Gaussian
    noise, converted with the radius the ECU assumes, ``r * (1 + radius_error)``.
    """

    teeth: float = 100.0  # [-] teeth per revolution, ours (typical 80-120)
    edge_timing: float = 1.0  # [0/1] interpolate edge times inside each window
    noise_kmh: float = 0.05  # [km/h] std of the measurement noise per sample, ours
    radius_error: float = 0.0  # [-] relative error of the wheel radius the ECU assumes
    seed: float = 0.0  # seed of the measurement noise


@dataclass(frozen=True)
class WheelDiameterParams:
    """Per-axle true wheel diameters (worn wheels, EN 15595 §5.1.6).

    The wheels roll on these; speeds the ECU and a recording see are computed
    with the nominal radius.  Default: one bogie half worn (920 mm new, 850 mm
    worn limit, Pugi 2013 table 1).
    """

    diameters_mm: tuple[float, ...] = (920.0, 920.0, 885.0, 885.0)  # [mm]


@dataclass(frozen=True)
class TrainCouplingParams:
    """The vehicle coupled to a lumped rest of train (HIL-bench 2020 eq. 7, Pugi 2013 §5.1).

    A spring-damper coupler between the vehicle and a mass ``rest_mass`` that
    brakes with ``min(rest_decel * p_in / p_max, adhesion_use * g * mean mu)``
    (same brake-demand build-up; its own WSP keeps it within the adhesion);
    its mode is ``sqrt(k / m_eff) / (2 pi)`` with ``m_eff = m M / (m + M)``:
    1.5 Hz by default (Pugi 2013 §5.1 observed 1-2 Hz).
    """

    rest_mass: float = 400_000.0  # [kg] rest of train (8 coaches), ours
    k: float = 3.81e6  # [N/m] coupler stiffness: 1.5 Hz with the coach, ours
    c: float = 2_550.0  # [N s/m] coupler damping: 10 % of critical, ours
    rest_decel: float = 1.2  # [m/s^2] braking deceleration of the rest at full demand, ours
    adhesion_use: float = 0.8  # [-] the rest brakes at most with this share of g * the mean mu this vehicle
    #                            sees (HIL-WSP rig §3.1: limited by a weighted mean adhesion), ours


#: effect name -> its parameter class (the effects of model.md §9 that have parameters)
PARAMS: dict[str, type] = {
    "adhesion_recovery": RecoveryParams,
    "load_transfer": LoadTransferParams,
    "pad_friction": PadFrictionParams,
    "pneumatic_lag": PneumaticLagParams,
    "sensor": SensorParams,
    "wheel_diameter": WheelDiameterParams,
    "train_coupling": TrainCouplingParams,
}

#: Per-episode randomisation ranges (uniform, [low, high]) for domain randomisation.
RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "adhesion_recovery": {"t_rest": (2.4, 3.6), "E_min": (700.0, 1300.0), "E_lim": (6000.0, 9000.0)},
    "load_transfer": {"h_gc": (1.6, 2.0), "h_gb": (0.5, 0.7), "h_b": (0.7, 0.9)},
    "pad_friction": {"hot_per_MJ": (0.0, 0.02)},
    "pneumatic_lag": {"dead_time_s": (0.005, 0.04), "b_crit": (0.3, 0.528), "relay_tau_s": (0.05, 0.3)},
    "sensor": {"noise_kmh": (0.0, 0.2), "radius_error": (-0.01, 0.01), "teeth": (60.0, 120.0)},
    "wheel_diameter": {},  # drawn per axle by draw_effect_params: 850-920 mm
    "train_coupling": {"rest_mass": (1e5, 6e5), "rest_decel": (0.8, 1.4)},
}


def _check(name: str, obj, where: str = "effect params") -> None:
    for f in fields(obj):
        val = getattr(obj, f.name)
        vals = val if isinstance(val, tuple) else (val,)
        for x in vals:
            if not (isinstance(x, (int, float)) and math.isfinite(x)):
                raise ValueError(f"{where}: effect {name}: {f.name}={val!r} must be finite numbers")
    bad = {
        "load_transfer": lambda p: min(p.m_b, p.m_w, p.h_gc, p.h_gb, p.h_b, p.h_t) < 0,
        "pad_friction": lambda p: (
            p.dv_kmh <= 0
            or p.dN <= 0
            or not 2 <= len(p.speed_factor) <= 8
            or len(p.force_factor) != 4
            or min(p.speed_factor + p.force_factor) <= 0
            or not 0 < p.hot_floor <= 1
            or p.hot_per_MJ < 0
        ),
        "pneumatic_lag": lambda p: not (0 <= p.dead_time_s < 0.1 and 0 < p.b_crit < 1 and p.relay_tau_s >= 0),
        "sensor": lambda p: not (p.teeth >= 4 and p.noise_kmh >= 0 and abs(p.radius_error) < 0.2),
        "wheel_diameter": lambda p: min(p.diameters_mm) <= 100 or max(p.diameters_mm) > 2000,
        "train_coupling": lambda p: (
            min(p.rest_mass, p.k) <= 0 or p.c < 0 or p.rest_decel < 0 or not 0 < p.adhesion_use <= 1
        ),
        "adhesion_recovery": lambda p: not (p.t_rest > 0 and 0 <= p.E_min < p.E_lim and p.dx_c > 0),
    }[name]
    if bad(obj):
        raise ValueError(f"{where}: effect {name}: parameters {obj} out of their physical range")


def effect_params(name: str, overrides: dict | None = None, where: str = "effect params"):
    """The parameters of effect ``name`` with ``overrides`` applied and checked."""
    if name not in PARAMS:
        raise ValueError(f"{where}: effect {name!r} has no parameters; expected one of {sorted(PARAMS)}")
    cls = PARAMS[name]
    obj = cls()
    if overrides:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"{where}: {name} has no parameter(s) {unknown}; expected some of {sorted(names)}")
        vals = {k: tuple(float(x) for x in v) if isinstance(v, (list, tuple)) else v for k, v in overrides.items()}
        obj = replace(obj, **vals)
    _check(name, obj, where)
    return obj


def load_effect_params(path: str | Path | None) -> dict:
    """Read ``{effect: {field: value}}`` from a YAML or JSON file (``None``: ``{}``).

    Bad content raises ``ValueError`` naming the file.
    """
    if path is None:
        return {}
    p = Path(path)
    from envs.model.textfile import read_json_or_yaml

    data = read_json_or_yaml(p) or {}  # a ValueError naming the file when it is unreadable, not UTF-8 or not parsed
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise ValueError(f"{p}: expected a mapping {{effect: {{parameter: value}}}}")
    return {name: effect_params(name, vals, where=str(p)) for name, vals in data.items()}


def checked_effect_params(given: dict, effects) -> dict:
    """``{effect: parameters}`` from plain mappings or parameter objects (``--effect-params``).

    Each effect must be on.
    """
    out = {}
    for name, vals in given.items():
        if name not in effects:
            raise ValueError(f"--effect-params: {name} parameters given but the effect is off")
        out[name] = effect_params(name, vals, where="--effect-params") if isinstance(vals, dict) else vals
    return out


def draw_effect_params(rng: np.random.Generator, effects, n_axles: int = 4) -> dict:
    """Draw the parameters of ``effects`` uniformly over :data:`RANGES` (only ``rng`` is used)."""
    out = {}
    for name in sorted(effects):
        if name not in PARAMS:
            continue
        vals = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in RANGES[name].items()}
        if name == "wheel_diameter":
            vals["diameters_mm"] = tuple(float(d) for d in rng.uniform(850.0, 920.0, n_axles))
        if name == "sensor":
            vals["seed"] = float(rng.integers(0, 2**31))
            vals["teeth"] = float(round(vals["teeth"]))
        if name == "pneumatic_lag":
            vals["dead_time_s"] = round(vals["dead_time_s"], 3)  # whole physics steps of 1 ms
        if name == "adhesion_recovery" and vals["E_min"] >= vals["E_lim"]:
            vals["E_lim"] = vals["E_min"] + 1000.0
        out[name] = effect_params(name, vals)
    return out


def to_dict(params: dict) -> dict:
    """Plain ``{effect: {field: value}}`` of a parameter set (for JSON files)."""
    return {
        name: {f.name: (list(v) if isinstance(v := getattr(obj, f.name), tuple) else v) for f in fields(obj)}
        for name, obj in params.items()
    }


def params_set(cfg) -> dict:
    """The effect parameters of a :class:`envs.model.params.ModelConfig` that differ from the defaults.

    Plain ``{effect: {field: value}}`` (:func:`to_dict`) of the effects that are
    on: what a JSON output prints as the model's ``effect_params``.
    """
    given = dict(cfg.effect_params)
    if cfg.recovery != RecoveryParams():  # ModelConfig's default
        given["adhesion_recovery"] = cfg.recovery
    return to_dict({k: v for k, v in given.items() if k in cfg.effects})
