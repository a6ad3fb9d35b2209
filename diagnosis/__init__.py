"""The sim-to-real gap diagnosis (docs/diagnosis.md): where the gap lies, which unmodelled effect causes it.

Modules:

- :mod:`diagnosis.engine`: batched simulations of recorded runs (open-loop
  cmd replay, multiple shooting restarted from the recorded state, closed
  loop with a controller model), many model variants in one kernel batch;
- :mod:`diagnosis.evidence`: residuals, noise levels, conditioning, the
  ``where`` cells and the per-run gap;
- :mod:`diagnosis.nuisance`: the unknown adhesion (contamination level and
  profile) estimated within physical bounds;
- :mod:`diagnosis.candidates`: the fittable parameters of each effect of
  model.md §9 and their bounds;
- :mod:`diagnosis.core`: the diagnosis itself (nuisance first, candidate fits
  with grouped cross-validation, bootstrap, verdict);
- :mod:`diagnosis.report`: ``diagnosis.json``, ``report.md`` and figures;
- :mod:`diagnosis.synth`: synthetic campaigns and the withheld-effect benchmark;
- :mod:`diagnosis.cli`: ``python diagnose.py``.

See docs/diagnosis.md for the method and its choices.
"""
