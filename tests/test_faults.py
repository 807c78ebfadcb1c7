"""The CLI fault suite (relative to each sensor's nominal scale) and the clipped Gaussian, drifting
sensor the process scenes share: sample statistics, exact offsets, exact delays in steps,
failure modes, calibration."""

import math

import pytest
import torch

from bundlewarp.scenes.process_common import CLIP_SIGMA, ClippedGaussianSensors
from bundlewarp.sensors import Delay, DriftingBias, MeasurementProcess, parse_fault

SIGMA = [0.1, 2.0, 0.0]  # two noisy channels and an exact clock
DRIFT = [0.01, 0.0, 0.0]  # units/s on channel 0


def sensors(n, drift=True):
    s = ClippedGaussianSensors(["a", "b", "clock"], SIGMA, read=lambda x: x, device="cpu",
                               drift_max=DRIFT if drift else None, clock=(lambda x: x[:, 2]) if drift else None,
                               clock_channel=2 if drift else None)
    if drift:
        s.set_drift(torch.linspace(-DRIFT[0], DRIFT[0], n)[:, None] * torch.tensor([[1.0, 0.0, 0.0]]))
    return s


def states(n, t=0.0):
    return torch.cat([torch.full((n, 1), 3.0), torch.full((n, 1), -1.0), torch.full((n, 1), t)], 1)


def test_nominal_noise_is_clipped_gaussian_plus_drift_inside_the_bound():
    n = 20000
    s = sensors(n)
    t = 100.0
    x = states(n, t)
    v = s.nominal_noise(x, torch.Generator().manual_seed(0))
    drift = s.drift[:, 0] * t
    noise = torch.stack([v[:, 0] - drift, v[:, 1]], 1)
    # a normal clipped at ±c σ has variance σ²(1 − e − 2cφ(c) + c² e), e = erfc(c/√2)
    c = CLIP_SIGMA
    e = math.erfc(c / math.sqrt(2))
    factor = math.sqrt(1 - e - 2 * c * math.exp(-c * c / 2) / math.sqrt(2 * math.pi) + c * c * e)
    torch.testing.assert_close(noise.std(0), torch.tensor(SIGMA[:2]) * factor, rtol=0.02, atol=0)
    assert (noise.abs() <= CLIP_SIGMA * torch.tensor(SIGMA[:2]) + 1e-6).all()
    assert (noise.abs().amax(0) > 2.9 * torch.tensor(SIGMA[:2])).all()  # reaches the edge
    assert torch.all(v[:, 2] == 0)  # the clock is exact
    # true radius covers |v|; the usable bound (λ_max t̂ from the clock reading) covers the true radius
    assert (v.abs() <= s.radius(x) + 1e-6).all()
    y = x + v
    assert (s.expand(s.block_radius_bound(y)) >= s.radius(x) - 1e-7).all()
    assert torch.allclose(s.block_radius_bound(y)[:, 0], torch.full((n,), 3 * SIGMA[0] + DRIFT[0] * t))


def run(faults, n=4000, steps=6, dt=0.5, duration=None, noise=False, x_of=None):
    s = sensors(n, drift=False)
    p = MeasurementProcess(s, n, dt, seed=3, faults=faults, nominal_noise=noise, duration=duration)
    xs = [x_of(k) if x_of else states(n, k * dt) for k in range(steps)]
    return torch.stack([p.measure(x)[0] for x in xs]), torch.stack(xs), s


def test_relative_gaussian_and_bias_scale_with_the_sensor():
    ys, xs, s = run([parse_fault("gaussian:0.1")], steps=3)
    err = (ys - xs).reshape(-1, 3)
    scale = CLIP_SIGMA * torch.tensor(SIGMA)
    torch.testing.assert_close(err.std(0)[:2], 0.1 * scale[:2], rtol=0.03, atol=0)
    assert err[:, :2].mean(0).abs().max() < 0.003 * scale[1]
    assert torch.all(err[:, 2] == 0)  # exact channels have scale 0
    ys, xs, _ = run([parse_fault("bias:0.2")], steps=2)
    torch.testing.assert_close(ys - xs, (0.2 * scale).expand_as(ys))


def test_relative_drift_reaches_its_amplitude_at_the_end_of_the_horizon():
    dt, duration = 0.5, 2.5
    ys, xs, _ = run([parse_fault("drift:0.5")], steps=6, dt=dt, duration=duration)
    scale = CLIP_SIGMA * torch.tensor(SIGMA)
    for k in range(6):
        torch.testing.assert_close(ys[k] - xs[k], (0.5 * scale * k * dt / duration).expand_as(xs[k]))
    with pytest.raises(ValueError, match="duration"):
        run([DriftingBias(0.5, relative=True)], steps=1)  # no horizon known
    with pytest.raises(ValueError, match="duration"):
        MeasurementProcess(sensors(2), 2, 0.1, seed=0, duration=-1.0)


@pytest.mark.parametrize("seconds, dt, steps", [(0.05, 0.01, 5), (0.05, 0.02, 3), (0.1, 0.02, 5), (0.05, 60.0, 1),
                                                (0.0, 0.02, 0)])
def test_delay_is_the_freshest_frame_at_least_that_old(seconds, dt, steps):
    f = parse_fault(f"delay:{seconds}")
    assert isinstance(f, Delay)
    ys, xs, _ = run([f], n=3, steps=10, dt=dt, x_of=lambda k: states(3, k) + k)
    for k in range(10):
        torch.testing.assert_close(ys[k], xs[max(k - steps, 0)])


def test_failure_modes_fail_sensed_channels_only():
    dt = 0.5
    x_of = lambda k: states(2, k * dt) + torch.tensor([[k, 2.0 * k, 0.0]])  # noqa: E731
    scale = CLIP_SIGMA * torch.tensor(SIGMA)
    ys, xs, _ = run([parse_fault("failure:1.0")], n=2, steps=5, dt=dt, x_of=x_of)  # fails from step 2
    for k in range(5):
        src = xs[k] if k < 2 else xs[1]
        torch.testing.assert_close(ys[k, :, :2], src[:, :2])
        torch.testing.assert_close(ys[k, :, 2], xs[k][:, 2])  # the clock keeps running
    ys, xs, _ = run([parse_fault("failure:0:zero")], n=2, steps=2, dt=dt, x_of=x_of)
    assert torch.all(ys[:, :, :2] == 0) and torch.equal(ys[:, :, 2], xs[:, :, 2])
    ys, xs, _ = run([parse_fault("failure:1.0:max")], n=2, steps=4, dt=dt, x_of=x_of)
    torch.testing.assert_close(ys[3, :, :2], xs[1][:, :2] + 10.0 * scale[:2])
    torch.testing.assert_close(ys[1], xs[1])


def test_parse_fault_rejects_bad_specs():
    for bad, word in (("gaussian:0.1:zero", "mode"), ("failure:1:explode", "mode"), ("bias:inf", "finite"),
                      ("drift", "number")):
        with pytest.raises(ValueError, match=word):
            parse_fault(bad)
    assert parse_fault("failure:2.5").mode == "stuck" and parse_fault("gaussian:0.3").relative


def test_calibration_happens_once_per_reset():
    n = 8
    s = sensors(n, drift=False)
    f = parse_fault("bias:1.0")
    p = MeasurementProcess(s, n, 1.0, seed=0, faults=[f], nominal_noise=False)
    p.measure(states(n))
    first = f.offset.clone()
    p.measure(states(n) * 10.0)  # a later, different reading does not rescale
    assert torch.equal(f.offset, first)
    p.reset()
    torch.testing.assert_close(p.measure(states(n))[0] - states(n), first.expand(n, 3))
