"""Small problems with known answers.

* :func:`one_d_three_gaussians` - the paper's 1-D illustration (Figs. 5-6): a nonlinear scalar
  system whose demonstrations three Gaussians describe well, but whose GMR alone does not stop
  at the target.
* :func:`linear_spiral` - ``x' = A x`` with ``A = [[-a, -w], [w, -a]]``: ``V = |x|^2`` is a
  Lyapunov function (``A + A^T = -2 a I``) and the single-Gaussian GMR ``v = A x`` is exact.
* :func:`planted_model` / :func:`planted_demos` - a guidance model with chosen parameters and
  the demonstrations that its own closed loop produces, so a fit with the same K and L can
  reach ``J = 0``.
* :func:`hook_demos` - demonstrations that head away from the target for their first third
  before they turn back to it (as LASA's BendedLine and Leaf shapes do): every quadratic V is
  climbed on that stretch, a warped one need not be.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from clfgmr import Demonstrations, GuidanceModel, Scaling
from clfgmr._typing import FloatArray
from clfgmr.gmr import RegressionGMM
from clfgmr.integrate import rk4_step

__all__ = ["one_d_three_gaussians", "linear_spiral", "linear_spiral_model", "planted_model", "planted_demos", "random_model",
           "hook_demos"]



def hook_demos(n_samples: int = 120, duration: float = 6.0) -> Demonstrations:
    """Three hooks ``p(t) = r(t) (cos theta(t), sin theta(t))``, ``r = a (1 - t)(0.6 + 2.4 t)`` (out,
    then in), ``theta = theta_0 + 2.2 t`` over ``t`` in [0, 1] (``a`` = 0.9, 1, 1.1, ``theta_0`` =
    -0.1, 0, 0.1), sampled ``n_samples`` times over ``duration`` seconds; velocities exact."""
    t = np.linspace(0.0, 1.0, n_samples)
    positions, velocities = [], []
    for a, th0 in ((0.9, -0.1), (1.0, 0.0), (1.1, 0.1)):
        r = a * (1 - t) * (0.6 + 2.4 * t)
        dr = a * (1.8 - 4.8 * t)
        th = th0 + 2.2 * t
        p = np.c_[r * np.cos(th), r * np.sin(th)]
        dp = np.c_[dr * np.cos(th) - r * 2.2 * np.sin(th), dr * np.sin(th) + r * 2.2 * np.cos(th)] / duration
        positions.append(p)
        velocities.append(dp)
    return Demonstrations.from_arrays(positions, dt=duration / (n_samples - 1), velocities=velocities)


def _rk4(f: Callable[[FloatArray], FloatArray], x0: FloatArray, dt: float, n: int) -> FloatArray:
    out = np.zeros((n + 1, x0.size))
    out[0] = x0
    x = x0.astype(float)
    for i in range(n):
        x = rk4_step(lambda _t, s: f(s), x, dt)
        out[i + 1] = x
    return out


def one_d_three_gaussians(n_samples: int = 200, starts: tuple[float, ...] = (1.0, 0.9, 1.1)) -> Demonstrations:
    """Demonstrations of ``x' = -x (1.2 + sin(4 x)) / 2`` from ``starts`` (seconds, metres).

    The speed profile has a slow stretch near ``x = 0.8`` and a fast one near ``x = 0.4``:
    three Gaussians capture it (``n_gaussians=3``).
    """

    def f(x: FloatArray) -> FloatArray:
        return -x * (1.2 + np.sin(4 * x)) / 2

    dt = 8.0 / n_samples
    positions = [_rk4(f, np.array([s]), dt, n_samples - 1) for s in starts]
    velocities = [f(p) for p in positions]
    return Demonstrations.from_arrays(positions, dt=dt, velocities=velocities)


def linear_spiral(a: float = 1.0, w: float = 2.0, n_samples: int = 200, n_demos: int = 3) -> tuple[Demonstrations, FloatArray]:
    """Demonstrations of ``x' = A x`` from points on a circle of radius 1, and ``A``."""
    a_mat = np.array([[-a, -w], [w, -a]])
    angles = np.linspace(0, 2 * np.pi, n_demos, endpoint=False) + 0.3
    dt = 4.0 / n_samples
    positions = [_rk4(lambda x: a_mat @ x, np.array([np.cos(t), np.sin(t)]), dt, n_samples - 1) for t in angles]
    velocities = [p @ a_mat.T for p in positions]
    return Demonstrations.from_arrays(positions, dt=dt, velocities=velocities), a_mat


def linear_spiral_model(a_mat: FloatArray, rho0: float = 0.1) -> GuidanceModel:
    """One-Gaussian model whose GMR is exactly ``v = A x`` and whose energy is ``V = |x|^2``."""
    d = a_mat.shape[0]
    reg = RegressionGMM(
        priors=np.ones(1),
        mu_x=np.zeros((1, d)),
        precision_chol=np.eye(d)[None],
        gains=a_mat[None],
        offsets=np.zeros((1, d)),
        conditional_cov=0.1 * np.eye(d)[None],
    )
    return GuidanceModel(reg.to_joint(), np.eye(d), np.zeros((0, d, d)), np.zeros((0, d)), Scaling.identity(d), rho0)


def planted_model(rho0: float = 0.1) -> GuidanceModel:
    """A 2-D, K=3, L=1 model with fixed parameters (internal units = physical units)."""
    d = 2
    reg = RegressionGMM(
        priors=np.array([0.3, 0.4, 0.3]),
        mu_x=np.array([[-0.8, 0.5], [-0.4, -0.2], [-0.05, 0.0]]),
        precision_chol=np.array([[[3.0, 0.0], [0.5, 2.5]], [[2.5, 0.0], [-0.3, 3.0]], [[4.0, 0.0], [0.0, 4.0]]]),
        gains=np.array([[[-0.5, 1.0], [-1.2, -0.6]], [[-0.8, -0.4], [0.6, -0.9]], [[-1.5, 0.0], [0.0, -1.5]]]),
        offsets=np.array([[0.3, -0.2], [0.1, 0.3], [0.0, 0.0]]),
        conditional_cov=np.tile(0.05 * np.eye(d), (3, 1, 1)),
    )
    p0 = np.array([[1.0, 0.2], [0.2, 0.8]])
    p1 = np.array([[[0.6, -0.1], [-0.1, 0.4]]])
    mu1 = np.array([[-0.3, 0.2]])
    return GuidanceModel(reg.to_joint(), p0, p1, mu1, Scaling.identity(d), rho0)


def planted_demos(model: GuidanceModel | None = None, n_samples: int = 150, dt: float = 0.04) -> Demonstrations:
    """Closed-loop rollouts of :func:`planted_model` from three starts, with exact velocities."""
    model = planted_model() if model is None else model
    starts = np.array([[-1.0, 0.6], [-0.9, 0.9], [-1.1, 0.3]])
    traj = model.rollout(starts, dt, n_samples - 1)
    positions = list(traj)
    velocities = [model.velocity(p) for p in positions]
    return Demonstrations.from_arrays(positions, dt=dt, velocities=velocities)


def random_model(n_dims: int = 3, n_gaussians: int = 12, n_asym: int = 1, seed: int = 0, rho0: float = 0.1) -> GuidanceModel:
    """A model with random (valid) parameters and a non-trivial scaling.

    Not fitted to anything: for tests and benchmarks of evaluation and code generation, whose
    cost and correctness do not depend on what the parameters were fitted to.
    """
    rng = np.random.default_rng(seed)
    d, k = n_dims, n_gaussians
    chol = np.tril(rng.normal(0, 0.3, (k, d, d)), -1) + np.eye(d) * rng.uniform(1.5, 4.0, (k, 1, 1))
    reg = RegressionGMM(
        priors=rng.dirichlet(np.full(k, 3.0)),
        mu_x=rng.uniform(-1, 1, (k, d)),
        precision_chol=chol,
        gains=rng.normal(0, 0.7, (k, d, d)) - np.eye(d),
        offsets=rng.normal(0, 0.3, (k, d)),
        conditional_cov=np.tile(0.05 * np.eye(d), (k, 1, 1)),
    )

    def spd() -> FloatArray:
        r = np.tril(rng.normal(0, 0.3, (d, d)), -1) + np.diag(rng.uniform(0.5, 1.5, d))
        return r @ r.T

    p0 = spd()
    p0 *= d / np.trace(p0)
    scaling = Scaling(rng.uniform(5.0, 50.0, d), float(rng.uniform(0.05, 0.5)))
    return GuidanceModel(reg.to_joint(), p0, np.array([spd() for _ in range(n_asym)]).reshape(n_asym, d, d),
                         rng.uniform(-0.5, 0.5, (n_asym, d)), scaling, rho0)
