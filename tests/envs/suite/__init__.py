"""Tests of envs.suite: the test programme and evaluate.py."""
