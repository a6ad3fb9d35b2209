"""Model parameters as frozen dataclasses (model.md §1-12).

Units are SI inside the model; each field names its unit and where it comes
from.  The kernel never sees these classes: :mod:`envs.model.layout` flattens them
into per-vehicle float arrays, so per-vehicle randomisation needs no
recompilation (numba's cache does not see changed module globals).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

from envs.model.effect_params import RecoveryParams, effect_params  # RecoveryParams: the model config's and an effect's

G_ACC = 9.80665  # [m/s^2] standard gravity
P_ATM = 101_325.0  # [Pa] model.md §11 (normal litres)
KMH = 1.0 / 3.6  # [m/s per km/h]


@dataclass(frozen=True)
class TimeParams:
    """The four rates of model.md §1."""

    dt: float = 1e-3  # [s] physics step
    T_s: float = 0.010  # [s] speed-sensor sampling period
    T_v: float = 0.100  # [s] valve slot of a level pattern
    T_c: float = 0.100  # [s] ECU cycle = one env step

    def steps(self) -> tuple[int, int, int]:
        """Physics steps per sample, per valve slot and per ECU cycle."""

        def ratio(a: float, b: float, name: str) -> int:
            n = round(a / b)
            if n < 1 or abs(n * b - a) > 1e-9 * a:
                raise ValueError(f"TimeParams.{name}={a} s must be a whole multiple of {b} s")
            return n

        n_s = ratio(self.T_s, self.dt, "T_s")
        n_v = ratio(self.T_v, self.T_s, "T_v") * n_s
        n_c = ratio(self.T_c, self.T_s, "T_c") * n_s
        return n_s, n_v, n_c


@dataclass(frozen=True)
class AdhesionParams:
    """Polach (2005) creep-force law as quoted by HIL-bench 2020 eq. 8 (model.md §6)."""

    G: float = 8.4e10  # [Pa] shear modulus
    a: float = 6e-3  # [m] contact half-axis
    b: float = 6e-3  # [m] contact half-axis
    c11: float = 4.31  # [-] Kalker coefficient
    v_eps: float = 0.5  # [m/s] floor of the speed in s = w / max(v, v_eps)
    A: float = 0.40  # [-] ratio of friction at infinite slip, Polach wet/dry sets

    @property
    def c_eps(self) -> float:
        """[N] G * pi * a * b * c11 / 4 (model.md §6)."""
        return self.G * math.pi * self.a * self.b * self.c11 / 4.0


@dataclass(frozen=True)
class EcuParams:
    """The ECU's reference-speed estimator (model.md §10)."""

    a_dec: float = 2.0  # [m/s^2] largest fall of v_ref per second
    a_acc: float = 0.5  # [m/s^2] largest rise of v_ref per second


@dataclass(frozen=True)
class VehicleParams:
    """One braked vehicle (model.md §2-5, §8, §11, §12).

    ``coach`` defaults; see :data:`PRESETS` for the others.
    """

    name: str = "coach"
    m: float = 48_000.0  # [kg] vehicle mass incl. wheelsets, model.md §12
    axle_offsets: tuple[float, ...] = (0.0, 2.5, 19.0, 21.5)  # [m] behind axle 1, model.md §2
    r: float = 0.46  # [m] wheel radius (920 mm wheels), Pugi 2013 table 1
    J: float = 127.0  # [kg m^2] axle inertia (0.6 t rotating mass * r^2), Pugi 2013 table 2
    n_d: float = 2.0  # [-] discs per axle, model.md §12
    r_b: float = 0.243  # [m] brake radius, Pugi 2013 table 1 trailer bogie
    A_k: float = 506.7e-4  # [m^2] piston area, Pugi 2013 table 1
    F_f: float = 1300.0  # [N] piston return-spring force, Pugi 2013 table 1
    eta: float = 0.95  # [-] caliper efficiency eta_s * eta_r, Barna eqs. 5-6
    i_p: float = 2.69  # [-] caliper ratio, Pugi 2013 table 1 trailer bogie
    mu_p: float = 0.35  # [-] pad friction (nominal constant), Barna eq. 7
    p_max_R: float = 385e3  # [Pa] cylinder pressure in brake mode R, Barna §5.3
    p_max_P: float = 280e3  # [Pa] cylinder pressure in brake mode P, model.md §12
    tau_in: float = 1.0 / 0.75  # [s] brake-demand build-up, Barna eq. 1
    T_F: float = 0.40  # [s] dump-valve fill time constant, Barna §5.2.2.1
    T_V: float = 0.30  # [s] dump-valve vent time constant, Barna §5.2.2.1
    V_c: float = 4.0  # [L] cylinder-and-pipe volume per axle circuit, model.md §11
    c0: float = 700.0  # [N] running resistance, model.md §8
    c1: float = 8.0  # [N s/m]
    c2: float = 2.0  # [N s^2/m^2]
    v_max_kmh: float = 160.0  # [km/h] design speed
    T_wd: float = 5.0  # [s] WSP safety timer, EN 15595 §5.1.4 (model.md §4)
    wd_release: float = 0.9  # [-] watchdog holds F until p >= wd_release * p_in

    @property
    def n_axles(self) -> int:
        """Number of axles."""
        return len(self.axle_offsets)

    def p_max(self, mode: str) -> float:
        """[Pa] cylinder pressure that brake ``mode`` sets (model.md §8)."""
        if mode == "R":
            return self.p_max_R
        if mode == "P":
            return self.p_max_P
        raise ValueError(f"brake mode {mode!r}: expected 'R' or 'P'")

    def with_overrides(self, overrides: dict, where: str = "vehicle_overrides") -> "VehicleParams":
        """A copy with the named fields replaced; unknown names raise ``ValueError``."""
        names = {f.name for f in fields(self)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise ValueError(f"{where}: unknown vehicle parameter(s) {bad}; expected some of {sorted(names)}")
        vals = dict(overrides)
        if "axle_offsets" in vals:
            vals["axle_offsets"] = tuple(float(d) for d in vals["axle_offsets"])
        for k, val in vals.items():
            if k not in ("name", "axle_offsets"):
                if not isinstance(val, (int, float)) or not math.isfinite(val):
                    raise ValueError(f"{where}: {k}={val!r} is not a finite number")
                vals[k] = float(val)
        return replace(self, **vals)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first non-physical field."""
        positive = [
            "m",
            "r",
            "J",
            "n_d",
            "r_b",
            "A_k",
            "eta",
            "i_p",
            "mu_p",
            "p_max_R",
            "p_max_P",
            "tau_in",
            "T_F",
            "T_V",
            "V_c",
            "v_max_kmh",
            "T_wd",
        ]
        for k in positive:
            val = getattr(self, k)
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"vehicle {self.name}: {k}={val} must be a finite positive number")
        if not 0 < self.eta <= 1:
            raise ValueError(f"vehicle {self.name}: eta={self.eta} must lie in (0, 1]")
        d = self.axle_offsets
        if len(d) < 1 or d[0] != 0.0 or any(b <= a for a, b in zip(d, d[1:])):
            raise ValueError(f"vehicle {self.name}: axle_offsets={d} must start at 0 and increase")


@dataclass(frozen=True)
class ModelConfig:
    """Everything but the run: vehicle, rates, sub-model constants, effects."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    time: TimeParams = field(default_factory=TimeParams)
    adhesion: AdhesionParams = field(default_factory=AdhesionParams)
    recovery: RecoveryParams = field(default_factory=RecoveryParams)
    ecu: EcuParams = field(default_factory=EcuParams)
    effects: frozenset = frozenset({"adhesion_recovery", "lever_hysteresis"})
    effect_params: dict = field(default_factory=dict)  # effect name -> its parameters (envs.model.effect_params)

    def params_of(self, name: str):
        """The parameters of effect ``name`` (its defaults unless set)."""
        if name == "adhesion_recovery":
            return self.recovery
        if name in self.effect_params:
            return self.effect_params[name]
        return effect_params(name)

    def with_effect_params(self, params: dict) -> "ModelConfig":
        """A copy with effect parameters set (``adhesion_recovery`` goes to :attr:`recovery`)."""
        rest = {k: v for k, v in params.items() if k != "adhesion_recovery"}
        rec = params.get("adhesion_recovery", self.recovery)
        return replace(self, recovery=rec, effect_params={**self.effect_params, **rest})


# ``emu_trailer``: the EMU V250 trailer coach T2 of Pugi 2013.  Tables 1-2: 920 mm
# wheels, 3 discs/axle at r_b 243 mm, mu_p 0.42, caliper ratio 2.69, CN load
# 15.3/15.4 t per axle of bogies 3-4, 0.6 t rotating mass per axle.  Seed 003
# gives no cylinder pressure (a load-sensing relay valve sets it); ours: 270 kPa
# in R so that the dry demand (about 0.14 adhesion) matches the coach's, and
# 200 kPa in P.  Axle offsets: a 26.4 m coach, 17.4 m bogie centres, 3.0 m
# bogie wheelbase (ours, typical of that class).
PRESETS: dict[str, VehicleParams] = {
    "coach": VehicleParams(),
    "emu_trailer": VehicleParams(
        name="emu_trailer",
        m=61_400.0,
        axle_offsets=(0.0, 3.0, 17.4, 20.4),
        n_d=3.0,
        mu_p=0.42,
        p_max_R=270e3,
        p_max_P=200e3,
        v_max_kmh=250.0,
        c0=900.0,
        c1=10.0,
        c2=2.6,
    ),
    # ``coach_2ax`` and ``coach_6ax`` (ours): the coach's axles, wheels and brake equipment on two and on six
    # axles, with the coach's 12 t per axle; rolling resistance scales with the axles, the aerodynamic term
    # stays.  They exist to test a policy on another axle count with everything per axle unchanged.
    "coach_2ax": VehicleParams(name="coach_2ax", m=24_000.0, axle_offsets=(0.0, 10.0), c0=350.0, c1=4.0),
    "coach_6ax": VehicleParams(
        name="coach_6ax", m=72_000.0, axle_offsets=(0.0, 2.5, 11.0, 13.5, 22.0, 24.5), c0=1050.0, c1=12.0
    ),
}


def preset(name: str) -> VehicleParams:
    """The named vehicle preset; an unknown name raises ``ValueError``."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown vehicle preset {name!r}; expected one of {sorted(PRESETS)}") from None
