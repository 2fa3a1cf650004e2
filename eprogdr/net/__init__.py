"""The EPRO-GDR network: timm backbone, geometry head with w2D, Patch-PnP, pose decoding."""

from eprogdr.net.config import NetworkConfig
from eprogdr.net.model import EProGDR, NetworkOutput

__all__ = ["EProGDR", "NetworkConfig", "NetworkOutput"]
