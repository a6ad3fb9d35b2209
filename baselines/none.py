"""No WSP (docs/baselines.md, `none`): level +3 on every axle at every cycle.

The lower bound; shows what the wheels do unprotected (Barna §2: locking,
longer stops).  It reads nothing and has no constants; the class lives in
:mod:`baselines.base` as :class:`~envs.model.ecu.NoWsp`.

>>> import numpy as np
>>> from envs.model.plant import RunSpec
>>> from envs.model.run import simulate
>>> tr = simulate(RunSpec(v0_kmh=120, condition="low"), controller=NoWsp())[0]
>>> bool(tr.lock_time_30_s.max() > 1.0)
True
"""

from __future__ import annotations

from envs.model.ecu import NoWsp

__all__ = ["NoWsp"]
