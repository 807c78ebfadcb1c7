"""Gait optimisation: the tape gradient of the forward distance is an ascent direction (a step
along it increases the distance; a central finite difference along it is positive)."""

import pytest
import torch

from bundlewarp.scenes.worm import WormScene
from bundlewarp.training.gait import apply_gait, gait_distance, nominal_gait, optimise_gait


@pytest.fixture(scope="module")
def scene():
    return WormScene(1, resolution="quick", seed=0)


def test_gradient_step_increases_forward_distance(scene):
    th = nominal_gait().requires_grad_(True)
    d0 = gait_distance(scene, th, cycles=1)
    (g,) = torch.autograd.grad(d0, th)
    assert torch.isfinite(g).all() and float(g.norm()) > 0
    e = g / g.norm()
    eps = 0.05
    with torch.no_grad():
        up = float(gait_distance(scene, nominal_gait() + eps * e, cycles=1))
        down = float(gait_distance(scene, nominal_gait() - eps * e, cycles=1))
    d0 = float(d0.detach())
    assert up > d0 > down, (down, d0, up)
    fd = (up - down) / (2 * eps)
    assert 0.2 <= fd / float(g.norm()) <= 5.0, (fd, float(g.norm()))  # contact: agreement in size only


def test_optimiser_is_deterministic_and_keeps_the_best(scene):
    r1 = optimise_gait(scene, cycles=1, iters=1, step=0.05, verbose=False)
    r2 = optimise_gait(scene, cycles=1, iters=1, step=0.05, verbose=False)
    assert r1.distance == r2.distance and torch.equal(r1.theta, r2.theta)
    assert r1.distance >= r1.initial_distance and len(r1.history) == 2
    torch.testing.assert_close(scene.gait_amplitude, torch.stack([r1.theta[2], r1.theta[3]] * 2))
    with pytest.raises(ValueError, match="theta"):
        apply_gait(scene, torch.tensor([0.0, 0.0, 1.5, 0.5]))
