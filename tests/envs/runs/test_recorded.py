"""Recorded runs: the reader, its checks, campaigns, CSV/Parquet and writing a simulated run (envs.runs.recorded)."""

import json
from dataclasses import replace

import numpy as np
import pytest

from envs.model.plant import Plant, RunSpec
from envs.model.run import run_plant
from envs.runs.recorded import RecordedRunError, from_trace, meta_for, read_campaign, read_run, save_run, write_run

META = {
    "vehicle": "coach",
    "vehicle_overrides": {"m": 47500},
    "test": "T06",
    "kind": "stop",
    "v0_kmh": 120.0,
    "brake_mode": "R",
    "gradient_permille": 0.0,
    "condition": "low",
    "notes": "free text",
    "operator": "rig 2",
}
N_ROWS = 20


def good_rows() -> tuple[list[str], list[list[str]]]:
    """Build a 4-axle run at 10 Hz: header and rows of strings."""
    header = (
        ["t", "v"]
        + [f"v{i}" for i in range(1, 5)]
        + [f"p{i}" for i in range(1, 5)]
        + [f"cmd{i}" for i in range(1, 5)]
        + ["x", "a", "event"]
    )
    rows = []
    for j in range(N_ROWS):
        t = 0.1 * j
        v = 120.0 - 5.0 * t
        rows.append(
            [f"{t:.1f}", f"{v:.3f}"]
            + [f"{v - i:.3f}" for i in range(4)]
            + [f"{300 + i:.1f}" for i in range(4)]
            + [str((j + i) % 7 - 3) for i in range(4)]
            + [f"{v / 3.6 * t:.3f}", "-1.389", "ok" if j % 2 else ""]
        )
    return header, rows


def write(folder, name="run", header=None, rows=None, meta=META, sidecar=True):
    """Write a recorded run (CSV and, unless told not to, its sidecar) and return its path."""
    h0, r0 = good_rows()
    header, rows = header or h0, rows or r0
    path = folder / f"{name}.csv"
    path.write_text("\n".join(",".join(r) for r in [header] + rows) + "\n")
    if sidecar:
        (folder / f"{name}.json").write_text(json.dumps(meta))
    return path


def test_good_run_in_si(tmp_path):
    """A good file is read into SI units with its unknown keys and columns kept."""
    run = read_run(write(tmp_path))
    assert run.n_axles == 4 and run.t.shape == (N_ROWS,)
    np.testing.assert_allclose(run.v_ms[:2], [120 / 3.6, 119.5 / 3.6])
    np.testing.assert_allclose(run.v_axles_ms[0], np.array([120, 119, 118, 117]) / 3.6)
    np.testing.assert_allclose(run.p_pa[0], [300e3, 301e3, 302e3, 303e3])
    assert run.cmd.dtype == np.int64 and run.cmd[0].tolist() == [-3, -2, -1, 0]
    assert run.a_ms2[0] == pytest.approx(-1.389)
    assert run.meta.vehicle_overrides == {"m": 47500} and run.meta.vehicle_params().m == 47500.0
    assert run.meta.extra == {"operator": "rig 2"}  # unknown keys kept
    assert "event" in run.extra_columns  # unknown columns kept, unchecked
    spec = run.run_spec()
    assert (spec.v0_kmh, spec.mode, spec.condition, spec.kind) == (120.0, "R", "low", "stop")


def _set(rows, row, col, value):
    header, _ = good_rows()
    rows[row - 1][header.index(col)] = value
    return rows


def _drop(header, rows, col):
    k = header.index(col)
    return [h for h in header if h != col], [r[:k] + r[k + 1 :] for r in rows]


def _bad_csv(kind):
    """(header, rows, meta, expected substrings of the message) for one kind of bad file."""
    header, rows = good_rows()
    meta = dict(META)
    if kind == "missing_column":
        header, rows = _drop(header, rows, "v3")
        return header, rows, meta, ["'v3'", "missing column"]
    if kind == "non_monotonic":
        rows[6][0] = "0.45"  # row 7 goes back in time
        return header, rows, meta, ["row 7", "'t'", "not strictly increasing"]
    if kind == "nan":
        return header, _set(rows, 8, "v2", "nan"), meta, ["row 8", "'v2'", "NaN"]
    if kind == "inf":
        return header, _set(rows, 3, "p4", "inf"), meta, ["row 3", "'p4'", "inf"]
    if kind == "not_a_number":
        return header, _set(rows, 5, "x", "12,5".replace(",", ";")), meta, ["row 5", "'x'", "not a number"]
    if kind == "empty_cell":
        return header, _set(rows, 4, "v", ""), meta, ["row 4", "'v'", "empty cell"]
    if kind == "short_row":
        rows[9] = rows[9][:-2]
        return header, rows, meta, ["row 10", "fields"]
    if kind == "wrong_axle_count":
        for c in ("v4", "p4", "cmd4"):
            header, rows = _drop(header, rows, c)
        return header, rows, meta, ["'v4'", "wrong axle count", "4 axles"]
    if kind == "too_many_axles":
        header = header + ["v5"]
        rows = [r + ["100"] for r in rows]
        return header, rows, meta, ["'v5'", "wrong axle count"]
    if kind == "unknown_preset":
        return header, rows, {**meta, "vehicle": "tram"}, ["key 'vehicle'", "tram"]
    if kind == "bad_override_name":
        return header, rows, {**meta, "vehicle_overrides": {"mass": 1}}, ["key 'vehicle_overrides'", "mass"]
    if kind == "bad_override_value":
        return header, rows, {**meta, "vehicle_overrides": {"m": -5}}, ["key 'vehicle_overrides'", "m=-5"]
    if kind == "cmd_range":
        return header, _set(rows, 6, "cmd3", "4"), meta, ["row 6", "'cmd3'", "-3..3"]
    if kind == "cmd_fraction":
        return header, _set(rows, 2, "cmd1", "1.5"), meta, ["row 2", "'cmd1'", "integer"]
    if kind == "low_rate":
        for r in rows[9:]:
            r[0] = f"{float(r[0]) + 0.15:.2f}"  # a 0.25 s gap before row 10
        return header, rows, meta, ["row 10", "'t'", "below 10 Hz"]
    if kind == "bad_condition":
        return header, rows, {**meta, "condition": "wet"}, ["key 'condition'", "wet"]
    if kind == "missing_key":
        return header, rows, {k: v for k, v in meta.items() if k != "kind"}, ["key 'kind'", "missing"]
    if kind == "bad_kind":
        return header, rows, {**meta, "kind": "coast"}, ["key 'kind'", "coast"]
    if kind == "no_header":
        return rows[0], rows[1:], meta, ["'t'", "missing column"]
    raise KeyError(kind)


BAD_KINDS = [
    "missing_column",
    "non_monotonic",
    "nan",
    "inf",
    "not_a_number",
    "empty_cell",
    "short_row",
    "wrong_axle_count",
    "too_many_axles",
    "unknown_preset",
    "bad_override_name",
    "bad_override_value",
    "cmd_range",
    "cmd_fraction",
    "low_rate",
    "bad_condition",
    "missing_key",
    "bad_kind",
    "no_header",
]


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_bad_file_refused_with_file_row_and_fault(tmp_path, kind):
    """Each kind of bad file is refused naming the file, row/column/key and fault."""
    header, rows, meta, expect = _bad_csv(kind)
    path = write(tmp_path, "bad", header, rows, meta)
    with pytest.raises(RecordedRunError) as ei:
        read_run(path)
    msg = str(ei.value)
    assert isinstance(ei.value, ValueError)
    assert "bad.csv" in msg or "bad.json" in msg, msg
    for s in expect:
        assert s in msg, (s, msg)


def test_row_number_is_data_row_and_line(tmp_path):
    """Row numbers count data rows; the line number includes the header."""
    header, rows, meta, _ = _bad_csv("nan")
    msg = str(pytest.raises(RecordedRunError, read_run, write(tmp_path, "b", header, rows, meta)).value)
    assert "row 8 (line 9)" in msg  # data row 8 is line 9 of the file (line 1 = header)


def test_missing_sidecar_and_bad_json(tmp_path):
    """A missing or unreadable sidecar is refused naming it."""
    path = write(tmp_path, "lonely", sidecar=False)
    with pytest.raises(RecordedRunError, match=r"lonely\.csv.*missing sidecar lonely\.json"):
        read_run(path)
    (tmp_path / "lonely.json").write_text("{not json")
    with pytest.raises(RecordedRunError, match=r"lonely\.json.*bad JSON at line 1"):
        read_run(path)


def test_null_condition_accepted(tmp_path):
    """Condition null (unknown adhesion) is valid."""
    run = read_run(write(tmp_path, meta={**META, "condition": None}))
    assert run.meta.condition is None and run.run_spec().condition == "low"


def test_overrides_change_axle_count(tmp_path):
    """The expected axle count follows vehicle_overrides.axle_offsets."""
    header, rows, _, _ = _bad_csv("wrong_axle_count")
    meta = {**META, "vehicle_overrides": {"axle_offsets": [0.0, 2.5, 19.0]}}
    assert read_run(write(tmp_path, "three", header, rows, meta)).n_axles == 3


def test_campaign_keeps_good_runs(tmp_path):
    """A campaign with one bad file reports it and keeps the others."""
    write(tmp_path, "a")
    write(tmp_path, "c")
    header, rows, meta, _ = _bad_csv("nan")
    write(tmp_path, "b", header, rows, meta)
    (tmp_path / "notes.txt").write_text("not a run")
    good, bad = read_campaign(tmp_path)
    assert [r.name for r in good] == ["a", "c"]
    assert len(bad) == 1 and bad[0][0].endswith("b.csv")
    assert "b.csv" in bad[0][1] and "row 8" in bad[0][1] and "'v2'" in bad[0][1]


def test_csv_and_parquet_give_the_same_run(tmp_path):
    """The same run saved as CSV and as Parquet reads back the same."""
    run = read_run(write(tmp_path, "orig"))
    run = replace(run, extra_columns={})
    a = read_run(save_run(tmp_path / "same.csv", run))
    b = read_run(save_run(tmp_path / "same.parquet", run))
    assert a.meta == b.meta == run.meta
    for f in ("t", "v_ms", "v_axles_ms", "p_pa", "cmd", "x_m", "a_ms2"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-12, atol=0, err_msg=f)
        np.testing.assert_allclose(getattr(a, f), getattr(run, f), rtol=1e-12, atol=1e-9, err_msg=f)
    assert b.cmd.dtype == np.int64


def test_parquet_nan_refused(tmp_path):
    """A NaN in a Parquet file is refused with its row and column."""
    run = read_run(write(tmp_path, "orig"))
    v = run.v_axles_ms.copy()
    v[11, 2] = np.nan
    path = save_run(tmp_path / "holey.parquet", replace(run, v_axles_ms=v, extra_columns={}))
    with pytest.raises(RecordedRunError, match=r"holey\.parquet: row 12, column 'v3'"):
        read_run(path)


def test_write_run_cmd_is_level_of_the_cycle(tmp_path):
    """The cmd at t is the level of the ECU cycle containing t; rows at the sensor rate."""
    spec = RunSpec(v0_kmh=40.0, condition="dry")
    plant = Plant.build([spec], trace=True)
    seq = np.array([3, 3, 0, -1, 2, 1, -3, 3])

    def levels(p, c):
        return np.full((1, 4), seq[c % len(seq)], dtype=np.int64)

    tr = run_plant(plant, levels)[0]
    path = write_run(tmp_path / "sim.csv", tr, spec, test="X", effects={"lever_hysteresis"})
    rec = read_run(path)
    assert rec.meta.extra["simulated_effects"] == ["lever_hysteresis"] and rec.meta.test == "X"
    np.testing.assert_allclose(np.diff(rec.t), 0.01, atol=1e-9)  # sensor rate, T_s = 10 ms
    cycle = np.floor(rec.t / 0.1 + 1e-6).astype(int)
    np.testing.assert_array_equal(rec.cmd[:, 0], seq[cycle % len(seq)])
    np.testing.assert_allclose(rec.v_ms, tr.ts_v, atol=1e-6 / 3.6)
    np.testing.assert_allclose(rec.p_pa, tr.ts_pressure, atol=0.05 + 1e-9)  # 4 decimals in kPa
    assert rec.x_m[-1] == pytest.approx(tr.ts_x[-1], abs=1e-6)


def test_from_trace_cycle_rate_without_sensor_rows():
    """An untraced run is written at the cycle rate with the cycle's level."""
    spec = RunSpec(v0_kmh=30.0, condition="dry")
    plant = Plant.build([spec], trace=False)
    tr = run_plant(plant, lambda p, c: np.full((1, 4), 3 if c % 2 else 0, dtype=np.int64))[0]
    rec = from_trace(tr, meta_for(spec))
    np.testing.assert_array_equal(rec.t, tr.t)
    np.testing.assert_array_equal(rec.cmd[:-1, 0], [0 if c % 2 == 0 else 3 for c in range(len(tr.t) - 1)])
