"""Tests of envs.model: the plant."""
