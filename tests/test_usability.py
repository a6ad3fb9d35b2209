"""What a new user trips over (issue 17): one meaning of --effects, bad input, recorded runs they can make.

Every run here is short (40-60 km/h), so each test takes seconds once the
kernel is compiled.
"""

from __future__ import annotations

import json
import shlex
import warnings
from dataclasses import asdict, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers the ids)
from envs.model.effects import EFFECTS, NOMINAL, effects_spec, model_effects
from envs.model.plant import RunSpec
from envs.model.rail import Contamination
from envs.model.run import simulate
from envs.runs.recorded import RecordedRunError, read_campaign, read_run, write_run
from envs.runs.replay import main as replay_main
from envs.runs.replay import replay
from envs.runs.simulate import main as simulate_main

LOW40 = RunSpec(v0_kmh=40.0, condition="low")


def _json_of(capsys, rc_expected, fn, argv):
    rc = fn(argv)
    cap = capsys.readouterr()
    assert rc == rc_expected, cap.err
    return json.loads(cap.out) if rc == 0 else cap.err


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A short wet stop without WSP, written at the sensor rate: (csv path, trace)."""
    folder = tmp_path_factory.mktemp("rec")
    tr = simulate(LOW40, trace=True)[0]
    return write_run(folder / "low40.csv", tr, LOW40, test="X1"), tr


def _copy_run(src: Path, dst: Path, csv_bytes: bytes | None = None, side_bytes: bytes | None = None) -> Path:
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(src.read_bytes() if csv_bytes is None else csv_bytes)
    dst.with_suffix(".json").write_bytes(src.with_suffix(".json").read_bytes() if side_bytes is None else side_bytes)
    return dst


# --- one meaning of --effects -------------------------------------------------------------
@pytest.mark.parametrize(
    "spec, expected",
    [
        (None, NOMINAL),
        ("", NOMINAL),
        ("nominal", NOMINAL),
        ("none", frozenset()),
        ("pad_friction", NOMINAL | {"pad_friction"}),
        ("+pad_friction", NOMINAL | {"pad_friction"}),
        ("pad_friction,load_transfer", NOMINAL | {"pad_friction", "load_transfer"}),
        ("-lever_hysteresis", {"adhesion_recovery"}),
        ("none,pad_friction", {"pad_friction"}),
        ("all", frozenset(EFFECTS)),
        ("all,-sensor", frozenset(EFFECTS) - {"sensor"}),
        (["pad_friction"], NOMINAL | {"pad_friction"}),
        (["none", "sensor"], {"sensor"}),
    ],
)
def test_effects_words(spec, expected):
    assert model_effects(spec) == frozenset(expected)


@pytest.mark.parametrize(
    "spec, what",
    [
        ("warp_drive", "warp_drive"),
        ("pad_friction,none", "must come first"),
        ("-warp", "warp"),
        (["pad_friction", ""], "empty"),
    ],
)
def test_bad_effects_words_are_named(spec, what):
    with pytest.raises(ValueError, match=what):
        model_effects(spec)


def test_effects_spec_gives_back_the_set():
    for eff in (frozenset(), NOMINAL, frozenset(EFFECTS), {"pad_friction"}, {"sensor", "adhesion_recovery"}):
        assert model_effects(effects_spec(eff)) == frozenset(eff)


def test_every_entry_point_adds_the_named_effects_to_the_nominal_model(capsys, recorded):
    """simulate, replay, gym.make, evaluate and diagnose read an explicit list the same way."""
    from diagnosis.cli import main as diagnose_main
    from envs.suite.programme import suite_effects

    want = sorted(NOMINAL | {"pad_friction"})
    argv = ["--v0", "40", "--condition", "low", "--json"]
    sim = _json_of(capsys, 0, simulate_main, argv + ["--effects", "pad_friction"])
    assert sim["effects"] == want
    # the same stop as the set given in full, and not the stop without the nominal effects (on low
    # rail adhesion recovery changes a locked stop: it is not a no-op here)
    full = _json_of(
        capsys, 0, simulate_main, argv + ["--effects", "none,adhesion_recovery,lever_hysteresis,pad_friction"]
    )
    bare = _json_of(capsys, 0, simulate_main, argv + ["--effects", "none,pad_friction"])
    assert full["effects"] == want and full["stopping_distance_m"] == sim["stopping_distance_m"]
    assert bare["effects"] == ["pad_friction"] and bare["stopping_distance_m"] != sim["stopping_distance_m"]

    rep = _json_of(capsys, 0, replay_main, [str(recorded[0]), "--effects", "pad_friction", "--json"])
    assert rep["effects"] == want
    env = gym.make("wsp/Coach-v0", conditions="low", effects="pad_friction")
    env.reset(seed=0)
    assert sorted(env.unwrapped.model_config.effects) == want
    env = gym.make("wsp/Coach-v0", conditions="low", effects=["none", "sensor"])
    env.reset(seed=0)
    assert env.unwrapped.model_config.effects == {"sensor"}
    assert sorted(suite_effects("pad_friction")) == want
    # diagnose: the same words; a bad one is refused with status 2 before anything runs
    assert diagnose_main(["--runs", str(recorded[0].parent), "--out", "unused", "--base-effects", "warp"]) == 2
    assert "warp" in capsys.readouterr().err


def test_fixed_conditions_dict_reads_effects_the_same_way():
    from envs.rl.conditions import make_conditions

    c = make_conditions({"mode": "fixed", "v0_kmh": 40, "condition": "low", "effects": ["pad_friction"]})
    assert c.effects == NOMINAL | {"pad_friction"}


def test_fuzzy_pi_is_the_fuzzy_baseline_and_choices_are_listed_once(capsys):
    argv = ["--v0", "40", "--condition", "low", "--json"]
    a = _json_of(capsys, 0, simulate_main, argv + ["--controller", "fuzzy_pi"])
    b = _json_of(capsys, 0, simulate_main, argv + ["--controller", "fuzzy"])
    assert a["controller"] == "fuzzy" and a == b
    err = _json_of(capsys, 2, simulate_main, argv + ["--controller", "fuzy"])
    assert err.count("'none'") == 1 and "'fuzzy_pi'" in err and len(err.strip().splitlines()) == 1


def test_evaluate_accepts_fuzzy_pi_as_fuzzy(tmp_path):
    from envs.suite.cli import _parser, _prepare

    prep = _prepare(_parser().parse_args(["--controllers", "none,fuzzy_pi", "--out", str(tmp_path)]))
    assert [n for n in prep["controllers"] if prep["roles"][n] == "requested"] == ["none", "fuzzy"]
    with pytest.raises(ValueError, match="fuzzy_pi"):  # the list of choices names the alias once
        _prepare(_parser().parse_args(["--controllers", "fuzzy_p", "--out", str(tmp_path)]))


# --- bad files ----------------------------------------------------------------------------
def test_latin1_csv_and_sidecar_are_refused_naming_the_file(recorded, tmp_path, capsys):
    src = recorded[0]
    bad_csv = _copy_run(src, tmp_path / "latin.csv", csv_bytes=src.read_bytes() + "0,12\u00b0\n".encode("latin-1"))
    with pytest.raises(RecordedRunError, match=r"latin\.csv: not UTF-8 text \(byte 0xb0"):
        read_run(bad_csv)
    side = json.loads(src.with_suffix(".json").read_text())
    side["notes"] = "rail at 12\u00b0C"
    bad_side = _copy_run(src, tmp_path / "side.csv", side_bytes=json.dumps(side, ensure_ascii=False).encode("latin-1"))
    with pytest.raises(RecordedRunError, match=r"side\.json: not UTF-8"):
        read_run(bad_side)
    binary = _copy_run(src, tmp_path / "binary.csv", csv_bytes=bytes(range(256)) * 4)
    with pytest.raises(RecordedRunError, match=r"binary\.csv: not UTF-8"):
        read_run(binary)
    nul = _copy_run(src, tmp_path / "nul.csv", csv_bytes=b"t,v\x00\n0,1\n")
    with pytest.raises(RecordedRunError, match=r"nul\.csv"):
        read_run(nul)
    assert replay_main([str(bad_csv), "--json"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "latin.csv" in err and "codec" not in err


def test_a_bad_file_does_not_abort_a_campaign(recorded, tmp_path, capsys):
    """One Latin-1 file among good runs is refused by name; the others are read (like a NaN file)."""
    from diagnosis.cli import main as diagnose_main

    src = recorded[0]
    camp = tmp_path / "camp"
    _copy_run(src, camp / "a_good.csv")
    _copy_run(src, camp / "b_latin.csv", csv_bytes=src.read_bytes() + "0,1\u00b0\n".encode("latin-1"))
    nan = src.read_text().splitlines()
    nan[5] = ",".join(["nan"] + nan[5].split(",")[1:])
    _copy_run(src, camp / "c_nan.csv", csv_bytes=("\n".join(nan) + "\n").encode())
    good, bad = read_campaign(camp)
    assert [r.path.name for r in good] == ["a_good.csv"]
    assert [Path(f).name for f, _ in bad] == ["b_latin.csv", "c_nan.csv"]
    assert "not UTF-8" in bad[0][1] and "NaN" in bad[1][1]
    # the CLI goes on past both and says why nothing is left to diagnose (one run, two are needed)
    assert diagnose_main(["--runs", str(camp), "--out", str(tmp_path / "out")]) == 2
    cap = capsys.readouterr()
    assert "b_latin.csv" in cap.out and "c_nan.csv" in cap.out
    assert "1 run(s) read" in cap.err and "2 runs" in cap.err
    top = json.loads((tmp_path / "out" / "diagnosis.json").read_text())
    assert len(top["refused"]) == 2  # nothing found is lost


def test_byte_order_mark_is_accepted(recorded, tmp_path):
    src = recorded[0]
    bom = b"\xef\xbb\xbf"
    p = _copy_run(
        src,
        tmp_path / "bom.csv",
        csv_bytes=bom + src.read_bytes(),
        side_bytes=bom + src.with_suffix(".json").read_bytes(),
    )
    a, b = read_run(src), read_run(p)
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.v_axles_ms, b.v_axles_ms)
    assert a.meta == b.meta


def _edit_cell(src: Path, dst: Path, row: int, column: str, value: str) -> Path:
    lines = src.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row].split(",")
    cells[header.index(column)] = value
    lines[row] = ",".join(cells)
    return _copy_run(src, dst, csv_bytes=("\n".join(lines) + "\n").encode())


@pytest.mark.parametrize(
    "column, value, ok",
    [
        ("v", "-40", False),
        ("v3", "-40", False),
        ("v", "-0.3", True),
        ("v", "400", False),
        ("p2", "900", False),
        ("p2", "-50", False),
        ("p2", "-4", True),
        ("p2", "390", True),
    ],
)
def test_physically_impossible_values_are_refused(recorded, tmp_path, column, value, ok, capsys):
    p = _edit_cell(recorded[0], tmp_path / "edit.csv", 30, column, value)
    if ok:
        read_run(p)
        return
    with pytest.raises(
        RecordedRunError,
        match=rf"edit\.csv: row 30 \(line 31\), column '{column}': "
        rf"{value} (km/h|kPa) is physically impossible",
    ):
        read_run(p)
    assert replay_main([str(p), "--json"]) == 2
    assert capsys.readouterr().out == ""


def test_bad_effect_params_and_adhesion_files_name_the_file(recorded, tmp_path, capsys):
    f = tmp_path / "params.yaml"
    f.write_bytes("pad_friction: {k: 1}  # 20\u00b0C\n".encode("latin-1"))
    assert replay_main([str(recorded[0]), "--effects", "pad_friction", "--effect-params", str(f)]) == 2
    assert "params.yaml: not UTF-8" in capsys.readouterr().err
    g = tmp_path / "rail.json"
    g.write_text(json.dumps({"mu_min": 0.08, "mu_maxx": 0.2}))
    assert replay_main([str(recorded[0]), "--adhesion", str(g)]) == 2
    assert "rail.json" in capsys.readouterr().err


# --- actions, options, weights ------------------------------------------------------------
def test_nan_and_fractional_actions_are_refused_by_name():
    from envs.rl.sb3_vec import ContinuousLevels, Sb3VecEnv

    env = ContinuousLevels(gym.make("wsp/Coach-v0", conditions="low"))
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no cast warning on the way
        with pytest.raises(ValueError, match=r"action\[1\] = nan is not a number"):
            env.step(np.array([0.0, np.nan, 0.0, 0.0], dtype=np.float32))
    env = gym.make("wsp/Coach-v0", conditions="low")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action\[2\] = 5.5 is not an integer"):
        env.step(np.array([6.0, 6.0, 5.5, 6.0]))
    venv = Sb3VecEnv(num_envs=2, conditions="low")
    venv.reset()
    with pytest.raises(ValueError, match=r"actions\[1, 0\] = 5.5 is not an integer"):
        venv.step(np.array([[6, 6, 6, 6], [5.5, 6, 6, 6]]))
    with pytest.raises(ValueError, match=r"actions\[0, 3\] = nan"):
        venv.step(np.array([[6, 6, 6, np.nan], [6, 6, 6, 6]]))
    venv.step(np.full((2, 4), 6))  # integers still work
    cvenv = Sb3VecEnv(num_envs=2, conditions="low", continuous=True)
    cvenv.reset()
    with pytest.raises(ValueError, match=r"actions\[0, 0\] = nan"):
        cvenv.step(np.array([[np.nan, 0, 0, 0], [0, 0, 0, 0]], dtype=np.float32))


def test_unknown_reset_options_are_refused():
    from envs.rl.vector_env import CoachVectorEnv

    env = gym.make("wsp/Coach-v0", conditions="low")
    env.reset(seed=0, options={})
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['rnu'\]"):
        env.reset(seed=0, options={"rnu": LOW40})
    with pytest.raises(ValueError, match="needs options\\['run'\\]"):
        env.reset(seed=0, options={"config": None})
    vec = CoachVectorEnv(num_envs=2, conditions="low")
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['reset_masks'\]"):
        vec.reset(seed=0, options={"reset_masks": np.ones(2, bool)})


@pytest.mark.parametrize("weights", [{"slide": -0.1}, {"lock": float("nan")}, {"air": "0.1"}])
def test_negative_or_odd_reward_weights_are_refused(weights):
    with pytest.raises(ValueError, match=f"reward weight {next(iter(weights))}"):
        gym.make("wsp/Coach-v0", reward=weights)


def test_empty_campaign_says_what_it_looked_for(tmp_path, capsys):
    from diagnosis.cli import main as diagnose_main

    (tmp_path / "runs").mkdir()
    assert diagnose_main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "NAME.csv or NAME.parquet" in err and "NAME.json" in err and "empty" in err
    (tmp_path / "runs" / "a.json").write_text("{}")
    assert diagnose_main(["--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]) == 2
    assert "a.json" in capsys.readouterr().err


# --- recorded runs a user can make --------------------------------------------------------
def test_simulate_records_a_run_that_replays_and_validates(tmp_path, capsys):
    run = tmp_path / "new" / "deep" / "msg1_low.csv"
    argv = [
        "--v0",
        "60",
        "--condition",
        "low",
        "--controller",
        "msg1",
        "--effects",
        "pad_friction",
        "--json",
        "--record",
        str(run),
    ]
    out = _json_of(capsys, 0, simulate_main, argv)
    assert run.is_file() and run.with_suffix(".json").is_file() and out["recorded"] == str(run)
    rec = read_run(run)
    np.testing.assert_allclose(np.diff(rec.t), 0.01, atol=1e-6)  # the sensor rate
    assert rec.meta.extra["simulated_effects"] == out["effects"] and rec.meta.extra["controller"] == "msg1"
    assert rec.cmd is not None and (rec.cmd < 3).any()  # MSG1 acted: the cmd columns matter
    words = shlex.split(out["replay_command"])
    assert words[:3] == ["python", "-m", "envs.runs.replay"]
    rep = _json_of(capsys, 0, replay_main, words[3:] + ["--json"])
    assert rep["validated"] is True and rep["distance_error_pct"] < 0.01
    assert rep["distance_real_m"] == pytest.approx(out["stopping_distance_m"], abs=0.05)


def test_record_refuses_a_bad_name_before_simulating(tmp_path, capsys):
    assert simulate_main(["--v0", "40", "--record", str(tmp_path / "run.txt")]) == 2
    assert ".csv or .parquet" in capsys.readouterr().err and not list(tmp_path.iterdir())


def test_write_run_refuses_a_cycle_rate_trace(tmp_path):
    tr = simulate(LOW40)[0]  # trace=False: the ECU's 0.1 s rows only
    with pytest.raises(ValueError, match="trace=True"):
        write_run(tmp_path / "x.csv", tr, LOW40)
    assert not (tmp_path / "x.csv").exists()


def test_replay_takes_the_adhesion_a_fit_used(tmp_path, capsys):
    """A run of unknown condition replays on the given contamination, not on the default 'low'."""
    rail = Contamination(mu_min=0.05, mu_max=0.12, segments=((0.0, 30.0, 0.04), (30.0, 60.0, 0.06)))
    tr = simulate(replace(LOW40, condition=rail), trace=True)[0]
    path = write_run(tmp_path / "unknown.csv", tr, replace(LOW40, condition=rail))
    assert read_run(path).meta.condition is None
    plain = replay(read_run(path))
    assert plain["condition_assumed"] is True and plain["distance_error_pct"] > 1.0
    adh = tmp_path / "unknown.adhesion.json"
    adh.write_text(json.dumps(asdict(rail)))
    out = _json_of(capsys, 0, replay_main, [str(path), "--adhesion", str(adh), "--json"])
    assert out["condition_assumed"] is False and out["adhesion"]["mu_min"] == 0.05
    assert out["validated"] is True and out["distance_error_pct"] < 0.01


def test_diagnosis_replay_commands_carry_the_model_and_adhesion(tmp_path, capsys):
    """``fitted_config.json``'s per-run command reproduces the model and rail it names (a stand-in fit)."""
    from diagnosis.report import _replay_runs

    rail = Contamination(mu_min=0.06, mu_max=0.15)
    spec = replace(LOW40, condition=rail)
    from envs.model.params import ModelConfig

    cfg = ModelConfig(effects=frozenset({"pad_friction"}))
    tr = simulate(spec, cfg, trace=True)[0]
    run = read_run(write_run(tmp_path / "camp" / "r0.csv", tr, spec))

    class Fit:  # what _replay_runs reads of a Diagnosis
        datas = [type("D", (), {"run": run})()]

        @staticmethod
        def fitted_contaminations():
            return [rail]

        @staticmethod
        def fitted_run_params():
            return [None]  # no run-own restoration time: the replay takes fitted_effect_params.json

    rows = _replay_runs(Fit(), tmp_path / "out", ["pad_friction"])
    (tmp_path / "out" / "fitted_effect_params.json").write_text("{}")
    words = shlex.split(rows["r0.csv"]["replay"])
    out = _json_of(capsys, 0, replay_main, words[3:] + ["--json"])
    assert out["effects"] == ["pad_friction"]  # the full set, not the nominal model plus it
    assert out["validated"] is True and out["distance_error_pct"] < 0.01


@pytest.mark.parametrize("old, new", [("envs.simulate", "envs.runs.simulate"), ("envs.replay", "envs.runs.replay")])
def test_command_lines_from_before_the_wings_keep_working(old, new):
    """``python -m envs.simulate`` and ``python -m envs.replay`` are the commands of ``envs.runs``."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    run = [
        subprocess.run([sys.executable, "-m", m, "--help"], capture_output=True, text=True, cwd=root)
        for m in (old, new)
    ]
    assert run[0].returncode == 0 and run[1].returncode == 0, (run[0].stderr, run[1].stderr)
    assert run[0].stdout == run[1].stdout and "usage:" in run[0].stdout
