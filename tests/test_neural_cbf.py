"""neural-cbf: the learned barrier's certificate is a proof (Φ ≥ 0 ⇒ b0 ≥ 0 on a grid denser than
the certificate's, and a barrier whose zero level enters the unsafe set fails it), the spectral
bound bounds Φ's slope, and in the loop the certified barrier keeps the point safe while an
uncertified one falls back to the HOCBF rows."""

import sys

import pytest
import torch

from bundlewarp.safety.cbf import CBFLayer, FilterSettings
from bundlewarp.safety.neural_cbf import BarrierDomain, NeuralCBFLayer, certify, train_barrier
from bundlewarp.safety.region import OperatingRegion

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from line_scene import line_scene, model, obs_at, push_at_wall  # noqa: E402

DOMAIN = BarrierDomain(-1.0, 1.0, 1.0, 3.0, inset=0.05)


@pytest.fixture(scope="module")
def trained():
    torch.manual_seed(0)
    return train_barrier(DOMAIN, 2.0, iters=300, attempts=2)


def test_features_are_each_rows_margin_and_rate_from_one_barrier_call():
    from types import SimpleNamespace

    from bundlewarp.safety.neural_cbf import features
    from bundlewarp.scenes.base import SceneSpec

    calls = []

    def barrier(z, env):  # three rows in q = z[:, :2], the wall at env
        calls.append(1)
        q = z[:, :2]
        return torch.stack([env[:, 0] - q[:, 0], 1.0 + q[:, 1], 2.0 - (q ** 2).sum(1)], 1)

    spec = SceneSpec("plane", 4, 2, 4, 4, 2, dt=0.01, horizon=10, control_min=(-1.0, -1.0),
                     control_max=(1.0, 1.0), constraint_names=("a", "b", "c"), goal_tolerance=0.1)
    scene = SimpleNamespace(spec=spec, barrier=barrier)
    z = torch.tensor([[0.3, -0.2, 0.5, 1.5], [1.0, 0.4, -2.0, 0.1]])
    env = torch.tensor([[1.0], [2.0]])
    s = features(scene, z, env)
    q, qd = z[:, :2], z[:, 2:]
    rate = torch.stack([-qd[:, 0], qd[:, 1], -2.0 * (q * qd).sum(1)], 1)
    assert len(calls) == 1 and s.shape == (2, 3, 2)
    assert torch.allclose(s[..., 0], barrier(z, env)) and torch.allclose(s[..., 1], rate)
    # differentiable in z: d(rate of row c)/dq̇ = ∇_q b0 = −2q
    zz = z.clone().requires_grad_(True)
    g = torch.autograd.grad(features(scene, zz, env)[:, 2, 1].sum(), zz)[0]
    assert torch.allclose(g[:, 2:], -2.0 * q)


def test_certified_barrier_is_safe_on_a_dense_grid(trained):
    net, cert = trained
    assert cert.passed and cert.worst_unsafe < 0
    g = torch.Generator().manual_seed(1)
    lo, hi = DOMAIN.lo_hi()
    dense = torch.stack(torch.meshgrid(torch.linspace(-1, 1, 1201), torch.linspace(-1, 1, 301), indexing="ij"), -1)
    pts = torch.cat([dense.reshape(-1, 2), lo + (hi - lo) * torch.rand(200_000, 2, generator=g),
                     torch.stack([1e-4 * torch.rand(20_000, generator=g) - 1e-4,            # just inside b0 < 0
                                  2 * torch.rand(20_000, generator=g) - 1], 1)])
    with torch.no_grad():
        phi = net(pts)
    assert not ((phi >= 0) & (pts[:, 0] < 0)).any()                   # Φ ≥ 0 ⇒ safe
    braking = DOMAIN.safe_label(pts)
    assert (phi[braking] >= 0).float().mean() > 0.95                  # and most of the braking set kept
    # the spectral bound bounds every observed slope
    a, b = pts[:5000], pts[5000:10000]
    with torch.no_grad():
        slope = (net(a) - net(b)).abs() / (a - b).norm(dim=1)
    assert slope.max() <= cert.lipschitz


def test_a_barrier_that_enters_the_unsafe_set_fails_the_certificate(trained):
    import copy
    net = copy.deepcopy(trained[0])
    with torch.no_grad():
        net.net[-2].bias += 2.0                                       # Φ's zero level moves into b0 < 0
        assert (net(torch.tensor([[-0.01, 0.5]])) > 0).all()
    assert not certify(net, DOMAIN, 2.0).passed


def test_in_the_loop_certified_barrier_is_used_and_keeps_the_point_safe():
    scene, s = line_scene(), FilterSettings(2.0, 2.0)
    g = torch.Generator().manual_seed(0)
    z = torch.stack([torch.rand(256, generator=g) * 1.0, torch.rand(256, generator=g) * 1.2 - 0.6], 1)
    region = OperatingRegion(z, torch.zeros_like(z))
    layer = NeuralCBFLayer(scene, model, region, s, iters=300, attempts=2)
    h, _ = push_at_wall(layer, torch.ones(3), steps=250)
    assert layer.certificate.passed and (h >= 0).all() and (h < 0.2).all()   # stops short of the wall
    assert layer.domain.authority == pytest.approx(3.0, rel=1e-6)             # |u| ≤ 3 on ẍ = u
    # uncertified: every row is the HOCBF row of cbf
    layer.certificate.passed = False
    o, u_nom = obs_at(torch.tensor([[0.5, 0.5], [0.9, 0.1]])), torch.full((2, 1), 3.0)
    u, _ = layer.act(o, u_nom)
    u_cbf, _ = CBFLayer(scene, model, s, measurement_aware=False).act(o, u_nom)
    assert torch.allclose(u, u_cbf) and layer.fallback_rows >= 2
