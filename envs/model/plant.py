"""A batch of N braked vehicles over the kernel: build, reset, step, read.

:class:`Plant` owns the flat arrays of :mod:`envs.model.layout` and translates them
to named views.  It is the one caller of :mod:`envs.model.kernel` that everything
else (env, vector env, suite, replay, diagnosis) goes through.

>>> from envs.model.plant import Plant, RunSpec
>>> plant = Plant.build([RunSpec(v0_kmh=120, condition="dry")])
>>> plant.reset()
>>> plant.step(np.full((1, 4), 3))
>>> round(float(plant.v[0] * 3.6), 2) < 120.0
True
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from envs.model import compile_notice, kernel
from envs.model.layout import (
    AX_RT,
    NOA,
    NOV,
    NSA,
    NSV,
    OA_AIR,
    OA_DVMAX,
    OA_EBRAKE,
    OA_ESLIDE,
    OA_MU,
    OA_NVENT,
    OA_PSI,
    OA_SLIDE,
    OA_TLOCK,
    OA_TLOCK30,
    OA_WDON,
    OV_DX,
    OV_EGRAD,
    OV_ERES,
    OV_NTR,
    P_DT,
    P_NC,
    P_NS,
    P_PMAX,
    RING,
    SA_ACC,
    SA_LEVEL,
    SA_MUC,
    SA_OM,
    SA_P,
    SA_PHASE,
    SA_VPREV,
    SA_VS,
    SV_DONE,
    SV_PIN,
    SV_STEP,
    SV_TSTOP,
    SV_V,
    SV_VREF,
    SV_VT,
    SV_X,
    SV_XSTOP,
    TR_FIXED,
    pack_vehicle,
)
from envs.model.params import KMH, ModelConfig
from envs.model.rail import Contamination, condition

SERIAL_MAX = 64  # batches up to this size step in the calling thread


def steppers(n: int):
    """The kernel's ``(step, reset)`` functions for a batch of ``n`` vehicles.

    One vehicle: the block-of-one stepper; up to :data:`SERIAL_MAX`: the
    calling thread (waking threads costs more than they save); more: the
    blocks spread over threads.  The last two run the same compiled code.
    """
    if n == 1:
        return kernel.step_cycle_one, kernel.reset_vehicles
    if n <= SERIAL_MAX:
        return kernel.step_cycle_serial, kernel.reset_vehicles
    return kernel.step_cycle, kernel.reset_vehicles


@dataclass(frozen=True)
class RunSpec:
    """One braking run: what a test (or a recorded run's sidecar) fixes."""

    v0_kmh: float = 120.0  # [km/h] speed at brake onset
    mode: str = "R"  # brake mode, model.md §8
    gradient_permille: float = 0.0  # [per mille] positive uphill
    condition: Contamination | str = "dry"  # a suite.md §1 name or a description
    kind: str = "stop"  # "stop" or "drag" (hauled at v0 for drag_s)
    drag_s: float = 20.0  # [s] duration of a drag test

    def contamination(self) -> Contamination:
        """The contamination description of this run."""
        return condition(self.condition) if isinstance(self.condition, str) else self.condition


class Plant:
    """N vehicles with their own parameters, stepped together one ECU cycle at a time."""

    def __init__(self, P, AX, SEG, FOU, configs, runs, trace: bool = False, prepare: bool = True):
        self.P, self.AX, self.SEG, self.FOU = P, AX, SEG, FOU
        self.configs, self.runs = list(configs), list(runs)
        N, nax = AX.shape[0], AX.shape[1]
        self.n, self.n_axles = N, nax
        self.SV = np.zeros((N, NSV))
        self.SA = np.zeros((NSA, N, nax))
        self.RE = np.zeros((N, RING))
        self.RT = np.zeros((N, RING))
        self.RC = np.zeros((N, RING))
        self.RM = np.zeros((N, RING))
        self.OV = np.zeros((N, NOV))
        self.OA = np.zeros((NOA, N, nax))
        self.trace = bool(trace)
        ns, nc = int(P[0, P_NS]), int(P[0, P_NC])
        if np.any(P[:, P_NC] != nc) or np.any(P[:, P_NS] != ns):
            raise ValueError("all vehicles of a batch need the same dt, T_s and T_c")
        self.dt = float(P[0, P_DT])
        self.T_c = nc * self.dt
        self.T_s = ns * self.dt
        self.TR = np.zeros((N, nc // ns if trace else 1, TR_FIXED + 2 * nax))
        self._levels = np.zeros((N, nax), dtype=np.int64)
        self._step, self._reset = steppers(N)
        if prepare:  # compile (or load) the steppers now, announced, rather than silently at the first step
            compile_notice.prepare(
                self.kernel_calls(), what="the plant kernel for " + ("one vehicle" if N == 1 else "a batch")
            )

    def step_args(self, levels: np.ndarray) -> tuple:
        """The arguments of a stepper (:mod:`envs.model.kernel`) with the level buffer ``levels``, in its order.

        The plant's arrays are allocated once and never rebound, so a caller may keep the tuple.
        """
        return (
            self.P,
            self.AX,
            self.SEG,
            self.FOU,
            self.SV,
            self.SA,
            self.RE,
            self.RT,
            self.RC,
            self.RM,
            levels,
            self.OV,
            self.OA,
            self.TR,
            self.trace,
        )

    def reset_args(self, mask: np.ndarray) -> tuple:
        """The arguments of :func:`envs.model.kernel.reset_vehicles` for the vehicles of ``mask``, in its order."""
        return (*self.step_args(mask)[:10], mask, self.OV, self.OA)  # the state arrays, then the mask

    def threads(self) -> int:
        """Threads a step of this plant runs on (one up to :data:`SERIAL_MAX` vehicles)."""
        return kernel.stepper_threads(self.n) if self.n > SERIAL_MAX else 1  # the rule of steppers()

    def kernel_calls(self) -> list:
        """``(dispatcher, example arguments)`` of the compiled kernel calls :meth:`step` and :meth:`reset` make."""
        one = self._step is kernel.step_cycle_one
        step, blocks = (kernel.step_cycle_one, ()) if one else (kernel.step_blocks, (0, 1, 1))
        return [
            (step, (*blocks, *self.step_args(self._levels))),
            (self._reset, self.reset_args(np.ones(self.n, dtype=np.bool_))),
        ]

    @classmethod
    def build(
        cls,
        runs: Sequence[RunSpec],
        configs: Sequence[ModelConfig] | ModelConfig | None = None,
        trace: bool = False,
        prepare: bool = True,
    ) -> "Plant":
        """A plant for ``runs[k]`` with ``configs[k]`` (one config may serve all).

        ``prepare``: compile its kernel steppers now (:mod:`envs.model.compile_notice`).
        """
        if configs is None:
            configs = ModelConfig()
        if isinstance(configs, ModelConfig):
            configs = [configs] * len(runs)
        if len(configs) != len(runs) or not runs:
            raise ValueError(f"need one config per run, got {len(configs)} configs for {len(runs)} runs")
        nax = {c.vehicle.n_axles for c in configs}
        if len(nax) != 1:
            raise ValueError(f"all vehicles of a batch need the same number of axles, got {sorted(nax)}")
        rows = [
            pack_vehicle(
                c, r.v0_kmh, r.mode, r.gradient_permille, r.contamination(), r.drag_s if r.kind == "drag" else None
            )
            for c, r in zip(configs, runs)
        ]
        for r in runs:
            if r.kind not in ("stop", "drag"):
                raise ValueError(f"run kind {r.kind!r}: expected 'stop' or 'drag'")
        P, AX, SEG, FOU = (np.ascontiguousarray(np.stack(a)) for a in zip(*rows))
        return cls(P, AX, SEG, FOU, configs, runs, trace=trace, prepare=prepare)

    def load_row(self, k: int, run: RunSpec, config: ModelConfig) -> None:
        """Put ``run`` with ``config`` into row ``k`` (it starts at the row's next reset).

        The row must keep the batch's axle count and time steps.
        """
        if config.vehicle.n_axles != self.n_axles or config.time != self.configs[k].time:
            raise ValueError("a row's run must keep the batch's axle count and time steps")
        if run.kind not in ("stop", "drag"):
            raise ValueError(f"run kind {run.kind!r}: expected 'stop' or 'drag'")
        rows = pack_vehicle(
            config,
            run.v0_kmh,
            run.mode,
            run.gradient_permille,
            run.contamination(),
            run.drag_s if run.kind == "drag" else None,
        )
        self.P[k], self.AX[k], self.SEG[k], self.FOU[k] = rows
        self.runs[k], self.configs[k] = run, config

    # --- running ---------------------------------------------------------------
    def reset(self, mask: np.ndarray | None = None) -> None:
        """Put the vehicles in ``mask`` (default: all) at brake onset."""
        if mask is None:
            mask = np.ones(self.n, dtype=np.bool_)
        self._reset(*self.reset_args(np.asarray(mask, dtype=np.bool_)))

    def step(self, levels: np.ndarray) -> None:
        """Advance one ECU cycle with per-axle levels in -3..3, shape ``(n, n_axles)``."""
        lv = levels if type(levels) is np.ndarray else np.asarray(levels)
        if lv.shape != self._levels.shape:
            raise ValueError(f"levels have shape {lv.shape}, expected {(self.n, self.n_axles)}")
        if lv.dtype.kind not in "iu":
            raise ValueError(f"levels have dtype {lv.dtype}, expected integers in -3..3")
        self._levels[...] = lv
        self.advance(self._levels)

    def advance(self, levels: np.ndarray) -> None:
        """Advance one ECU cycle with an int64 level buffer of the plant's shape: the one kernel call.

        The kernel checks every level's range before it steps anything; a level outside -3..3 raises
        ``ValueError`` naming it, with nothing stepped.  :meth:`step` (any integer array) and the vector
        env's episode batch (its own level buffer) both come here; the single env steps the same cycle in
        its own compiled call (:func:`envs.rl.episodes.env_step_one`).
        """
        bad = self._step(*self.step_args(levels))
        if bad >= 0:
            k, i = divmod(int(bad), self.n_axles)
            raise ValueError(f"levels[{k}, {i}] = {int(levels[k, i])}: levels must lie in -3..3")

    def mark_done(self, mask: np.ndarray) -> None:
        """End the runs of ``mask`` where they are (a time limit cut them): the kernel no longer steps them."""
        self.SV[mask, SV_DONE] = 1.0

    def restart(
        self,
        rows: np.ndarray,
        v: np.ndarray,
        wheel_speed: np.ndarray,
        radius: np.ndarray,
        pressure: np.ndarray | None = None,
        move_train: np.ndarray | None = None,
        stopped_below: float = 0.0,
    ) -> None:
        """Put the running state of ``rows`` at given values mid-run (a multiple-shooting restart).

        ``v`` [m/s] ``(len(rows),)`` the vehicle speed; ``wheel_speed`` [m/s] ``(len(rows), n_axles)`` the
        circumferential speeds, which become the wheels' ``omega = wheel_speed / radius`` (``radius`` [m]
        per row, or per row and axle) and the sensors' latest and previous samples; ``pressure`` [Pa]
        the cylinders' (left as they are where ``None`` or NaN); ``move_train`` (bool per row) moves the
        rest of the train (``train_coupling``) with the vehicle, keeping the coupler's extension; rows
        whose new ``v`` is above ``stopped_below`` [m/s] run again.  Everything else (rail, valves, the
        ECU's reference) is the model's own.
        """
        rows = np.asarray(rows)
        SV, SA = self.SV, self.SA
        if move_train is not None:
            vt = SV[rows, SV_VT] + (v - SV[rows, SV_V])
            SV[rows, SV_VT] = np.where(move_train, np.maximum(vt, 0.0), SV[rows, SV_VT])
        SV[rows, SV_V] = v
        r = np.asarray(radius, dtype=float)
        SA[SA_OM, rows, :] = wheel_speed / (r[:, None] if r.ndim == 1 else r)
        SA[SA_VS, rows, :] = wheel_speed
        SA[SA_VPREV, rows, :] = wheel_speed
        if pressure is not None:
            keep = np.isnan(pressure)
            SA[SA_P, rows, :] = np.where(keep, SA[SA_P, rows, :], np.maximum(np.where(keep, 0.0, pressure), 0.0))
        SV[rows[v > stopped_below], SV_DONE] = 0.0

    # --- what the ECU sees (model.md §10) ---------------------------------------
    @property
    def v_meas(self) -> np.ndarray:
        """[m/s] latest sampled circumferential speed per axle."""
        return self.SA[SA_VS]

    @property
    def acc(self) -> np.ndarray:
        """[m/s^2] circumferential acceleration per axle over the last cycle."""
        return self.SA[SA_ACC]

    @property
    def v_ref(self) -> np.ndarray:
        """[m/s] the ECU's reference speed."""
        return self.SV[:, SV_VREF]

    @property
    def sigma_kmh(self) -> np.ndarray:
        """[km/h] absolute slide ``v_ref - v_i`` per axle."""
        return (self.v_ref[:, None] - self.v_meas) / KMH

    @property
    def level(self) -> np.ndarray:
        """Last commanded level per axle (-3..3)."""
        return self.SA[SA_LEVEL].astype(np.int64)

    @property
    def phase(self) -> np.ndarray:
        """Pattern phase per axle (slot index of the next valve state)."""
        return self.SA[SA_PHASE].astype(np.int64)

    @property
    def demand(self) -> np.ndarray:
        """[-] brake demand ``p_in / p_max``."""
        return self.SV[:, SV_PIN] / self.P[:, P_PMAX]

    @property
    def p_max(self) -> np.ndarray:
        """[Pa] each vehicle's full cylinder pressure in its brake mode."""
        return self.P[:, P_PMAX]

    # --- privileged ----------------------------------------------------------------
    @property
    def t(self) -> np.ndarray:
        """[s] time since brake onset."""
        return self.SV[:, SV_STEP] * self.dt

    @property
    def v(self) -> np.ndarray:
        """[m/s] true vehicle speed."""
        return self.SV[:, SV_V]

    @property
    def x(self) -> np.ndarray:
        """[m] distance from brake onset."""
        return self.SV[:, SV_X]

    @property
    def done(self) -> np.ndarray:
        """True once a stop test is at standstill or a drag test's time is over."""
        return self.SV[:, SV_DONE] > 0

    @property
    def stop_time(self) -> np.ndarray:
        """[s] braking time (valid where done)."""
        return self.SV[:, SV_TSTOP]

    @property
    def stop_distance(self) -> np.ndarray:
        """[m] stopping distance (valid where done)."""
        return self.SV[:, SV_XSTOP]

    @property
    def omega(self) -> np.ndarray:
        """[rad/s] wheelset speeds."""
        return self.SA[SA_OM]

    @property
    def wheel_speed(self) -> np.ndarray:
        """[m/s] true circumferential speeds ``omega r``."""
        return self.SA[SA_OM] * self.AX[:, :, AX_RT]

    @property
    def slide(self) -> np.ndarray:
        """[-] true relative slide ``(v - omega r) / max(v, v_eps)`` at the end of the cycle."""
        return self.OA[OA_SLIDE]

    @property
    def psi(self) -> np.ndarray:
        """[-] adhesion coefficient used in the last physics step."""
        return self.OA[OA_PSI]

    @property
    def mu(self) -> np.ndarray:
        """[-] friction coefficient each axle saw in the last physics step."""
        return self.OA[OA_MU]

    @property
    def mu_min_cell(self) -> np.ndarray:
        """[-] contamination ``mu_min`` of the cell under each axle."""
        return self.SA[SA_MUC]

    @property
    def pressure(self) -> np.ndarray:
        """[Pa] brake-cylinder gauge pressures."""
        return self.SA[SA_P]

    # --- increments of the last cycle ----------------------------------------------------
    @property
    def d_distance(self) -> np.ndarray:
        """[m] distance run in the last cycle."""
        return self.OV[:, OV_DX]

    @property
    def d_air(self) -> np.ndarray:
        """[NL] air drawn per axle in the last cycle (model.md §11)."""
        return self.OA[OA_AIR]

    @property
    def d_slide_energy(self) -> np.ndarray:
        """[J] slip work per axle in the last cycle."""
        return self.OA[OA_ESLIDE]

    @property
    def d_brake_energy(self) -> np.ndarray:
        """[J] brake (disc) work per axle in the last cycle."""
        return self.OA[OA_EBRAKE]

    @property
    def d_resistance_energy(self) -> np.ndarray:
        """[J] running-resistance work in the last cycle."""
        return self.OV[:, OV_ERES]

    @property
    def d_gradient_energy(self) -> np.ndarray:
        """[J] work against the gradient in the last cycle (negative downhill)."""
        return self.OV[:, OV_EGRAD]

    @property
    def d_lock_time(self) -> np.ndarray:
        """[s] time per axle below 2 km/h circumferential speed in the last cycle."""
        return self.OA[OA_TLOCK]

    @property
    def d_lock_time_30(self) -> np.ndarray:
        """[s] lock time per axle with the vehicle above 30 km/h in the last cycle."""
        return self.OA[OA_TLOCK30]

    @property
    def d_vent_slots(self) -> np.ndarray:
        """Valve slots begun in V per axle in the last cycle."""
        return self.OA[OA_NVENT]

    @property
    def watchdog(self) -> np.ndarray:
        """True where the safety timer forced F during the last cycle."""
        return self.OA[OA_WDON] > 0

    @property
    def slide_speed_max(self) -> np.ndarray:
        """[m/s] largest ``v - omega r`` per axle in the last cycle."""
        return self.OA[OA_DVMAX]

    def trace_rows(self, k: int) -> np.ndarray:
        """Sensor-rate rows of vehicle ``k`` from the last cycle (needs ``trace=True``)."""
        return self.TR[k, : int(self.OV[k, OV_NTR])]

    def energy(self) -> np.ndarray:
        """[J] kinetic energy of each vehicle, translation plus wheelset rotation."""
        J = np.array([c.vehicle.J for c in self.configs])
        m = np.array([c.vehicle.m for c in self.configs])
        return 0.5 * m * self.v**2 + 0.5 * J * (self.omega**2).sum(axis=1)
