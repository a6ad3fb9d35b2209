"""Recorded runs: reading and writing them, their metrics, validation against EN 15595 and replay (docs/data.md)."""
