"""Synthetic campaigns and the withheld-effect scenarios of the benchmark.

A campaign is simulated with this project's own model (the *truth*), closed
loop with a WSP controller (``msg1`` of the registry by default) that
produces the recorded ``cmd`` sequence, then measured: Gaussian noise on the
recorded speeds (radar ``v``: 0.2 km/h, axle speeds 0.1 km/h) and pressures
(2 kPa), written with :func:`envs.runs.recorded.save_run`.  Runs: coach, dry runs
at 100-160 km/h with the condition known (``dry``), wet runs at 60-100 km/h
with ``condition: null`` whose true contamination (``mu_min`` 0.05-0.11,
``mu_max`` 0.15-0.25, smooth noise 5 % / 10 m as the suite's repetitions) is
never written.  The sidecar names the controller (key ``controller``, kept
by :mod:`envs.runs.recorded` as an unknown key).

Scenarios (:data:`SCENARIOS`) put into the truth an effect the diagnosis is
not told about, in functional forms and values that differ from the
candidate library of :mod:`diagnosis.candidates`; see docs/diagnosis.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from envs.model.effect_params import (
    LoadTransferParams,
    PadFrictionParams,
    PneumaticLagParams,
    SensorParams,
    TrainCouplingParams,
    WheelDiameterParams,
)
from envs.model.params import KMH, ModelConfig, RecoveryParams, preset
from envs.model.plant import Plant, RunSpec
from envs.model.rail import Contamination, condition
from envs.model.run import controller_levels, run_plant
from envs.runs.recorded import RecordedRun, from_trace, meta_for, save_run

NOISE_V_KMH = 0.2  # [km/h] radar speed noise (Pugi 2013 table 3: +-1 km/h accuracy, mostly bias)
NOISE_W_KMH = 0.1  # [km/h] axle speed noise
NOISE_P_KPA = 2.0  # [kPa] pressure transducer noise (Pugi 2013 table 3: 0.5 % of 12 bar is the accuracy)


@dataclass(frozen=True)
class Truth:
    """What a scenario's truth adds to the base model: effects, their parameters, hidden vehicle changes."""

    name: str  # scenario name
    label: str | None  # the effect of model.md §9 that it withholds (None: null or outside the vocabulary)
    effects: frozenset = frozenset()
    params: dict = field(default_factory=dict)
    vehicle_changes: dict = field(default_factory=dict)  # hidden VehicleParams changes (outside vocabulary)
    note: str = ""


def _pad_truth() -> PadFrictionParams:
    # another family than the library's shape: an exponential fall with speed, on a 25 km/h grid,
    # a steeper force dependence on an 18 kN grid and hotter pads
    v = 25.0 * np.arange(8)
    return PadFrictionParams(
        dv_kmh=25.0,
        speed_factor=tuple(float(x) for x in 0.98 + 0.35 * np.exp(-v / 40.0)),
        dN=18_000.0,
        force_factor=(1.12, 1.05, 1.0, 0.96),
        hot_per_MJ=0.015,
        hot_floor=0.7,
    )


def _coupling_truth() -> TrainCouplingParams:
    m, M = 48_000.0, 250_000.0
    m_eff = m * M / (m + M)
    k = (2 * math.pi * 2.0) ** 2 * m_eff  # 2.0 Hz
    return TrainCouplingParams(rest_mass=M, k=k, c=2 * 0.18 * math.sqrt(k * m_eff), rest_decel=1.0, adhesion_use=0.7)


#: Scenario name -> truth.  Values are within physical ranges but off the candidates' defaults and forms.
SCENARIOS: dict[str, Truth] = {
    "pad_friction": Truth(
        "pad_friction",
        "pad_friction",
        frozenset({"pad_friction"}),
        {"pad_friction": _pad_truth()},
        note="exponential speed law on a 25 km/h grid, 18 kN force grid, hot pads",
    ),
    "pneumatic_lag": Truth(
        "pneumatic_lag",
        "pneumatic_lag",
        frozenset({"pneumatic_lag"}),
        {"pneumatic_lag": PneumaticLagParams(dead_time_s=0.035, b_crit=0.36, relay_tau_s=0.22)},
        vehicle_changes={"T_V": 0.36},
        note="35 ms dead time, b 0.36, 0.22 s relay, and a 20 % slower vent law",
    ),
    "load_transfer": Truth(
        "load_transfer",
        "load_transfer",
        frozenset({"load_transfer"}),
        {"load_transfer": LoadTransferParams(m_b=3_800.0, m_w=1_250.0, h_gc=2.05, h_gb=0.45, h_b=0.95)},
        note="high carbody centre of gravity, heavier bogies",
    ),
    "lever_hysteresis": Truth(
        "lever_hysteresis",
        "lever_hysteresis",
        frozenset({"lever_hysteresis"}),
        vehicle_changes={"eta": 0.92, "i_p": 2.69 * 0.95 / 0.92},
        note="a wider band (eta 0.92) with the apply ray unchanged",
    ),
    "sensor": Truth(
        "sensor",
        "sensor",
        frozenset({"sensor"}),
        {"sensor": SensorParams(teeth=72.0, edge_timing=1.0, noise_kmh=0.12, radius_error=-0.012, seed=7.0)},
        note="72 teeth, 0.12 km/h noise, the ECU's wheel radius 1.2 % short",
    ),
    "wheel_diameter": Truth(
        "wheel_diameter",
        "wheel_diameter",
        frozenset({"wheel_diameter"}),
        {"wheel_diameter": WheelDiameterParams(diameters_mm=(912.0, 896.0, 871.0, 858.0))},
        note="four different diameters (the candidate fits one per bogie)",
    ),
    "train_coupling": Truth(
        "train_coupling",
        "train_coupling",
        frozenset({"train_coupling"}),
        {"train_coupling": _coupling_truth()},
        note="250 t rest of train, 2.0 Hz, 18 % damping, rest brakes at 1.0 m/s^2",
    ),
    "adhesion_recovery": Truth(
        "adhesion_recovery",
        "adhesion_recovery",
        frozenset({"adhesion_recovery"}),
        {"adhesion_recovery": RecoveryParams(t_rest=2.3, E_min=500.0, E_lim=5_200.0)},
        note="faster cleaning: E_min 0.5 kJ/m, E_lim 5.2 kJ/m, t_rest 2.3 s",
    ),
    "null": Truth("null", None, note="the base model itself"),
    "outside": Truth(
        "outside",
        None,
        vehicle_changes={"p_max_R": 385e3 * 0.9, "p_max_P": 280e3 * 0.9},
        note="outside the vocabulary: the brake demand is 10 % low (p_max scaled)",
    ),
}


def _pad_truth_second() -> PadFrictionParams:
    # a piecewise-linear law on a 20 km/h grid: a steep rise below 80 km/h, flat to 120 km/h, a
    # fall above; no force dependence, no hot pads (neither the library's shape nor the first truth's)
    sf = (1.35, 1.26, 1.17, 1.08, 1.0, 1.0, 1.0, 0.92)
    return PadFrictionParams(
        dv_kmh=20.0, speed_factor=sf, dN=20_000.0, force_factor=(1.0, 1.0, 1.0, 1.0), hot_per_MJ=0.0, hot_floor=1.0
    )


def _coupling_truth_second() -> TrainCouplingParams:
    m, M = 48_000.0, 400_000.0
    m_eff = m * M / (m + M)
    k = (2 * math.pi * 1.1) ** 2 * m_eff  # 1.1 Hz
    return TrainCouplingParams(rest_mass=M, k=k, c=2 * 0.08 * math.sqrt(k * m_eff), rest_decel=1.05, adhesion_use=0.9)


#: A second family of truths (``--bench-forms second``): each effect in another form and value
#: than both the candidate library and :data:`SCENARIOS`, and an outside effect that leaves the
#: pressures alone.  Made to check that the method was not shaped to the first family's forms:
#: its verdict rules were decided on the first family, this one only reports.
SCENARIOS_SECOND: dict[str, Truth] = {
    "pad_friction": Truth(
        "pad_friction",
        "pad_friction",
        frozenset({"pad_friction"}),
        {"pad_friction": _pad_truth_second()},
        note="piecewise-linear speed law on a 20 km/h grid (+35 % at standstill, -8 % at "
        "140 km/h), no force dependence, no hot pads",
    ),
    "pneumatic_lag": Truth(
        "pneumatic_lag",
        "pneumatic_lag",
        frozenset({"pneumatic_lag"}),
        {"pneumatic_lag": PneumaticLagParams(dead_time_s=0.050, b_crit=0.30, relay_tau_s=0.08)},
        vehicle_changes={"T_F": 0.34},
        note="50 ms dead time, b 0.30, 0.08 s relay, and a 15 % faster fill law",
    ),
    "load_transfer": Truth(
        "load_transfer",
        "load_transfer",
        frozenset({"load_transfer"}),
        {"load_transfer": LoadTransferParams(m_b=2_800.0, m_w=1_500.0, h_gc=1.60, h_gb=0.70, h_b=1.00)},
        note="a low carbody centre of gravity, a high pivot, light bogies, heavy wheelsets",
    ),
    "sensor": Truth(
        "sensor",
        "sensor",
        frozenset({"sensor"}),
        {"sensor": SensorParams(teeth=60.0, edge_timing=1.0, noise_kmh=0.2, radius_error=-0.008, seed=11.0)},
        note="60 teeth, 0.2 km/h noise, the ECU's radius 0.8 % short",
    ),
    "wheel_diameter": Truth(
        "wheel_diameter",
        "wheel_diameter",
        frozenset({"wheel_diameter"}),
        {"wheel_diameter": WheelDiameterParams(diameters_mm=(918.0, 878.0, 904.0, 866.0))},
        note="diameters that differ within each bogie (918/878, 904/866 mm)",
    ),
    "train_coupling": Truth(
        "train_coupling",
        "train_coupling",
        frozenset({"train_coupling"}),
        {"train_coupling": _coupling_truth_second()},
        note="400 t rest of train, 1.1 Hz, 8 % damping, rest brakes at 1.05 m/s^2",
    ),
    "null": Truth("null", None, note="the base model itself"),
    "outside": Truth(
        "outside",
        None,
        vehicle_changes={"mu_p": 0.35 * 1.08},
        note="outside the vocabulary: the pads' friction level 8 % high at every speed (the pressures unchanged)",
    ),
}

#: ``--bench-forms`` -> its truths
FORMS = {"first": SCENARIOS, "second": SCENARIOS_SECOND}


WET_V0 = (60.0, 80.0, 100.0)  # [km/h] wet runs of a campaign
DRY_V0 = (100.0, 120.0, 140.0, 160.0)  # [km/h] dry runs


def campaign_specs(
    n_runs: int, seed: int, wet_share: float = 0.67, wet_v0=WET_V0, dry_v0=DRY_V0
) -> list[tuple[RunSpec, str | None]]:
    """Runs of a synthetic campaign: (the truth's RunSpec, the condition the sidecar states)."""
    rng = np.random.default_rng(np.random.SeedSequence([0xD1A6, seed]))
    n_wet = int(round(n_runs * wet_share))
    out = []
    for i in range(n_runs):
        if i < n_wet:
            v0 = float(rng.choice(wet_v0))
            mu = float(rng.uniform(0.05, 0.11))
            cont = Contamination(
                mu_min=mu,
                mu_max=float(rng.uniform(0.15, 0.25)),
                noise_std=0.05,
                noise_corr_m=10.0,
                seed=int(rng.integers(1 << 30)),
            )
            out.append((RunSpec(v0_kmh=v0, condition=cont), None))
        else:
            v0 = float(rng.choice(dry_v0))
            cont = condition("dry").with_noise(0.05, 10.0, int(rng.integers(1 << 30)))
            out.append((RunSpec(v0_kmh=v0, condition=cont), "dry"))
    return out


#: The suite's coach tests of the independent campaigns (docs/suite.md §2): id -> (v0 [km/h], mode,
#: gradient [per mille], condition).  Dry runs state their condition; the others are recorded unknown.
SUITE_TESTS = {
    "T01": (120.0, "R", 0.0, "dry"),
    "T06": (120.0, "R", 0.0, "low"),
    "T07": (160.0, "R", 0.0, "low"),
    "P06": (120.0, "P", 0.0, "low"),
    "EN5": (120.0, "R", 0.0, "very_low"),
    "EN13": (120.0, "R", 20.0, "low"),
}


def suite_specs(seed: int, reps: int = 2, tests=tuple(SUITE_TESTS), vary: bool = True):
    """Runs of a campaign on the suite's tests, ``reps`` of each: ``(specs, tests, t_rest_factors)``.

    Each run has the suite's repetition noise (smooth ``mu_min`` noise 5 % / 10 m, ``t_rest``
    within +-20 %); with ``vary`` the rail of a wet run is the test's condition with its
    contaminated level scaled by 0.8-1.25 and its clean rail by 0.85-1.2 (neither is stated: the
    sidecar of a wet run has ``condition: null``, a dry one ``dry``).
    """
    rng = np.random.default_rng(np.random.SeedSequence([0x5017E, seed]))
    specs, names, trf = [], [], []
    for _ in range(reps):
        for t in tests:
            v0, mode, grad, cond = SUITE_TESTS[t]
            c = condition(cond)
            if vary and cond != "dry":
                c = replace(
                    c, mu_min=c.mu_min * float(rng.uniform(0.8, 1.25)), mu_max=c.mu_max * float(rng.uniform(0.85, 1.2))
                )
            c = c.with_noise(0.05, 10.0, int(rng.integers(1 << 30)))
            specs.append(
                (RunSpec(v0_kmh=v0, mode=mode, gradient_permille=grad, condition=c), "dry" if cond == "dry" else None)
            )
            names.append(t)
            trf.append(float(rng.uniform(0.8, 1.2)))
    return specs, names, trf


SUITE_DT = 5e-4  # [s] the suite benchmark's truth integrates with another step than the model's 1 ms


def suite_scenarios(forms: str = "first") -> dict:
    """The scenarios of the suite benchmark: every scenario of the family ``forms`` (:data:`FORMS`)
    whose withheld effect is not in the nominal model (the base it is diagnosed against), with the
    null and outside ones."""
    from envs.model.effects import NOMINAL

    return {k: v for k, v in FORMS[forms].items() if v.label not in NOMINAL}


def generate_suite(
    folder: str | Path,
    truth: Truth | str,
    seed: int = 0,
    reps: int = 1,
    suite_tests=tuple(SUITE_TESTS),
    controller: str = "msg1",
    **kw,
) -> list[Path]:
    """A campaign like the independent ones (docs/diagnosis.md, "The suite benchmark").

    The suite's tests T01, T06, T07, P06, EN5, EN13 (:data:`SUITE_TESTS`, or ``suite_tests``), ``reps``
    runs of each;
    the truth is the nominal model plus the scenario's effect, integrated with :data:`SUITE_DT`;
    the WSP (``controller``, a registry name: ``msg1`` by default, with its tuned constants) is not
    named in the sidecars; the wet runs' rails are
    unknown (condition and clean rail varied, :func:`suite_specs`) with the suite's repetition
    noise and ``t_rest`` within +-20 %.
    """
    from envs.model.effects import NOMINAL

    specs, tests, trf = suite_specs(seed, reps, suite_tests)
    return generate(
        folder,
        truth,
        seed=seed,
        base_effects=NOMINAL,
        specs=specs,
        tests=tests,
        t_rest_factors=trf,
        name_controller=False,
        dt=SUITE_DT,
        controller=controller,
        **kw,
    )


def truth_config(truth: Truth, base_effects, vehicle: str = "coach") -> ModelConfig:
    """The truth's model configuration: base effects + the withheld ones, hidden vehicle changes."""
    veh = preset(vehicle)
    if truth.vehicle_changes:
        veh = replace(veh, **truth.vehicle_changes)
    cfg = ModelConfig(vehicle=veh, effects=frozenset(base_effects) | truth.effects)
    return cfg.with_effect_params(dict(truth.params))


def _measure(rec: RecordedRun, rng: np.random.Generator) -> RecordedRun:
    """Add measurement noise to the recorded speeds and pressures."""
    v = rec.v_ms + rng.normal(0.0, NOISE_V_KMH * KMH, rec.v_ms.shape)
    w = np.maximum(rec.v_axles_ms + rng.normal(0.0, NOISE_W_KMH * KMH, rec.v_axles_ms.shape), 0.0)
    p = None if rec.p_pa is None else np.maximum(rec.p_pa + rng.normal(0.0, NOISE_P_KPA * 1e3, rec.p_pa.shape), 0.0)
    return replace(rec, v_ms=v, v_axles_ms=w, p_pa=p)


def generate(
    folder: str | Path,
    truth: Truth | str,
    n_runs: int = 12,
    seed: int = 0,
    base_effects=(),
    controller: str = "msg1",
    pressures: bool = True,
    prefix: str = "run",
    controller_params: dict | None = None,
    specs=None,
    name_controller: bool = True,
    dt: float | None = None,
    t_rest_factors=None,
    tests=None,
    **spec_kw,
) -> list[Path]:
    """Simulate a campaign with ``truth`` and write it to ``folder`` (CSV + sidecars); the file paths.

    ``controller_params``: the controller's constants (default: the tuned ones), written to the
    sidecars as ``controller_params`` so that the diagnosis replays the same WSP.
    ``spec_kw`` go to :func:`campaign_specs` (``wet_share``, ``wet_v0``, ``dry_v0``); ``specs``
    gives the runs instead (``(RunSpec, stated condition or None)`` each, :func:`suite_specs`).
    ``name_controller=False``: the sidecars do not name the controller (nor its constants), as
    a campaign recorded on a vehicle with a WSP of its own arrives.  ``dt``: the truth's physics
    step (another integration step than the model's, a numerical difference of implementation);
    ``t_rest_factors``: per run, the truth's restoration time relative to its recovery's (the
    suite's repetitions); ``tests``: per run, the sidecar's ``test`` (default ``PREFIXkk``).
    """
    from baselines.registry import make

    truth = SCENARIOS[truth] if isinstance(truth, str) else truth
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    specs = campaign_specs(n_runs, seed, **spec_kw) if specs is None else list(specs)
    cfg = truth_config(truth, base_effects)
    if dt is not None:
        cfg = replace(cfg, time=replace(cfg.time, dt=dt))
    cfgs = [cfg] * len(specs)
    if t_rest_factors is not None:
        cfgs = [
            replace(cfg, recovery=replace(cfg.recovery, t_rest=cfg.recovery.t_rest * float(f))) for f in t_rest_factors
        ]
    plant = Plant.build([s for s, _ in specs], cfgs, trace=True)
    traces = run_plant(plant, controller_levels(make(controller, params=controller_params)))
    rng = np.random.default_rng(np.random.SeedSequence([0x5E45, seed]))
    paths = []
    for k, ((spec, cond), tr) in enumerate(zip(specs, traces)):
        side = replace(spec, condition=cond or "low")
        extra = {"controller_params": dict(controller_params)} if controller_params and name_controller else {}
        if name_controller:
            extra["controller"] = controller
        test = tests[k] if tests is not None else f"{prefix}{k:02d}"
        meta = meta_for(side, vehicle="coach", test=test, notes="synthetic", **extra)
        meta = replace(meta, condition=cond)
        rec = _measure(from_trace(tr, meta), rng)
        if not pressures:
            rec = replace(rec, p_pa=None)
        paths.append(save_run(folder / f"{prefix}{k:02d}.csv", rec))
    return paths


def seal(folder: str | Path, truth: Truth) -> Path:
    """Write the scenario's label where the diagnosis never looks (``folder/../NAME.label.json``)."""
    p = Path(folder).with_suffix(".label.json")
    p.write_text(json.dumps({"scenario": truth.name, "label": truth.label, "note": truth.note}))
    return p


def _measure_sigma(rec: RecordedRun, sigma: dict, rng: np.random.Generator, keep_pressure: bool = True) -> RecordedRun:
    """Add white measurement noise of std ``sigma`` (``{"v", "w", "p"}`` [m/s, m/s, Pa]) to a simulated run."""
    v = rec.v_ms + rng.normal(0.0, sigma["v"], rec.v_ms.shape)
    w = np.maximum(rec.v_axles_ms + rng.normal(0.0, sigma["w"], rec.v_axles_ms.shape), 0.0)
    p = None
    if keep_pressure and rec.p_pa is not None:
        p = np.maximum(rec.p_pa + rng.normal(0.0, sigma["p"] or 0.0, rec.p_pa.shape), 0.0)
    return replace(rec, v_ms=v, v_axles_ms=w, p_pa=p)
