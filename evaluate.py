"""Evaluate WSP controllers on the EN 15595 test suite (thin shim over :mod:`envs.suite.cli`).

``python evaluate.py`` runs the baselines through the coach programme and
writes ``out/evaluation/{results.json,report.md,figures/}``; ``--help`` lists
the options.
"""

import sys

from envs.suite.cli import main

if __name__ == "__main__":
    sys.exit(main())
