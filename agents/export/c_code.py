"""The C99 export: one dependency-free source and header, compiled and measured with the system's C compiler.

:func:`c_sources` writes ``wsp_policy.h`` and ``wsp_policy.c``: the weights
as ``static const float`` arrays (the normalisation statistics as ``static
const double``), no heap, no library but ``tanhf`` (where an activation is
tanh), and:

``int wsp_policy_step(const float *obs, int8_t *levels)``
    one ECU cycle: ``obs`` is the cycle's block of the env's ``ecu``
    observation (``WSP_BLOCK_SIZE`` = 6 n + 3 float32, scaled as the env
    scales it, table in the header); the history of ``WSP_HISTORY`` blocks is
    internal state (shifted, newest first, and filled with the first block
    after a reset, as the env does).  Writes one level per axle (-3..3) and
    returns 0, or on a non-finite input writes +3 (plain braking, the WSP's
    fail-safe) and returns 1 without touching the history;
``void wsp_policy_reset(void)``
    the next step starts a new run (fills the history);
``void wsp_policy_ecu_block(const double *raw, float *obs)``
    the block of the raw ECU signals (``WSP_RAW_SIZE`` = 4 n + 3, SI units),
    computed in double exactly as ``envs.rl.observation.write_obs`` does, so a
    controller fed the raw signals observes bit for bit what the env's
    policy observes;
``int wsp_policy_forward(const float *obs_full, float *net_out, int8_t *levels)``
    stateless: the whole observation (``WSP_OBS_SIZE``, all blocks) to the
    network's outputs and levels (parity checks);
``int wsp_policy_step_raw(const double *raw, int8_t *levels)``
    one ECU cycle on the raw signals (the block computed by ``wsp_policy_ecu_block``);
``wsp_policy_state`` with ``wsp_policy_init``, ``wsp_policy_step_r`` and ``wsp_policy_step_raw_r``
    the same with caller-owned state, one per vehicle (SIL harness, FMU);
``int wsp_policy_gate_params(double *params)``
    1 and the activation gate's four constants, or 0 for a policy without one.

An axle-shared network (:mod:`agents.axle_shared`; the reading of
:mod:`agents.export.source`) has its one MLP's weights once, ``static void
wsp_pool`` (mean, maximum and minimum of each feature over the axles) and
``static void wsp_axle_net`` (one axle's input, then the MLP), which
``wsp_policy_forward`` loops over the axles; everything else is as for an MLP.

A policy with an activation gate (``gate.json``, :mod:`agents.export.gate`)
has it after the network in every step: ``static void wsp_gate`` with the
Python gate's double operations in its order, and its state (per axle
``gate_active`` and ``gate_quiet``, the previous cycle's ``gate_t``) in
``wsp_policy_state``, so the library's internal state holds it too and
``wsp_policy_reset`` / ``wsp_policy_init`` clear it.  The raw steps read the
gate's inputs (``v_meas``, ``acc``, ``v_ref``, ``t``) in double and are bit
for bit the Python gated policy; the block steps decode them from the
float32 block (documented in the header as rounded).

Why the history is state and the block an input: an ECU keeps its own past,
and copying float32 values is exact, so the C history is bit for bit the
env's.  The block stays float32 as the issue's interface asks; the raw path
(``wsp_policy_ecu_block``) takes doubles, because scaling float32 speeds
would round before the division the env does in double, and one such ulp can
flip a near-tied level and with it the rest of the run.

Summation is in the order of the loops (no ``-ffast-math``, no FMA
contraction: ISO C mode turns contraction off), so the C results do not depend
on the optimisation level; they differ from torch's float32 sums only by
rounding (about 1e-7 of the values).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from .layout import block_entries, raw_entries
from .source import Source

CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-O2"]
BASENAME = "wsp_policy"
# the chain of calls of one wsp_policy_step (for the stack figure)
STEP_CHAIN = (
    "wsp_policy_step",
    "wsp_policy_step_r",
    "wsp_net_step",
    "wsp_gate",
    "wsp_policy_forward",
    "wsp_pool",
    "wsp_axle_net",
    "wsp_dense",
    "wsp_activate",
    "wsp_head",
)
STEP_CHAIN_RAW = (
    "wsp_policy_step_raw",
    "wsp_policy_step_raw_r",
    "wsp_policy_step_r",
    "wsp_net_step",
    "wsp_gate",
    "wsp_policy_forward",
    "wsp_pool",
    "wsp_axle_net",
    "wsp_dense",
    "wsp_activate",
    "wsp_head",
)  # step_r: ungated only; wsp_pool and wsp_axle_net: the axle-shared network


def _f32(x: float) -> str:
    """A C float literal that reads back as exactly the float32 ``x``."""
    s = np.format_float_scientific(np.float32(x), unique=True, trim="-", exp_digits=2)
    return s.replace("+", "") + "f"


def _f64(x: float) -> str:
    """A C double literal that reads back as exactly ``x``."""
    s = repr(float(x))
    return s if any(c in s for c in ".en") else s + ".0"


def _array(ctype: str, name: str, values, fmt, per_line: int = 6) -> str:
    vals = [fmt(v) for v in np.asarray(values).ravel()]
    lines = [", ".join(vals[i : i + per_line]) for i in range(0, len(vals), per_line)]
    return f"static const {ctype} {name}[{len(vals)}] = {{\n    " + ",\n    ".join(lines) + "\n};\n"


def _header(src: Source) -> str:
    n, B, H = src.n_axles, src.block_size, src.history
    rows = []
    for k, e in enumerate(block_entries(n, src.v_scale)):
        rows.append(
            f" *   [{k:3d}] {e['name']:<14} {e['definition']:<42} [{e['unit']}] in [{e['low']:g}, {e['high']:g}]"
        )
    raws = [f" *   [{k:3d}] {e['name']:<14} {e['definition']:<50} [{e['unit']}]" for k, e in enumerate(raw_entries(n))]
    out_what = "7 logits per axle" if src.head == "argmax" else "the squashed action u in [-1, 1] per axle"
    net_doc = ""
    if src.shared:
        widths = ", ".join(str(layer.n_out) for layer in src.layers[:-1])
        net_doc = (
            f"\n * Network: axle-shared (agents.axle_shared.AxleSharedPolicy), one MLP [{widths}] applied to "
            f"each axle on\n * its own features, their mean, max and min over the axles and the vehicle's "
            f"features (wsp_policy.c)."
        )
    m = src.meta
    gate_doc, gate_defs, gate_fields = "", "#define WSP_GATED 0\n", ""
    gate_state = ", and the activation gate" if src.gated else ""
    if src.gated:
        from .gate import constants

        c = constants(src.gate)
        gate_doc = f"""
 *
 * Activation gate (gate.json of the policy folder; agents.gated.GatedPolicy, baselines.ecu.SlideActivation):
 * the levels are the network's on active axles, +3 on passive ones; the network sees every cycle.  Per axle:
 *   sigma = (v_ref - v_meas[i]) / (1 / 3.6) [km/h];
 *   slide = sigma >= max(c_on, q_on v_ref / (1 / 3.6)) or acc[i] < a_on;
 *   active |= slide; quiet = (active and not slide) ? quiet + dt : 0; active &= quiet < t_release - 1e-9;
 * dt = max(t - t_prev, 0), 0 at a run's first cycle.  Constants: c_on = {c["c_on"]!r} km/h, q_on = {c["q_on"]!r},
 * a_on = {c["a_on"]!r} m/s2, t_release = {c["t_release"]!r} s.  The state (active, quiet, t_prev) is part of
 * wsp_policy_state; the reset clears it (every axle passive).
 * The raw steps (wsp_policy_step_raw, wsp_policy_step_raw_r, the FMU) read v_meas, acc, v_ref and t in double:
 * their levels are bit for bit the Python policy's; a non-finite raw signal gives +3 and leaves the state as it was.
 * The block steps (wsp_policy_step, wsp_policy_step_r) decode the gate's inputs from the float32 block
 * (sigma_kmh * 30, acc * 10, v_ref * V_s, t * 100), which rounds them: a decision can differ where a slide or
 * deceleration lies within float32 rounding of its threshold."""
        gate_defs = (
            f"#define WSP_GATED 1\n"
            f"#define WSP_GATE_C_ON {_f64(c['c_on'])} /* [km/h] */\n"
            f"#define WSP_GATE_Q_ON {_f64(c['q_on'])} /* [-] per km/h of v_ref */\n"
            f"#define WSP_GATE_A_ON ({_f64(c['a_on'])}) /* [m/s2] */\n"
            f"#define WSP_GATE_T_RELEASE {_f64(c['t_release'])} /* [s] */\n"
        )
        gate_fields = """    int32_t gate_active[WSP_N_AXLES]; /* gate: 1 while the axle is active */
    double gate_quiet[WSP_N_AXLES]; /* gate: [s] quiet time of an active axle */
    double gate_t; /* gate: [s] the input t of the previous cycle */
"""
    return f"""/* {BASENAME}.h: a WSP policy exported by python -m agents.export (do not edit).
 *
 * Source run {m.get("source_run")} (model.zip sha256 {m.get("source_model_sha256", "")[:16]}..., commit
 * {m.get("source_commit")}); env {src.record["env_id"]}, preset {src.record["preset"]}, {src.record["algo"]}.
 * ECU cycle {src.ecu_cycle_s:g} s: call wsp_policy_step (or wsp_policy_step_raw) once per cycle.
 *
 * Block of one cycle (WSP_BLOCK_SIZE float32, value = clip(quantity / scale, low, high); V_s = {src.v_scale!r} m/s):
{chr(10).join(rows)}
 *
 * Raw ECU signals (WSP_RAW_SIZE double, for wsp_policy_ecu_block and the FMU):
{chr(10).join(raws)}
 *
 * Levels: one int8_t per axle, -3..3 (U3 = vent fast ... P3 = full pressure).
 * Network output (wsp_policy_forward, the network alone): {out_what}.{net_doc}{gate_doc}
 */
#ifndef WSP_POLICY_H
#define WSP_POLICY_H

#include <stdint.h>

#define WSP_N_AXLES {n}
#define WSP_HISTORY {H}
#define WSP_BLOCK_SIZE {B}
#define WSP_OBS_SIZE {H * B}
#define WSP_RAW_SIZE {src.raw_size}
#define WSP_NET_OUT_SIZE {src.out_size}
#define WSP_ECU_CYCLE_S {_f64(src.ecu_cycle_s)}
#define WSP_OK 0
#define WSP_BAD_INPUT 1
{gate_defs}
/* The policy's state for one vehicle: the history of blocks, newest first{gate_state}. */
typedef struct wsp_policy_state {{
    float obs[WSP_OBS_SIZE];
    int32_t started; /* 0 until the first step after a reset */
{gate_fields}}} wsp_policy_state;

void wsp_policy_init(wsp_policy_state *state);
int wsp_policy_step_r(wsp_policy_state *state, const float *obs, int8_t *levels);
int wsp_policy_step_raw_r(wsp_policy_state *state, const double *raw, int8_t *levels);

/* The same on the library's internal state (one vehicle); wsp_policy_reset starts a new run. */
void wsp_policy_reset(void);
int wsp_policy_step(const float *obs, int8_t *levels);
int wsp_policy_step_raw(const double *raw, int8_t *levels);

void wsp_policy_ecu_block(const double *raw, float *obs);
int wsp_policy_forward(const float *obs_full, float *net_out, int8_t *levels);

/* Sizes, for hosts that load the compiled library (SIL): n_axles, history, block, raw, obs, net_out, state bytes. */
void wsp_policy_dims(int32_t *dims);
/* The activation gate's constants c_on, q_on, a_on, t_release into params[4]; returns 1, or 0 without a gate. */
int wsp_policy_gate_params(double *params);

#endif /* WSP_POLICY_H */
"""


def _source(src: Source) -> str:
    n = src.n_axles
    if src.shared:  # the per-axle MLP's buffers: its input (27 H) and its layers
        width = max([src.layers[0].n_in] + [layer.n_out for layer in src.layers])
    else:
        width = max([src.obs_size] + [layer.n_out for layer in src.layers])
    libm = any(layer.activation == "tanh" for layer in src.layers) or src.head == "squash"
    parts = [
        f"""/* {BASENAME}.c: the policy of {BASENAME}.h (generated; do not edit).
 *
 * Dependency-free C99: no heap{", tanhf from libm" if libm else ", no libm"}.
 * Compile as ISO C (gcc -std=c99 ...): floating-point contraction (FMA) stays off, so sums run in loop order.
 * No -ffast-math: the code relies on IEEE float and double arithmetic, and on x != x for NaN.
 */
#include "{BASENAME}.h"
"""
        + ("#include <math.h>\n" if libm else "")
        + f"""
#define WSP_WIDTH {width} /* the widest layer (or the {"per-axle input" if src.shared else "input"}) */
#define WSP_V_SCALE {_f64(src.v_scale)} /* [m/s] V_s of the preset */
#define WSP_SIGMA_PER_MPS {_f64(3.6 / 30.0)} /* km/h per m/s over the slide scale of 30 km/h */
"""
    ]
    if src.mean is not None:
        parts.append(f"#define WSP_CLIP_OBS {_f64(src.clip_obs)}\n\n")
        parts.append("/* normalisation: (obs - mean) / std in double, std = sqrt(var + epsilon) */\n")
        parts.append(_array("double", "wsp_mean", src.mean, _f64, 4))
        parts.append(_array("double", "wsp_std", src.std, _f64, 4))
    if src.shared:
        F, G = src.axle_features, src.vehicle_features
        parts.append(f"""
/* The axle-shared network: one MLP (the layers below) applied to each axle, the same weights for every axle.
   Axle i's input (WSP_AXLE_IN = 27 H values): its own features (6 H: feature f of block j, obs[j B + f n + i], at
   6 j + f), the mean, the maximum and the minimum of the same features over all axles (6 H each), then the
   vehicle's features (3 H: feature g of block j, obs[j B + 6 n + g], at 3 j + g).  Its 7 outputs are axle i's
   logits, net_out[7 i .. 7 i + 6]. */
#define WSP_AXLE_FEATURES {F}
#define WSP_VEHICLE_FEATURES {G}
#define WSP_AXLE_IN {4 * F + G}
""")
    for k, layer in enumerate(src.layers):
        what = "per-axle layer" if src.shared else "layer"
        parts.append(
            f"\n/* {what} {k}: {layer.n_in} -> {layer.n_out}, {layer.activation or 'linear'}; "
            "weights row-major (out, in) */\n"
        )
        parts.append(_array("float", f"wsp_w{k}", layer.weight, _f32))
        parts.append(_array("float", f"wsp_b{k}", layer.bias, _f32))
    parts.append("""
/* y = W x + b, the sum in loop order, the bias added last (as a GEMM does) */
static void wsp_dense(const float *w, const float *b, const float *x, int n_in, int n_out, float *y)
{
    int o, i;
    for (o = 0; o < n_out; ++o) {
        const float *row = w + (long)o * n_in;
        float acc = 0.0f;
        for (i = 0; i < n_in; ++i) {
            acc += row[i] * x[i];
        }
        y[o] = acc + b[o];
    }
}
""")
    acts = {layer.activation for layer in src.layers} - {None}
    parts.append("\nstatic void wsp_activate(float *x, int n, int kind)\n{\n    int i;\n")
    parts.append("    for (i = 0; i < n; ++i) {\n")
    if "tanh" in acts:
        parts.append("        if (kind == 1) {\n            x[i] = tanhf(x[i]);\n        }\n")
    if "relu" in acts:
        parts.append("        if (kind == 2) {\n            x[i] = x[i] > 0.0f ? x[i] : 0.0f;\n        }\n")
    parts.append("    }\n" + ("    (void)x;\n    (void)kind;\n" if not acts else "") + "}\n")
    if src.head == "argmax":
        parts.append(f"""
/* PPO: level = argmax of the axle's 7 logits - 3 (the first on a tie, as numpy and torch) */
static void wsp_head(float *y, int8_t *levels)
{{
    int a, k;
    for (a = 0; a < {n}; ++a) {{
        const float *v = y + 7 * a;
        int best = 0;
        for (k = 1; k < 7; ++k) {{
            if (v[k] > v[best]) {{
                best = k;
            }}
        }}
        levels[a] = (int8_t)(best - 3);
    }}
}}
""")
    else:
        parts.append(f"""
/* SAC: u = tanh(mu); SB3's unscaling in float32 (-1 + 0.5 (u + 1) 2), then the continuous wrapper's
   index rint(3 (x + 1)) in double (round half to even), clipped to 0..6; level = index - 3 */
static void wsp_head(float *y, int8_t *levels)
{{
    int a;
    for (a = 0; a < {n}; ++a) {{
        float u = tanhf(y[a]);
        float s = u + 1.0f;
        double e;
        int k;
        s = 0.5f * s;
        s = s * 2.0f;
        s = -1.0f + s;
        y[a] = u;
        e = ((double)s + 1.0) * 3.0;
        if (!(e > 0.0)) {{
            k = 0;
        }} else if (e >= 6.0) {{
            k = 6;
        }} else {{
            double f;
            k = (int)e;
            f = e - (double)k;
            if (f > 0.5 || (f == 0.5 && (k & 1))) {{
                k += 1;
            }}
        }}
        levels[a] = (int8_t)(k - 3);
    }}
}}
""")
    norm = ""
    if src.mean is not None:
        norm = """        double z = ((double)obs_full[i] - wsp_mean[i]) / wsp_std[i];
        if (z < -WSP_CLIP_OBS) {
            z = -WSP_CLIP_OBS;
        }
        if (z > WSP_CLIP_OBS) {
            z = WSP_CLIP_OBS;
        }
        a[i] = (float)z;
"""
    else:
        norm = "        a[i] = obs_full[i];\n"
    if src.shared:
        parts.append(_shared_forward(src, norm.replace("a[i]", "x[i]")))
        parts.append(_state_code(src))
        return "".join(parts)
    calls = []
    cur, other = "a", "b"
    for k, layer in enumerate(src.layers):
        kind = {"tanh": 1, "relu": 2}.get(layer.activation or "", 0)
        calls.append(f"    wsp_dense(wsp_w{k}, wsp_b{k}, {cur}, {layer.n_in}, {layer.n_out}, {other});\n")
        if kind:
            calls.append(f"    wsp_activate({other}, {layer.n_out}, {kind});\n")
        cur, other = other, cur
    parts.append(f"""
int wsp_policy_forward(const float *obs_full, float *net_out, int8_t *levels)
{{
    float a[WSP_WIDTH];
    float b[WSP_WIDTH];
    int i;
    for (i = 0; i < WSP_OBS_SIZE; ++i) {{
{norm}    }}
{"".join(calls)}    wsp_head({cur}, levels);
    if (net_out) {{
        for (i = 0; i < WSP_NET_OUT_SIZE; ++i) {{
            net_out[i] = {cur}[i];
        }}
    }}
    return WSP_OK;
}}

""")
    parts.append(_state_code(src))
    return "".join(parts)


def _layer_calls(src: Source, first: str, last: str) -> str:
    """The dense layers from buffer ``first`` on, through ``a`` and ``b``, the last one into ``last``."""
    calls, cur = [], first
    for k, layer in enumerate(src.layers):
        dst = last if k == len(src.layers) - 1 else ("b" if cur == "a" else "a")
        kind = {"tanh": 1, "relu": 2}.get(layer.activation or "", 0)
        calls.append(f"    wsp_dense(wsp_w{k}, wsp_b{k}, {cur}, {layer.n_in}, {layer.n_out}, {dst});\n")
        if kind:
            calls.append(f"    wsp_activate({dst}, {layer.n_out}, {kind});\n")
        cur = dst
    return "".join(calls)


def _shared_forward(src: Source, norm: str) -> str:
    """``wsp_policy_forward`` of the axle-shared network: normalise, pool over the axles, the MLP per axle, head."""
    return f"""
/* mean, maximum and minimum over the axles of each own feature of the (normalised) observation x:
   pooled[k], pooled[WSP_AXLE_FEATURES + k], pooled[2 WSP_AXLE_FEATURES + k] for feature k = 6 j + f;
   the mean is the sum in axle order over the axle count, in float */
static void wsp_pool(const float *x, float *pooled)
{{
    int j, f, i;
    for (j = 0; j < WSP_HISTORY; ++j) {{
        for (f = 0; f < 6; ++f) {{
            const float *v = x + j * WSP_BLOCK_SIZE + f * WSP_N_AXLES;
            const int k = 6 * j + f;
            float sum = v[0], hi = v[0], lo = v[0];
            for (i = 1; i < WSP_N_AXLES; ++i) {{
                sum += v[i];
                hi = v[i] > hi ? v[i] : hi;
                lo = v[i] < lo ? v[i] : lo;
            }}
            pooled[k] = sum / (float)WSP_N_AXLES;
            pooled[WSP_AXLE_FEATURES + k] = hi;
            pooled[2 * WSP_AXLE_FEATURES + k] = lo;
        }}
    }}
}}

/* the shared MLP on axle `axle`: its input from x and the pooled features, its 7 logits into out */
static void wsp_axle_net(const float *x, const float *pooled, int axle, float *out)
{{
    float a[WSP_WIDTH];
    float b[WSP_WIDTH];
    int j, f, k;
    for (j = 0; j < WSP_HISTORY; ++j) {{
        for (f = 0; f < 6; ++f) {{
            a[6 * j + f] = x[j * WSP_BLOCK_SIZE + f * WSP_N_AXLES + axle];
        }}
        for (f = 0; f < 3; ++f) {{
            a[4 * WSP_AXLE_FEATURES + 3 * j + f] = x[j * WSP_BLOCK_SIZE + 6 * WSP_N_AXLES + f];
        }}
    }}
    for (k = 0; k < 3 * WSP_AXLE_FEATURES; ++k) {{
        a[WSP_AXLE_FEATURES + k] = pooled[k];
    }}
{_layer_calls(src, "a", "out")}}}

int wsp_policy_forward(const float *obs_full, float *net_out, int8_t *levels)
{{
    float x[WSP_OBS_SIZE];
    float pooled[3 * WSP_AXLE_FEATURES];
    float y[WSP_NET_OUT_SIZE];
    int i;
    for (i = 0; i < WSP_OBS_SIZE; ++i) {{
{norm}    }}
    wsp_pool(x, pooled);
    for (i = 0; i < WSP_N_AXLES; ++i) {{
        wsp_axle_net(x, pooled, i, y + 7 * i);
    }}
    wsp_head(y, levels);
    if (net_out) {{
        for (i = 0; i < WSP_NET_OUT_SIZE; ++i) {{
            net_out[i] = y[i];
        }}
    }}
    return WSP_OK;
}}

"""


def _state_code(src: Source) -> str:
    """The stateful part of the C source: init, the steps (network, then the gate where there is one), dims."""
    gated = src.gated
    net_step = "wsp_net_step" if gated else "wsp_policy_step_r"
    out = [
        """
void wsp_policy_init(wsp_policy_state *state)
{
    int i;
    for (i = 0; i < WSP_OBS_SIZE; ++i) {
        state->obs[i] = 0.0f;
    }
    state->started = 0;
"""
        + (
            """    for (i = 0; i < WSP_N_AXLES; ++i) {
        state->gate_active[i] = 0;
        state->gate_quiet[i] = 0.0;
    }
    state->gate_t = 0.0;
"""
            if gated
            else ""
        )
        + "}\n"
    ]
    out.append(
        ("\n/* the network's step: history, then the network's levels */\nstatic int " if gated else "\nint ")
        + net_step
        + """(wsp_policy_state *state, const float *obs, int8_t *levels)
{
    int i, j;
    for (i = 0; i < WSP_BLOCK_SIZE; ++i) {
        if (!(obs[i] - obs[i] == 0.0f)) { /* NaN or infinite */
            for (j = 0; j < WSP_N_AXLES; ++j) {
                levels[j] = 3;
            }
            return WSP_BAD_INPUT;
        }
    }
    if (state->started) { /* shift the history by one block, oldest out */
        for (i = (WSP_HISTORY - 1) * WSP_BLOCK_SIZE - 1; i >= 0; --i) {
            state->obs[i + WSP_BLOCK_SIZE] = state->obs[i];
        }
    }
    for (i = 0; i < WSP_BLOCK_SIZE; ++i) {
        state->obs[i] = obs[i];
    }
    if (!state->started) { /* a run's first cycle: every block is the onset view */
        for (j = 1; j < WSP_HISTORY; ++j) {
            for (i = 0; i < WSP_BLOCK_SIZE; ++i) {
                state->obs[j * WSP_BLOCK_SIZE + i] = obs[i];
            }
        }
        state->started = 1;
    }
    return wsp_policy_forward(state->obs, 0, levels);
}
"""
    )
    if gated:
        from .gate import constants

        out.append(f"""
#define WSP_KMH {_f64(constants(src.gate)["kmh"])} /* [m/s per km/h]: 1 / 3.6 */
#define WSP_GATE_T_RELEASE_EPS {_f64(constants(src.gate)["t_release_eps"])} /* [s] t_release - 1e-9, in double */

/* The activation gate (baselines.ecu.SlideActivation), in the Python gate's double operations and order:
   sigma_kmh and acc per axle, v_ref_kmh and t of this cycle; fresh: the run's first cycle (dt = 0). */
static void wsp_gate(wsp_policy_state *state, int fresh, const double *sigma_kmh, const double *acc, double vref_kmh,
                     double t, const int8_t *net, int8_t *levels)
{{
    double dt = 0.0;
    double thr = WSP_GATE_Q_ON * vref_kmh;
    int i;
    if (!fresh) {{
        dt = t - state->gate_t;
        if (!(dt > 0.0)) {{
            dt = 0.0;
        }}
    }}
    if (WSP_GATE_C_ON >= thr) {{
        thr = WSP_GATE_C_ON;
    }}
    state->gate_t = t;
    for (i = 0; i < WSP_N_AXLES; ++i) {{
        const int slide = sigma_kmh[i] >= thr || acc[i] < WSP_GATE_A_ON;
        int active = state->gate_active[i] || slide;
        double quiet = (active && !slide) ? state->gate_quiet[i] + dt : 0.0;
        if (!(quiet < WSP_GATE_T_RELEASE_EPS)) {{
            active = 0;
        }}
        state->gate_active[i] = active;
        state->gate_quiet[i] = active ? quiet : 0.0;
        levels[i] = active ? net[i] : (int8_t)3;
    }}
}}

/* one cycle on one block: the network, then the gate on its inputs decoded from the block (float32-rounded) */
int wsp_policy_step_r(wsp_policy_state *state, const float *obs, int8_t *levels)
{{
    int8_t net[WSP_N_AXLES];
    double sigma[WSP_N_AXLES], acc[WSP_N_AXLES];
    const int fresh = !state->started;
    int i, rc;
    rc = wsp_net_step(state, obs, net);
    if (rc != WSP_OK) {{
        for (i = 0; i < WSP_N_AXLES; ++i) {{
            levels[i] = 3;
        }}
        return rc;
    }}
    for (i = 0; i < WSP_N_AXLES; ++i) {{
        sigma[i] = (double)obs[3 * WSP_N_AXLES + i] * 30.0;
        acc[i] = (double)obs[WSP_N_AXLES + i] * 10.0;
    }}
    wsp_gate(state, fresh, sigma, acc, (double)obs[6 * WSP_N_AXLES] * WSP_V_SCALE / WSP_KMH,
             (double)obs[6 * WSP_N_AXLES + 2] * 100.0, net, levels);
    return WSP_OK;
}}
""")
    out.append("""
/* min(max(x, lo), hi) as the env's _clip */
static double wsp_clip(double x, double lo, double hi)
{
    double y = lo > x ? lo : x;
    return hi < y ? hi : y;
}

void wsp_policy_ecu_block(const double *raw, float *obs)
{
    const int n = WSP_N_AXLES;
    const double vref = raw[4 * n];
    const double inv_ref = 1.0 / (0.5 > vref ? 0.5 : vref);
    int i;
    for (i = 0; i < n; ++i) {
        const double vi = raw[i];
        const double sig = vref - vi;
        obs[i] = (float)wsp_clip(vi / WSP_V_SCALE, -0.1, 1.5);
        obs[n + i] = (float)wsp_clip(raw[n + i] / 10.0, -5.0, 5.0);
        obs[2 * n + i] = (float)wsp_clip(sig * inv_ref, -1.0, 1.0);
        obs[3 * n + i] = (float)wsp_clip(sig * WSP_SIGMA_PER_MPS, -6.0, 6.0);
        obs[4 * n + i] = (float)(raw[2 * n + i] / 3.0);
        obs[5 * n + i] = (float)(raw[3 * n + i] / 2.0);
    }
    obs[6 * n] = (float)wsp_clip(vref / WSP_V_SCALE, -0.1, 1.5);
    obs[6 * n + 1] = (float)wsp_clip(raw[4 * n + 1] / 1.0, 0.0, 1.0);         /* demand / p_max, p_max = 1 */
    obs[6 * n + 2] = (float)wsp_clip(raw[4 * n + 2] * 1.0 / 100.0, 0.0, 10.0); /* cycles * dt / 100, dt = t */
}
""")
    if not gated:
        out.append("""
int wsp_policy_step_raw_r(wsp_policy_state *state, const double *raw, int8_t *levels)
{
    float block[WSP_BLOCK_SIZE];
    wsp_policy_ecu_block(raw, block);
    return wsp_policy_step_r(state, block, levels);
}
""")
    else:
        out.append("""
/* one cycle on the raw signals: the network on their block, then the gate on v_meas, acc, v_ref and t in double
   (a non-finite raw signal: every level +3, the state as it was) */
int wsp_policy_step_raw_r(wsp_policy_state *state, const double *raw, int8_t *levels)
{
    float block[WSP_BLOCK_SIZE];
    int8_t net[WSP_N_AXLES];
    double sigma[WSP_N_AXLES];
    const double vref = raw[4 * WSP_N_AXLES];
    const int fresh = !state->started;
    int i, rc;
    for (i = 0; i < WSP_RAW_SIZE; ++i) {
        if (!(raw[i] - raw[i] == 0.0)) { /* NaN or infinite */
            int j;
            for (j = 0; j < WSP_N_AXLES; ++j) {
                levels[j] = 3;
            }
            return WSP_BAD_INPUT;
        }
    }
    wsp_policy_ecu_block(raw, block);
    rc = wsp_net_step(state, block, net);
    if (rc != WSP_OK) {
        for (i = 0; i < WSP_N_AXLES; ++i) {
            levels[i] = 3;
        }
        return rc;
    }
    for (i = 0; i < WSP_N_AXLES; ++i) {
        sigma[i] = (vref - raw[i]) / WSP_KMH; /* as the plant's sigma_kmh */
    }
    wsp_gate(state, fresh, sigma, raw + WSP_N_AXLES, vref / WSP_KMH, raw[4 * WSP_N_AXLES + 2], net, levels);
    return WSP_OK;
}
""")
    params = (
        (
            "    params[0] = WSP_GATE_C_ON;\n    params[1] = WSP_GATE_Q_ON;\n    params[2] = WSP_GATE_A_ON;\n"
            "    params[3] = WSP_GATE_T_RELEASE;\n    return 1;\n"
        )
        if gated
        else "    (void)params;\n    return 0;\n"
    )
    init = (
        "static wsp_policy_state wsp_default_state; /* zero: as after wsp_policy_reset */"
        if gated
        else "static wsp_policy_state wsp_default_state = {{0.0f}, 0};"
    )
    out.append(f"""
{init}

void wsp_policy_reset(void)
{{
    wsp_policy_init(&wsp_default_state);
}}

int wsp_policy_step(const float *obs, int8_t *levels)
{{
    return wsp_policy_step_r(&wsp_default_state, obs, levels);
}}

int wsp_policy_step_raw(const double *raw, int8_t *levels)
{{
    return wsp_policy_step_raw_r(&wsp_default_state, raw, levels);
}}

void wsp_policy_dims(int32_t *dims)
{{
    dims[0] = WSP_N_AXLES;
    dims[1] = WSP_HISTORY;
    dims[2] = WSP_BLOCK_SIZE;
    dims[3] = WSP_RAW_SIZE;
    dims[4] = WSP_OBS_SIZE;
    dims[5] = WSP_NET_OUT_SIZE;
    dims[6] = (int32_t)sizeof(wsp_policy_state);
}}

int wsp_policy_gate_params(double *params)
{{
{params}}}
""")
    return "".join(out)


def c_sources(src: Source) -> tuple[str, str]:
    """``(header, source)`` texts of the C export of ``src`` (see the module docstring)."""
    return _header(src), _source(src)


def write_c(src: Source, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``wsp_policy.h`` and ``wsp_policy.c`` into ``out_dir``; return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    h, c = c_sources(src)
    hp, cp = out / f"{BASENAME}.h", out / f"{BASENAME}.c"
    hp.write_text(h)
    cp.write_text(c)
    return hp, cp


def compiler() -> str:
    """The C compiler (``$CC``, else gcc or cc); ``ValueError`` when there is none."""
    for cand in (os.environ.get("CC"), "gcc", "cc"):
        if cand and shutil.which(cand):
            return cand
    raise ValueError("no C compiler found (set CC, or install gcc)")


def _run(cmd: list[str], what: str) -> None:
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if p.returncode != 0:
        raise ValueError(f"{what} failed ({' '.join(cmd)}):\n{(p.stderr or p.stdout).strip()[:4000]}")


def build_shared(sources: list[Path], out: Path, include: list[Path] = (), isystem: list[Path] = ()) -> Path:
    """Compile ``sources`` with :data:`CFLAGS` into the shared library ``out`` (``-lm`` linked)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [
        compiler(),
        *CFLAGS,
        "-fPIC",
        "-shared",
        *[f"-I{p}" for p in include],
        *[a for p in isystem for a in ("-isystem", str(p))],
        *map(str, sources),
        "-o",
        str(out),
        "-lm",
    ]
    _run(cmd, "compiling the C export")
    return out


def footprint(src: Source, c_file: Path) -> dict:
    """Weight bytes, multiply-accumulates per cycle, the stack of one step (gcc ``-fstack-usage``) and the state."""
    weights = sum(layer.weight.size + layer.bias.size for layer in src.layers) * 4
    norm = 0 if src.mean is None else 2 * src.obs_size * 8
    stack = {}
    with tempfile.TemporaryDirectory() as tmp:
        obj = Path(tmp) / "p.o"
        _run([compiler(), *CFLAGS, "-fstack-usage", "-c", str(c_file), "-o", str(obj)], "compiling the C export")
        su = obj.with_suffix(".su")
        if su.is_file():
            for line in su.read_text().splitlines():
                m = re.match(r".*:(\w+)\s+(\d+)\s+(\w+)", line)
                if m:
                    stack[m.group(1)] = int(m.group(2))
    chain = sum(stack.get(f, 0) for f in STEP_CHAIN)  # upper bound: functions inlined into others count 0
    chain_raw = sum(stack.get(f, 0) for f in STEP_CHAIN_RAW if not (src.gated and f == "wsp_policy_step_r"))
    n = src.n_axles
    return {
        "network": src.network,
        "weight_bytes": int(weights),
        "normalisation_bytes": int(norm),
        "macs_per_cycle": src.macs(),
        "activations_per_cycle": src.tanh_count(),
        "pool_ops_per_cycle": src.pool_ops(),
        "stack_bytes_step": int(chain),
        "stack_bytes_step_raw": int(chain_raw),
        "stack_by_function": stack,
        "state_bytes": state_bytes(src),
        "gated": src.gated,
        # the gate's double operations per cycle on the raw path: n + 1 divisions, n subtractions, a multiply,
        # n additions, a subtraction; its comparisons are not counted
        "gate_double_ops": 3 * n + 3 if src.gated else 0,
    }


def state_bytes(src: Source) -> int:
    """``sizeof(wsp_policy_state)`` on a target with 4-byte float and int32 and 8-byte aligned double."""
    base = src.obs_size * 4 + 4
    if not src.gated:
        return base
    base += 4 * src.n_axles
    return -(-base // 8) * 8 + 8 * src.n_axles + 8


_BENCH = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "wsp_policy.h"

int main(void)
{
    float obs[WSP_BLOCK_SIZE];
    double raw[WSP_RAW_SIZE];
    int8_t levels[WSP_N_AXLES];
    struct timespec t0, t1;
    long k, reps = %(reps)d;
    int i, sum = 0;
    double s;
    for (i = 0; i < WSP_BLOCK_SIZE; ++i) {
        obs[i] = 0.01f * (float)(i %% 7);
    }
    for (i = 0; i < WSP_RAW_SIZE; ++i) {
        raw[i] = 0.0;
    }
    for (i = 0; i < WSP_N_AXLES; ++i) {
        raw[i] = 30.0 - 0.2 * (double)i; /* v_meas: a slide on the later axles */
        raw[WSP_N_AXLES + i] = -1.0;      /* acc */
    }
    raw[4 * WSP_N_AXLES] = 30.0; /* v_ref */
    raw[4 * WSP_N_AXLES + 1] = 1.0; /* demand */
    wsp_policy_reset();
    for (k = 0; k < 1000; ++k) {
        sum += %(raw)d ? wsp_policy_step_raw(raw, levels) : wsp_policy_step(obs, levels);
    }
    wsp_policy_reset();
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (k = 0; k < reps; ++k) {
        if (%(raw)d) {
            raw[0] = 30.0 - 0.01 * (double)(k & 255);
            raw[4 * WSP_N_AXLES + 2] = 0.1 * (double)k; /* t */
            sum += wsp_policy_step_raw(raw, levels) + levels[0];
        } else {
            obs[0] = 0.001f * (float)(k & 255);
            sum += wsp_policy_step(obs, levels) + levels[0];
        }
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    s = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
    printf("%%.6g %%d\n", 1e6 * s / (double)reps, sum);
    return 0;
}
"""


def bench_step(c_dir: Path, reps: int = 20000, raw: bool = False) -> float:
    """[us] Mean time of one ``wsp_policy_step`` on this machine (a C program compiled with :data:`CFLAGS`).

    ``raw``: of ``wsp_policy_step_raw`` instead (the block's scaling and, where there is one, the gate included).
    """
    with tempfile.TemporaryDirectory() as tmp:
        main = Path(tmp) / "bench.c"
        exe = Path(tmp) / "bench"
        main.write_text(_BENCH % {"reps": int(reps), "raw": int(bool(raw))})
        _run(
            [compiler(), *CFLAGS, f"-I{c_dir}", str(main), str(c_dir / f"{BASENAME}.c"), "-o", str(exe), "-lm"],
            "compiling the step benchmark",
        )
        p = subprocess.run([str(exe)], capture_output=True, text=True, timeout=300)
        if p.returncode != 0:
            raise ValueError(f"the step benchmark failed: {p.stderr.strip()[:500]}")
        return float(p.stdout.split()[0])


def mcu_estimate_ms(
    fp: dict,
    mhz: float = 100.0,
    cycles_per_mac: float = 4.0,
    cycles_per_tanh: float = 200.0,
    cycles_per_norm: float = 300.0,
    obs_size: int = 0,
) -> float:
    """[ms] A rough step time on a small MCU; an estimate for sizing, not a measurement.

    ``cycles_per_mac`` per MAC (float32 FPU, flash wait states) and per operation of the axle-shared pooling,
    ``cycles_per_tanh`` per ``tanhf``, ``cycles_per_norm`` per normalised
    input and per double operation of the gate (software double).
    """
    cycles = (fp["macs_per_cycle"] + fp.get("pool_ops_per_cycle", 0)) * cycles_per_mac
    cycles += fp["activations_per_cycle"] * cycles_per_tanh
    cycles += ((obs_size if fp["normalisation_bytes"] else 0) + fp.get("gate_double_ops", 0)) * cycles_per_norm
    return cycles / (mhz * 1e3)


__all__ = [
    "BASENAME",
    "CFLAGS",
    "bench_step",
    "build_shared",
    "c_sources",
    "compiler",
    "footprint",
    "mcu_estimate_ms",
    "state_bytes",
    "write_c",
]
