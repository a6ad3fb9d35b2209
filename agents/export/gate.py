"""The activation gate in the exports: what it reads, how it keeps time, and the checks of it.

A policy folder with ``gate.json`` is the network inside the WSP activation
logic (:class:`agents.gated.GatedPolicy`, whose state logic is
:class:`baselines.ecu.SlideActivation`).  Every export applies it after the
network, with the same double arithmetic, so the levels are bit for bit
those of the Python controller.  Per vehicle and cycle, with the raw ECU
signals of :func:`agents.export.layout.raw_entries` (``n`` axles):

- it reads ``v_meas[i]`` (raw entry ``i``), ``acc[i]`` (``n + i``), ``v_ref``
  (``4 n``) and ``t`` (``4 n + 2``), in double.  The slide is
  ``sigma_i = (v_ref - v_meas[i]) / (1 / 3.6)`` km/h and the reference speed
  ``v_ref / (1 / 3.6)`` km/h, the divisions :class:`envs.model.ecu.EcuObs`
  (``Plant.sigma_kmh``) and :meth:`agents.gated.GatedPolicy.act` do;
- it keeps per axle ``active`` (bool) and ``quiet`` (double, s), and per
  vehicle the time of its previous cycle ``t_prev`` and whether it has run
  since a reset (``started``);
- its time advances by the difference of the input ``t`` (the time since
  brake onset, ``k T_c`` in the suite's plant): ``dt = max(t - t_prev, 0)``,
  and ``dt = 0`` at a run's first cycle.  One call per ECU cycle; a finished
  run whose ``t`` stands still adds no quiet time;
- ``slide_i = sigma_i >= max(c_on, q_on v_ref_kmh)  or  acc[i] < a_on``;
  ``active_i |= slide_i``; ``quiet_i = quiet_i + dt`` where active and not
  ``slide_i``, else 0; the axle stays active while ``quiet_i < t_release - 1e-9``
  (the constant computed once, in double), else it is passive and its quiet
  time 0;
- the level is the network's on active axles, +3 on passive ones.  The
  network sees every cycle (its history stays whole).

:func:`read_gate` reads ``gate.json`` as :func:`agents.gated.load_gate` does and
also refuses constants that are not plain numbers or are out of their range,
with one message naming the file.  :func:`gate_trajectories` draws ECU
observations that activate and release the gate; :func:`check_gated` compares
an export's levels along them with the Python controller's.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from envs.model.params import KMH  # [m/s per km/h]: the one copy of the unit

from ..gated import GATE_FILE, GateParams, load_gate

RELEASE_EPS = 1e-9  # [s] SlideActivation's rounding allowance on t_release
FIELDS = ("c_on", "q_on", "a_on", "t_release")
# the gate's state, per vehicle: name, dtype, shape (n: axles), what it is
STATE = (
    ("gate_active", "bool", "(batch, n)", "the axle is active: the network's level applies"),
    ("gate_quiet", "float64", "(batch, n)", "[s] quiet time of an active axle (0 when passive)"),
    ("gate_t", "float64", "(batch, 1)", "[s] the input t of the vehicle's previous cycle"),
    ("gate_started", "bool", "(batch, 1)", "false until the first cycle after a reset (then dt = 0)"),
)


def read_gate(folder: str | Path) -> GateParams | None:
    """The gate of ``folder/gate.json`` (``None`` without one); ``ValueError`` naming the file when it does not fit."""
    path = Path(folder) / GATE_FILE
    gate = load_gate(folder)  # the controller's own reader: corrupt JSON, missing or non-finite constants
    if gate is None:
        return None
    rec = json.loads(path.read_text(encoding="utf-8"))
    bad = [k for k in FIELDS if isinstance(rec["params"][k], bool) or not isinstance(rec["params"][k], (int, float))]
    if bad:
        raise ValueError(
            f"{path}: params {bad} are not numbers: expected {{'params': {{c_on, q_on, a_on, "
            "t_release}}}} with a number each"
        )
    checks = (
        ("c_on", gate.c_on >= 0.0, ">= 0 km/h"),
        ("q_on", gate.q_on >= 0.0, ">= 0"),
        ("a_on", gate.a_on < 0.0, "< 0 m/s^2 (a deceleration)"),
        ("t_release", gate.t_release > 0.0, "> 0 s"),
    )
    for key, ok, want in checks:
        if not ok:
            raise ValueError(f"{path}: params {key!r} = {getattr(gate, key)!r}: expected {want}")
    return gate


def constants(gate: GateParams) -> dict[str, float]:
    """The doubles every export holds: the four constants, ``t_release - 1e-9`` and ``1 / 3.6``."""
    return {
        "c_on": float(gate.c_on),
        "q_on": float(gate.q_on),
        "a_on": float(gate.a_on),
        "t_release": float(gate.t_release),
        "t_release_eps": float(gate.t_release) - RELEASE_EPS,
        "kmh": KMH,
    }


def description(gate: GateParams, n_axles: int) -> dict:
    """The gate as the ONNX metadata ``wsp.gate`` records it (JSON-able; see the module docstring)."""
    return {
        "params": constants(gate),
        "file": GATE_FILE,
        "logic": "baselines.ecu.SlideActivation",
        "reads": {
            "v_meas[i]": "raw[i]",
            "acc[i]": "raw[n + i]",
            "v_ref": f"raw[{4 * n_axles}]",
            "t": f"raw[{4 * n_axles + 2}]",
        },
        "time": "dt = max(t - t_prev, 0), 0 at a run's first cycle (gate_started false); one call per ECU cycle",
        "rule": "slide = sigma_kmh >= max(c_on, q_on v_ref_kmh) or acc < a_on, sigma_kmh = (v_ref - v_meas) / kmh;"
        " active |= slide; quiet = active and not slide ? quiet + dt : 0;"
        " active &= quiet < t_release_eps; quiet = active ? quiet : 0;"
        " levels = active ? network levels : 3",
        "state": [
            {"name": s, "dtype": d, "shape": sh.replace("n", str(n_axles)), "definition": w} for s, d, sh, w in STATE
        ],
    }


def gate_trajectories(
    n_axles: int,
    v_scale: float,
    gate: GateParams | None = None,
    n: int = 64,
    cycles: int = 240,
    seed: int = 0,
    cycle_s: float = 0.1,
):
    """``cycles`` :class:`envs.model.ecu.EcuObs` of ``n`` vehicles that activate and release a gate.

    Slides and decelerations come in bursts of a few cycles, with long quiet
    spans between, so that axles turn active and, after their quiet time,
    passive again; a quarter of the vehicles finish early (their ``t`` then
    stands still).  With ``gate``, half the bursts are a single cycle on one
    of its thresholds to the last bit: the axle speed whose slide is the
    smallest double ``>= max(c_on, q_on v_ref)``, or the next speed up (whose
    slide falls short), or the acceleration ``a_on`` or the double below it;
    there only the same double arithmetic gives the same decision.  Time is
    ``k T_c`` as in the plant; ``sigma_kmh`` is computed as the plant does.
    """
    from envs.model.ecu import EcuObs

    rng = np.random.default_rng(seed)
    v = rng.uniform(0.3, 0.95, n) * v_scale
    dec = rng.uniform(0.3, 1.5, n)  # [m/s^2]
    stop = np.where(rng.random(n) < 0.25, rng.integers(cycles // 3, cycles, n), cycles + 1)
    shape = (n, n_axles)
    burst = np.zeros(shape, dtype=int)
    out = []
    for k in range(cycles):
        kk = np.minimum(k, stop)
        t = kk * cycle_s
        v_ref = np.maximum(v - dec * t, 0.0)
        start = rng.random(shape) < 0.01
        edge = start & (rng.random(shape) < (0.5 if gate is not None else 0.0))  # a single cycle on the edge
        burst = np.where(start & ~edge, rng.integers(1, 8, shape), np.maximum(burst - 1, 0))
        slide = np.abs(rng.normal(0.0, 0.15, shape))  # [km/h] a rolling wheel's noise
        slide = np.where(burst > 0, rng.uniform(0.2, 12.0, shape), slide)
        acc = rng.normal(-dec[:, None], 0.3, shape)
        acc = np.where((burst > 0) & (rng.random(shape) < 0.5), rng.uniform(-12.0, -1.0, shape), acc)
        v_meas = v_ref[:, None] - slide * KMH
        if gate is not None:
            thr = np.broadcast_to(np.maximum(gate.c_on, gate.q_on * (v_ref / KMH))[:, None], shape)
            on_acc = edge & (rng.random(shape) < 0.3)
            v_meas = np.where(edge & ~on_acc, _edge_speeds(v_ref, thr, rng.integers(0, 2, shape)), v_meas)
            a_edge = np.where(rng.random(shape) < 0.5, np.nextafter(gate.a_on, -np.inf), gate.a_on)
            acc = np.where(on_acc, a_edge, acc)
        obs = EcuObs(
            t=t.astype(float),
            v_ref=v_ref,
            v_meas=v_meas,
            acc=acc,
            sigma_kmh=(v_ref[:, None] - v_meas) / KMH,
            level=rng.integers(-3, 4, shape),
            phase=rng.integers(0, 3, shape),
            demand=np.ones(n),
            done=kk >= stop,
        )
        out.append(obs)
    return out


def _edge_speeds(v_ref: np.ndarray, thr: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Axle speeds ``(n, n_axles)`` whose slide ``(v_ref - v) / KMH`` sits on ``thr``, to the last bit.

    ``offset`` ulps of ``v`` past the last speed whose slide still reaches
    ``thr`` (0: that speed itself, whose slide is the smallest ``>= thr``; 1:
    the next one up, whose slide falls short).
    """
    v0 = v_ref[:, None] - thr * KMH
    j = np.arange(-96, 97)
    vj = v0[..., None] + j * np.spacing(v0)[..., None]
    reach = (v_ref[:, None, None] - vj) / KMH >= thr[..., None]  # true up to the crossing (speeds rise with j)
    idx = np.clip(reach.sum(axis=-1) - 1 + offset, 0, j.size - 1)
    return np.take_along_axis(vj, idx[..., None], axis=-1)[..., 0]


def reference_levels(src, trajectory) -> dict[str, np.ndarray]:
    """The Python controller along ``trajectory``: levels, gate masks and the network's margins, per cycle.

    ``levels`` ``(cycles, n, n_axles)``: :class:`agents.gated.GatedPolicy`'s;
    ``active``: its gate's mask; ``net``: the network's own levels; ``margin``: the torch network's decision
    margin (:func:`agents.export.layout.margins`) on each cycle's observation.
    """
    from ..policy import EnvObsController
    from .layout import margins

    ctrl = src.controller()
    view = EnvObsController(src.record, v_scale=src.v_scale)
    n = trajectory[0].n
    ctrl.reset(n, src.n_axles)
    view.reset(n, src.n_axles)
    lv, act, net, marg = [], [], [], []
    for obs in trajectory:
        lv.append(np.asarray(ctrl.act(obs), dtype=np.int64))
        act.append(ctrl.gate.active.copy() if src.gated else np.ones((n, src.n_axles), bool))
        o = view.observe(obs)
        net.append(src.torch_levels(o))
        marg.append(margins(src.torch_net_out(o), src.head))
    return {"levels": np.stack(lv), "active": np.stack(act), "net": np.stack(net), "margin": np.stack(marg)}


def gate_check_reference(src) -> tuple[list, dict]:
    """The check trajectories of ``src``'s gate and :func:`reference_levels` along them (computed once per source)."""
    if "gate_check" not in src.cache:
        traj = gate_trajectories(src.n_axles, src.v_scale, src.gate, cycle_s=src.ecu_cycle_s)
        src.cache["gate_check"] = (traj, reference_levels(src, traj))
    return src.cache["gate_check"]


def run_levels(ctrl, trajectory, n_axles: int) -> np.ndarray:
    """The levels ``(cycles, n, n_axles)`` of a suite controller fed ``trajectory`` (open loop), from a reset."""
    ctrl.reset(trajectory[0].n, n_axles)
    return np.stack([np.asarray(ctrl.act(obs), dtype=np.int64) for obs in trajectory])


def check_gated(ref: dict, levels: np.ndarray, what: str, near: float = 1e-5) -> dict:
    """Compare an export's levels along a trajectory with :func:`reference_levels`; ``ValueError`` on a real difference.

    A level may differ only on an active axle whose network decision is a
    near-tie (torch margin below ``near``, as the network's own check allows);
    on a passive axle both must be +3.
    """
    lv = np.asarray(levels, dtype=np.int64)
    bad = lv != ref["levels"]
    real = bad & ~(ref["active"] & (ref["margin"] <= near))
    res = {
        "cycles": int(lv.shape[0]),
        "decisions": int(lv.size),
        "mismatches": int(bad.sum()),
        "unexplained": int(real.sum()),
        "active_share": float(ref["active"].mean()),
        "gate_overrides": int((~ref["active"] & (ref["net"] != 3)).sum()),
    }
    if res["unexplained"]:
        c, k, i = (int(x[0]) for x in np.nonzero(real))
        raise ValueError(
            f"{what}: differs from the gated Python policy along the gate's check trajectories "
            f"(first at cycle {c}, vehicle {k}, axle {i}: {int(lv[c, k, i])} against "
            f"{int(ref['levels'][c, k, i])}): {res}"
        )
    return res


__all__ = [
    "FIELDS",
    "KMH",
    "RELEASE_EPS",
    "STATE",
    "check_gated",
    "constants",
    "description",
    "gate_check_reference",
    "gate_trajectories",
    "read_gate",
    "reference_levels",
    "run_levels",
]
