"""The exported C's GMR within reach: the log-sum-exp's exponents as loops over tables of the
Gaussians' parameters (:class:`GateTables`, :func:`gate_source`) and the sums over the Gaussians
whose weight the floor leaves visible (:class:`GatedGMR`), around the CasADi-generated experts and
closed loop (see :mod:`clfgmr.codegen`, :mod:`clfgmr._csource`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca

from .gmr import EXP_FLOOR

__all__ = ["SKIP_BELOW", "COVERAGE_SKIP_BELOW", "GATE_LANES", "GateTables", "GatedGMR", "gate_source", "gated_source"]

#: The exponents' floor as the C writes it.
EXP_FLOOR_C = repr(EXP_FLOOR)


#: A Gaussian whose shifted exponent (:func:`clfgmr.gmr.shifted_exponents`) is below this is
#: skipped in the exported C: those exponents are floored at -500 (:data:`clfgmr.gmr.EXP_FLOOR`),
#: so its weight is at most e^-499 ~ 2e-217, which no sum of the GMR sees (see :class:`GatedGMR`).
SKIP_BELOW = -499.0
#: A coverage factor ``1 - exp(q_k)`` with ``q_k`` below this is exactly 1.0 in double precision
#: (e^-38 ~ 3.1e-17 < 2^-54, half the spacing of the doubles below 1), so it is skipped.
COVERAGE_SKIP_BELOW = -38.0


@dataclass(frozen=True)
class GateTables:
    """The parameters of the GMR's log-sum-exp as the exported C's tables (internal units):
    ``scale`` the factors ``1 / position_scale`` that make the internal state, ``centres[k]`` the
    means ``mu_k^x``, ``factors[k]`` the lower-triangular ``W_k`` and ``constants[k]``
    :func:`clfgmr.gmr.log_weight_constant` (the value the model's expression folds to).

    :func:`gate_source` writes them as arrays padded to a multiple of :data:`GATE_LANES` and the
    exponents as loops over the Gaussians, which compilers vectorise (GCC from 12 at ``-O2``);
    each value is the model's own operations in its order (``z = W_k (x_i - mu_k)`` accumulated
    by columns, ``|z|^2`` by rows, ``c_k - |z|^2 / 2``; the maximum and the floor exact, as
    :func:`clfgmr._sym.larger` takes them, the maximum as a tree, which leaves an exact maximum
    unchanged), so the exponents are :func:`clfgmr.gmr.shifted_exponents` and
    :func:`clfgmr.gmr.coverage_exponents` bit for bit. Where the model's expression left out an
    operation (a product by an entry of ``W_k`` that is 0, a mean of 0), the loop performs it on
    an exact 0, which changes at most the sign of a zero before it is squared."""

    scale: tuple[float, ...]
    centres: tuple[tuple[float, ...], ...]
    factors: tuple[tuple[tuple[float, ...], ...], ...]
    constants: tuple[float, ...]


#: The gate's tables are padded to a multiple of this many Gaussians (2 doubles: one SSE2 register,
#: the x86-64 baseline the Makefile's flags compile for), so that a vectorised loop needs no
#: remainder (GCC's ``-O2`` vectorises only such loops; wider registers take a remainder at ``-O3``).
GATE_LANES = 2


@dataclass(frozen=True)
class GatedGMR:
    """The exported form of ``velocity``, ``gmr_velocity`` and ``control`` that evaluates only
    the Gaussians within reach.

    ``gate``: where the K floored shifted exponents ``m_k`` (:func:`clfgmr.gmr.shifted_exponents`)
    and, with ``coverage``, the floored exponents ``q_k`` of :func:`clfgmr.gmr.coverage_exponents`
    come from: the log-sum-exp's :class:`GateTables`, from which :func:`gate_source` computes them,
    or, for a model that has a mean component of exactly 0 (there the model's expression folds
    ``W_k,ij (s_j x_j)`` into ``(W_k,ij s_j) x_j``, which the tables' loop does not), CasADi's
    ``x -> (m_k, [q_k])``;
    ``experts[k]``: ``x -> A_k x_i + c_k``; ``loop``: ``(x, v_gmr, psi) -> (v, u)``, the model's
    closed loop with the GMR field and the coverage as inputs, and with ``loop_gmr`` a third
    output, the GMR field the closed loop starts from (the local rest's, not the input one);
    ``velocity_scale``: the model's (``v_gmr`` is returned in physical units). The C between
    them performs the model's own operations in its order (``e_k = exp(m_k)``, the sums in
    component order, the division
    ``num / s`` that CasADi makes of ``num * (1 / s)``, the coverage's product), except that a
    Gaussian with ``m_k < SKIP_BELOW`` is left out of the sums (no ``exp``, no expert) and a
    coverage factor with ``q_k < COVERAGE_SKIP_BELOW`` is left out of the product. The second is
    exact (the factor is 1.0). The first never changes the normaliser (a sum of weights that
    include a 1, the largest) and changes the numerator only when a partial sum of ``e_j (A_j x +
    c_j)`` is within ``2^53 K e^-499 max_k |A_k x + c_k|`` (about 10^-200 of the experts' speeds)
    of 0; then the C's ``v_gmr`` differs from the model's by at most ``K e^-499 max_k |A_k x +
    c_k|``. Otherwise the results are the model's bit for bit (tests/test_codegen.py).
    """

    gate: GateTables | ca.Function
    experts: tuple[ca.Function, ...]
    loop: ca.Function
    coverage: bool
    velocity_scale: tuple[float, ...]
    loop_gmr: bool = False

    @property
    def functions(self) -> list[ca.Function]:
        """The CasADi functions the C calls (a gate of tables is :func:`gate_source`'s own C)."""
        return [*([] if isinstance(self.gate, GateTables) else [self.gate]), *self.experts, self.loop]


def _table(name: str, values: Sequence[float], width: int) -> str:
    padded = [*values, *([0.0] * (width - len(values)))]
    return f"    {{{', '.join(repr(float(v)) for v in padded)}}}, /* {name} */\n"


def _tree_maximum(k_total: int) -> str:
    """C that sets ``top`` to the largest of ``lw[0..k_total)`` by halving: ``t[i] = max(t[i],
    t[i + h])`` over the upper half ``h`` of what is left, each level one loop that compilers
    vectorise (``maxpd``), ceil(log2 K) levels deep where a running maximum is K - 1 dependent
    steps. Every step is an exact maximum, so ``top`` is the running one's value
    (:func:`clfgmr._sym.larger`; the values are never NaN: the state is finite and ``|z|^2 >=
    0``)."""
    if k_total == 1:
        return "    top = lw[0];\n"
    lines = [f"    for (k = 0; k < {k_total}; ++k) t[k] = lw[k];\n"]
    left = k_total
    while left > 1:
        half = left // 2
        keep = left - half
        lines.append(f"    for (k = 0; k < {half}; ++k) t[k] = t[k] > t[k + {keep}] ? t[k] : t[k + {keep}];\n")
        left = keep
    lines.append("    top = t[0];\n")
    return "".join(lines)


def gate_source(prefix: str, tables: GateTables, coverage: bool) -> str:
    """``PREFIX_gate(xs, m, q)``: the floored shifted exponents ``m_k`` (and with ``coverage`` the
    coverage's ``q_k``) at the state ``xs`` from ``tables`` (see :class:`GateTables`)."""
    k_total, d = len(tables.constants), len(tables.scale)
    width = -(-k_total // GATE_LANES) * GATE_LANES
    pairs = [(i, j) for i in range(d) for j in range(i + 1)]
    rows = [_table(f"mu[{j}]", [c[j] for c in tables.centres], width) for j in range(d)]
    rows += [_table(f"W[{i}][{j}]", [f[i][j] for f in tables.factors], width) for i, j in pairs]
    rows.append(_table("log-weight constant", tables.constants, width))
    index = {pair: d + r for r, pair in enumerate(pairs)}
    z_lines = []
    for i in range(d):
        terms = [f"T[{index[(i, j)]}][k] * d{j}" for j in range(i + 1)]
        expr = terms[0]
        for t in terms[1:]:
            expr = f"({expr}) + {t}"
        z_lines.append(f"        const casadi_real z{i} = {expr};\n")
    norm = "z0 * z0"
    for i in range(1, d):
        norm = f"({norm}) + z{i} * z{i}"
    floor = EXP_FLOOR_C
    q_doc = ", and q[k]: the coverage's floored exponents" if coverage else ""
    scaled = "".join(f"    const casadi_real x{j} = xs[{j}] * {float(v)!r};\n" for j, v in enumerate(tables.scale))
    cover = (f"    for (k = 0; k < {k_total}; ++k) {{\n        a = -0.5 * n[k];\n"
             f"        q[k] = a > {floor} ? a : {floor};\n    }}\n") if coverage else ""
    return f"""/* The Gaussians' parameters (internal units), one row per quantity, one column per Gaussian,
 * padded with zeros to {width} columns (the padding's values are computed and never read). */
static const casadi_real {prefix}_gate_tables[{len(rows)}][{width}] = {{
{"".join(rows)}}};

/* m[k]: the K floored shifted exponents of the GMR's log-sum-exp{q_doc} (clfgmr.gmr),
 * the model's operations in its order, as loops over the Gaussians that compilers vectorise. */
static void {prefix}_gate(const casadi_real *xs, casadi_real *m, casadi_real *q)
{{
    const casadi_real (*T)[{width}] = {prefix}_gate_tables;
{scaled}    casadi_real n[{width}], lw[{width}],{f" t[{width}]," if k_total > 1 else ""} top, a;
    int k;
    for (k = 0; k < {width}; ++k) {{
{"".join(f"        const casadi_real d{j} = x{j} - T[{j}][k];{chr(10)}" for j in range(d))}{"".join(z_lines)}        n[k] = {norm};
        lw[k] = T[{len(rows) - 1}][k] - 0.5 * n[k];
    }}
{_tree_maximum(k_total)}    for (k = 0; k < {k_total}; ++k) {{
        a = lw[k] - top;
        m[k] = a > {floor} ? a : {floor};
    }}
{cover}{"" if coverage else "    (void)q;" + chr(10)}}}

"""


def _work(functions: Sequence[ca.Function]) -> str:
    """The declarations of the argument, result and work arrays the largest of ``functions`` needs."""
    def most(attr: str) -> int:
        return max(1, *(int(getattr(fn, attr)()) for fn in functions))
    return (f"    const casadi_real *arg[{most('sz_arg')}];\n    casadi_real *res[{most('sz_res')}];\n"
            f"    casadi_int iw[{most('sz_iw')}];\n    casadi_real w[{most('sz_w')}];\n")


def gated_source(prefix: str, gated: GatedGMR) -> str:
    """``PREFIX_gated(xs, v, g, u)``: the guidance, the GMR field (physical) and the correction
    at the state ``xs`` through :class:`GatedGMR`, unrolled over the Gaussians and components;
    0 on success."""
    k_total, nx = len(gated.experts), len(gated.velocity_scale)

    def each(line: str) -> str:
        return "".join(line.format(j=j) for j in range(nx))

    parts = []
    for k in range(k_total):
        parts.append(f"""    if (!(m[{k}] < {SKIP_BELOW!r})) {{
        e = exp(m[{k}]);
        if ({prefix}_cg_expert{k}(arg, res, iw, w, 0) != 0) return 1;
        s = s + e;
{each("        n{j} = n{j} + e * local[{j}];" + chr(10))}    }}
""")
    coverage = ""
    if gated.coverage:
        coverage = "".join(f"    if (!(q[{k}] < {COVERAGE_SKIP_BELOW!r})) prod = prod * (1.0 - exp(q[{k}]));\n"
                           for k in range(k_total)) + "    psi = 1.0 - prod;\n"
    scales = "".join(f"    g[{j}] = vg[{j}] * {v!r};\n" for j, v in enumerate(gated.velocity_scale))
    if gated.loop_gmr:  # the loop returns the field it started from
        scales = ""
        loop_out = "    res[2] = g;\n"
    else:
        loop_out = ""
    if isinstance(gated.gate, GateTables):
        gate = f"    {prefix}_gate(xs, m, q);"
    else:
        gate = f"    res[0] = m;\n    res[1] = q;\n    if ({prefix}_cg_gate(arg, res, iw, w, 0) != 0) return 1;"
    return f"""/* The guidance, the GMR field and the correction at xs, skipping the Gaussians out of reach:
 * the model's operations in its order otherwise (see clfgmr._cgated.GatedGMR). 0 on success. */
static int {prefix}_gated(const casadi_real *xs, casadi_real *v, casadi_real *g, casadi_real *u)
{{
{_work(gated.functions)}    casadi_real m[{k_total}], q[{k_total}], local[{nx}], vg[{nx}];
    /* the sums start at -0.0, which every first term t leaves as t (-0 + t = t, +0 and -0 included):
     * the model's first term itself, to the sign of a zero */
    casadi_real e, s = -0.0,{"".join(f" n{j} = -0.0," for j in range(nx))}{" prod = 1.0," if gated.coverage else ""} psi = 0.0;
    arg[0] = xs;
{gate}
    res[0] = local;
{"".join(parts)}{each("    vg[{j}] = n{j} / s;" + chr(10))}{coverage}    arg[1] = vg;
    arg[2] = &psi;
    res[0] = v;
    res[1] = u;
{loop_out}    if ({prefix}_cg_loop(arg, res, iw, w, 0) != 0) return 1;
{scales}    return 0;
}}


"""
