"""Dense visual reconstruction: surfel fusion with ICP + photometric odometry (paper Sec. II-C)."""

from .config import FusionConfig
from .fusion import Fusion, TrackResult

__all__ = ["Fusion", "FusionConfig", "TrackResult"]
