"""Run conditions of an episode: a fixed test, or one drawn from randomisation ranges.

The env (and anything that needs a set of representative runs, such as a
baseline's tuning set) draws each episode's :class:`~envs.model.plant.RunSpec` and
:class:`~envs.model.params.ModelConfig` here.  Two modes:

- **fixed**: one run, what a suite test fixes (:class:`FixedConditions`),
  optionally with the suite's repetition perturbation (suite.md §1: smooth
  noise of 5 % relative std and 10 m correlation on ``mu_min``, ``t_rest``
  ±20 %);
- **random** (default): the whole range that the suite tests, drawn from the
  data in :class:`Ranges` (:data:`DEFAULT_RANGES`).

What a random draw covers (all bounds are fields of :class:`Ranges`):

- rail family: ``dry`` (``mu_min = mu_max`` around 0.30), optionally with
  sudden patches of very low adhesion (the ``sudden`` test), or
  ``contaminated`` with a base ``mu_min`` over 0.02-0.15 (Barna §5.3.1:
  adhesion between 0.02 and 0.15) and ``mu_max`` over 0.15-0.30, optionally
  with patches of very low adhesion (the ``soap_patch`` test) and sudden
  changes to another level over a long stretch;
- smooth noise on ``mu_min`` (relative std, correlation length, seed);
- the recovery constants ``t_rest``, ``E_min``, ``E_lim`` around their defaults;
- optionally (``Ranges.effects``) the other effects of model.md §9, each
  switched on with ``p_effect`` and its parameters drawn over
  :data:`envs.model.effect_params.RANGES`;
- the speed at brake onset up to ``V_max + 10 %`` (the suite's ``T04``/``T09``
  run at 176 km/h for a 160 km/h coach), the brake mode ``R``/``P``, the
  gradient within ±50 ‰ (Barna §5.3.1), and now and then a drag test.

Every draw uses only the generator it is given (the env's ``np_random``), so a
seed fixes the run bit for bit.

>>> import numpy as np
>>> run, cfg = draw_run(np.random.default_rng(0))
>>> 40.0 <= run.v0_kmh <= 176.0 and run.mode in ("R", "P")
True
>>> [r.v0_kmh for r, _ in draw_runs(7, 3)] == [r.v0_kmh for r, _ in draw_runs(7, 3)]
True
>>> FixedConditions(RunSpec(v0_kmh=120, condition="low")).draw(np.random.default_rng(1))[0].condition
'low'
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

from envs.model.effect_params import draw_effect_params
from envs.model.effects import NOMINAL, model_effects, parse_effects
from envs.model.params import ModelConfig, RecoveryParams
from envs.model.params import preset as vehicle_preset  # the name "preset" is a parameter here
from envs.model.plant import RunSpec
from envs.model.rail import MAX_SEGMENTS, Contamination, condition

V0_LIMIT_KMH = 250.0  # [km/h] highest v0 the kernel layout accepts (envs.model.layout.pack_vehicle)


@dataclass(frozen=True)
class Ranges:
    """Randomisation ranges of a random episode (all data, no code).

    ``(lo, hi)`` pairs are uniform ranges; ``p_*`` are probabilities.  Speeds
    in km/h, lengths in m, gradients in per mille, friction coefficients
    dimensionless.  Relative ranges (``*_rel``) multiply the model default.
    """

    # --- rail family -----------------------------------------------------------
    p_dry: float = 0.25  # [-] share of dry-rail episodes (WSP must stay silent)
    dry_mu: tuple[float, float] = (0.25, 0.35)  # [-] mu_min = mu_max of a dry rail (suite: 0.30)
    p_dry_patch: float = 0.4  # [-] a dry episode gets sudden very-low patches (suite `sudden`)
    mu_min: tuple[float, float] = (0.02, 0.15)  # [-] base mu_min of a contaminated rail (Barna §5.3.1)
    mu_max: tuple[float, float] = (0.15, 0.30)  # [-] clean-rail friction of a contaminated rail
    mu_gap: float = 0.05  # [-] mu_max is at least mu_min + mu_gap
    # --- patches of very low adhesion (soap, oil, leaves) -------------------------
    p_patch: float = 0.5  # [-] a contaminated episode gets patches
    n_patches: tuple[int, int] = (1, 3)  # number of patches (inclusive)
    patch_mu: tuple[float, float] = (0.02, 0.05)  # [-] mu_min inside a patch (suite: 0.03)
    patch_len_m: tuple[float, float] = (10.0, 120.0)  # [m] patch length (suite: 20 m, 100 m)
    # --- sudden changes to another level over a long stretch -------------------------
    p_step: float = 0.25  # [-] a contaminated episode gets a sudden change
    step_mu: tuple[float, float] = (0.02, 0.30)  # [-] mu_min after the change
    step_len_m: tuple[float, float] = (50.0, 500.0)  # [m] length of the changed stretch
    # --- smooth noise on mu_min (suite: 5 %, 10 m) -------------------------------------
    p_noise: float = 0.8  # [-] share of episodes with noise
    noise_std: tuple[float, float] = (0.0, 0.10)  # [-] relative std
    noise_corr_m: tuple[float, float] = (5.0, 30.0)  # [m] correlation length
    # --- adhesion recovery constants around their defaults -----------------------------
    t_rest_rel: tuple[float, float] = (0.8, 1.2)  # [-] times RecoveryParams.t_rest (suite: +-20 %)
    E_min_rel: tuple[float, float] = (0.8, 1.2)  # [-] times RecoveryParams.E_min
    E_lim_rel: tuple[float, float] = (0.8, 1.2)  # [-] times RecoveryParams.E_lim
    # --- the run ------------------------------------------------------------------------
    v0_min_kmh: float = 40.0  # [km/h] lowest v0 of a stop (suite: 50 km/h)
    v0_max_rel: float = 1.1  # [-] highest v0 of a stop as a fraction of V_max (suite: 176 km/h = 1.1 * 160)
    p_mode_P: float = 0.25  # [-] share of brake mode P (else R)
    p_flat: float = 0.4  # [-] share of level track (else the gradient range)
    gradient_permille: tuple[float, float] = (-50.0, 50.0)  # [per mille] + uphill (Barna §5.3.1)
    p_drag: float = 0.05  # [-] share of drag tests (hauled at constant v0, suite T12)
    drag_v0_rel: tuple[float, float] = (0.3, 0.8)  # [-] drag speed as a fraction of V_max (T12: 100 km/h)
    drag_s: tuple[float, float] = (10.0, 25.0)  # [s] drag duration (T12: 20 s)
    # --- domain randomisation of the other effects (model.md §9; off: the nominal model) ---------
    effects: tuple[str, ...] = ()  # effects beyond the nominal ones that an episode may switch on
    p_effect: float = 1.0  # [-] each listed effect is on with this probability; its parameters are
    #                          drawn over envs.model.effect_params.RANGES

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad range."""
        for f in fields(self):
            val = getattr(self, f.name)
            if f.name == "effects":
                parse_effects(val, where="conditions.ranges.effects")
                if "adhesion_recovery" in val or "lever_hysteresis" in val:
                    raise ValueError(
                        "conditions.ranges.effects: list only effects beyond the nominal model "
                        "(adhesion_recovery and lever_hysteresis are always on)"
                    )
            elif f.name.startswith("p_"):
                if not (isinstance(val, (int, float)) and 0.0 <= val <= 1.0):
                    raise ValueError(f"conditions.ranges.{f.name}={val!r} must be a probability in [0, 1]")
            elif isinstance(val, tuple):
                if (
                    len(val) != 2
                    or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in val)
                    or val[1] < val[0]
                ):
                    raise ValueError(f"conditions.ranges.{f.name}={val!r} must be a pair (lo, hi) with lo <= hi")
        if self.mu_min[0] <= 0 or self.patch_mu[0] <= 0 or self.step_mu[0] <= 0 or self.dry_mu[0] <= 0:
            raise ValueError("conditions.ranges: friction coefficients must be positive")
        if self.n_patches[0] < 0 or self.n_patches[1] + 1 > MAX_SEGMENTS:
            raise ValueError(f"conditions.ranges.n_patches={self.n_patches}: at most {MAX_SEGMENTS - 1} patches")
        if self.noise_std[1] >= 1.0 or self.noise_std[0] < 0.0:
            raise ValueError(f"conditions.ranges.noise_std={self.noise_std} must lie in [0, 1)")
        if self.noise_corr_m[0] <= 0:
            raise ValueError(f"conditions.ranges.noise_corr_m={self.noise_corr_m} must be positive")
        for k in ("t_rest_rel", "E_min_rel", "E_lim_rel"):
            if getattr(self, k)[0] <= 0:
                raise ValueError(f"conditions.ranges.{k}={getattr(self, k)} must be positive")
        if not (0 < self.v0_min_kmh and 0 < self.v0_max_rel):
            raise ValueError(
                f"conditions.ranges: v0_min_kmh={self.v0_min_kmh} and v0_max_rel={self.v0_max_rel} must be positive"
            )
        if max(abs(self.gradient_permille[0]), abs(self.gradient_permille[1])) > 50.0:
            raise ValueError(f"conditions.ranges.gradient_permille={self.gradient_permille} must lie within +-50")


#: The randomisation of the env's default (random) mode.
DEFAULT_RANGES = Ranges()


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    lo, hi = lo_hi
    return float(lo + (hi - lo) * rng.random())


def _estimated_stop_m(v0_kmh: float, decel: float = 0.7) -> float:
    """[m] rough stopping distance used to place patches along the run."""
    v0 = v0_kmh / 3.6
    return v0 * v0 / (2.0 * decel) + 1.5 * v0


_DEFAULT = ModelConfig()  # the default rates, adhesion, recovery and ECU constants


def draw_run(
    rng: np.random.Generator, ranges: Ranges = DEFAULT_RANGES, preset: str = "coach"
) -> tuple[RunSpec, ModelConfig]:
    """Draw one run and its model config from ``ranges`` with generator ``rng``.

    The model is the nominal one (model.md §9) of vehicle ``preset``, with the
    recovery constants drawn around their defaults.

    >>> run, cfg = draw_run(np.random.default_rng(3), preset="emu_trailer")
    >>> cfg.vehicle.name, run.v0_kmh <= 250.0
    ('emu_trailer', True)
    """
    veh = vehicle_preset(preset)
    v_max = veh.v_max_kmh
    # --- the run ---
    drag = rng.random() < ranges.p_drag
    if drag:
        v0 = min(_u(rng, ranges.drag_v0_rel) * v_max, V0_LIMIT_KMH)
        drag_s = _u(rng, ranges.drag_s)
    else:
        hi = max(ranges.v0_min_kmh, ranges.v0_max_rel * v_max)
        v0 = min(_u(rng, (ranges.v0_min_kmh, hi)), V0_LIMIT_KMH)
        drag_s = 20.0
    mode = "P" if rng.random() < ranges.p_mode_P else "R"
    grad = 0.0 if rng.random() < ranges.p_flat else _u(rng, ranges.gradient_permille)
    # --- the rail ---
    s_est = _estimated_stop_m(v0) if not drag else v0 / 3.6 * drag_s
    segments: list[tuple[float, float, float]] = []
    if rng.random() < ranges.p_dry:
        mu_min = _u(rng, ranges.dry_mu)
        mu_max = mu_min
        n_p = (
            int(rng.integers(ranges.n_patches[0], ranges.n_patches[1] + 1)) if rng.random() < ranges.p_dry_patch else 0
        )
    else:
        mu_min = _u(rng, ranges.mu_min)
        mu_max = max(_u(rng, ranges.mu_max), mu_min + ranges.mu_gap)
        if rng.random() < ranges.p_step:
            start = _u(rng, (0.0, s_est))
            segments.append((start, start + _u(rng, ranges.step_len_m), _u(rng, ranges.step_mu)))
        n_p = int(rng.integers(ranges.n_patches[0], ranges.n_patches[1] + 1)) if rng.random() < ranges.p_patch else 0
    for _ in range(n_p):
        start = _u(rng, (0.0, s_est))
        segments.append((start, start + _u(rng, ranges.patch_len_m), _u(rng, ranges.patch_mu)))
    if rng.random() < ranges.p_noise:
        noise_std, corr = _u(rng, ranges.noise_std), _u(rng, ranges.noise_corr_m)
    else:
        noise_std, corr = 0.0, 10.0
    cont = Contamination(
        mu_min=mu_min,
        mu_max=min(mu_max, 1.0),
        segments=tuple(segments[:MAX_SEGMENTS]),
        noise_std=noise_std,
        noise_corr_m=corr,
        seed=int(rng.integers(2**31)),
    )
    # --- the model ---
    rc = _DEFAULT.recovery
    e_min = rc.E_min * _u(rng, ranges.E_min_rel)
    e_lim = max(rc.E_lim * _u(rng, ranges.E_lim_rel), 1.5 * e_min)
    rec = RecoveryParams(t_rest=rc.t_rest * _u(rng, ranges.t_rest_rel), E_min=e_min, E_lim=e_lim, dx_c=rc.dx_c)
    # the default sub-models' (frozen) instances shared, not built anew: the vector env draws a run per episode
    d = _DEFAULT
    cfg = ModelConfig(vehicle=veh, time=d.time, adhesion=d.adhesion, recovery=rec, ecu=d.ecu, effects=NOMINAL)
    if ranges.effects:  # domain randomisation: only drawn when asked, so the nominal stream stays as it was
        on = [e for e in ranges.effects if rng.random() < ranges.p_effect]
        cfg = replace(cfg, effects=NOMINAL | frozenset(on)).with_effect_params(draw_effect_params(rng, on, veh.n_axles))
    run = RunSpec(
        v0_kmh=v0, mode=mode, gradient_permille=grad, condition=cont, kind="drag" if drag else "stop", drag_s=drag_s
    )
    return run, cfg


def draw_runs(
    seed: int, n: int, preset: str = "coach", ranges: Ranges = DEFAULT_RANGES
) -> list[tuple[RunSpec, ModelConfig]]:
    """``n`` runs drawn with ``np.random.default_rng(seed)``: a reproducible set (tuning, tests)."""
    rng = np.random.default_rng(seed)
    return [draw_run(rng, ranges, preset) for _ in range(int(n))]


@dataclass(frozen=True)
class FixedConditions:
    """Fixed-condition mode: every episode runs ``run`` (what the suite uses).

    With ``perturb`` each episode applies the suite's repetition perturbation
    (suite.md §1, :func:`perturb_repetition`), drawn from the env's generator:
    smooth noise of relative std ``noise_std`` and correlation ``noise_corr_m``
    on ``mu_min``, ``t_rest`` scaled within ``1 +- t_rest_rel``, and the
    ``sensor`` effect's noise reseeded where that effect is on.
    """

    run: RunSpec = field(default_factory=RunSpec)
    preset: str = "coach"
    effects: frozenset = NOMINAL
    perturb: bool = False
    noise_std: float = 0.05  # [-] suite.md §1
    noise_corr_m: float = 10.0  # [m] suite.md §1
    t_rest_rel: float = 0.2  # [-] suite.md §1

    def draw(self, rng: np.random.Generator) -> tuple[RunSpec, ModelConfig]:
        """Return the fixed run (perturbed with ``rng`` when ``perturb``) and its model config."""
        cfg = ModelConfig(vehicle=vehicle_preset(self.preset), effects=frozenset(self.effects))
        if not self.perturb:
            return self.run, cfg
        return perturb_repetition(self.run, cfg, rng, self.noise_std, self.noise_corr_m, self.t_rest_rel)


def perturb_repetition(
    run: RunSpec, cfg: ModelConfig, rng: np.random.Generator, noise_std: float, noise_corr_m: float, t_rest_rel: float
) -> tuple[RunSpec, ModelConfig]:
    """The suite's repetition perturbation (suite.md §1), drawn from ``rng``: the one copy of the rule.

    Three draws, in this order: the seed of a smooth noise of relative std ``noise_std`` and
    correlation ``noise_corr_m`` [m] on ``mu_min`` (none at ``noise_std = 0``), a factor uniform in
    ``1 +- t_rest_rel`` on ``t_rest``, and the seed of the ``sensor`` effect's noise where that
    effect is on.  The suite's repetitions (:meth:`envs.suite.programme.Suite.repetition`) and the
    env's perturbed fixed conditions (:class:`FixedConditions`) both come here.
    """
    noise_seed = int(rng.integers(2**31))
    factor = 1.0 + t_rest_rel * (2.0 * float(rng.random()) - 1.0)
    sensor_seed = int(rng.integers(2**31))
    cfg = replace(cfg, recovery=replace(cfg.recovery, t_rest=cfg.recovery.t_rest * factor))
    if "sensor" in cfg.effects:
        cfg = cfg.with_effect_params({"sensor": replace(cfg.params_of("sensor"), seed=float(sensor_seed))})
    cont = run.contamination()
    if noise_std > 0:
        cont = cont.with_noise(noise_std, noise_corr_m, noise_seed)
    return replace(run, condition=cont), cfg


@dataclass(frozen=True)
class RandomConditions:
    """Random mode: every episode draws its run from ``ranges`` (:func:`draw_run`)."""

    ranges: Ranges = DEFAULT_RANGES
    preset: str = "coach"

    def draw(self, rng: np.random.Generator) -> tuple[RunSpec, ModelConfig]:
        """Draw one run from the ranges."""
        return draw_run(rng, self.ranges, self.preset)


Conditions = FixedConditions | RandomConditions


def make_conditions(spec=None, preset: str = "coach") -> Conditions:
    """Turn the env's ``conditions`` argument into a :class:`FixedConditions` or :class:`RandomConditions`.

    Accepted: ``None`` or ``"random"`` (the default ranges); a suite condition
    name such as ``"low"`` (fixed, v0 120 km/h, mode R); a :class:`RunSpec`
    (fixed); a :class:`Ranges`; a ready :class:`FixedConditions` or
    :class:`RandomConditions`; or a dict ``{"mode": "random", <Ranges fields>}``
    or ``{"mode": "fixed", <RunSpec fields>, "perturb": bool}`` (YAML-friendly;
    ``brake_mode`` stands for the RunSpec's ``mode``).

    >>> make_conditions({"mode": "fixed", "v0_kmh": 160, "condition": "sudden"}).run.v0_kmh
    160
    >>> make_conditions({"mode": "random", "p_dry": 0.0}).ranges.p_dry
    0.0
    """
    if spec is None or spec == "random":
        return RandomConditions(DEFAULT_RANGES, preset)
    if isinstance(spec, (FixedConditions, RandomConditions)):
        return spec
    if isinstance(spec, Ranges):
        spec.validate()
        return RandomConditions(spec, preset)
    if isinstance(spec, RunSpec):
        Contamination.validate(spec.contamination())
        return FixedConditions(spec, preset)
    if isinstance(spec, str):
        condition(spec)  # raises on an unknown name
        return FixedConditions(RunSpec(v0_kmh=120.0, condition=spec), preset)
    if isinstance(spec, dict):
        d = dict(spec)
        mode = d.pop("mode", "random")
        if mode == "random":
            names = {f.name for f in fields(Ranges)}
            bad = sorted(set(d) - names)
            if bad:
                raise ValueError(f"conditions: unknown range(s) {bad}; expected some of {sorted(names)}")
            r = Ranges(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
            r.validate()
            return RandomConditions(r, preset)
        if mode == "fixed":
            fixed_keys = {"perturb", "noise_std", "noise_corr_m", "t_rest_rel", "effects"}
            extra = {k: d.pop(k) for k in list(d) if k in fixed_keys}
            if "brake_mode" in d:
                d["mode"] = d.pop("brake_mode")
            names = {f.name for f in fields(RunSpec)}
            bad = sorted(set(d) - names)
            if bad:
                raise ValueError(
                    f"conditions: unknown run field(s) {bad}; expected some of "
                    f"{sorted(names | fixed_keys | {'brake_mode'})}"
                )
            if "effects" in extra:
                extra["effects"] = model_effects(extra["effects"], where="conditions.effects")
            run = RunSpec(**d)
            if isinstance(run.condition, dict):
                from envs.model.rail import contamination_from_dict

                run = replace(run, condition=contamination_from_dict(run.condition))
            run.contamination().validate()
            return FixedConditions(run, preset, **extra)
        raise ValueError(f"conditions: mode {mode!r}: expected 'random' or 'fixed'")
    raise ValueError(
        f"conditions: {spec!r}: expected None, 'random', a condition name, a RunSpec, Ranges, "
        "FixedConditions, RandomConditions or a dict with 'mode'"
    )
