"""Export a trained policy out of Python: ONNX, dependency-free C99, an FMI 2.0 co-simulation FMU (docs/export.md).

``python -m agents.export POLICY --format onnx|c|fmu --out PATH`` (:mod:`agents.export.cli`).
"""
