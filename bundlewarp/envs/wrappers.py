"""Optional wrappers of :class:`~bundlewarp.envs.vector.BundleVectorEnv`.

- :class:`SafetyFilter`: a safety layer of :mod:`bundlewarp.safety` (default ``mcbf``, the
  measurement-aware HOCBF filter the runner's ``mcbf`` method uses) between the agent's action
  and the plant. It acts at EVERY control step inside the env's action repeat, so it is installed
  in the env's loop (``set_safety``) rather than applied once per env step. It needs a learned
  model: pass one, or let :func:`quick_model` train (or load) one through the runner's model stage.
- :class:`MeasurementFaults`: measurement faults (the ``--fault`` spec strings) in the sensors.

Both take effect at the next ``reset()`` (stepping before it raises).
"""

from __future__ import annotations

import os
import sys
import time
from typing import Sequence

import torch
from gymnasium.vector import VectorWrapper

from ..safety.cbf import FilterSettings
from ..safety.registry import SafetyContext, make_layer
from ..sensors import Fault

__all__ = ["SafetyFilter", "MeasurementFaults", "quick_model"]


def quick_model(scene, root: str = "runs", seed: int = 0, scale: str = "quick", folder: str | None = None
                ) -> tuple[torch.nn.Module, torch.Tensor, torch.Tensor]:
    """``(model, process_var [d], model_error [d])`` for ``scene`` from the runner's data and model
    stages at ``scale``, kept in (and reused from) ``folder``, by default ``root/models/<model id>/``
    like ``bundlewarp run`` (the id changes with the package's source). Collecting and training
    takes a minute or more on a CPU the first time (it says so on stderr)."""
    from ..experiments.runner import RunConfig, learned_model  # noqa: PLC0415 (the runner only when asked)

    cfg = RunConfig(scene=scene.spec.name, scale=scale, seed=seed, device=str(scene.device))
    cfg.validate()
    out = folder if folder is not None else os.path.join(root, "models", cfg.model_id())
    fresh = not os.path.exists(os.path.join(out, "model-bundle.pt"))
    print(f"[bundlewarp.envs] {'training' if fresh else 'loading'} the {scale}-scale learned model of "
          f"{scene.spec.name!r} in {out}" + (" (data collection + training: minutes on a CPU; reused next time)"
                                             if fresh else ""), file=sys.stderr, flush=True)
    os.makedirs(out, exist_ok=True)
    t0 = time.time()
    model, process_var, model_error = learned_model(cfg, out, scene)
    print(f"[bundlewarp.envs] model ready in {time.time() - t0:.1f} s", file=sys.stderr, flush=True)
    return model, process_var, model_error


class SafetyFilter(VectorWrapper):
    """The safety layer ``layer`` (a name in ``bundlewarp.safety.registry.LAYERS``) on ``model``.

    Args:
        model, process_var, model_error: the learned ``f̂``, its process variance ``[d]`` (the state
            estimator's; the filter reads the estimate) and its error bound ``[d]`` (mcbf's margin).
            ``model=None``: :func:`quick_model` (``model_root``, ``seed``).
        settings: HOCBF gains and QP backend (default the scene's ``CBF_GAINS``).

    ``info["intervened"] [N]``: the layer changed the action at some control step of this env step;
    the reward's intervention penalty prices the change (``RewardWeights.intervention``).
    ``info["slack"] [N]``: the largest row violation the filter had to accept in the step (0 where
    every step's QP was feasible; rows' units, m/s² at relative degree 2).
    """

    def __init__(self, env, model=None, process_var: torch.Tensor | None = None,
                 model_error: torch.Tensor | None = None, layer: str = "mcbf",
                 settings: FilterSettings | None = None, model_root: str = "runs", seed: int = 0):
        super().__init__(env)
        base = env.unwrapped
        scene = base.scene
        if model is None:
            model, process_var, model_error = quick_model(scene, model_root, seed)
        settings = FilterSettings(**scene.CBF_GAINS) if settings is None else settings
        base.set_model(model, process_var)
        base.set_safety(make_layer(layer, scene, model, SafetyContext(settings, model_error)))
        self.model, self.process_var, self.model_error = model, process_var, model_error


class MeasurementFaults(VectorWrapper):
    """Faults in the sensors: ``--fault`` spec strings (e.g. ``"gaussian:0.5"``, ``"failure:random"``;
    :func:`bundlewarp.sensors.parse_fault`) or :class:`~bundlewarp.sensors.Fault` objects, applied
    after the nominal noise; their clock is described in :mod:`bundlewarp.envs.vector`."""

    def __init__(self, env, faults: Sequence[str | Fault]):
        super().__init__(env)
        env.unwrapped.set_faults(faults)
