import math
"""MeasurementBundle fibers, the connection estimator, and the Gronwall uncertainty tube."""

import pytest
import torch

from bundlewarp.bundle import ConnectionEstimator, MeasurementBundle, kalman_gain, lipschitz_estimate, uncertainty_tube
from bundlewarp.sensors import SensorArray, SensorBlock, ball_noise


class DirectSensor(SensorArray):
    """y = x (2-D), radius growing with distance to a sensor at the origin."""

    def __init__(self, base=0.01, slope=0.05):
        super().__init__([SensorBlock("x0", 1), SensorBlock("x1", 1)])
        self.base, self.slope = base, slope

    def h(self, x):
        return x.clone()

    def block_radius(self, x):
        return (self.base + self.slope * x.norm(dim=1, keepdim=True)).expand(-1, 2)


def test_fiber_centre_radius_and_covariance():
    s = DirectSensor()
    b = MeasurementBundle(s)
    x = torch.tensor([[0.0, 0.0], [3.0, 4.0]])
    c, r = b.fiber(x)
    assert torch.equal(c, x)
    torch.testing.assert_close(r, torch.tensor([[0.01, 0.01], [0.26, 0.26]]))
    cov = b.covariance(x)
    torch.testing.assert_close(torch.diagonal(cov, dim1=1, dim2=2), r**2 / 3.0)  # 1-D ball: uniform, var δ²/3
    with pytest.raises(ValueError, match="y"):
        b.contains(x, torch.zeros(2, 3))


def test_kalman_gain_limits_and_monotonicity():
    r = torch.tensor([1e-12, 1e-4, 1e-2, 1.0, 1e6])
    k = kalman_gain(r, process_var=1e-2, dt=0.01)
    assert torch.all(k[:-1] > k[1:])  # worse sensing, smaller gain
    assert abs(k[0].item() * 0.01 - 1.0) < 1e-3 and k[-1].item() * 0.01 < 1e-3
    # fixed point of the discrete Riccati recursion: P- = P + Q, L = P-/(P- + R), P = (1-L) P-
    q, rr, dt = 1e-2 * 0.01, 1e-2, 0.01
    L = kalman_gain(torch.tensor([rr]), 1e-2, dt).item() * dt
    pm = q / L  # from L² R/(1-L) = Q  <=>  P- = Q/L
    assert abs(pm / (pm + rr) - L) < 1e-9


def linear_model(A, B):
    return lambda x, u: x @ A.T + u @ B.T


def test_estimator_error_stays_inside_gronwall_tube():
    """Observer on a stable linear system with worst-case bounded noise: the error never leaves ε(t)."""
    torch.manual_seed(0)
    A = torch.tensor([[-0.5, 1.0], [-1.0, -0.5]])
    B = torch.eye(2)
    f = linear_model(A, B)
    s = DirectSensor(base=0.05, slope=0.0)
    dt, steps, n = 1e-3, 3000, 64
    est = ConnectionEstimator(f, dt, process_var=1.0)
    x = torch.randn(n, 2)
    x_hat = x + 0.2 * torch.randn(n, 2)
    eps0 = (x_hat - x).norm(dim=1).max().item()
    lip = lipschitz_estimate(lambda z: f(z, torch.zeros(z.shape[0], 2)), x).item()
    g = torch.Generator().manual_seed(0)
    errs = []
    for k in range(steps):
        u = torch.sin(torch.tensor(k * dt)).expand(n, 2)
        radius = s.radius(x)
        y = s.h(x) + ball_noise(s, s.block_radius(x), g)
        gain = torch.diagonal(est.K(x_hat, radius), dim1=1, dim2=2).min().item()
        x_hat = est.update(x_hat, u, y, radius)
        x = x + dt * f(x, u)
        errs.append((x_hat - x).norm(dim=1).max().item())
    t = torch.arange(1, steps + 1) * dt
    # ‖K v‖ ≤ k ‖v‖ with ‖v‖ ≤ δ√2 over the two 1-D blocks; Euler discretisation error ~ O(dt)
    eps, tube = uncertainty_tube(t, eps0, lip, gain, 0.05 * 2**0.5)
    err = torch.tensor(errs, dtype=torch.float64)
    assert (err <= eps * 1.02 + 1e-4).all()
    assert err[-500:].mean() < err[0]  # the observer actually converges
    assert torch.all(tube >= eps)


def test_estimator_prediction_keeps_an_undamped_mode_with_rk4_not_euler():
    """ω dt = 0.2 and no useful measurement (huge radius): the RK4 prediction follows the exact
    rotation to 1e-3 over 300 steps, forward Euler grows by √(1 + 0.04)^300 ≈ 360."""
    w, dt, steps = 10.0, 0.02, 300
    f = linear_model(torch.tensor([[0.0, 1.0], [-w * w, 0.0]], dtype=torch.float64), torch.zeros(2, 1, dtype=torch.float64))
    x0 = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    u = torch.zeros(1, 1, dtype=torch.float64)
    radius = torch.full((1, 2), 1e6, dtype=torch.float64)
    finals = {}
    for method in ("rk4", "euler"):
        est = ConnectionEstimator(f, dt, process_var=1e-12, integrator=method)
        x = x0
        for _ in range(steps):
            x = est.update(x, u, torch.zeros(1, 2, dtype=torch.float64), radius)
        finals[method] = x
    exact = torch.tensor([[math.cos(w * dt * steps), -w * math.sin(w * dt * steps)]], dtype=torch.float64)
    torch.testing.assert_close(finals["rk4"], exact, atol=5e-3 * w, rtol=0)
    assert finals["euler"].norm() > 100 * exact.norm()
    with pytest.raises(ValueError, match="integrator"):
        ConnectionEstimator(f, dt, 1.0, integrator="leapfrog")


def test_tube_closed_form_and_bad_input():
    t = torch.tensor([0.0, 1.0, 2.0])
    eps, tube = uncertainty_tube(t, eps0=0.1, lipschitz_f=1.0, gain=1.0, radius=0.2)
    torch.testing.assert_close(eps, torch.tensor([0.1, 0.3, 0.5], dtype=torch.float64))  # a = 0: linear growth
    eps, _ = uncertainty_tube(t, 0.0, 0.0, 2.0, 0.1)
    torch.testing.assert_close(eps, 0.1 * (1 - torch.exp(-2.0 * t)).double())  # converges to δ
    with pytest.raises(ValueError, match="gain"):
        uncertainty_tube(t, 0.0, 1.0, -1.0, 0.1)


def test_lipschitz_estimate_of_linear_map_is_its_spectral_norm():
    A = torch.tensor([[2.0, 1.0], [0.0, 0.5]])
    x = torch.randn(8, 2)
    got = lipschitz_estimate(lambda z: z @ A.T, x)
    torch.testing.assert_close(got, torch.linalg.matrix_norm(A, ord=2))


def test_estimator_rejects_nan_measurements():
    est = ConnectionEstimator(lambda x, u: -x, 0.01, 1.0)
    with pytest.raises(ValueError, match="y"):
        est.update(torch.zeros(2, 2), torch.zeros(2, 2), torch.full((2, 2), float("nan")), torch.ones(2, 2))
    with pytest.raises(ValueError, match="dt"):
        ConnectionEstimator(lambda x, u: x, 0.0, 1.0)
