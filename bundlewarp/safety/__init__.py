"""Safety layers behind one interface (:class:`SafetyLayer`): ``layer.reset(episode)``,
``layer.act(obs, u_nom) -> (u, info)`` on a :class:`~bundlewarp.loop.Observation` (what a
controller sees), ``info`` a :class:`SafetyInfo`.

- :class:`CBFLayer` (``cbf``/``mcbf``: HOCBF rows on a learned model, measurement-blind or aware,
  :class:`FilterSettings` its gains and QP backend), :class:`PassThrough` (``none``),
  :class:`FallbackLayer` (a scene's safe degradation where the sensors cannot certify a step);
- by module: ``robust`` (a constant-margin robust CBF), ``mrcbf`` (measurement-robust CBF, a cone
  program), ``region`` (the operating region those assume), ``registry`` (layers by name).

Outside a scene's loop, one call certifies an action: :func:`bundlewarp.certify_action` (model,
barrier, measured state with its radius, u_nom -> safe u with status, slack, active rows, margin).
"""

from .base import PassThrough, SafetyInfo, SafetyLayer
from .cbf import CBFLayer, FilterSettings
from .fallback import FallbackLayer

__all__ = ["SafetyLayer", "SafetyInfo", "PassThrough", "CBFLayer", "FilterSettings", "FallbackLayer"]
