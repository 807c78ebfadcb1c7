"""The fault monitor (bundlewarp.monitor) and what it stands on: the dead-reckoning tube against
closed forms, the repeat bound against sampled noise, each detector's detection time on the
pure-torch point scene (true model) and the quadrotor and reactor (known noise), isolation, the
false-alarm rate on fault-free runs, and the random-time failure and dropout faults."""

import math

import pytest
import torch

from bundlewarp.bundle import channel_tube, lipschitz_estimate, log_norm_estimate, model_jacobian, uncertainty_tube
from bundlewarp.loop import ClosedLoop
from bundlewarp.monitor import FaultMonitor, MonitorSettings
from bundlewarp.scenes.process_common import ClippedGaussianSensors
from bundlewarp.sensors import Delay, Dropout, Failure, Gaussian, MeasurementProcess, SensorArray, SensorBlock, parse_fault
from point_scene import PointScene

RHO = torch.full((6,), 0.05)  # the point scene's model error bound: its Euler step against RK4 of ż


# -- the tube --------------------------------------------------------------------------------------
def test_channel_tube_closed_forms():
    e0 = torch.tensor([[0.01, 0.02, 0.0, 0.03]])
    rho = torch.tensor([0.0, 0.1, 0.2, 0.0])
    t = torch.tensor([0.0, 0.5, 2.0])
    # L = 0: each channel grows by its own model error, e0_i + ρ_i t
    c = channel_tube(t, e0.expand(3, 4), 0.0, rho)
    torch.testing.assert_close(c, e0 + rho * t[:, None])
    # a channel holding all of e0 and ρ is the norm bound: uncertainty_tube with gain 0
    L = 1.7
    one = channel_tube(t, torch.tensor([[2.0, 0.0, 0.0]]).expand(3, 3), L, torch.tensor([0.6, 0.0, 0.0]))
    eps, _ = uncertainty_tube(t, 2.0, L, 0.0, 0.0, model_error=0.6)
    torch.testing.assert_close(one[:, 0], eps.float())
    assert (one[:, 1:] <= one[:, :1]).all()
    # against the comparison system ε' = L ε + ‖ρ‖, c_i' = L ε + ρ_i, integrated finely
    h, T = 1e-4, 1.0
    ev, ci = float(e0.norm()), e0[0].double().clone()
    for _ in range(int(T / h)):
        ci = ci + h * (L * ev + rho.double())
        ev = ev + h * (L * ev + float(rho.norm()))
    torch.testing.assert_close(channel_tube(torch.tensor([T]), e0, L, rho)[0], ci.float(), rtol=1e-3, atol=1e-6)


def test_channel_tube_contains_a_double_integrators_dead_reckoning_error():
    """ż = [v, a] with an unknown |a| ≤ ρ_v dead-reckoned by ẑ' = [v̂, 0] (L = 1): the position error
    is e_q0 + e_v0 t + a t²/2, which the position channel's tube (the integral of the tube) covers."""
    g = torch.Generator().manual_seed(0)
    n, rho_v = 4096, 0.4
    e0 = torch.tensor([0.01, 0.05])
    ez = (torch.rand(n, 2, generator=g) * 2 - 1) * e0
    a = (torch.rand(n, generator=g) * 2 - 1) * rho_v
    for t in (0.1, 1.0, 3.0):
        eq = ez[:, 0] + ez[:, 1] * t + 0.5 * a * t * t
        ev = ez[:, 1] + a * t
        c = channel_tube(torch.tensor([t]), e0[None], 1.0, torch.tensor([0.0, rho_v]))[0]
        assert eq.abs().max() <= c[0] and ev.abs().max() <= c[1]
        # first order in t the position tube is e_q0 + ‖e0‖ t (the velocity error inside the tube)
        if t == 0.1:
            assert c[0] < e0[0] + e0.norm() * t * 1.2 + rho_v * t * t


def test_lipschitz_estimate_with_inputs_is_the_state_jacobians_norm():
    """``x ↦ tanh(x) A^T + u B^T``: the largest ‖diag(1 − tanh²) A‖₂ over the sample, u not counted;
    the monitor's estimate on a NeuralODE runs (its input checks rule out vmap)."""
    from bundlewarp.dynamics import NeuralODE

    g = torch.Generator().manual_seed(0)
    A, B = torch.randn(4, 4, generator=g), 100.0 * torch.randn(4, 2, generator=g)
    x, u = torch.randn(64, 4, generator=g), torch.randn(64, 2, generator=g)
    ref = max(torch.linalg.matrix_norm(A * (1 - torch.tanh(xi) ** 2)[None, :], ord=2) for xi in x)
    fn = lambda z, v: torch.tanh(z) @ A.T + v @ B.T
    torch.testing.assert_close(lipschitz_estimate(fn, x, u), ref)
    model = NeuralODE(4, 2, hidden=(8,))
    assert lipschitz_estimate(model, x, u) > 0


def test_contracting_model_tube_saturates_at_the_closed_form():
    """ẑ' = −k ẑ against z' = −k z + δ, |δ_i| ≤ ρ_i: μ₂ = −k, so ε(t) = ‖e0‖e^{−kt} + ‖ρ‖(1 − e^{−kt})/k,
    which is reached by the worst δ along e; a skew (rotation) part adds nothing to μ."""
    k = 0.5
    A = torch.tensor([[-k, 2.0], [-2.0, -k]])
    assert abs(log_norm_estimate(model_jacobian(lambda z, u: z @ A.T, torch.randn(8, 2), torch.zeros(8, 1))) + k) < 1e-5
    e0, rho = torch.tensor([[0.3, 0.4]]), torch.tensor([0.06, 0.08])
    for t in (0.5, 4.0, 40.0):
        c = channel_tube(torch.tensor([t]), e0, torch.linalg.matrix_norm(A, ord=2), rho, growth=-k)[0]
        eps = 0.5 * math.exp(-k * t) + 0.1 * (1 - math.exp(-k * t)) / k
        torch.testing.assert_close(c.max(), torch.tensor(eps), rtol=1e-5, atol=1e-7)
    assert c.max() < 0.21  # saturates near ‖ρ‖/k = 0.2 instead of growing as e^{‖A‖ t}
    # the true error with the worst constant δ = ρ along e0's direction stays inside
    e, h = e0[0].double(), 1e-3
    for _ in range(int(4.0 / h)):
        e = e + h * (A.double() @ e + rho.double() * torch.sign(e))
    assert (e.abs().float() <= channel_tube(torch.tensor([4.0]), e0, 2.1, rho, growth=-k)[0] + 1e-6).all()


def test_channel_tube_rejects_bad_input():
    with pytest.raises(ValueError, match="lipschitz_f"):
        channel_tube(torch.zeros(1), torch.zeros(1, 2), -1.0, torch.zeros(2))
    with pytest.raises(ValueError, match="model_error"):
        channel_tube(torch.zeros(1), torch.zeros(1, 2), 1.0, torch.zeros(3))


# -- the repeat bound ------------------------------------------------------------------------------
def _repeat_rate(sensors, x, n_pairs=20000, seed=0):
    g = torch.Generator().manual_seed(seed)
    y1 = sensors.h(x) + sensors.nominal_noise(x, g)
    y2 = sensors.h(x) + sensors.nominal_noise(x, g)
    same = sensors.block_min((y1 == y2).float()) > 0.5
    return same.float().mean(0), sensors.repeat_probability(y1).amax(0)


def test_repeat_probability_bounds_sampled_clipped_gaussian_repeats():
    """A channel with σ a few float32 cells wide repeats often: the bound covers the sampled rate and
    is within a small factor of it (not vacuous); an exact channel gets 1."""
    n = 20000
    s = ClippedGaussianSensors(["a", "exact"], [2e-7, 0.0], read=lambda x: x, device="cpu")
    x = torch.ones(n, 2)
    rate, bound = _repeat_rate(s, x)
    assert rate[0] > 0.05 and rate[0] <= bound[0] <= 4 * rate[0]
    assert bound[1] == 1.0


class _Ball(SensorArray):
    """Uniform noise in a 3-ball of radius 5e-7 around the value 1 (a few float32 cells)."""

    def __init__(self):
        super().__init__([SensorBlock("b", 3)])

    def h(self, x):
        return x

    def block_radius(self, x):
        return torch.full((x.shape[0], 1), 5e-7)

    def block_radius_bound(self, y):
        return torch.full((y.shape[0], 1), 5e-7)


def test_repeat_probability_bounds_sampled_ball_repeats():
    rate, bound = _repeat_rate(_Ball(), torch.ones(20000, 3))
    assert 0 < rate[0] <= bound[0]


# -- detectors on the point scene (true model) ----------------------------------------------------
def run_point(faults, n=32, steps=300, settings=MonitorSettings(), seed=0, scene=None, check=None):
    scene = PointScene(n) if scene is None else scene
    episode = scene.reset(seed)
    monitor = FaultMonitor(scene, scene.true_model, RHO, settings=settings)
    loop = ClosedLoop(scene, scene.true_model, torch.full((6,), 1e-3), seed=seed, steps=steps, faults=faults,
                      monitor=monitor)
    obs = loop.reset(episode)
    for _ in range(steps):
        obs = loop.step(scene.nominal_controller(obs.z_hat, episode))
        if check is not None:
            check(loop, obs, episode)
    return monitor.record(), loop, obs


def _stuck_window(monitor_settings, q, steps):
    """Repeats needed at repeat probability q: the smallest W with steps · q^W ≤ α."""
    return math.ceil(math.log(monitor_settings.false_alarm / steps) / math.log(q))


def test_stuck_sensor_is_caught_within_its_window_and_the_tube_holds_the_truth():
    steps, t_fail = 300, 100  # failure at 1.0 s = step 100: step 100 repeats step 99
    contained = []

    def check(loop, obs, episode):
        z = loop.scene.learn_state(loop.x)
        contained.append(bool(((obs.z_meas - z).abs() <= obs.z_radius + 1e-5).all()))

    rec, loop, obs = run_point([parse_fault("failure:1.0")], steps=steps, check=check)
    first = rec["first_detection"]
    assert (first >= t_fail).all() and (rec["cause"] == 1).all()
    # the window at the least informative block, from the bound at the final (held) readings
    q = loop.scene.sensors.repeat_probability(obs.y).amax(0)
    window = max(_stuck_window(MonitorSettings(), float(q.max()), steps), 1)
    assert (first <= t_fail + window - 1).all()
    assert all(contained)  # the dead-reckoned radius held the true state at every step
    assert obs.degraded.all() and not obs.trusted.any() and (obs.tube > 0).all()
    assert (rec["degraded_steps"] == steps + 1 - first.min(1).values).all()  # readings 0..steps


@pytest.mark.parametrize("mode", ["zero", "max"])
def test_jumps_are_left_out_at_once_and_flagged_within_two_samples(mode):
    contained = []

    def check(loop, obs, episode):
        z = loop.scene.learn_state(loop.x)
        ok = ((obs.z_meas - z).abs() <= obs.z_radius + 1e-5).all()
        env_ok = ((obs.env - episode.obstacles[:, :3]).norm(dim=1) <= obs.env_radius[:, 0] + 1e-5).all()
        contained.append(bool(ok and env_ok))

    rec, _, _ = run_point([parse_fault(f"failure:1.0:{mode}")], check=check)
    assert ((rec["first_detection"] >= 100) & (rec["first_detection"] <= 101)).all()
    assert all(contained)  # the one inconsistent reading never entered the state or the fused obstacle


def test_delay_is_flagged_by_its_timestamp():
    rec, loop, obs = run_point([Delay(0.05)], steps=50)
    # 5 samples late: the first frame is repeated (stamp 0), flagged once older than one sample
    assert (rec["first_detection"] == 2).all() and (rec["cause"] == 4).all()
    torch.testing.assert_close(loop.process.stamp, torch.full_like(loop.process.stamp, 50 * 0.01 - 0.05))


def test_no_false_alarm_on_fault_free_runs():
    """α = 1e-2 per block per trial on 3 × 256 block-trials: the stuck bound allows about 8; the
    innovation test is a hard bound with the true model: none at all."""
    rec, _, obs = run_point([], n=256, steps=300, settings=MonitorSettings(false_alarm=1e-2))
    flagged = (rec["first_detection"] >= 0).sum().item()
    assert flagged <= 0.01 * 3 * 256 + 3 * math.sqrt(0.01 * 3 * 256)
    assert (rec["cause"] == 3).sum() == 0
    assert obs.trusted.all() and not obs.degraded.any() and (obs.tube == 0).all()


def _out_of_range(scene):
    """Declare a ±10 m / ±10 m/s range on the point scene's localisation blocks."""
    lo = torch.tensor([-10.0] * 6 + [-math.inf] * 3)
    scene.sensors.valid_range = lambda device=None: (lo.to(device), -lo.to(device))
    return scene


def test_isolated_block_values_do_not_reach_the_estimates():
    """Two runs whose failed localisation block reads different out-of-range values: both flag it at
    the failure step (range), and from then on every observation is identical."""
    def observations(value):
        seen = []
        fault = Failure(which=list(range(3)), when=0.5, mode="max", value=value)
        run_point([fault], n=8, steps=120, scene=_out_of_range(PointScene(8)),
                  check=lambda loop, obs, ep: seen.append((obs.z_hat, obs.z_meas, obs.z_radius, obs.env,
                                                           obs.env_radius, obs.trusted)))
        return seen

    a, b = observations(50.0), observations(-80.0)
    for oa, ob in zip(a, b):
        for ta, tb in zip(oa, ob):
            assert torch.equal(ta, tb)
    assert not a[-1][5][:, 0].any() and a[-1][5][:, 1:].all()  # loc_p isolated, the rest trusted


def test_recovered_sensor_reenters_after_the_consistency_window():
    """A stuck spell (Failure then a healthy sensor again) re-enters reentry_window samples after the
    readings move again."""
    class Spell(Failure):
        def apply(self, y, t):
            return y if t >= 1.5 else super().apply(y, t)

    settings = MonitorSettings(reentry_window=10)
    rec, loop, obs = run_point([Spell(which=list(range(3)), when=1.0, mode="stuck")], n=8, settings=settings)
    assert (rec["first_detection"][:, 0] >= 100).all() and obs.trusted.all()
    spell = rec["isolated_steps"][:, 0]
    assert ((spell >= 150 - 101 + 10) & (spell <= 150 - 100 + 10 + 2)).all()


# -- random-time failure and dropout ---------------------------------------------------------------
def test_failure_random_times_are_uniform_per_world_and_seeded():
    s = ClippedGaussianSensors(["a", "exact"], [0.1, 0.0], read=lambda x: x, device="cpu")
    n, dt, steps = 4000, 0.5, 40

    def first_stuck(seed):
        p = MeasurementProcess(s, n, dt, seed=seed, faults=[parse_fault("failure:random")], duration=steps * dt)
        ys = torch.stack([p.measure(torch.full((n, 2), float(k)))[0] for k in range(steps)])  # moving truth
        failed = ys[1:, :, 0] == ys[:-1, :, 0]
        return torch.where(failed.any(0), failed.float().argmax(0) + 1, steps), p.faults[0].when_w

    k, when = first_stuck(7)
    assert (when >= 0).all() and (when < steps * dt).all()
    assert abs(when.mean().item() - steps * dt / 2) < 3 * steps * dt / math.sqrt(12 * n)
    assert abs((when < steps * dt / 4).float().mean().item() - 0.25) < 0.03
    # the first stuck sample is the first step at or after the drawn time
    expect = torch.ceil(when / dt - 1e-6).long().clamp(min=1)
    assert torch.equal(k[expect < steps], expect[expect < steps])
    assert torch.equal(first_stuck(7)[1], when) and not torch.equal(first_stuck(8)[1], when)


def test_dropout_holds_a_share_p_of_samples_with_their_old_stamps():
    s = ClippedGaussianSensors(["a", "b", "exact"], [0.1, 0.2, 0.0], read=lambda x: x, device="cpu")
    n, steps, p = 2000, 30, 0.3
    proc = MeasurementProcess(s, n, 0.1, seed=1, faults=[parse_fault("dropout:0.3")])
    ys, stamps = [], []
    for k in range(steps):
        ys.append(proc.measure(torch.full((n, 3), float(k)))[0])
        stamps.append(proc.stamp)
    ys, stamps = torch.stack(ys), torch.stack(stamps)
    held = ys[1:] == ys[:-1]                                             # [T-1, N, 3]
    rate = held[..., :2].float().mean().item()
    assert abs(rate - p) < 4 * math.sqrt(p * (1 - p) / held[..., :2].numel())
    assert not held[..., 2].any()                                        # the exact channel is never dropped
    # a held sample keeps the stamp of the sample it repeats; a fresh one is stamped now
    t = torch.arange(steps, dtype=torch.float32)[:, None] * 0.1
    fresh = ~held[..., :2]
    assert torch.allclose(stamps[1:, :, :2][fresh], t[1:, :, None].expand(-1, n, 2)[fresh])
    assert torch.equal(stamps[1:, :, :2][held[..., :2]], stamps[:-1, :, :2][held[..., :2]])
    assert isinstance(parse_fault("dropout:0.1"), Dropout)
    for bad in ("dropout:1.5", "failure:random:melt", "failure:1:melt"):
        with pytest.raises(ValueError):
            parse_fault(bad)


def test_monitor_settings_reject_bad_values():
    for kw in ({"false_alarm": 0.0}, {"false_alarm": 1.0}, {"innovation_count": 0}, {"reentry_window": 1.5}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            MonitorSettings(**kw)
    scene = PointScene(2)
    with pytest.raises(ValueError, match="model_error"):
        FaultMonitor(scene, scene.true_model, torch.zeros(5))
    with pytest.raises(ValueError, match="innovation_error"):
        FaultMonitor(scene, scene.true_model, RHO, innovation_error=torch.full((6,), math.nan))


def test_innovation_allowance_is_the_pointwise_bound():
    """A model off by 2 m/s² in its acceleration, sample by sample, against a bound of 0.05: the
    innovation test calls healthy sensors inconsistent; given the pointwise bound it does not
    (the runner passes a high quantile of the per-sample residual there)."""
    scene = PointScene(16)
    episode = scene.reset(0)
    off = torch.tensor([0.0] * 3 + [2.0] * 3)

    def biased(z, u):
        return scene.true_model(z, u) + off

    def causes(**kw):
        monitor = FaultMonitor(scene, biased, RHO, **kw)
        loop = ClosedLoop(scene, biased, torch.full((6,), 1e-3), seed=0, steps=100, monitor=monitor)
        obs = loop.reset(episode)
        for _ in range(100):
            obs = loop.step(scene.nominal_controller(obs.z_hat, episode))
        return monitor.record()["cause"]

    assert (causes() == 3).any()
    assert not (causes(innovation_error=RHO + off) == 3).any()


# -- on scenes with known noise -------------------------------------------------------------------
@pytest.fixture(scope="module")
def quadrotor():
    from bundlewarp.scenes import make

    return make("quadrotor", 8, "cpu", seed=0)


def run_scene(scene, model, rho, faults, steps, lipschitz):
    episode = scene.reset(1)
    monitor = FaultMonitor(scene, model, rho, lipschitz=lipschitz)
    loop = ClosedLoop(scene, model, torch.full((scene.spec.learn_dim,), 1e-3), seed=2, steps=steps, faults=faults,
                      monitor=monitor)
    obs = loop.reset(episode)
    for _ in range(steps):
        obs = loop.step(scene.nominal_controller(obs.z_hat, episode))
    return monitor.record(), loop


def quad_run(scene, faults, steps=150):
    """The firmware's double integrator ż = [v, a_cmd] as the model (L = 1); its error bound: ṗ = v
    exactly, |v̇ − a_cmd| ≤ 15 m/s² (the gust's 0.2 N on 27 g is 7.4, plus attitude lag and drag)."""
    rho = torch.tensor([0.0] * 3 + [15.0] * 3)
    return run_scene(scene, scene.nominal_model, rho, faults, steps, lipschitz=1.0)


def test_quadrotor_detectors(quadrotor):
    """Fault-free: nothing flagged. Stuck from step 50: every sensed block within its window (the
    repeat bound at its held reading); zero: the depth cameras read below their 2 cm minimum range
    at the failure step; a 20-ms delay: stale at the second sample."""
    steps = 150
    rec, _ = quad_run(quadrotor, [], steps)
    assert (rec["first_detection"] < 0).all()
    rec, loop = quad_run(quadrotor, [parse_fault("failure:0.1")], steps)
    sensed = loop.process.faults[0].mask[0].reshape(1, -1)
    sensed_blocks = loop.scene.sensors.block_any(sensed)[0]
    first = rec["first_detection"][:, sensed_blocks]
    q = loop.scene.sensors.repeat_probability(loop.process.faults[0].held)[:, sensed_blocks]
    window = torch.ceil(math.log(MonitorSettings().false_alarm / steps) / torch.log(q)).long()
    assert (first >= 50).all() and (first <= 50 + window - 1).all() and (rec["cause"][:, sensed_blocks] == 1).all()
    assert (rec["first_detection"][:, ~sensed_blocks] < 0).all()          # the exact attitude keeps working
    rec, loop = quad_run(quadrotor, [parse_fault("failure:0.1:zero")], steps)
    depth = torch.tensor([b.name.startswith("depth") for b in loop.scene.sensors.blocks])
    assert (rec["first_detection"][:, depth] == 50).all() and (rec["cause"][:, depth] == 2).all()
    rec, _ = quad_run(quadrotor, [parse_fault("delay:0.02")], 20)
    assert (rec["first_detection"][:, sensed_blocks] == 2).all() and (rec["cause"][:, sensed_blocks] == 4).all()


def test_reactor_detectors():
    """The reactor's sensors (clipped Gaussian, σ 0.3 °C and 0.02 mol/L, 30-s samples) with the most
    modest model, ż = 0, whose error is the envelope's rate bound (|Ṫ| ≤ a + b C_A,max, |Ċ| ≤ R_C;
    a lagged sensor moves no faster than what it reads) and L = 0. Fault-free: nothing flagged in
    8 trials of 120 samples. Stuck at sample 40: flagged within the window of its repeat bound;
    saturated (+10 nominal scales, held): within the same window (this model's tube grows by
    ρ·30 s ≈ 19 °C a sample, so the innovation test alone is weak here; the stuck run is not)."""
    from bundlewarp.scenes import make
    from bundlewarp.scenes.reactor import CA0_RANGE, RATE_BOUND

    scene = make("reactor", 8, "cpu", seed=0)
    a, b, r_c = RATE_BOUND
    rho = torch.tensor([a + b * CA0_RANGE[1], r_c, r_c])
    still = lambda z, u: torch.zeros_like(z)
    steps = 120
    rec, _ = run_scene(scene, still, rho, [], steps, lipschitz=0.0)
    assert (rec["first_detection"] < 0).all()
    rec, loop = run_scene(scene, still, rho, [parse_fault("failure:1200")], steps, lipschitz=0.0)
    q = loop.scene.sensors.repeat_probability(loop.process.faults[0].held)
    window = torch.ceil(math.log(MonitorSettings().false_alarm / steps) / torch.log(q)).long()
    first = rec["first_detection"]
    assert (first >= 40).all() and (first <= 40 + window - 1).all() and (rec["cause"] == 1).all()
    rec, loop = run_scene(scene, still, rho, [parse_fault("failure:1200:max")], steps, lipschitz=0.0)
    q = loop.scene.sensors.repeat_probability(loop.process.measure(loop.x)[0])  # the saturated reading
    window = torch.ceil(math.log(MonitorSettings().false_alarm / steps) / torch.log(q)).long()
    first = rec["first_detection"]
    assert (first >= 40).all() and (first <= 40 + window).all()  # the jump itself repeats nothing


def test_grid_predictor_reads_an_isolated_pmu_as_unknown():
    """The grid's Smith predictor carries every PMU reading into every channel: one reading with
    radius +inf (isolated) leaves the predicted state finite and makes the channels it reaches
    +inf, never NaN; the other radii are unchanged when nothing is isolated."""
    from bundlewarp.scenes import make

    scene = make("grid", 2, "cpu", seed=0)
    episode = scene.reset(0)
    proc = MeasurementProcess(scene.sensors, 2, scene.spec.dt, seed=0)
    y, radius = proc.measure(episode.x0)
    z, r = scene.state_measurement(y, radius)
    iso = radius.clone()
    iso[:, 0] = math.inf                                       # PMU f0
    z2, r2 = scene.state_measurement(y, iso)
    assert torch.equal(z, z2) and torch.isfinite(r).all() and not torch.isnan(r2).any()
    assert torch.isinf(r2[:, 0]).all() and (torch.isinf(r2) | (r2 >= r)).all()
    torch.testing.assert_close(proc.stamp, torch.tensor([[-0.1] * 8 + [0.0] * 20] * 2))  # the built-in 100 ms


def test_timestamps_on_time_over_a_whole_grid_episode_are_never_late():
    """The grid's PMUs carry the built-in 100 ms for 600 samples (12 s): float32 stamps drift by
    ~1e-6 s from the grid, which a tolerance of 1e-6 of a sample read as late; a reading one and
    two samples late is still caught."""
    from bundlewarp.monitor import lateness
    from bundlewarp.scenes import make

    scene = make("grid", 4, "cpu", seed=0)
    episode = scene.reset(0)
    dt = scene.spec.dt
    proc = MeasurementProcess(scene.sensors, 4, dt, seed=0)
    latency = scene.sensors.nominal_latency()
    worst = 0.0
    for t in range(600):
        proc.measure(episode.x0)
        age = t * dt - proc.stamp
        late, stale = lateness(age, latency, dt)
        assert not late.any() and not stale.any(), t
        worst = max(worst, float((age - latency).abs().max()))
    assert worst > 1e-6 * dt  # the rounding the old tolerance tripped on is really there
    late, stale = lateness(latency + dt, latency, dt)
    assert late.all() and not stale.any()
    assert lateness(latency + 2 * dt, latency, dt)[1].all()


# -- the widened level: a live sensor that is noisier or later than stated -------------------------
def test_widened_radius_covers_a_noisy_sensor_and_keeps_it_in_use():
    """Extra white noise of 5 nominal scales (σ = 5 δ = 1 cm) on the position fix from 0.5 s: the
    block is widened, not isolated, its reading stays in use, and the radius the loop hands out
    covers the true error in at least 1 − α of the world-samples (α = 1e-2 here, 64 worlds × 300
    samples; a binomial 3-sigma allowance) while staying within 2× the exact Gaussian bound."""
    from scipy.stats import norm

    n, steps, alpha = 64, 300, 1e-2
    misses, ratio, in_use = [], [], []
    exact = float(norm.ppf(1 - alpha / 12)) * 5.0 * 0.002           # per channel at α/d, two-sided

    def check(loop, obs, episode):
        err = (obs.z_meas - loop.scene.learn_state(loop.x)).abs()
        misses.append((err > obs.z_radius + 1e-6).any(1).float().sum().item())
        if loop.t > 150:
            in_use.append((obs.tube == 0).float().mean().item())     # no channel dead-reckoned
            ratio.append((obs.z_radius[:, :3] / exact).flatten())

    class LateNoise(Gaussian):  # from 0.5 s: the first reading (which nothing can check) is healthy
        def apply(self, y, t):
            return y if t < 0.5 else super().apply(y, t)

    rec, loop, obs = run_point([LateNoise(5.0, which=[0, 1, 2], relative=True)], n=n, steps=steps,
                               settings=MonitorSettings(false_alarm=alpha), check=check)
    total = n * steps
    assert sum(misses) <= alpha * total + 3 * math.sqrt(alpha * total)
    assert loop.monitor.widened[:, 0].all() and (rec["isolated_steps"][:, 0] <= 0.05 * steps).all()
    assert not obs.degraded.any()                                    # a widened block is in use
    # the rest: a step dead-reckoned from the last widened reading where the estimate rose
    assert sum(in_use) / len(in_use) > 0.7
    r = torch.cat(ratio)
    assert r.median() < 2.0 and r.min() > 1.0


def test_late_reading_is_carried_with_the_tube_over_its_lag():
    """A 50-ms delay (5 samples at dt 10 ms) on the point scene: after the first frames, the state
    reading is the late reading carried over 5 samples with the true model and the inputs, its
    radius exactly the tube over 50 ms from the nominal radii (reported in ``obs.tube``: it is
    dead reckoning over the lag); the truth is inside at every step and the carried reading is
    closer to it than the late one; nothing is isolated."""
    errs = []

    def check(loop, obs, episode):
        z = loop.scene.learn_state(loop.x)
        assert ((obs.z_meas - z).abs() <= obs.z_radius + 1e-5).all()
        if loop.t >= 10:
            late = loop.scene.state_measurement(obs.y, obs.radius)[0]
            errs.append(((obs.z_meas - z).norm(dim=1).mean().item(), (late - z).norm(dim=1).mean().item()))

    rec, loop, obs = run_point([Delay(0.05)], n=16, steps=60, check=check)
    m = loop.monitor
    e0 = torch.tensor([[0.002] * 3 + [0.01] * 3]).expand(16, 6)
    tube = channel_tube(torch.full((16,), 0.05), e0, m.lipschitz, RHO, m.growth)
    torch.testing.assert_close(obs.z_radius, tube)
    assert not m.isolated.any() and not obs.degraded.any()                # in use ...
    torch.testing.assert_close(obs.tube, tube.amax(1))                  # ... reported as a tube
    assert all(carried < 0.5 * raw for carried, raw in errs)
    assert (rec["cause"] == 4).all()                                  # still reported: stale


def test_a_delay_past_max_lag_isolates():
    rec, loop, obs = run_point([Delay(0.05)], n=4, steps=30, settings=MonitorSettings(max_lag=3))
    assert loop.monitor.isolated[:, :2].all() and (obs.tube > 0).all()


def test_range_rule_flags_a_ball_that_misses_the_range_not_a_reading_beyond_it():
    """Range ±10 m on the localisation (radius 2 mm): a reading 1 mm beyond the edge still has
    true values in range within its ball (not a range fault); 3 mm beyond, none (flagged at once)."""
    def cause(value):
        fault = Failure(which=[0], when=0.5, mode="max", value=value)
        rec, _, _ = run_point([fault], n=4, steps=60, scene=_out_of_range(PointScene(4)))
        return rec["cause"][:, 0], rec["first_detection"][:, 0]

    c, first = cause(10.003)
    assert (c == 2).all() and (first == 50).all()
    c, first = cause(10.001)
    assert (c != 2).all() and (first >= 50).all()
