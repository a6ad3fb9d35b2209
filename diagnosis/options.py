"""The diagnosis' options and the names of its evidence groups (docs/diagnosis.md)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Options:
    """Knobs of the diagnosis (defaults as documented in docs/diagnosis.md)."""

    horizon: int = 10  # [ECU cycles] multiple-shooting horizon (1 s)
    folds: int = 4  # grouped k-fold over runs (leave-one-out when there are fewer runs)
    n_boot: int = 2000  # bootstrap resamples over runs
    replicates: int = 2  # noise-floor replicates per run
    seed: int = 0
    design_n: tuple = (1, 5, 8, 10)  # design points by number of fitted parameters (0, 1, 2, 3)
    identify_min: float = 0.5  # an effect "closes most of the gap"
    gap_rel_min: float = 0.15  # the base gap is within the noise when its interval reaches below this
    unexplained_min: float = 1.0  # a gap no candidate explains is `unexplained` only when its interval is above this
    pairs: bool = True
    stratify: bool = True  # bootstrap within the kinds of run (stated condition or unknown)
    refine_rounds: int = 2  # surrogate rounds of the fit after the design (docs/diagnosis.md)
    group_share: float = 0.2  # an evidence group holding this share of the gap ...
    group_closed_min: float = 0.25  # ... must be closed at least this far by an identified effect
    predictability: bool = True  # residual tolerances widened where the model cannot predict (docs/diagnosis.md)
    perturb_replicates: bool = True  # the floor's replicates: another step, t_rest +-20 %, the nuisance re-fitted
    log: object = None  # callable(str) for progress


GROUP_NAMES = {"v": "vehicle-speed", "w": "axle-speed", "p": "pressure", "a": "axle-pattern", "whole": "whole-run"}


def log(opt: Options, msg: str) -> None:
    """Write a progress line through ``opt.log`` where there is one."""
    if opt.log:
        opt.log(msg)
