"""Campaigns on Ray (docs/ray.md): evaluate.py --ray equals the local run, a dead task is retried, a sweep runs.

A module fixture starts a local Ray cluster of two CPUs (no dashboard) and
shuts it down at the end; the tests that need Ray are skipped, with the
reason, only where the optional extra ``ray`` is not installed.
"""

import json
import re
import shutil
import sys
import textwrap
from pathlib import Path

import pytest

from envs.suite.cli import main as evaluate_main
from envs.suite.cli import resolve_controllers

ROOT = Path(__file__).resolve().parents[1]
try:
    import ray
except ImportError:
    ray = None
needs_ray = pytest.mark.skipif(
    ray is None, reason="the optional extra 'ray' is not installed (pip install -e '.[ray]')"
)
SMALL = ["--tests", "EN6,T01", "--reps", "2", "--seed", "3", "--quiet"]


@pytest.fixture(scope="module")
def cluster():
    """A local Ray cluster of two CPUs for the module."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)  # never a running cluster
    yield ray
    ray.shutdown()


def _before_timing(path: Path) -> str:
    return path.read_text().split('\n "timing"')[0]


def _report(path: Path) -> list[str]:
    """report.md before its figures, without the command, timing and figure lines (what differs between runs)."""
    text = path.read_text().split("\n## Figures")[0]
    return [ln for ln in text.splitlines() if ln and not ln.startswith(("- command:", "- simulated", "!["))]


@needs_ray
def test_ray_evaluation_equals_local(cluster, tmp_path):
    args = SMALL + ["--controllers", "msg1,fuzzy"]
    assert evaluate_main(args + ["--out", str(tmp_path / "local"), "--no-figures"]) == 0
    assert evaluate_main(args + ["--out", str(tmp_path / "ray"), "--ray", "--block-reps", "1"]) == 0
    local, dist = tmp_path / "local", tmp_path / "ray"
    assert _before_timing(dist / "results.json") == _before_timing(local / "results.json")
    assert _report(dist / "report.md") == _report(local / "report.md")
    for f in ("summary_distance.png", "EN6.png", "T01.png"):  # the figures from the workers' traces
        assert (dist / "figures" / f).stat().st_size > 10_000
    t = json.loads((dist / "results.json").read_text())["timing"]["ray"]
    # (msg1, fuzzy, none, oracle) x 2 tests x 2 blocks of one repetition
    assert t["tasks"] == 16 and t["cluster_cpus"] == 2 and len(t["task_s"]) == len(t["task_cpu_s"]) == 16


@needs_ray
def test_ray_policy_files_travel_by_object_store(cluster, tmp_path):
    from envs.suite.distributed import policy_files, run_campaign_ray
    from envs.suite.programme import load_suite
    from envs.suite.report import build_results, strip_timing
    from envs.suite.runner import run_campaign

    pol = tmp_path / "pol"
    shutil.copytree(ROOT / "policies" / "distilled_refaxle_gated", pol)
    files = policy_files(pol)
    assert {"model.zip", "env.json", "gate.json", "vecnormalize.json"} <= set(files.files)
    shutil.rmtree(pol)  # the workers cannot read it from disk
    suite = load_suite("coach")
    dist = run_campaign_ray(suite, *resolve_controllers({"p": files}), tests=["EN6"], reps=2, seed=1, keep_reps=())
    from envs.suite.distributed import build_controller

    local = run_campaign(
        suite, *resolve_controllers({"p": build_controller("p", files)}), tests=["EN6"], reps=2, seed=1, keep_reps=()
    )
    assert strip_timing(build_results(dist)) == strip_timing(build_results(local))
    assert dist.controllers == ["p", "none", "oracle", "msg1"]


DIES_ONCE = '''
import os
from pathlib import Path

from baselines.msg1 import Msg1

MARK = Path({mark!r})


class Policy(Msg1):
    """MSG1, whose worker process dies the first time it starts a run (then leaves a mark)."""

    def reset(self, n, n_axles, seed=None):
        if not MARK.exists():
            MARK.write_text(str(os.getpid()))
            os._exit(1)
        super().reset(n, n_axles, seed)
'''


@needs_ray
def test_ray_task_killed_mid_campaign_is_retried(cluster, tmp_path):
    mark = tmp_path / "died"
    py = tmp_path / "dies_once.py"
    py.write_text(textwrap.dedent(DIES_ONCE.format(mark=str(mark))))
    args = SMALL + ["--controllers", "none", "--policy", f"dies={py}", "--no-figures"]
    assert evaluate_main(args + ["--out", str(tmp_path / "ray"), "--ray"]) == 0  # one worker died, its task ran again
    assert mark.is_file() and mark.read_text().isdigit()
    assert evaluate_main(args + ["--out", str(tmp_path / "local")]) == 0  # the mark is there: no death locally
    assert _before_timing(tmp_path / "ray" / "results.json") == _before_timing(tmp_path / "local" / "results.json")


def test_ray_missing_is_one_clear_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    assert evaluate_main(SMALL + ["--out", str(tmp_path), "--ray"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install -e '.[ray]'" in err[0] and err[0].startswith("evaluate.py: error:")
    assert not (tmp_path / "results.json").exists()


SWEEP = """
name: two
timesteps: 2048
n_envs: 8
eval_every: 1024
final_check: false
eval: {tests: [EN6], reps: 1}
seeds: [0]
grid:
  learning_rate: [3.0e-4, 1.0e-3]
  n_steps: [64]
asha: {grace_period: 1, reduction_factor: 2}
"""


@needs_ray
def test_ray_sweep_of_two_trials(cluster, tmp_path, capsys):
    from agents.gated import load_controller
    from agents.train_cli import main as train_main

    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(SWEEP)
    assert train_main(["--sweep", str(sweep), "--ray", "--out", str(tmp_path / "out")]) == 0
    out = tmp_path / "out" / "two"
    s = json.loads((out / "sweep.json").read_text())
    assert [r["rank"] for r in s["trials"]] == [1, 2]
    assert {r["set"] for r in s["trials"]} == {"learning_rate=0.0003_n_steps=64", "learning_rate=0.001_n_steps=64"}
    figs = [r["best_figure"] for r in s["trials"]]
    assert figs == sorted(figs)  # ranked, lower first
    assert s["trials"][0]["status"] == "done"  # the best one ran to its end; ASHA may stop a worse one at 1,024
    for r in s["trials"]:
        done = r["status"] == "done"
        assert done or (r["status"] == "stopped by ASHA at 1,024" and r["rank"] == 2)
        assert r["evaluations"] == (2 if done else 1) and r["timesteps"] == (2048 if done else 1024)
        run = Path(r["run_dir"])
        assert run.parent == out / r["set"]  # an ordinary run folder (complete when done)
        for f in ("env.json", "config.yaml", "best/model.zip") + (
            ("model.zip", "train.yaml", "vecnormalize.json") if done else ()
        ):
            assert (run / f).is_file(), f
        lines = [json.loads(x) for x in (run / "eval.jsonl").read_text().splitlines()]
        assert [x["timesteps"] for x in lines][: r["evaluations"]] == [1024, 2048][: r["evaluations"]]
        assert min(x["figure"] for x in lines) == pytest.approx(r["best_figure"])
        load_controller(run / "best")  # evaluate.py --policy takes it
    assert "| rank | trial |" in (out / "summary.md").read_text()
    assert "| 1 | `learning_rate=" in capsys.readouterr().out


def test_train_sweep_without_ray_is_one_clear_line(monkeypatch, tmp_path, capsys):
    from agents.train_cli import main as train_main

    monkeypatch.setitem(sys.modules, "ray", None)
    (tmp_path / "s.yaml").write_text(SWEEP)
    assert train_main(["--sweep", str(tmp_path / "s.yaml"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install -e '.[ray]'" in err[0]


@pytest.mark.parametrize(
    "text, why",
    [
        ("seeds: [0]\nlearning_rate: 1.0e-3\n", "unknown keys ['learning_rate']"),
        ("grid: {n_epochs: [5]}\nsets: [{name: a}]\n", "'grid' or 'sets', not both"),
        ("eval: {tests: [T99]}\n", "T99"),
        ("seeds: []\n", "'seeds'"),
    ],
)
def test_sweep_file_is_checked(tmp_path, text, why):
    from agents.sweep import load_sweep

    (tmp_path / "s.yaml").write_text(text)
    with pytest.raises(ValueError, match=re.escape(why)):
        load_sweep(tmp_path / "s.yaml")


def test_sweep_trials_are_sets_times_seeds(tmp_path):
    from agents.sweep import load_sweep

    (tmp_path / "s.yaml").write_text(SWEEP.replace("seeds: [0]", "seeds: [0, 4]"))
    s = load_sweep(tmp_path / "s.yaml")
    assert [t["name"] for t in s["trials"]] == [
        f"learning_rate={lr}_n_steps=64_s{seed}" for lr in ("0.0003", "0.001") for seed in (0, 4)
    ]
    assert s["trials"][3]["hp"]["learning_rate"] == 1.0e-3 and s["trials"][3]["hp"]["n_timesteps"] == 2048
    assert s["eval_tests"] == ["EN6"] and s["eval_reps"] == 1 and s["name"] == "two"


def test_unreachable_cluster_is_one_clear_line():
    import socket

    from envs.suite.distributed import _check_reachable

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for addr in (f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}"):
        with pytest.raises(ValueError, match=f"--ray {re.escape(addr)}: no Ray cluster to connect to"):
            _check_reachable(addr)
    _check_reachable("auto")  # left to Ray


def _bench_kw():
    from diagnosis.core import Options

    return dict(
        n_runs=4,
        scenarios=["pad_friction"],
        seed=3,
        candidates=["pad_friction", "sensor"],
        options=Options(folds=4, n_boot=400, replicates=1, design_n=(1, 4, 6, 6)),
        log=lambda m: None,
    )


def _strip_timing(x):
    """A parsed diagnosis.json without its timings (``timing_s``, ``fit_time_s``)."""
    if isinstance(x, dict):
        return {k: _strip_timing(v) for k, v in x.items() if k not in ("timing_s", "fit_time_s")}
    return [_strip_timing(v) for v in x] if isinstance(x, list) else x


def _diagnosis_text(root: Path) -> str:
    """A benchmark's diagnosis.json, its output root named ROOT, without its timings."""
    t = (root / "diagnoses" / "S00" / "diagnosis.json").read_text()
    return json.dumps(_strip_timing(json.loads(t)), indent=1).replace(str(root), "ROOT")


@needs_ray
def test_ray_diagnosis_benchmark_equals_local(cluster, tmp_path):
    """A one-scenario benchmark through Ray gives the local verdict and files; so does ``--runs DIR --ray``.

    ``diagnose.py --runs DIR --ray`` fits the candidates of that campaign as Ray tasks.

    The worker gets the campaign as bytes and returns the diagnosis as bytes (no shared disk); only the
    timings and the output root differ.
    """
    from diagnosis.cli import benchmark

    local = benchmark(tmp_path / "local", **_bench_kw())
    dist = benchmark(tmp_path / "ray", ray_address="", **_bench_kw())
    assert dist["ray"] is True and local["ray"] is False
    rows = [[{k: v for k, v in r.items() if k != "time_s"} for r in s["per_scenario"]] for s in (local, dist)]
    assert rows[0] == rows[1] and rows[0][0]["predicted"] == "pad_friction"
    assert _diagnosis_text(tmp_path / "local") == _diagnosis_text(tmp_path / "ray")
    files = [
        sorted(str(p.relative_to(r)) for p in (r / "diagnoses").rglob("*"))
        for r in (tmp_path / "local", tmp_path / "ray")
    ]
    assert files[0] == files[1] and "diagnoses/S00/report.md" in files[0]

    # diagnose.py --runs DIR --ray: the same campaign's candidate fits as Ray tasks, the local diagnosis
    from diagnosis.cli import diagnose_folder, ray_fit_map

    kw = _bench_kw()
    campaign, out = tmp_path / "local" / "campaigns" / "S00", tmp_path / "runs_ray" / "diagnoses" / "S00"
    res = diagnose_folder(
        campaign,
        out,
        frozenset(),
        kw["candidates"],
        seed=kw["seed"],
        options=kw["options"],
        log=lambda m: None,
        fit_map=ray_fit_map(""),
    )
    assert res["verdict"]["effect"] == "pad_friction"
    local_out = tmp_path / "local" / "diagnoses" / "S00"
    texts = [
        json.dumps(_strip_timing(json.loads((o / "diagnosis.json").read_text())), indent=1).replace(str(o), "OUT")
        for o in (local_out, out)
    ]
    assert texts[0] == texts[1]


@needs_ray
def test_ray_sweep_equals_local(cluster, tmp_path):
    """evaluate.py --sweep --ray: every cell's results.json equals the local sweep's before its timing."""
    sweep = tmp_path / "s.yaml"
    sweep.write_text("controllers: msg1\neffects: [nominal, pneumatic_lag]\nseeds: [2]\ntests: EN6\nreps: 1\n")
    assert evaluate_main(["--sweep", str(sweep), "--out", str(tmp_path / "local"), "--quiet"]) == 0
    assert evaluate_main(["--sweep", str(sweep), "--out", str(tmp_path / "ray"), "--ray", "--quiet"]) == 0
    for cell in ("nominal_seed2", "pneumatic+lag_seed2"):
        assert _before_timing(tmp_path / "ray" / cell / "results.json") == _before_timing(
            tmp_path / "local" / cell / "results.json"
        )
        assert "ray" in json.loads((tmp_path / "ray" / cell / "results.json").read_text())["timing"]
    assert (
        json.loads((tmp_path / "ray" / "sweep.json").read_text())["rows"]
        == json.loads((tmp_path / "local" / "sweep.json").read_text())["rows"]
    )


def test_a_sweep_submits_every_cell_before_collecting_any(monkeypatch):
    """On Ray a sweep's cells run side by side: all their tasks are submitted at once, the longest first
    over all cells (a stub stands for Ray's remote function: no cluster needed)."""
    from envs.suite import distributed as dist
    from envs.suite.programme import load_suite
    from envs.suite.runner import _expected_s

    suite = load_suite("coach")
    calls = []

    class Remote:
        def __init__(self, cell):
            self.cell = cell

        def remote(self, *args):
            calls.append((self.cell, args[3], args[4]))  # cell, test, repetitions
            return f"ref{len(calls)}"

    cells = []
    for k, tests in enumerate((["EN6", "T07"], ["T01", "EN5"])):
        tasks = dist.plan_tasks(tests, ["msg1"], reps=4, block_reps=2)
        args = [(None, n, None, i, ks, 0, None, (), 0.0) for i, n, ks in tasks]
        cells.append(dist.PendingCampaign(suite, tests, [], 4, 0, None, ["msg1"], {}, tasks, args, Remote(k),
                                          0.0, 0.0, 2))  # fmt: skip
    dist.submit_campaigns(cells)
    assert len(calls) == 8 and all(len(c.refs) == 4 for c in cells)
    lengths = [_expected_s(suite.test(test)) * len(ks) for _, test, ks in calls]
    assert lengths == sorted(lengths, reverse=True)
    assert {c for c, _, _ in calls[:4]} == {0, 1}  # the cells interleave: neither waits for the other
