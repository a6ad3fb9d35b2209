"""Evaluate WSP controllers (thin shim over the package).

Until the EN 15595 suite lands, this runs the demonstration brakings of the
coach with no WSP and prints their metrics.
"""

import sys

from envs.demo import main

if __name__ == "__main__":
    sys.exit(main())
