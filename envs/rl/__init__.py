"""The Gymnasium layer (docs/env.md).

Conditions, observation, reward, the episode batch, the single and vector envs, the SB3 bridge and
rendering.
"""
