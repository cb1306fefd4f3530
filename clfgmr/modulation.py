"""No-go zones in the closed loop: the keep-out barrier ``h`` over the zones' edges and the
modulation ``M`` that turns the plane part of the guidance away from them (docs/guide.md, "No-go
zones"; the physical term is :class:`clfgmr.terms.NoGoModulation`). :func:`clfgmr.field.closed_loop`
applies a :class:`Modulation` last, to the guidance ``f``; the generated C evaluates its parts
separately, cell by cell (:func:`clfgmr.codegen.export_c`, :func:`clfgmr.zones.edge_grid`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca

from ._sym import Sym, positive_part
from .gmr import piece_weights

__all__ = ["Modulation", "barrier", "barrier_cutoff"]


def _sqrt0(a: Sym) -> Sym:
    """``sqrt(a)`` for ``a >= 0`` with a finite derivative at 0 (``a / sqrt(a + [a = 0])``)."""
    return a / ca.sqrt(a + (a == 0))


def _clip01(t: Sym) -> Sym:
    """``t`` clipped to [0, 1]: exactly 0 for ``t <= 0`` and 1 for ``t >= 1``, ``t`` to within one
    rounding between (written with ``fabs``, see the module :mod:`clfgmr._sym`: no libm call)."""
    return 1 - positive_part(1 - positive_part(t))


def _smoothstep(t: Sym) -> tuple[Sym, Sym]:
    """``S(t) = 3t^2 - 2t^3`` on ``t`` clipped to [0, 1] (C^1), and ``S'(t)``."""
    c = _clip01(t)
    return c * c * (3 - 2 * c), 6 * c * (1 - c)


def barrier_cutoff(influence: float, clearance: float, margin: float, sigma: float, n_edges: int) -> tuple[float, float]:
    """The distances ``(r_1, r_2)`` (metres) between which :func:`barrier` lets an edge go:
    ``r_1 = influence + clearance + margin + sigma ln(m + 1)`` (``m`` edges), beyond which ``h >=
    influence`` (the modulation does nothing), and ``r_2 = r_1 + max(4 sigma, influence / 10)``,
    beyond which an edge adds exactly 0."""
    r1 = influence + clearance + margin + sigma * math.log(n_edges + 1)
    return r1, r1 + max(4 * sigma, 0.1 * influence)


def barrier(pe: Sym, pn: Sym, segments: Sequence[tuple[float, float, float, float]], clearance: float,
            berth_radius: float, ramp: float, sigma: float, margin: float, influence: float,
            n_edges: int | None = None) -> tuple[Sym, Sym, Sym]:
    """The keep-out barrier ``h`` (metres) at plane points ``(pe, pn)`` (rows (1, n), metres from
    the target) and its gradient ``(dh/de, dh/dn)``::

        h(x) = S(x) - c_eff(x) - margin,
        S(x) = -sigma ln( sum_i b(d_i) exp(-d_i / sigma) + exp(-max(d_min, r_2) / sigma) ),

    ``d_i`` the distance to edge ``i`` of the zones' boundaries, ``d_min = min_i d_i``, ``b`` a C^1
    step from 1 (``d <= r_1``) to 0 (``d >= r_2``, :func:`barrier_cutoff`), and ``c_eff =
    clearance`` except near a berth closer to the zones than the clearance (``berth_radius >
    0``): there it falls smoothly to 0 between ``berth_radius`` and ``berth_radius - ramp`` from
    the target. Where ``d_min <= r_1`` the nearest edge's term is ``exp(-d_min / sigma)``, so ``S <=
    d_min``: ``h < 0`` on every point within ``c_eff`` of a zone (and on the boundary itself), and
    ``{h >= 0}``'s water part is outside the keep-out region by at least ``margin`` (room for the
    chords of a fixed-step integration round the region's rounded corners). Everywhere ``S >=
    d_min - sigma ln(m + 1)`` (``m = n_edges`` terms and the floor, none above ``exp(-d_min /
    sigma)``), so ``h >= influence`` where ``d_min >= r_1``.

    ``S`` is a log-sum-exp (smooth: computed shifted by ``d_min``, which cancels) wherever
    ``d_min < r_2``, so ``h`` is C^1 there (where every ``d_i > 0``, which holds on ``h = 0``);
    ``d_min >= r_2`` is beyond the modulation's reach. An edge farther than ``r_2`` adds exactly
    0 to every sum, so the value is the same, bit for bit, without it: the generated C evaluates
    only the edges near each cell of a grid (:func:`clfgmr.codegen.export_c`), ``segments`` a
    subset in the same order and ``n_edges`` the whole count."""
    m = len(segments) if n_edges is None else n_edges
    r1, r2 = barrier_cutoff(influence, clearance, margin, sigma, m)
    low: Sym = None
    low_e: Sym = None
    low_n: Sym = None
    dist, grads = [], []
    for ax, ay, bx, by in segments:
        ex, ey = bx - ax, by - ay
        t = _clip01(((pe - ax) * ex + (pn - ay) * ey) * (1.0 / (ex * ex + ey * ey)))
        de, dn = pe - (ax + t * ex), pn - (ay + t * ey)
        d = ca.sqrt(de * de + dn * dn + 1e-18)
        inv = 1 / d
        ge, gn = de * inv, dn * inv
        dist.append(d)
        grads.append((ge, gn))
        if low is None:
            low, low_e, low_n = d, ge, gn
        else:  # exactly the minimum and its gradient (selects)
            nearer = d < low
            low, low_e, low_n = ca.if_else(nearer, d, low), ca.if_else(nearer, ge, low_e), ca.if_else(nearer, gn, low_n)
    scale = 1.0 / sigma
    width = r2 - r1
    beyond = low > r2
    total: Sym = ca.exp((low - ca.if_else(beyond, low, r2)) * scale)  # the floor exp(-max(d_min, r_2)/sigma), shifted
    sum_e: Sym = ca.if_else(beyond, low_e, 0)  # the floor's -sigma d/dx: 1 x grad d_min beyond r_2 (shifted), else 0
    sum_n: Sym = ca.if_else(beyond, low_n, 0)
    for d, (ge, gn) in zip(dist, grads):
        b, db = _smoothstep((r2 - d) * (1.0 / width))  # b(d) = S((r_2 - d) / width): 1 within r_1, 0 beyond r_2
        a = ca.exp((low - d) * scale)  # <= 1, the nearest edge's is 1
        total = total + a * b
        c = a * (b + sigma * db * (1.0 / width))  # -sigma d/dd (b e^(-d/sigma)), shifted: >= 0
        sum_e = sum_e + c * ge
        sum_n = sum_n + c * gn
    inv_total = 1 / total
    soft = low - sigma * ca.log(total)
    grad_e = sum_e * inv_total
    grad_n = sum_n * inv_total
    if berth_radius > 0:
        r = ca.sqrt(pe * pe + pn * pn + 1e-18)
        s, ds = _smoothstep((r - (berth_radius - ramp)) / ramp)
        c_eff = clearance * s
        grad_e = grad_e - clearance * ds / ramp * pe / r
        grad_n = grad_n - clearance * ds / ramp * pn / r
    else:
        c_eff = clearance
    return soft - c_eff - margin, grad_e, grad_n


@dataclass(frozen=True)
class Modulation:
    """No-go zones in the closed loop, evaluated for internal states (see
    :class:`clfgmr.terms.NoGoModulation` for the physical term and the formula).

    ``components`` are the plane's two state components, ``position_scale`` and
    ``velocity_scale`` their physical units per internal unit; the rest are the term's
    (metres, seconds)."""

    components: tuple[int, int]
    segments: tuple[tuple[float, float, float, float], ...]
    clearance: float
    berth_radius: float
    ramp: float
    sigma: float
    influence: float
    boost_radius: float
    position_scale: tuple[float, float]
    velocity_scale: tuple[float, float]
    reference_points: tuple[tuple[float, float], ...] = ()
    reference_courses: tuple[tuple[float, float], ...] = ()
    reference_length: float = 1.0
    margin: float = 0.0

    def reference(self, pe: Sym, pn: Sym) -> tuple[Sym, Sym]:
        """``r(x) = sum_j w_j ((p_j - x) / length + c_j)``, ``w`` the softmax of ``-|x - p_j|^2 / (2
        length^2)``: towards the demonstrated course and along it (rows (1, n)). Computed as
        ``sum_j w_j a_j - x / length`` with the constants ``a_j = p_j / length + c_j`` (the
        weights sum to 1): two multiply-adds a piece."""
        e, _ = piece_weights(pe, pn, self.reference_points, self.reference_length)
        scale = 1.0 / self.reference_length
        re: Sym = 0
        rn: Sym = 0
        for r, (p, c) in enumerate(zip(self.reference_points, self.reference_courses)):
            re = re + e[r, :] * (p[0] * scale + c[0])
            rn = rn + e[r, :] * (p[1] * scale + c[1])
        total: Sym = ca.sum1(e)
        inv_total = 1 / total
        return re * inv_total - pe * scale, rn * inv_total - pn * scale

    def cutoff(self) -> tuple[float, float]:
        """The barrier's ``(r_1, r_2)`` (:func:`barrier_cutoff`): within ``r_1`` of an edge the
        modulation may act; farther than ``r_1`` from every edge it returns ``f`` itself, exactly
        (``h >= influence``, ``w = 0``), and an edge farther than ``r_2`` does not enter ``h``."""
        return barrier_cutoff(self.influence, self.clearance, self.margin, self.sigma, len(self.segments))

    def plane(self, x: Sym) -> tuple[Sym, Sym]:
        """The plane position (metres) of internal states ``x``: rows (1, n)."""
        i, j = self.components
        return x[i, :] * self.position_scale[0], x[j, :] * self.position_scale[1]

    def barrier_at(self, x: Sym, edges: Sequence[int] | None = None) -> tuple[Sym, Sym, Sym]:
        """``(h, dh/de, dh/dn)`` at internal states ``x``; ``edges``: the indices of the edges to
        evaluate (in order; None: all), for a region where the others are farther than ``r_2``
        (then the values are the same, bit for bit)."""
        pe, pn = self.plane(x)
        segments = self.segments if edges is None else [self.segments[k] for k in edges]
        return barrier(pe, pn, segments, self.clearance, self.berth_radius, self.ramp, self.sigma, self.margin,
                       self.influence, n_edges=len(self.segments))

    def reference_at(self, x: Sym) -> tuple[Sym, Sym] | None:
        """The corridor reference at internal states ``x`` (None without reference points)."""
        if not self.reference_points:
            return None
        return self.reference(*self.plane(x))

    def apply(self, x: Sym, f: Sym) -> Sym:
        """``M(x) f`` at internal states ``x`` for the internal guidance ``f`` (d, n): (d, n)."""
        return self.combine(x, f, self.barrier_at(x), self.reference_at(x))

    def combine(self, x: Sym, f: Sym, bar: tuple[Sym, Sym, Sym], ref: tuple[Sym, Sym] | None) -> Sym:
        """:meth:`apply` from the barrier's values ``bar`` (:meth:`barrier_at`) and the corridor
        reference ``ref`` (:meth:`reference_at`)."""
        i, j = self.components
        pe, pn = self.plane(x)
        fe, fn_ = f[i, :] * self.velocity_scale[0], f[j, :] * self.velocity_scale[1]
        h, he, hn = bar
        norm = ca.sqrt(he * he + hn * hn + 1e-24)
        ne, nn = he / norm, hn / norm
        normal = fe * ne + fn_ * nn  # f . n, < 0 towards the zones
        te, tn = fe - normal * ne, fn_ - normal * nn
        w = _clip01(1 - h * (1.0 / self.influence))
        inward = -positive_part(-normal)  # min(f . n, 0), exactly
        damped = normal - w * inward  # (1 - w) f.n towards the zones, f.n away from them
        lost = normal * normal - damped * damped  # >= 0: the square of the normal speed taken away
        r = ca.sqrt(pe * pe + pn * pn + 1e-18)
        boost, _ = _smoothstep((r - self.boost_radius) / self.boost_radius)  # 0 near the berth, 1 beyond 2 radii
        speed2 = fe * fe + fn_ * fn_
        if ref is not None:  # the lost normal speed goes along the wall, the way the reference points
            re, rn = ref
            along = -nn * re + ne * rn  # r . t, t = n turned +90 degrees
            sign = ca.tanh(along / (0.1 * ca.sqrt(re * re + rn * rn) + 1e-12))
            extra = boost * _sqrt0(lost) * sign
            me, mn = damped * ne + te - extra * nn, damped * nn + tn + extra * ne
            m2 = me * me + mn * mn
            cap = _sqrt0(speed2 / ca.fmax(m2, speed2 + (speed2 == 0)))  # <= 1: never faster than f
            me, mn = cap * me, cap * mn
        else:
            t2 = te * te + tn * tn
            eps2 = 1e-4 * speed2 + 1e-30
            gain = _sqrt0((t2 + eps2 + boost * lost) / (t2 + eps2))  # |M f| <= |f|: see the term's docstring
            me, mn = damped * ne + gain * te, damped * nn + gain * tn
        acts = (w > 0) * (normal < 0)  # elsewhere f itself, exactly
        rows = [f[r_, :] for r_ in range(f.shape[0])]
        rows[i] = ca.if_else(acts, me / self.velocity_scale[0], f[i, :])
        rows[j] = ca.if_else(acts, mn / self.velocity_scale[1], f[j, :])
        return ca.vertcat(*rows)
