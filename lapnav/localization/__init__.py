"""Localization against a map (paper Section II-D): map database, learned global retrieval, co-visibility
clusters, local features + PnP. ROS-free; the localization_node and the CLI call ``Localizer``."""

from .config import LocalizationConfig
from .database import LocalizationDatabase, build_database, load_database, map_finalizer
from .localizer import Localizer, LocalizeResult

__all__ = [
    "LocalizationConfig",
    "LocalizationDatabase",
    "LocalizeResult",
    "Localizer",
    "build_database",
    "load_database",
    "map_finalizer",
]
