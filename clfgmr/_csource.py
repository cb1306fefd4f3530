"""The C text of an export: the interface header, its implementation around the CasADi-generated
code, the example program and its Makefile (see :mod:`clfgmr.codegen`)."""

from __future__ import annotations

from collections.abc import Mapping

import casadi as ca

from ._cgated import GatedGMR, GateTables, gate_source, gated_source
from .model import GuidanceModel

__all__ = ["ERROR_CODES", "FUNCTIONS", "c_comment_text", "state_layout", "header", "source", "main_c", "makefile"]

#: Return codes of the four C functions.
ERROR_CODES = {"OK": 0, "ERR_NULL": 1, "ERR_NONFINITE_INPUT": 2, "ERR_NONFINITE_OUTPUT": 3, "ERR_EVAL": 4}
#: (C function suffix, CasADi output name, output size: "nx" or 1, one-line description)
FUNCTIONS = (
    ("velocity", "v", "nx", "closed-loop guidance f(x) = v_gmr(x) + u(x)"),
    ("gmr_velocity", "v_gmr", "nx", "the learned GMR field v_gmr(x) alone"),
    ("control", "u", "nx", "Sontag's correction u(x)"),
    ("energy", "V", 1, "the Lyapunov function V(x) (dimensionless)"),
)

def state_layout(model: GuidanceModel) -> tuple[list[str], list[str]]:
    state = model.state
    names = [state.name(i) for i in range(model.n_dims)]
    units = [state.unit(i) or "units of the demonstrations" for i in range(model.n_dims)]
    return names, units


def c_comment_text(text: str) -> str:
    """``text`` made safe inside a C block comment, by a whitelist.

    Printable ASCII except the backslash is kept; every other character (newlines, the backslash
    that would splice lines, non-ASCII) is written as ``<U+XXXX>``. Then the sequences that mean
    something inside a comment are broken: ``*/`` (end of comment), ``/*`` (a warning), ``??``
    (trigraphs, which can produce a backslash). What comes out cannot end the comment.
    """
    out = "".join(ch if " " <= ch <= "~" and ch != "\\" else f"<U+{ord(ch):04X}>" for ch in str(text))
    while "*/" in out or "/*" in out or "??" in out:
        out = out.replace("*/", "* /").replace("/*", "/ *").replace("??", "? ?")
    return out


def _frame_lines(model: GuidanceModel) -> list[str]:
    names, units = state_layout(model)
    lines = ["State x[i] (relative to the target, which is the origin):"]
    lines += [f"  x[{i}] = {n} [{u}]" for i, (n, u) in enumerate(zip(names, units))]
    lines.append("Velocities are the same units per second.")
    frame = model.state.frame
    if frame is not None:
        if frame.crs:
            lines.append(f"Local frame: projected CRS {frame.crs} (east, north in metres), origin at the target.")
        parts = ", ".join(f"{k} = {v!r}" for k, v in frame.target.to_dict().items() if v is not None)
        lines.append(f"Target: {parts}")
        if frame.heading:
            lines.append(f"Heading: {frame.heading}")
    else:
        lines.append("Frame: the frame of the demonstrations (no geodetic frame recorded).")
    if model.envelope is not None:
        caps = [f"|v[{', '.join(str(i) for i in g)}]| < {lim:.6g}" for g, lim in zip(model.envelope.groups, model.envelope.limits)]
        lines.append("Speed envelope (velocity units): " + "; ".join(caps) + " everywhere.")
    if model.margin is not None:
        m = model.margin
        lines.append(f"Disturbance margin: a disturbance below {m.speed:.6g} |x|^2/(|x|^2 + {m.radius:.6g}^2) (units/s) on "
                     f"x[{', '.join(str(i) for i in m.components)}] cannot stop V from decreasing.")
    if model.pull is not None:
        c = model.pull
        lines.append(f"Corridor pull: back across the course of the nearest of {len(c.points)} pieces of the demonstrations "
                     f"(x[{c.components[0]}], x[{c.components[1]}]) within about {c.time:.6g} s, at most the demonstrated "
                     f"speed there, fading within {c.radius:.6g} of the target; added before Sontag's formula "
                     f"(saturation {'tanh' if c.saturation == 'tanh' else 'y(27+y^2)/(27+9y^2), |y| clamped at 3'}).")
    if model.rest_radius is not None:
        radius = ", ".join(f"{model.rest_radius * float(s):.6g}" for s in model.scaling.position_scale)
        lines.append(f"Rest at the target: v(0) = 0, the GMR less its value at the target faded as "
                     f"exp(-sum_j (x_j/r_j)^2 / 2), r = ({radius}) (state units).")
    if model.decay_rate is not None:
        lines.append(f"Rate: dV/dt < -{model.decay_rate:.6g} V (1/s) wherever the envelope does not slow the guidance.")
    if model.no_go is not None:
        z = model.no_go
        lines.append(f"No-go zones: {len(z.polygons)} polygon(s), {len(z.segments)} edges (from {z.source or 'an unnamed file'}, "
                     f"sha256 {z.sha256 or '-'}); the velocity keeps {z.clearance:.6g} m clear of them (less near the berth), "
                     f"turning along them within {z.influence:.6g} m, never faster than without them; "
                     f"dV/dt < 0 is not guaranteed there.")
    if model.control_step is not None:
        st = model.control_step
        lines.append(f"Control step: the decrease beats {st.gain:.6g} x the second-order growth of V over an explicit "
                     f"Euler step of {st.period:.6g} s along the nominal field (call velocity at that period)."
                     + (" The guidance is slowed where such a step along it would add to V, to second order, as much "
                        "as it takes off." if st.slow else ""))
    return [c_comment_text(s) for s in lines]


def _rho0_data(model: GuidanceModel) -> str:
    if model.rho0_data is None:
        return ""
    if model.rho0_data_rule == "coverage":
        return f"\n * (Sontag's gain falls to rho0_data = {model.rho0_data!r} on the data: rho0(x) = rho0 - (rho0 - rho0_data) psi(x))"
    return (f"\n * (Sontag's gain falls to rho0_data = {model.rho0_data!r} on the data where the GMR goes down V:"
            "\n *  rho0(x) = rho0 - (rho0 - rho0_data) psi(x) w(x), w the descent weight of clfgmr.field)")


def header(model: GuidanceModel, prefix: str, digest: str, version: str) -> str:
    guard = f"{prefix.upper()}_H"
    up = prefix.upper()
    alias = f"#define {up}_NX {prefix}_NX\n" if up != prefix else ""  # an all-caps prefix needs none
    frame = "\n".join(f" *   {s}" for s in _frame_lines(model))
    decls = []
    for suffix, _, size, doc in FUNCTIONS:
        out = "v" if size == "nx" else "V"
        n = f"{prefix}_NX" if size == "nx" else "1"
        decls.append(
            f"/* {doc}.\n * x: {prefix}_NX inputs; {out}: {n} output(s). x and {out} may be the same array. */\n"
            f"int {prefix}_{suffix}(const double *x, double *{out});"
        )
    codes = "\n".join(f"#define {prefix}_{k} {v}" for k, v in ERROR_CODES.items())
    return f"""/* {prefix}.h -- learned guidance law exported by clfgmr {version}.
 *
 * Model sha256: {digest}
 * Gaussians K = {model.n_gaussians}, asymmetric terms L = {model.n_asym}, rho0 = {model.rho0!r}{_rho0_data(model)}
 *
{frame}
 *
 * The closed loop dx/dt = {prefix}_velocity(x) makes {prefix}_energy decrease along every
 * trajectory except at the target (dV/dt = min(a, -rho) < 0): it converges to x = 0.
 *
 * Every function returns {prefix}_OK (0) on success. On a NULL pointer, a NaN/inf input, or a
 * non-finite result (a state so far from the data that V overflows) the output is zeroed and a
 * non-zero code is returned. No heap allocation, no global mutable state (thread-safe, reentrant),
 * C99 and libm only. Each call uses at most a few kB of stack.
 */
#ifndef {guard}
#define {guard}

#ifdef __cplusplus
extern "C" {{
#endif

#define {prefix}_NX {model.n_dims}
{alias}#define {prefix}_MODEL_SHA256 "{digest}"

{codes}

{chr(10).join(decls)}

#ifdef __cplusplus
}} /* extern "C" */
#endif

#endif /* {guard} */
"""


def source(prefix: str, functions: Mapping[str, ca.Function], gated: GatedGMR | None = None) -> str:
    """``PREFIX.c``: the four C functions around ``functions`` (generated, by output name: all four,
    or with ``gated`` only ``V``, the others through :class:`GatedGMR`)."""
    bodies = [] if gated is None else [gated_source(prefix, gated)]
    if gated is not None and isinstance(gated.gate, GateTables):
        bodies.insert(0, gate_source(prefix, gated.gate, gated.coverage))
    for suffix, name, size, _doc in FUNCTIONS:
        if gated is not None and name != "V":
            pick = {"v": "vv", "v_gmr": "vg", "u": "vu"}[name]
            bodies.append(f"""int {prefix}_{suffix}(const double *x, double *v)
{{
    casadi_real xs[{prefix}_NX], vv[{prefix}_NX], vg[{prefix}_NX], vu[{prefix}_NX];
    int status = load_state(x, v, {prefix}_NX, xs);
    if (status != {prefix}_OK) return status;
    if ({prefix}_gated(xs, vv, vg, vu) != 0) {{
        zero(v, {prefix}_NX);
        return {prefix}_ERR_EVAL;
    }}
    return store_result({pick}, v, {prefix}_NX);
}}
""")
            continue
        fn = functions[name]
        out = "v" if size == "nx" else "V"
        n_out = f"{prefix}_NX" if size == "nx" else "1"
        sz_iw = max(1, int(fn.sz_iw()))
        sz_w = max(1, int(fn.sz_w()))
        bodies.append(f"""int {prefix}_{suffix}(const double *x, double *{out})
{{
    const casadi_real *arg[{max(1, int(fn.sz_arg()))}];
    casadi_real *res[{max(1, int(fn.sz_res()))}];
    casadi_int iw[{sz_iw}];
    casadi_real w[{sz_w}];
    casadi_real xs[{prefix}_NX];
    casadi_real r[{n_out}];
    int status = load_state(x, {out}, {n_out}, xs);
    if (status != {prefix}_OK) return status;
    arg[0] = xs;
    res[0] = r;
    if ({prefix}_cg_{suffix}(arg, res, iw, w, 0) != 0) {{
        zero({out}, {n_out});
        return {prefix}_ERR_EVAL;
    }}
    return store_result(r, {out}, {n_out});
}}
""")
    return f"""/* {prefix}.c -- see {prefix}.h. Generated by clfgmr; do not edit. */
#include <math.h>
#include "{prefix}.h"

/* The CasADi-generated functions become static to this translation unit (inlined; its
 * remaining external helpers are named {prefix}_casadi_*). Its generic signature leaves iw/w/mem unused and
 * its bookkeeping functions are not called here: exactly those two warnings are silenced. */
#define CASADI_SYMBOL_EXPORT static
#if defined(__GNUC__) || defined(__clang__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wunused-parameter"
#pragma GCC diagnostic ignored "-Wunused-function"
#endif
#include "{prefix}_casadi.c"
#if defined(__GNUC__) || defined(__clang__)
#pragma GCC diagnostic pop
#endif

static void zero(double *out, int n)
{{
    int i;
    if (out == 0) return;
    for (i = 0; i < n; ++i) out[i] = 0.0;
}}

/* Copy x into xs (so that x and the output may alias); refuse NULL and non-finite input. */
static int load_state(const double *x, double *out, int n_out, casadi_real *xs)
{{
    int i;
    if (out == 0) return {prefix}_ERR_NULL;
    if (x == 0) {{
        zero(out, n_out);
        return {prefix}_ERR_NULL;
    }}
    for (i = 0; i < {prefix}_NX; ++i) {{
        if (!isfinite(x[i])) {{
            zero(out, n_out);
            return {prefix}_ERR_NONFINITE_INPUT;
        }}
        xs[i] = x[i];
    }}
    return {prefix}_OK;
}}

static int store_result(const casadi_real *r, double *out, int n_out)
{{
    int i;
    for (i = 0; i < n_out; ++i) {{
        if (!isfinite(r[i])) {{
            zero(out, n_out);
            return {prefix}_ERR_NONFINITE_OUTPUT;
        }}
    }}
    for (i = 0; i < n_out; ++i) out[i] = r[i];
    return {prefix}_OK;
}}

{chr(10).join(bodies)}"""


def main_c(prefix: str) -> str:
    return f"""/* main.c -- example: read states from stdin, print velocity commands.
 *
 * Input: one state per line, {prefix}_NX numbers separated by spaces or commas
 * (lines starting with '#' and blank lines are skipped).
 * Output: one line per state, the {prefix}_NX components of {prefix}_velocity(x) and V(x),
 * printed with 17 significant digits. A bad line (or one longer than 4095 characters, which
 * is skipped whole) is reported on stderr with its line number and the program exits with
 * status 1 at the end.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "{prefix}.h"

int main(void)
{{
    char line[4096];
    long lineno = 0;
    int failed = 0;
    while (fgets(line, sizeof line, stdin) != 0) {{
        double x[{prefix}_NX], v[{prefix}_NX], V;
        char *p = line, *end;
        int i, status;
        size_t len = strlen(line);
        ++lineno;
        if (len == sizeof line - 1 && line[len - 1] != '\\n' && !feof(stdin)) {{
            int c;
            while ((c = getchar()) != EOF && c != '\\n') {{}}  /* drop the rest of the line */
            fprintf(stderr, "line %ld: longer than %d characters\\n", lineno, (int)(sizeof line - 1));
            failed = 1;
            continue;
        }}
        while (*p == ' ' || *p == '\\t') ++p;
        if (*p == '#' || *p == '\\n' || *p == '\\r' || *p == '\\0') continue;
        for (i = 0; i < {prefix}_NX; ++i) {{
            while (*p == ' ' || *p == '\\t' || *p == ',') ++p;
            x[i] = strtod(p, &end);
            if (end == p) break;
            p = end;
        }}
        while (*p == ' ' || *p == '\\t' || *p == ',' || *p == '\\n' || *p == '\\r') ++p;
        if (i < {prefix}_NX || *p != '\\0') {{
            fprintf(stderr, "line %ld: expected %d numbers\\n", lineno, {prefix}_NX);
            failed = 1;
            continue;
        }}
        status = {prefix}_velocity(x, v);
        if (status == {prefix}_OK) status = {prefix}_energy(x, &V);
        if (status != {prefix}_OK) {{
            fprintf(stderr, "line %ld: error code %d\\n", lineno, status);
            failed = 1;
            continue;
        }}
        for (i = 0; i < {prefix}_NX; ++i) printf("%.17g ", v[i]);
        printf("%.17g\\n", V);
    }}
    return failed;
}}
"""


def makefile(prefix: str) -> str:
    return f"""# Builds the example program. `make` then `./{prefix}_demo < states.txt`.
# To use the model in your own code, compile {prefix}.c (it includes {prefix}_casadi.c) and
# include {prefix}.h.
CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -pedantic
LDLIBS = -lm

{prefix}_demo: main.c {prefix}.c {prefix}.h {prefix}_casadi.c
\t$(CC) $(CFLAGS) -o $@ main.c {prefix}.c $(LDLIBS)

clean:
\trm -f {prefix}_demo

.PHONY: clean
"""
