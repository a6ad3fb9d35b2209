"""The layers hold: no import circle inside a package, and each wing of ``envs`` imports only those below it.

Every import counts, those inside functions too (a lazy import is still a
dependency).  The wings, lowest first: ``envs.model`` (the plant and the
controller interface), then ``envs.runs`` and ``envs.rl`` (each on the model
only), then ``envs.suite``; ``baselines`` sits on the model, and only the
suite and the one-braking command line (``envs.runs.simulate``) name
baselines, for the suite's references and ``--controller``.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("envs", "baselines", "agents", "diagnosis")
#: wing -> the wings (and packages) it may import
ALLOWED = {
    "model": set(),
    "runs": {"model"},
    "rl": {"model"},
    "suite": {"model", "runs", "rl", "baselines"},
}
BASELINES_ALLOWED_IN = {"envs/runs/simulate.py"}  # --controller NAME


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _imports(name: str, f: Path, mods: dict[str, Path]) -> set[str]:
    """The project modules ``name`` imports anywhere in its file (``from X import y`` counts X.y if a module)."""
    pkg = name if f.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        out |= {t for t in targets if t in mods and t != name}
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {m: _imports(m, f, mods) for m, f in mods.items()}


def test_no_import_circle_inside_a_package():
    g = _graph()
    seen, cycles = {}, []

    def visit(v, stack):
        seen[v] = "open"
        for w in sorted(g[v]):
            if w.split(".")[0] != v.split(".")[0]:
                continue  # package-level edges are checked below
            if seen.get(w) == "open":
                cycles.append(stack[stack.index(w) :] + [w])
            elif w not in seen:
                visit(w, stack + [w])
        seen[v] = "done"

    for v in sorted(g):
        if v not in seen:
            visit(v, [v])
    assert not cycles, cycles[:3]


def test_each_wing_of_envs_imports_only_those_below_it():
    g = _graph()
    bad = []
    for m, deps in g.items():
        parts = m.split(".")
        if parts[0] != "envs" or len(parts) < 2 or parts[1] not in ALLOWED:
            continue
        wing, f = parts[1], str(_modules()[m].relative_to(ROOT))
        for d in deps:
            dp = d.split(".")
            target = dp[1] if dp[0] == "envs" and len(dp) > 1 and dp[1] in ALLOWED else dp[0]
            if target == wing or (dp[0] == "envs" and target not in ALLOWED):
                continue  # inside the wing, or envs' own registration
            ok = target in ALLOWED[wing] or (target == "baselines" and f in BASELINES_ALLOWED_IN)
            if not ok:
                bad.append(f"{m} -> {d}")
    assert not bad, bad


def test_baselines_and_the_model_never_import_the_learning_side():
    """The model and the baselines stand without agents, diagnosis or the Gymnasium layer.

    ``baselines.tune`` (the tuning script) draws its runs from the env's randomisation
    (``envs.rl.conditions``), as the training does; the controllers themselves do not.
    """
    g = _graph()
    bad = [
        f"{m} -> {d}"
        for m, deps in g.items()
        for d in deps
        if (m.startswith("envs.model") or (m.startswith("baselines") and m != "baselines.tune"))
        and (d.split(".")[0] in ("agents", "diagnosis") or d.startswith("envs.rl") or d.startswith("envs.suite"))
    ]
    assert not bad, bad
