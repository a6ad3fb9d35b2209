"""The braked-vehicle model and the Gymnasium environments over it.

Importing ``envs`` registers ``wsp/Coach-v0`` and ``wsp/EmuTrailer-v0`` by
string entry points (nothing heavier than gymnasium's ``register`` runs at
import); registering again is harmless.  Both ``gymnasium.make`` and
``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`` work.
"""

from __future__ import annotations

MAX_EPISODE_STEPS = 3000  # ECU cycles of 0.1 s: 300 s, beyond any stop the suite tests

ENV_IDS = {
    "wsp/Coach-v0": {"preset": "coach"},
    "wsp/EmuTrailer-v0": {"preset": "emu_trailer"},
}


def register_envs() -> None:
    """Register the env ids with gymnasium (a no-op for ids already registered)."""
    from gymnasium.envs.registration import register, registry

    for env_id, kwargs in ENV_IDS.items():
        if env_id in registry:
            continue
        register(
            id=env_id,
            entry_point="envs.rl.coach_env:CoachEnv",
            vector_entry_point="envs.rl.vector_env:CoachVectorEnv",
            max_episode_steps=MAX_EPISODE_STEPS,
            kwargs=dict(kwargs),
        )


try:
    register_envs()
except ImportError:  # gymnasium missing: the model itself still imports
    pass
