"""The policy to export: a trained model loaded from data, taken apart into what every artefact computes.

:func:`load_source` resolves ``POLICY`` (a run folder, its ``model.zip``, or a
folder under ``policies/``), loads it as :func:`agents.policy.load_policy`
does (no unpickling unless ``trust_pickle``) and reads off:

- the normalisation ``clip((obs - mean) / std, +-clip_obs)`` in float64 (``std = sqrt(var + epsilon)``), or none;
- the network (:attr:`Source.network`): ``"mlp"``, SB3's ``MlpPolicy``, whose
  dense layers map the whole (normalised) observation to the outputs, or
  ``"axle_shared"``, :class:`agents.axle_shared.AxleSharedPolicy`, whose dense
  layers are one MLP applied to every axle (:func:`axle_index`,
  :func:`vehicle_index`, :func:`axle_shared_forward`);
- the dense layers (float32 ``W`` as torch stores it, ``(out, in)``, and ``b``), each with its activation;
- the head: ``argmax`` (PPO: 7 logits per axle, level = index - 3) or
  ``squash`` (SAC: ``u = tanh(mu)``, SB3's unscaling, then the continuous
  wrapper's bins, level = ``rint(3 (u + 1))`` - 3);
- the activation gate, where the folder has ``gate.json`` (:mod:`agents.gated`,
  read by its :func:`agents.gated.load_gate`): its four constants, which every
  export applies after the network as :class:`agents.gated.GatedPolicy` does
  (:mod:`agents.export.gate`).

The axle-shared network, as the export reads it (``H`` history blocks of
``B = 6 n + 3`` entries, ``F = 6 H``, ``G = 3 H``): axle ``i``'s own features are
the entries ``j B + f n + i`` (block ``j``, feature ``f`` of
:data:`envs.rl.observation.N_AXLE_FEATURES`), in the order ``6 j + f``; the
vehicle's are ``j B + 6 n + g``, in the order ``3 j + g``.  Each axle's MLP
input is ``[own (F), mean (F), max (F), min (F) over the axles, vehicle (G)]``
(``27 H`` values); its 7 outputs are the axle's logits, axle-major as SB3
orders ``MultiDiscrete`` (``action_net`` is the identity).  No weight depends
on the axle count.  :func:`load_source` checks this reading against the torch
policy's own forward pass on random inputs and refuses a policy it does not
reproduce (a changed definition of the class).

Only what SB3's ``MlpPolicy`` and the axle-shared policy build is accepted
(``Linear`` with ``Tanh`` or ``ReLU``, a flattening feature extractor);
anything else raises ``ValueError``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..gated import GATE_FILE, GatedPolicy, GateParams
from ..policy import SB3Policy, load_policy, model_path
from .layout import margins  # noqa: F401  (re-exported: agents.export.source.margins)

FORMAT = "wsp-policy/1"  # the metadata's format version
ACTIVATIONS = ("tanh", "relu")
NETWORKS = ("mlp", "axle_shared")
POOLS = ("mean", "max", "min")  # the axle-shared input's pooled features over the axles, in order
N_AXLE_FEATURES, N_VEHICLE_FEATURES = 6, 3  # per block (envs.rl.observation.N_AXLE_FEATURES, N_GLOBAL_FEATURES)


@dataclass
class Layer:
    """``y = act(W x + b)``: ``weight`` float32 ``(out, in)``, ``bias`` float32 ``(out,)``, ``activation`` or None."""

    weight: np.ndarray
    bias: np.ndarray
    activation: str | None = None

    @property
    def n_in(self) -> int:
        """Inputs."""
        return int(self.weight.shape[1])

    @property
    def n_out(self) -> int:
        """Outputs."""
        return int(self.weight.shape[0])


@dataclass
class Source:
    """A loaded policy and the parts every export computes (see the module docstring)."""

    ctrl: SB3Policy
    record: dict
    model_file: Path
    layers: list[Layer]
    head: str  # "argmax" (PPO) or "squash" (SAC)
    mean: np.ndarray | None  # float64 (obs_size,), None without normalisation
    std: np.ndarray | None
    clip_obs: float | None
    v_scale: float  # [m/s] V_s of the preset
    ecu_cycle_s: float  # [s]
    meta: dict = field(default_factory=dict)
    gate: GateParams | None = None  # the activation gate of gate.json, or None
    gate_file: Path | None = None
    network: str = "mlp"  # "mlp" (SB3's MlpPolicy) or "axle_shared" (one MLP per axle; see the module docstring)
    cache: dict = field(default_factory=dict, repr=False)  # computed once per source (the gate's check)

    @property
    def shared(self) -> bool:
        """Whether the network is the axle-shared one (:attr:`layers` applied to each axle)."""
        return self.network == "axle_shared"

    @property
    def axle_features(self) -> int:
        """Axle-shared: an axle's own features, ``6 H`` (also the width of each pooled part)."""
        return N_AXLE_FEATURES * self.history

    @property
    def vehicle_features(self) -> int:
        """Axle-shared: the vehicle's features, ``3 H``."""
        return N_VEHICLE_FEATURES * self.history

    @property
    def net_passes(self) -> int:
        """How often :attr:`layers` run per cycle: once (MLP), once per axle (axle-shared)."""
        return self.n_axles if self.shared else 1

    @property
    def gated(self) -> bool:
        """Whether the policy runs inside its activation gate."""
        return self.gate is not None

    def controller(self):
        """The Python controller the exports must equal: the policy, inside its gate where it has one."""
        return self.ctrl if self.gate is None else GatedPolicy(self.ctrl, self.gate, name=self.ctrl.name)

    @property
    def n_axles(self) -> int:
        """Axles of the vehicle."""
        return int(self.record["n_axles"])

    @property
    def history(self) -> int:
        """Blocks in the observation."""
        return int(self.record["history"])

    @property
    def block_size(self) -> int:
        """Values per block: ``6 n + 3``."""
        return 6 * self.n_axles + 3

    @property
    def raw_size(self) -> int:
        """Raw ECU signals per cycle: ``4 n + 3``."""
        return 4 * self.n_axles + 3

    @property
    def obs_size(self) -> int:
        """Values of the observation: ``history`` blocks."""
        return self.history * self.block_size

    @property
    def out_size(self) -> int:
        """Network outputs: 7 logits per axle (argmax) or one action per axle (squash)."""
        return 7 * self.n_axles if self.head == "argmax" else self.n_axles

    def macs(self) -> int:
        """Multiply-accumulates of one forward pass (axle-shared: the MLP once per axle)."""
        return self.net_passes * sum(layer.n_in * layer.n_out for layer in self.layers)

    def tanh_count(self) -> int:
        """``tanhf`` calls of one forward pass (the network's activations, and SAC's squashing)."""
        hidden = sum(layer.n_out for layer in self.layers if layer.activation == "tanh")
        return self.net_passes * hidden + (self.n_axles if self.head == "squash" else 0)

    def pool_ops(self) -> int:
        """Axle-shared: additions, comparisons and divisions of the pooling per cycle (0 for an MLP)."""
        return 0 if not self.shared else self.axle_features * (3 * (self.n_axles - 1) + 1)

    def torch_net_out(self, obs: np.ndarray) -> np.ndarray:
        """The torch policy's outputs on raw observations ``obs`` (n, obs_size): logits (PPO) or ``tanh(mu)`` (SAC).

        Normalised as the controller normalises, then the SB3 modules
        themselves: an independent path from the export's.
        """
        import torch

        o = obs if self.ctrl.vecnormalize is None else self.ctrl.vecnormalize.normalize_obs(obs)
        pol = self.ctrl.policy
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(o, dtype=np.float32))
            if self.head == "argmax":
                feat = pol.extract_features(x, pol.pi_features_extractor)
                y = pol.action_net(pol.mlp_extractor.forward_actor(feat))
            else:
                y = pol.actor(x, deterministic=True)
        return y.numpy()

    def torch_levels(self, obs: np.ndarray) -> np.ndarray:
        """The levels ``(n, n_axles)`` of the native controller's path (normalise, SB3 ``predict``, level map)."""
        from ..policy import continuous_levels

        o = obs if self.ctrl.vecnormalize is None else self.ctrl.vecnormalize.normalize_obs(obs)
        action, _ = self.ctrl.model.predict(o, deterministic=True)
        idx = continuous_levels(action) if self.head == "squash" else np.asarray(action, dtype=np.int64)
        return idx.reshape(len(obs), self.n_axles) - 3


def _layers(seq, where: str) -> list[Layer]:
    """Dense layers of a torch ``Sequential`` of ``Linear``, ``Tanh`` and ``ReLU``."""
    import torch.nn as nn

    out: list[Layer] = []
    for m in seq:
        if isinstance(m, nn.Linear):
            w = m.weight.detach().cpu().numpy().astype(np.float32)
            b = (m.bias.detach().cpu().numpy() if m.bias is not None else np.zeros(w.shape[0])).astype(np.float32)
            out.append(Layer(np.ascontiguousarray(w), np.ascontiguousarray(b)))
        elif isinstance(m, (nn.Tanh, nn.ReLU)):
            if not out or out[-1].activation is not None:
                raise ValueError(f"{where}: an activation {type(m).__name__} that follows no linear layer")
            out[-1].activation = "tanh" if isinstance(m, nn.Tanh) else "relu"
        else:
            raise ValueError(
                f"{where}: a layer {type(m).__name__}, which the export does not know "
                "(SB3's MlpPolicy: Linear with Tanh or ReLU)"
            )
    return out


def axle_index(n_axles: int, history: int) -> np.ndarray:
    """``(n, 6 H)`` int64: the observation entry of each axle's own features (see the module docstring)."""
    B = N_AXLE_FEATURES * n_axles + N_VEHICLE_FEATURES
    j, f, i = np.meshgrid(np.arange(history), np.arange(N_AXLE_FEATURES), np.arange(n_axles), indexing="ij")
    return np.ascontiguousarray((j * B + f * n_axles + i).reshape(-1, n_axles).T.astype(np.int64))


def vehicle_index(n_axles: int, history: int) -> np.ndarray:
    """``(3 H,)`` int64: the observation entry of each vehicle feature (see the module docstring)."""
    B = N_AXLE_FEATURES * n_axles + N_VEHICLE_FEATURES
    j, g = np.meshgrid(np.arange(history), np.arange(N_VEHICLE_FEATURES), indexing="ij")
    return (j * B + N_AXLE_FEATURES * n_axles + g).ravel().astype(np.int64)


def axle_inputs(x: np.ndarray, n_axles: int, history: int) -> np.ndarray:
    """``(batch, n, 27 H)``: each axle's MLP input of normalised observations ``x`` ``(batch, H (6 n + 3))``."""
    per = x[:, axle_index(n_axles, history)]
    veh = x[:, vehicle_index(n_axles, history)]
    pooled = np.concatenate([per.mean(axis=1), per.max(axis=1), per.min(axis=1)], axis=1)
    return np.concatenate([per, np.repeat(pooled[:, None], n_axles, 1), np.repeat(veh[:, None], n_axles, 1)], axis=2)


def _dense_forward(layers: list[Layer], x: np.ndarray) -> np.ndarray:
    for layer in layers:
        x = x @ layer.weight.T.astype(np.float64) + layer.bias
        if layer.activation == "tanh":
            x = np.tanh(x)
        elif layer.activation == "relu":
            x = np.maximum(x, 0.0)
    return x


def axle_shared_forward(layers: list[Layer], x: np.ndarray, n_axles: int, history: int) -> np.ndarray:
    """The export's reading of the axle-shared network, in float64: logits ``(batch, 7 n)`` of normalised ``x``."""
    inp = axle_inputs(np.asarray(x, dtype=np.float64), n_axles, history)
    return _dense_forward(layers, inp).reshape(len(x), -1)


def _shared_layers(pol, n: int, H: int, where: str) -> list[Layer]:
    """The per-axle MLP of an axle-shared policy, checked against the policy's own forward pass."""
    import torch
    import torch.nn as nn

    ext = pol.mlp_extractor
    if not isinstance(pol.action_net, nn.Identity):
        raise ValueError(
            f"{where}: an axle-shared policy whose action_net is {type(pol.action_net).__name__}; "
            "the export takes the identity (the per-axle MLP gives the logits)"
        )
    if (int(getattr(ext, "n", -1)), int(getattr(ext, "H", -1))) != (n, H):
        raise ValueError(
            f"{where}: an axle-shared network for {getattr(ext, 'n', '?')} axles and history "
            f"{getattr(ext, 'H', '?')}; its env.json has {n} axles, history {H}"
        )
    layers = _layers(ext.policy_net, where)
    F, G = N_AXLE_FEATURES * H, N_VEHICLE_FEATURES * H
    if layers[0].n_in != 4 * F + G or layers[-1].n_out != 7:
        raise ValueError(
            f"{where}: the per-axle network maps {layers[0].n_in} inputs to {layers[-1].n_out} outputs; "
            f"the export reads an axle-shared network of {4 * F + G} inputs (own, mean, max and min "
            f"over the axles: {F} each; vehicle: {G}) and 7 logits"
        )
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, 1.5, size=(64, H * (N_AXLE_FEATURES * n + N_VEHICLE_FEATURES))).astype(np.float32)
    with torch.no_grad():
        ref = pol.action_net(ext.forward_actor(torch.as_tensor(x))).numpy().astype(np.float64)
    got = axle_shared_forward(layers, x, n, H)
    if ref.shape != got.shape or not np.allclose(got, ref, rtol=0.0, atol=1e-4):
        err = float(np.max(np.abs(got - ref))) if ref.shape == got.shape else float("inf")
        raise ValueError(
            f"{where}: the axle-shared policy's forward pass is not the network the export reads "
            f"(per axle: own, mean, max, min, vehicle features, then the MLP; largest difference "
            f"{err:.3g}): agents.export does not know this version of the class"
        )
    return layers


def _check_extractor(ext, where: str) -> None:
    from stable_baselines3.common.torch_layers import FlattenExtractor

    if type(ext) is not FlattenExtractor:
        raise ValueError(f"{where}: feature extractor {type(ext).__name__}; the export takes SB3's FlattenExtractor")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_source(policy: str | Path, trust_pickle: bool = False) -> Source:
    """The :class:`Source` of ``policy`` (a run folder, its ``model.zip``, a folder under ``policies/``)."""
    from envs.rl.episodes import EpisodeBatch

    from .gate import read_gate

    zp = model_path(policy)
    gate = read_gate(zp.parent)  # first: a gate.json that does not fit is refused before the model is read
    ctrl = load_policy(zp, trust_pickle=trust_pickle)
    rec = ctrl.record
    pol = ctrl.policy
    where = str(zp)
    from ..axle_shared import AxleSharedPolicy

    n = int(rec["n_axles"])
    network = "mlp"
    if rec["algo"] == "ppo" and isinstance(pol, AxleSharedPolicy):
        _check_extractor(pol.pi_features_extractor, where)
        layers = _shared_layers(pol, n, int(rec["history"]), where)
        head, network = "argmax", "axle_shared"
    elif rec["algo"] == "ppo":
        _check_extractor(pol.pi_features_extractor, where)
        layers = _layers(pol.mlp_extractor.policy_net, where) + _layers([pol.action_net], where)
        head = "argmax"
    else:
        actor = pol.actor
        _check_extractor(actor.features_extractor, where)
        if getattr(actor, "use_sde", False):
            raise ValueError(f"{where}: an actor with gSDE; the export takes use_sde=False")
        layers = _layers(actor.latent_pi, where) + _layers([actor.mu], where)
        head = "squash"
    core = EpisodeBatch(1, preset=rec["preset"], obs_mode="ecu", history=int(rec["history"]))
    d = int(core.obs.shape[1])
    if network == "mlp" and (layers[0].n_in != d or layers[-1].n_out != (7 * n if head == "argmax" else n)):
        raise ValueError(
            f"{where}: the network maps {layers[0].n_in} inputs to {layers[-1].n_out} outputs; "
            f"the env of its env.json has {d} inputs and {n} axles"
        )
    if layers[-1].activation is not None:
        raise ValueError(f"{where}: the output layer has an activation {layers[-1].activation}")
    for k, layer in enumerate(layers):
        if not (np.all(np.isfinite(layer.weight)) and np.all(np.isfinite(layer.bias))):
            raise ValueError(f"{where}: layer {k} holds weights that are not finite")
    vn = ctrl.vecnormalize
    mean = std = clip = None
    if vn is not None:
        mean = np.asarray(vn.mean, dtype=np.float64)
        std = np.sqrt(np.asarray(vn.var, dtype=np.float64) + float(vn.epsilon))  # what normalize_obs divides by
        clip = float(vn.clip_obs)
    from ..policy import git_commit

    run_dir = zp.parent
    meta = {
        "source_run": run_dir.name,
        "source_model": str(zp),
        "source_model_sha256": _sha256(zp),
        "source_commit": str(rec.get("commit", "unknown")),
        "export_commit": git_commit(),
    }
    gate_file = None
    if gate is not None:
        gate_file = run_dir / GATE_FILE
        meta["source_gate_sha256"] = _sha256(gate_file)
    return Source(
        ctrl=ctrl,
        record=rec,
        model_file=zp,
        layers=layers,
        head=head,
        mean=mean,
        std=std,
        clip_obs=clip,
        v_scale=float(core.v_scale),
        ecu_cycle_s=float(core.T_c),
        meta=meta,
        gate=gate,
        gate_file=gate_file,
        network=network,
    )


def random_observations(src: Source, n: int, seed: int = 0) -> np.ndarray:
    """``n`` observations (float32) drawn uniformly within the env's bounds; levels and phases on their grid."""
    from envs.rl.observation import bounds

    lo, hi = bounds(src.n_axles, src.history, False)
    rng = np.random.default_rng(seed)
    obs = rng.uniform(lo, hi, size=(n, lo.size)).astype(np.float32)
    B, na = src.block_size, src.n_axles
    for j in range(src.history):
        obs[:, j * B + 4 * na : j * B + 5 * na] = rng.integers(-3, 4, size=(n, na)) / 3.0
        obs[:, j * B + 5 * na : j * B + 6 * na] = rng.integers(0, 3, size=(n, na)) / 2.0
    return obs


def compare(
    levels: np.ndarray, ref_levels: np.ndarray, net_out: np.ndarray, ref_out: np.ndarray, head: str, near: float = 1e-5
) -> dict:
    """Parity figures of an implementation against the torch policy on the same observations.

    ``mismatches``: levels that differ; ``unexplained``: those whose torch
    decision margin (:func:`margins`) exceeds ``near`` (a real difference, not
    a near-tie); ``max_abs_out``: the largest difference of the network outputs; ``max_rel_out``: the
    largest difference relative to the size of that observation's outputs, ``|d| / max(1, max_j |y_j|)``
    with ``y`` the torch outputs of the observation.  Float32 sums in another order round by some ulps
    of the terms they add, which are of the size of the largest logits, not of the one they make, so a
    network with logits near 17 differs by about 2e-5 with no real difference; where every output is
    within 1 it is the absolute difference.
    """
    lv, ref = np.asarray(levels, dtype=np.int64), np.asarray(ref_levels, dtype=np.int64)
    m = margins(ref_out, head)
    bad = lv != ref
    y, y_ref = np.asarray(net_out, np.float64), np.asarray(ref_out, np.float64)
    d = np.abs(y - y_ref)
    return {
        "observations": int(len(ref)),
        "decisions": int(ref.size),
        "mismatches": int(bad.sum()),
        "unexplained": int((bad & (m > near)).sum()),
        "max_abs_out": float(np.max(d)),
        "max_rel_out": float(
            np.max(d / np.maximum(1.0, np.abs(y_ref).max(axis=tuple(range(1, y_ref.ndim)), keepdims=True)))
        ),
        "min_margin": float(m.min()),
    }


def project_version() -> str:
    """The version of the installed package (``wsp-gym``)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("wsp-gym")
    except PackageNotFoundError:
        return "unknown"


__all__ = [
    "ACTIVATIONS",
    "FORMAT",
    "NETWORKS",
    "POOLS",
    "Layer",
    "Source",
    "axle_index",
    "axle_inputs",
    "axle_shared_forward",
    "compare",
    "load_source",
    "margins",
    "project_version",
    "random_observations",
    "vehicle_index",
]
