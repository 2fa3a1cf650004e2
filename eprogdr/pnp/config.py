"""``PnPConfig``: EPro-PnP's cost as a network is trained with it and used (part of every run's config).

The Huber threshold of the reprojection cost, δ = ``relative_delta`` · mean(w2D) · spread(x2D)
(``eprogdr.pnp.cost.huber_delta``; EPro-PnP's 0.1), sets the shape of the pose distribution: residuals
beyond δ cost linearly, so its tails fall off exponentially instead of as a Gaussian's. Phase 2 trains the
weights under it and inference must sample the same distribution, so the value travels in the
checkpoint (``eprogdr.checkpoints.contents``) like the network's shape; a checkpoint without it was
trained at EPro-PnP's 0.1.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from eprogdr.errors import InputError
from eprogdr.pnp.layer import EProPnPOptions
from eprogdr.pnp.levenberg_marquardt import LMOptions
from eprogdr.pnp.solve import SolverOptions

MAX_RELATIVE_DELTA = 1e6
"""At 10⁶ no residual reaches the threshold: the cost is the plain Gaussian one (``bench/pnp.py``)."""


@dataclass(frozen=True)
class PnPConfig:
    """relative_delta: the Huber threshold relative to the correspondences' weights and spread, in
    (0, 10⁶] (EPro-PnP's 0.1)."""

    relative_delta: float = 0.1

    def __post_init__(self) -> None:
        v = self.relative_delta
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v <= MAX_RELATIVE_DELTA:
            raise InputError(
                f"expected a number in (0, {MAX_RELATIVE_DELTA:g}], got {v!r}", field="relative_delta"
            )


def _lm_options(config: PnPConfig, base: LMOptions) -> LMOptions:
    return dataclasses.replace(base, relative_delta=config.relative_delta)


def solver_options(config: PnPConfig, base: SolverOptions = SolverOptions()) -> SolverOptions:
    """``base`` with the config's cost: the mode and the samples of ``pose_distribution`` use it."""
    return dataclasses.replace(base, lm=_lm_options(config, base.lm))


def layer_options(config: PnPConfig, base: EProPnPOptions = EProPnPOptions()) -> EProPnPOptions:
    """``base`` (EPro-PnP's training settings) with the config's cost in its training solve and sampler
    and in its inference settings."""
    inference = dataclasses.replace(base.inference, solver=solver_options(config, base.inference.solver))
    return dataclasses.replace(base, lm=_lm_options(config, base.lm), inference=inference)
