"""The closed loop, built once: ``(x, parameters) -> v_gmr, u, f, V``.

Both the fit (symbolic parameters, internal units) and the fitted model (numeric parameters)
build their field here, so the formula exists exactly once. States are ``(n_dims, n_points)``
CasADi matrices, one column per point (see :mod:`clfgmr.gmr`).

The guidance is ``f = s(x) (v_gmr + u)`` with the correction ``u`` for the WSAQF energy ``V``:

* with a corridor :class:`Pull` ``c(x)`` (parameter-free, from the demonstrations) the nominal
  field is ``v_n = v_gmr + c``, else ``v_n = v_gmr``, and ``u = c + u_s``;
* ``u_s = -max(a + e + rho, 0) b / |b|^2`` with ``a = b . v_n`` (:func:`clfgmr.clf.sontag_control`),
  ``e = [lambda V] + [e_h]`` (``lambda V`` only with a decay rate, ``e_h`` only with a
  :class:`StepGuard`), so ``b . (v_n + u_s) = min(a, -e - rho)`` whatever the pull; Sontag's gain is
  ``rho_0``, or with ``rho0_data`` the smooth ``rho_0(x) = rho_0 - (rho_0 - rho0_data) psi(x) w(x)`` in
  ``[rho0_data, rho_0]``, ``psi`` the coverage of the GMR's Gaussians (:meth:`FieldParameters.coverage`)
  and ``w`` the :func:`descent_weight` of ``v_n`` (rule ``"climb"``; ``w = 1`` for the rule
  ``"coverage"`` of model files written before it): weaker on the data where the nominal field
  goes down V, full strength away from the data and where it climbs V (there Sontag's term
  decides the motion: with the weak gain the closed loop crept at ``rho0_data`` times the
  decrease it needs, measured on LASA's Leaf_1); with a disturbance
  :class:`Margin` ``u`` also gets ``u_m`` on the position components, so that the decrease is at
  least the margin's ``m(x)`` (:func:`_margin_correction`);
* ``s(x) = (1 + sum_g (|W_g f_g| )^p)^(-1/p)`` in ``(0, 1]`` with an :class:`Envelope`, else 1,
  where ``|W_g f_g|`` is the speed of component group ``g`` over its limit: ``s > 0`` keeps the
  sign of ``dV/dt = s b . (v_gmr + u)`` and ``|f_g| < limit_g`` everywhere;
* with a :class:`StepGuard` that slows (``slow``), ``f`` is then multiplied by its
  :meth:`StepGuard.slowdown` ``s_h`` in ``(0, 1]``, another positive factor;
* with no-go zones (:class:`clfgmr.modulation.Modulation`) the plane part of ``f`` is then turned away from them
  near them (never faster: ``|M f| <= |f|``), so that trajectories cannot enter them; there, and
  only there, ``dV/dt < 0`` is no longer guaranteed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca

from ._sym import Sym, larger, positive_part
from ._typing import FloatArray
from .clf import energy, energy_curvature, energy_gradient, sontag_control
from .gmr import EXP_FLOOR, coverage, gmr_field, piece_weights
from .modulation import Modulation
from .warp import Warp, WarpTrace, pull_back, push_forward, trace

__all__ = ["FieldParameters", "Energy", "energy_terms", "curvature",
           "Envelope", "Margin", "LoopSettings", "ClosedLoop", "closed_loop", "energy_of",
           "envelope_for", "Pull", "descent_weight", "local_rest", "DESCENT_SPEED", "RHO0_DATA_RULES", "StepGuard"]

#: Where the gain on the data applies: ``"climb"`` (weak on the data where the nominal field goes
#: down V, see :func:`descent_weight`), ``"coverage"`` (weak on the data wherever; the rule of
#: model files written before ``"climb"``, which load with it). (A clfgmr of one day, a557941,
#: wrote ``"descent"`` for another weight, ``|b|^4 / (max(a, 0)^2 + |b|^4)``: such files are
#: refused as of an unknown rule rather than evaluated with this one.)
RHO0_DATA_RULES = ("climb", "coverage")


@dataclass(frozen=True)
class FieldParameters:
    """The parameters the closed loop depends on, as CasADi matrices (symbols or numbers),
    internal units.

    Attributes
    ----------
    priors : (K, 1);  mu_x, offsets : K entries of (d, 1);  precision_chol, gains : K of (d, d)
        The GMR in regression form (see :mod:`clfgmr.gmr`).
    p0 : (d, d);  p_asym : L entries of (d, d);  mu_asym : L entries of (d, 1)
        The WSAQF energy ``W`` (symmetric positive definite ``P``).
    rest_radius : float or None
        The local rest's radius (:func:`local_rest`; None: none).
    warp : Warp or None
        The warp ``tau`` of :mod:`clfgmr.warp`: ``V = W(tau(x))`` (None: ``V = W``).
    """

    priors: Sym
    mu_x: list[Sym]
    precision_chol: list[Sym]
    gains: list[Sym]
    offsets: list[Sym]
    p0: Sym
    p_asym: list[Sym]
    mu_asym: list[Sym]
    rest_radius: float | None = None
    warp: Warp | None = None

    def gmr(self, x: Sym) -> Sym:
        """The GMR field ``v_gmr(x)``, shape (d, n_points)."""
        return gmr_field(x, self.priors, self.mu_x, self.precision_chol, self.gains, self.offsets)

    def gmr_at_target(self) -> Sym:
        """The GMR field at the target, ``v_gmr(0)`` (d, 1), from the parameters themselves
        (also where :meth:`gmr` is given, as in the C export). For numbers, the expression of
        :meth:`gmr` evaluated at 0 (the same operations as a model's field there, so that the
        local rest's ``v_gmr(0) - 1 * v_gmr(0)`` is 0 to the bit)."""
        d = int(self.mu_x[0].shape[0])
        args = (self.priors, self.mu_x, self.precision_chol, self.gains, self.offsets)
        if all(isinstance(a, ca.DM) for a in (self.priors, *self.mu_x, *self.precision_chol, *self.gains, *self.offsets)):
            x = ca.SX.sym("x", d)
            return ca.Function("clfgmr_gmr_at_target", [x], [gmr_field(x, *args)])(ca.DM.zeros(d, 1))
        return gmr_field(ca.DM.zeros(d, 1), *args)

    def coverage(self, x: Sym) -> Sym:
        """How close ``x`` is to the GMR's Gaussians, in [0, 1], shape (1, n_points)
        (:func:`clfgmr.gmr.coverage`)."""
        return coverage(x, self.mu_x, self.precision_chol)


@dataclass(frozen=True)
class Envelope:
    """A smooth speed envelope in internal units.

    ``groups`` are tuples of component indices (e.g. the east/north position, the heading);
    ``weights[i]`` is ``1 / limit`` of component ``i``'s group in internal velocity units (so
    ``|W_g f_g|`` is the group's speed over its limit); ``sharpness`` is the even exponent ``p``
    (larger: closer to a hard cap; 8 leaves speeds below 80 % of a limit within 2 %).
    """

    groups: tuple[tuple[int, ...], ...]
    weights: tuple[float, ...]
    sharpness: int = 8

    def scale(self, f: Sym) -> Sym:
        """``s(x)`` of the module docstring for the unscaled guidance ``f`` (d, n): (1, n)."""
        half = self.sharpness // 2
        total = 0
        for group in self.groups:
            q2 = 0
            for i in group:
                q2 = q2 + (self.weights[i] * f[i, :]) ** 2
            total = total + q2**half
        return (1 + total) ** (-1.0 / self.sharpness)


@dataclass(frozen=True)
class Margin:
    """A disturbance margin on some state components (the east/north position), internal units.

    Its term ``m(x) = speed * |b_P / ps_P| * sigma(x)``, ``sigma = |x_P ps_P|^2 / (|x_P ps_P|^2 +
    radius^2)``, is delivered through the components ``P`` only (:func:`closed_loop`: a heading
    state cannot meet it by turning), so that ``b . f <= -m`` in still water. Physically
    (``ps``: position scales, ``ts``: time scale, ``speed = delta / ts``) a disturbance ``c`` on
    those components then gives ``dV/dt <= -|grad_P V| (delta sigma(x) - |c|)``, negative wherever
    ``|c| < delta sigma(x)``; ``sigma`` (0 at the target, near 1 beyond ``radius``) keeps ``f``
    continuous and at rest at the target (``m = O(|x|^3)``).
    """

    components: tuple[int, ...]
    position_scale: tuple[float, ...]  # of each component, physical per internal unit
    speed: float  # delta / time_scale
    radius: float  # physical units of the components

    def term(self, x: Sym, grad: Sym) -> Sym:
        beta2 = 0
        dist2 = 0
        for i, ps in zip(self.components, self.position_scale):
            beta2 = beta2 + (grad[i, :] / ps) ** 2
            dist2 = dist2 + (x[i, :] * ps) ** 2
        beta = beta2 / ca.sqrt(beta2 + (beta2 == 0))  # |grad_P V|, with a derivative finite at 0
        return self.speed * beta * dist2 / (dist2 + self.radius**2)


@dataclass(frozen=True)
class StepGuard:
    """Asks the decrease to beat what a fixed step adds to V, internal units.

    Explicit Euler at step ``h`` changes V by ``h b . f + (h^2 / 2) f^T hess V f + O(h^3)``: where
    the decrease ``b . f`` is weak (a field that circles the target, a weak Sontag gain) the second
    term wins and the discrete iteration cycles or creeps outward although ``dV/dt < 0``. The
    guard's term, added to Sontag's switch as an extra decrease, is

        e = gain (h / 2) c(x, v_n),   q = |b| |x| / h,   e_h = e q / (e + q)  (<= min(e, q)),

    ``c`` the continuous bound :func:`clfgmr.clf.energy_curvature` along the nominal field ``v_n``
    and ``|x|`` the internal norm. Then ``b . f <= -e_h - rho``: the first-order decrease of a step
    is at least ``gain`` times the second-order growth of one along ``v_n`` wherever a step is short
    against the distance to the target (``e << q``: ``h |v_n|`` below about ``|x|``, all the way to
    the target for a field at rest there). ``q`` caps the extra speed towards the target at
    ``|x| / h``, the distance one step covers, so ``e_h / |b| <= |x| / h``: ``u`` stays
    continuous and at rest at the target however fast ``v_n`` is there. Where the nominal field
    already goes down V faster the term changes nothing.

    ``step`` is ``h`` in internal time (the period the law will be run at, times the time scale),
    ``gain`` the factor; with ``slow`` the closed loop also multiplies the guidance by
    :meth:`slowdown`, which sees what the term above does not: the growth along the corrected
    field itself, Sontag's correction included.
    """

    step: float
    gain: float
    slow: bool = False

    def slowdown(self, f: Sym, grad: Sym, terms: Energy, params: FieldParameters) -> Sym:
        """The step's slowdown ``s_h = 1 / (1 + r)`` (1, n) of the guidance ``f`` (d, n), with
        ``r = (h / 2) c(x, f) / D``, ``D = -grad V . f > 0`` the decrease and ``c`` the curvature
        bound along ``f`` itself (:func:`curvature`); ``r = 0`` where ``D = 0`` (the target). Along
        ``s_h f`` a step's second-order growth is ``(h s_h)^2 c / 2 = h s_h D r / (1 + r) < h s_h
        D``: below its first-order decrease, whatever corrects ``f``, so that a step goes down V to
        second order. (Not ``gain`` times it, as the term asks along the nominal field: measured
        on LASA with a warped V, that slowed the field until rollouts crept, Saeghe 62.5 % home.)"""
        decrease = -ca.sum1(grad * f)
        positive = decrease > 0
        r = (0.5 * self.step) * curvature(terms, f, params) / (decrease + (1 - positive)) * positive
        return 1 / (1 + r)

    def term(self, x: Sym, v: Sym, grad: Sym, params: FieldParameters, energy: Energy | None = None) -> Sym:
        """``e_h`` at internal states ``x`` (d, n) for the nominal field ``v`` and ``grad V`` (d, n): (1, n)
        (``energy``: :func:`energy_terms` at ``x`` if the caller has it)."""
        e = (0.5 * self.gain * self.step) * curvature(energy_terms(x, params) if energy is None else energy, v, params)
        r2 = ca.sum1(x * x)
        g2 = ca.sum1(grad * grad)
        q = ca.sqrt(g2 * r2 + (g2 * r2 == 0)) * (g2 * r2 > 0) / self.step  # |b| |x| / h, derivative finite at 0
        total = e + q
        return e * q / (total + (total == 0))


@dataclass(frozen=True)
class LoopSettings:
    """How the closed loop is formed besides its parameters: Sontag's ``rho0``, the decay rate
    ``lambda`` of V in internal time units (None: sign only), the disturbance :class:`Margin`
    (None: none), the speed :class:`Envelope` (None: no envelope), Sontag's gain on the data
    ``rho0_data`` (``0 < rho0_data <= rho0``; None: ``rho0`` everywhere) and where it applies,
    ``rho0_data_rule`` (:data:`RHO0_DATA_RULES`), the corridor :class:`Pull` and the
    :class:`StepGuard` (None: none)."""

    rho0: float
    decay: float | None = None
    envelope: Envelope | None = None
    margin: Margin | None = None
    rho0_data: float | None = None
    pull: Pull | None = None
    rho0_data_rule: str = "climb"
    step: StepGuard | None = None
    modulation: Modulation | None = None


@dataclass(frozen=True)
class Pull:
    """The corridor pull of :class:`clfgmr.terms.CorridorPull` (physical pieces, see its
    formula), evaluated for internal states: ``x`` is scaled to metres by ``position_scale``,
    the pull computed there, and returned in internal velocity units (``velocity_scale``) on
    the two ``components`` (0 on the others). It does not depend on the fitted parameters."""

    components: tuple[int, int]
    points: tuple[tuple[float, float], ...]
    normals: tuple[tuple[float, float], ...]
    caps: tuple[float, ...]
    length: float
    time: float
    radius: float
    position_scale: tuple[float, float]
    velocity_scale: tuple[float, float]
    saturation: str = "tanh"

    def term(self, x: Sym) -> Sym:
        """The pull at internal states ``x`` (d, n): (d, n)."""
        i, j = self.components
        xe, xn = x[i, :] * self.position_scale[0], x[j, :] * self.position_scale[1]
        k = len(self.points)
        e, top = piece_weights(xe, xn, self.points, self.length)  # softmax numerators, the largest 1
        g: Sym = e * ca.repmat(ca.exp(larger(top, EXP_FLOOR)), k, 1)  # exp(q_j): each piece's own reach
        reach: Sym = 1
        for r in range(k):
            reach = reach * (1 - g[r, :])
        ce: Sym = 0
        cn: Sym = 0
        for r, (p, nrm, cap) in enumerate(zip(self.points, self.normals, self.caps)):
            cross = nrm[0] * (p[0] - xe) + nrm[1] * (p[1] - xn)
            mag = e[r, :] * cap * saturate(cross / (cap * self.time), self.saturation)
            ce, cn = ce + mag * nrm[0], cn + mag * nrm[1]
        r2 = xe**2 + xn**2
        fade = r2 / (r2 + self.radius**2) * (1 - reach) / ca.sum1(e)
        rows = [ca.DM.zeros(1, x.shape[1]) for _ in range(x.shape[0])]
        rows[i] = fade * ce / self.velocity_scale[0]
        rows[j] = fade * cn / self.velocity_scale[1]
        return ca.vertcat(*rows)


#: The pull's saturating functions ``s`` (odd, increasing, ``s'(0) = 1``, ``|s| <= 1``): ``tanh``
#: (model files before version 6) and "rational", the Pade form ``y (27 + y^2) / (27 + 9 y^2)`` of
#: ``tanh`` for ``|y| < 3`` and ``sign(y)`` beyond, where it meets 1 with slope 0 (continuously
#: differentiable; within 0.024 of ``tanh`` everywhere): a few products and a division where glibc's
#: ``tanh`` costs ~115 machine instructions.
SATURATIONS = ("tanh", "rational")


def saturate(y: Sym, kind: str) -> Sym:
    """``tanh(y)`` or its clamped Pade form (:data:`SATURATIONS`)."""
    if kind == "tanh":
        return ca.tanh(y)
    if kind == "rational":
        yc = ca.if_else(y > 3, 3, ca.if_else(y < -3, -3, y))  # exact: the clamp selects, it does not round
        y2 = yc * yc
        return yc * (27 + y2) / (27 + 9 * y2)
    raise ValueError(f"saturation must be one of {', '.join(SATURATIONS)}, got {kind!r}")


@dataclass(frozen=True)
class ClosedLoop:
    """``v_gmr``, Sontag's ``u``, the guidance ``f = s (v_gmr + u)``, ``grad V`` (all (d, n))
    and ``V`` (1, n)."""

    v_gmr: Sym
    u: Sym
    f: Sym
    grad: Sym
    energy: Sym


def closed_loop(x: Sym, params: FieldParameters, settings: LoopSettings, pull: Sym | None = None) -> ClosedLoop:
    """The closed loop at states ``x`` (d, n_points): ``dV/dt = grad V . f = s min(a, -rho) < 0``
    (``< -s lambda V`` with a decay rate) for every ``x != 0``, whatever the parameters.

    ``pull``: the value of ``settings.pull.term(x)`` when the caller has it (it does not depend
    on the parameters: the fit computes it once at its data)."""
    v_gmr = params.gmr(x)
    if params.rest_radius is not None:
        v_gmr = v_gmr - local_rest(x, params.gmr_at_target(), params.rest_radius)
    terms = energy_terms(x, params)
    grad, v = terms.grad, terms.value
    decay = None if settings.decay is None else settings.decay * v
    if settings.pull is None:
        pull = None
    elif pull is None:
        pull = settings.pull.term(x)
    nominal = v_gmr if pull is None else v_gmr + pull
    rho0: float | Sym = settings.rho0
    if settings.rho0_data is not None:
        weak = params.coverage(x)
        if settings.rho0_data_rule == "climb":
            weak = weak * descent_weight(nominal, grad)
        rho0 = settings.rho0 - (settings.rho0 - settings.rho0_data) * weak
    extra = decay
    if settings.step is not None:
        guard = settings.step.term(x, nominal, grad, params, terms)
        extra = guard if extra is None else extra + guard
    u = sontag_control(nominal, grad, rho0, extra)
    if pull is not None:
        u = u + pull
    if settings.margin is not None:
        u = u + _margin_correction(x, grad, v_gmr + u, settings.margin)
    f = v_gmr + u
    if settings.envelope is not None:
        f = f * ca.repmat(settings.envelope.scale(f), f.shape[0], 1)
    if settings.step is not None and settings.step.slow:
        f = f * ca.repmat(settings.step.slowdown(f, grad, terms, params), f.shape[0], 1)
    if settings.modulation is not None:
        f = settings.modulation.apply(x, f)
    return ClosedLoop(v_gmr, u, f, grad, v)


def local_rest(x: Sym, at_target: Sym, radius: float) -> Sym:
    """The local rest's correction ``phi(x) v_gmr(0)`` at states ``x`` (d, n), ``phi(x) =
    exp(-|x|^2 / (2 radius^2))`` (internal units): subtracted from the GMR, it leaves
    ``v_gmr(0) = 0`` exactly (``phi(0) = 1``) and the GMR as it is farther than a few radii from
    the target, where the offsets' correction of ``rest_at_target`` moves the field of every
    Gaussian active at the target."""
    d, n = x.shape
    phi = ca.exp(-ca.sum1(x * x) / (2 * radius**2))
    return ca.repmat(at_target, 1, n) * ca.repmat(phi, d, 1)


#: The climb speed at which the descent weight is 1/2, internal units (a tenth of the
#: demonstrations' RMS speed, which is internal velocity 1: see :meth:`clfgmr.Scaling.from_data`).
DESCENT_SPEED = 0.1


def descent_weight(v: Sym, grad: Sym) -> Sym:
    """``w = 1 / (1 + (max(a_n, 0) / c)^2)`` with ``a_n = b . v / |b|`` the speed at which ``v``
    climbs V (``b = grad V``) and ``c`` = :data:`DESCENT_SPEED` (1, n): 1 where ``v`` goes down V
    or along its level set, 1/2 where it climbs at ``c``, towards 0 where it climbs faster; 1 at
    ``b = 0``. In ``(0, 1]``, continuous wherever ``b != 0`` (and at the target for a field at
    rest there, where ``a_n = O(|x|)``)."""
    g2 = ca.sum1(grad * grad)
    zero = g2 == 0
    climb = positive_part(ca.sum1(grad * v)) / ca.sqrt(g2 + zero) / DESCENT_SPEED
    return 1 / (1 + climb * climb)


def _margin_correction(x: Sym, grad: Sym, f: Sym, margin: Margin) -> Sym:
    """``u_m = -max(b . f + m, 0) b_P / |b_P|^2`` on the margin's components (0 elsewhere), so that
    ``b . (f + u_m) = min(b . f, -m)``. With ``b . f = min(a, -lambda V - rho) < 0`` the factor is at
    most ``m``, which is proportional to ``|b_P / ps_P|``: ``u_m`` stays bounded (by about the
    margin's speed) and vanishes like ``|x|^2`` at the target."""
    d, n = grad.shape
    m = margin.term(x, grad)
    deficit = positive_part(ca.sum1(grad * f) + m)
    norm2 = 0
    for i in margin.components:
        norm2 = norm2 + grad[i, :] ** 2
    scale = deficit / (norm2 + (norm2 == 0))
    rows = [-scale * grad[i, :] if i in margin.components else ca.DM.zeros(1, n) for i in range(d)]
    return ca.vertcat(*rows)


def envelope_for(groups: Sequence[Sequence[int]], limits: Sequence[float], velocity_scale: Sequence[float] | FloatArray,
                 n_dims: int, sharpness: int = 8) -> Envelope:
    """The internal-units :class:`Envelope` of physical speed ``limits`` (one per group) for a
    model whose internal velocity ``i`` is ``velocity_scale[i]`` physical units."""
    weights = [0.0] * n_dims
    for group, limit in zip(groups, limits):
        for i in group:
            weights[i] = float(velocity_scale[i]) / float(limit)
    return Envelope(tuple(tuple(int(i) for i in g) for g in groups), tuple(weights), sharpness)


def energy_of(x: Sym, params: FieldParameters) -> Sym:
    """The energy ``V(x) = W(tau(x))`` (``W(x)`` without a warp), shape (1, n_points)."""
    return energy_terms(x, params).value


@dataclass(frozen=True)
class Energy:
    """``V`` (1, n) and ``grad V`` (d, n) at some states, and with a warp the warped states
    ``y = tau(x)``, ``grad W(y)`` (d, n) and the :class:`clfgmr.warp.WarpTrace` (else None)."""

    value: Sym
    grad: Sym
    y: Sym
    grad_w: Sym
    warp_trace: WarpTrace | None = None


def energy_terms(x: Sym, params: FieldParameters) -> Energy:
    """``V = W(tau(x))`` and ``grad V = D tau^T grad W(tau(x))`` at states ``x`` (d, n)
    (:mod:`clfgmr.warp`; ``V = W`` without a warp), with what :func:`curvature` needs."""
    if params.warp is None:
        g = energy_gradient(x, params.p0, params.p_asym, params.mu_asym)
        return Energy(energy(x, params.p0, params.p_asym, params.mu_asym), g, x, g)
    tr = trace(x, params.warp)
    g_w = energy_gradient(tr.y, params.p0, params.p_asym, params.mu_asym)
    return Energy(energy(tr.y, params.p0, params.p_asym, params.mu_asym), pull_back(tr, params.warp, g_w), tr.y, g_w, tr)


def curvature(terms: Energy, v: Sym, params: FieldParameters) -> Sym:
    """A continuous bound of the second derivative of ``t -> V(x + t v)`` at 0 (1, n): without a warp
    :func:`clfgmr.clf.energy_curvature`; with one, ``max(c_W(y, y') + grad W(y) . y'', 0)`` with
    ``(y', y'')`` the first and second derivatives of ``tau`` along ``v`` (the exact second derivative
    is ``y'^T hess W y' + grad W . y''``, and ``c_W`` bounds the first term)."""
    if params.warp is None or terms.warp_trace is None:
        return energy_curvature(terms.y, v, params.p0, params.p_asym, params.mu_asym)
    first, second = push_forward(terms.warp_trace, params.warp, v)
    bound = energy_curvature(terms.y, first, params.p0, params.p_asym, params.mu_asym) + ca.sum1(terms.grad_w * second)
    return positive_part(bound)
