"""Tests of envs.runs: recorded runs."""
