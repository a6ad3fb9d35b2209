"""The shipped policy exports whole: the network inside its activation gate, in ONNX, C and the FMU.

``policies/distilled_refaxle_gated`` is a network plus ``gate.json``
(:class:`agents.gated.GatedPolicy`).  Its exports carry the gate
(:mod:`agents.export.gate`), and since the gate has state, the levels are
compared along trajectories, cycle by cycle:

- parity: the suite runs of the gated policy, of no WSP and of MSG1 on two
  tests (observations the gate activates, holds and releases on), replayed
  through the Python gated controller, onnxruntime (the gate state carried
  between calls), the C library (per-vehicle state, and the internal static
  state) and the FMU: the same level in every cycle, and the ONNX gate state
  equal to the Python gate's;
- the closed loop: Python, ONNX, C and FMU in one suite campaign on EN6 and
  SOAP, two repetitions each: the same levels, the same stopping distances bit
  for bit, and those of the policy's committed report;
- ``evaluate.py --policy x.onnx`` and ``python -m agents.sil`` run the gated
  exports as the gated policy;
- a ``gate.json`` that is corrupt or does not fit, and an ONNX file whose gate
  does not match its metadata, are refused with one message naming the file;
- the export's own gate check fails on a C gate that is off by one comparison.
"""

from __future__ import annotations

import ctypes
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")
pytest.importorskip("fmpy")

from agents.export.c_code import CFLAGS, bench_step, build_shared, footprint, write_c  # noqa: E402
from agents.export.cli import main as export_main  # noqa: E402
from agents.export.fmu import build_fmu  # noqa: E402
from agents.export.gate import check_gated, gate_check_reference, gate_trajectories, reference_levels, run_levels  # noqa: E402
from agents.export.layout import raw_entries, raw_of  # noqa: E402
from agents.export.onnx_policy import GATE_STATE, export_onnx, load_onnx_policy  # noqa: E402
from agents.export.source import load_source  # noqa: E402
from agents.gated import GatedPolicy, load_controller  # noqa: E402
from agents.policy import load_policy  # noqa: E402
from agents.sil import CPolicy, FmuPolicy, closed_loop, identical  # noqa: E402
from baselines.msg1 import Msg1, Msg1Params  # noqa: E402
from envs.model.ecu import NoWsp  # noqa: E402
from tests.agents.test_export import Recording  # noqa: E402  (one copy of the recording controller)

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "policies" / "distilled_refaxle_gated"
TESTS = ("EN6", "SOAP")  # low adhesion, short; a soap patch: the gate activates and, after the patch, releases
REPS = 2
EXPORTS = ("onnx", "c", "fmu")
F64P, I8P = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int8)

pytestmark = pytest.mark.skipif(not (SHIPPED / "gate.json").is_file(), reason="no shipped gated policy")


@pytest.fixture(scope="module")
def gated(tmp_path_factory):
    """The shipped policy's Source and its ONNX, C (folder, library) and FMU exports."""
    d = tmp_path_factory.mktemp("gated")
    src = load_source(SHIPPED)
    _, c_file = write_c(src, d / "c")
    return {
        "src": src,
        "onnx": export_onnx(src, d / "policy.onnx"),
        "c_dir": d / "c",
        "c_file": c_file,
        "lib": build_shared([c_file], d / "c" / "libwsp_policy.so"),
        "fmu": build_fmu(src, d / "policy.fmu"),
        "dir": d,
    }


@pytest.fixture(scope="module")
def loop(gated):
    """The closed-loop campaign of the Python gated policy, its three exports, the bare network and references."""
    py = Recording(load_controller(SHIPPED), "python")
    fmu = FmuPolicy(gated["fmu"])
    ctrls = {
        "python": py,
        "onnx": load_onnx_policy(gated["onnx"]),
        "c": CPolicy(gated["lib"]),
        "fmu": fmu,
        "network": load_policy(SHIPPED),
        "none": Recording(NoWsp(), "none"),
        "msg1": Recording(Msg1(Msg1Params()), "msg1"),
        "oracle": NoWsp(),
    }  # a cheap stand-in reference
    try:
        camp = closed_loop(ctrls, TESTS, REPS, seed=0)
    finally:
        fmu.close()
    return {"camp": camp, "recorded": {"python": py.seen, "none": ctrls["none"].seen, "msg1": ctrls["msg1"].seen}}


def test_python_onnx_c_and_fmu_run_the_suite_identically_inside_the_gate(loop):
    camp = loop["camp"]
    for other in EXPORTS:
        assert identical(camp, "python", other) == [], other
    assert identical(camp, "python", "network") != []  # the gate changes the runs: the exports hold it
    report = json.loads((SHIPPED / "suite.json").read_text())["tests"]
    for i in TESTS:
        for k in range(REPS):
            trs = [camp.traces[(n, i, k)] for n in ("python", *EXPORTS)]
            assert trs[0].finished and trs[0].stopping_distance_m > 0
            assert len({t.stopping_distance_m for t in trs}) == 1  # bit for bit
            assert all(np.array_equal(t.level, trs[0].level) for t in trs)
            # and the distances of the policy's committed report (seed 0, rounded to the millimetre there)
            assert round(trs[0].stopping_distance_m, 3) == report[i]["stopping_distance_m"][k]


def _replay_python(src, seen):
    """Levels and gate masks of a fresh Python gated controller fed the recorded ECU observations ``seen``."""
    ctrl = src.controller()
    assert isinstance(ctrl, GatedPolicy)
    ctrl.reset(seen[0].n, seen[0].n_axles)
    lv, act = [], []
    for obs in seen:
        lv.append(np.asarray(ctrl.act(obs), dtype=np.int64))
        act.append(ctrl.gate.active.copy())
    return np.stack(lv), np.stack(act)


def test_gated_levels_equal_along_suite_trajectories_in_every_format(gated, loop):
    """Open loop on the recorded suite observations: every format gives the Python gated levels, cycle by cycle."""
    src = gated["src"]
    onnx_pol, c_pol, fmu_pol = load_onnx_policy(gated["onnx"]), CPolicy(gated["lib"]), FmuPolicy(gated["fmu"])
    lib = ctypes.CDLL(str(gated["lib"]))
    network = load_policy(SHIPPED)
    totals = {"decisions": 0, "activations": 0, "releases": 0, "held": 0}
    try:
        for who, seen in loop["recorded"].items():
            ref, active = _replay_python(src, seen)
            net = run_levels(network, seen, 4)
            # ONNX, its gate state carried from call to call, compared with the Python gate's after every cycle
            onnx_pol.reset(seen[0].n, 4)
            for c, obs in enumerate(seen):
                assert np.array_equal(onnx_pol.act(obs), ref[c]), (who, c)
                assert np.array_equal(onnx_pol.gate_state["gate_active"], active[c]), (who, c)
            for name, ctrl in (("c", c_pol), ("fmu", fmu_pol)):
                assert np.array_equal(run_levels(ctrl, seen, 4), ref), (who, name)
            # the C library's internal static state (wsp_policy_step_raw), one vehicle at a time
            lv = np.zeros(4, np.int8)
            raws = [raw_of(obs) for obs in seen]
            for k in range(seen[0].n):
                lib.wsp_policy_reset()
                for c, rows in enumerate(raws):
                    raw = np.ascontiguousarray(rows[k])
                    assert lib.wsp_policy_step_raw(raw.ctypes.data_as(F64P), lv.ctypes.data_as(I8P)) == 0
                    assert np.array_equal(lv, ref[c, k]), (who, k, c)
            totals["decisions"] += ref.size
            totals["activations"] += int((active[1:] & ~active[:-1]).sum() + active[0].sum())
            totals["releases"] += int((~active[1:] & active[:-1]).sum())
            totals["held"] += int((~active & (net != 3)).sum())
    finally:
        fmu_pol.close()
    print(f"gated parity along suite trajectories: {totals}")
    # the gate does work on these runs: axles turn active and passive, and it holds network levels at +3
    assert totals["activations"] > 10 and totals["releases"] > 5 and totals["held"] > 100


def test_the_c_gate_keeps_its_state_resets_it_and_refuses_non_finite_signals(gated, loop):
    src = gated["src"]
    lib = ctypes.CDLL(str(gated["lib"]))
    seen = loop["recorded"]["python"]
    ref, _ = _replay_python(src, seen)
    k = 0
    raws = [np.ascontiguousarray(raw_of(obs)[k]) for obs in seen]
    lv = np.zeros(4, np.int8)

    def run(skip_bad_at=None):
        out = []
        for c, raw in enumerate(raws):
            if c == skip_bad_at:  # a cycle of a non-finite signal: +3, state untouched
                bad = raw.copy()
                bad[4 * 4 + 2] = np.nan  # t
                assert lib.wsp_policy_step_raw(bad.ctypes.data_as(F64P), lv.ctypes.data_as(I8P)) == 1
                assert lv.tolist() == [3, 3, 3, 3]
            assert lib.wsp_policy_step_raw(raw.ctypes.data_as(F64P), lv.ctypes.data_as(I8P)) == 0
            out.append(lv.copy())
        return np.stack(out)

    lib.wsp_policy_reset()
    first = run()
    assert np.array_equal(first, ref[:, k])
    lib.wsp_policy_reset()  # the same run again from a reset: the same levels
    assert np.array_equal(run(), first)
    lib.wsp_policy_reset()
    assert np.array_equal(run(skip_bad_at=len(raws) // 2), first)
    # the float32 block path (wsp_policy_step) decodes the gate's inputs from the block; on these runs it agrees
    blocks = np.zeros((len(raws), src.block_size), np.float32)
    f32p = ctypes.POINTER(ctypes.c_float)
    lib.wsp_policy_reset()
    for c, raw in enumerate(raws):
        lib.wsp_policy_ecu_block(raw.ctypes.data_as(F64P), blocks[c].ctypes.data_as(f32p))
        assert lib.wsp_policy_step(blocks[c].ctypes.data_as(f32p), lv.ctypes.data_as(I8P)) == 0
        assert np.array_equal(lv, first[c]), c


def test_gated_c_compiles_strictly_and_reports_its_gate_and_footprint(gated):
    src = gated["src"]
    text = gated["c_file"].read_text()
    assert "malloc" not in text and "static void wsp_gate(" in text
    obj = gated["dir"] / "g.o"
    p = subprocess.run(
        ["gcc", *CFLAGS, "-pedantic", "-c", str(gated["c_file"]), "-o", str(obj)], capture_output=True, text=True
    )
    assert p.returncode == 0, p.stderr
    undef = subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True).stdout.split()
    assert set(undef) - {"U"} <= {"tanhf", "memmove", "memcpy", "memset"}, undef
    c = CPolicy(gated["lib"])
    assert c.gate == json.loads((SHIPPED / "gate.json").read_text())["params"]  # the constants, exactly
    fp = footprint(src, gated["c_file"])
    assert fp["gated"] and fp["state_bytes"] == c.state_bytes  # sizeof(wsp_policy_state), gate state included
    assert 0 < fp["stack_bytes_step"] < 4096
    us, us_raw = bench_step(gated["c_dir"], reps=2000), bench_step(gated["c_dir"], reps=2000, raw=True)
    print(f"gated C: {fp}, {us:.2f} us per step, {us_raw:.2f} us from the raw signals")
    assert 0 < us < 10_000 and 0 < us_raw < 10_000  # [us]; the cycle is 100 ms


def test_gated_onnx_names_its_gate_and_state(gated):
    from agents.export.onnx_policy import read_onnx

    _, meta, model = read_onnx(gated["onnx"])
    gate = json.loads(meta["wsp.gate"])
    params = json.loads((SHIPPED / "gate.json").read_text())["params"]
    assert {k: gate["params"][k] for k in params} == params
    assert gate["params"]["t_release_eps"] == params["t_release"] - 1e-9
    assert gate["reads"] == {"v_meas[i]": "raw[i]", "acc[i]": "raw[n + i]", "v_ref": "raw[16]", "t": "raw[18]"}
    assert [s["name"] for s in gate["state"]] == list(GATE_STATE)
    assert [e["name"] for e in json.loads(meta["wsp.raw_layout"])] == [e["name"] for e in raw_entries(4)]
    assert [i.name for i in model.graph.input] == ["obs", "raw", *GATE_STATE]
    assert [o.name for o in model.graph.output] == ["levels", "net_levels", "logits", *(f"{s}_out" for s in GATE_STATE)]
    assert meta["wsp.source_gate_sha256"] != ""


def _edit_onnx(path: Path, dst: Path, edit) -> Path:
    m = onnx.load(str(path))
    edit(m)
    dst.write_bytes(m.SerializeToString())
    return dst


def _gate_meta(key, value):
    def f(m):
        for p in m.metadata_props:
            if p.key == "wsp.gate":
                g = json.loads(p.value)
                g["params"][key] = value
                p.value = json.dumps(g)

    return f


def _drop_gate_meta(m):
    keep = [(p.key, p.value) for p in m.metadata_props if p.key != "wsp.gate"]
    del m.metadata_props[:]
    for k, v in keep:
        m.metadata_props.add(key=k, value=v)


def _state_width(m):
    m.graph.input[2].type.tensor_type.shape.dim[1].dim_value = 2


BAD_ONNX = [
    ("another gate constant", _gate_meta("c_on", 2.0), ["gate constant 'gate_c_on'", "does not match metadata"]),
    ("gate metadata missing", _drop_gate_meta, ["expected ['obs']", "need its metadata 'wsp.gate'"]),
    ("state of other axles", _state_width, ["input 'gate_active' of shape", "for 4 axles"]),
]


@pytest.mark.parametrize("what, edit, msgs", BAD_ONNX, ids=[b[0] for b in BAD_ONNX])
def test_a_gated_onnx_whose_gate_does_not_fit_is_refused(gated, tmp_path, what, edit, msgs):
    bad = _edit_onnx(gated["onnx"], tmp_path / "bad.onnx", edit)
    with pytest.raises(ValueError) as e:
        load_onnx_policy(bad)
    assert str(e.value).startswith(str(bad)) and len(str(e.value).splitlines()) == 1
    for m in msgs:
        assert m in str(e.value)


def _folder_with_gate(tmp_path: Path, gate_text: str) -> Path:
    d = tmp_path / "policy"
    d.mkdir()
    for f in ("model.zip", "env.json", "vecnormalize.json"):
        shutil.copy(SHIPPED / f, d / f)
    (d / "gate.json").write_text(gate_text)
    return d


BAD_GATES = [
    ("not JSON", '{"params": {"c_on": 0.5,', "Expecting", True),
    ("a constant missing", json.dumps({"params": {"c_on": 0.5, "q_on": 0.01, "a_on": -4.0}}), "t_release", True),
    ("not finite", '{"params": {"c_on": 0.5, "q_on": 0.01, "a_on": -4.0, "t_release": NaN}}', "not finite", True),
    ("a list of constants", json.dumps({"params": [0.5, 0.01, -4.0, 4.0]}), "expected", True),
    (
        "a string",
        json.dumps({"params": {"c_on": "0.5", "q_on": 0.01, "a_on": -4.0, "t_release": 4.0}}),
        "not numbers",
        False,
    ),
    (
        "no release time",
        json.dumps({"params": {"c_on": 0.5, "q_on": 0.01, "a_on": -4.0, "t_release": 0.0}}),
        "'t_release' = 0.0: expected > 0 s",
        False,
    ),
]


@pytest.mark.parametrize("what, text, msg, python_too", BAD_GATES, ids=[b[0] for b in BAD_GATES])
def test_a_gate_json_that_does_not_fit_is_refused_naming_the_file(tmp_path, what, text, msg, python_too):
    d = _folder_with_gate(tmp_path, text)
    with pytest.raises(ValueError) as e:
        load_source(d)
    assert str(e.value).startswith(str(d / "gate.json")) and msg in str(e.value)
    assert len(str(e.value).splitlines()) == 1
    if python_too:  # what evaluate.py loads refuses the same file (agents.gated.load_gate)
        with pytest.raises(ValueError, match="gate.json"):
            load_controller(d)


def test_the_export_command_refuses_a_corrupt_gate_in_one_line(tmp_path, capsys):
    d = _folder_with_gate(tmp_path, "[1, 2")
    assert export_main([str(d), "--format", "c", "--out", str(tmp_path / "c"), "--no-bench"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("agents.export: error:") and str(d / "gate.json") in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "c").exists()


def test_evaluate_and_sil_run_the_gated_exports_as_the_gated_policy(gated, loop, tmp_path, capsys):
    from agents.sil import main as sil_main
    from envs.suite.cli import main as evaluate_main

    out = tmp_path / "out"
    args = [
        "--controllers",
        "",
        "--policy",
        f"exported={gated['onnx']}",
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
    runs = json.loads((out / "results.json").read_text())["controllers"]["exported"]["tests"]["EN6"]["runs"]
    # the Python gated policy's runs of the closed loop (same seed, same repetitions), as results.json rounds them
    native = [round(loop["camp"].traces[("python", "EN6", k)].stopping_distance_m, 3) for k in range(2)]
    assert [x["stopping_distance_m"] for x in runs] == native and native[0] != native[1]
    capsys.readouterr()
    args = [
        str(SHIPPED),
        "--onnx",
        str(gated["onnx"]),
        "--c",
        str(gated["lib"]),
        "--fmu",
        str(gated["fmu"]),
        "--tests",
        "EN6",
        "--reps",
        "1",
    ]
    assert sil_main(args) == 0
    text = capsys.readouterr().out
    assert all(f"{n}: identical to torch" in text for n in EXPORTS), text


def test_the_export_gate_check_sees_a_gate_off_by_one_comparison(gated, tmp_path):
    """The check the export runs after writing fails on a C gate that uses > for >= (and passes on the real one)."""
    src = gated["src"]
    traj, ref = gate_check_reference(src)
    check_gated(ref, run_levels(CPolicy(gated["lib"]), traj, 4), "c")
    d = tmp_path / "mutant"
    d.mkdir()
    text = gated["c_file"].read_text()
    assert text.count("sigma_kmh[i] >= thr") == 1
    (d / "wsp_policy.c").write_text(text.replace("sigma_kmh[i] >= thr", "sigma_kmh[i] > thr"))
    shutil.copy(gated["c_dir"] / "wsp_policy.h", d / "wsp_policy.h")
    lib = build_shared([d / "wsp_policy.c"], d / "libmutant.so")
    with pytest.raises(ValueError, match="differs from the gated Python policy"):
        check_gated(ref, run_levels(CPolicy(lib), traj, 4), str(lib))


def test_a_release_time_of_whole_cycles_releases_on_the_same_cycle_everywhere(tmp_path):
    """A release time of whole cycles releases on the same cycle in Python, ONNX and C.

    t_release = 1.5 s = 15 cycles: summed cycle times land a rounding off 1.5,
    where the Python gate's 1e-9 decides (a C gate without it does not release
    on the same cycle).
    """
    gate = {"params": {"c_on": 2.0, "q_on": 0.02, "a_on": -3.0, "t_release": 1.5}}
    src = load_source(_folder_with_gate(tmp_path, json.dumps(gate)))
    traj = gate_trajectories(src.n_axles, src.v_scale, src.gate, n=128, cycles=160, seed=3)
    ref = reference_levels(src, traj)
    a = ref["active"]
    assert (~a[1:] & a[:-1]).sum() > 20  # many releases
    check_gated(ref, run_levels(load_onnx_policy(export_onnx(src, tmp_path / "p.onnx")), traj, 4), "onnx")
    _, c_file = write_c(src, tmp_path / "c")
    check_gated(ref, run_levels(CPolicy(build_shared([c_file], tmp_path / "c" / "lib.so")), traj, 4), "c")
    text = c_file.read_text()
    (tmp_path / "c" / "wsp_policy.c").write_text(
        text.replace("quiet < WSP_GATE_T_RELEASE_EPS", "quiet < WSP_GATE_T_RELEASE")
    )
    lib = build_shared([c_file], tmp_path / "c" / "lib_no_eps.so")
    with pytest.raises(ValueError, match="differs from the gated Python policy"):
        check_gated(ref, run_levels(CPolicy(lib), traj, 4), "c without the 1e-9")
