"""Draw a braking run so far with matplotlib (Agg, no display): speeds, pressures, levels.

>>> import numpy as np
>>> rows = [(0.1 * k, 30.0 - k, 30.0 - k, np.full(4, 30.0 - k), np.full(4, 3e5), np.full(4, 3)) for k in range(5)]
>>> draw_run(rows).shape
(480, 640, 3)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def draw_run(rows: Sequence[tuple], title: str = "", size: tuple[int, int] = (640, 480), dpi: int = 80) -> np.ndarray:
    """Return an ``(H, W, 3)`` uint8 image of ``rows`` of ``(t, v, v_ref, v_meas[n], pressure[n], level[n])``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = size
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax_v, ax_p, ax_l = fig.subplots(3, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1.3, 1]})
    if rows:
        t = np.array([r[0] for r in rows])
        v = np.array([r[1] for r in rows]) * 3.6
        v_ref = np.array([r[2] for r in rows]) * 3.6
        vm = np.stack([r[3] for r in rows]) * 3.6
        pc = np.stack([r[4] for r in rows]) / 1e3
        lv = np.stack([r[5] for r in rows])
        ax_v.plot(t, v, color="k", lw=1.6, label="vehicle")
        ax_v.plot(t, v_ref, color="0.5", lw=1.0, ls="--", label="v_ref")
        for i in range(vm.shape[1]):
            ax_v.plot(t, vm[:, i], lw=0.9, label=f"axle {i + 1}")
            ax_p.plot(t, pc[:, i], lw=0.9)
            ax_l.step(t, lv[:, i] + 0.08 * (i - (lv.shape[1] - 1) / 2), where="post", lw=0.9)
        ax_v.legend(loc="upper right", fontsize=7, ncol=3)
    ax_v.set_ylabel("speed [km/h]")
    ax_p.set_ylabel("cylinder [kPa]")
    ax_l.set_ylabel("level")
    ax_l.set_yticks([-3, -2, -1, 0, 1, 2, 3], ["U3", "U2", "U1", "H", "P1", "P2", "P3"], fontsize=7)
    ax_l.set_xlabel("time since brake onset [s]")
    if title:
        ax_v.set_title(title, fontsize=9)
    fig.tight_layout()
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
    return img
