"""The multi-view methods: the one closed set of names, and the one check of a user's choice.

- "max-sum": the exact mixture NLL (max-sum-mixture, Pfeifer et al., RA-L 2021); the default.
- "max": max-mixture (only the best component is active; Olson & Agarwal, IJRR 2013).
- "hybrid": exact joint MAP over each object's detection modes (gtsam's hybrid factors), then a
  Gaussian refinement with the chosen modes.
- "robust-gaussian": the top component with a Cauchy kernel (the CosyPose-like baseline).

Every layer below the entry points (``solve_scene``, ``IncrementalScene``, ``optimize_scenes``,
the CLI) takes an already checked :data:`Method`; the mixture layers take a :data:`MixtureMethod`.
"""

from __future__ import annotations

from typing import Literal, cast, get_args

from eprogdr.errors import InputError

Method = Literal["max-sum", "max", "hybrid", "robust-gaussian"]
MixtureMethod = Literal["max-sum", "max"]

METHODS: tuple[Method, ...] = get_args(Method)
MIXTURE_METHODS: tuple[MixtureMethod, ...] = get_args(MixtureMethod)
# The exact hybrid solver needs every view at once, so iSAM2 takes the others only.
INCREMENTAL_METHODS: tuple[Method, ...] = ("max-sum", "max", "robust-gaussian")


def check_method(method: object, allowed: tuple[str, ...] = METHODS, field: str = "method") -> Method:
    """``method`` as a :data:`Method`, or an InputError naming the allowed ones."""
    if method not in allowed:
        raise InputError(f"expected one of {list(allowed)}, got {method!r}", field=field)
    return cast(Method, method)
