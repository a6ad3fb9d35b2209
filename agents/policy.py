"""A model trained by ``train.py`` as a :class:`baselines.base.Controller` (``evaluate.py --policy PATH.zip``).

:func:`load_policy` reads, next to the SB3 ``.zip``:

- ``env.json`` (written by :func:`agents.train.train`, see :func:`env_record`):
  the env the model was trained on: ``env_id``, ``preset``, ``obs_mode``,
  ``history``, ``n_axles``, ``algo``, ``continuous``, ``normalize``.  A run
  folder of an older ``train.py`` has no ``env.json``; its ``config.yaml``
  (``env_id``, ``algo``, ``normalize``, ``env_kwargs``) is resolved instead;
- ``vecnormalize.pkl`` when ``normalize`` is true: the observation statistics,
  applied as they are (never updated).

Every ECU cycle the controller turns the suite's :class:`baselines.base.EcuObs`
into exactly the env's observation: it copies the ECU fields into arrays
laid out like the plant's and calls the env's own
:func:`envs.observation.write_obs` (history blocks shifted, newest first, all
filled with the onset view at a run's first cycle), so the scaling, clipping and
history are the env's code, not a copy of it.  It then normalises, runs the
model deterministically and maps the action back to levels: ``MultiDiscrete``
index ``k + 3`` is level ``k``; SAC's ``Box(-1, 1)`` goes through
:func:`envs.sb3_vec.continuous_to_index`, the mapping its training wrapper used.

Anything that does not fit (no ``env.json``, a missing or wrong field, an
``obs_mode="privileged"`` model, which needs values no ECU has, an observation
or action space other than the recorded env's, a missing ``vecnormalize.pkl``,
a file SB3 cannot load) raises ``ValueError`` naming the file and the field.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np

from baselines.base import Controller, EcuObs
from envs.layout import P_DT, P_PMAX, SA_ACC, SA_LEVEL, SA_P, SA_PHASE, SA_VS, SV_PIN, SV_STEP, SV_V, SV_VREF
from envs.observation import obs_size, write_obs

ENV_FILE = "env.json"
LEGACY_FILE = "config.yaml"
VECNORM_FILE = "vecnormalize.pkl"
ALGOS = ("ppo", "sac")
_FIELDS = {"env_id": str, "preset": str, "obs_mode": str, "history": int, "n_axles": int, "algo": str,
           "continuous": bool, "normalize": bool}


def env_record(env_id: str, algo: str, env_kwargs: dict | None, normalize: bool) -> dict:
    """What ``env.json`` holds: the env ``env_id`` with ``env_kwargs`` as built (its resolved preset, obs_mode, ...).

    The env itself is made (``gymnasium.make``), so defaults and checks are the env's own.
    """
    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids)

    env = gym.make(env_id, **(env_kwargs or {}))
    try:
        core = env.unwrapped.core
        rec = {"env_id": env_id, "preset": core.preset, "obs_mode": core.obs_mode, "history": int(core.history),
               "n_axles": int(core.n_axles), "algo": algo, "continuous": algo == "sac", "normalize": bool(normalize),
               "obs_size": int(env.observation_space.shape[0])}
    finally:
        env.close()
    rec["env_kwargs"] = json.loads(json.dumps(env_kwargs or {}, default=str))
    return rec


def read_env_record(model_path: str | Path) -> tuple[dict, Path]:
    """The checked env record of the model at ``model_path`` and the file it came from (see the module docstring)."""
    folder = Path(model_path).parent
    path = folder / ENV_FILE
    if path.is_file():
        try:
            rec = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"{path}: cannot be read as JSON ({e})") from None
        if not isinstance(rec, dict):
            raise ValueError(f"{path}: expected a JSON object with the fields {sorted(_FIELDS)}")
    elif (folder / LEGACY_FILE).is_file():
        path = folder / LEGACY_FILE
        rec = _from_legacy(path)
    else:
        raise ValueError(f"{path}: missing; a model needs the env it was trained on beside it "
                         f"(train.py writes {ENV_FILE} into the run folder next to model.zip)")
    for key, typ in _FIELDS.items():
        if key not in rec:
            raise ValueError(f"{path}: field {key!r} is missing")
        val = rec[key]
        if not isinstance(val, typ) or (typ is int and isinstance(val, bool)):
            raise ValueError(f"{path}: field {key!r} = {val!r}: expected {typ.__name__}")
    if rec["algo"] not in ALGOS:
        raise ValueError(f"{path}: field 'algo' = {rec['algo']!r}: expected one of {list(ALGOS)}")
    if rec["continuous"] != (rec["algo"] == "sac"):
        raise ValueError(f"{path}: field 'continuous' = {rec['continuous']}: {rec['algo']} is trained "
                         f"{'on the continuous wrapper' if rec['algo'] == 'sac' else 'on MultiDiscrete levels'}")
    if rec["obs_mode"] == "privileged":
        raise ValueError(f"{path}: field 'obs_mode' = 'privileged': the model observes true speeds, slides, "
                         "adhesion and pressures, which no ECU has; only obs_mode 'ecu' models can be evaluated")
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
        raise ValueError(f"{path}: the env of 'env_id' {cfg['env_id']!r} with 'env_kwargs' {kwargs!r} "
                         f"cannot be built: {type(e).__name__}: {e}") from None


def _plain_arrays(n: int, n_axles: int):
    """Zeroed ``P, SV, SA, OA`` with room for the entries :func:`envs.observation.write_obs` reads (ECU part)."""
    P = np.zeros((n, max(P_DT, P_PMAX) + 1))
    SV = np.zeros((n, max(SV_PIN, SV_STEP, SV_V, SV_VREF) + 1))
    SA = np.zeros((max(SA_ACC, SA_LEVEL, SA_P, SA_PHASE, SA_VS) + 1, n, n_axles))
    OA = np.zeros((1, n, n_axles))  # privileged only: never read with privileged=False
    return P, SV, SA, OA


class SB3Policy(Controller):
    """A trained SB3 model acting on ECU observations (build it with :func:`load_policy`)."""

    privileged = False

    def __init__(self, model, record: dict, vecnormalize=None, name: str = "policy", v_scale: float = 1.0):
        self.model = model
        self.record = record
        self.vecnormalize = vecnormalize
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
            raise ValueError(f"policy {self.name!r} was trained on {self.n_axles_model} axles "
                             f"({self.record['preset']!r}), the vehicle has {n_axles}")
        super().reset(n, n_axles, seed)
        self._P, self._SV, self._SA, self._OA = _plain_arrays(n, n_axles)
        self._P[:, P_PMAX] = 1.0  # demand arrives as p_in / p_max and time as t: scales of 1
        self._P[:, P_DT] = 1.0
        self._obs = np.zeros((n, obs_size(n_axles, self.history, False)), dtype=np.float32)
        self._fresh = np.ones(n, dtype=np.bool_)
        self._rows = np.ones(n, dtype=np.bool_)

    def reset_some(self, mask: np.ndarray) -> None:
        """Restart the runs of ``mask``: their next observation fills every history block."""
        self._fresh[np.asarray(mask, dtype=np.bool_)] = True

    def observe(self, obs: EcuObs) -> np.ndarray:
        """The env's observation ``(n, obs_size)`` float32 of this cycle (advances the history)."""
        if self._obs is None:
            self.reset(obs.n, obs.n_axles)
        if obs.n != self.n or obs.n_axles != self.n_axles:
            raise ValueError(f"policy {self.name!r}: an observation of {obs.n} x {obs.n_axles} axles after a reset "
                             f"for {self.n} x {self.n_axles}")
        SV, SA = self._SV, self._SA
        SV[:, SV_VREF] = obs.v_ref
        SV[:, SV_PIN] = obs.demand  # / P_PMAX = 1
        SV[:, SV_STEP] = obs.t  # * P_DT = 1
        SA[SA_VS] = obs.v_meas
        SA[SA_ACC] = obs.acc
        SA[SA_LEVEL] = obs.level
        SA[SA_PHASE] = obs.phase
        write_obs(self._P, SV, SA, self._OA, self._rows, self._fresh, self.history, False, self.v_scale, 1.0,
                  self._obs)
        self._fresh[:] = False
        return self._obs.copy()  # the buffer itself holds the history

    def act(self, obs: EcuObs) -> np.ndarray:
        """Levels ``(n, n_axles)`` in -3..3: the model's deterministic action on the env's observation."""
        o = self.observe(obs)
        if self.vecnormalize is not None:
            o = self.vecnormalize.normalize_obs(o)
        action, _ = self.model.predict(o, deterministic=True)
        idx = continuous_levels(action) if self.continuous else np.asarray(action, dtype=np.int64)
        return idx.reshape(self.n, self.n_axles) - 3


def continuous_levels(action) -> np.ndarray:
    """Level indices 0..6 of SAC's ``Box(-1, 1)`` actions (the continuous wrapper's mapping)."""
    from envs.sb3_vec import continuous_to_index

    return continuous_to_index(action)


def load_policy(path: str | Path, torch_threads: int | None = 1) -> SB3Policy:
    """The controller of the SB3 model ``path`` (a ``.zip`` of ``train.py``'s run folder); see the module docstring.

    ``torch_threads`` sets torch's CPU threads (one by default, as ``train.py``;
    ``None`` leaves them).
    """
    from gymnasium import spaces

    from envs.batch import EpisodeBatch

    p = Path(path)
    rec, rec_path = read_env_record(p)
    try:
        core = EpisodeBatch(1, preset=rec["preset"], obs_mode=rec["obs_mode"], history=rec["history"])
    except Exception as e:
        raise ValueError(f"{rec_path}: the env of 'preset' {rec['preset']!r}, 'history' {rec['history']} "
                         f"cannot be built: {type(e).__name__}: {e}") from None
    if core.n_axles != rec["n_axles"]:
        raise ValueError(f"{rec_path}: field 'n_axles' = {rec['n_axles']}, but preset {rec['preset']!r} "
                         f"has {core.n_axles} axles")
    import torch
    from stable_baselines3 import PPO, SAC

    if torch_threads is not None:
        torch.set_num_threads(max(1, int(torch_threads)))
    cls = {"ppo": PPO, "sac": SAC}[rec["algo"]]
    try:
        model = cls.load(str(p), device="cpu")
    except Exception as e:
        raise ValueError(f"{p}: cannot be loaded as an SB3 {cls.__name__} model "
                         f"('algo' {rec['algo']!r} in {rec_path.name}): {type(e).__name__}: {e}") from None
    osp, asp = model.observation_space, model.action_space
    want = (core.obs.shape[1],)
    if not isinstance(osp, spaces.Box) or osp.shape != want:
        raise ValueError(f"{p}: the model observes {osp}, but {rec_path.name} ('n_axles' {rec['n_axles']}, "
                         f"'history' {rec['history']}, 'obs_mode' {rec['obs_mode']!r}) gives Box of shape {want}")
    if not (np.array_equal(osp.low, core.obs_low) and np.array_equal(osp.high, core.obs_high)):
        raise ValueError(f"{p}: the model's observation bounds differ from the env's of {rec_path.name}: "
                         "it was trained on another observation layout")
    n = rec["n_axles"]
    if rec["continuous"]:
        ok = isinstance(asp, spaces.Box) and asp.shape == (n,) and np.all(asp.low == -1) and np.all(asp.high == 1)
        what = f"Box(-1, 1, ({n},)) (the continuous wrapper, 'continuous' true)"
    else:
        ok = isinstance(asp, spaces.MultiDiscrete) and asp.shape == (n,) and np.all(asp.nvec == 7)
        what = f"MultiDiscrete([7] * {n}) ('continuous' false)"
    if not ok:
        raise ValueError(f"{p}: the model acts in {asp}, but {rec_path.name} says {what}")
    vecnorm = None
    if rec["normalize"]:
        vecnorm = _load_vecnormalize(p.parent / VECNORM_FILE, rec_path, want)
    return SB3Policy(model, rec, vecnorm, name=p.stem, v_scale=core.v_scale)


def _load_vecnormalize(path: Path, rec_path: Path, shape: tuple):
    """The VecNormalize statistics of ``path``, frozen (no updates), checked against the observation ``shape``."""
    from stable_baselines3.common.vec_env import VecNormalize

    if not path.is_file():
        raise ValueError(f"{path}: missing, but {rec_path.name} has 'normalize' true "
                         "(the model was trained on normalised observations)")
    try:
        with path.open("rb") as fh:
            vn = pickle.load(fh)
    except Exception as e:
        raise ValueError(f"{path}: cannot be unpickled: {type(e).__name__}: {e}") from None
    if not isinstance(vn, VecNormalize):
        raise ValueError(f"{path}: holds a {type(vn).__name__}, expected SB3's VecNormalize")
    mean = getattr(getattr(vn, "obs_rms", None), "mean", None)
    if not vn.norm_obs or np.shape(mean) != shape:
        raise ValueError(f"{path}: observation statistics of shape {np.shape(mean)} (norm_obs {vn.norm_obs}), "
                         f"expected {shape}")
    vn.training = False
    vn.norm_reward = False
    return vn


__all__ = ["ENV_FILE", "SB3Policy", "VECNORM_FILE", "env_record", "load_policy", "read_env_record"]
