"""Safety layers behind one interface (``reset(episode)``, ``act(obs, u_nom) -> (u, info)``)."""

from .base import PassThrough, SafetyInfo, SafetyLayer
from .cbf import CBFLayer, FilterSettings

__all__ = ["SafetyLayer", "SafetyInfo", "PassThrough", "CBFLayer", "FilterSettings"]
