"""The ONNX export of a policy, and the ONNX policy as a suite controller (onnxruntime).

The graph takes ``obs`` (float32, ``(batch, H (6 n + 3))``: the env's ``ecu``
observation with its ``H`` history blocks, before normalisation) and returns
``levels`` (int8, ``(batch, n)``, -3..3) and the network's output (``logits``,
float32 ``(batch, 7 n)``, for PPO; ``action``, float32 ``(batch, n)``, the
squashed mean in [-1, 1], for SAC).  Everything between is in the graph:

- normalisation in float64, as SB3 computes it: ``clip((obs - mean) / std, +-clip_obs)``, rounded to float32;
- the actor network (float32), exported by ``torch.onnx.export`` from the SB3 modules themselves;
- PPO: ``argmax`` over each axle's 7 logits, level = index - 3;
  SAC: SB3's unscaling of ``u`` in float32 (``-1 + 0.5 (u + 1) 2``), then the continuous wrapper's
  ``rint(3 (x + 1))`` in float64, clipped to 0..6, level = index - 3.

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
from .layout import obs_entries
from .source import FORMAT, Source, project_version

OPSET = 17
INPUT = "obs"
LEVELS = "levels"
REQUIRED_META = ("wsp.format", "wsp.env_id", "wsp.preset", "wsp.algo", "wsp.n_axles", "wsp.history",
                 "wsp.obs_size", "wsp.ecu_cycle_s", "wsp.v_scale_mps", "wsp.obs_layout", "wsp.net_output",
                 "wsp.project_version", "wsp.source_run", "wsp.source_model_sha256", "wsp.source_commit")


def _module(src: Source):
    """The torch module the graph is exported from (normalisation, network, head; see the module docstring)."""
    import torch
    import torch.nn as nn

    pol = src.ctrl.policy
    if src.head == "argmax":
        net = nn.Sequential(pol.mlp_extractor.policy_net, pol.action_net)
    else:
        net = nn.Sequential(pol.actor.latent_pi, pol.actor.mu, nn.Tanh())
    n = src.n_axles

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
        "wsp.env_id": str(rec["env_id"]), "wsp.preset": str(rec["preset"]), "wsp.algo": str(rec["algo"]),
        "wsp.n_axles": str(src.n_axles), "wsp.history": str(src.history), "wsp.obs_size": str(src.obs_size),
        "wsp.normalize": json.dumps(src.mean is not None),
        "wsp.ecu_cycle_s": repr(src.ecu_cycle_s), "wsp.v_scale_mps": repr(src.v_scale),
        "wsp.obs_layout": json.dumps(obs_entries(src.n_axles, src.history, src.v_scale)),
        "wsp.net_output": json.dumps({"name": out_name, "head": src.head,
                                      "levels": "int8, one per axle, -3..3 (U3..P3)"}),
        "wsp.project_version": project_version(),
        **{f"wsp.{k}": str(v) for k, v in src.meta.items()},
    }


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
        torch.onnx.export(mod, (dummy,), buf, dynamo=False, opset_version=OPSET, input_names=[INPUT],
                          output_names=[LEVELS, out_name], do_constant_folding=True,
                          dynamic_axes={INPUT: {0: "batch"}, LEVELS: {0: "batch"}, out_name: {0: "batch"}})
    model = onnx.load_from_string(buf.getvalue())
    model.producer_name = "wsp-gym agents.export"
    model.producer_version = project_version()
    model.doc_string = (f"WSP policy {src.meta.get('source_run', '')}: env '{src.record['env_id']}' "
                        f"({src.n_axles} axles, history {src.history}); input '{INPUT}' is the env's ecu "
                        f"observation before normalisation, output '{LEVELS}' one level per axle (-3..3)")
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
        raise ValueError(f"{p}: uses operators outside the standard ONNX domain ({sorted(domains - {''})}); "
                         "an exported policy has only standard operators")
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
        raise ValueError(f"{p}: metadata 'wsp.obs_size' = {size}, but {hist} blocks of {n} axles are "
                         f"{hist * (6 * n + 3)} values")
    if len(ins) != 1 or ins[0].name != INPUT:
        raise ValueError(f"{p}: inputs {[i.name for i in ins]}: expected one input {INPUT!r}")
    dims = [d.dim_value if d.HasField("dim_value") else None for d in ins[0].type.tensor_type.shape.dim]
    if len(dims) != 2 or dims[1] != size:
        raise ValueError(f"{p}: input {INPUT!r} of shape {dims}: expected (batch, {size}) as its metadata says")
    if LEVELS not in outs:
        raise ValueError(f"{p}: outputs {outs}: expected {LEVELS!r}")
    try:
        layout = json.loads(meta["wsp.obs_layout"])
    except ValueError:
        raise ValueError(f"{p}: metadata 'wsp.obs_layout' is not JSON") from None
    if not (isinstance(layout, list) and len(layout) == size):
        raise ValueError(f"{p}: metadata 'wsp.obs_layout' names {len(layout) if isinstance(layout, list) else 0} "
                         f"entries, expected {size}")
    return blob, meta, model


class OnnxPolicy(EnvObsController):
    """An exported ONNX policy acting on ECU observations (build it with :func:`load_onnx_policy`)."""

    def __init__(self, sess, record: dict, meta: dict, name: str, v_scale: float):
        super().__init__(record, name, v_scale)
        self.session = sess
        self.meta = meta
        self.out_name = json.loads(meta["wsp.net_output"]).get("name", "logits")

    def run(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(levels, network output)`` of env observations ``obs`` (n, obs_size) float32."""
        lv, y = self.session.run([LEVELS, self.out_name], {INPUT: np.ascontiguousarray(obs, dtype=np.float32)})
        return lv, y

    def act(self, obs) -> np.ndarray:
        """Levels ``(n, n_axles)`` in -3..3 from the graph."""
        o = self.observe(obs)
        (lv,) = self.session.run([LEVELS], {INPUT: o})
        return np.asarray(lv, dtype=np.int64).reshape(self.n, self.n_axles)


def load_onnx_policy(path: str | Path) -> OnnxPolicy:
    """The controller of the exported policy ``path`` (``evaluate.py --policy x.onnx``); ``ValueError`` when unfit."""
    import envs
    from envs.batch import EpisodeBatch

    p = Path(path)
    blob, meta, _ = read_onnx(p)
    if meta["wsp.env_id"] not in envs.ENV_IDS:
        raise ValueError(f"{p}: metadata 'wsp.env_id' = {meta['wsp.env_id']!r}: expected one of {sorted(envs.ENV_IDS)}")
    n, hist = int(meta["wsp.n_axles"]), int(meta["wsp.history"])
    try:
        core = EpisodeBatch(1, preset=meta["wsp.preset"], obs_mode="ecu", history=hist)
    except Exception as e:
        raise ValueError(f"{p}: metadata 'wsp.preset' {meta['wsp.preset']!r}, 'wsp.history' {hist}: "
                         f"{type(e).__name__}: {e}") from None
    if core.n_axles != n:
        raise ValueError(f"{p}: metadata 'wsp.n_axles' = {n}, but preset {meta['wsp.preset']!r} has {core.n_axles}")
    try:
        v_scale = float(meta["wsp.v_scale_mps"])
    except ValueError:
        raise ValueError(f"{p}: metadata 'wsp.v_scale_mps' = {meta['wsp.v_scale_mps']!r}: expected a number") from None
    if v_scale != core.v_scale:
        raise ValueError(f"{p}: metadata 'wsp.v_scale_mps' = {v_scale!r}, but preset {meta['wsp.preset']!r} "
                         f"scales speeds by {core.v_scale!r}: exported for another vehicle model")
    algo = meta["wsp.algo"]
    record = {"env_id": meta["wsp.env_id"], "preset": meta["wsp.preset"], "n_axles": n, "history": hist,
              "algo": algo, "continuous": algo == "sac"}
    try:
        sess = session(blob)
    except Exception as e:
        raise ValueError(f"{p}: onnxruntime cannot run it ({type(e).__name__}: {str(e)[:200]})") from None
    return OnnxPolicy(sess, record, meta, name=p.stem, v_scale=core.v_scale)


__all__ = ["INPUT", "LEVELS", "OnnxPolicy", "REQUIRED_META", "export_onnx", "load_onnx_policy", "metadata",
           "read_onnx", "session"]
