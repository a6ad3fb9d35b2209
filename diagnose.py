"""Diagnose the sim-to-real gap of a campaign of recorded runs (docs/diagnosis.md), or run the benchmark.

    python diagnose.py --runs DIR [--base-effects none|none,a,b] [--candidates LIST] --out DIR [--seed N]
    python diagnose.py --benchmark --out DIR [--bench-runs 8] [--jobs 2]

A thin wrapper over :mod:`diagnosis.cli`; the method is in docs/diagnosis.md.
"""

import sys

from diagnosis.cli import main

if __name__ == "__main__":
    sys.exit(main())
