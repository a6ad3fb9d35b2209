"""Tests: physics against closed forms, envs, baselines, suite, diagnosis."""
