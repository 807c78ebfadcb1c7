import sys

import numpy as np
import pytest
import torch

import bundlewarp.training.dynamics as trainer
from bundlewarp.dynamics import LinearPrior, NeuralODE
from bundlewarp.losses import bundle_weighted_loss
from bundlewarp.training.data import DynamicsDataset, finite_difference_dataset
from bundlewarp.training.dynamics import CHECKPOINT_NAME, TrainConfig, train_dynamics

# damped double integrator ẍ = −k x − c ẋ + b u, state [x, ẋ]
K, C, BU = 4.0, 0.5, 2.0
A = torch.tensor([[0.0, 1.0], [-K, -C]])
B = torch.tensor([[0.0], [BU]])


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _simulate(N, T, dt, seed):
    """Exact zero-order-hold trajectories ``[T+1, N, 2]`` under random held controls ``[T, N, 1]``."""
    g = _gen(seed)
    M = torch.zeros(3, 3)
    M[:2, :2], M[:2, 2:] = A, B
    E = torch.linalg.matrix_exp(M * dt)
    xs = [2 * torch.rand(N, 2, generator=g) - 1]
    us = 2 * torch.rand(T, N, 1, generator=g) - 1
    for t in range(T):
        xs.append(xs[-1] @ E[:2, :2].T + us[t] @ E[:2, 2:].T)
    return torch.stack(xs), us


def _measure(xs, radius, seed):
    """Each component measured with noise uniform in [−δ, δ]."""
    return xs + (2 * torch.rand(xs.shape, generator=_gen(seed)) - 1) * radius


def _oscillator_dataset(N=64, T=60, dt=0.05, delta=0.002, seed=0):
    xs, us = _simulate(N, T, dt, seed)
    radius = torch.full_like(xs, delta)
    return finite_difference_dataset(_measure(xs, radius, seed + 1), radius, us, dt)


# -- finite-difference datasets -----------------------------------------------------------------

def test_finite_differences_on_a_known_trajectory():
    dt, T, N = 0.01, 50, 2
    t = torch.arange(T + 1, dtype=torch.float64) * dt
    z = torch.stack([torch.sin(3 * t), t ** 2], -1)[:, None].expand(T + 1, N, 2).contiguous()
    u = torch.arange(T, dtype=torch.float64)[:, None, None].expand(T, N, 1).contiguous()
    rad = torch.zeros_like(z)
    ds = finite_difference_dataset(z, rad, u, dt, window=1, min_variance=1e-9)
    assert len(ds) == T * N
    tm = (t[:-1] + dt / 2).repeat_interleave(N)                  # midpoints, time-major rows
    assert torch.allclose(ds.zdot[:, 1], 2 * tm, atol=1e-10)      # exact for a quadratic
    assert torch.allclose(ds.zdot[:, 0], 3 * torch.cos(3 * tm), atol=3 * 27 * dt ** 2 / 24)
    assert torch.allclose(ds.z[:, 1], tm ** 2 + dt ** 2 / 4, atol=1e-12)
    assert torch.allclose(ds.u[:, 0], torch.arange(T, dtype=torch.float64).repeat_interleave(N))
    assert torch.all(ds.sigma == 1e-9)
    ds2 = finite_difference_dataset(z, rad, u, dt, window=2, min_variance=1e-9)
    assert len(ds2) == (T - 1) * N
    t2 = t[1:-1].repeat_interleave(N)
    assert torch.allclose(ds2.z[:, 1], t2 ** 2, atol=1e-12)       # even window: the middle sample
    assert torch.allclose(ds2.zdot[:, 1], 2 * t2, atol=1e-10)
    assert torch.allclose(ds2.u[:, 0], torch.arange(T - 1, dtype=torch.float64).repeat_interleave(N) + 0.5)


def test_variance_is_propagated_from_the_fiber():
    dt, w = 0.1, 3
    rad = torch.rand(11, 4, 2, generator=_gen(2), dtype=torch.float64) + 0.1
    ds = finite_difference_dataset(torch.zeros_like(rad), rad, torch.zeros(10, 4, 1, dtype=torch.float64), dt, w)
    expect = (rad[:-w] ** 2 / 3 + rad[w:] ** 2 / 3) / (w * dt) ** 2
    assert torch.allclose(ds.sigma, expect.reshape(-1, 2))


def test_variance_matches_monte_carlo_for_interval_noise():
    # a constant state seen with noise uniform in [−δ, δ]: Var(ż) = 2 (δ²/3) / dt²
    dt, delta = 0.05, 0.01
    rad = torch.full((201, 500, 1), delta, dtype=torch.float64)
    z = _measure(torch.zeros_like(rad), rad, 3)
    ds = finite_difference_dataset(z, rad, torch.zeros(200, 500, 1, dtype=torch.float64), dt)
    ratio = ds.zdot.var() / ds.sigma.mean()
    assert abs(float(ratio) - 1.0) < 0.03


def test_samples_with_nan_are_dropped():
    xs, us = _simulate(5, 10, 0.1, 0)
    rad = torch.full_like(xs, 0.01)
    xs[4, 2, 0] = float("nan")       # used by the windows starting at t = 3 and t = 4 (world 2)
    rad[7, 1, 1] = float("nan")      # windows t = 6 and 7 (world 1)
    us[0, 0, 0] = float("inf")       # window t = 0 (world 0)
    ds = finite_difference_dataset(xs, rad, us, 0.1)
    assert len(ds) == 10 * 5 - 5
    assert all(bool(torch.isfinite(a).all()) for a in (ds.z, ds.u, ds.zdot, ds.sigma))


def test_dataset_split_concat_and_validation():
    ds = _oscillator_dataset(N=4, T=25)
    tr, va = ds.split(0.2, seed=3)
    tr2, va2 = ds.split(0.2, seed=3)
    assert len(va) == 20 and len(tr) == 80 and torch.equal(va.z, va2.z)
    both = DynamicsDataset.concat([tr, va])
    assert len(both) == len(ds) and torch.allclose(both.z.sum(0), ds.z.sum(0))
    with pytest.raises(ValueError, match="sigma"):
        DynamicsDataset(ds.z, ds.u, ds.zdot, torch.zeros_like(ds.sigma))
    with pytest.raises(ValueError, match="zdot"):
        DynamicsDataset(ds.z, ds.u, ds.zdot[:, :1], ds.sigma)
    with pytest.raises(ValueError, match="u"):
        DynamicsDataset(ds.z, ds.u[:5], ds.zdot, ds.sigma)
    with pytest.raises(ValueError, match="val_fraction"):
        ds.split(1.0, 0)
    z = torch.zeros(6, 2, 2)
    with pytest.raises(ValueError, match="window"):
        finite_difference_dataset(z, z, torch.zeros(5, 2, 1), 0.1, window=6)
    with pytest.raises(ValueError, match="z_radius"):
        finite_difference_dataset(z, z[:, :1], torch.zeros(5, 2, 1), 0.1)
    with pytest.raises(ValueError, match="u: expected shape"):
        finite_difference_dataset(z, z, torch.zeros(6, 2, 1), 0.1)
    with pytest.raises(ValueError, match="dt"):
        finite_difference_dataset(z, z, torch.zeros(5, 2, 1), -0.1)


# -- trainer ------------------------------------------------------------------------------------

def test_trainer_learns_a_damped_double_integrator():
    ds = _oscillator_dataset()
    torch.manual_seed(0)
    model = NeuralODE(2, 1)                               # the paper's 128-64-32 MLP, no prior
    res = train_dynamics(model, ds, TrainConfig(max_epochs=60), seed=0, progress=False)
    assert res.epochs == len(res.history) == 60 and not res.stopped_early
    g = _gen(99)
    x = 1.6 * torch.rand(2000, 2, generator=g) - 0.8      # inside the visited region
    u = 1.6 * torch.rand(2000, 1, generator=g) - 0.8
    true = x @ A.T + u @ B.T
    with torch.no_grad():
        pred = model(x, u)
    rel = (pred - true).pow(2).mean(0).sqrt() / true.pow(2).mean(0).sqrt()
    assert float(rel.max()) < 0.08
    # the restored weights are the best ones
    tr, va = ds.split(0.2, 0)
    with torch.no_grad():
        val = bundle_weighted_loss(model(va.z, va.u), va.zdot, va.sigma)
    assert float(val) == pytest.approx(res.best_val, rel=1e-5)
    assert res.best_val == min(h["val"] for h in res.history)


def _heteroscedastic_dataset():
    """Half the worlds sensed well (δ = 1 mm), half poorly (δ = 0.3): noisy states and
    targets in the poor half bias the unweighted fit (errors in variables)."""
    N, T, dt = 64, 40, 0.1
    xs, us = _simulate(N, T, dt, seed=5)
    rad = torch.full((1, N, 1), 0.001).repeat(T + 1, 1, 2)
    rad[:, N // 2:] = 0.3
    return finite_difference_dataset(_measure(xs, rad, 6), rad, us, dt)


def _closed_form(ds, weighted):
    tr, _ = ds.split(0.2, 0)
    X = torch.cat([tr.z, tr.u], 1).double().numpy()
    Y = tr.zdot.double().numpy()
    W = (1.0 / tr.sigma.double().numpy()) if weighted else np.ones_like(Y)
    rows = [np.linalg.lstsq(X * np.sqrt(W[:, j:j + 1]), Y[:, j] * np.sqrt(W[:, j]), rcond=None)[0]
            for j in range(Y.shape[1])]
    return np.stack(rows)


def test_weighted_loss_recovers_the_model_where_mse_is_biased():
    ds = _heteroscedastic_dataset()
    true = torch.cat([A, B], 1).numpy()
    wls, ols = _closed_form(ds, True), _closed_form(ds, False)
    assert np.abs(wls - true).max() < 0.03 and np.abs(ols - true).max() > 0.15
    fitted = {}
    for loss in ("bundle", "mse"):
        model = LinearPrior(2, 1)
        train_dynamics(model, ds, TrainConfig(lr=0.05, max_epochs=60, loss=loss), progress=False)
        fitted[loss] = torch.cat([model.A, model.B], 1).detach().numpy()
    assert np.abs(fitted["bundle"] - wls).max() < 0.01     # the trainer reaches the WLS optimum
    assert np.abs(fitted["bundle"] - true).max() < 0.03
    assert np.abs(fitted["mse"] - true).max() > 5 * np.abs(fitted["bundle"] - true).max()


def test_early_stopping_restores_the_best_epoch():
    ds = _heteroscedastic_dataset()
    model = LinearPrior(2, 1)
    res = train_dynamics(model, ds, TrainConfig(lr=0.05, max_epochs=200, patience=3, loss="mse"), progress=False)
    vals = [h["val"] for h in res.history]
    best_epoch = int(np.argmin(vals)) + 1
    assert res.stopped_early and res.epochs == best_epoch + 3 < 200
    _, va = ds.split(0.2, 0)
    with torch.no_grad():
        val = float((model(va.z, va.u) - va.zdot).pow(2).sum(1).mean())
    assert val == pytest.approx(res.best_val, rel=1e-6)


def _small_model():
    torch.manual_seed(0)
    return NeuralODE(2, 1, hidden=(16, 16))


class _Killed(Exception):
    pass


def test_interrupted_run_resumes_to_the_same_result(tmp_path, monkeypatch, capsys):
    ds = _oscillator_dataset(N=16, T=40)
    cfg = TrainConfig(lr=2e-3, max_epochs=8, batch_size=64)
    ref_model = _small_model()
    ref = train_dynamics(ref_model, ds, cfg, checkpoint_dir=tmp_path / "ref", seed=7, progress=False)

    save = trainer.write_torch_atomic
    calls = {"n": 0}

    def dying_save(path, obj):
        save(path, obj)
        calls["n"] += 1
        if calls["n"] == 3:                               # killed right after epoch 3's checkpoint
            raise _Killed

    monkeypatch.setattr(trainer, "write_torch_atomic", dying_save)
    with pytest.raises(_Killed):
        train_dynamics(_small_model(), ds, cfg, checkpoint_dir=tmp_path / "run", seed=7, progress=False)
    monkeypatch.setattr(trainer, "write_torch_atomic", save)
    assert torch.load(tmp_path / "run" / CHECKPOINT_NAME, weights_only=True)["epoch"] == 3

    fresh = NeuralODE(2, 1, hidden=(16, 16))              # different initial weights: replaced on resume
    res = train_dynamics(fresh, ds, cfg, checkpoint_dir=tmp_path / "run", seed=7, progress=True)
    assert "resumed" in capsys.readouterr().err
    assert res.epochs == ref.epochs == 8 and res.history == ref.history and res.best_val == ref.best_val
    for (k, a), (_, b) in zip(ref_model.state_dict().items(), fresh.state_dict().items()):
        assert torch.equal(a, b), k
    assert res.path == tmp_path / "run" / CHECKPOINT_NAME and not list((tmp_path / "run").glob("*.tmp"))

    # a finished run returns at once with the same result
    again = train_dynamics(_small_model(), ds, cfg, checkpoint_dir=tmp_path / "run", seed=7, progress=False)
    assert again.history == ref.history
    # a checkpoint from another config or seed is refused
    with pytest.raises(ValueError, match="checkpoint_dir"):
        train_dynamics(_small_model(), ds, cfg, checkpoint_dir=tmp_path / "run", seed=8, progress=False)


def test_training_is_deterministic_with_a_bar_on_a_terminal_and_a_log_that_changes_nothing(capsys, monkeypatch,
                                                                                          tmp_path):
    ds = _oscillator_dataset(N=8, T=30)
    cfg = TrainConfig(max_epochs=4, batch_size=32)
    r1 = train_dynamics(_small_model(), ds, cfg, seed=1)
    assert capsys.readouterr().err == ""          # stderr is not a terminal here: no bar
    monkeypatch.setattr(type(sys.stderr), "isatty", lambda self: True, raising=False)
    r2 = train_dynamics(_small_model(), ds, cfg, seed=1, tensorboard=tmp_path / "tb")
    err = capsys.readouterr().err
    assert "train dynamics" in err and "4/4" in err and f"val={r2.history[-1]['val']:.3e}" in err
    r3 = train_dynamics(_small_model(), ds, cfg, seed=2, progress=False)
    assert capsys.readouterr().err == ""
    assert r1.history == r2.history and r1.history != r3.history
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "tb")).Reload()
    val = events.Scalars("dynamics/val_loss")
    assert [e.step for e in val] == [1, 2, 3, 4]
    assert [e.value for e in val] == pytest.approx([h["val"] for h in r2.history], rel=1e-6)
    assert len(events.Scalars("dynamics/train_loss")) == 4 and len(events.Scalars("dynamics/lr")) == 4


def test_bad_config_and_inputs_raise():
    for kwargs in ({"lr": 0.0}, {"batch_size": 0}, {"val_fraction": 0.0}, {"patience": 0},
                   {"max_epochs": 0}, {"loss": "l1"}, {"grad_clip": 0.0}, {"betas": (0.9, 1.0)}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            TrainConfig(**kwargs)
    ds = _oscillator_dataset(N=4, T=10)
    with pytest.raises(ValueError, match="state_dim"):
        train_dynamics(NeuralODE(3, 1, hidden=(8,)), ds, progress=False)
    with pytest.raises(ValueError, match="dataset"):
        train_dynamics(NeuralODE(2, 1, hidden=(8,)), (ds.z, ds.u), progress=False)
    with pytest.raises(ValueError, match="trainable"):
        train_dynamics(LinearPrior(2, 1, learnable=False), ds, progress=False)
