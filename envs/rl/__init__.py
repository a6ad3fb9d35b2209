"""The Gymnasium layer: conditions, observation, reward, the episode batch, the single and vector envs, the SB3 bridge and rendering (docs/env.md)."""
