"""Tests of the agents: training, policies, export."""
