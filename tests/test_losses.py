import pytest
import torch

from bundlewarp.losses import LOSSES, bundle_weighted_loss, mse_loss


def _spd(B, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    M = torch.randn(B, n, n, generator=g, dtype=torch.float64)
    return M @ M.transpose(1, 2) + 0.1 * torch.eye(n, dtype=torch.float64)


def test_diagonal_loss_hand_computed():
    pred = torch.tensor([[1.0, 2.0], [0.0, 3.0]])
    target = torch.tensor([[0.0, 0.0], [0.0, 1.0]])
    sigma = torch.tensor([[1.0, 4.0], [2.0, 8.0]])
    # sample 0: 1/1 + 4/4 = 2; sample 1: 0/2 + 4/8 = 0.5; mean 1.25
    assert bundle_weighted_loss(pred, target, sigma).item() == pytest.approx(1.25)


def test_full_loss_hand_computed():
    r = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    sigma = torch.tensor([[[2.0, 1.0], [1.0, 2.0]]], dtype=torch.float64)
    # Σ⁻¹ = [[2, -1], [-1, 2]] / 3  ->  rᵀ Σ⁻¹ r = 2/3
    assert bundle_weighted_loss(r, torch.zeros_like(r), sigma).item() == pytest.approx(2.0 / 3.0)


def test_full_matches_diagonal_and_explicit_inverse():
    g = torch.Generator().manual_seed(1)
    pred = torch.randn(50, 4, generator=g, dtype=torch.float64)
    target = torch.randn(50, 4, generator=g, dtype=torch.float64)
    var = torch.rand(50, 4, generator=g, dtype=torch.float64) + 0.05
    assert torch.allclose(bundle_weighted_loss(pred, target, var),
                          bundle_weighted_loss(pred, target, torch.diag_embed(var)), rtol=1e-12)
    S = _spd(50, 4)
    r = pred - target
    ref = torch.einsum("bi,bij,bj->b", r, torch.linalg.inv(S), r).mean()
    assert torch.allclose(bundle_weighted_loss(pred, target, S), ref, rtol=1e-10)


def test_identity_covariance_gives_mse():
    g = torch.Generator().manual_seed(2)
    pred, target = torch.randn(20, 3, generator=g), torch.randn(20, 3, generator=g)
    ones = torch.ones(20, 3)
    assert torch.allclose(bundle_weighted_loss(pred, target, ones), mse_loss(pred, target))
    assert torch.allclose(mse_loss(pred, target), (pred - target).pow(2).sum(1).mean())
    assert torch.allclose(LOSSES["mse"](pred, target, 5 * ones), mse_loss(pred, target))
    assert LOSSES["bundle"] is bundle_weighted_loss


def test_gradient_is_twice_the_whitened_residual():
    S = _spd(8, 3, seed=3)
    g = torch.Generator().manual_seed(4)
    pred = torch.randn(8, 3, generator=g, dtype=torch.float64, requires_grad=True)
    target = torch.randn(8, 3, generator=g, dtype=torch.float64)
    bundle_weighted_loss(pred, target, S).backward()
    expected = 2.0 * torch.linalg.solve(S, (pred - target).detach().unsqueeze(-1)).squeeze(-1) / 8
    assert torch.allclose(pred.grad, expected, rtol=1e-10)


def test_bad_sigma_raises():
    pred, target = torch.zeros(3, 2), torch.ones(3, 2)
    with pytest.raises(ValueError, match="> 0"):
        bundle_weighted_loss(pred, target, torch.tensor([[1.0, 1.0], [1.0, 0.0], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="> 0"):
        bundle_weighted_loss(pred, target, -torch.ones(3, 2))
    with pytest.raises(ValueError, match="positive definite"):
        bad = torch.eye(2).repeat(3, 1, 1)
        bad[1] = torch.tensor([[1.0, 2.0], [2.0, 1.0]])
        bundle_weighted_loss(pred, target, bad)
    with pytest.raises(ValueError, match="symmetric"):
        bad = torch.eye(2).repeat(3, 1, 1)
        bad[0, 0, 1] = 0.5
        bundle_weighted_loss(pred, target, bad)
    with pytest.raises(ValueError, match="NaN"):
        bundle_weighted_loss(pred, target, torch.full((3, 2), float("nan")))
    with pytest.raises(ValueError, match="sigma: expected shape"):
        bundle_weighted_loss(pred, target, torch.ones(3, 3))
    with pytest.raises(ValueError, match="target"):
        bundle_weighted_loss(pred, torch.ones(3, 3), torch.ones(3, 2))
    with pytest.raises(ValueError, match="empty"):
        mse_loss(torch.zeros(0, 2), torch.zeros(0, 2))
