"""A seeded simulator of single-view pose distributions from a BOP dataset's ground truth.

It stands in for the network: ``Simulator`` is a :class:`~eprogdr.sources.DistributionSource`.
"""

from eprogdr.simulate.simulator import PRESETS as PRESETS
from eprogdr.simulate.simulator import Simulator as Simulator
from eprogdr.simulate.simulator import SimulatorConfig as SimulatorConfig
from eprogdr.simulate.simulator import confusable_transform as confusable_transform
from eprogdr.simulate.simulator import laplace_covariance as laplace_covariance
from eprogdr.simulate.simulator import mixture_log_density as mixture_log_density
from eprogdr.simulate.simulator import simulate_distributions as simulate_distributions
from eprogdr.simulate.simulator import simulate_image as simulate_image
