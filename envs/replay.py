"""``python -m envs.replay``: the replay command line under its name from before the wings.

Kept so that command lines written before ``envs/`` was split into wings keep working; the
command is :mod:`envs.runs.replay` (docs/data.md).
"""

import sys

from envs.runs.replay import main

if __name__ == "__main__":
    sys.exit(main())
