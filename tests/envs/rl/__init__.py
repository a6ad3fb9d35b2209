"""Tests of envs.rl: the Gymnasium layer."""
