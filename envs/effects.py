"""The switchable effects of model.md §9: the fixed vocabulary.

Each effect has one flag slot in the kernel's per-vehicle parameter vector
(:mod:`envs.layout`), in the order of :data:`EFFECTS`.  An effect is added by
writing its sub-model next to the flag test in :mod:`envs.kernel`, its
parameters next to its flag in :mod:`envs.layout`, and its name in
:data:`IMPLEMENTED`.  Nothing else changes.
"""

from __future__ import annotations

from collections.abc import Iterable

#: model.md §9, in kernel flag order (never reorder: recorded results name them).
EFFECTS: tuple[str, ...] = (
    "adhesion_recovery",
    "load_transfer",
    "pad_friction",
    "pneumatic_lag",
    "lever_hysteresis",
    "sensor",
    "wheel_diameter",
    "train_coupling",
)

#: Effects whose sub-model exists in this version of the kernel.
IMPLEMENTED: frozenset[str] = frozenset(EFFECTS)

#: The nominal model (model.md §9): what the env and the suite use by default.
NOMINAL: frozenset[str] = frozenset({"adhesion_recovery", "lever_hysteresis"})


def parse_effects(spec: str | Iterable[str] | None, where: str = "--effects") -> frozenset[str]:
    """Turn ``"a,b"``, ``"none"``, ``""`` or an iterable into a checked effect set.

    ``None`` gives the nominal model; ``"none"`` or ``""`` the base model.
    An unknown or not yet implemented name raises ``ValueError`` naming it.
    """
    if spec is None:
        return NOMINAL
    if isinstance(spec, str):
        spec = spec.strip()
        names = [] if spec in ("", "none") else [s.strip() for s in spec.split(",") if s.strip()]
    else:
        names = list(spec)
    for n in names:
        if n not in EFFECTS:
            raise ValueError(f"{where}: unknown effect {n!r}; expected names from {list(EFFECTS)} or 'none'")
        if n not in IMPLEMENTED:
            raise ValueError(f"{where}: effect {n!r} is not implemented yet (available: {sorted(IMPLEMENTED)})")
    return frozenset(names)
