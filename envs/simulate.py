"""``python -m envs.simulate``: the one-braking command line under its name from before the wings.

Kept so that command lines written before ``envs/`` was split into wings keep working; the
command is :mod:`envs.runs.simulate` (docs/data.md).
"""

import sys

from envs.runs.simulate import main

if __name__ == "__main__":
    sys.exit(main())
