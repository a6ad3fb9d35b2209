"""How the stopping distance moves with the physics step, with and without WSP (model.md §1).

Model.md §1: halving ``dt`` must move the stopping distance of any suite test
by less than 0.1 %.  This prints, for the stops of the suite's conditions at
the given speeds, the largest relative change against ``dt`` = 1 ms when
``dt`` is 0.5, 2 and 5 ms, with no WSP and under MSG1; and, for scale, the
change of the same MSG1 runs when only ``v0`` is raised by a tiny amount.
Where a threshold controller closes the loop, the second is as large as the
first: the spread is the controller's path dependence, not integration error
(docs/model.md, "Integration").

    python bench/dt_sensitivity.py [--speeds 120,160] [--conditions dry,low,...]
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from baselines import registry
from envs.model.params import ModelConfig, TimeParams
from envs.model.plant import RunSpec
from envs.model.rail import CONDITIONS
from envs.model.run import simulate

DTS = (5e-4, 2e-3, 5e-3)  # [s] against the default 1 ms
DV0 = (1e-6, 1e-3)  # [km/h] raises of v0


def distances(runs: list[RunSpec], dt: float, controller: str | None) -> np.ndarray:
    """Stopping distances [m] of ``runs`` at physics step ``dt``."""
    ctl = registry.make(controller) if controller else None
    return np.array(
        [t.stopping_distance_m for t in simulate(runs, ModelConfig(time=TimeParams(dt=dt)), controller=ctl)]
    )


def main(argv=None) -> int:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--speeds", default="120,160", help="brake-onset speeds [km/h]")
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    a = ap.parse_args(argv)
    speeds = [float(s) for s in a.speeds.split(",")]
    conds = a.conditions.split(",")
    runs = [RunSpec(v0_kmh=v, condition=c) for v in speeds for c in conds]
    print(f"{len(runs)} stops: {', '.join(conds)} at {a.speeds} km/h; largest |change| of the stopping distance")
    for ctl in (None, "msg1"):
        ref = distances(runs, 1e-3, ctl)
        name = ctl or "no WSP"
        for dt in DTS:
            d = distances(runs, dt, ctl)
            print(f"{name:>6}: dt = {dt * 1e3:g} ms against 1 ms: {100 * np.abs(d / ref - 1).max():.4f} %")
        if ctl:
            for dv in DV0:
                bumped = [replace(r, v0_kmh=r.v0_kmh + dv) for r in runs]
                d = distances(bumped, 1e-3, ctl)
                print(f"{name:>6}: v0 + {dv:g} km/h at dt = 1 ms: {100 * np.abs(d / ref - 1).max():.4f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
