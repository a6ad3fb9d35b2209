"""Software in the loop: the compiled C policy (``ctypes``) and the FMU (FMPy) as suite controllers.

:class:`CPolicy` loads the shared library of the C export (``python -m
agents.export POLICY --format c``) and :class:`FmuPolicy` the FMU (``--format
fmu``); both take the raw ECU signals of each cycle from the suite's
:class:`envs.model.ecu.EcuObs` (:func:`agents.export.layout.raw_of`) and keep
one state per vehicle: the C code's ``wsp_policy_state``, or one FMU instance.
Loading either runs its native code, by intent: these are artefacts you built.
An export of a policy with an activation gate (``gate.json``) carries the
gate in that state: the harness is the same, and it is compared with the
Python policy inside its gate (:func:`agents.gated.load_controller`).  The
harness does not depend on the network (an MLP or the axle-shared one): it
sees the same interface.

:func:`closed_loop` runs policies through the suite's own closed loop
(:func:`envs.suite.runner.run_campaign`) and :func:`identical` compares their
runs cycle by cycle: the same levels in every cycle and the same stopping
distances, bit for bit.

``python -m agents.sil POLICY [--onnx X.onnx] [--c LIB.so] [--fmu X.fmu] [--tests T06,EN6] [--reps 3]``
prints the comparison with the torch policy and exits 1 when a run differs.
"""

from __future__ import annotations

import argparse
import ctypes
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from envs.model.ecu import Controller, EcuObs

from .export.layout import raw_entries, raw_of

_F64P = ctypes.POINTER(ctypes.c_double)
_I8P = ctypes.POINTER(ctypes.c_int8)


class CPolicy(Controller):
    """The compiled C export (a shared library) acting on raw ECU signals, one ``wsp_policy_state`` per vehicle."""

    privileged = False

    def __init__(self, lib_path: str | Path, name: str = "c"):
        p = Path(lib_path)
        try:
            self.lib = ctypes.CDLL(str(p.resolve()))
        except OSError as e:
            raise ValueError(f"{p}: cannot be loaded as a shared library ({e})") from None
        for fn in ("wsp_policy_dims", "wsp_policy_init", "wsp_policy_step_raw_r"):
            if not hasattr(self.lib, fn):
                raise ValueError(f"{p}: has no {fn}: not a library of the C export")
        dims = (ctypes.c_int32 * 7)()
        self.lib.wsp_policy_dims(dims)
        self.n_axles_model, self.history, self.block, self.raw_size, self.obs_size, self.out_size, self.state_bytes = (
            int(x) for x in dims
        )
        self.lib.wsp_policy_step_raw_r.restype = ctypes.c_int
        self.lib.wsp_policy_step_raw_r.argtypes = [ctypes.c_void_p, _F64P, _I8P]
        self.lib.wsp_policy_init.argtypes = [ctypes.c_void_p]
        self.path, self.name = p, name
        self.gate = None  # the activation gate's constants, where the export has one
        if hasattr(self.lib, "wsp_policy_gate_params"):
            vals = (ctypes.c_double * 4)()
            self.lib.wsp_policy_gate_params.restype = ctypes.c_int
            if self.lib.wsp_policy_gate_params(vals):
                self.gate = dict(zip(("c_on", "q_on", "a_on", "t_release"), (float(v) for v in vals)))
        self._states = None

    def reset(self, n: int, n_axles: int, seed: int | None = None) -> None:
        """Start ``n`` runs: one fresh state each."""
        if n_axles != self.n_axles_model:
            raise ValueError(f"{self.path}: the C policy is for {self.n_axles_model} axles, the vehicle has {n_axles}")
        super().reset(n, n_axles, seed)
        self._states = ctypes.create_string_buffer(self.state_bytes * n)
        self._base = ctypes.addressof(self._states)
        for k in range(n):
            self.lib.wsp_policy_init(self._base + k * self.state_bytes)
        self._levels = np.zeros((n, n_axles), dtype=np.int8)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the runs of ``mask``."""
        for k in np.flatnonzero(mask):
            self.lib.wsp_policy_init(self._base + int(k) * self.state_bytes)

    def act(self, obs: EcuObs) -> np.ndarray:
        """Levels ``(n, n_axles)``: ``wsp_policy_step_raw_r`` on each vehicle's raw signals."""
        if self._states is None:
            self.reset(obs.n, obs.n_axles)
        raw = raw_of(obs)
        step = self.lib.wsp_policy_step_raw_r
        for k in range(self.n):
            step(self._base + k * self.state_bytes, raw[k].ctypes.data_as(_F64P), self._levels[k].ctypes.data_as(_I8P))
        return self._levels.astype(np.int64)


class FmuPolicy(Controller):
    """The FMU acting on raw ECU signals: one FMPy ``FMU2Slave`` instance per vehicle, one ``doStep`` per cycle."""

    privileged = False

    def __init__(self, fmu_path: str | Path, name: str = "fmu"):
        from fmpy import extract, read_model_description

        p = Path(fmu_path)
        try:
            self.md = read_model_description(str(p), validate=True)
        except Exception as e:
            raise ValueError(f"{p}: not a valid FMU ({type(e).__name__}: {e})") from None
        if self.md.coSimulation is None:
            raise ValueError(f"{p}: no co-simulation interface")
        self.path, self.name = p, name
        self.unzipdir = extract(str(p))
        by_name = {v.name: v for v in self.md.modelVariables}
        self.outputs = sorted(
            (v for v in self.md.modelVariables if v.causality == "output"),
            key=lambda v: int(v.name.split("[")[1].rstrip("]")),
        )
        self.n_axles_model = len(self.outputs)
        want = [e["name"] for e in raw_entries(self.n_axles_model)]
        missing = [w for w in want if w not in by_name or by_name[w].causality != "input"]
        if missing:
            raise ValueError(f"{p}: inputs {missing} missing: not an FMU of the export")
        self.vr_in = [by_name[w].valueReference for w in want]
        self.vr_out = [v.valueReference for v in self.outputs]
        self.step = float(self.md.defaultExperiment.stepSize)
        self._slaves: list = []

    def _new(self, k: int):
        from fmpy.fmi2 import FMU2Slave

        s = FMU2Slave(
            guid=self.md.guid,
            unzipDirectory=self.unzipdir,
            modelIdentifier=self.md.coSimulation.modelIdentifier,
            instanceName=f"wsp{k}",
        )
        s.instantiate()
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        return s

    def close(self) -> None:
        """Free every instance."""
        for s in self._slaves:
            s.terminate()
            s.freeInstance()
        self._slaves = []

    def reset(self, n: int, n_axles: int, seed: int | None = None) -> None:
        """Start ``n`` runs: ``n`` fresh FMU instances."""
        if n_axles != self.n_axles_model:
            raise ValueError(f"{self.path}: the FMU is for {self.n_axles_model} axles, the vehicle has {n_axles}")
        super().reset(n, n_axles, seed)
        self.close()
        self._slaves = [self._new(k) for k in range(n)]
        self._time = np.zeros(n)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the runs of ``mask`` (``fmi2Reset``, then initialisation again)."""
        for k in np.flatnonzero(mask):
            s = self._slaves[int(k)]
            s.reset()
            s.setupExperiment(startTime=0.0)
            s.enterInitializationMode()
            s.exitInitializationMode()
            self._time[k] = 0.0

    def act(self, obs: EcuObs) -> np.ndarray:
        """Levels ``(n, n_axles)``: set the inputs, ``doStep`` one ECU cycle, read the outputs."""
        if not self._slaves:
            self.reset(obs.n, obs.n_axles)
        raw = raw_of(obs)
        out = np.empty((self.n, self.n_axles), dtype=np.int64)
        for k, s in enumerate(self._slaves):
            s.setReal(self.vr_in, raw[k].tolist())
            s.doStep(currentCommunicationPoint=self._time[k], communicationStepSize=self.step)
            self._time[k] += self.step
            out[k] = s.getInteger(self.vr_out)
        return out


def closed_loop(
    controllers: Mapping[str, Controller],
    tests: Sequence[str] = ("T06", "EN6"),
    reps: int = 3,
    seed: int = 0,
    suite: str = "coach",
):
    """The suite campaign of ``controllers`` on ``tests`` x ``reps`` with every repetition's trace kept."""
    from envs.suite.cli import resolve_controllers
    from envs.suite.programme import load_suite
    from envs.suite.runner import run_campaign

    ctrls, roles = resolve_controllers(dict(controllers))
    return run_campaign(load_suite(suite), ctrls, roles, tests=list(tests), reps=reps, seed=seed, keep_reps=range(reps))


def identical(camp, ref: str, other: str) -> list[str]:
    """The differences of ``other``'s runs from ``ref``'s (empty: the same levels every cycle, the same distances)."""
    out = []
    for i in camp.tests:
        for k in range(camp.reps):
            a, b = camp.traces[(ref, i, k)], camp.traces[(other, i, k)]
            if a.level.shape != b.level.shape or not np.array_equal(a.level, b.level):
                n = min(len(a.level), len(b.level))
                diff = np.flatnonzero(np.any(a.level[:n] != b.level[:n], axis=tuple(range(1, a.level.ndim))))
                first = int(diff[0]) if diff.size else n
                out.append(f"{i} rep {k}: levels differ from cycle {first} ({len(a.level)} vs {len(b.level)} cycles)")
            if a.stopping_distance_m != b.stopping_distance_m:
                out.append(
                    f"{i} rep {k}: stopping distance {b.stopping_distance_m!r} m, {ref} {a.stopping_distance_m!r} m"
                )
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of ``python -m agents.sil``."""
    ap = argparse.ArgumentParser(prog="python -m agents.sil", description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "policy",
        help="the torch policy: a run folder, its model.zip or a folder under policies/ "
        "(inside its activation gate where the folder has gate.json)",
    )
    ap.add_argument("--onnx", help="the ONNX export")
    ap.add_argument("--c", dest="c_lib", help="the C export's shared library (libwsp_policy.so)")
    ap.add_argument("--fmu", help="the FMU export")
    ap.add_argument("--tests", default="T06,EN6", help="suite tests (default T06,EN6)")
    ap.add_argument("--reps", type=int, default=3, help="repetitions (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trust-pickle", action="store_true", help="let SB3 unpickle the model (runs code in it)")
    a = ap.parse_args(argv)
    from .export.onnx_policy import load_onnx_policy
    from .gated import load_controller

    try:  # the Python policy, inside its activation gate where the folder has gate.json
        ctrls: dict = {"torch": load_controller(a.policy, trust_pickle=a.trust_pickle)}
        if a.onnx:
            ctrls["onnx"] = load_onnx_policy(a.onnx)
        if a.c_lib:
            ctrls["c"] = CPolicy(a.c_lib)
        if a.fmu:
            ctrls["fmu"] = FmuPolicy(a.fmu)
        tests = [t.strip() for t in a.tests.split(",") if t.strip()]
        camp = closed_loop(ctrls, tests, a.reps, a.seed)
    except ValueError as e:
        print(f"agents.sil: error: {e}", file=sys.stderr)
        return 2
    bad = 0
    for name in ctrls:
        if name == "torch":
            continue
        diffs = identical(camp, "torch", name)
        bad += len(diffs)
        print(
            f"{name:>6}: "
            + (
                "identical to torch (levels every cycle, stopping distances bit for bit)"
                if not diffs
                else "; ".join(diffs)
            )
        )
    for i in camp.tests:
        for k in range(camp.reps):
            dist = (f"{n} {camp.traces[(n, i, k)].stopping_distance_m:.6f} m" for n in ctrls)
            print(f"{i} rep {k}: " + ", ".join(dist))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
