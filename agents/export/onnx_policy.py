"""The ONNX export of a policy, and the ONNX policy as a suite controller (onnxruntime).

The graph takes ``obs`` (float32, ``(batch, H (6 n + 3))``: the env's ``ecu``
observation with its ``H`` history blocks, before normalisation) and returns
``levels`` (int8, ``(batch, n)``, -3..3) and the network's output (``logits``,
float32 ``(batch, 7 n)``, for PPO; ``action``, float32 ``(batch, n)``, the
squashed mean in [-1, 1], for SAC).  Everything between is in the graph:

- normalisation in float64, as SB3 computes it: ``clip((obs - mean) / std, +-clip_obs)``, rounded to float32;
- the actor network (float32), exported by ``torch.onnx.export`` from the SB3 modules themselves;
  an axle-shared network (:mod:`agents.axle_shared`) as the split per axle
  (``Gather``), the pooling over the axles (``ReduceMean``, ``ReduceMax``,
  ``ReduceMin``) and its one MLP applied to all axles at once, the weights
  held once (:func:`_axle_shared_module`; metadata ``wsp.network``);
- PPO: ``argmax`` over each axle's 7 logits, level = index - 3;
  SAC: SB3's unscaling of ``u`` in float32 (``-1 + 0.5 (u + 1) 2``), then the continuous wrapper's
  ``rint(3 (x + 1))`` in float64, clipped to 0..6, level = index - 3.

A policy with an activation gate (``gate.json``, :mod:`agents.export.gate`)
has the gate in the graph, after the network, with its per-vehicle state as
explicit inputs and outputs (the graph stays a pure function; the caller
carries the state from one cycle to the next, one row per vehicle):

- inputs ``raw`` (float64, ``(batch, 4 n + 3)``: the raw ECU signals of
  :func:`agents.export.layout.raw_entries`, of which the gate reads
  ``v_meas``, ``acc``, ``v_ref`` and ``t``, in double as the Python gate does)
  and the state ``gate_active`` (bool, ``(batch, n)``), ``gate_quiet``
  (float64, ``(batch, n)``), ``gate_t`` (float64, ``(batch, 1)``) and
  ``gate_started`` (bool, ``(batch, 1)``); a reset is all false / zero;
- outputs ``levels`` (the gated levels), ``net_levels`` (the network's, before
  the gate), the network's output, and the next state
  ``gate_active_out``, ``gate_quiet_out``, ``gate_t_out``, ``gate_started_out``;
- metadata ``wsp.gate`` (JSON: the constants, what the gate reads, its time
  rule and state, :func:`agents.export.gate.description`) and ``wsp.raw_layout``.

The model's ``metadata_props`` (strings; JSON where structured) name the
input's entries with their units and scales (``wsp.obs_layout``), the ECU
cycle, the env, the project version, the source run, its model's SHA-256 and
commit (:data:`REQUIRED_META`).  :func:`load_onnx_policy` refuses a file whose
metadata is missing or does not fit (input size, axles, env, V_s), whose
graph uses operators outside the standard ONNX domain, or that refers to
external data: an ONNX file is a protobuf of tensors and standard operators,
so loading it runs no code from it.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from ..policy import EnvObsController
from .layout import obs_entries, raw_entries
from .source import FORMAT, Source, project_version

OPSET = 17
INPUT = "obs"
LEVELS = "levels"
NET_LEVELS = "net_levels"  # gated graphs: the network's levels before the gate
RAW = "raw"  # gated graphs: the raw ECU signals the gate reads
GATE_STATE = ("gate_active", "gate_quiet", "gate_t", "gate_started")
GATE_CONSTS = ("c_on", "q_on", "a_on", "t_release_eps", "kmh")  # initializers gate_<name> (float64 scalars)
REQUIRED_META = (
    "wsp.format",
    "wsp.env_id",
    "wsp.preset",
    "wsp.algo",
    "wsp.n_axles",
    "wsp.history",
    "wsp.obs_size",
    "wsp.ecu_cycle_s",
    "wsp.v_scale_mps",
    "wsp.obs_layout",
    "wsp.net_output",
    "wsp.project_version",
    "wsp.source_run",
    "wsp.source_model_sha256",
    "wsp.source_commit",
)


def _axle_shared_module(src: Source, mlp):
    """The axle-shared network as a torch module of its own: split per axle, pool, the shared MLP on each axle.

    ``mlp`` is the policy's per-axle ``Sequential`` itself; the split and the
    pooling are the export's reading (:func:`agents.export.source.axle_index`),
    so the graph holds ``Gather`` (the per-axle and vehicle features),
    ``ReduceMean`` / ``ReduceMax`` / ``ReduceMin`` over the axle dimension,
    the MLP once, on ``(batch, n, 27 H)`` (``MatMul``, ``Add``, ``Tanh``: its
    weights are in the graph once, whatever the axle count) and a ``Reshape``
    to the logits ``(batch, 7 n)``, axle-major.
    """
    import torch
    import torch.nn as nn

    from .source import axle_index, vehicle_index

    n, H = src.n_axles, src.history

    class AxleShared(nn.Module):
        def __init__(self):
            super().__init__()
            self.mlp = mlp
            self.register_buffer("axle_idx", torch.as_tensor(axle_index(n, H).ravel()))
            self.register_buffer("vehicle_idx", torch.as_tensor(vehicle_index(n, H)))

        def forward(self, x):
            per = torch.index_select(x, 1, self.axle_idx).reshape(-1, n, src.axle_features)  # (B, n, 6 H)
            veh = torch.index_select(x, 1, self.vehicle_idx)  # (B, 3 H)
            pooled = torch.cat([per.mean(dim=1), per.amax(dim=1), per.amin(dim=1)], dim=1)  # (B, 18 H)
            ctx = torch.cat([pooled, veh], dim=1).unsqueeze(1).expand(-1, n, -1)  # the same for every axle
            return self.mlp(torch.cat([per, ctx], dim=2)).reshape(-1, 7 * n)

    return AxleShared()


def _module(src: Source):
    """The torch module the graph is exported from (normalisation, network, head; see the module docstring)."""
    import torch
    import torch.nn as nn

    pol = src.ctrl.policy
    n = src.n_axles
    if src.shared:
        net = _axle_shared_module(src, pol.mlp_extractor.policy_net)
    elif src.head == "argmax":
        net = nn.Sequential(pol.mlp_extractor.policy_net, pol.action_net)
    else:
        net = nn.Sequential(pol.actor.latent_pi, pol.actor.mu, nn.Tanh())

    class Exported(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net
            self.norm = src.mean is not None
            if self.norm:
                self.register_buffer("mean", torch.as_tensor(src.mean, dtype=torch.float64))
                self.register_buffer("std", torch.as_tensor(src.std, dtype=torch.float64))
                self.clip = float(src.clip_obs)

        def forward(self, obs):
            x = obs
            if self.norm:
                x = torch.clamp((obs.to(torch.float64) - self.mean) / self.std, -self.clip, self.clip)
                x = x.to(torch.float32)
            y = self.net(x)
            if src.head == "argmax":
                idx = torch.argmax(y.reshape(-1, n, 7), dim=2)
            else:  # SB3's unscale_action (float32), then continuous_to_index (float64)
                a = -1.0 + (0.5 * (y + 1.0)) * 2.0
                idx = torch.clamp(torch.round((a.to(torch.float64) + 1.0) * 3.0), 0.0, 6.0).to(torch.int64)
            return (idx - 3).to(torch.int8), y

    return Exported().eval()


def metadata(src: Source) -> dict[str, str]:
    """The ``metadata_props`` of the exported model (see the module docstring)."""
    rec = src.record
    out_name = "logits" if src.head == "argmax" else "action"
    return {
        "wsp.format": FORMAT,
        "wsp.env_id": str(rec["env_id"]),
        "wsp.preset": str(rec["preset"]),
        "wsp.algo": str(rec["algo"]),
        "wsp.n_axles": str(src.n_axles),
        "wsp.history": str(src.history),
        "wsp.obs_size": str(src.obs_size),
        "wsp.normalize": json.dumps(src.mean is not None),
        "wsp.ecu_cycle_s": repr(src.ecu_cycle_s),
        "wsp.v_scale_mps": repr(src.v_scale),
        "wsp.obs_layout": json.dumps(obs_entries(src.n_axles, src.history, src.v_scale)),
        "wsp.net_output": json.dumps(
            {"name": out_name, "head": src.head, "levels": "int8, one per axle, -3..3 (U3..P3)"}
        ),
        "wsp.network": json.dumps(network_description(src)),
        "wsp.project_version": project_version(),
        **{f"wsp.{k}": str(v) for k, v in src.meta.items()},
        **(
            {}
            if src.gate is None
            else {
                "wsp.gate": json.dumps(_gate_description(src)),
                "wsp.raw_layout": json.dumps(raw_entries(src.n_axles)),
            }
        ),
    }


def network_description(src: Source) -> dict:
    """The network as the metadata ``wsp.network`` records it: its kind, layers and (axle-shared) per-axle input."""
    layers = [
        {"in": layer.n_in, "out": layer.n_out, "activation": layer.activation or "linear"} for layer in src.layers
    ]
    if not src.shared:
        return {"kind": "mlp", "layers": layers, "input": INPUT + " (normalised)"}
    from envs.rl.observation import names

    from .source import POOLS, axle_index, vehicle_index

    n, H = src.n_axles, src.history
    obs_names = names(n, H)
    own = [obs_names[k].replace("[0]", "[i]") for k in axle_index(n, H)[0]]
    generic = [x.replace("[i]", "") for x in own]
    return {
        "kind": "axle_shared",
        "layers": layers,
        "applied": f"to each of the {n} axles, the same weights",
        "axle_input": own
        + [f"{p}_axles({x})" for p in POOLS for x in generic]
        + [obs_names[k] for k in vehicle_index(n, H)],
        "axle_entries": "own feature 6 j + f of axle i is obs[j (6 n + 3) + f n + i]; vehicle feature 3 j + g "
        "is obs[j (6 n + 3) + 6 n + g]",
        "output": f"7 logits per axle, {out_name_of(src)}[7 i .. 7 i + 6] for axle i",
        "input": INPUT + " (normalised)",
    }


def out_name_of(src: Source) -> str:
    """The name of the graph's network output: ``logits`` (PPO) or ``action`` (SAC)."""
    return "logits" if src.head == "argmax" else "action"


def _gate_description(src: Source) -> dict:
    from .gate import description

    d = description(src.gate, src.n_axles)
    d["inputs"] = [RAW, *GATE_STATE]
    d["outputs"] = [LEVELS, NET_LEVELS, *(f"{s}_out" for s in GATE_STATE)]
    d["reset"] = "gate_active false, gate_quiet 0, gate_t 0, gate_started false (per row)"
    return d


def _add_gate(model, src: Source) -> None:
    """Append the activation gate to the exported graph (see the module docstring and :mod:`agents.export.gate`).

    Every operation is the Python gate's, in the same order and in float64:
    ``Sub``, ``Div``, ``Mul``, ``Max``, comparisons, ``Where``, ``Add``.
    """
    from onnx import TensorProto, helper, numpy_helper

    from .gate import constants

    n = src.n_axles
    g = model.graph
    c = constants(src.gate)
    inits = [numpy_helper.from_array(np.array(c[k], dtype=np.float64), f"gate_{k}") for k in GATE_CONSTS]
    inits += [
        numpy_helper.from_array(np.array(0.0, dtype=np.float64), "gate_zero"),
        numpy_helper.from_array(np.array(3, dtype=np.int8), "gate_three"),
        numpy_helper.from_array(np.array(True), "gate_true"),
    ]
    for name, lo, hi in (("vm", 0, n), ("acc", n, 2 * n), ("vref", 4 * n, 4 * n + 1), ("t", 4 * n + 2, 4 * n + 3)):
        inits += [
            numpy_helper.from_array(np.array([lo], dtype=np.int64), f"gate_{name}_lo"),
            numpy_helper.from_array(np.array([hi], dtype=np.int64), f"gate_{name}_hi"),
        ]
    inits.append(numpy_helper.from_array(np.array([1], dtype=np.int64), "gate_axis1"))
    g.initializer.extend(inits)

    def node(op, ins, out):
        g.node.append(helper.make_node(op, ins, [out], name=f"gate/{out}"))
        return out

    vm, acc, vref, t = (
        node("Slice", [RAW, f"gate_{x}_lo", f"gate_{x}_hi", "gate_axis1"], f"gate_in_{x}")
        for x in ("vm", "acc", "vref", "t")
    )
    sigma = node("Div", [node("Sub", [vref, vm], "gate_dv"), "gate_kmh"], "gate_sigma_kmh")
    thr = node(
        "Max",
        ["gate_c_on", node("Mul", ["gate_q_on", node("Div", [vref, "gate_kmh"], "gate_vref_kmh")], "gate_q_vref")],
        "gate_threshold",
    )
    slide = node(
        "Or",
        [node("GreaterOrEqual", [sigma, thr], "gate_slide_sigma"), node("Less", [acc, "gate_a_on"], "gate_slide_acc")],
        "gate_slide",
    )
    dt = node(
        "Where",
        [
            "gate_started",
            node("Max", [node("Sub", [t, "gate_t"], "gate_dt_raw"), "gate_zero"], "gate_dt_pos"),
            "gate_zero",
        ],
        "gate_dt",
    )
    act1 = node("Or", ["gate_active", slide], "gate_active1")
    quiet_m = node("And", [act1, node("Not", [slide], "gate_no_slide")], "gate_is_quiet")
    q1 = node("Where", [quiet_m, node("Add", ["gate_quiet", dt], "gate_quiet_sum"), "gate_zero"], "gate_quiet1")
    act2 = node("And", [act1, node("Less", [q1, "gate_t_release_eps"], "gate_keep")], "gate_active_out")
    node("Where", [act2, q1, "gate_zero"], "gate_quiet_out")
    node("Identity", [t], "gate_t_out")
    node("Or", ["gate_started", "gate_true"], "gate_started_out")
    node("Where", [act2, NET_LEVELS, "gate_three"], LEVELS)
    b = "batch"
    g.input.extend(
        [
            helper.make_tensor_value_info(RAW, TensorProto.DOUBLE, [b, src.raw_size]),
            helper.make_tensor_value_info("gate_active", TensorProto.BOOL, [b, n]),
            helper.make_tensor_value_info("gate_quiet", TensorProto.DOUBLE, [b, n]),
            helper.make_tensor_value_info("gate_t", TensorProto.DOUBLE, [b, 1]),
            helper.make_tensor_value_info("gate_started", TensorProto.BOOL, [b, 1]),
        ]
    )
    outs = list(g.output)
    del g.output[:]
    g.output.extend(
        [
            helper.make_tensor_value_info(LEVELS, TensorProto.INT8, [b, n]),
            helper.make_tensor_value_info(NET_LEVELS, TensorProto.INT8, [b, n]),
            *[o for o in outs if o.name != NET_LEVELS],
            helper.make_tensor_value_info("gate_active_out", TensorProto.BOOL, [b, n]),
            helper.make_tensor_value_info("gate_quiet_out", TensorProto.DOUBLE, [b, n]),
            helper.make_tensor_value_info("gate_t_out", TensorProto.DOUBLE, [b, 1]),
            helper.make_tensor_value_info("gate_started_out", TensorProto.BOOL, [b, 1]),
        ]
    )


def export_onnx(src: Source, out: str | Path) -> Path:
    """Write the ONNX policy of ``src`` to ``out`` (checked with ``onnx.checker``); return the path."""
    import io

    import onnx
    import torch

    out = Path(out)
    mod = _module(src)
    dummy = torch.zeros((1, src.obs_size), dtype=torch.float32)
    out_name = "logits" if src.head == "argmax" else "action"
    buf = io.BytesIO()
    with warnings.catch_warnings():  # the TorchScript exporter: deprecated, but needs no onnxscript and is exact here
        warnings.simplefilter("ignore")
        lv_name = NET_LEVELS if src.gated else LEVELS
        torch.onnx.export(
            mod,
            (dummy,),
            buf,
            dynamo=False,
            opset_version=OPSET,
            input_names=[INPUT],
            output_names=[lv_name, out_name],
            do_constant_folding=True,
            dynamic_axes={INPUT: {0: "batch"}, lv_name: {0: "batch"}, out_name: {0: "batch"}},
        )
    model = onnx.load_from_string(buf.getvalue())
    if src.gated:
        _add_gate(model, src)
    model.producer_name = "wsp-gym agents.export"
    model.producer_version = project_version()
    model.doc_string = (
        f"WSP policy {src.meta.get('source_run', '')}: env '{src.record['env_id']}' "
        f"({src.n_axles} axles, history {src.history}); input '{INPUT}' is the env's ecu "
        f"observation before normalisation, output '{LEVELS}' one level per axle (-3..3)"
        + (
            ""
            if not src.gated
            else f"; inside its activation gate (metadata 'wsp.gate'): input '{RAW}' holds the raw ECU "
            f"signals it reads, its state goes in as {list(GATE_STATE)} and comes out as "
            f"{[s + '_out' for s in GATE_STATE]}"
        )
    )
    del model.metadata_props[:]
    for k, v in metadata(src).items():
        model.metadata_props.add(key=k, value=v)
    onnx.checker.check_model(model, full_check=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(model.SerializeToString())
    return out


def session(model_bytes: bytes):
    """An onnxruntime CPU session, one thread (deterministic reductions)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(model_bytes, sess_options=so, providers=["CPUExecutionProvider"])


def _int(meta: dict, key: str, path: Path) -> int:
    try:
        return int(meta[key])
    except ValueError:
        raise ValueError(f"{path}: metadata {key!r} = {meta[key]!r}: expected an integer") from None


def read_onnx(path: str | Path) -> tuple[bytes, dict, object]:
    """``(bytes, metadata, onnx model)`` of an exported policy, checked (see the module docstring)."""
    import onnx

    p = Path(path)
    try:
        blob = p.read_bytes()
    except OSError as e:
        raise ValueError(f"{p}: cannot be read ({e.strerror or e})") from None
    try:
        model = onnx.load_from_string(blob)
        onnx.checker.check_model(model)
    except Exception as e:
        raise ValueError(f"{p}: not a valid ONNX model ({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None
    domains = {o.domain for o in model.opset_import} | {nd.domain for nd in model.graph.node}
    if domains - {"", "ai.onnx"} or len(model.functions):
        raise ValueError(
            f"{p}: uses operators outside the standard ONNX domain ({sorted(domains - {''})}); "
            "an exported policy has only standard operators"
        )
    for t in model.graph.initializer:
        if t.data_location == onnx.TensorProto.EXTERNAL:
            raise ValueError(f"{p}: tensor {t.name!r} refers to external data; an exported policy holds its weights")
    meta = {m.key: m.value for m in model.metadata_props}
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise ValueError(f"{p}: metadata {missing} missing: not a policy exported by python -m agents.export")
    if meta["wsp.format"] != FORMAT:
        raise ValueError(f"{p}: metadata 'wsp.format' = {meta['wsp.format']!r}: expected {FORMAT!r}")
    ins = [i for i in model.graph.input if i.name not in {t.name for t in model.graph.initializer}]
    outs = [o.name for o in model.graph.output]
    n, hist, size = (_int(meta, k, p) for k in ("wsp.n_axles", "wsp.history", "wsp.obs_size"))
    if size != hist * (6 * n + 3):
        raise ValueError(
            f"{p}: metadata 'wsp.obs_size' = {size}, but {hist} blocks of {n} axles are {hist * (6 * n + 3)} values"
        )
    gated = "wsp.gate" in meta
    want_in = [INPUT, RAW, *GATE_STATE] if gated else [INPUT]
    if [i.name for i in ins] != want_in:
        raise ValueError(
            f"{p}: inputs {[i.name for i in ins]}: expected {want_in}"
            + (" (an activation gate's inputs need its metadata 'wsp.gate')" if len(ins) > 1 and not gated else "")
        )
    dims = [d.dim_value if d.HasField("dim_value") else None for d in ins[0].type.tensor_type.shape.dim]
    if len(dims) != 2 or dims[1] != size:
        raise ValueError(f"{p}: input {INPUT!r} of shape {dims}: expected (batch, {size}) as its metadata says")
    if LEVELS not in outs:
        raise ValueError(f"{p}: outputs {outs}: expected {LEVELS!r}")
    if gated:
        _check_gate(p, model, meta, ins, outs, n)
    try:
        layout = json.loads(meta["wsp.obs_layout"])
    except ValueError:
        raise ValueError(f"{p}: metadata 'wsp.obs_layout' is not JSON") from None
    if not (isinstance(layout, list) and len(layout) == size):
        raise ValueError(
            f"{p}: metadata 'wsp.obs_layout' names {len(layout) if isinstance(layout, list) else 0} "
            f"entries, expected {size}"
        )
    return blob, meta, model


def _check_gate(p: Path, model, meta: dict, ins, outs: list, n: int) -> None:
    """The gate of a gated graph fits its metadata: inputs and outputs, state shapes, the constants themselves."""
    from onnx import TensorProto, numpy_helper

    from .gate import FIELDS, constants

    want_out = [LEVELS, NET_LEVELS, *(f"{s}_out" for s in GATE_STATE)]
    if [o for o in outs if o in want_out] != want_out:
        raise ValueError(f"{p}: outputs {outs}: a gated policy (metadata 'wsp.gate') returns {want_out}")
    shapes = {
        RAW: (TensorProto.DOUBLE, 4 * n + 3),
        "gate_active": (TensorProto.BOOL, n),
        "gate_quiet": (TensorProto.DOUBLE, n),
        "gate_t": (TensorProto.DOUBLE, 1),
        "gate_started": (TensorProto.BOOL, 1),
    }
    for i in ins[1:]:
        typ, width = shapes[i.name]
        dims = [d.dim_value if d.HasField("dim_value") else None for d in i.type.tensor_type.shape.dim]
        if i.type.tensor_type.elem_type != typ or len(dims) != 2 or dims[1] != width:
            raise ValueError(
                f"{p}: input {i.name!r} of shape {dims} (type {i.type.tensor_type.elem_type}): expected "
                f"(batch, {width}) of {TensorProto.DataType.Name(typ).lower()} for {n} axles"
            )
    try:
        gate = json.loads(meta["wsp.gate"])
        params = {k: float(gate["params"][k]) for k in FIELDS}
        raw_layout = json.loads(meta.get("wsp.raw_layout", "null"))
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(
            f"{p}: metadata 'wsp.gate' does not hold the gate's constants {list(FIELDS)} ({type(e).__name__}: {e})"
        ) from None
    if not (isinstance(raw_layout, list) and len(raw_layout) == 4 * n + 3):
        raise ValueError(f"{p}: metadata 'wsp.raw_layout' must name the {4 * n + 3} raw signals of {n} axles")
    from ..gated import GateParams

    want = constants(GateParams(**params))
    graph = {t.name: t for t in model.graph.initializer}
    for k in GATE_CONSTS:
        t = graph.get(f"gate_{k}")
        val = None if t is None else numpy_helper.to_array(t)
        if val is None or val.dtype != np.float64 or val.size != 1 or float(val) != want[k]:
            raise ValueError(
                f"{p}: the graph's gate constant 'gate_{k}' = {None if val is None else val.tolist()} "
                f"does not match metadata 'wsp.gate' ({k} = {want[k]!r})"
            )


class OnnxPolicy(EnvObsController):
    """An exported ONNX policy acting on ECU observations (build it with :func:`load_onnx_policy`)."""

    def __init__(self, sess, record: dict, meta: dict, name: str, v_scale: float):
        super().__init__(record, name, v_scale)
        self.session = sess
        self.meta = meta
        self.out_name = json.loads(meta["wsp.net_output"]).get("name", "logits")
        self.gated = "wsp.gate" in meta
        self.gate_state: dict[str, np.ndarray] | None = None

    def reset(self, n: int, n_axles: int, seed: int | None = None) -> None:
        """Start ``n`` runs: fresh history and, for a gated graph, a fresh gate state per row."""
        super().reset(n, n_axles, seed)
        if self.gated:
            self.gate_state = gate_reset_state(n, n_axles)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the runs of ``mask`` (history and gate state)."""
        super().reset_some(mask)
        if self.gated and self.gate_state is not None:
            m = np.asarray(mask, dtype=bool)
            for k, v in gate_reset_state(int(m.sum()), self.n_axles).items():
                self.gate_state[k][m] = v

    def feeds(self, obs: np.ndarray, raw: np.ndarray | None = None, state: dict | None = None) -> dict:
        """The graph's inputs: ``obs`` (n, obs_size), and for a gated graph ``raw`` (n, raw_size) and the state."""
        f = {INPUT: np.ascontiguousarray(obs, dtype=np.float32)}
        if self.gated:
            if raw is None:
                raise ValueError(f"{self.name}: a gated policy needs the raw ECU signals (input {RAW!r})")
            f[RAW] = np.ascontiguousarray(raw, dtype=np.float64)
            st = state if state is not None else gate_reset_state(len(obs), self.n_axles_model)
            f.update({k: np.ascontiguousarray(st[k]) for k in GATE_STATE})
        return f

    def run(self, obs: np.ndarray, raw: np.ndarray | None = None, state: dict | None = None):
        """``(levels, network output)`` of env observations ``obs`` (n, obs_size) float32 (stateless).

        A gated graph also takes ``raw`` and a gate ``state`` (default: a
        reset), and returns ``(levels, network output, net_levels, next state)``.
        """
        if not self.gated:
            lv, y = self.session.run([LEVELS, self.out_name], self.feeds(obs))
            return lv, y
        names = [LEVELS, self.out_name, NET_LEVELS, *(f"{s}_out" for s in GATE_STATE)]
        lv, y, net, *st = self.session.run(names, self.feeds(obs, raw, state))
        return lv, y, net, dict(zip(GATE_STATE, st))

    def act(self, obs) -> np.ndarray:
        """Levels ``(n, n_axles)`` in -3..3 from the graph (a gated graph carries its state from cycle to cycle)."""
        o = self.observe(obs)
        if not self.gated:
            (lv,) = self.session.run([LEVELS], {INPUT: o})
        else:
            from .layout import raw_of

            if self.gate_state is None:
                self.gate_state = gate_reset_state(self.n, self.n_axles)
            names = [LEVELS, *(f"{s}_out" for s in GATE_STATE)]
            lv, *st = self.session.run(names, self.feeds(o, raw_of(obs), self.gate_state))
            self.gate_state = dict(zip(GATE_STATE, st))
        return np.asarray(lv, dtype=np.int64).reshape(self.n, self.n_axles)


def gate_reset_state(n: int, n_axles: int) -> dict[str, np.ndarray]:
    """The gate state of ``n`` vehicles after a reset (every axle passive, no previous cycle)."""
    return {
        "gate_active": np.zeros((n, n_axles), dtype=bool),
        "gate_quiet": np.zeros((n, n_axles)),
        "gate_t": np.zeros((n, 1)),
        "gate_started": np.zeros((n, 1), dtype=bool),
    }


def load_onnx_policy(path: str | Path) -> OnnxPolicy:
    """The controller of the exported policy ``path`` (``evaluate.py --policy x.onnx``); ``ValueError`` when unfit."""
    import envs
    from envs.rl.episodes import EpisodeBatch

    p = Path(path)
    blob, meta, _ = read_onnx(p)
    if meta["wsp.env_id"] not in envs.ENV_IDS:
        raise ValueError(f"{p}: metadata 'wsp.env_id' = {meta['wsp.env_id']!r}: expected one of {sorted(envs.ENV_IDS)}")
    n, hist = int(meta["wsp.n_axles"]), int(meta["wsp.history"])
    try:
        core = EpisodeBatch(1, preset=meta["wsp.preset"], obs_mode="ecu", history=hist)
    except Exception as e:
        raise ValueError(
            f"{p}: metadata 'wsp.preset' {meta['wsp.preset']!r}, 'wsp.history' {hist}: {type(e).__name__}: {e}"
        ) from None
    if core.n_axles != n:
        raise ValueError(f"{p}: metadata 'wsp.n_axles' = {n}, but preset {meta['wsp.preset']!r} has {core.n_axles}")
    try:
        v_scale = float(meta["wsp.v_scale_mps"])
    except ValueError:
        raise ValueError(f"{p}: metadata 'wsp.v_scale_mps' = {meta['wsp.v_scale_mps']!r}: expected a number") from None
    if v_scale != core.v_scale:
        raise ValueError(
            f"{p}: metadata 'wsp.v_scale_mps' = {v_scale!r}, but preset {meta['wsp.preset']!r} "
            f"scales speeds by {core.v_scale!r}: exported for another vehicle model"
        )
    algo = meta["wsp.algo"]
    record = {
        "env_id": meta["wsp.env_id"],
        "preset": meta["wsp.preset"],
        "n_axles": n,
        "history": hist,
        "algo": algo,
        "continuous": algo == "sac",
    }
    try:
        sess = session(blob)
    except Exception as e:
        raise ValueError(f"{p}: onnxruntime cannot run it ({type(e).__name__}: {str(e)[:200]})") from None
    return OnnxPolicy(sess, record, meta, name=p.stem, v_scale=core.v_scale)


__all__ = [
    "GATE_STATE",
    "INPUT",
    "LEVELS",
    "NET_LEVELS",
    "OnnxPolicy",
    "RAW",
    "REQUIRED_META",
    "export_onnx",
    "gate_reset_state",
    "load_onnx_policy",
    "metadata",
    "network_description",
    "read_onnx",
    "session",
]
