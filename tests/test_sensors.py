"""Sensors: fibers, covariance, in-fiber noise, and every fault as specified."""


import pytest
import torch

from bundlewarp.bundle import MeasurementBundle
from bundlewarp.sensors import (Bias, Delay, DriftingBias, Failure, Gaussian, MeasurementProcess,
                                SensorArray, SensorBlock, ball_noise, parse_fault)


class RangeSensors(SensorArray):
    """Two point sensors at fixed places measuring [x − s, ‖x − s‖], radius α‖x − s‖ (grows with
    distance to the sensor), plus a direct 2-D position fix of radius 0.01."""

    def __init__(self, alpha=0.02):
        super().__init__([SensorBlock("fix", 2), SensorBlock("s0", 3), SensorBlock("s1", 3)])
        self.alpha = alpha
        self.where = torch.tensor([[0.0, 0.0], [1.0, 0.0]])

    def h(self, x):
        out = [x]
        for s in self.where:
            r = x - s
            out.append(torch.cat([r, r.norm(dim=1, keepdim=True)], 1))
        return torch.cat(out, 1)

    def block_radius(self, x):
        d = (x.unsqueeze(1) - self.where.unsqueeze(0)).norm(dim=2)
        return torch.cat([torch.full((x.shape[0], 1), 0.01), self.alpha * d], 1)

    def block_radius_bound(self, y):
        # ‖[r, |r|]‖ = √2 |r|; measured norm ≥ (1 − α)√2|r| ... use the measured depth channel
        depth = torch.stack([y[:, 4], y[:, 7]], 1).abs()
        return torch.cat([torch.full((y.shape[0], 1), 0.01), self.alpha * depth / (1 - self.alpha)], 1)


def states(n=512, seed=0):
    return torch.rand(n, 2, generator=torch.Generator().manual_seed(seed)) * 2.0 - 0.5


def test_radius_grows_with_distance_and_expands_per_block():
    s = RangeSensors()
    x = torch.tensor([[0.1, 0.0], [0.5, 0.0]])
    r = s.radius(x)
    assert r.shape == (2, 8)
    assert torch.allclose(r[:, :2], torch.full((2, 2), 0.01))
    assert r[1, 2] > r[0, 2]  # farther from sensor 0
    assert r[1, 5] < r[0, 5]  # closer to sensor 1
    assert torch.all(r[:, 2:5] == r[:, 2:3])


def test_ball_noise_stays_in_fiber_and_fills_it():
    s = RangeSensors()
    x = states()
    rb = s.block_radius(x)
    g = torch.Generator().manual_seed(3)
    bundle = MeasurementBundle(s)
    max_frac = torch.zeros(3)
    for _ in range(20):
        v = ball_noise(s, rb, g)
        assert bundle.contains(x, s.h(x) + v).all()
        for i, b in enumerate(s.blocks):
            sl = s.block_slice(b.name)
            max_frac[i] = max(max_frac[i], (v[:, sl].norm(dim=1) / rb[:, i]).max())
    assert (max_frac > 0.97).all()  # reaches the fiber's edge
    # just outside is not in the fiber
    v = ball_noise(s, rb, g)
    sl = s.block_slice("s0")
    v[:, sl] *= 1.05 * rb[:, 1:2] / v[:, sl].norm(dim=1, keepdim=True)
    assert not bundle.contains(x, s.h(x) + v).any()


def test_covariance_matches_sample_covariance():
    s = RangeSensors()
    x = states(4).repeat_interleave(20000, 0)
    rb = s.block_radius(x)
    v = ball_noise(s, rb, torch.Generator().manual_seed(0)).reshape(4, 20000, 8)
    sample_var = v.var(dim=1)
    cov = s.covariance(x[::20000])
    torch.testing.assert_close(sample_var, torch.diagonal(cov, dim1=1, dim2=2), rtol=0.05, atol=1e-9)


def test_radius_bound_from_measurement_covers_true_radius():
    s = RangeSensors()
    x = states(4096)
    p = MeasurementProcess(s, 4096, dt=0.01, seed=0)
    for _ in range(5):
        y, bound = p.measure(x)
        assert (bound >= s.radius(x) - 1e-7).all()


def process(faults, n=8, dt=0.01, noise=False):
    return MeasurementProcess(RangeSensors(), n, dt=dt, seed=1, faults=faults, nominal_noise=noise)


def test_gaussian_fault_statistics():
    p = process([Gaussian(0.1, which=[0])], n=20000)
    x = torch.zeros(20000, 2) + 0.3
    y, _ = p.measure(x)
    clean = RangeSensors().h(x)
    err = y - clean
    assert abs(err[:, 0].std().item() - 0.1) < 0.003
    assert abs(err[:, 0].mean().item()) < 0.003
    assert torch.all(err[:, 1:] == 0)


def test_bias_and_drift_are_exact():
    x = torch.zeros(8, 2) + 0.3
    clean = RangeSensors().h(x)
    p = process([Bias(0.2)])
    y, _ = p.measure(x)
    torch.testing.assert_close(y - clean, torch.full_like(y, 0.2))
    p = process([DriftingBias(0.5, which=[1])], dt=0.1)
    for k in range(6):
        y, _ = p.measure(x)
        torch.testing.assert_close((y - clean)[:, 1], torch.full((8,), 0.5 * 0.1 * k))
        assert torch.all((y - clean)[:, 0] == 0)


def test_delay_is_exact_in_steps():
    dt = 0.01
    p = process([Delay(0.05)], dt=dt)  # 5 steps
    xs = [torch.full((8, 2), 0.1 * k) for k in range(12)]
    ys = [p.measure(x)[0] for x in xs]
    h = RangeSensors().h
    for k in range(12):
        torch.testing.assert_close(ys[k], h(xs[max(k - 5, 0)]))


def test_failure_modes_per_world():
    n = 4
    when = torch.tensor([0.0, 0.02, 0.05, 10.0])
    xs = [torch.full((n, 2), 0.1 * (k + 1)) for k in range(8)]
    h = RangeSensors().h
    p = process([Failure(which=[0, 1], when=when, mode="stuck")], n=n)
    ys = torch.stack([p.measure(x)[0] for x in xs])  # [T, N, k]
    first_failed_step = [0, 2, 5, 99]  # t_k = 0.01 k >= when
    for w in range(n):
        for k in range(8):
            kf = first_failed_step[w]
            src = k if k < kf else max(kf - 1, 0)  # stuck at the last good frame
            torch.testing.assert_close(ys[k, w, :2], h(xs[src])[w, :2])
            torch.testing.assert_close(ys[k, w, 2:], h(xs[k])[w, 2:])
    p = process([Failure(which=[2], when=0.0, mode="zero")], n=n)
    assert torch.all(p.measure(xs[0])[0][:, 2] == 0)
    p = process([Failure(which=None, when=0.0, mode="max", value=5.0)], n=n)
    assert torch.all(p.measure(xs[0])[0] == 5.0)


def test_faults_compose_in_order_and_reset_restores():
    x = torch.zeros(8, 2) + 0.3
    clean = RangeSensors().h(x)
    p = process([DriftingBias(1.0), Delay(0.02)], dt=0.01)
    ys = [p.measure(x)[0] for _ in range(5)]
    torch.testing.assert_close(ys[4] - clean, torch.full_like(clean, 0.02))  # drift at t=0.02, delayed 2
    p.reset()
    torch.testing.assert_close(p.measure(x)[0], clean)


def test_seeded_noise_is_deterministic():
    x = states(16)
    a = MeasurementProcess(RangeSensors(), 16, 0.01, seed=7).measure(x)[0]
    b = MeasurementProcess(RangeSensors(), 16, 0.01, seed=7).measure(x)[0]
    c = MeasurementProcess(RangeSensors(), 16, 0.01, seed=8).measure(x)[0]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_parse_fault_and_bad_inputs():
    assert isinstance(parse_fault("gaussian:0.1"), Gaussian)
    assert parse_fault("delay:0.1").seconds == 0.1
    assert isinstance(parse_fault("failure:2"), Failure)
    with pytest.raises(ValueError, match="fault"):
        parse_fault("wobble:1")
    with pytest.raises(ValueError, match="fault"):
        parse_fault("bias:x")
    with pytest.raises(ValueError, match="sigma"):
        Gaussian(-1.0)
    with pytest.raises(ValueError, match="seconds"):
        Delay(-0.1)
    with pytest.raises(ValueError, match="mode"):
        Failure(mode="explode")
    with pytest.raises(ValueError, match="which"):
        process([Bias(0.1, which=[99])])
    with pytest.raises(ValueError, match="when"):
        process([Failure(when=torch.zeros(3))], n=4)
    with pytest.raises(ValueError, match="dt"):
        MeasurementProcess(RangeSensors(), 4, dt=0.0, seed=0)
