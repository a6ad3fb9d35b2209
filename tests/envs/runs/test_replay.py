"""Replay and EN 15595 validation: round trips, a dry run, a model gap, the CLI.

Of envs.runs.replay and envs.runs.validation.
"""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from envs.model.effects import parse_effects
from envs.model.params import ModelConfig, VehicleParams
from envs.model.plant import Plant, RunSpec
from envs.model.run import run_plant, simulate
from envs.runs.recorded import RecordedRun, read_run, save_run, write_run
from envs.runs.replay import cmd_schedule, main, replay
from envs.runs.validation import as_errors, target_deceleration, theoretical_distance

REPO = Path(__file__).resolve().parents[3]
JSON_KEYS = {
    "distance_real_m",
    "distance_sim_m",
    "distance_error_pct",
    "speed_error_max_kmh",
    "as_error_pct",
    "validated",
}


def slide_rule(plant: Plant, cycle: int) -> np.ndarray:
    """Act as a simple threshold WSP: vent above 6 km/h of slide, hold above 3 km/h, else fill."""
    sigma = plant.sigma_kmh  # [km/h]
    lv = np.full(sigma.shape, 3, dtype=np.int64)
    lv[sigma > 3.0] = 0
    lv[sigma > 6.0] = -3
    return lv


@pytest.fixture(scope="module")
def low_wsp(tmp_path_factory):
    """Coach, low adhesion, 120 km/h, nominal model, threshold WSP: written as a recorded run."""
    folder = tmp_path_factory.mktemp("low")
    spec = RunSpec(v0_kmh=120.0, condition="low")
    tr = run_plant(Plant.build([spec], ModelConfig(), trace=True), slide_rule)[0]
    levels, counts = np.unique(tr.level, return_counts=True)
    assert {-3, 0, 3} <= set(levels.tolist()) and counts.min() > 20  # the level sequence is not trivial
    csv = write_run(folder / "t06.csv", tr, spec, test="T06", effects=ModelConfig().effects)
    return csv, tr


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_round_trip_replays_exactly(low_wsp, fmt, tmp_path):
    """A simulated run written and replayed validates with ~0 error (CSV and Parquet)."""
    csv, tr = low_wsp
    rec = read_run(csv) if fmt == "csv" else read_run(save_run(tmp_path / "t06.parquet", read_run(csv)))
    out = replay(rec)
    assert out["effects"] == ["adhesion_recovery", "lever_hysteresis"] and out["condition"] == "low"
    assert out["distance_real_m"] == pytest.approx(tr.stopping_distance_m, abs=1e-3)
    assert out["distance_error_pct"] < 0.01
    assert out["speed_error_max_kmh"] < 0.05
    assert all(e is None or e < 1e-3 for e in out["as_error_pct"])
    assert out["as_real"][0][2] > 5.0  # the recording really slides (10-20 % band)
    assert out["validated"] is True and out["dry_check"] is False


def test_drag_round_trip(tmp_path):
    """A drag test (hauled at 100 km/h for 20 s on low) written and replayed validates."""
    spec = RunSpec(v0_kmh=100.0, condition="low", kind="drag", drag_s=20.0)
    tr = run_plant(Plant.build([spec], ModelConfig(), trace=True), slide_rule)[0]
    rec = read_run(write_run(tmp_path / "t12.csv", tr, spec, test="T12"))
    assert rec.meta.kind == "drag" and rec.meta.drag_s == 20.0 and rec.t[-1] == pytest.approx(20.0)
    out = replay(rec)
    assert out["distance_real_m"] == pytest.approx(100 / 3.6 * 20.0, rel=1e-6)
    assert out["as_real"][0][2] > 5.0 and out["validated"] is True
    assert all(e is None or e < 1e-3 for e in out["as_error_pct"])


def test_round_trip_with_unknown_condition(low_wsp, tmp_path):
    """Condition null is replayed on low and the output says so."""
    csv, _ = low_wsp
    rec = read_run(csv)
    out = replay(replace(rec, meta=replace(rec.meta, condition=None)))
    assert out["condition"] == "low" and out["condition_assumed"] is True and "low" in out["note"]
    assert out["validated"] is True


def test_wrong_cmd_breaks_validation(low_wsp):
    """Replaying without the recorded cmd does not validate."""
    csv, _ = low_wsp
    rec = read_run(csv)
    out = replay(replace(rec, cmd=None))  # no cmd column: +3 everywhere, the wheels lock
    assert out["cmd_recorded"] is False
    assert out["distance_error_pct"] > 5.0 and out["validated"] is False


def test_dry_rail_run_validates(tmp_path):
    """A dry run validates, the dry-rail check included."""
    spec = RunSpec(v0_kmh=120.0, condition="dry")
    tr = simulate(spec, trace=True)[0]
    rec = read_run(write_run(tmp_path / "t01.csv", tr, spec, test="T01"))
    out = replay(replace(rec, cmd=None))  # a dry run without WSP: no cmd column needed
    assert out["dry_check"] is True
    assert out["distance_theory_m"] == pytest.approx(tr.stopping_distance_m, rel=0.01)
    assert out["dry_error_pct"] < 1.0 and out["dry_ok"] is True
    assert out["as_error_pct"][1:] == [None] * 5  # no slide above 5 % in the recording
    assert out["validated"] is True


def test_base_model_recording_shows_gap_on_nominal_replay(tmp_path):
    """Recorded with --effects none (no adhesion recovery), replayed nominal: no WSP on low locks and differs."""
    spec = RunSpec(v0_kmh=120.0, condition="low")
    cfg = ModelConfig(effects=parse_effects("none"))
    tr = simulate(spec, cfg, trace=True)[0]
    path = write_run(tmp_path / "base.csv", tr, spec, effects=cfg.effects)
    rec = read_run(path)
    nominal = replay(rec)
    assert nominal["distance_error_pct"] > 5.0 and nominal["validated"] is False
    assert nominal["distance_sim_m"] < nominal["distance_real_m"]  # recovery cleans the rail: shorter stop
    same = replay(rec, effects="none")
    assert same["distance_error_pct"] < 0.01 and same["validated"] is True


def test_effect_params(low_wsp, tmp_path):
    """--effect-params: recovery parameters change the run; parameters of an effect that is off are refused."""
    csv, _ = low_wsp
    rec = read_run(csv)
    slower = replay(rec, effect_params={"adhesion_recovery": {"t_rest": 1.0}})
    assert slower["distance_error_pct"] > 0.1  # a different recovery gives a different run
    assert replay(rec, effect_params={})["distance_error_pct"] < 0.01
    with pytest.raises(ValueError, match="pad_friction parameters given but the effect is off"):
        replay(rec, effect_params={"pad_friction": {"hot_per_MJ": 0.0}})
    with pytest.raises(ValueError, match="no parameter"):
        replay(rec, effects="adhesion_recovery,lever_hysteresis,pad_friction", effect_params={"pad_friction": {"k": 1}})
    hot = replay(
        rec,
        effects="adhesion_recovery,lever_hysteresis,pad_friction",
        effect_params={"pad_friction": {"hot_per_MJ": 0.05}},
    )
    assert (
        hot["distance_sim_m"]
        != replay(rec, effects="adhesion_recovery,lever_hysteresis,pad_friction")["distance_sim_m"]
    )
    with pytest.raises(ValueError, match="effect is off"):
        replay(rec, effects="none", effect_params={"adhesion_recovery": {"t_rest": 1.0}})


def test_cmd_schedule_last_sample_at_or_before_cycle():
    """Cycle k gets the cmd of the last sample at or before k T_c."""
    t = np.array([0.02, 0.05, 0.10, 0.13, 0.21, 0.30, 0.3999])
    cmd = np.array([[1], [2], [3], [-1], [-2], [0], [-3]])
    rec = RecordedRun(meta=None, t=t, v_ms=np.ones(7), v_axles_ms=np.ones((7, 1)), cmd=cmd)
    # k T_c = 0 (before the first sample: +3), 0.1 (sample 0.10), 0.2 (0.13), 0.3 (0.30), 0.4 (0.3999), then held
    assert cmd_schedule(rec, 0.1, 6)[:, 0].tolist() == [3, 3, -1, 0, -3, -3]


def test_as_errors_guard_and_undefined_bands():
    """AS errors: undefined where AS_real = 0, tiny bands reported but not checked."""
    real = np.array([[50.0, 30.0, 19.8, 0.2, 0.0, 0.0], [60.0, 30.0, 10.0, 0.0, 0.0, 0.0]])
    sim = np.array([[55.0, 27.0, 18.0, 0.0, 0.0, 0.0], [40.0, 33.0, 22.0, 0.0, 0.0, 0.0]])
    res = as_errors(real, sim, floor_pct=0.5)
    want = [(10.0 + 100.0 / 3) / 2, 10.0, (1.8 / 19.8 * 100 + 120.0) / 2, 100.0, None, None]
    for got, w in zip(res["as_error_pct"], want):
        assert got == pytest.approx(w) if w is not None else got is None
    assert res["as_error_checked_pct"][3] is None  # 0.2 % of the time: reported, not checked
    assert res["as_ok"] == [False, True, False, None, None, None]
    assert res["as_error_axle_pct"][1][3] is None
    assert as_errors(real, sim, floor_pct=0.0)["as_ok"][3] is False  # plain HIL-bench 2020 rule


def test_theoretical_distance_closed_form():
    """With no resistance and an instant brake the theory is v0^2 / (2 a)."""
    veh = VehicleParams(c0=0.0, c1=0.0, c2=0.0, tau_in=1e-4, T_F=1e-4)  # no resistance, instant brake
    a = target_deceleration(veh, "R")
    assert 1.2 < a < 1.6  # the coach's full-application deceleration
    v0 = 100.0 / 3.6
    assert theoretical_distance(veh, "R", 100.0) == pytest.approx(v0**2 / (2 * a), rel=1e-3)


def test_cli_json_and_text(low_wsp, capsys):
    """The CLI prints the JSON keys, or text."""
    csv, _ = low_wsp
    assert main([str(csv), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert JSON_KEYS <= set(out)
    assert len(out["as_error_pct"]) == 6 and out["validated"] is True
    assert main([str(csv), "--effects", "none"]) == 0
    text = capsys.readouterr().out
    assert "distance_error_pct" in text and "validated" in text


def test_cli_bad_file_exit_2(tmp_path, low_wsp):
    """A bad file: exit status 2, stderr names file, row, column and fault."""
    csv, _ = low_wsp
    lines = Path(csv).read_text().splitlines()
    cells = lines[5].split(",")
    cells[3] = "nan"
    lines[5] = ",".join(cells)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    bad.with_suffix(".json").write_text(Path(csv).with_suffix(".json").read_text())
    proc = subprocess.run(
        [sys.executable, "-m", "envs.runs.replay", str(bad), "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert "bad.csv" in proc.stderr and "row 5" in proc.stderr and "'v2'" in proc.stderr and "NaN" in proc.stderr


def test_cli_bad_effects_and_params_exit_2(low_wsp, tmp_path, capsys):
    """Bad --effects or --effect-params: exit status 2 with a message."""
    csv, _ = low_wsp
    assert main([str(csv), "--effects", "warp_drive"]) == 2
    assert "warp_drive" in capsys.readouterr().err
    params = tmp_path / "p.yaml"
    params.write_text("sensor: {noise: 0.1}\n")
    assert main([str(csv), "--effect-params", str(params)]) == 2
    err = capsys.readouterr().err
    assert "p.yaml" in err and "sensor has no parameter(s) ['noise']" in err
    params.write_text("{}\n")
    assert main([str(csv), "--effect-params", str(params), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["validated"] is True
