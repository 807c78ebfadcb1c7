"""The Warp tape <-> torch.autograd bridge against pure-torch references."""

import pytest
import torch
import warp as wp

from bundlewarp.sim import WarpOp, warp_call

wp.init()


@wp.kernel
def _affine_sin(x: wp.array[wp.vec3], c: wp.array[float], y: wp.array2d[float]):
    """y[i] = [x0 * c, sin(x1) + x2², x0 * x1 * c]"""
    i = wp.tid()
    v = x[i]
    y[i, 0] = v[0] * c[i]
    y[i, 1] = wp.sin(v[1]) + v[2] * v[2]
    y[i, 2] = v[0] * v[1] * c[i]


def _reference(x, c):
    return torch.stack([x[:, 0] * c, torch.sin(x[:, 1]) + x[:, 2] ** 2, x[:, 0] * x[:, 1] * c], dim=1)


@wp.kernel
def _damped_map(x: wp.array[wp.vec3], c: wp.array[float], tmp: wp.array[wp.vec3], out: wp.array[wp.vec3]):
    i = wp.tid()
    tmp[i] = x[i] + wp.vec3(wp.sin(x[i][1]), wp.cos(x[i][2]), x[i][0]) * (0.1 * c[i])


@wp.kernel
def _square_step(tmp: wp.array[wp.vec3], out: wp.array[wp.vec3]):
    i = wp.tid()
    out[i] = tmp[i] * 0.9 + wp.cw_mul(tmp[i], tmp[i]) * 0.05


def _two_kernel_fn(ins, outs, requires_grad):
    # an intermediate buffer allocated per call, as the bridge requires
    tmp = wp.empty(ins[0].shape[0], dtype=wp.vec3, device=ins[0].device, requires_grad=requires_grad)
    wp.launch(_damped_map, dim=ins[0].shape[0], inputs=[ins[0], ins[1], tmp], outputs=[outs[0]], device=ins[0].device)
    wp.launch(_square_step, dim=ins[0].shape[0], inputs=[tmp], outputs=[outs[0]], device=ins[0].device)


def _two_kernel_reference(x, c):
    t = x + torch.stack([torch.sin(x[:, 1]), torch.cos(x[:, 2]), x[:, 0]], 1) * (0.1 * c)[:, None]
    return t * 0.9 + t * t * 0.05


N = 5
AFFINE = WarpOp(lambda ins, outs, rg: wp.launch(_affine_sin, dim=N, inputs=ins, outputs=outs, device=ins[0].device),
                (wp.vec3, wp.float32), (((N, 3), wp.float32),))
CHAIN = WarpOp(_two_kernel_fn, (wp.vec3, wp.float32), (((N, 3), wp.vec3),))


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(N, 3, generator=g), torch.rand(N, generator=g) + 0.5


def test_forward_and_gradient_match_torch_reference():
    x, c = _inputs()
    xw, cw = x.clone().requires_grad_(), c.clone().requires_grad_()
    xt, ct = x.clone().requires_grad_(), c.clone().requires_grad_()
    yw = warp_call(AFFINE, xw, cw)[0]
    yt = _reference(xt, ct)
    torch.testing.assert_close(yw, yt, rtol=1e-6, atol=1e-6)
    w = torch.randn(N, 3, generator=torch.Generator().manual_seed(1))
    (yw * w).sum().backward()
    (yt * w).sum().backward()
    torch.testing.assert_close(xw.grad, xt.grad, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(cw.grad, ct.grad, rtol=1e-5, atol=1e-6)
    assert xw.grad.abs().sum() > 0


def test_many_step_rollout_gradient_matches_torch():
    """Each call keeps its own tape and buffers, so 30 chained calls backpropagate exactly."""
    x, c = _inputs(2)
    x = 0.3 * x
    xw, cw = x.clone().requires_grad_(), c.clone().requires_grad_()
    xt, ct = x.clone().requires_grad_(), c.clone().requires_grad_()
    sw, st = xw, xt
    for _ in range(30):
        sw = warp_call(CHAIN, sw, cw)[0]
        st = _two_kernel_reference(st, ct)
    torch.testing.assert_close(sw, st, rtol=1e-5, atol=1e-6)
    (sw ** 2).sum().backward()
    (st ** 2).sum().backward()
    torch.testing.assert_close(xw.grad, xt.grad, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(cw.grad, ct.grad, rtol=1e-4, atol=1e-6)
    assert cw.grad.abs().sum() > 0


def test_gradient_only_to_inputs_that_require_it():
    x, c = _inputs(3)
    xw = x.clone().requires_grad_()
    y = warp_call(AFFINE, xw, c)[0]
    y.sum().backward()
    xt = x.clone().requires_grad_()
    _reference(xt, c).sum().backward()
    torch.testing.assert_close(xw.grad, xt.grad)
    assert c.grad is None


def test_no_grad_path_is_zero_copy_and_untaped(monkeypatch):
    x, c = _inputs(4)
    seen = {}

    def fn(ins, outs, requires_grad):
        seen["ptr"], seen["grad"], seen["rg"] = ins[0].ptr, ins[0].grad, requires_grad
        AFFINE.fn(ins, outs, requires_grad)

    def no_tape():
        raise AssertionError("a tape was made without grad")

    monkeypatch.setattr(wp, "Tape", no_tape)
    y = warp_call(WarpOp(fn, AFFINE.in_dtypes, AFFINE.out_specs), x, c)[0]
    assert seen["ptr"] == x.data_ptr() and seen["grad"] is None and seen["rg"] is False
    assert not y.requires_grad and y.grad_fn is None
    torch.testing.assert_close(y, _reference(x, c))
    with torch.no_grad():  # an input that requires grad, under no_grad: still no tape
        y = warp_call(WarpOp(fn, AFFINE.in_dtypes, AFFINE.out_specs), x.clone().requires_grad_(), c)[0]
    assert seen["rg"] is False and not y.requires_grad


def test_backward_twice_through_one_call_raises():
    x, c = _inputs(5)
    xw = x.clone().requires_grad_()
    y = warp_call(AFFINE, xw, c)[0].sum()
    y.backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="backward ran twice"):
        y.backward()


def test_bad_inputs_raise():
    x, c = _inputs(6)
    with pytest.raises(ValueError, match="inputs"):
        warp_call(AFFINE, x)
    with pytest.raises(ValueError, match=r"inputs\[0\]"):
        warp_call(AFFINE, x.double(), c)
