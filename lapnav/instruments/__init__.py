"""Instrument masks (issue 28): which pixels of a rectified left image are surgical instruments (or console
overlays), from the image's appearance and, where given, its depth; ROS-free, on the CPU. See
lapnav.instruments.mask for the method, its cost and what it gets on which data, and lapnav.instruments.overlay
for console overlays."""

from .mask import Appearance, InstrumentMaskConfig, InstrumentMasker, MaskResult
from .overlay import OverlayConfig, OverlayDetector

__all__ = ["Appearance", "InstrumentMaskConfig", "InstrumentMasker", "MaskResult", "OverlayConfig", "OverlayDetector"]
