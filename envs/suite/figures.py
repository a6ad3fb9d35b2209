"""Figures of a campaign (PNG, matplotlib Agg), after the seeds' own plots.

- one figure per test, one column per controller, for one repetition:
  vehicle speed, ``v_ref`` and the axle speeds against time; the cylinder
  pressures; the commanded valve states per axle (F, H, V); AS(n) per axle;
- a summary chart: mean stopping distance (± std) per test and controller,
  with the test's distance limit where it has one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from envs.model.params import KMH
from envs.runs.metrics import AS_LABELS

from .metrics import valve_states
from .runner import Campaign

_AXLE_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def run_figure(camp: Campaign, test_id: str, rep: int, path: str | Path, results: dict | None = None) -> Path:
    """Write the figure of repetition ``rep`` of test ``test_id`` for every controller; return its path."""
    plt = _plt()
    from matplotlib.colors import ListedColormap

    names = [n for n in camp.controllers if (n, test_id, rep) in camp.traces]
    if not names:
        raise ValueError(f"no trace kept for test {test_id} repetition {rep}")
    test = camp.suite.test(test_id)
    nc = len(names)
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(
        4,
        nc,
        figsize=(3.6 * nc, 9.0),
        sharex="row",
        sharey="row",
        squeeze=False,
        gridspec_kw={"height_ratios": [3, 2, 1.2, 2]},
    )
    for ax in axes.flat:  # few ticks: tick objects are most of the drawing time
        ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.yaxis.set_major_locator(MaxNLocator(4))
    cmap = ListedColormap(["tab:red", "0.85", "tab:green"])  # V, H, F
    t_end = max(float(camp.traces[(n, test_id, rep)].t[-1]) for n in names)
    for c, n in enumerate(names):
        tr = camp.traces[(n, test_id, rep)]
        nax = tr.wheel_speed.shape[1]
        ax = axes[0, c]
        for i in range(nax):
            ax.plot(tr.t, tr.wheel_speed[:, i] / KMH, lw=0.8, color=_AXLE_COLOURS[i % 8], label=f"axle {i + 1}")
        ax.plot(tr.t, tr.v / KMH, color="k", lw=1.4, label="vehicle v")
        ax.plot(tr.t, tr.v_ref / KMH, color="0.4", lw=1.0, ls="--", label="v_ref")
        ttl = f"{n}"
        if results is not None:
            r = results["controllers"][n]["tests"][test_id]["runs"][rep]
            s = r["stopping_distance_m"]
            ttl += (f"  s = {s:.0f} m" if s is not None else "") + ("  pass" if r["passed"] else "  FAIL")
        ax.set_title(ttl, fontsize=9)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax = axes[1, c]
        for i in range(nax):
            ax.plot(tr.t, tr.pressure[:, i] / 1e3, lw=0.8, color=_AXLE_COLOURS[i % 8])
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax = axes[2, c]
        vs = valve_states(tr.level[:-1]) if len(tr.t) > 1 else np.zeros((1, nax), dtype=np.int8)
        ax.imshow(
            vs.T + 1,
            aspect="auto",
            cmap=cmap,
            vmin=0,
            vmax=2,
            interpolation="nearest",
            extent=(0.0, float(tr.t[-1]), nax + 0.5, 0.5),
        )
        ax.set_xlim(0.0, t_end)
        ax.set_yticks(range(1, nax + 1))
        ax.set_xlabel("t [s]", fontsize=8)
        ax = axes[3, c]
        from envs.runs.metrics import as_bands

        asb = as_bands(tr.t, tr.v, tr.wheel_speed) if len(tr.t) > 1 else np.zeros((nax, 6))
        w = 0.8 / nax
        x = np.arange(asb.shape[1])
        for i in range(nax):
            ax.bar(x + (i - (nax - 1) / 2) * w, asb[i], width=w, color=_AXLE_COLOURS[i % 8])
        ax.set_xticks(x, AS_LABELS, fontsize=7)
        if c > 0:
            for a in axes[:, c]:
                a.tick_params(labelleft=False)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3, axis="y")
        if c == 0:
            axes[0, 0].set_ylabel("speed [km/h]")
            axes[1, 0].set_ylabel("cylinder p [kPa]")
            axes[2, 0].set_ylabel("valve (axle)")
            axes[3, 0].set_ylabel("AS(n) [% of time]")
            axes[3, 0].set_xlabel("slide band [%]", fontsize=8)
            axes[0, 0].legend(fontsize=6, loc="upper right")
    fig.suptitle(
        f"{test_id}: {test.kind} {test.mode} from {test.v0_kmh:g} km/h, {test.condition}, "
        f"{test.gradient_permille:+g} ‰ — repetition {rep}   (valves: green F, grey H, red V)",
        fontsize=10,
    )
    fig.subplots_adjust(left=0.07, right=0.99, top=0.93, bottom=0.05, hspace=0.35, wspace=0.18)
    path = Path(path)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def summary_figure(results: dict, path: str | Path) -> Path:
    """Write the chart of mean stopping distance (± std) per stop test and controller; return its path."""
    plt = _plt()
    names = list(results["controllers"])
    ids = [i for i in results["tests"] if results["programme"][i]["kind"] == "stop"]
    fig, ax = plt.subplots(figsize=(max(7.0, 0.55 * len(ids) * (1 + 0.25 * len(names)) + 1.5), 4.5))
    w = 0.8 / max(1, len(names))
    x = np.arange(len(ids))
    for j, n in enumerate(names):
        T = results["controllers"][n]["tests"]
        m = [T[i]["mean"]["stopping_distance_m"] or 0.0 for i in ids]
        s = [T[i]["std"]["stopping_distance_m"] or 0.0 for i in ids]
        ax.bar(x + (j - (len(names) - 1) / 2) * w, m, width=w, yerr=s, capsize=2, label=n)
    base = results["references"]["comparison"]
    for k, i in enumerate(ids):
        crit = results["controllers"][base if base in names else names[0]]["tests"][i]["criteria"]
        for c in ("max_distance_m", "max_ratio_to"):
            lim = crit.get(c, {}).get("limit_m")
            if lim is not None:
                ax.hlines(lim, k - 0.45, k + 0.45, colors="k", linestyles="--", lw=1.2)
    ax.set_xticks(x, ids)
    ax.set_xlim(-0.6, len(ids) - 0.4)
    ax.set_ylabel("stopping distance [m]")
    ax.set_title(
        f"suite {results['suite']}: mean stopping distance ± std over {results['reps']} repetitions "
        "(dashed: the test's limit)",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.subplots_adjust(left=0.08, right=0.99, top=0.92, bottom=0.1)
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def write_figures(camp: Campaign, results: dict, out_dir: str | Path, rep: int = 0) -> dict[str, str]:
    """Write every figure under ``out_dir/figures``; return ``{"summary" | test id: path relative to out_dir}``."""
    out_dir = Path(out_dir)
    fdir = out_dir / "figures"
    fdir.mkdir(parents=True, exist_ok=True)
    out = {"summary": str(summary_figure(results, fdir / "summary_distance.png").relative_to(out_dir))}
    for i in camp.tests:
        out[i] = str(run_figure(camp, i, rep, fdir / f"{i}.png", results).relative_to(out_dir))
    return out
