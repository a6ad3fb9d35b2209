"""The switchable effects of the model (docs/model.md, "Switchable effects"): the fixed vocabulary.

Each effect has one flag slot in the kernel's per-vehicle parameter vector
(:mod:`envs.model.layout`), in the order of :data:`EFFECTS`.  An effect is added by
writing its sub-model next to the flag test in :mod:`envs.model.kernel`, its
parameters next to its flag in :mod:`envs.model.layout`, and its name in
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

#: The nominal model: what the env, the suite, simulation and replay use by default.
NOMINAL: frozenset[str] = frozenset({"adhesion_recovery", "lever_hysteresis"})

#: Words that start an effects list from a whole model instead of the nominal one.
STARTS: dict[str, frozenset[str]] = {"nominal": NOMINAL, "none": frozenset(), "all": frozenset(EFFECTS)}


def parse_effects(spec: str | Iterable[str] | None, where: str = "--effects") -> frozenset[str]:
    """Turn a plain list of effect names (``"a,b"``, ``"none"``, ``""`` or an iterable) into a checked set.

    This is a list of *names* (the candidates of a diagnosis, the effects a
    randomised episode may switch on), not a model: ``None`` gives the nominal
    set, ``"none"`` or ``""`` the empty one.  A model's effects, as every entry
    point takes them, go through :func:`model_effects`.  An unknown or not yet
    implemented name raises ``ValueError`` naming it.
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


def _check_name(name: str, where: str) -> None:
    if name not in EFFECTS:
        raise ValueError(
            f"{where}: unknown effect {name!r}; expected names from {list(EFFECTS)}, "
            f"'-name' to remove one, or one of {list(STARTS)} first"
        )
    if name not in IMPLEMENTED:
        raise ValueError(f"{where}: effect {name!r} is not implemented yet (available: {sorted(IMPLEMENTED)})")


def model_effects(spec: str | Iterable[str] | None, where: str = "--effects") -> frozenset[str]:
    """The effects of a model as every entry point takes them: the nominal model plus the named effects.

    ``spec`` is a comma-separated string or an iterable of the same words:

    - ``None``, ``""`` or ``"nominal"``: the nominal model (:data:`NOMINAL`);
    - ``"a,b"`` (or ``"+a,+b"``): the nominal model with ``a`` and ``b`` added;
    - ``"-a"``: the nominal model without ``a``;
    - ``"none"``: the base model (no effect); ``"none,a,b"``: exactly ``a`` and
      ``b`` (the explicit way to give the full set); ``"all"``: every effect.

    ``none``, ``all`` and ``nominal`` may only come first.  Anything else
    raises ``ValueError`` naming the word and ``where``.

    >>> sorted(model_effects("pad_friction"))
    ['adhesion_recovery', 'lever_hysteresis', 'pad_friction']
    >>> sorted(model_effects("none,pad_friction")), sorted(model_effects("-lever_hysteresis"))
    (['pad_friction'], ['adhesion_recovery'])
    >>> model_effects("none") == frozenset(), model_effects(None) == NOMINAL
    (True, True)
    """
    if spec is None:
        return NOMINAL
    if isinstance(spec, str):
        words = [w.strip() for w in spec.split(",") if w.strip()]
    else:
        words = [str(w).strip() for w in spec]
        if any(not w for w in words):
            raise ValueError(f"{where}: an empty effect name in {list(spec)!r}")
    out = set(NOMINAL)
    for k, w in enumerate(words):
        if w in STARTS:
            if k:
                raise ValueError(f"{where}: {w!r} must come first (it starts from that model: {', '.join(words)})")
            out = set(STARTS[w])
        elif w.startswith("-"):
            _check_name(w[1:], where)
            out.discard(w[1:])
        else:
            name = w[1:] if w.startswith("+") else w
            _check_name(name, where)
            out.add(name)
    return frozenset(out)


def effects_spec(effects: Iterable[str]) -> str:
    """The :func:`model_effects` string that gives exactly ``effects`` (``none,a,b`` or ``none``).

    >>> effects_spec({"pad_friction", "adhesion_recovery"})
    'none,adhesion_recovery,pad_friction'
    >>> model_effects(effects_spec(NOMINAL)) == NOMINAL
    True
    """
    names = sorted(effects, key=EFFECTS.index)
    return ",".join(["none", *names])


#: The ``--effects`` help text every command line shows.
EFFECTS_HELP = (
    "effects of the model: the nominal one (adhesion_recovery, lever_hysteresis) plus those named, "
    "comma-separated; '-name' removes one; 'none' is the base model and 'none,a,b' exactly a and b; "
    "'all' every effect (default: the nominal model)"
)
