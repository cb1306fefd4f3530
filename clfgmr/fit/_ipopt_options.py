"""Ipopt options passed through :class:`~clfgmr.fit.FitOptions` (``ipopt_options``): vetted by Ipopt itself."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import casadi as ca

#: Ipopt options that the fit sets itself (passing them through ``ipopt_options`` is refused).
RESERVED = frozenset({"max_iter", "tol", "hessian_approximation", "print_level", "sb"})


def check_ipopt_options(extra: object) -> None:
    """Raise ValueError unless ``extra`` is a mapping of Ipopt option names (strings, none of
    :data:`RESERVED`) to values Ipopt accepts, vetted on a one-variable probe problem."""
    if not isinstance(extra, Mapping):
        raise ValueError(f"ipopt_options must be a mapping, got {type(extra).__name__}")
    for key in extra:
        if not isinstance(key, str):
            raise ValueError(f"Ipopt option names must be strings, got {key!r}")
        if key in RESERVED:
            raise ValueError(f"Ipopt option {key!r} is set by FitOptions; use the matching field instead")
    if not extra:
        return
    x = ca.MX.sym("x")
    opts: dict[str, Any] = {f"ipopt.{k}": v for k, v in extra.items()}
    opts.update({"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False})
    try:
        ca.nlpsol("clfgmr_probe", "ipopt", {"x": x, "f": x**2}, opts)
    except RuntimeError as err:
        text = str(err).strip().splitlines()[-1]
        raise ValueError(f"invalid Ipopt option in {dict(extra)!r}: {text}") from err
