"""evaluate.py: reproducible results.json, the report, and clear errors on bad arguments."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from envs.suite.cli import main
from envs.suite.report import strip_timing

ROOT = Path(__file__).resolve().parents[3]
SMALL = ["--tests", "EN6,T01", "--reps", "2", "--seed", "3", "--quiet"]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The same small campaign twice, into two folders."""
    outs = []
    for j in range(2):
        out = tmp_path_factory.mktemp(f"eval{j}")
        assert main(SMALL + ["--out", str(out)] + (["--no-figures"] if j else [])) == 0
        outs.append(out)
    return outs


def test_same_seed_same_results_byte_for_byte(two_runs):
    a, b = ((o / "results.json").read_text() for o in two_runs)
    # timing is the last key: everything before it is identical, byte for byte
    assert a.split('\n "timing"')[0] == b.split('\n "timing"')[0]
    ra, rb = json.loads(a), json.loads(b)
    assert strip_timing(ra) == strip_timing(rb) and "timing" in ra
    assert {"wall_s", "env_steps", "simulate_s"} <= set(ra["timing"])


def test_results_layout(two_runs):
    r = json.loads((two_runs[0] / "results.json").read_text())
    assert r["suite"] == "coach" and r["reps"] == 2 and r["tests"] == ["T01", "EN6"]
    assert list(r["controllers"]) == ["none", "msg1", "fuzzy", "oracle"]
    t = r["controllers"]["msg1"]["tests"]["EN6"]
    assert set(t) == {"passed", "pass_fraction", "criteria", "mean", "std", "runs"}
    run = t["runs"][1]
    for k in (
        "seed",
        "stopping_distance_m",
        "braking_time_s",
        "gm_pct",
        "as_pct",
        "lock_above_30_s",
        "vent_slots",
        "air_rel",
        "eta",
        "initial_adhesion",
        "slide_speed_max_kmh",
        "slide_speed_above_30_s",
    ):
        assert k in run
    assert run["seed"] == 1 and len(run["as_pct"]) == 4 and len(run["as_pct"][0]) == 6
    assert r["controllers"]["none"]["tests"]["EN6"]["passed"] is False
    assert r["controllers"]["msg1"]["summary"]["tests_run"] == 2
    d = r["comparison"]["controllers"]["oracle"]["EN6"]["stopping_distance_m"]
    assert d["n"] == 2 and d["ci"][0] <= d["mean"] <= d["ci"][1]


def test_report_and_figures_written(two_runs):
    out = two_runs[0]
    rep = (out / "report.md").read_text()
    assert "## Pass/fail per controller" in rep and "## Side by side" in rep and "figures/EN6.png" in rep
    for f in ("summary_distance.png", "EN6.png", "T01.png"):
        assert (out / "figures" / f).stat().st_size > 10_000
    assert not (two_runs[1] / "figures").exists()


def test_policy_file_is_evaluated_under_its_stem(tmp_path):
    pol = tmp_path / "always_fill.py"
    pol.write_text("from envs.model.ecu import NoWsp\n\n\nclass Policy(NoWsp):\n    name = 'always_fill'\n")
    out = tmp_path / "out"
    assert (
        main(
            [
                "--controllers",
                "",
                "--policy",
                str(pol),
                "--tests",
                "EN6",
                "--reps",
                "1",
                "--quiet",
                "--no-figures",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    r = json.loads((out / "results.json").read_text())
    assert r["controllers"]["always_fill"]["role"] == "requested"
    a = r["controllers"]["always_fill"]["tests"]["EN6"]["runs"][0]
    b = r["controllers"]["none"]["tests"]["EN6"]["runs"][0]
    assert a["stopping_distance_m"] == b["stopping_distance_m"] and a["air_rel"] == 1.0


@pytest.mark.parametrize(
    "args, msg",
    [
        (["--tests", "T06,T99"], "unknown test(s) ['T99']"),
        (["--controllers", "msg1,pid"], "unknown controller(s) ['pid']"),
        (["--suite", "tram"], "unknown suite 'tram'"),
        (["--policy", "/nonexistent/policy.zip"], "no such file"),
        (["--effects", "magic"], "unknown effect 'magic'"),
        (["--reps", "0"], "--reps 0"),
    ],
)
def test_bad_arguments_exit_2_before_any_work(tmp_path, capsys, args, msg):
    out = tmp_path / "out"
    assert main(args + ["--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("evaluate.py: error:") and msg in err
    assert not out.exists()


def test_unusable_policies_exit_2(tmp_path, capsys):
    bad_py = tmp_path / "nopolicy.py"
    bad_py.write_text("x = 1\n")
    broken = tmp_path / "broken.py"
    broken.write_text("def (:\n")
    zipf = tmp_path / "model.zip"
    zipf.write_bytes(b"PK\x05\x06" + b"\x00" * 18)
    # a folder is a run folder: it holds model.zip, but not the env.json beside it
    for p, msg in (
        (bad_py, "subclass named 'Policy'"),
        (broken, "SyntaxError"),
        (tmp_path, "env.json"),
        (zipf, "load_policy"),
        (tmp_path / "x.txt", "no such file"),
    ):
        assert main(["--policy", str(p), "--out", str(tmp_path / "out"), "--quiet"]) == 2
        assert msg in capsys.readouterr().err
    txt = tmp_path / "x.txt"
    txt.write_text("hello")
    assert main(["--policy", str(txt), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "expected a .py file" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_the_script_itself_exits_2_on_a_bad_test():
    p = subprocess.run(
        [sys.executable, "evaluate.py", "--tests", "NOPE"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert p.returncode == 2 and "unknown test(s) ['NOPE']" in p.stderr and p.stdout == ""


SWEEP = """name: small
controllers: msg1
effects: [nominal, "pneumatic_lag"]
seeds: [3, 4]
tests: EN6
reps: 2
"""


def test_sweep_cells_are_the_single_campaigns_and_are_tabulated(tmp_path):
    """Each cell of a sweep equals evaluate.py alone with its arguments; sweep.json: a row per cell and controller."""
    sweep = tmp_path / "s.yaml"
    sweep.write_text(SWEEP)
    assert main(["--sweep", str(sweep), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    alone = tmp_path / "alone"
    assert (
        main(
            [
                "--controllers",
                "msg1",
                "--tests",
                "EN6",
                "--reps",
                "2",
                "--seed",
                "4",
                "--effects",
                "pneumatic_lag",
                "--out",
                str(alone),
                "--no-figures",
                "--quiet",
            ]
        )
        == 0
    )
    cell = tmp_path / "out" / "pneumatic+lag_seed4" / "results.json"
    assert strip_timing(json.loads(cell.read_text())) == strip_timing(json.loads((alone / "results.json").read_text()))
    summary = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert [(c["effects"], c["seed"]) for c in summary["cells"]] == [
        ("nominal", 3),
        ("nominal", 4),
        ("pneumatic_lag", 3),
        ("pneumatic_lag", 4),
    ]
    rows = {(r["effects"], r["seed"], r["controller"]): r for r in summary["rows"]}
    ctrls = ("msg1", "none", "oracle")  # the suite adds its references
    assert set(rows) == {(e, s, c) for e in ("nominal", "pneumatic_lag") for s in (3, 4) for c in ctrls}
    assert rows[("nominal", 3, "msg1")]["ratio"] == 1.0 and rows[("nominal", 3, "none")]["ratio"] > 1.0
    assert "## effects `pneumatic_lag`, campaign seed 4" in (tmp_path / "out" / "sweep.md").read_text()


@pytest.mark.parametrize(
    "text,why",
    [
        ("effects: pneumatic_lag\n", "'effects' must be a list"),
        ("seeds: [0, 0]\n", "listed twice"),
        ("colour: red\n", "unknown key"),
        ("controllers: msg2\n", "unknown controller"),
        ("policies: {p: /nonexistent/policy}\n", "/nonexistent/policy"),
        ("reps: 0\n", "positive integer"),
    ],
)
def test_bad_sweep_file_is_one_line_and_nothing_runs(tmp_path, capsys, text, why):
    sweep = tmp_path / "s.yaml"
    sweep.write_text(text)
    assert main(["--sweep", str(sweep), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0], err
    assert not list((tmp_path / "out").glob("*/results.json"))


def test_sweep_refuses_arguments_the_file_sets(tmp_path, capsys):
    sweep = tmp_path / "s.yaml"
    sweep.write_text(SWEEP)
    assert main(["--sweep", str(sweep), "--seed", "1", "--out", str(tmp_path)]) == 2
    assert "--seed" in capsys.readouterr().err
