"""Tests of the envs package, by wing."""
