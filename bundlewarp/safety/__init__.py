"""Safety layers behind one interface (``reset(episode)``, ``act(obs, u_nom) -> (u, info)``)."""

from .base import PassThrough, SafetyInfo, SafetyLayer
from .cbf import CBFLayer, FilterSettings
from .fallback import FallbackLayer

__all__ = ["SafetyLayer", "SafetyInfo", "PassThrough", "CBFLayer", "FilterSettings", "FallbackLayer"]
