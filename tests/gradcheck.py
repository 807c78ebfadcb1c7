"""Central finite differences against autograd for a scalar loss of a rollout, shared by the
process-scene tests (not a test module)."""


def assert_gradients_match_central_differences(loss, x0, u, cases, atol, rtol=2e-2):
    """``loss(x [N, n], u [N, m]) -> scalar``. Backpropagates once at ``(x0, u)``, checks both
    gradients are nonzero, then for each ``(name, idx, eps)`` in ``cases`` (name "x" or "u", idx an
    index into that tensor, eps the step) that the central difference matches the gradient within
    ``rtol·|fd| + atol``."""
    xg, ug = x0.clone().requires_grad_(True), u.clone().requires_grad_(True)
    loss(xg, ug).backward()
    assert ug.grad.abs().sum() > 0 and xg.grad.abs().sum() > 0
    for name, idx, eps in cases:
        base, grad = (u, ug.grad) if name == "u" else (x0, xg.grad)
        plus, minus = base.clone(), base.clone()
        plus[idx] += eps
        minus[idx] -= eps
        fd = ((loss(x0, plus) - loss(x0, minus)) if name == "u" else (loss(plus, u) - loss(minus, u))) / (2 * eps)
        assert abs(fd.item() - grad[idx].item()) <= rtol * abs(fd.item()) + atol, (name, idx, fd.item(), grad[idx].item())
