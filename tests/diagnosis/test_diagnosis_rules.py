"""Rules of the diagnosis that need no kernel, or only a few short runs (docs/diagnosis.md).

- the verdict: a base-model gap whose interval reaches its own floor is ``no_significant_gap``,
  never ``unexplained``, whatever the candidates do short of identifying something.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from diagnosis.candidates import LIBRARY
from diagnosis.core import Diagnosis, Options
from tests.diagnosis.test_diagnosis import RECORDED_MSG1


def _fake(excess_ci, closure, closure_ci, n=8, significant=True):
    """A diagnosis whose numbers are set by hand: one candidate (pad friction) and three groups."""
    d = Diagnosis.__new__(Diagnosis)
    d.opt, d.strata = Options(n_boot=200), None
    d.floor = np.full(n, 1.0)
    d.parts_floor = {g: np.full(n, 0.1) for g in ("v", "w", "whole")}
    d.parts_base = {"v": np.full(n, 0.3), "w": np.full(n, 1.8), "whole": np.full(n, 0.1)}
    closed = {"v": np.full(n, 0.1), "w": np.full(n, 0.1 + 1.7 * (1 - closure)), "whole": np.full(n, 0.1)}
    d.excess, d.excess_ci, d.significant = float(np.mean(excess_ci)), list(excess_ci), significant
    d.ranked = ["pad_friction"]
    d.closure = {"pad_friction": (closure, list(closure_ci))}
    # what the verdict reads of a fit (diagnosis.search.FitResult): its candidates and evidence groups
    d.fits = {"pad_friction": SimpleNamespace(cands=[LIBRARY["pad_friction"]], parts=closed, closure=None)}
    d.pair = None
    d.cells = {("v1", 1, "80-120", "modulation"): 2.0, ("v", None, "80-120", "modulation"): 1.0}
    return d


def test_a_gap_at_its_floor_is_no_significant_gap_not_unexplained():
    """The independent null campaign told its conditions: base gap 1.03 of its floor (CI 0.55-1.55)."""
    v = _fake((0.55, 1.55), closure=0.2, closure_ci=(-0.1, 0.4)).verdict()
    assert v["status"] == "no_significant_gap", v
    assert "reaches the floor" in v["reason"]
    # a partial explanation (a group left open) of a gap at its floor is not a finding either
    d = _fake((0.55, 1.55), closure=0.8, closure_ci=(0.5, 1.0))
    d.parts_base["p"], d.parts_floor["p"] = np.full(8, 0.6), np.full(8, 0.1)
    d.fits["pad_friction"].parts["p"] = np.full(8, 0.6)
    assert d.verdict()["status"] == "no_significant_gap"


def test_a_gap_beyond_its_floor_that_nothing_closes_is_unexplained():
    v = _fake((1.6, 3.0), closure=0.2, closure_ci=(-0.1, 0.4)).verdict()
    assert v["status"] == "unexplained" and "v1 modulation" in v["where"], v


def test_a_candidate_can_still_identify_a_small_gap():
    """A held-out gain that is significant is evidence of a gap even when the base gap's interval is low."""
    v = _fake((0.3, 1.2), closure=0.8, closure_ci=(0.5, 1.0)).verdict()
    assert v["status"] == "identified" and v["effect"] == "pad_friction", v
    assert _fake((0.05, 0.4), 0.1, (-0.2, 0.3), significant=False).verdict()["status"] == "no_significant_gap"


# ------------------------------------------------------------------ nuisance
def test_nuisance_recovers_level_shape_clean_rail_and_restoration(tmp_path):
    """Runs of the nominal model (recovery on) at the suite's speeds, WSP unnamed: the per-run fit of
    ``mu_min`` (level and slope), ``mu_max`` and the restoration factor finds the values simulated."""
    from dataclasses import replace

    from diagnosis import nuisance
    from diagnosis.engine import Model, RunData
    from diagnosis.synth import generate
    from envs.model.effects import NOMINAL
    from envs.model.plant import RunSpec
    from envs.model.rail import Contamination
    from envs.runs.recorded import read_campaign

    rails = [(0.07, 0.07, 0.22, 1.15, 120.0), (0.035, 0.035, 0.16, 0.85, 120.0), (0.12, 0.06, 0.20, 1.0, 160.0)]
    specs = []
    for a, b, mm, _f, v0 in rails:
        cont = Contamination(mu_min=b, mu_max=mm, noise_std=0.05, noise_corr_m=10.0, seed=11)
        if a != b:
            L = 1400.0  # about the stop from 160 km/h on this rail
            cont = replace(
                cont, segments=tuple((L * k / 8, L * (k + 1) / 8, a + (b - a) * (k + 0.5) / 8) for k in range(8))
            )
        specs.append((RunSpec(v0_kmh=v0, condition=cont), None))
    generate(
        tmp_path,
        "null",
        seed=5,
        base_effects=NOMINAL,
        specs=specs,
        name_controller=False,
        t_rest_factors=[r[3] for r in rails],
        controller_params=RECORDED_MSG1,
    )
    runs, _ = read_campaign(tmp_path)
    assert all("controller" not in r.meta.extra for r in runs)
    D = [RunData(r) for r in runs]
    phi, loss = nuisance.fit(D, Model(frozenset(NOMINAL), {}))
    for (a, b, mm, f, _v0), p in zip(rails, phi):
        mean_true, mean_fit = 0.5 * (a + b), 0.5 * (p[0] + p[1])
        assert abs(mean_fit / mean_true - 1) < 0.12, (p, (a, b))
        assert abs(p[2] / mm - 1) < 0.12, (p, mm)
        assert abs(p[3] / f - 1) < 0.2, (p, f)
    assert phi[2][0] > phi[2][1]  # the falling profile is seen as falling


# ------------------------------------------------------- an unnamed WSP, predictability, the floor
def test_unnamed_controller_is_diagnosed_on_the_recorded_cmd_with_its_predictability(tmp_path):
    """A campaign whose sidecars do not name the WSP: the diagnosis has only the recorded cmd (open
    loop, no closed-loop evidence), measures how predictable each run is and still names the effect
    (load transfer, by the per-axle pattern of the axle speeds)."""
    from diagnosis.synth import generate
    from envs.runs.recorded import read_campaign
    from tests.diagnosis.test_diagnosis import SMALL

    generate(tmp_path, "load_transfer", seed=3, controller_params=RECORDED_MSG1, name_controller=False, **SMALL)
    runs, _ = read_campaign(tmp_path)
    d = Diagnosis(
        runs, (), ["load_transfer", "wheel_diameter"], Options(folds=4, n_boot=400, replicates=1, design_n=(1, 4, 6, 6))
    )
    res = d.run()
    assert d.ctrls == [None] * 4 and not d.w_closed.any()
    assert all(r["en_closed"] is None for r in res["per_run"])
    assert res["verdict"]["status"] == "identified" and res["verdict"]["effect"] == "load_transfer", res["verdict"]
    # the model's own spread: a dry run rolls (predictable), a wet run's axle speeds in a slide are not
    wet = max(float(np.max(dd.pred_sd["w"])) for dd in d.datas if dd.run.meta.condition is None)
    dry = max(float(np.max(dd.pred_sd["w"])) for dd in d.datas if dd.run.meta.condition == "dry")
    assert wet > 1.0 and dry < 0.2, (wet, dry)


def test_suite_campaigns_look_like_the_independent_ones(tmp_path):
    """The suite benchmark's campaigns: the suite's tests, the WSP unnamed, only dry rails stated."""
    import json

    import pytest

    from diagnosis.cli import benchmark
    from diagnosis.synth import SUITE_TESTS, generate_suite, suite_scenarios
    from envs.model.effects import NOMINAL

    assert "null" in suite_scenarios() and not set(suite_scenarios()) & NOMINAL
    paths = generate_suite(tmp_path, "null", seed=2, reps=1, suite_tests=("T01", "EN5"))
    sides = [json.loads(p.with_suffix(".json").read_text()) for p in paths]
    assert [s["test"] for s in sides] == ["T01", "EN5"] and [s["condition"] for s in sides] == ["dry", None]
    assert all("controller" not in s and "contamination" not in s for s in sides)
    assert sides[1]["v0_kmh"] == SUITE_TESTS["EN5"][0]
    with pytest.raises(ValueError, match="not a suite scenario"):
        benchmark(tmp_path / "b", scenarios=["lever_hysteresis"], kind="suite")


def test_second_family_of_truths_and_another_wsp(tmp_path):
    """``--bench-forms second``: every effect in another form than the first family; ``--bench-wsp``
    records with another controller, never named; bad names are refused before anything runs."""
    import json

    import pytest

    from diagnosis.cli import benchmark, main
    from diagnosis.synth import SCENARIOS, generate_suite, suite_scenarios
    from envs.runs.recorded import read_run

    first, second = suite_scenarios("first"), suite_scenarios("second")
    assert set(first) == set(second)
    for name, t in second.items():
        assert t.label == first[name].label
        if name != "null":  # another form or value in every withheld effect and the outside one
            assert (t.params, t.vehicle_changes) != (SCENARIOS[name].params, SCENARIOS[name].vehicle_changes), name
    runs = {}
    for wsp in ("msg1", "fuzzy"):
        paths = generate_suite(tmp_path / wsp, second["null"], seed=3, reps=1, suite_tests=("T06",), controller=wsp)
        assert "controller" not in json.loads(paths[0].with_suffix(".json").read_text())
        runs[wsp] = read_run(paths[0])
    assert not np.array_equal(runs["msg1"].cmd, runs["fuzzy"].cmd)  # another WSP recorded the commands
    with pytest.raises(ValueError, match="--bench-wsp 'abs'"):
        benchmark(tmp_path / "b", kind="suite", wsp="abs")
    with pytest.raises(ValueError, match="apply to --bench-kind suite only"):
        benchmark(tmp_path / "b", kind="classic", forms="second")
    assert main(["--benchmark", "--bench-kind", "suite", "--bench-wsp", "abs", "--out", str(tmp_path / "c")]) == 2


def test_wheel_diameters_are_estimated_axle_by_axle(tmp_path):
    """Two axles of a bogie with different wheels: the rolling speed ratios give each axle's diameter
    (within 1 %: creep under braking biases them, which is why they are design points, not the
    answer) and the difference within each bogie, and the candidate has one diameter per axle."""
    from diagnosis.candidates import estimate
    from diagnosis.synth import SCENARIOS_SECOND, generate_suite
    from envs.model.effect_params import effect_params
    from envs.runs.recorded import read_campaign

    truth = SCENARIOS_SECOND["wheel_diameter"]
    true_mm = np.array(truth.params["wheel_diameter"].diameters_mm)
    assert len(set(true_mm)) == 4  # the two axles of each bogie differ
    generate_suite(tmp_path, truth, seed=4, reps=1, suite_tests=("T01", "T06"))
    runs, _ = read_campaign(tmp_path)
    d = Diagnosis(runs, frozenset({"adhesion_recovery", "lever_hysteresis"}), ["wheel_diameter"], Options())
    cand = LIBRARY["wheel_diameter"]
    est = estimate(cand, d.datas)
    assert np.max(np.abs(est / true_mm - 1.0)) < 0.01, (est, true_mm)
    within, true_within = est[[0, 2]] - est[[1, 3]], true_mm[[0, 2]] - true_mm[[1, 3]]
    assert np.all(np.abs(within / true_within - 1.0) < 0.2), (within, true_within)
    params = cand.params(est, 48_000.0)["wheel_diameter"]
    assert params == effect_params("wheel_diameter", {"diameters_mm": tuple(est)})
