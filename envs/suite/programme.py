"""The test programme as data: tests, criteria, repetitions (suite.md §1-2).

A programme is a YAML file shipped in ``envs/suite/data/suite_<name>.yaml``, one per
vehicle preset (``coach``, ``emu_trailer``); :func:`load_suite` reads one by
name or path and checks every field.  Repetition ``k`` of a test perturbs the
run (suite.md §1): smooth noise on ``mu_min`` (relative std 5 %, correlation
length 10 m) and ``t_rest`` scaled within ±20 %, both drawn from a generator
seeded by ``(seed, test id, k)`` only, so every controller of a campaign meets
the same conditions in repetition ``k`` (paired comparisons) and a campaign is
reproducible bit for bit.

>>> suite = load_suite("coach")
>>> [t.id for t in suite.tests][:4], suite.reps
(['T01', 'T02', 'T04', 'T06'], 10)
>>> suite.test("T07").criteria.max_ratio_to
('T02', 1.5)
>>> run, cfg = suite.repetition(suite.test("T06"), seed=0, k=3)
>>> run == suite.repetition(suite.test("T06"), seed=0, k=3)[0], run.contamination().noise_std
(True, 0.05)
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from envs.model.effects import NOMINAL, model_effects
from envs.model.layout import pack_vehicle
from envs.model.params import ModelConfig, preset
from envs.model.plant import RunSpec
from envs.model.rail import CONDITIONS
from envs.rl.conditions import perturb_repetition

DATA_DIR = Path(__file__).resolve().parent / "data"
CRITERIA_KEYS = ("silent", "max_distance_m", "max_ratio_to", "no_lock_above_kmh", "never_locked")
_TEST_KEYS = {"id", "kind", "mode", "v0_kmh", "condition", "gradient_permille", "drag_s", "criteria", "note"}
_TOP_KEYS = {"suite", "preset", "reps", "repetition", "tests"}
_REP_KEYS = {"noise_std", "noise_corr_m", "t_rest_rel"}


@dataclass(frozen=True)
class Criteria:
    """Pass criteria of one test; each holds in every repetition for the test to pass."""

    silent: bool = False  # no WSP intervention: every level +3 and no vent slot
    max_distance_m: float | None = None  # [m] stopping distance limit
    max_ratio_to: tuple[str, float] | None = None  # (test id, ratio): s <= ratio * mean s(test id)
    no_lock_above_kmh: float | None = None  # [km/h] no axle locked while the vehicle is faster
    never_locked: bool = False  # no axle locked at any time

    def names(self) -> list[str]:
        """The criteria this test sets, in :data:`CRITERIA_KEYS` order."""
        out = []
        for k in CRITERIA_KEYS:
            v = getattr(self, k)
            if v not in (None, False):
                out.append(k)
        return out

    def describe(self) -> str:
        """A short human-readable statement of the criteria."""
        parts = []
        if self.silent:
            parts.append("WSP silent")
        if self.max_distance_m is not None:
            parts.append(f"s <= {self.max_distance_m:g} m")
        if self.max_ratio_to is not None:
            parts.append(f"s <= {self.max_ratio_to[1]:g} s({self.max_ratio_to[0]})")
        if self.no_lock_above_kmh is not None:
            parts.append(f"no lock above {self.no_lock_above_kmh:g} km/h")
        if self.never_locked:
            parts.append("never locked")
        return "; ".join(parts) if parts else "reported only"

    def to_dict(self) -> dict:
        """The criteria as in the YAML file."""
        d: dict = {}
        for k in self.names():
            v = getattr(self, k)
            d[k] = {"test": v[0], "ratio": v[1]} if k == "max_ratio_to" else v
        return d


@dataclass(frozen=True)
class SuiteTest:
    """One test of the programme (a row of suite.md §2)."""

    id: str
    kind: str  # "stop" or "drag"
    mode: str  # brake mode "R" or "P"
    v0_kmh: float  # [km/h]
    condition: str  # name in envs.model.rail.CONDITIONS
    gradient_permille: float  # [per mille] + uphill
    criteria: Criteria
    drag_s: float = 20.0  # [s] duration of a drag test
    note: str = ""

    def run_spec(self) -> RunSpec:
        """The unperturbed run of this test."""
        return RunSpec(
            v0_kmh=self.v0_kmh,
            mode=self.mode,
            gradient_permille=self.gradient_permille,
            condition=self.condition,
            kind=self.kind,
            drag_s=self.drag_s,
        )

    def to_dict(self) -> dict:
        """The test as in the YAML file."""
        d = {
            "id": self.id,
            "kind": self.kind,
            "mode": self.mode,
            "v0_kmh": self.v0_kmh,
            "condition": self.condition,
            "gradient_permille": self.gradient_permille,
            "criteria": self.criteria.to_dict(),
            "note": self.note,
        }
        if self.kind == "drag":
            d["drag_s"] = self.drag_s
        return d


@dataclass(frozen=True)
class Suite:
    """A programme: its tests, default repetitions and repetition perturbation."""

    name: str
    preset: str
    tests: tuple[SuiteTest, ...]
    reps: int = 10
    noise_std: float = 0.05  # [-] suite.md §1
    noise_corr_m: float = 10.0  # [m] suite.md §1
    t_rest_rel: float = 0.2  # [-] suite.md §1
    source: str = ""  # file it was read from

    @property
    def ids(self) -> list[str]:
        """Test ids in programme order."""
        return [t.id for t in self.tests]

    def test(self, test_id: str) -> SuiteTest:
        """The test named ``test_id``; an unknown id raises ``ValueError``."""
        for t in self.tests:
            if t.id == test_id:
                return t
        raise ValueError(f"suite {self.name!r}: unknown test {test_id!r}; expected some of {self.ids}")

    def select(self, ids: list[str] | None) -> tuple[list[str], list[str]]:
        """Tests to run for the requested ``ids`` (None: all), in programme order.

        Returns ``(run, added)``: the ids to run, and those added only because a
        requested test's ``max_ratio_to`` refers to them.  Unknown ids raise
        ``ValueError`` naming them.
        """
        if ids is None:
            return self.ids, []
        bad = [i for i in ids if i not in self.ids]
        if bad:
            raise ValueError(f"suite {self.name!r}: unknown test(s) {bad}; expected some of {self.ids}")
        want = set(ids)
        added = set()
        for i in ids:
            ref = self.test(i).criteria.max_ratio_to
            if ref is not None and ref[0] not in want:
                added.add(ref[0])
        run = [i for i in self.ids if i in want or i in added]
        return run, [i for i in run if i in added]

    def config(self, effects: frozenset | None = None) -> ModelConfig:
        """The model of this suite: its preset with ``effects`` (default the nominal model)."""
        return ModelConfig(vehicle=preset(self.preset), effects=NOMINAL if effects is None else frozenset(effects))

    def repetition(
        self, test: SuiteTest, seed: int, k: int, effects: frozenset | None = None
    ) -> tuple[RunSpec, ModelConfig]:
        """Run and model of repetition ``k`` of ``test`` in a campaign seeded ``seed`` (suite.md §1).

        The generator is seeded by ``(seed, crc32(test id), k)``: smooth noise of
        relative std :attr:`noise_std` and correlation :attr:`noise_corr_m` on
        ``mu_min`` (its own seed drawn from the generator), ``t_rest`` times a
        factor uniform in ``1 ± t_rest_rel``, and the seed of the ``sensor``
        effect's noise where that effect is on.
        """
        return perturb_repetition(
            test.run_spec(),
            self.config(effects),
            rep_rng(seed, test.id, k),
            self.noise_std,
            self.noise_corr_m,
            self.t_rest_rel,
        )


def suite_effects(spec: str | None, where: str = "--effects") -> frozenset:
    """The effects of a campaign: :func:`envs.model.effects.model_effects` (the nominal model plus those named).

    ``None`` or ``""``: the nominal model; ``"none"``: the base model (no
    effect); ``"a,b,-c"``: the nominal model with ``a`` and ``b`` added and
    ``c`` removed; ``"none,a"``: exactly ``a``.  Unknown or unimplemented
    names raise ``ValueError``.

    >>> sorted(suite_effects("-lever_hysteresis"))
    ['adhesion_recovery']
    """
    return model_effects(spec, where)


def rep_rng(seed: int, test_id: str, k: int) -> np.random.Generator:
    """The generator of repetition ``k`` of test ``test_id`` under campaign ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(test_id.encode()), int(k)]))


def available_suites() -> list[str]:
    """Names of the programmes shipped in ``envs/suite/data`` (``suite_<name>.yaml``)."""
    return sorted(p.stem[len("suite_") :] for p in DATA_DIR.glob("suite_*.yaml"))


def _num(val, where: str, positive: bool = False) -> float:
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
        raise ValueError(f"{where}={val!r} is not a finite number")
    if positive and val <= 0:
        raise ValueError(f"{where}={val!r} must be positive")
    return float(val)


def _criteria(d, where: str) -> Criteria:
    if d is None:
        return Criteria()
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a mapping of criteria, got {d!r}")
    bad = sorted(set(d) - set(CRITERIA_KEYS))
    if bad:
        raise ValueError(f"{where}: unknown criteria {bad}; expected some of {list(CRITERIA_KEYS)}")
    kw: dict = {}
    for k in ("silent", "never_locked"):
        if k in d:
            if not isinstance(d[k], bool):
                raise ValueError(f"{where}.{k}={d[k]!r} must be true or false")
            kw[k] = d[k]
    if "max_distance_m" in d:
        kw["max_distance_m"] = _num(d["max_distance_m"], f"{where}.max_distance_m", positive=True)
    if "no_lock_above_kmh" in d:
        kw["no_lock_above_kmh"] = _num(d["no_lock_above_kmh"], f"{where}.no_lock_above_kmh")
    if "max_ratio_to" in d:
        r = d["max_ratio_to"]
        if not isinstance(r, dict) or set(r) != {"test", "ratio"} or not isinstance(r["test"], str):
            raise ValueError(f"{where}.max_ratio_to={r!r} must be {{test: ID, ratio: r}}")
        kw["max_ratio_to"] = (r["test"], _num(r["ratio"], f"{where}.max_ratio_to.ratio", positive=True))
    return Criteria(**kw)


def suite_from_dict(d: dict, source: str = "<dict>") -> Suite:
    """Build and check a :class:`Suite` from the parsed YAML mapping."""
    if not isinstance(d, dict):
        raise ValueError(f"{source}: expected a mapping with {sorted(_TOP_KEYS)}")
    bad = sorted(set(d) - _TOP_KEYS)
    if bad:
        raise ValueError(f"{source}: unknown key(s) {bad}; expected some of {sorted(_TOP_KEYS)}")
    for k in ("suite", "preset", "tests"):
        if k not in d:
            raise ValueError(f"{source}: missing {k!r}")
    preset(d["preset"])  # raises on an unknown preset
    rep = d.get("repetition") or {}
    bad = sorted(set(rep) - _REP_KEYS)
    if bad:
        raise ValueError(f"{source}: repetition has unknown key(s) {bad}; expected some of {sorted(_REP_KEYS)}")
    reps = d.get("reps", 10)
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise ValueError(f"{source}: reps={reps!r} must be a positive integer")
    tests = []
    seen = set()
    for j, t in enumerate(d["tests"] or []):
        where = f"{source}: tests[{j}]"
        if not isinstance(t, dict):
            raise ValueError(f"{where}: expected a mapping")
        bad = sorted(set(t) - _TEST_KEYS)
        if bad:
            raise ValueError(f"{where}: unknown key(s) {bad}; expected some of {sorted(_TEST_KEYS)}")
        tid = t.get("id")
        if not isinstance(tid, str) or not tid:
            raise ValueError(f"{where}: id={tid!r} must be a non-empty string")
        if tid in seen:
            raise ValueError(f"{where}: duplicate id {tid!r}")
        seen.add(tid)
        where = f"{source}: test {tid}"
        kind = t.get("kind", "stop")
        if kind not in ("stop", "drag"):
            raise ValueError(f"{where}: kind={kind!r}: expected 'stop' or 'drag'")
        mode = t.get("mode", "R")
        if mode not in ("R", "P"):
            raise ValueError(f"{where}: mode={mode!r}: expected 'R' or 'P'")
        cond = t.get("condition")
        if cond not in CONDITIONS:
            raise ValueError(f"{where}: condition={cond!r}: expected one of {sorted(CONDITIONS)}")
        tests.append(
            SuiteTest(
                id=tid,
                kind=kind,
                mode=mode,
                v0_kmh=_num(t.get("v0_kmh"), f"{where}.v0_kmh", positive=True),
                condition=cond,
                gradient_permille=_num(t.get("gradient_permille", 0.0), f"{where}.gradient_permille"),
                criteria=_criteria(t.get("criteria"), f"{where}.criteria"),
                drag_s=_num(t.get("drag_s", 20.0), f"{where}.drag_s", positive=True),
                note=str(t.get("note", "")),
            )
        )
    if not tests:
        raise ValueError(f"{source}: no tests")
    for t in tests:
        ref = t.criteria.max_ratio_to
        if ref is not None:
            if ref[0] not in seen:
                raise ValueError(f"{source}: test {t.id}: max_ratio_to refers to unknown test {ref[0]!r}")
            if ref[0] == t.id or next(u for u in tests if u.id == ref[0]).criteria.max_ratio_to is not None:
                raise ValueError(f"{source}: test {t.id}: max_ratio_to must refer to a test without one")
    suite = Suite(
        name=str(d["suite"]),
        preset=str(d["preset"]),
        tests=tuple(tests),
        reps=reps,
        noise_std=_num(rep.get("noise_std", 0.05), f"{source}: repetition.noise_std"),
        noise_corr_m=_num(rep.get("noise_corr_m", 10.0), f"{source}: repetition.noise_corr_m", True),
        t_rest_rel=_num(rep.get("t_rest_rel", 0.2), f"{source}: repetition.t_rest_rel"),
        source=source,
    )
    if not (0.0 <= suite.noise_std < 1.0 and 0.0 <= suite.t_rest_rel < 1.0):
        raise ValueError(f"{source}: repetition noise_std and t_rest_rel must lie in [0, 1)")
    for t in suite.tests:  # every run must be one the kernel accepts
        run, cfg = suite.repetition(t, 0, 0)
        try:
            pack_vehicle(
                cfg,
                run.v0_kmh,
                run.mode,
                run.gradient_permille,
                run.contamination(),
                run.drag_s if run.kind == "drag" else None,
            )
        except ValueError as e:
            raise ValueError(f"{source}: test {t.id}: {e}") from None
    return suite


def load_suite(name_or_path: str | Path) -> Suite:
    """The programme named ``name_or_path`` (see :func:`available_suites`) or read from a YAML path.

    Raises ``ValueError`` with a clear message for an unknown name, an
    unreadable file or a bad field.
    """
    s = str(name_or_path)
    p = Path(s)
    if s.endswith((".yaml", ".yml")) or p.is_file():
        path = p
    else:
        path = DATA_DIR / f"suite_{s}.yaml"
        if not path.is_file():
            raise ValueError(f"unknown suite {s!r}; expected one of {available_suites()} or a YAML file path")
    from envs.model.textfile import TextFileError, read_text

    try:
        data = yaml.safe_load(read_text(path))
    except TextFileError as e:
        raise ValueError(f"suite file {e.path!r}: {e.fault}") from None
    except yaml.YAMLError as e:
        raise ValueError(f"suite file {str(path)!r} is not valid YAML: {e}") from None
    return suite_from_dict(data, source=path.name)
