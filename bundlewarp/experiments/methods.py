"""Methods: named recipes that differ only where they truly differ.

Every method sees the same measurements, runs the same nominal controller and, where it filters,
the same learned model, barrier and QP. What changes:

- ``none``: the nominal controller alone (no safety filter).
- ``cbf``: the HOCBF safety filter on the learned model, treating measurements as exact (δ = 0).
- ``mcbf``: ours: the same filter with the measurement-aware barrier, margins from the fiber radius.
- ``mcbf-mse``: ablation "w/o bundle": ``mcbf`` on a model trained with the plain MSE loss.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    """A recipe. ``filter``: run the safety filter. ``measurement_aware``: use fiber radii in the
    barrier. ``loss``: the dynamics loss of the model the filter uses (``bundle`` or ``mse``).
    ``monitor``: run the sensor fault monitor in the measurement path (``bundlewarp.monitor``)."""

    name: str
    filter: bool
    measurement_aware: bool
    loss: str = "bundle"
    description: str = ""
    monitor: bool = False


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("none", filter=False, measurement_aware=False, description="nominal controller, no filter"),
        Method("cbf", filter=True, measurement_aware=False, description="HOCBF filter, measurements taken as exact"),
        Method("mcbf", filter=True, measurement_aware=True, description="measurement-aware HOCBF filter (ours)"),
        Method("mcbf-mse", filter=True, measurement_aware=True, loss="mse",
               description="ablation: mcbf on a model trained without the bundle weighting"),
    )
}


def get_method(name: str) -> Method:
    """The method called ``name``."""
    if name not in METHODS:
        raise ValueError(f"method: unknown method {name!r}; accepted: {sorted(METHODS)}")
    return METHODS[name]
