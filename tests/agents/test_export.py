"""agents.export and agents.sil: what runs outside Python is what was evaluated inside.

A tiny PPO (history 2) and a tiny SAC (history 3), both normalised, are
trained with train.py's own ``train`` (seconds), and a tiny axle-shared policy
(:class:`agents.axle_shared.AxleSharedPolicy`, history 2, tied normalisation)
distilled from the oracle by ``agents.distill`` (behaviour cloning on four
runs) and put inside an activation gate (``gate.json``), the form the shipped
policy takes.  Each is exported to ONNX, C and an FMU, and checked against the
torch policy loaded by ``agents.gated.load_controller`` (inside its gate
where the folder has one):

- parity on at least 10^4 observations from suite runs (the policy's own
  rows, a no-WSP and an MSG1 row group, turned into the policy's observation
  by the env's ``write_obs``): onnxruntime's and the C code's levels equal the
  torch policy's, their network outputs within 1e-5; the C code's scaling of
  the raw ECU signals equals ``write_obs`` bit for bit;
- the closed loop: torch, ONNX, C (ctypes) and FMU (FMPy) in one suite
  campaign on two tests x three repetitions: the same level in every cycle
  and the same stopping distance, bit for bit;
- artefacts that are corrupt or do not fit are refused with the file named;
- the axle-shared exports hold its structure: one shared MLP (its weights
  once), the split per axle and the pooling over the axles in the graph and
  in a C loop over the axles, equivariant to the axles' order.

The campaign's reference slots (``none``, ``msg1``, ``oracle``) hold cheap
controllers of this file (the oracle's per-cycle search would double the
test's time; no reference figure is compared here).
"""

from __future__ import annotations

import ctypes
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
pytest.importorskip("fmpy")

from agents.export.c_code import CFLAGS, bench_step, build_shared, footprint, write_c  # noqa: E402
from agents.export.cli import c_forward  # noqa: E402
from agents.export.cli import main as export_main  # noqa: E402
from agents.export.fmu import build_fmu  # noqa: E402
from agents.export.layout import raw_entries, raw_of  # noqa: E402
from agents.export.onnx_policy import REQUIRED_META, export_onnx, load_onnx_policy, read_onnx  # noqa: E402
from agents.export.source import compare, load_source  # noqa: E402
from agents.gated import load_controller  # noqa: E402
from agents.policy import EnvObsController, load_policy  # noqa: E402
from agents.sil import CPolicy, FmuPolicy, closed_loop, identical  # noqa: E402
from agents.train import train  # noqa: E402
from baselines.msg1 import Msg1, Msg1Params  # noqa: E402
from envs.model.ecu import Controller, NoWsp  # noqa: E402
from envs.rl.observation import names  # noqa: E402
from envs.suite.cli import main as evaluate_main  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
HP = {
    "ppo": {
        "policy": "MlpPolicy",
        "policy_kwargs": {"net_arch": [32, 32]},
        "n_envs": 8,
        "n_timesteps": 2048,
        "n_steps": 256,
        "batch_size": 512,
        "n_epochs": 4,
        "learning_rate": 3.0e-3,
        "normalize": True,
        "env_kwargs": {"history": 2},
    },
    "sac": {
        "policy": "MlpPolicy",
        "policy_kwargs": {"net_arch": [32, 32]},
        "n_envs": 4,
        "n_timesteps": 512,
        "learning_starts": 128,
        "batch_size": 64,
        "normalize": True,
        "env_kwargs": {"history": 3},
    },
}
# the axle-shared policy: distilled in seconds (behaviour cloning on 4 teacher runs, one epoch), then gated
AXLE_DISTILL = {
    "rounds": 0,
    "runs_per_round": 4,
    "epochs": 1,
    "holdout_runs": 2,
    "policy": "axle_shared",
    "net_arch": (32, 32),
    "history": 2,
}
AXLE_GATE = {"params": {"c_on": 3.15138, "q_on": 0.0105564, "a_on": -2.74333, "t_release": 2.77355}}
KINDS = ("ppo", "sac", "axle_shared")  # "axle_shared": the gated axle-shared policy
TESTS = ("T06", "T07")  # closed loop: two tests, three repetitions each
REPS = 3
N_PARITY = 10_000


def _run_folder(kind: str, d: Path) -> Path:
    """A freshly trained run folder of ``kind``."""
    if kind == "axle_shared":
        from agents.distill import DistillConfig, distill

        run = distill(DistillConfig(**AXLE_DISTILL), seed=3, out=d / "runs", log=lambda *a, **k: None)
        (run / "gate.json").write_text(json.dumps(AXLE_GATE))
        return run
    (d / "hp.yaml").write_text(yaml.safe_dump({"default": {kind: HP[kind]}}))
    # no evaluations or checkpoints during these few steps (and no final check)
    return train(
        "wsp/Coach-v0",
        kind,
        seed=3,
        out=d / "runs",
        hyperparams=d / "hp.yaml",
        eval_every=10**9,
        checkpoint_every=10**9,
        final_check=False,
    )


@pytest.fixture(scope="session")
def exported(tmp_path_factory):
    """Per kind: the run folder, its Source, and the ONNX, C (folder and library) and FMU exports."""
    out = {}
    for algo in KINDS:
        d = tmp_path_factory.mktemp(f"export_{algo}")
        run = _run_folder(algo, d)
        src = load_source(run)
        c_dir = d / "c"
        _, c_file = write_c(src, c_dir)
        out[algo] = {
            "run": run,
            "src": src,
            "onnx": export_onnx(src, d / "policy.onnx"),
            "c_dir": c_dir,
            "c_file": c_file,
            "lib": build_shared([c_file], c_dir / "libwsp_policy.so"),
            "fmu": build_fmu(src, d / "policy.fmu"),
            "dir": d,
        }
    return out


class Recording(Controller):
    """A controller that keeps every EcuObs it is given (copies), delegating the levels to ``inner``."""

    def __init__(self, inner: Controller, name: str):
        self.inner, self.name, self.seen = inner, name, []
        self.privileged = getattr(inner, "privileged", False)

    def reset(self, n, n_axles, seed=None):
        self.inner.reset(n, n_axles, seed)
        self.seen = []

    def reset_some(self, mask):
        self.inner.reset_some(mask)

    def act(self, obs):
        self.seen.append(obs)  # the runner hands each controller fresh copies of its rows
        return self.inner.act(obs)


@pytest.fixture(scope="session")
def loops(exported):
    """Per kind: the closed-loop campaign of torch, ONNX, C and FMU, and the recorded ECU observations.

    ``torch`` is what ``evaluate.py --policy`` runs (inside its gate where there is one); a gated policy's
    campaign also runs the bare network, to show that the gate changes the runs.
    """
    out = {}
    for algo, e in exported.items():
        torch_ctrl = Recording(load_controller(e["run"]), "torch")
        ctrls = {
            "torch": torch_ctrl,
            "onnx": load_onnx_policy(e["onnx"]),
            "c": CPolicy(e["lib"]),
            "fmu": FmuPolicy(e["fmu"]),
            "none": Recording(NoWsp(), "none"),
            "msg1": Recording(Msg1(Msg1Params()), "msg1"),
            "oracle": NoWsp(),
        }
        if e["src"].gated:
            ctrls["network"] = load_policy(e["run"])
        camp = closed_loop(ctrls, TESTS, REPS, seed=0)
        ctrls["fmu"].close()
        out[algo] = {"camp": camp, "recorded": [torch_ctrl.seen, ctrls["none"].seen, ctrls["msg1"].seen]}
    return out


def suite_observations(src, recorded):
    """The policy's observations ``(m, obs_size)`` and the raw ECU signals of every row not yet done."""
    obs, raw, blocks = [], [], []
    for seen in recorded:
        view = EnvObsController(src.record, v_scale=src.v_scale)  # the env's write_obs, fresh history per row
        view.reset(seen[0].n, seen[0].n_axles)
        for ecu in seen:
            o = view.observe(ecu)
            live = ~np.asarray(ecu.done, dtype=bool)
            obs.append(o[live])
            raw.append(raw_of(ecu)[live])
            blocks.append(o[live, : src.block_size])
    return np.concatenate(obs), np.concatenate(raw), np.concatenate(blocks)


@pytest.mark.parametrize("algo", KINDS)
def test_onnx_and_c_give_the_torch_levels_on_suite_observations(exported, loops, algo):
    """The network's levels and outputs (a gated policy's gate is compared along whole runs, below)."""
    e = exported[algo]
    src = e["src"]
    obs, raw, blocks = suite_observations(src, loops[algo]["recorded"])
    assert len(obs) >= N_PARITY
    obs, raw, blocks = obs[:N_PARITY], raw[:N_PARITY], blocks[:N_PARITY]
    ref_levels, ref_out = src.torch_levels(obs), src.torch_net_out(obs)
    assert len(np.unique(ref_levels)) >= 3  # the levels vary over the set: equality has teeth
    blob, _, _ = read_onnx(e["onnx"])
    from agents.export.onnx_policy import session

    if src.gated:  # the network's levels before the gate: output net_levels
        _, y, lv, _ = load_onnx_policy(e["onnx"]).run(obs, raw)
    else:
        lv, y = session(blob).run(None, {"obs": obs})
    c_lv, c_y = c_forward(e["lib"], src, obs)
    for what, (levels, out) in {"onnx": (lv, y), "c": (c_lv, c_y)}.items():
        res = compare(levels, ref_levels, out, ref_out, src.head)
        print(f"{algo} {what}: {res}")
        assert levels.dtype == np.int8 and levels.shape == ref_levels.shape
        assert res["mismatches"] == 0, res
        assert res["max_rel_out"] <= 1e-5 and res["max_abs_out"] <= 1e-5 * max(1.0, np.abs(ref_out).max()), res
    # the C code's scaling of the raw signals is the env's write_obs, bit for bit
    lib = ctypes.CDLL(str(e["lib"]))
    got = np.zeros_like(blocks)
    f64p, f32p = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_float)
    for k in range(len(raw)):
        lib.wsp_policy_ecu_block(raw[k].ctypes.data_as(f64p), got[k].ctypes.data_as(f32p))
    assert np.array_equal(got.view(np.uint32), blocks.view(np.uint32))


@pytest.mark.parametrize("algo", KINDS)
def test_torch_onnx_c_and_fmu_run_the_suite_identically(loops, algo):
    camp = loops[algo]["camp"]
    for other in ("onnx", "c", "fmu"):
        assert identical(camp, "torch", other) == [], other
    if "network" in camp.controllers:  # a gated policy: the gate changes the runs, so the exports hold it
        assert identical(camp, "torch", "network") != []
    ends, levels = set(), set()
    for i in TESTS:
        for k in range(REPS):
            trs = [camp.traces[(n, i, k)] for n in ("torch", "onnx", "c", "fmu")]
            assert trs[0].finished and trs[0].stopping_distance_m > 0
            assert all(np.array_equal(t.level, trs[0].level) for t in trs)
            assert len({t.stopping_distance_m for t in trs}) == 1  # bit for bit
            assert len({camp.runs[n][i][k]["stopping_distance_m"] for n in ("torch", "onnx", "c", "fmu")}) == 1
            ends.add(len(trs[0].level))
            levels |= set(np.unique(trs[0].level).tolist())
    assert len(levels) >= 3 and len(ends) >= 2  # the policy modulates, and rows finish at different cycles


def test_a_policy_that_differs_is_seen(exported, loops):
    """The comparisons can fail: another controller's runs differ, and a policy of other axles is refused."""
    camp = loops["ppo"]["camp"]
    assert identical(camp, "torch", "none") != []
    with pytest.raises(ValueError, match="trained on 4 axles"):
        load_policy(exported["ppo"]["run"]).reset(2, 2)
    c = CPolicy(exported["sac"]["lib"])
    with pytest.raises(ValueError, match="for 4 axles, the vehicle has 2"):
        c.reset(1, 2)


def test_onnx_metadata_names_the_layout_units_cycle_and_source(exported):
    e = exported["ppo"]
    src = e["src"]
    _, meta, model = read_onnx(e["onnx"])
    assert set(REQUIRED_META) <= set(meta)
    layout = json.loads(meta["wsp.obs_layout"])
    assert [x["name"] for x in layout] == names(4, 2)  # the env's own names of its observation
    units = {x["name"]: x["unit"] for x in layout}
    assert units["v_meas[0]"] == "m/s" and units["acc[3]@-1"] == "m/s2" and units["t"] == "s"
    assert units["sigma_kmh[1]"] == "km/h"
    assert float(meta["wsp.ecu_cycle_s"]) == 0.1 and float(meta["wsp.v_scale_mps"]) == src.v_scale
    rec = json.loads((e["run"] / "env.json").read_text())
    assert meta["wsp.env_id"] == "wsp/Coach-v0" and meta["wsp.source_commit"] == rec["commit"] != "unknown"
    assert meta["wsp.source_run"] == e["run"].name and meta["wsp.history"] == "2"
    import hashlib

    assert meta["wsp.source_model_sha256"] == hashlib.sha256((e["run"] / "model.zip").read_bytes()).hexdigest()
    assert meta["wsp.project_version"] not in ("", "unknown")
    assert [i.name for i in model.graph.input] == ["obs"] and [o.name for o in model.graph.output] == [
        "levels",
        "logits",
    ]


def test_evaluate_runs_an_onnx_policy_as_the_native_one(exported, tmp_path):
    e = exported["sac"]
    out = tmp_path / "out"
    args = [
        "--controllers",
        "",
        "--policy",
        f"native={e['run']}",
        "--policy",
        f"exported={e['onnx']}",
        "--tests",
        "EN6",
        "--reps",
        "2",
        "--quiet",
        "--no-figures",
        "--out",
        str(out),
    ]
    assert evaluate_main(args) == 0
    r = json.loads((out / "results.json").read_text())
    a, b = (r["controllers"][n]["tests"]["EN6"]["runs"] for n in ("native", "exported"))
    assert [x["stopping_distance_m"] for x in a] == [x["stopping_distance_m"] for x in b]
    assert a[0]["stopping_distance_m"] != a[1]["stopping_distance_m"]  # two different repetitions


@pytest.mark.parametrize("algo", KINDS)
def test_c_source_compiles_strictly_with_no_heap_and_no_library_but_tanhf(exported, tmp_path, algo):
    e = exported[algo]
    src = e["src"]
    text = e["c_file"].read_text()
    assert "static const float wsp_w0[" in text and "malloc" not in text and "static const double wsp_mean[" in text
    obj = tmp_path / f"{algo}.o"
    p = subprocess.run(
        ["gcc", *CFLAGS, "-pedantic", "-c", str(e["c_file"]), "-o", str(obj)], capture_output=True, text=True
    )
    assert p.returncode == 0, p.stderr
    undef = subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True).stdout.split()
    # tanhf from libm; gcc may turn the history's copy loops into memmove/memcpy, which every C toolchain
    # provides (freestanding included)
    assert set(undef) - {"U"} <= {"tanhf", "memmove", "memcpy", "memset"}, undef
    fp = footprint(src, e["c_file"])
    if algo == "axle_shared":  # one MLP of 27 H inputs and 7 outputs, its weights once, run once per axle
        sizes = [27 * src.history, 32, 32, 7]
        assert "static void wsp_axle_net(" in text and "static void wsp_pool(" in text
        assert f"static const float wsp_w0[{sizes[0] * 32}]" in text and "wsp_w3" not in text
    else:
        sizes = [src.obs_size, 32, 32, src.out_size]
    one = sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))
    assert fp["macs_per_cycle"] == one * (src.n_axles if algo == "axle_shared" else 1)
    assert fp["weight_bytes"] == 4 * (one + sum(sizes[1:]))
    assert fp["network"] == src.network and (fp["pool_ops_per_cycle"] > 0) == (algo == "axle_shared")
    assert 0 < fp["stack_bytes_step"] < 4096
    us = bench_step(e["c_dir"], reps=2000)
    print(f"{algo}: {fp}, {us:.2f} us per step")
    assert 0 < us < 10_000  # [us] on this machine; the cycle is 100 ms


def _permute_axles(obs: np.ndarray, perm, n: int, history: int) -> np.ndarray:
    """Observations with the axles reordered (axle ``i`` of the result is axle ``perm[i]``), by the env's names."""
    import re

    nm = names(n, history)
    pos = {x: k for k, x in enumerate(nm)}
    idx = []
    for x in nm:
        m = re.fullmatch(r"(\w+)\[(\d+)\](.*)", x)
        idx.append(pos[f"{m[1]}[{perm[int(m[2])]}]{m[3]}"] if m else pos[x])
    return np.ascontiguousarray(obs[:, idx])


def test_axle_shared_exports_hold_one_shared_mlp_the_split_and_the_pooling(exported, loops):
    from onnx import TensorProto, numpy_helper

    from agents.export.onnx_policy import GATE_STATE

    e = exported["axle_shared"]
    src = e["src"]
    assert src.network == "axle_shared" and src.gated
    _, meta, model = read_onnx(e["onnx"])
    # the conventions of the MLP export: the same inputs, outputs and metadata
    assert set(REQUIRED_META) <= set(meta) and meta["wsp.algo"] == "ppo" and meta["wsp.obs_size"] == "54"
    assert [i.name for i in model.graph.input] == ["obs", "raw", *GATE_STATE]
    assert [o.name for o in model.graph.output] == ["levels", "net_levels", "logits", *(f"{s}_out" for s in GATE_STATE)]
    # the network in the graph: the split per axle, the pooling over the axle dimension, the MLP once
    ops = [nd.op_type for nd in model.graph.node]
    assert {"Gather", "ReduceMean", "ReduceMax", "ReduceMin", "Tanh", "ArgMax"} <= set(ops)
    assert ops.count("MatMul") == len(src.layers) == 3 and ops.count("Tanh") == 2
    f32 = [numpy_helper.to_array(t) for t in model.graph.initializer if t.data_type == TensorProto.FLOAT]
    assert sum(a.size for a in f32) == sum(x.weight.size + x.bias.size for x in src.layers)  # once, not per axle
    net = json.loads(meta["wsp.network"])
    assert net["kind"] == "axle_shared" and [x["in"] for x in net["layers"]] == [54, 32, 32]
    assert len(net["axle_input"]) == 54 and net["axle_input"][:2] == ["v_meas[i]", "acc[i]"]
    assert net["axle_input"][12] == "mean_axles(v_meas)" and net["axle_input"][-1] == "t@-1"
    # equivariance: permuting the axles permutes the logits (torch, ONNX and C alike), on suite observations
    obs, raw, _ = suite_observations(src, loops["axle_shared"]["recorded"])
    obs, raw = obs[:2000], raw[:2000]
    perm = [2, 0, 3, 1]
    po = _permute_axles(obs, perm, 4, src.history)
    assert not np.array_equal(po, obs)
    pol = load_onnx_policy(e["onnx"])
    nets = {
        "torch": src.torch_net_out,
        "onnx": lambda o: pol.run(o, raw)[1],
        "c": lambda o: c_forward(e["lib"], src, o)[1],
    }
    for what, f in nets.items():
        y, yp = f(obs).reshape(-1, 4, 7), f(po).reshape(-1, 4, 7)
        assert np.max(np.abs(yp - y[:, perm])) <= 1e-5, what  # the mean's sum runs in another order: rounding


def test_an_axle_shared_network_the_export_does_not_read_is_refused(exported, monkeypatch):
    """A changed AxleSharedPolicy (here: the maximum pooled where the minimum was) is refused, not exported wrong."""
    import torch

    from agents.axle_shared import AxleSharedExtractor, split

    def max_twice(self, x):
        per, veh = split(x, self.n, self.H)
        pooled = torch.cat([per.mean(1), per.max(1).values, per.max(1).values], dim=-1)
        inp = torch.cat([per, pooled[:, None, :].expand(-1, self.n, -1), veh[:, None, :].expand(-1, self.n, -1)], -1)
        return self.policy_net(inp).reshape(x.shape[0], 7 * self.n)

    run = exported["axle_shared"]["run"]
    monkeypatch.setattr(AxleSharedExtractor, "forward_actor", max_twice)
    with pytest.raises(ValueError) as err:
        load_source(run)
    assert str(err.value).startswith(str(run / "model.zip")) and "not the network the export reads" in str(err.value)


def test_export_writes_and_checks_the_gated_axle_shared_policy_in_each_format(exported, tmp_path):
    """What ``python -m agents.export`` runs: every format written, checked against torch and along the gate."""
    from fmpy import read_model_description

    from agents.export.cli import export

    e = exported["axle_shared"]
    for fmt, out in (("onnx", tmp_path / "p.onnx"), ("c", tmp_path / "c"), ("fmu", tmp_path / "p.fmu")):
        lines = export(e["src"], fmt, out, bench=False)  # raises when a level or an output differs
        assert lines[0].startswith("network: axle-shared, one MLP 54 -> 32 -> 32 -> 7 (tanh) applied to each of the 4")
        assert any("gate vs the Python gated policy" in x for x in lines)
        if fmt == "c":
            assert any("(4 passes of the shared MLP)" in x for x in lines)
    # deterministic: the same policy gives the same artefact
    assert (tmp_path / "p.onnx").read_bytes() == e["onnx"].read_bytes()
    assert (tmp_path / "c" / "wsp_policy.c").read_text() == e["c_file"].read_text()
    assert "axle-shared network" in read_model_description(str(tmp_path / "p.fmu")).description


def test_c_step_keeps_the_history_and_refuses_non_finite_input(exported):
    e = exported["sac"]  # history 3
    src = e["src"]
    lib = ctypes.CDLL(str(e["lib"]))
    f32p, i8p = ctypes.POINTER(ctypes.c_float), ctypes.POINTER(ctypes.c_int8)
    rng = np.random.default_rng(1)
    blocks = rng.uniform(-0.5, 0.5, size=(5, src.block_size)).astype(np.float32)
    lib.wsp_policy_reset()
    lv = np.zeros(4, np.int8)
    hist = np.zeros((3, src.block_size), np.float32)
    for k, b in enumerate(blocks):
        assert lib.wsp_policy_step(b.ctypes.data_as(f32p), lv.ctypes.data_as(i8p)) == 0
        hist = np.stack([b] * 3) if k == 0 else np.concatenate([b[None], hist[:-1]])
        full = np.ascontiguousarray(hist.ravel())
        ref, _ = c_forward(e["lib"], src, full[None])
        assert np.array_equal(lv, ref[0]) and np.array_equal(ref, src.torch_levels(full[None]).astype(np.int8))
    bad = blocks[0].copy()
    bad[3] = np.nan
    assert lib.wsp_policy_step(bad.ctypes.data_as(f32p), lv.ctypes.data_as(i8p)) == 1
    assert lv.tolist() == [3, 3, 3, 3]


def test_fmu_validates_simulates_and_refuses_another_step(exported):
    from fmpy import read_model_description, simulate_fmu
    from fmpy.validation import validate_fmu

    e = exported["ppo"]
    assert validate_fmu(str(e["fmu"])) == []
    md = read_model_description(str(e["fmu"]))
    ins = [v.name for v in md.modelVariables if v.causality == "input"]
    outs = [v.name for v in md.modelVariables if v.causality == "output"]
    assert ins == [x["name"] for x in raw_entries(4)] and outs == [f"level_cmd[{i}]" for i in range(4)]
    assert md.defaultExperiment.stepSize == "0.1" and md.coSimulation.modelIdentifier == "wsp_policy"
    with zipfile.ZipFile(e["fmu"]) as z:
        assert "binaries/linux64/wsp_policy.so" in z.namelist() and "sources/wsp_policy.c" in z.namelist()
    res = simulate_fmu(str(e["fmu"]), stop_time=0.5, output=outs)
    assert len(res) == 6 and all(-3 <= int(res[n][-1]) <= 3 for n in outs)
    fmu = FmuPolicy(e["fmu"])
    slave = fmu._new(0)
    slave.setReal(fmu.vr_in, [10.0] * 4 + [0.0] * 12 + [10.0, 1.0, 0.0])
    slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.1)
    assert all(-3 <= x <= 3 for x in slave.getInteger(fmu.vr_out))
    with pytest.raises(Exception, match="fmi2DoStep"):  # FMPy raises on the fmi2Error of a step other than 0.1 s
        slave.doStep(currentCommunicationPoint=0.1, communicationStepSize=0.05)
    slave.freeInstance()


def _edit_onnx(src_path: Path, dst: Path, edit) -> Path:
    m = onnx.load(str(src_path))
    edit(m)
    dst.write_bytes(m.SerializeToString())
    return dst


def _drop_meta(key):
    def f(m):
        keep = [(p.key, p.value) for p in m.metadata_props if p.key != key]
        del m.metadata_props[:]
        for k, v in keep:
            m.metadata_props.add(key=k, value=v)

    return f


def _set_meta(key, value):
    def f(m):
        for p in m.metadata_props:
            if p.key == key:
                p.value = value

    return f


def _input_size(n):
    def f(m):
        m.graph.input[0].type.tensor_type.shape.dim[1].dim_value = n

    return f


def _custom_domain(m):
    m.graph.node[0].domain = "com.example.evil"
    m.opset_import.add(domain="com.example.evil", version=1)


BAD_ONNX = [
    ("missing metadata", _drop_meta("wsp.source_commit"), ["metadata ['wsp.source_commit'] missing"]),
    ("wrong input size", _input_size(27), ["input 'obs' of shape", "expected (batch, 54)"]),
    ("another axle count", _set_meta("wsp.n_axles", "2"), ["'wsp.obs_size' = 54", "2 axles"]),
    ("another vehicle", _set_meta("wsp.v_scale_mps", "40.0"), ["'wsp.v_scale_mps' = 40.0", "another vehicle"]),
    ("custom operator", _custom_domain, ["outside the standard ONNX domain"]),
]


@pytest.mark.parametrize("what, edit, msgs", BAD_ONNX, ids=[b[0] for b in BAD_ONNX])
def test_unfit_onnx_files_are_refused_naming_the_file(exported, tmp_path, what, edit, msgs):
    bad = _edit_onnx(exported["ppo"]["onnx"], tmp_path / "bad.onnx", edit)
    with pytest.raises(ValueError) as e:
        load_onnx_policy(bad)
    assert str(e.value).startswith(str(bad))
    for m in msgs:
        assert m in str(e.value)


def test_a_corrupt_onnx_and_a_vehicle_of_other_axles_are_refused_by_evaluate(exported, tmp_path, capsys):
    bad = tmp_path / "broken.onnx"
    bad.write_bytes(exported["ppo"]["onnx"].read_bytes()[:500])
    assert evaluate_main(["--policy", str(bad), "--quiet", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("evaluate.py: error:") and str(bad) in err and "not a valid ONNX model" in err
    assert len(err.strip().splitlines()) == 1
    ctrl = load_onnx_policy(exported["ppo"]["onnx"])
    with pytest.raises(ValueError, match="trained on 4 axles"):
        ctrl.reset(1, 2)


def test_export_cli_writes_and_checks_each_format(exported, tmp_path, capsys):
    run = exported["ppo"]["run"]
    assert export_main([str(run), "--format", "onnx", "--out", str(tmp_path / "p.onnx")]) == 0
    assert export_main([str(run / "model.zip"), "--format", "c", "--out", str(tmp_path / "c"), "--no-bench"]) == 0
    assert export_main([str(run), "--format", "fmu", "--out", str(tmp_path / "p.fmu")]) == 0
    text = capsys.readouterr().out
    assert "onnxruntime vs torch on 4096 observations" in text and "multiply-accumulates" in text
    assert "FMPy's validation passed" in text and (tmp_path / "c" / "libwsp_policy.so").is_file()
    # the same policy gives the same artefact: the export is deterministic
    assert (tmp_path / "p.onnx").read_bytes() == exported["ppo"]["onnx"].read_bytes()
    assert (tmp_path / "c" / "wsp_policy.c").read_text() == exported["ppo"]["c_file"].read_text()
    assert export_main([str(tmp_path / "nowhere"), "--format", "onnx", "--out", str(tmp_path / "x.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("agents.export: error:") and "nowhere" in err and len(err.strip().splitlines()) == 1
    p = subprocess.run([sys.executable, "-m", "agents.export", "--help"], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0 and "--format" in p.stdout


SHIPPED = (
    sorted(p for p in (ROOT / "policies").glob("*") if (p / "model.zip").is_file())
    if (ROOT / "policies").is_dir()
    else []
)


@pytest.mark.skipif(not SHIPPED, reason="no shipped policy under policies/ yet")
@pytest.mark.parametrize("folder", SHIPPED, ids=[p.name for p in SHIPPED])
def test_the_shipped_policy_exports_and_matches(folder, tmp_path):
    src = load_source(folder)
    from agents.export.cli import export

    for fmt, out in (("onnx", tmp_path / "p.onnx"), ("c", tmp_path / "c"), ("fmu", tmp_path / "p.fmu")):
        lines = export(src, fmt, out, bench=False)  # raises when a level or an output differs
        # a folder with gate.json exports whole: the artefact is also checked along the gate's trajectories
        # (tests/agents/test_export_gate.py checks the gated exports in the suite's closed loop)
        assert any("gate vs the Python gated policy" in x for x in lines) == (folder / "gate.json").is_file()


def test_sil_command_reports_identical_runs_and_fails_on_another_policy(exported, capsys):
    from agents.sil import main as sil_main

    e, other = exported["ppo"], exported["sac"]
    args = [str(e["run"]), "--onnx", str(e["onnx"]), "--c", str(e["lib"]), "--tests", "EN6", "--reps", "1"]
    assert sil_main(args) == 0
    out = capsys.readouterr().out
    assert "onnx: identical to torch" in out and "c: identical to torch" in out
    assert sil_main([str(e["run"]), "--c", str(other["lib"]), "--tests", "EN6", "--reps", "1"]) == 1
    assert "levels differ from cycle" in capsys.readouterr().out
