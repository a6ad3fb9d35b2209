"""The sim-to-real diagnosis on tiny synthetic campaigns generated here (docs/diagnosis.md).

Campaigns of 4 short runs (2 dry at 80-100 km/h with the condition known,
2 wet at 40-50 km/h with the adhesion unknown), two candidates, a light
design: each diagnosis takes a few seconds.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from diagnosis import nuisance
from diagnosis.cli import diagnose_folder
from diagnosis.core import Diagnosis, Options
from diagnosis.engine import Job, Model, RunData, shoot
from diagnosis.evidence import axle_bias, shoot_parts
from diagnosis.nuisance import contamination
from diagnosis.statistics import boot_ratio as _boot_ratio
from diagnosis.statistics import folds as _folds
from diagnosis.synth import generate
from envs.runs.recorded import read_campaign

SMALL = dict(n_runs=4, wet_share=0.5, wet_v0=(40.0, 50.0), dry_v0=(80.0, 100.0))
CANDS = ["pad_friction", "sensor"]


def opts(**kw) -> Options:
    return Options(folds=4, n_boot=400, replicates=1, design_n=(1, 4, 6, 6), **kw)


# The WSP these campaigns are recorded with: MSG1 with fixed constants (those tuned at commit 43ff5b9),
# written to the sidecars, so that retuning the baselines does not change what this test sees.
RECORDED_MSG1 = {
    "c1": 5.07707,
    "q1": 0.0090091,
    "c2": 10.0297,
    "q2": 0.025812,
    "c3": 17.2304,
    "q3": 0.0334178,
    "a1": -3.54167,
    "a2": 0.993529,
    "a3": 1.27712,
    "a4": 2.77609,
    "t_quiet": 3.94079,
    "a_dec": 2.71387,
}


@pytest.fixture(scope="module")
def camps(tmp_path_factory):
    root = tmp_path_factory.mktemp("camps")
    out = {}
    for name in ("null", "pad_friction", "load_transfer", "outside"):
        generate(root / name, name, seed=3, controller_params=RECORDED_MSG1, **SMALL)
        out[name] = root / name
    return out


@pytest.fixture(scope="module")
def null_diag(camps):
    runs, bad = read_campaign(camps["null"])
    assert not bad
    d = Diagnosis(runs, (), CANDS, opts())
    return d, d.run()


@pytest.fixture(scope="module")
def pad_diag(camps):
    runs, _ = read_campaign(camps["pad_friction"])
    d = Diagnosis(runs, (), CANDS, opts())
    return d, d.run()


def test_shooting_restart_reproduces_a_run_of_the_same_model(camps):
    """Restarting from the recorded state keeps a correct model within the measurement noise."""
    runs, _ = read_campaign(camps["null"])
    d = RunData(runs[-1])  # a dry run: known condition, no slide
    pred = shoot([Job(d, Model(frozenset(), {}).config(d.run), contamination(d, (0.3, 0.3)))])[0]
    err = (pred["v"] - d.v[pred["idx"]]) * 3.6
    assert np.sqrt(np.mean(err**2)) < 0.4  # radar noise is 0.2 km/h


def test_null_campaign_validates_and_has_no_significant_gap(null_diag):
    d, res = null_diag
    assert res["verdict"]["status"] == "no_significant_gap", res["verdict"]
    assert res["gap_before"]["distance_error_pct"] < 5.0
    dry = [r for r in res["per_run"] if r["condition"] == "dry"]
    assert all(r["en_closed"]["validated"] for r in dry)
    for k in ("runs", "base_effects", "gap_before", "where", "ranking", "verdict", "gap_after"):
        assert k in res


def test_injected_effect_is_identified_and_heldout_gap_shrinks(pad_diag):
    d, res = pad_diag
    v = res["verdict"]
    assert v["status"] == "identified" and v["effect"] == "pad_friction", v
    assert res["ranking"][0]["effect"] == "pad_friction"
    # the verdict's interval (the single effect's, or the pair's when that closes more) excludes zero; the
    # single fit's own interval on these 4 runs (each held out alone) is marginal once the wet runs'
    # unpredictable slide phases are down-weighted
    assert v["ci90"][0] > 0 and res["ranking"][0]["heldout_gap_closed"] > 0.3
    held = d.fits["pad_friction"].G
    assert held.sum() < d.G_base.sum()
    assert res["gap_after"]["distance_error_pct"] < res["gap_before"]["distance_error_pct"]
    lo, hi = d.cands[0].lo, d.cands[0].hi  # fitted parameters stay inside the physical box
    assert all(lo[k] <= x <= hi[k] for k, x in enumerate(d.fits["pad_friction"].theta_all))


def test_where_ranks_cells_and_conditioning_is_reported(pad_diag):
    _, res = pad_diag
    shares = [c["share"] for c in res["where"]]
    assert shares == sorted(shares, reverse=True) and 0 < sum(shares) <= 1.0 + 1e-9
    assert {"signal", "axle", "speed_band", "phase", "share"} <= set(res["where"][0])
    for r in res["per_run"]:
        c = r["conditioning"]
        assert c["open_loop_spread_pct"] >= 0 and 0 <= c["w_open"] <= 1


def test_bad_file_and_mixed_presets(camps, tmp_path):
    """A broken file is named and left out; a second preset is diagnosed apart (here refused: one run)."""
    camp = tmp_path / "camp"
    shutil.copytree(camps["null"], camp)
    bad = camp / "broken.csv"
    shutil.copy(camp / "run00.csv", bad)
    shutil.copy(camp / "run00.json", camp / "broken.json")
    lines = bad.read_text().splitlines()
    lines[5] = ",".join(["nan"] + lines[5].split(",")[1:])
    bad.write_text("\n".join(lines) + "\n")
    side = json.loads((camp / "run01.json").read_text())
    side["vehicle"] = "emu_trailer"
    for f in ("csv", "json"):
        shutil.copy(camp / f"run01.{f}", camp / f"other.{f}")
    (camp / "other.json").write_text(json.dumps(side))
    # the trailer's cylinders fill to 270 kPa, not the coach's 385: scaled, or the file is physically impossible
    rows = [r.split(",") for r in (camp / "other.csv").read_text().splitlines()]
    pcols = [j for j, h in enumerate(rows[0]) if h.startswith("p")]
    for r in rows[1:]:
        for j in pcols:
            r[j] = f"{float(r[j]) * 270 / 385:.4f}"
    (camp / "other.csv").write_text("\n".join(",".join(r) for r in rows) + "\n")
    out = tmp_path / "out"
    top = diagnose_folder(camp, out, (), ["sensor"], options=opts(), log=lambda m: None)
    assert top["mixed_presets"] is True
    assert any("broken.csv" in r["file"] and "NaN" in r["error"] for r in top["refused"])
    assert "error" in top["presets"]["emu_trailer"]
    coach = top["presets"]["coach"]
    assert coach["runs"] == 4 and coach["verdict"]["status"] in ("no_significant_gap", "unexplained", "identified")
    sub = json.loads((out / "coach" / "diagnosis.json").read_text())
    assert any("broken.csv" in r["file"] for r in sub["refused"])
    assert (out / "coach" / "report.md").exists() and (out / "coach" / "heatmap.png").exists()


def test_fitted_configuration_is_accepted_by_replay(pad_diag, camps, tmp_path, capsys):
    """Each run's replay command in fitted_config.json reproduces the fit's own simulation of that run."""
    import shlex

    from diagnosis.engine import replay_open
    from diagnosis.report import write_all
    from envs.model.rail import condition
    from envs.runs.metrics import stopping_distance
    from envs.runs.replay import main as replay_main

    d, res = pad_diag
    write_all(d, res, tmp_path, [])
    cfg = json.loads((tmp_path / "fitted_config.json").read_text())
    assert "pad_friction" in cfg["effects"]
    model, conts = d.fitted_model(), d.fitted_contaminations()
    assert sorted(model.effects) == cfg["effects"]
    unknown = 0
    for data, cont in zip(d.datas, conts):
        row = cfg["runs"][data.run.path.name]
        words = shlex.split(row["replay"])
        assert words[:3] == ["python", "-m", "envs.runs.replay"] and replay_main(words[3:] + ["--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["effects"] == cfg["effects"] and out["condition_assumed"] is False
        rail = condition(data.run.meta.condition) if cont is None else cont
        unknown += cont is not None
        assert (row["adhesion_file"] is None) == (cont is None)
        own = replay_open([Job(data, model.config(data.run), rail)], trace=True)[0]
        assert out["distance_sim_m"] == pytest.approx(stopping_distance(own.t, own.v_ms, own.x_m), rel=1e-9)
    assert unknown >= 1  # the campaign has runs of unknown adhesion, which the default 'low' would not fit


def _base_bias(folder):
    """The base model's per-axle pattern (modulation phase) and axle-pattern loss of each wet run."""
    runs, _ = read_campaign(folder)
    D = [RunData(r) for r in runs if r.meta.condition is None]
    base = Model(frozenset(), {})
    phi, _ = nuisance.fit(D, base, iters=2)
    preds = shoot([Job(d, base.config(d.run), contamination(d, phi[i])) for i, d in enumerate(D)])
    return [axle_bias(d, p).get("modulation") for d, p in zip(D, preds)], [
        shoot_parts(d, p)["a"] for d, p in zip(D, preds)
    ]


def test_axle_pattern_points_at_load_transfer(camps):
    """Load transfer loads the leading axle of each bogie: the base model's axle residuals alternate.

    The adhesion nuisance acts on the whole vehicle and cannot produce it; the null campaign of the
    same tests has no such pattern.
    """
    bias_lt, loss_lt = _base_bias(camps["load_transfer"])
    bias_0, loss_0 = _base_bias(camps["null"])

    def lead_trail(c):  # trailing minus leading axle of each bogie
        return np.array([c[1] - c[0], c[3] - c[2]])

    for c, se, _share in bias_lt:
        # the base model lets the (truly heavier) leading axle of each bogie slide more, the trailing
        # one less: its leading axles come out slower than recorded, its trailing ones faster
        assert (lead_trail(c) > 0).all(), c
        assert lead_trail(c).mean() > 3 * np.sqrt(np.mean(se**2)), (c, se)
    for c, se, _share in bias_0:
        assert abs(lead_trail(c).mean()) < 3 * np.sqrt(np.mean(se**2)), (c, se)
    assert min(loss_lt) > 3 * max(loss_0), (loss_lt, loss_0)


@pytest.fixture(scope="module")
def lt_diag(camps):
    runs, _ = read_campaign(camps["load_transfer"])
    d = Diagnosis(runs, (), ["load_transfer", "wheel_diameter"], opts())
    return d, d.run()


def test_load_transfer_is_identified_by_the_axle_pattern(lt_diag):
    d, res = lt_diag
    v = res["verdict"]
    assert v["status"] == "identified" and v["effect"] == "load_transfer", v
    g = v["by_evidence"]["a"]
    assert g["significant"] and g["closed"] > 0.5, g
    # worn wheels change each axle's rolling speed too, which load transfer leaves alone: they cannot
    # mimic the pattern of the slides without a rolling gap of their own
    assert res["ranking"][1]["heldout_gap_closed"] < 0.5


def test_outside_vocabulary_leaves_the_pressure_gap_open(camps):
    """A brake demand 10 % low: pad friction can mimic the lower force on the speeds, never the pressures."""
    runs, _ = read_campaign(camps["outside"])
    d = Diagnosis(runs, (), CANDS, opts())
    res = d.run()
    v = res["verdict"]
    assert v["status"] == "unexplained", v
    groups = d.group_closure(d.fits[d.ranked[0]].parts)
    assert groups["p"]["significant"] and "p" in d.open_groups(groups), groups


def test_group_rule_needs_every_significant_group_closed():
    """An explanation must close a group that holds a fifth of the gap or is significant on its own."""
    d = Diagnosis.__new__(Diagnosis)
    d.opt, d.strata = opts(), None
    n = 8
    d.floor = np.full(n, 1.0)
    d.parts_floor = {g: np.full(n, 0.1) for g in ("v", "p", "whole")}
    d.parts_base = {"v": np.full(n, 0.12), "p": np.full(n, 0.4), "whole": np.full(n, 1.4)}
    closed_all = {"v": np.full(n, 0.1), "p": np.full(n, 0.1), "whole": np.full(n, 0.1)}
    left_p = {"v": np.full(n, 0.1), "p": np.full(n, 0.4), "whole": np.full(n, 0.1)}
    g = d.group_closure(left_p)
    assert g["p"]["share"] < d.opt.group_share and g["p"]["significant"]  # 0.3 of the floor, 19 % of the gap
    assert not g["v"]["significant"]
    assert d.open_groups(g) == ["p"]
    assert d.open_groups(d.group_closure(closed_all)) == []


def test_folds_and_bootstrap_are_stratified():
    keys = [(False, "dry", 160.0), (False, "dry", 160.0), (False, "dry", 100.0)] + [(True, "", 80.0)] * 5
    for seed in range(5):
        f = _folds(keys, 4, seed)
        assert f[0] != f[1]  # two runs of the same test are never held out together
        assert sorted(np.bincount(f).tolist()) == [2, 2, 2, 2]
    strata = np.array([0, 0, 0, 1, 1, 1, 1, 1])
    num = np.array([1.0, 1, 1, 0, 0, 0, 0, 0])
    lo_hi = _boot_ratio(num, np.ones(8), 500, 0, strata)[1]
    assert lo_hi[0] == lo_hi[1] == 3 / 8  # the mix of dry and wet runs is kept in every resample
