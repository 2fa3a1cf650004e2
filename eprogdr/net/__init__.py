"""The EPRO-GDR network: timm backbone, geometry head with w2D, Patch-PnP, pose decoding.

``eprogdr.net.config`` is light; the model (torch, timm) is imported on first use of ``EProGDR``.
"""

from eprogdr.net.config import NetworkConfig


def __getattr__(name: str):
    if name in ("EProGDR", "NetworkOutput"):
        from eprogdr.net import model

        return getattr(model, name)
    raise AttributeError(f"module 'eprogdr.net' has no attribute {name!r}")


__all__ = ["EProGDR", "NetworkConfig", "NetworkOutput"]
