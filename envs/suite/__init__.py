"""The EN 15595 test suite: programme data, run metrics, batched runner, results and report."""
