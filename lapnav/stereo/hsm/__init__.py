"""HSM learned stereo backend (paper Section II-B). Importing this package registers the ``hsm`` backend
(lapnav.stereo.backends imports it on first use, so torch loads only when HSM is asked for)."""

from ..backends import register_backend
from .backend import HSMBackend, load_model, shipped_weights
from .model import HSMArch, HSMNet

register_backend("hsm", HSMBackend)

__all__ = ["HSMArch", "HSMBackend", "HSMNet", "load_model", "shipped_weights"]
