"""Helpers shared by the test modules."""

from __future__ import annotations

import numpy as np

from clfgmr import FitOptions
from clfgmr.fit import PAPER


def quick_options(**overrides):
    """Small, fast fits for tests: the structure (stability) holds whatever the fit quality. The
    fit is pinned to the paper's (:data:`clfgmr.fit.PAPER`: Ipopt on every sample, a constant gain
    0.1, no rest constraint, no control step: the planted models are of that family, so a fit can
    reproduce them) whatever ``fit()``'s defaults are; the tests of the defaults say so."""
    base = dict(n_gaussians=5, n_asym=1, **PAPER, max_iter=150, stall_tol=1e-3, stall_iter=15, random_state=0)
    base.update(overrides)
    return FitOptions(**base)


def random_box(demos, n, factor=3.0, seed=0):
    """n uniform points in the data's bounding box scaled by ``factor`` about its centre."""
    x, _ = demos.stacked()
    lo, hi = x.min(axis=0), x.max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2 * factor
    rng = np.random.default_rng(seed)
    return centre + rng.uniform(-1, 1, size=(n, x.shape[1])) * half


def strict_json(text):
    """``json.loads`` that refuses NaN/Infinity (not JSON; Python's parser accepts them)."""
    import json

    def refuse(name):
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def rehash(doc):
    """Recompute a model file document's unkeyed hashes, as anyone who edits a file can."""
    from clfgmr._integrity import content_hash, identity_hash

    doc["sha256"] = content_hash(doc["model"])
    if "model_sha256" in doc:
        doc["model_sha256"] = identity_hash(doc["model"])
    return doc


def run_cli(*argv):
    """``clfgmr ARGV`` in this process: (exit code, stdout, stderr)."""
    import io

    from clfgmr.cli import main

    out, err = io.StringIO(), io.StringIO()
    code = main([str(a) for a in argv], stdout=out, stderr=err)
    return code, out.getvalue(), err.getvalue()


def random_theta(layout, rng):
    """A random decision vector of ``layout`` that is a valid field: positive priors and
    diagonals of the triangular factors, the rest ~ N(0, 0.3²)."""
    theta = 0.3 * rng.normal(size=layout.size)
    theta[layout.slices()["priors"]] = rng.uniform(0.1, 1, layout.n_gaussians)
    theta[layout.diagonal_mask()] = 1 + rng.uniform(size=int(layout.diagonal_mask().sum()))
    return theta


def random_warp(n_dims, n_layers=2, n_centres=5, seed=0, size=3.0):
    """A warp with random centres in [-1, 1]^d, width 0.4 and coefficients of free numbers
    ~ N(0, size²) through the fit's bounded parametrisation (each layer's Lipschitz bound near
    its limit for large ``size``)."""
    import casadi as ca

    from clfgmr.warp import EnergyWarp, bounded_coefficients

    rng = np.random.default_rng(seed)
    centres = rng.uniform(-1, 1, (n_centres, n_dims))
    coefficients = [np.array(bounded_coefficients(ca.DM(size * rng.normal(size=(n_dims, n_centres))), 0.4, centres)).T
                    for _ in range(n_layers)]
    return EnergyWarp(centres, 0.4, np.array(coefficients))
