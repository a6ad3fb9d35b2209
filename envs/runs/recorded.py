"""Recorded braking runs: read, check and write (docs/data.md §1).

A recorded run is ``NAME.csv`` (or ``NAME.parquet``, same columns) plus the
JSON sidecar ``NAME.json`` in the same folder.  Columns, in the file's units:
``t`` [s], ``v`` [km/h], ``v1..vN`` [km/h], optional ``p1..pN`` [kPa],
``cmd1..cmdN`` [level -3..3], ``x`` [m], ``a`` [m/s^2].  Other columns are kept
(unchecked, as read) in :attr:`RecordedRun.extra_columns`.

:class:`RecordedRun` holds everything in SI (``v_ms``, ``v_axles_ms``,
``p_pa``, ...); the file units appear only in this module.  The sidecar is
kept as :class:`RunMeta`: the keys of docs/data.md §1 as fields, any other key in
:attr:`RunMeta.extra` (kept, never used).  One key of our own is read when
present: ``drag_s`` [s], the duration of a drag test (default: the recorded
duration).

Checks (:func:`read_run` refuses the file with a :class:`RecordedRunError`
naming the file, the row (data row 1 is the first line after the CSV header,
i.e. line 2) or the column or key, and the fault): missing sidecar, bad JSON,
missing or ill-typed sidecar key, unknown preset, bad vehicle override,
unknown condition, missing header or column, a row of the wrong length, an
empty or non-numeric cell, NaN or inf, time not strictly increasing, a gap
between samples longer than 0.1 s (rate below 10 Hz), an axle count that is
not the preset's, ``cmd`` not an integer in -3..3, a physically impossible
speed (below -2 km/h, or above 1.25 times the larger of ``V_max`` and ``v0``)
or cylinder pressure (below -20 kPa, or above 1.25 times the preset's
``p_max`` in R plus 20 kPa), a file that is not UTF-8 text (a UTF-8
byte-order mark, which spreadsheets write, is accepted).  Every sample's NaN is an
error, optional columns included: a column with holes should be left out.

:func:`write_run` saves a simulated :class:`envs.model.run.RunTrace` as a
recorded run: the sensor-rate rows (a trace without them, ``trace=False``, is
refused: it would not validate on replay); ``cmd`` at time ``t`` is the level applied in the ECU cycle that starts
at or before ``t`` (cycle ``c`` covers ``[c T_c, (c+1) T_c)``), so the cmd at
``t = k T_c`` is exactly the level of cycle ``k`` and a replay reproduces the
run.  Precision: 6 decimals for ``t`` [s], speeds [km/h], ``x`` [m] and ``a``,
4 for pressures [kPa]: speed round-off is 5e-7 km/h, far below anything the
validation metrics resolve.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from envs.model.params import KMH, VehicleParams, preset
from envs.model.plant import RunSpec
from envs.model.rail import CONDITIONS
from envs.model.textfile import TextFileError, read_text

MIN_RATE_HZ = 10.0  # [Hz] docs/data.md §1
MAX_GAP_S = 1.0 / MIN_RATE_HZ  # [s] longest allowed sample interval
GAP_TOL_S = 1e-6  # [s] round-off allowed on that interval
KPA = 1e3  # [Pa per kPa]
DATA_SUFFIXES = (".csv", ".parquet")
KNOWN_KEYS = (
    "vehicle",
    "vehicle_overrides",
    "test",
    "kind",
    "v0_kmh",
    "brake_mode",
    "gradient_permille",
    "condition",
    "notes",
    "drag_s",
)
REQUIRED_KEYS = ("vehicle", "kind", "v0_kmh", "brake_mode")
# Physically possible values (beyond them a file is refused, not replayed).  The tolerances are wide
# against measurement noise (a speed sensor reads a little below zero at standstill, a pressure
# transducer a few kPa off) and narrow against a wrong unit, sign or column.
SPEED_TOL_KMH = 2.0  # [km/h] a speed below -this is impossible
OVERSPEED = 1.25  # [-] a speed above this times max(V_max, v0) is impossible in a braking
PRESSURE_TOL_KPA = 20.0  # [kPa] a cylinder gauge pressure below -this is impossible
OVERPRESSURE = 1.25  # [-] a pressure above this times the preset's p_max in R (plus the tolerance) too
_AXLE_COL = re.compile(r"^(v|p|cmd)([1-9][0-9]*)$")


class RecordedRunError(ValueError):
    """A recorded run that cannot be used; the message names file, row/column/key and fault."""

    def __init__(
        self,
        file,
        fault: str,
        row: int | None = None,
        column: str | None = None,
        key: str | None = None,
        line: bool = False,
    ):
        self.file, self.fault, self.row, self.column, self.key = str(file), fault, row, column, key
        where = []
        if row is not None:
            where.append(f"row {row}" + (f" (line {row + 1})" if line else ""))
        if column is not None:
            where.append(f"column {column!r}")
        if key is not None:
            where.append(f"key {key!r}")
        super().__init__(f"{self.file}: {', '.join(where) + ': ' if where else ''}{fault}")


@dataclass(frozen=True)
class RunMeta:
    """The JSON sidecar of a recorded run (docs/data.md §1); unknown keys in ``extra``."""

    vehicle: str = "coach"  # preset name
    vehicle_overrides: dict = field(default_factory=dict)
    test: str | None = None  # test id, e.g. "T06"
    kind: str = "stop"  # "stop" or "drag"
    v0_kmh: float = 120.0  # [km/h] speed at brake onset
    brake_mode: str = "R"  # "R" or "P"
    gradient_permille: float = 0.0  # [per mille] positive uphill
    condition: str | None = None  # suite.md §1 name, None = adhesion not known
    notes: str | None = None
    drag_s: float | None = None  # [s] drag-test duration (our key; default: recorded duration)
    extra: dict = field(default_factory=dict)  # unknown keys, kept

    def vehicle_params(self) -> VehicleParams:
        """Return the preset with the overrides applied (raises ``ValueError`` if bad)."""
        veh = preset(self.vehicle).with_overrides(self.vehicle_overrides)
        veh.validate()
        return veh

    def to_json(self) -> dict:
        """Return the sidecar as a JSON-ready dict (unknown keys back at top level)."""
        d = {k: getattr(self, k) for k in KNOWN_KEYS}
        if d["drag_s"] is None:
            del d["drag_s"]
        return {**d, **self.extra}


@dataclass
class RecordedRun:
    """One recorded braking in SI units; rows are samples, per-axle arrays ``(n, n_axles)``."""

    meta: RunMeta
    t: np.ndarray  # [s] from brake onset, strictly increasing
    v_ms: np.ndarray  # [m/s] vehicle (reference-instrument) speed
    v_axles_ms: np.ndarray  # [m/s] circumferential speed per axle
    p_pa: np.ndarray | None = None  # [Pa] brake-cylinder gauge pressure per axle
    cmd: np.ndarray | None = None  # [level] WSP command per axle, int -3..3
    x_m: np.ndarray | None = None  # [m] distance from brake onset
    a_ms2: np.ndarray | None = None  # [m/s^2] vehicle acceleration (negative braking)
    extra_columns: dict = field(default_factory=dict)  # unknown columns, as read
    path: Path | None = None

    @property
    def n_axles(self) -> int:
        """Number of axles."""
        return self.v_axles_ms.shape[1]

    @property
    def name(self) -> str:
        """File stem, or ``"<memory>"``."""
        return self.path.stem if self.path else "<memory>"

    def run_spec(self, condition_default: str = "low") -> RunSpec:
        """Return the :class:`RunSpec` of this test; an unknown condition becomes ``condition_default``."""
        drag_s = self.meta.drag_s if self.meta.drag_s is not None else float(self.t[-1])
        return RunSpec(
            v0_kmh=self.meta.v0_kmh,
            mode=self.meta.brake_mode,
            gradient_permille=self.meta.gradient_permille,
            condition=self.meta.condition or condition_default,
            kind=self.meta.kind,
            drag_s=drag_s,
        )


# --- the sidecar --------------------------------------------------------------------
def sidecar_path(path: str | Path) -> Path:
    """``NAME.json`` next to ``NAME.csv`` / ``NAME.parquet``."""
    return Path(path).with_suffix(".json")


def _number(d: dict, key: str, file, lo: float, hi: float, default=None) -> float | None:
    if key not in d or d[key] is None:
        return default
    val = d[key]
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
        raise RecordedRunError(file, f"{val!r} is not a finite number", key=key)
    if not lo <= val <= hi:
        raise RecordedRunError(file, f"{val} outside [{lo}, {hi}]", key=key)
    return float(val)


def _choice(d: dict, key: str, file, allowed: tuple) -> str:
    val = d[key]
    if val not in allowed:
        raise RecordedRunError(file, f"{val!r}: expected one of {list(allowed)}", key=key)
    return val


def _text(d: dict, key: str, file) -> str | None:
    val = d.get(key)
    if val is not None and not isinstance(val, str):
        raise RecordedRunError(file, f"{val!r} is not a string", key=key)
    return val


def parse_meta(d: object, file: str | Path = "<sidecar>") -> RunMeta:
    """Check a sidecar dict and turn it into :class:`RunMeta`; raises :class:`RecordedRunError`."""
    if not isinstance(d, dict):
        raise RecordedRunError(file, f"the sidecar must be a JSON object, got {type(d).__name__}")
    for key in REQUIRED_KEYS:
        if key not in d:
            raise RecordedRunError(file, "missing", key=key)
    vehicle = d["vehicle"]
    if not isinstance(vehicle, str):
        raise RecordedRunError(file, f"{vehicle!r} is not a preset name", key="vehicle")
    try:
        preset(vehicle)
    except ValueError as e:
        raise RecordedRunError(file, str(e), key="vehicle") from None
    over = d.get("vehicle_overrides") or {}
    if not isinstance(over, dict):
        raise RecordedRunError(file, f"{over!r} is not an object", key="vehicle_overrides")
    cond = d.get("condition")
    if cond is not None and cond not in CONDITIONS:
        raise RecordedRunError(
            file, f"unknown adhesion condition {cond!r}; expected one of {sorted(CONDITIONS)} or null", key="condition"
        )
    test = d.get("test")
    meta = RunMeta(
        vehicle=vehicle,
        vehicle_overrides=dict(over),
        test=None if test is None else str(test),
        kind=_choice(d, "kind", file, ("stop", "drag")),
        v0_kmh=_number(d, "v0_kmh", file, 1e-9, 250.0),
        brake_mode=_choice(d, "brake_mode", file, ("R", "P")),
        gradient_permille=_number(d, "gradient_permille", file, -50.0, 50.0, default=0.0),
        condition=cond,
        notes=_text(d, "notes", file),
        drag_s=_number(d, "drag_s", file, 1e-9, 3600.0),
        extra={k: v for k, v in d.items() if k not in KNOWN_KEYS},
    )
    try:
        meta.vehicle_params()
    except ValueError as e:
        raise RecordedRunError(file, str(e), key="vehicle_overrides") from None
    return meta


def _text_of(path: Path) -> str:
    """The file as text: UTF-8, with or without the byte-order mark a spreadsheet writes."""
    try:
        return read_text(path)
    except TextFileError as e:
        raise RecordedRunError(path, e.fault) from None


def read_meta(path: str | Path) -> RunMeta:
    """Read and check the sidecar of data file ``path`` (UTF-8, a byte-order mark allowed)."""
    side = sidecar_path(path)
    if not side.is_file():
        raise RecordedRunError(path, f"missing sidecar {side.name}")
    try:
        d = json.loads(_text_of(side))
    except json.JSONDecodeError as e:
        raise RecordedRunError(side, f"bad JSON at line {e.lineno}, column {e.colno}: {e.msg}") from None
    return parse_meta(d, side)


# --- the columns --------------------------------------------------------------------
def _read_csv(path: Path) -> tuple[list[str], dict[str, list[str]]]:
    text = _text_of(path)
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as e:  # a NUL byte, an unterminated quote at the end: not a CSV table
        raise RecordedRunError(path, f"not a CSV table ({e})") from None
    if not rows or not any(c.strip() for c in rows[0]):
        raise RecordedRunError(path, "empty file: a header row is required")
    header = [c.strip() for c in rows[0]]
    if "t" not in header:
        raise RecordedRunError(path, "missing column (no header row naming 't'?)", column="t")
    body = rows[1:]
    while body and not any(c.strip() for c in body[-1]):  # trailing blank lines
        body.pop()
    for j, r in enumerate(body, start=1):
        if len(r) != len(header):
            raise RecordedRunError(path, f"{len(r)} fields, the header has {len(header)}", row=j, line=True)
    cols = {h: [r[k].strip() for r in body] for k, h in enumerate(header)}
    return header, cols


def _csv_numbers(path: Path, name: str, cells: list[str]) -> np.ndarray:
    try:
        return np.array(cells, dtype=float)
    except ValueError:
        for j, c in enumerate(cells, start=1):
            try:
                float(c)
            except ValueError:
                fault = "empty cell" if c == "" else f"{c!r} is not a number"
                raise RecordedRunError(path, fault, row=j, column=name, line=True) from None
        raise


def _read_parquet(path: Path) -> tuple[list[str], dict]:
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as e:  # pyarrow raises several types for a damaged file
        raise RecordedRunError(path, f"cannot read Parquet: {e}") from None
    return list(table.column_names), {n: table.column(n) for n in table.column_names}


def _parquet_numbers(path: Path, name: str, col) -> np.ndarray:
    import pyarrow as pa

    if not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type)):
        raise RecordedRunError(path, f"type {col.type}, expected numbers", column=name)
    if col.null_count:
        j = int(np.flatnonzero(np.asarray(col.is_null().to_numpy(zero_copy_only=False)))[0]) + 1
        raise RecordedRunError(path, "empty cell (null)", row=j, column=name)
    return col.cast(pa.float64()).to_numpy(zero_copy_only=False).astype(float)


def _axle_columns(path, header: list[str], prefix: str, n_axles: int, vehicle: str, required: bool) -> list[str] | None:
    found = sorted(int(m.group(2)) for h in header if (m := _AXLE_COL.match(h)) and m.group(1) == prefix)
    if not found and not required:
        return None
    want = list(range(1, n_axles + 1))
    if found == want:
        return [f"{prefix}{i}" for i in want]
    m = len(found)
    if found == list(range(1, m + 1)):  # a contiguous set of the wrong size
        col = f"{prefix}{n_axles + 1}" if m > n_axles else f"{prefix}{m + 1}"
        raise RecordedRunError(
            path,
            f"wrong axle count: {m} columns {prefix}1..{prefix}{m}, vehicle {vehicle!r} has {n_axles} axles",
            column=col,
        )
    missing = [i for i in want if i not in found]
    if missing:
        raise RecordedRunError(path, "missing column", column=f"{prefix}{missing[0]}")
    extra = [i for i in found if i not in want]
    raise RecordedRunError(
        path, f"wrong axle count: vehicle {vehicle!r} has {n_axles} axles", column=f"{prefix}{extra[0]}"
    )


def _first_bad(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def _check_finite(path, name: str, a: np.ndarray, line: bool) -> None:
    j = _first_bad(~np.isfinite(a))
    if j is not None:
        fault = "NaN" if np.isnan(a[j]) else f"infinite value {a[j]}"
        raise RecordedRunError(path, fault, row=j + 1, column=name, line=line)


def _check_time(path, t: np.ndarray, line: bool) -> None:
    if t.size < 2:
        raise RecordedRunError(path, f"{t.size} data row(s), at least 2 are needed")
    dt = np.diff(t)
    j = _first_bad(dt <= 0)
    if j is not None:
        raise RecordedRunError(
            path, f"time not strictly increasing: t={t[j + 1]} s after t={t[j]} s", row=j + 2, column="t", line=line
        )
    j = _first_bad(dt > MAX_GAP_S + GAP_TOL_S)
    if j is not None:
        raise RecordedRunError(
            path,
            f"gap of {dt[j]:.4g} s since the previous row: rate below {MIN_RATE_HZ:g} Hz",
            row=j + 2,
            column="t",
            line=line,
        )


def _check_cmd(path, name: str, a: np.ndarray, line: bool) -> None:
    j = _first_bad((a != np.round(a)) | (a < -3) | (a > 3))
    if j is not None:
        raise RecordedRunError(
            path, f"cmd {a[j]:g} is not an integer level in -3..3", row=j + 1, column=name, line=line
        )


def _check_range(path, name: str, a: np.ndarray, lo: float, hi: float, unit: str, why: str, line: bool) -> None:
    j = _first_bad((a < lo) | (a > hi))
    if j is not None:
        raise RecordedRunError(
            path,
            f"{a[j]:g} {unit} is physically impossible: expected {lo:g}..{hi:g} {unit} ({why})",
            row=j + 1,
            column=name,
            line=line,
        )


def _check_physics(path, meta: RunMeta, veh: VehicleParams, num: dict, groups: dict, line: bool) -> None:
    """Refuse speeds and pressures no braking can have (see :data:`SPEED_TOL_KMH` and the rest)."""
    v_hi = OVERSPEED * max(veh.v_max_kmh, meta.v0_kmh)
    why = f"speeds lie between standstill and {OVERSPEED:g} x max(V_max {veh.v_max_kmh:g}, v0 {meta.v0_kmh:g})"
    for name in ["v"] + groups["v"]:
        _check_range(path, name, num[name], -SPEED_TOL_KMH, v_hi, "km/h", why, line)
    p_hi = OVERPRESSURE * veh.p_max_R / KPA + PRESSURE_TOL_KPA
    why = f"cylinder gauge pressures lie between 0 and the preset's {veh.p_max_R / KPA:g} kPa in R"
    for name in groups["p"] or []:
        _check_range(path, name, num[name], -PRESSURE_TOL_KPA, p_hi, "kPa", why, line)


def _build(path: Path, meta: RunMeta, header: list[str], raw: dict, numbers, line: bool) -> RecordedRun:
    """Check the columns against the sidecar and convert them to SI."""
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise RecordedRunError(path, "duplicate column", column=dup)
    veh = meta.vehicle_params()
    n = veh.n_axles
    for name in ("t", "v"):
        if name not in header:
            raise RecordedRunError(path, "missing column", column=name)
    groups = {p: _axle_columns(path, header, p, n, meta.vehicle, p == "v") for p in ("v", "p", "cmd")}
    used = ["t", "v"] + [c for g in groups.values() if g for c in g] + [c for c in ("x", "a") if c in header]
    num = {}
    for name in used:
        num[name] = numbers(path, name, raw[name])
        _check_finite(path, name, num[name], line)
    _check_time(path, num["t"], line)
    _check_physics(path, meta, veh, num, groups, line)
    for name in groups["cmd"] or []:
        _check_cmd(path, name, num[name], line)

    def stack(g, scale):
        return None if g is None else np.stack([num[c] for c in g], axis=1) * scale

    cmd = stack(groups["cmd"], 1.0)
    return RecordedRun(
        meta=meta,
        t=num["t"],
        v_ms=num["v"] * KMH,
        v_axles_ms=stack(groups["v"], KMH),
        p_pa=stack(groups["p"], KPA),
        cmd=None if cmd is None else np.rint(cmd).astype(np.int64),
        x_m=num.get("x"),
        a_ms2=num.get("a"),
        extra_columns={h: raw[h] for h in header if h not in used},
        path=path,
    )


def read_run(path: str | Path) -> RecordedRun:
    """Read and check one recorded run (``.csv`` or ``.parquet`` plus its ``.json`` sidecar).

    Raises :class:`RecordedRunError` naming the file, row/column/key and fault.
    """
    path = Path(path)
    if path.suffix not in DATA_SUFFIXES:
        raise RecordedRunError(path, f"unknown file type {path.suffix!r}; expected {list(DATA_SUFFIXES)}")
    if not path.is_file():
        raise RecordedRunError(path, "no such file")
    meta = read_meta(path)
    if path.suffix == ".csv":
        header, raw = _read_csv(path)
        return _build(path, meta, header, raw, _csv_numbers, line=True)
    header, raw = _read_parquet(path)
    return _build(path, meta, header, raw, _parquet_numbers, line=False)


def read_campaign(folder: str | Path) -> tuple[list[RecordedRun], list[tuple[str, str]]]:
    """Every run of a campaign folder: (good runs, [(file, error message)] for the refused ones).

    Data files are ``*.csv`` and ``*.parquet`` (sorted by name); a bad file is
    reported and the others are still read.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordedRunError(folder, "not a folder")
    good, bad = [], []
    for p in sorted(q for q in folder.iterdir() if q.suffix in DATA_SUFFIXES and q.is_file()):
        try:
            good.append(read_run(p))
        except RecordedRunError as e:
            bad.append((str(p), str(e)))
    return good, bad


# --- from a simulation ----------------------------------------------------------------
def from_trace(trace, meta: RunMeta) -> RecordedRun:
    """Turn a :class:`envs.model.run.RunTrace` into a :class:`RecordedRun` (sensor rows if traced).

    ``cmd`` at time ``t`` is the level of the ECU cycle that starts at or before ``t``.
    """
    if trace.ts_t is not None:
        t, v, x = trace.ts_t, trace.ts_v, trace.ts_x
        va, p = trace.ts_wheel, trace.ts_pressure
    else:
        t, v, x, va, p = trace.t, trace.v, trace.x, trace.v_meas, trace.pressure
    cycle = np.searchsorted(trace.t, t + 1e-9, side="right") - 1
    cmd = np.asarray(trace.level)[np.clip(cycle, 0, len(trace.level) - 1)].astype(np.int64)
    a = np.gradient(v, t) if len(t) > 1 else np.zeros_like(v)
    return RecordedRun(
        meta=meta,
        t=np.array(t, dtype=float),
        v_ms=np.array(v, dtype=float),
        v_axles_ms=np.array(va, dtype=float),
        p_pa=np.array(p, dtype=float),
        cmd=cmd,
        x_m=np.array(x, dtype=float),
        a_ms2=a,
    )


def meta_for(
    run: RunSpec,
    vehicle: str = "coach",
    vehicle_overrides: dict | None = None,
    test: str | None = None,
    notes: str | None = None,
    effects=None,
    **extra,
) -> RunMeta:
    """Build the sidecar of a simulated ``run``; ``effects`` (if given) is kept as ``simulated_effects``."""
    cond = run.condition if isinstance(run.condition, str) else None
    if not isinstance(run.condition, str):
        extra.setdefault("contamination", asdict(run.condition))
    if effects is not None:
        extra.setdefault("simulated_effects", sorted(effects))
    return RunMeta(
        vehicle=vehicle,
        vehicle_overrides=dict(vehicle_overrides or {}),
        test=test,
        kind=run.kind,
        v0_kmh=float(run.v0_kmh),
        brake_mode=run.mode,
        gradient_permille=float(run.gradient_permille),
        condition=cond,
        notes=notes,
        drag_s=float(run.drag_s) if run.kind == "drag" else None,
        extra=extra,
    )


def _columns(rec: RecordedRun) -> dict[str, tuple[np.ndarray, str]]:
    """File columns of ``rec`` in file units, each with its CSV format."""
    cols = {"t": (rec.t, "%.6f"), "v": (rec.v_ms / KMH, "%.6f")}
    n = rec.n_axles
    for i in range(n):
        cols[f"v{i + 1}"] = (rec.v_axles_ms[:, i] / KMH, "%.6f")
    if rec.p_pa is not None:
        for i in range(n):
            cols[f"p{i + 1}"] = (rec.p_pa[:, i] / KPA, "%.4f")
    if rec.cmd is not None:
        for i in range(n):
            cols[f"cmd{i + 1}"] = (rec.cmd[:, i], "%d")
    if rec.x_m is not None:
        cols["x"] = (rec.x_m, "%.6f")
    if rec.a_ms2 is not None:
        cols["a"] = (rec.a_ms2, "%.6f")
    return cols


def save_run(path: str | Path, rec: RecordedRun) -> Path:
    """Write ``rec`` to ``path`` (``.csv`` or ``.parquet``) and its sidecar ``.json`` (parents created)."""
    path = Path(path)
    if path.suffix not in DATA_SUFFIXES:
        raise ValueError(f"{path}: expected a .csv or .parquet file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = _columns(rec)
    if path.suffix == ".csv":
        data = np.column_stack([c for c, _ in cols.values()])
        np.savetxt(path, data, fmt=[f for _, f in cols.values()], delimiter=",", header=",".join(cols), comments="")
    elif path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        def rounded(a, fmt):
            return a.astype(np.int64) if fmt == "%d" else np.round(a, int(fmt[2]))

        pq.write_table(pa.table({k: rounded(c, f) for k, (c, f) in cols.items()}), path)
    else:
        raise ValueError(f"{path}: expected a .csv or .parquet file name")
    sidecar_path(path).write_text(json.dumps(rec.meta.to_json(), indent=2) + "\n")
    return path


def write_run(
    path: str | Path,
    trace,
    run: RunSpec,
    vehicle: str = "coach",
    vehicle_overrides: dict | None = None,
    test: str | None = None,
    notes: str | None = None,
    effects=None,
    **extra,
) -> Path:
    """Save a simulated ``trace`` of ``run`` as a recorded run (``.csv`` or ``.parquet`` + ``.json``).

    ``vehicle``/``vehicle_overrides`` name the preset the trace was simulated
    with; ``effects`` (the model's effect set) is kept in the sidecar as
    ``simulated_effects``; other keyword arguments become sidecar keys.
    Missing parent folders are created.

    The trace must hold the sensor-rate rows (``simulate(..., trace=True)``):
    a replay is traced at the sensor rate, and the ECU's cycle rows (0.1 s)
    resolve a slide so coarsely that the AS bands of a replay against the very
    model that wrote them differ by tens of per cent, so such a file would not
    validate; it is refused with a ``ValueError`` saying so.
    """
    if trace.ts_t is None:
        raise ValueError(
            f"{path}: the trace holds only the ECU-cycle rows (every 0.1 s); a recorded run is "
            "written at the sensor rate so that its replay validates: simulate with trace=True"
        )
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    meta = meta_for(run, vehicle, vehicle_overrides, test, notes, effects, **extra)
    return save_run(path, from_trace(trace, meta))


CMD_TOL_S = 1e-4  # [s] a sample this close after k T_c still counts as "at" k T_c


def cmd_schedule(run: RecordedRun, T_c: float, n_cycles: int) -> np.ndarray:
    """Levels ``(n_cycles, n_axles)`` per ECU cycle: the recorded cmd in force at ``k T_c``."""
    if run.cmd is None:
        return np.full((n_cycles, run.n_axles), 3, dtype=np.int64)
    tk = np.arange(n_cycles) * T_c  # [s]
    idx = np.searchsorted(run.t, tk + CMD_TOL_S, side="right") - 1
    out = run.cmd[np.clip(idx, 0, len(run.t) - 1)].astype(np.int64)
    out[idx < 0] = 3
    return out
