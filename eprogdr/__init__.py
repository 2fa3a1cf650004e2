"""EPRO-GDR: single-view 6D pose estimation that outputs pose distributions.

Subpackages:
- ``eprogdr.bop``: reading and writing BOP datasets, results CSV, detections JSON.
- ``eprogdr.metrics``: BOP pose errors and the BOP19 AR score.
- ``eprogdr.render``: CPU ray-casting renderer (trimesh + Embree).
- ``eprogdr.synth``: demo objects and the synthetic BOP dataset generator.
- ``eprogdr.pnp``: EPro-PnP, the probabilistic PnP layer.
- ``eprogdr.distribution``: the pose distribution, the contract with ``sceneopt``.
- ``eprogdr.data``, ``eprogdr.net``, ``eprogdr.train``: the network's training data, model and training.
- ``eprogdr.estimator``: ``Estimator`` — image + intrinsics + detections → pose distributions.
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    # ``eprogdr.Estimator`` without importing torch and timm for every ``import eprogdr``.
    if name == "Estimator":
        from eprogdr.estimator import Estimator

        return Estimator
    raise AttributeError(f"module 'eprogdr' has no attribute {name!r}")
