"""An axle-shared policy: one small network applied to every axle, equivariant to their order.

Every axle of a WSP vehicle runs the same valves against the same kind of
wheel-rail contact; what differs is its own state and what the other axles
show of the rail and of the vehicle speed.  :class:`AxleSharedPolicy` (an SB3
``ActorCriticPolicy`` for PPO's ``MultiDiscrete`` levels) gives each axle's
logits from one MLP of:

- the axle's own features (:mod:`envs.rl.observation`: speed, acceleration,
  relative and absolute slide, last level, phase; every history block);
- the mean, maximum and minimum of the same features over all axles
  (symmetric, so permuting the axles permutes the logits and nothing else);
- the vehicle features (reference speed, demand, time; every history block).

The critic encodes each axle with a shared MLP, pools mean and maximum over
the axles and adds the vehicle features.  No weight depends on the number of
axles, so a policy trained on the four-axle coach runs on a vehicle with two
or six (:func:`agents.transfer.transfer`); its observation normalisation is kept per feature,
not per axle (:func:`tie_statistics`), so it tiles to any axle count too.

>>> import numpy as np, torch
>>> from gymnasium import spaces
>>> from envs.rl.observation import obs_size
>>> n, H = 4, 2
>>> osp = spaces.Box(-10, 10, (obs_size(n, H),), dtype=np.float32)
>>> pol = AxleSharedPolicy(osp, spaces.MultiDiscrete([7] * n), lambda _: 1e-3, hidden=[32, 32])
>>> x = torch.randn(3, obs_size(n, H))
>>> from agents.distill import actor_logits as logits  # per-axle logits (B, n, 7)
>>> lg = logits(pol, x)
>>> perm = [2, 0, 3, 1]
>>> torch.allclose(logits(pol, permute_axles(x, perm, n, H)), lg[:, perm], atol=1e-6)
True
"""

from __future__ import annotations

import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

from envs.rl.observation import N_AXLE_FEATURES, N_GLOBAL_FEATURES, block_size

POLICY_NAME = "AxleSharedPolicy"  # what config.yaml's `policy` names (agents.train resolves it)


def _mlp(sizes, last_act: bool) -> nn.Sequential:
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if last_act or i < len(sizes) - 2:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def history_of(obs_dim: int, n_axles: int) -> int:
    """History blocks of an ``ecu`` observation of ``obs_dim`` entries; ``ValueError`` if it is not one."""
    b = block_size(n_axles)
    if obs_dim % b or obs_dim == 0:
        raise ValueError(
            f"an observation of {obs_dim} entries is not whole ECU blocks of {b} "
            f"({n_axles} axles; privileged observations are not supported by the axle-shared policy)"
        )
    return obs_dim // b


def split(x: torch.Tensor, n: int, H: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(per_axle (B, n, 6 H), vehicle (B, 3 H))`` of observations ``x`` ``(B, H (6 n + 3))``."""
    B = x.shape[0]
    blocks = x.reshape(B, H, block_size(n))
    per = blocks[:, :, : N_AXLE_FEATURES * n].reshape(B, H, N_AXLE_FEATURES, n).permute(0, 3, 1, 2)
    return per.reshape(B, n, H * N_AXLE_FEATURES), blocks[:, :, N_AXLE_FEATURES * n :].reshape(B, H * N_GLOBAL_FEATURES)


def permute_axles(x: torch.Tensor, perm, n: int, H: int) -> torch.Tensor:
    """The observations ``x`` with the axles reordered (axle ``i`` of the result is axle ``perm[i]``)."""
    B = x.shape[0]
    blocks = x.reshape(B, H, block_size(n)).clone()
    per = blocks[:, :, : N_AXLE_FEATURES * n].reshape(B, H, N_AXLE_FEATURES, n)
    blocks[:, :, : N_AXLE_FEATURES * n] = per[..., list(perm)].reshape(B, H, N_AXLE_FEATURES * n)
    return blocks.reshape(B, -1)


class AxleSharedExtractor(nn.Module):
    """The actor's and the critic's networks (SB3's ``mlp_extractor`` slot; see the module docstring)."""

    def __init__(self, n_axles: int, history: int, hidden=(128, 128)):
        super().__init__()
        self.n, self.H = int(n_axles), int(history)
        f, g = N_AXLE_FEATURES * self.H, N_GLOBAL_FEATURES * self.H
        hidden = [int(h) for h in hidden]
        self.policy_net = _mlp([4 * f + g, *hidden, 7], last_act=False)  # per axle: own, mean, max, min, vehicle
        self.axle_encoder = _mlp([f, hidden[0]], last_act=True)
        self.value_net = _mlp([2 * hidden[0] + g, *hidden], last_act=True)
        self.latent_dim_pi = 7 * self.n  # the logits themselves (the policy's action_net is the identity)
        self.latent_dim_vf = hidden[-1]

    def forward_actor(self, x: torch.Tensor) -> torch.Tensor:
        """Logits ``(B, 7 n)``, axle-major (SB3's MultiDiscrete order)."""
        per, veh = split(x, self.n, self.H)
        pooled = torch.cat([per.mean(1), per.max(1).values, per.min(1).values], dim=-1)
        inp = torch.cat(
            [per, pooled[:, None, :].expand(-1, self.n, -1), veh[:, None, :].expand(-1, self.n, -1)], dim=-1
        )
        return self.policy_net(inp).reshape(x.shape[0], 7 * self.n)

    def forward_critic(self, x: torch.Tensor) -> torch.Tensor:
        """The critic's latent ``(B, hidden[-1])``."""
        per, veh = split(x, self.n, self.H)
        e = self.axle_encoder(per)
        return self.value_net(torch.cat([e.mean(1), e.max(1).values, veh], dim=-1))

    def forward(self, x: torch.Tensor):
        """The actor's and the critic's latent features."""
        return self.forward_actor(x), self.forward_critic(x)


class AxleSharedPolicy(ActorCriticPolicy):
    """SB3 actor-critic policy with the axle-shared networks (``policy_kwargs``: ``hidden``, a list of widths)."""

    def __init__(self, observation_space, action_space, lr_schedule, hidden=(128, 128), **kwargs):
        self.hidden = [int(h) for h in hidden]
        self.n_axles = int(len(action_space.nvec))
        self.history = history_of(int(observation_space.shape[0]), self.n_axles)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build_mlp_extractor(self) -> None:
        self.mlp_extractor = AxleSharedExtractor(self.n_axles, self.history, self.hidden)

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        self.action_net = nn.Identity()  # the extractor's actor already gives the logits
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data["hidden"] = self.hidden
        return data


def _feature_index(n: int, H: int) -> np.ndarray:
    """For each observation entry, the index of its feature kind (per-axle features shared across axles)."""
    idx, kinds = [], 0
    for _ in range(H):
        for f in range(N_AXLE_FEATURES):
            idx += [kinds + f] * n
        kinds += N_AXLE_FEATURES
        idx += list(range(kinds, kinds + N_GLOBAL_FEATURES))
        kinds += N_GLOBAL_FEATURES
    return np.array(idx)


def tie_statistics(mean: np.ndarray, var: np.ndarray, n: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature statistics from per-entry ones: the axles' entries of one feature share a mean and variance.

    The shared variance is the pooled one (the mean of the axles' variances
    plus the spread of their means), what one statistic over all axles'
    samples together would give.
    """
    kind = _feature_index(n, H)
    m_out, v_out = np.empty_like(mean), np.empty_like(var)
    for k in np.unique(kind):
        sel = kind == k
        m = mean[sel].mean()
        m_out[sel] = m
        v_out[sel] = (var[sel] + (mean[sel] - m) ** 2).mean()
    return m_out, v_out


def tile_statistics(mean: np.ndarray, var: np.ndarray, n_from: int, n_to: int, H: int):
    """Tied statistics of an ``n_from``-axle observation laid out for ``n_to`` axles."""
    k_from, k_to = _feature_index(n_from, H), _feature_index(n_to, H)
    first = {int(k): i for i, k in reversed(list(enumerate(k_from)))}
    pick = np.array([first[int(k)] for k in k_to])
    return mean[pick].copy(), var[pick].copy()
