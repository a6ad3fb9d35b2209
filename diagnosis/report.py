"""Write a diagnosis: ``diagnosis.json``, ``report.md`` with figures, the fitted configuration.

The fitted configuration is ``fitted_effect_params.json`` (``{effect:
{parameter: value}}`` from :func:`envs.model.effect_params.to_dict`, the file
``python -m envs.runs.replay RUN --effects ... --effect-params`` accepts; empty
when nothing was identified) and ``fitted_config.json`` (the effects to turn
on, the nuisance of each run, and per run the command that replays it on
the fitted model with the adhesion its fit estimated, ``OUT/replay/NAME.adhesion.json``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from envs.model.effect_params import to_dict
from envs.model.effects import effects_spec
from envs.model.json_safe import json_safe
from envs.model.params import KMH

from .evidence import PHASES, SPEED_BANDS, band_label


def write_json(path: Path, obj) -> None:
    """JSON with non-finite floats as null."""
    path.write_text(json.dumps(json_safe(obj), indent=2) + "\n")


def _heatmap(diag, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sigs = sorted({k[0] for k in diag.cells}, key=lambda s: (s[0] != "v" or len(s) > 1, s[0], s))
    phases = [p for p in PHASES if any(k[3] == p for k in diag.cells)]
    bands = [band_label(b) for b in range(len(SPEED_BANDS)) if any(k[2] == band_label(b) for k in diag.cells)]
    tot = sum(diag.cells.values()) or 1.0
    A = np.zeros((len(sigs), len(phases)))
    B = np.zeros((len(sigs), len(bands)))
    for (s, _a, b, p), v in diag.cells.items():
        A[sigs.index(s), phases.index(p)] += v / tot
        B[sigs.index(s), bands.index(b)] += v / tot
    fig, ax = plt.subplots(1, 2, figsize=(11, 0.45 * len(sigs) + 2.0))
    for a, M, cols, title in ((ax[0], A, phases, "by braking phase"), (ax[1], B, bands, "by speed band [km/h]")):
        im = a.imshow(M, cmap="magma_r", aspect="auto")
        a.set_xticks(range(len(cols)), cols, rotation=30, ha="right")
        a.set_yticks(range(len(sigs)), sigs)
        a.set_title(f"share of the base model's residual, {title}")
        for i in range(M.shape[0]):
            for j in range(M.shape[1]):
                if M[i, j] >= 0.01:
                    a.text(
                        j,
                        i,
                        f"{M[i, j]:.2f}",
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="white" if M[i, j] > 0.5 * M.max() else "black",
                    )
        fig.colorbar(im, ax=a, fraction=0.04)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _profiles(diag, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    best = diag.chosen() if diag.verdict()["status"] == "identified" else None
    n = diag.n
    dry = [i for i in range(n) if diag.datas[i].run.meta.condition is not None][:2]
    wet = [i for i in range(n) if diag.datas[i].run.meta.condition is None][:2]
    show = (dry + wet)[:4] or list(range(min(4, n)))
    fig, axes = plt.subplots(len(show), 1, figsize=(9, 2.6 * len(show)), squeeze=False)
    for ax, i in zip(axes[:, 0], show):
        run = diag.datas[i].run
        ax.plot(run.t, run.v_ms / KMH, "k", lw=1.2, label="recorded v")
        ax.plot(run.t, run.v_axles_ms[:, 0] / KMH, color="0.6", lw=0.6, label="recorded v1")
        fitted = best.evaluation if best else None
        for ev, lab, col in ((diag.base_eval, "base", "tab:red"), (fitted, "fitted", "tab:blue")):
            if ev is None:
                continue
            sims = ev.sims_closed if ev.sims_closed and ev.sims_closed[i] is not None else ev.sims_open
            kind = "closed loop" if sims is ev.sims_closed else "open loop"
            if sims and sims[i] is not None:
                s = sims[i]
                ax.plot(s.t, s.v_ms / KMH, color=col, lw=1.0, label=f"{lab} v ({kind})")
        ax.set_title(f"{run.name}: {run.meta.v0_kmh:g} km/h, condition {run.meta.condition or 'unknown'}", fontsize=9)
        ax.set_ylabel("km/h")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _ranking(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rk = res["ranking"]
    if not rk:
        return
    fig, ax = plt.subplots(figsize=(7, 0.4 * len(rk) + 1.2))
    y = np.arange(len(rk))[::-1]
    vals = [r["heldout_gap_closed"] for r in rk]
    lo = [r["heldout_gap_closed"] - r["ci90"][0] for r in rk]
    hi = [r["ci90"][1] - r["heldout_gap_closed"] for r in rk]
    ax.barh(y, vals, xerr=[lo, hi], color="tab:blue", alpha=0.7, capsize=3)
    ax.set_yticks(y, [r["effect"] for r in rk])
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlim(max(-1.0, min(vals + [0]) - 0.2), 1.1)
    ax.set_xlabel("fraction of the held-out gap closed (bootstrap 90 %)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _fmt(x, nd=3):
    return "-" if x is None else (f"{x:.{nd}f}" if isinstance(x, float) else str(x))


def write_report(diag, res: dict, out: Path, refused: list, command: str = "") -> None:
    """Write ``report.md`` and its figures into ``out``."""
    figs = {}
    for name, fn in (
        ("heatmap", lambda p: _heatmap(diag, p)),
        ("profiles", lambda p: _profiles(diag, p)),
        ("ranking", lambda p: _ranking(res, p)),
    ):
        p = out / f"{name}.png"
        try:
            fn(p)
            if p.exists():
                figs[name] = p.name
        except Exception as e:  # noqa: BLE001 - a figure must never lose the diagnosis
            figs[name] = None
            print(f"warning: figure {name} failed: {e}")
    v = res["verdict"]
    L = ["# Sim-to-real gap diagnosis", ""]
    if command:
        L += [f"`{command}`", ""]
    L += [f"**Verdict: {v['status']}**" + (f" — `{v['effect']}`" if v.get("effect") else ""), ""]
    for k in ("reason", "where"):
        if v.get(k):
            L.append(f"- {k}: {v[k]}")
    L += [
        "",
        f"{res['runs']} runs, base effects: {', '.join(res['base_effects']) or 'none (the base model)'}; "
        f"candidates: {', '.join(res['candidates'])}.",
        "",
    ]
    g = res["gap_relative_to_noise"]
    L += [
        f"Base-model gap over its noise floor: {g['value']:.3f} (90 % CI {_fmt(g['ci90'][0])}..{_fmt(g['ci90'][1])})"
        " — the ratio of the summed per-run gap above the floor to the summed floor.",
        "",
    ]
    L += [
        "## Gap before and after (EN 15595 metrics, held-out runs)",
        "",
        "| metric | before | after |",
        "|---|---|---|",
    ]
    for k in ("distance_error_pct", "speed_error_max_kmh", "as_error_pct", "validated_fraction"):
        L.append(f"| {k} | {_fmt(res['gap_before'][k])} | {_fmt(res['gap_after'][k])} |")
    L += [
        "",
        "Whole-run metrics: closed loop with the recorded controller where it is known, else the open-loop "
        "replay of the recorded cmd; means weighted by each run's conditioning.",
        "",
    ]
    L += ["## Where the gap lies", "", "| signal | axle | speed band [km/h] | phase | share |", "|---|---|---|---|---|"]
    for c in res["where"]:
        L.append(f"| {c['signal']} | {_fmt(c['axle'])} | {c['speed_band']} | {c['phase']} | {c['share']:.3f} |")
    if figs.get("heatmap"):
        L += ["", f"![residual heatmap]({figs['heatmap']})"]
    L += [
        "",
        "## Which effect",
        "",
        "| effect | held-out gap closed | 90 % CI | fitted parameters |",
        "|---|---|---|---|",
    ]
    for r in res["ranking"]:
        ps = ", ".join(f"{k}={val:.4g}" for k, val in r["params"].items()) or "(none)"
        L.append(f"| {r['effect']} | {r['heldout_gap_closed']:.3f} | {r['ci90'][0]:.3f}..{r['ci90'][1]:.3f} | {ps} |")
    if res.get("pair"):
        p = res["pair"]
        L += [
            "",
            f"Pair {' + '.join(p['effects'])}: {p['heldout_gap_closed']:.3f} ({p['ci90'][0]:.3f}..{p['ci90'][1]:.3f}).",
        ]
    best = diag.chosen() if getattr(diag, "ranked", None) else None
    if best is not None:
        from .core import GROUP_NAMES

        name = "+".join(c.effect for c in best.cands)
        L += [
            "",
            f"Evidence groups (a group holding {diag.opt.group_share:.0%} of the gap, or significant on "
            f"its own, must be closed at least {diag.opt.group_closed_min:.0%}):",
            "",
            f"| group | share of the gap | own gap / floor (90 % CI) | significant | closed by {name} |",
            "|---|---|---|---|---|",
        ]
        for g, v in diag.group_closure(best.parts).items():
            L.append(
                f"| {GROUP_NAMES[g]} | {v['share']:.3f} | {v['gap_rel_floor']:.3f} ({_fmt(v['ci90'][0])}.."
                f"{_fmt(v['ci90'][1])}) | {'yes' if v['significant'] else 'no'} | {_fmt(v['closed'])} |"
            )
    if figs.get("ranking"):
        L += ["", f"![ranking]({figs['ranking']})"]
    if figs.get("profiles"):
        L += ["", "## Speed profiles before and after", "", f"![speed profiles]({figs['profiles']})"]
    L += [
        "",
        "## Runs: nuisance and conditioning",
        "",
        "| run | v0 | condition | mu_a | mu_b | mu_max | t_rest factor | open-loop spread % / loss "
        "| closed-loop spread % / loss | w_open | w_closed | gap | floor | axle pattern (modulation) [km/h] |",
        "|---" * 14 + "|",
    ]
    for r in res["per_run"]:
        nu = r["nuisance"] or {}
        c = r["conditioning"]
        L.append(
            f"| {Path(r['file']).name} | {r['v0_kmh']:g} | {r['condition'] or 'unknown'} | {_fmt(nu.get('mu_a'))} "
            f"| {_fmt(nu.get('mu_b'))} | {_fmt(nu.get('mu_max'))} | {_fmt(nu.get('t_rest_factor'))} "
            f"| {_fmt(c['open_loop_spread_pct'])} / {_fmt(c.get('open_loop_spread_loss'))} "
            f"| {_fmt(c['closed_loop_spread_pct'])} / {_fmt(c.get('closed_loop_spread_loss'))} "
            f"| {_fmt(c['w_open'])} | {_fmt(c['w_closed'])} | {_fmt(r['gap'])} | {_fmt(r['floor'])} "
            f"| {_fmt(r.get('axle_bias', {}).get('modulation'))} |"
        )
    if refused:
        L += ["", "## Refused files", ""] + [f"- `{f}`: {e}" for f, e in refused]
    L += [
        "",
        "## Fitted configuration",
        "",
        "`fitted_effect_params.json` and `fitted_config.json`, whose `runs` give each run's replay command "
        "(`python -m envs.runs.replay RUN.csv --effects none,... --effect-params ... --adhesion ...`: the fitted "
        "model and, for a run of unknown condition, the adhesion its fit estimated). Method: docs/diagnosis.md.",
        "",
    ]
    (out / "report.md").write_text("\n".join(L))


def replay_command(run: str | Path, effects, params_file: Path, adhesion_file: Path | None = None) -> str:
    """The ``python -m envs.runs.replay`` command of a run on the fitted model (the effects given as the full set)."""
    import shlex

    cmd = (
        f"python -m envs.runs.replay {shlex.quote(str(run))} --effects {effects_spec(effects)} "
        f"--effect-params {shlex.quote(str(params_file))}"
    )
    if adhesion_file is not None:
        cmd += f" --adhesion {shlex.quote(str(adhesion_file))}"
    return cmd


def _replay_runs(diag, out: Path, effects) -> dict:
    """Per run: the adhesion file the fit used (runs of unknown condition) and the command that replays it.

    The command carries everything the fit used: the vehicle and test come from
    the run's own sidecar, the model from ``--effects`` and ``--effect-params``,
    and a run of unknown adhesion gets the contamination its fit estimated
    (``OUT/replay/NAME.adhesion.json``), never the replay's default condition.
    """
    from dataclasses import asdict

    rows = {}
    for d, cont, own in zip(diag.datas, diag.fitted_contaminations(), diag.fitted_run_params()):
        path = d.run.path if d.run.path else Path(f"{d.run.name}.csv")
        adh = None
        if cont is not None:
            adh = out / "replay" / f"{path.stem}.adhesion.json"
            adh.parent.mkdir(parents=True, exist_ok=True)
            write_json(adh, asdict(cont))
        params_file = out / "fitted_effect_params.json"
        if own is not None:  # the run's own restoration time (its nuisance)
            params_file = out / "replay" / f"{path.stem}.effect_params.json"
            params_file.parent.mkdir(parents=True, exist_ok=True)
            write_json(params_file, to_dict(own))
        rows[path.name] = {
            "adhesion_file": None if adh is None else str(adh),
            "condition": d.run.meta.condition,
            "replay": replay_command(path, effects, params_file, adh),
        }
    return rows


def write_all(diag, res: dict, out: Path, refused: list, command: str = "") -> dict:
    """Write every output of one diagnosis into ``out``; returns the JSON written."""
    out.mkdir(parents=True, exist_ok=True)
    res = dict(res)
    res["refused"] = [{"file": f, "error": e} for f, e in refused]
    params = diag.fitted_params()
    eff = sorted(set(res["base_effects"]) | set(params))
    res["fitted_config"] = {"effects": eff, "effect_params_file": "fitted_effect_params.json"}
    write_json(out / "diagnosis.json", res)
    write_json(out / "fitted_effect_params.json", to_dict(params))
    nuis = {Path(r["file"]).name: r["nuisance"] for r in res["per_run"]}
    write_json(
        out / "fitted_config.json",
        {
            "effects": eff,
            "effect_params": to_dict(params),
            "nuisance": nuis,
            "replay": replay_command("RUN.csv", eff, out / "fitted_effect_params.json"),
            "runs": _replay_runs(diag, out, eff),
        },
    )
    write_report(diag, res, out, refused, command)
    return res
