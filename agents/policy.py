"""A model trained by ``train.py`` as a :class:`envs.model.ecu.Controller` (``evaluate.py --policy PATH``).

:func:`load_policy` takes a run folder or its ``model.zip`` and reads, from
data only (nothing in the files is run):

- ``env.json`` (written by :func:`agents.train.train`, see :func:`env_record`):
  the env the model was trained on: ``env_id``, ``preset``, ``obs_mode``,
  ``history``, ``n_axles``, ``algo``, ``continuous``, ``normalize``.  A run
  folder of an older ``train.py`` has no ``env.json``; its ``config.yaml``
  (``env_id``, ``algo``, ``normalize``, ``env_kwargs``) is resolved instead;
- ``model.zip`` through :mod:`agents.safe_zip`: its JSON ``data`` record
  (policy class and ``policy_kwargs``) and the weights of ``policy.pth``
  (``torch.load(weights_only=True)``); the SB3 policy is rebuilt from the
  spaces of ``env.json`` and those settings, and the weights must fit it
  exactly;
- ``vecnormalize.json`` when ``normalize`` is true (:func:`vecnormalize_record`):
  the observation statistics, applied as SB3's ``VecNormalize.normalize_obs``
  applies them (:class:`ObsNormalizer`, never updated).

A file that can be read only by unpickling it (a ``data`` pickle that refers
to anything but arrays, spaces and SB3's own classes, a ``.pth`` that holds
more than tensors, ``policy_kwargs`` that JSON cannot hold, a run folder with
only ``vecnormalize.pkl``) is refused unless ``trust_pickle=True``
(``evaluate.py --trust-pickle``), which loads the zip with SB3's ``load`` and
unpickles ``vecnormalize.pkl``: that runs code stored in the files.

Every ECU cycle the controller turns the suite's :class:`envs.model.ecu.EcuObs`
into exactly the env's observation: it passes the ECU fields to
:func:`envs.rl.observation.write_obs_ecu`, which runs the same block code as the
env's :func:`envs.rl.observation.write_obs` (history blocks shifted, newest first,
all filled with the onset view at a run's first cycle), so the scaling, clipping
and history are the env's code, not a copy of it.  It then normalises, runs the
policy deterministically and maps the action back to levels: ``MultiDiscrete``
index ``k + 3`` is level ``k``; SAC's ``Box(-1, 1)`` goes through
:func:`envs.rl.sb3_vec.continuous_to_index`, the mapping its training wrapper used.

Anything that does not fit (no ``env.json``, a missing or wrong field, an
``obs_mode="privileged"`` model, which needs values no ECU has, weights of
another observation or action size than the recorded env's, missing
normalisation statistics, a file that is not an SB3 zip) raises
``ValueError`` naming the file and the field.
"""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np

from envs.model.ecu import Controller, EcuObs
from envs.rl.observation import obs_size, write_obs_ecu

ENV_FILE = "env.json"
LEGACY_FILE = "config.yaml"
VECNORM_FILE = "vecnormalize.pkl"  # SB3's pickle: read only with trust_pickle
VECNORM_JSON = "vecnormalize.json"  # the same statistics as data (vecnormalize_record)
MODEL_FILE = "model.zip"
ALGOS = ("ppo", "sac")
_FIELDS = {
    "env_id": str,
    "preset": str,
    "obs_mode": str,
    "history": int,
    "n_axles": int,
    "algo": str,
    "continuous": bool,
    "normalize": bool,
}


def env_record(env_id: str, algo: str, env_kwargs: dict | None, normalize: bool) -> dict:
    """What ``env.json`` holds: the env ``env_id`` with ``env_kwargs`` as built (its resolved preset, obs_mode, ...).

    The env itself is made (``gymnasium.make``), so defaults and checks are the env's own.
    """
    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids)

    env = gym.make(env_id, **(env_kwargs or {}))
    try:
        core = env.unwrapped.core
        rec = {
            "env_id": env_id,
            "preset": core.preset,
            "obs_mode": core.obs_mode,
            "history": int(core.history),
            "n_axles": int(core.n_axles),
            "algo": algo,
            "continuous": algo == "sac",
            "normalize": bool(normalize),
            "obs_size": int(env.observation_space.shape[0]),
        }
    finally:
        env.close()
    rec["env_kwargs"] = json.loads(json.dumps(env_kwargs or {}, default=str))
    return rec


def _json_object(path: Path, fields: str) -> dict:
    """The JSON object in ``path``; ``ValueError`` naming the file when it is unreadable or holds no object."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot be read as JSON ({e})") from None
    if not isinstance(rec, dict):
        raise ValueError(f"{path}: expected a JSON object with {fields}")
    return rec


def read_env_record(model_path: str | Path) -> tuple[dict, Path]:
    """The checked env record of the model at ``model_path`` and the file it came from (see the module docstring)."""
    folder = Path(model_path).parent
    path = folder / ENV_FILE
    if path.is_file():
        rec = _json_object(path, f"the fields {sorted(_FIELDS)}")
    elif (folder / LEGACY_FILE).is_file():
        path = folder / LEGACY_FILE
        rec = _from_legacy(path)
    else:
        raise ValueError(
            f"{path}: missing; a model needs the env it was trained on beside it "
            f"(train.py writes {ENV_FILE} into the run folder next to model.zip)"
        )
    for key, typ in _FIELDS.items():
        if key not in rec:
            raise ValueError(f"{path}: field {key!r} is missing")
        val = rec[key]
        if not isinstance(val, typ) or (typ is int and isinstance(val, bool)):
            raise ValueError(f"{path}: field {key!r} = {val!r}: expected {typ.__name__}")
    if rec["algo"] not in ALGOS:
        raise ValueError(f"{path}: field 'algo' = {rec['algo']!r}: expected one of {list(ALGOS)}")
    if rec["continuous"] != (rec["algo"] == "sac"):
        raise ValueError(
            f"{path}: field 'continuous' = {rec['continuous']}: {rec['algo']} is trained "
            f"{'on the continuous wrapper' if rec['algo'] == 'sac' else 'on MultiDiscrete levels'}"
        )
    if rec["obs_mode"] == "privileged":
        raise ValueError(
            f"{path}: field 'obs_mode' = 'privileged': the model observes true speeds, slides, "
            "adhesion and pressures, which no ECU has; only obs_mode 'ecu' models can be evaluated"
        )
    if rec["obs_mode"] != "ecu":
        raise ValueError(f"{path}: field 'obs_mode' = {rec['obs_mode']!r}: expected 'ecu'")
    if not 1 <= rec["history"] <= 64:
        raise ValueError(f"{path}: field 'history' = {rec['history']}: expected 1..64")
    return rec, path


def _from_legacy(path: Path) -> dict:
    """The env record of an older run folder, from its ``config.yaml``."""
    import yaml

    try:
        cfg = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ValueError(f"{path}: cannot be read as YAML ({e})") from None
    if not isinstance(cfg, dict):
        raise ValueError(f"{path}: expected a mapping (train.py's config.yaml)")
    for key in ("env_id", "algo"):
        if not isinstance(cfg.get(key), str):
            raise ValueError(f"{path}: field {key!r} is missing (and there is no {ENV_FILE} beside it)")
    kwargs = cfg.get("env_kwargs") or {}
    if not isinstance(kwargs, dict):
        raise ValueError(f"{path}: field 'env_kwargs' = {kwargs!r}: expected a mapping")
    try:
        return env_record(cfg["env_id"], cfg["algo"], kwargs, bool(cfg.get("normalize")))
    except Exception as e:
        raise ValueError(
            f"{path}: the env of 'env_id' {cfg['env_id']!r} with 'env_kwargs' {kwargs!r} "
            f"cannot be built: {type(e).__name__}: {e}"
        ) from None


class EnvObsController(Controller):
    """A controller that acts on the env's observation, built each cycle from the suite's :class:`EcuObs`.

    Subclasses implement :meth:`act` on :meth:`observe`'s output.
    """

    privileged = False

    def __init__(self, record: dict, name: str = "policy", v_scale: float = 1.0):
        self.record = record
        self.name = name
        self.n_axles_model = int(record["n_axles"])
        self.history = int(record["history"])
        self.continuous = bool(record["continuous"])
        self.v_scale = float(v_scale)
        self._obs = None
        self.n = 0

    def reset(self, n: int, n_axles: int, seed: int | None = None) -> None:
        """Start ``n`` runs: the next observation of each fills every history block."""
        if n_axles != self.n_axles_model:
            raise ValueError(
                f"policy {self.name!r} was trained on {self.n_axles_model} axles "
                f"({self.record['preset']!r}), the vehicle has {n_axles}"
            )
        super().reset(n, n_axles, seed)
        self._obs = np.zeros((n, obs_size(n_axles, self.history, False)), dtype=np.float32)
        self._fresh = np.ones(n, dtype=np.bool_)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the runs of ``mask``: their next observation fills every history block."""
        self._fresh[np.asarray(mask, dtype=np.bool_)] = True

    def observe(self, obs: EcuObs) -> np.ndarray:
        """The env's observation ``(n, obs_size)`` float32 of this cycle (advances the history)."""
        if self._obs is None:
            self.reset(obs.n, obs.n_axles)
        if obs.n != self.n or obs.n_axles != self.n_axles:
            raise ValueError(
                f"policy {self.name!r}: an observation of {obs.n} x {obs.n_axles} axles after a reset "
                f"for {self.n} x {self.n_axles}"
            )
        f = np.ascontiguousarray
        write_obs_ecu(
            f(obs.v_ref, float),
            f(obs.v_meas, float),
            f(obs.acc, float),
            f(obs.level, float),
            f(obs.phase, float),
            f(obs.demand, float),
            f(obs.t, float),
            self._fresh,
            self.history,
            self.v_scale,
            self._obs,
        )
        self._fresh[:] = False
        return self._obs.copy()  # the buffer itself holds the history


class SB3Policy(EnvObsController):
    """A trained SB3 policy acting on ECU observations (build it with :func:`load_policy`).

    ``model`` is anything with SB3's ``predict(obs, deterministic=True)``: the
    rebuilt policy (data-only loading) or the SB3 model (``trust_pickle``).
    """

    def __init__(self, model, record: dict, vecnormalize=None, name: str = "policy", v_scale: float = 1.0):
        super().__init__(record, name, v_scale)
        self.model = model
        self.vecnormalize = vecnormalize

    def act(self, obs: EcuObs) -> np.ndarray:
        """Levels ``(n, n_axles)`` in -3..3: the model's deterministic action on the env's observation."""
        o = self.observe(obs)
        if self.vecnormalize is not None:
            o = self.vecnormalize.normalize_obs(o)
        action, _ = self.model.predict(o, deterministic=True)
        idx = continuous_levels(action) if self.continuous else np.asarray(action, dtype=np.int64)
        return idx.reshape(self.n, self.n_axles) - 3

    @property
    def policy(self):
        """The torch policy (an SB3 ``BasePolicy``)."""
        return getattr(self.model, "policy", self.model)


def continuous_levels(action) -> np.ndarray:
    """Level indices 0..6 of SAC's ``Box(-1, 1)`` actions (the continuous wrapper's mapping)."""
    from envs.rl.sb3_vec import continuous_to_index

    return continuous_to_index(action)


class ObsNormalizer:
    """SB3 ``VecNormalize.normalize_obs`` from stored statistics: ``clip((obs - mean) / sqrt(var + eps), +-clip)``.

    Computed in float64 and rounded to float32, as SB3 does, so the result is
    bit for bit SB3's.  ``std`` holds ``sqrt(var + epsilon)`` (float64).
    """

    def __init__(self, mean, var, clip_obs: float, epsilon: float, count: float | None = None):
        self.mean = np.asarray(mean, dtype=np.float64)
        self.var = np.asarray(var, dtype=np.float64)
        self.clip_obs = float(clip_obs)
        self.epsilon = float(epsilon)
        self.count = None if count is None else float(count)
        self.std = np.sqrt(self.var + self.epsilon)

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        """The normalised observation (float32)."""
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs).astype(
            np.float32
        )

    @classmethod
    def of(cls, vecnormalize) -> "ObsNormalizer":
        """The statistics of an SB3 ``VecNormalize`` (or of an :class:`ObsNormalizer`)."""
        if isinstance(vecnormalize, cls):
            return vecnormalize
        rms = vecnormalize.obs_rms
        return cls(rms.mean, rms.var, vecnormalize.clip_obs, vecnormalize.epsilon, float(rms.count))


def vecnormalize_record(vecnormalize) -> dict:
    """What ``vecnormalize.json`` holds: ``mean``, ``var``, ``count``, ``clip_obs``, ``epsilon`` (floats, exact).

    Python's float repr round-trips, so the JSON statistics normalise bit for
    bit as the pickled ``VecNormalize`` does.
    """
    n = ObsNormalizer.of(vecnormalize)
    if not getattr(vecnormalize, "norm_obs", True):
        raise ValueError("VecNormalize with norm_obs=False: no observation statistics to write")
    return {
        "norm_obs": True,
        "shape": list(n.mean.shape),
        "mean": n.mean.tolist(),
        "var": n.var.tolist(),
        "count": n.count,
        "clip_obs": n.clip_obs,
        "epsilon": n.epsilon,
    }


def write_vecnormalize_json(vecnormalize, path: str | Path) -> Path:
    """Write :func:`vecnormalize_record` of ``vecnormalize`` to ``path``."""
    path = Path(path)
    path.write_text(json.dumps(vecnormalize_record(vecnormalize)) + "\n")
    return path


def read_vecnormalize_json(path: str | Path, shape: tuple) -> ObsNormalizer:
    """The checked statistics of ``vecnormalize.json`` at ``path`` for observations of ``shape``."""
    path = Path(path)
    rec = _json_object(path, "mean, var, count, clip_obs, epsilon")
    if rec.get("norm_obs", True) is not True:
        raise ValueError(f"{path}: field 'norm_obs' = {rec.get('norm_obs')!r}: expected true")
    for key in ("mean", "var"):
        val = rec.get(key)
        if not (isinstance(val, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in val)):
            raise ValueError(f"{path}: field {key!r} is missing or not a list of numbers")
        if (len(val),) != tuple(shape):
            raise ValueError(
                f"{path}: observation statistics of shape ({len(val)},) (field {key!r}), expected {tuple(shape)}"
            )
        if not all(math.isfinite(x) for x in val):
            raise ValueError(f"{path}: field {key!r} holds a value that is not finite")
    if any(x < 0 for x in rec["var"]):
        raise ValueError(f"{path}: field 'var' holds a negative variance")
    for key in ("clip_obs", "epsilon"):
        val = rec.get(key)
        if not (isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val) and val > 0):
            raise ValueError(f"{path}: field {key!r} = {val!r}: expected a positive number")
    return ObsNormalizer(rec["mean"], rec["var"], rec["clip_obs"], rec["epsilon"], rec.get("count"))


def model_path(path: str | Path) -> Path:
    """The ``model.zip`` of ``path``: the file itself, or ``model.zip`` in a run folder (or a ``policies/`` folder)."""
    p = Path(path)
    if p.is_dir():
        z = p / MODEL_FILE
        if not z.is_file():
            raise ValueError(
                f"{z}: missing; a policy folder holds {MODEL_FILE} and {ENV_FILE} (the run folder train.py writes)"
            )
        return z
    return p


def spaces_of(rec: dict, core) -> tuple:
    """``(observation_space, action_space)`` of the env recorded in ``rec`` (``core``: its :class:`EpisodeBatch`)."""
    from gymnasium import spaces

    n = rec["n_axles"]
    osp = spaces.Box(core.obs_low, core.obs_high, dtype=np.float32)
    asp = (
        spaces.Box(-1.0, 1.0, (n,), dtype=np.float32)
        if rec["continuous"]
        else spaces.MultiDiscrete(np.full(n, 7, dtype=np.int64))
    )
    return osp, asp


# policy_kwargs a data-only load rebuilds (anything else, e.g. another activation or feature extractor, is refused)
_PLAIN_KWARGS = {
    "ppo": {"net_arch", "ortho_init", "log_std_init", "share_features_extractor", "use_sde", "normalize_images"},
    "sac": {
        "net_arch",
        "log_std_init",
        "n_critics",
        "share_features_extractor",
        "use_sde",
        "clip_mean",
        "normalize_images",
    },
}
_POLICY_CLASS = {
    "ppo": ("stable_baselines3.common.policies", "ActorCriticPolicy"),
    "sac": ("stable_baselines3.sac.policies", "SACPolicy"),
}
# the project's own PPO policy class, rebuilt from data like SB3's (agents/axle_shared.py)
_AXLE_SHARED = ("agents.axle_shared", "AxleSharedPolicy")
_TRUST = "pass --trust-pickle (trust_pickle=True) only for a file you trust: unpickling runs code stored in it"


def _readable(entry, field: str):
    """The readable copy SB3 keeps next to a pickled object's bytes (``entry[field]``, a repr string), or None."""
    if isinstance(entry, dict) and isinstance(entry.get(field), str):
        return entry[field]
    return None


def _policy_from_data(p: Path, rec: dict, rec_path: Path, osp, asp):
    """The SB3 policy of ``model.zip`` ``p`` rebuilt from data (see the module docstring)."""
    import re

    from .safe_zip import NeedsPickle, read_zip

    algo = rec["algo"]
    kind = f"SB3 {algo.upper()}"
    data, state, _ = read_zip(p, kind)
    mod, cls_name = _POLICY_CLASS[algo]
    pc = data.get("policy_class")
    init = _readable(pc, "__init__") or ""
    m = re.match(r"<function (\w+)\.__init__", init)
    got = (_readable(pc, "__module__"), m.group(1) if m else None)
    shared = algo == "ppo" and got == _AXLE_SHARED
    if got != (mod, cls_name) and not shared:
        raise ValueError(
            f"{p}: cannot be loaded as an {kind} model: its policy class is "
            f"{got[0]}.{got[1]}, but {rec_path.name} ('algo' {algo!r}) expects {mod}.{cls_name}"
            + (" or the project's axle-shared policy" if algo == "ppo" else "")
        )
    kwargs = data.get("policy_kwargs") or {}
    if not isinstance(kwargs, dict) or ":serialized:" in kwargs:
        raise NeedsPickle(
            f"{p}: its 'policy_kwargs' are a pickle (an activation or extractor class JSON cannot "
            "hold), so the policy cannot be rebuilt from data"
        )
    extra = sorted(set(kwargs) - _PLAIN_KWARGS[algo] - ({"hidden"} if shared else set()))
    if extra:
        raise NeedsPickle(f"{p}: its 'policy_kwargs' set {extra}, which a data-only load does not rebuild")
    if kwargs.get("use_sde") or data.get("use_sde"):
        raise ValueError(f"{p}: a model trained with use_sde (gSDE) is not supported")
    space = data.get("observation_space")
    shape = space.get("_shape") if isinstance(space, dict) else None
    want = osp.shape
    if isinstance(shape, list) and tuple(shape) != want:
        raise ValueError(
            f"{p}: the model observes Box of shape {tuple(shape)}, but {rec_path.name} "
            f"('n_axles' {rec['n_axles']}, 'history' {rec['history']}, 'obs_mode' "
            f"{rec['obs_mode']!r}) gives Box of shape {want}"
        )
    for key, ref in (("low", osp.low), ("high", osp.high)):
        text = _readable(data.get("observation_space"), key)
        if text is None or "..." in text:  # numpy summarises long arrays: nothing to compare
            continue
        try:
            val = np.array(text.strip().strip("[]").split(), dtype=np.float32)
        except ValueError:
            continue
        if val.shape == ref.shape and not np.array_equal(val, ref):
            raise ValueError(
                f"{p}: the model's observation bounds differ from the env's of {rec_path.name}: "
                "it was trained on another observation layout"
            )
    if shared:
        from .axle_shared import AxleSharedPolicy as Cls
    elif algo == "ppo":
        from stable_baselines3.common.policies import ActorCriticPolicy as Cls
    else:
        from stable_baselines3.sac.policies import SACPolicy as Cls
    try:
        policy = Cls(osp, asp, lambda _: 0.0, **kwargs)
    except Exception as e:
        raise ValueError(
            f"{p}: its 'policy_kwargs' {kwargs} do not build an {Cls.__name__}: {type(e).__name__}: {e}"
        ) from None
    try:
        policy.load_state_dict(state, strict=True)
    except RuntimeError as e:
        lines = [x.strip() for x in str(e).splitlines() if x.strip()]
        raise ValueError(
            f"{p}: the weights of 'policy.pth' do not fit an {Cls.__name__} of {rec_path.name}'s "
            f"spaces (observation {want}, action {asp}) with 'policy_kwargs' {kwargs}: "
            f"{' '.join(lines[1:3])[:300]}"
        ) from None
    policy.set_training_mode(False)
    for t in policy.parameters():
        t.requires_grad_(False)
    return policy


def _model_from_pickle(p: Path, rec: dict, rec_path: Path, core):
    """The SB3 model of ``p`` through SB3's ``load`` (unpickles; only with trust_pickle), checked against the env."""
    from gymnasium import spaces
    from stable_baselines3 import PPO, SAC

    cls = {"ppo": PPO, "sac": SAC}[rec["algo"]]
    try:
        model = cls.load(str(p), device="cpu")
    except Exception as e:
        raise ValueError(
            f"{p}: cannot be loaded as an SB3 {cls.__name__} model "
            f"('algo' {rec['algo']!r} in {rec_path.name}): {type(e).__name__}: {e}"
        ) from None
    osp, asp = model.observation_space, model.action_space
    want = (core.obs.shape[1],)
    if not isinstance(osp, spaces.Box) or osp.shape != want:
        raise ValueError(
            f"{p}: the model observes {osp}, but {rec_path.name} ('n_axles' {rec['n_axles']}, "
            f"'history' {rec['history']}, 'obs_mode' {rec['obs_mode']!r}) gives Box of shape {want}"
        )
    if not (np.array_equal(osp.low, core.obs_low) and np.array_equal(osp.high, core.obs_high)):
        raise ValueError(
            f"{p}: the model's observation bounds differ from the env's of {rec_path.name}: "
            "it was trained on another observation layout"
        )
    n = rec["n_axles"]
    if rec["continuous"]:
        ok = isinstance(asp, spaces.Box) and asp.shape == (n,) and np.all(asp.low == -1) and np.all(asp.high == 1)
        what = f"Box(-1, 1, ({n},)) (the continuous wrapper, 'continuous' true)"
    else:
        ok = isinstance(asp, spaces.MultiDiscrete) and asp.shape == (n,) and np.all(asp.nvec == 7)
        what = f"MultiDiscrete([7] * {n}) ('continuous' false)"
    if not ok:
        raise ValueError(f"{p}: the model acts in {asp}, but {rec_path.name} says {what}")
    return model


def load_policy(path: str | Path, torch_threads: int | None = 1, trust_pickle: bool = False) -> SB3Policy:
    """The controller of the model at ``path`` (a run folder or its ``model.zip``); see the module docstring.

    ``torch_threads`` sets torch's CPU threads (one by default, as ``train.py``;
    ``None`` leaves them).  ``trust_pickle`` lets SB3 unpickle the zip and
    ``vecnormalize.pkl`` (runs code stored in them): only for files you trust.
    """
    from envs.rl.episodes import EpisodeBatch

    from .safe_zip import NeedsPickle

    p = model_path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such file (expected a run folder or its {MODEL_FILE})")
    rec, rec_path = read_env_record(p)
    try:
        core = EpisodeBatch(1, preset=rec["preset"], obs_mode=rec["obs_mode"], history=rec["history"])
    except Exception as e:
        raise ValueError(
            f"{rec_path}: the env of 'preset' {rec['preset']!r}, 'history' {rec['history']} "
            f"cannot be built: {type(e).__name__}: {e}"
        ) from None
    if core.n_axles != rec["n_axles"]:
        raise ValueError(
            f"{rec_path}: field 'n_axles' = {rec['n_axles']}, but preset {rec['preset']!r} has {core.n_axles} axles"
        )
    import torch

    if torch_threads is not None:
        torch.set_num_threads(max(1, int(torch_threads)))
    want = (core.obs.shape[1],)
    if trust_pickle:
        model = _model_from_pickle(p, rec, rec_path, core)
    else:
        osp, asp = spaces_of(rec, core)
        try:
            model = _policy_from_data(p, rec, rec_path, osp, asp)
        except NeedsPickle as e:
            raise NeedsPickle(f"{e}; refused without unpickling it: {_TRUST}") from None
    vecnorm = None
    if rec["normalize"]:
        vecnorm = _load_normalizer(p.parent, rec_path, want, trust_pickle)
    return SB3Policy(model, rec, vecnorm, name=p.stem, v_scale=core.v_scale)


def _load_normalizer(folder: Path, rec_path: Path, shape: tuple, trust_pickle: bool) -> ObsNormalizer:
    """The observation statistics of a run folder: ``vecnormalize.json``, else (trusted) ``vecnormalize.pkl``."""
    from .safe_zip import NeedsPickle

    js, pk = folder / VECNORM_JSON, folder / VECNORM_FILE
    if js.is_file():
        return read_vecnormalize_json(js, shape)
    if not pk.is_file():
        raise ValueError(
            f"{js}: missing, but {rec_path.name} has 'normalize' true "
            "(the model was trained on normalised observations)"
        )
    if not trust_pickle:
        raise NeedsPickle(
            f"{js}: missing; the run folder has only {VECNORM_FILE}, a pickle, which is refused: "
            f"{_TRUST} (an older train.py wrote only the pickle)"
        )
    return ObsNormalizer.of(_load_vecnormalize(pk, rec_path, shape))


def _load_vecnormalize(path: Path, rec_path: Path, shape: tuple):
    """The VecNormalize of the pickle ``path`` (trusted only), checked against the observation ``shape``."""
    from stable_baselines3.common.vec_env import VecNormalize

    try:
        with path.open("rb") as fh:
            vn = pickle.load(fh)
    except Exception as e:
        raise ValueError(f"{path}: cannot be unpickled: {type(e).__name__}: {e}") from None
    if not isinstance(vn, VecNormalize):
        raise ValueError(f"{path}: holds a {type(vn).__name__}, expected SB3's VecNormalize")
    mean = getattr(getattr(vn, "obs_rms", None), "mean", None)
    if not vn.norm_obs or np.shape(mean) != shape:
        raise ValueError(
            f"{path}: observation statistics of shape {np.shape(mean)} (norm_obs {vn.norm_obs}), expected {shape}"
        )
    vn.training = False
    vn.norm_reward = False
    return vn


def git_commit(root: str | Path | None = None) -> str:
    """The commit of the checkout at ``root`` (default: this repository), ``+dirty`` when files differ."""
    import subprocess

    root = Path(root) if root is not None else Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


__all__ = [
    "ENV_FILE",
    "EnvObsController",
    "MODEL_FILE",
    "ObsNormalizer",
    "SB3Policy",
    "VECNORM_FILE",
    "VECNORM_JSON",
    "env_record",
    "git_commit",
    "load_policy",
    "model_path",
    "read_env_record",
    "read_vecnormalize_json",
    "vecnormalize_record",
    "write_vecnormalize_json",
]
