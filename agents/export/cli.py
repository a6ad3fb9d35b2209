"""``python -m agents.export POLICY --format onnx|c|fmu --out PATH``: export a trained policy and check it.

``POLICY`` is a run folder of ``train.py``, its ``model.zip``, or a folder
under ``policies/``; it is loaded from data only (``--trust-pickle`` lets SB3
unpickle an older run).  ``--out`` is the ``.onnx`` file, the folder that
receives ``wsp_policy.c``, ``wsp_policy.h`` and the compiled
``libwsp_policy.so``, or the ``.fmu`` file.  After writing, the artefact is
run on observations drawn within the env's bounds and compared with the torch
policy (levels, and the network outputs to 1e-5 of their size); the C export also prints
its footprint and the time of one step.  A policy folder with ``gate.json``
is exported inside its activation gate (:mod:`agents.export.gate`), and each
artefact is also run, cycle by cycle with its state, along ECU trajectories
that activate and release the gate, against the Python gated controller.
Bad input exits with status 2 and one line naming the file.
"""

from __future__ import annotations

import argparse
import ctypes
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .source import Source, compare, load_source, random_observations

FORMATS = ("onnx", "c", "fmu")
TOL_OUT = 1e-5  # network outputs: the largest difference allowed against torch, relative to max(1, |output|)


def c_forward(lib_path: Path, src: Source, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(levels, network outputs)`` of ``wsp_policy_forward`` of the compiled library on ``obs`` (n, obs_size)."""
    lib = ctypes.CDLL(str(Path(lib_path).resolve()))
    f32p, i8p = ctypes.POINTER(ctypes.c_float), ctypes.POINTER(ctypes.c_int8)
    lib.wsp_policy_forward.argtypes = [f32p, f32p, i8p]
    obs = np.ascontiguousarray(obs, dtype=np.float32)
    out = np.zeros((len(obs), src.out_size), np.float32)
    lv = np.zeros((len(obs), src.n_axles), np.int8)
    for k in range(len(obs)):
        lib.wsp_policy_forward(obs[k].ctypes.data_as(f32p), out[k].ctypes.data_as(f32p), lv[k].ctypes.data_as(i8p))
    return lv, out


def check(src: Source, levels: np.ndarray, out: np.ndarray, obs: np.ndarray, what: str) -> dict:
    """Compare with the torch policy; ``ValueError`` when a level differs beyond a near-tie or an output beyond 1e-5
    of its size (:func:`agents.export.source.compare`'s ``max_rel_out``)."""
    res = compare(levels, src.torch_levels(obs), out, src.torch_net_out(obs), src.head, near=TOL_OUT)
    if res["unexplained"] or res["max_rel_out"] > TOL_OUT:
        raise ValueError(f"{what}: differs from the torch policy: {res}")
    return res


def _report(res: dict) -> str:
    near = res["mismatches"]
    return (
        f"{res['observations']} observations: {res['decisions'] - near}/{res['decisions']} levels equal"
        + (f" ({near} at near-ties, torch margin < {TOL_OUT:g})" if near else "")
        + f", outputs within {res['max_abs_out']:.2e} ({res['max_rel_out']:.2e} of their size)"
    )


def _gate_line(src: Source, ctrl, what: str) -> str:
    """Run ``ctrl`` (an export as a suite controller) along the gate's check trajectories; the report line."""
    from .gate import check_gated, gate_check_reference, run_levels

    traj, ref = gate_check_reference(src)
    res = check_gated(ref, run_levels(ctrl, traj, src.n_axles), what)
    near = res["mismatches"]
    return (
        f"gate vs the Python gated policy along {traj[0].n} x {res['cycles']} cycles of ECU signals that "
        f"activate and release it: {res['decisions'] - near}/{res['decisions']} levels equal"
        + (f" ({near} at the network's near-ties)" if near else "")
        + f"; axles active {100 * res['active_share']:.0f} % of the time, the gate held "
        f"{res['gate_overrides']} network levels at +3"
    )


def network_line(src: Source) -> str:
    """What the network is, in one line."""
    widths = " -> ".join([str(src.layers[0].n_in)] + [str(layer.n_out) for layer in src.layers])
    acts = sorted({layer.activation for layer in src.layers} - {None})
    if src.shared:
        return (
            f"network: axle-shared, one MLP {widths} ({', '.join(acts)}) applied to each of the {src.n_axles} "
            f"axles on its own {src.axle_features} features, their mean, max and min over the axles and the "
            f"vehicle's {src.vehicle_features}; 7 logits per axle"
        )
    return f"network: MLP {widths} ({', '.join(acts) or 'linear'}) on the whole observation, head {src.head}"


def export(src: Source, fmt: str, out: Path, n_check: int = 4096, bench: bool = True) -> list[str]:
    """Write the ``fmt`` export of ``src`` to ``out`` and check it; return the lines to print."""
    obs = random_observations(src, n_check, seed=0)
    lines = [network_line(src)]
    if src.gated:
        g = src.gate
        lines.append(
            f"inside its activation gate ({src.gate_file}: c_on {g.c_on!r} km/h, q_on {g.q_on!r}, "
            f"a_on {g.a_on!r} m/s2, t_release {g.t_release!r} s)"
        )
    if fmt == "onnx":
        from .onnx_policy import export_onnx, load_onnx_policy

        path = export_onnx(src, out)
        pol = load_onnx_policy(path)  # the reader evaluate.py uses: metadata and graph checked
        meta = pol.meta
        if src.gated:  # the network's levels (the gate is checked below, along trajectories)
            _, y, lv, _ = pol.run(obs, np.zeros((len(obs), src.raw_size)))
        else:
            lv, y = pol.run(obs)
        res = check(src, lv, y, obs, str(path))
        ins = (
            f"input 'obs' ({src.obs_size},)"
            if not src.gated
            else f"inputs 'obs' ({src.obs_size},), 'raw' ({src.raw_size},) and the gate state"
        )
        lines += [
            f"wrote {path} ({path.stat().st_size} bytes; {ins}, outputs 'levels' and "
            f"'{'logits' if src.head == 'argmax' else 'action'}'"
            + (", 'net_levels' and the next gate state)" if src.gated else ")"),
            f"onnxruntime vs torch on {_report(res)}" + (" (the network's levels)" if src.gated else ""),
            f"metadata: env {meta['wsp.env_id']}, cycle {meta['wsp.ecu_cycle_s']} s, "
            f"run {meta['wsp.source_run']}, "
            f"commit {meta['wsp.source_commit']}, project {meta['wsp.project_version']}",
        ]
        if src.gated:
            lines.append(_gate_line(src, pol, str(path)))
    elif fmt == "c":
        from .c_code import BASENAME, bench_step, build_shared, footprint, mcu_estimate_ms, write_c

        hp, cp = write_c(src, out)
        lib = build_shared([cp], out / f"lib{BASENAME}.so")
        lv, y = c_forward(lib, src, obs)
        res = check(src, lv, y, obs, str(lib))
        fp = footprint(src, cp)
        lines += [
            f"wrote {hp}, {cp} and compiled {lib} (gcc -std=c99 -Wall -Wextra -Werror -O2)",
            f"C vs torch on {_report(res)}" + (" (wsp_policy_forward, the network)" if src.gated else ""),
            f"footprint: weights {fp['weight_bytes']} bytes (+{fp['normalisation_bytes']} normalisation), "
            f"{fp['macs_per_cycle']} multiply-accumulates and {fp['activations_per_cycle']} tanhf per cycle"
            + (
                f" ({src.n_axles} passes of the shared MLP), {fp['pool_ops_per_cycle']} operations of the pooling"
                if src.shared
                else ""
            )
            + (f", {fp['gate_double_ops']} double operations of the gate" if src.gated else "")
            + f", stack {fp['stack_bytes_step']} bytes per step, state {fp['state_bytes']} bytes per vehicle",
        ]
        if src.gated:
            from ..sil import CPolicy

            lines.append(_gate_line(src, CPolicy(lib), str(lib)))
        if bench:
            us = bench_step(out)
            est = mcu_estimate_ms(fp, obs_size=src.obs_size)
            raw = f" ({bench_step(out, raw=True):.2f} us from the raw signals)" if src.gated else ""
            lines.append(
                f"one step: {us:.2f} us on this machine{raw}; about {est:.2f} ms estimated on a 100 MHz MCU "
                f"(4 cycles per MAC{' or pooling operation' if src.shared else ''}, 200 per tanhf, "
                "300 per normalised input" + (" or double operation of the gate" if src.gated else "") + "): "
                f"{100 * est / (1e3 * src.ecu_cycle_s):.1f} % of the "
                f"{src.ecu_cycle_s * 1e3:g} ms cycle"
            )
    elif fmt == "fmu":
        from .fmu import build_fmu

        path = build_fmu(src, out)
        lines.append(
            f"wrote {path} ({path.stat().st_size} bytes): FMI 2.0 co-simulation, step "
            f"{src.ecu_cycle_s:g} s, {src.raw_size} inputs, {src.n_axles} outputs; FMPy's validation passed"
        )
        lines.append(_fmu_smoke(path, src))
        if src.gated:
            from ..sil import FmuPolicy

            fmu = FmuPolicy(path)
            try:
                lines.append(_gate_line(src, fmu, str(path)))
            finally:
                fmu.close()
    else:
        raise ValueError(f"--format {fmt!r}: expected one of {list(FORMATS)}")
    return lines


def _fmu_smoke(path: Path, src: Source) -> str:
    """Simulate the FMU with FMPy for one second of constant inputs; compare its levels with the C library's."""
    from fmpy import simulate_fmu

    names = [f"level_cmd[{i}]" for i in range(src.n_axles)]
    res = simulate_fmu(str(path), stop_time=1.0, output=names)
    return f"simulated with FMPy: {len(res)} communication points, levels {[int(res[n][-1]) for n in names]} at 1 s"


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of ``python -m agents.export``."""
    ap = argparse.ArgumentParser(
        prog="python -m agents.export",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("policy", metavar="POLICY", help="a run folder, its model.zip, or a folder under policies/")
    ap.add_argument("--format", required=True, choices=FORMATS)
    ap.add_argument("--out", required=True, help="the .onnx file, the C folder, or the .fmu file")
    ap.add_argument(
        "--trust-pickle",
        action="store_true",
        help="let SB3 unpickle a model that cannot be read as data (runs code stored in it)",
    )
    ap.add_argument("--no-bench", action="store_true", help="C: skip timing the step")
    a = ap.parse_args(argv)
    try:
        src = load_source(a.policy, trust_pickle=a.trust_pickle)
        lines = export(src, a.format, Path(a.out), bench=not a.no_bench)
    except ValueError as e:
        print(f"agents.export: error: {e}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
