"""Panda rigid-body dynamics: the composite rigid-body mass matrix (``PandaKinematics.mass_matrix``)
against the reference construction it replaced (seven RNEA passes with unit accelerations, kept
here only as the reference), in float64: values 1e-10, symmetric positive definite, first and
second derivatives (autograd) 1e-8, forward dynamics 1e-10; and float32 agreement."""

import copy

import pytest
import torch

from bundlewarp.scenes.franka import DOF, FrankaScene


@pytest.fixture(scope="module")
def kin32():
    return FrankaScene(1, seed=0).kin


@pytest.fixture(scope="module")
def kin64(kin32):
    """The same kinematics with every float tensor in float64 (``rnea``, ``bias`` and
    ``acceleration`` then run in float64)."""
    k = copy.copy(kin32)
    for name, v in vars(kin32).items():
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            setattr(k, name, v.double())
    return k


def mass_matrix_rnea(kin, q, params):
    """The former ``mass_matrix``: column j is ``rnea(q, 0, e_j, gravity=False)``, on a batch of 7N."""
    n = q.shape[0]
    eye = torch.eye(DOF, dtype=q.dtype)
    rep = lambda t: t.repeat_interleave(DOF, 0) if t.shape[0] == n and n > 1 else t  # noqa: E731
    cols = kin.rnea(q.repeat_interleave(DOF, 0), torch.zeros(n * DOF, DOF, dtype=q.dtype),
                          eye.repeat(n, 1), tuple(rep(p) for p in params), gravity=False)
    return cols.reshape(n, DOF, DOF).transpose(1, 2)


def _inputs(n, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    q = (2 * torch.rand(n, DOF, generator=g, dtype=dtype) - 1) * 2.8
    qd = 1.5 * torch.randn(n, DOF, generator=g, dtype=dtype)
    tau = 20.0 * torch.randn(n, DOF, generator=g, dtype=dtype)
    payload = 2.0 * torch.rand(n, generator=g, dtype=dtype)
    return q, qd, tau, payload


@pytest.mark.parametrize("with_payload", [False, True])
def test_crba_mass_matrix_equals_rnea_columns_and_is_spd(kin64, with_payload):
    q, _, _, payload = _inputs(16, seed=0)
    params = kin64.link_params(payload if with_payload else None)
    M = kin64.mass_matrix(q, params)
    ref = mass_matrix_rnea(kin64, q, params)
    assert M.dtype == torch.float64 and M.shape == (16, DOF, DOF)
    assert (M - ref).abs().max() < 1e-10
    assert (M - M.transpose(1, 2)).abs().max() < 1e-12
    assert torch.linalg.eigvalsh(M).min() > 0.09  # armature 0.1 on the diagonal, inertia PSD
    if with_payload:  # the payload matters (else the comparison above would not see it)
        assert (M - kin64.mass_matrix(q, kin64.link_params(None))).abs().max() > 1e-3


def test_crba_mass_matrix_broadcasts_one_parameter_set(kin64):
    q, _, _, _ = _inputs(5, seed=1)
    one = kin64.link_params(None)
    per_world = tuple(p.expand(5, *p.shape[1:]) for p in one)
    assert (kin64.mass_matrix(q, one) - kin64.mass_matrix(q, per_world)).abs().max() < 1e-14


@pytest.mark.parametrize("with_payload", [False, True])
def test_crba_mass_matrix_derivatives_match_rnea_columns(kin64, with_payload):
    """First and second derivatives in q (Jacobian ``[7, 7, 7]`` of every entry and its derivative
    along a random direction, ``[7, 7, 7]``, at one configuration) and the first derivative in the
    payload, by autograd through both constructions."""
    q_all, _, _, payload_all = _inputs(1, seed=2)
    v = torch.randn(DOF, generator=torch.Generator().manual_seed(3), dtype=q_all.dtype)
    for q, payload in zip(q_all, payload_all):
        def jac_hess(mm):
            def f(qq, pp):
                return mm(qq[None], kin64.link_params(pp[None] if with_payload else None))[0]

            def jac(qq, pp):
                return torch.autograd.functional.jacobian(f, (qq, pp), create_graph=True, vectorize=True)

            j = jac(q, payload)
            h = torch.autograd.functional.jacobian(lambda qq: jac(qq, payload)[0] @ v, q, vectorize=True)
            return j, h

        (jq, jp), h = jac_hess(kin64.mass_matrix)
        (jq_ref, jp_ref), h_ref = jac_hess(lambda qq, p: mass_matrix_rnea(kin64, qq, p))
        assert h.shape == (DOF,) * 3
        assert jq_ref.abs().max() > 0.1 and h_ref.abs().max() > 0.1  # non-trivial
        assert (jq - jq_ref).abs().max() < 1e-8
        assert (h - h_ref).abs().max() < 1e-8
        if with_payload:
            assert jp_ref.abs().max() > 1e-2
            assert (jp - jp_ref).abs().max() < 1e-8


@pytest.mark.parametrize("with_payload", [False, True])
def test_acceleration_unchanged(kin64, with_payload):
    q, qd, tau, payload = _inputs(16, seed=3)
    params = kin64.link_params(payload if with_payload else None)
    qdd = kin64.acceleration(q, qd, tau, params)
    h = kin64.rnea(q, qd, torch.zeros_like(q), params)
    ref = torch.cholesky_solve((tau - h)[..., None], torch.linalg.cholesky(mass_matrix_rnea(kin64, q, params)))[..., 0]
    assert ref.abs().max() > 1.0
    assert (qdd - ref).abs().max() < 1e-10
    # and it is forward dynamics: the reference RNEA of the result gives back tau
    assert (kin64.rnea(q, qd, qdd, params) - tau).abs().max() < 1e-9


def test_float32_matches_float64(kin32, kin64):
    """The production dtype: the CRBA in float32 against the float64 reference, relative 1e-5."""
    q, qd, tau, payload = _inputs(32, seed=4)
    p32 = kin32.link_params(payload.float())
    M32 = kin32.mass_matrix(q.float(), p32)
    assert M32.dtype == torch.float32
    ref = mass_matrix_rnea(kin64, q, kin64.link_params(payload))
    assert ((M32.double() - ref).abs().max() / ref.abs().max()) < 1e-5
    qdd32 = kin32.acceleration(q.float(), qd.float(), tau.float(), p32).double()
    qdd_ref = kin64.acceleration(q, qd, tau, kin64.link_params(payload))
    assert ((qdd32 - qdd_ref).abs().max() / qdd_ref.abs().max()) < 1e-4


@pytest.mark.parametrize("with_payload", [False, True])
def test_spatial_bias_equals_rnea_with_derivatives(kin64, with_payload):
    """The cumulative-sum Newton–Euler bias h(q, q̇) (``bias``, ``dynamics_terms``) against the
    link-by-link RNEA at q̈ = 0, with and without gravity: values 1e-10, Jacobians in (q, q̇) 1e-8."""
    q, qd, _, payload = _inputs(16, seed=5)
    params = kin64.link_params(payload if with_payload else None)
    ref = kin64.rnea(q, qd, torch.zeros_like(q), params)
    assert ref.abs().max() > 1.0
    assert (kin64.bias(q, qd, params) - ref).abs().max() < 1e-10
    M, h = kin64.dynamics_terms(q, qd, params)
    assert (h - ref).abs().max() < 1e-10 and (M - kin64.mass_matrix(q, params)).abs().max() < 1e-14
    no_g = kin64.rnea(q, qd, torch.zeros_like(q), params, gravity=False)
    assert (kin64._bias_spatial(*kin64._spatial(q, params), qd, gravity=False) - no_g).abs().max() < 1e-10
    assert (no_g - ref).abs().max() > 1.0  # gravity matters (else the check above would not see it)
    one = lambda f: lambda qq, vv: f(qq[None], vv[None])[0]  # noqa: E731
    jac = torch.autograd.functional.jacobian
    p1 = tuple(t[:1] for t in params)
    j = jac(one(lambda qq, vv: kin64.bias(qq, vv, p1)), (q[0], qd[0]), vectorize=True)
    j_ref = jac(one(lambda qq, vv: kin64.rnea(qq, vv, torch.zeros_like(qq), p1)), (q[0], qd[0]), vectorize=True)
    for a, b in zip(j, j_ref):
        assert b.abs().max() > 0.1 and (a - b).abs().max() < 1e-8


@pytest.mark.parametrize("with_payload", [False, True])
def test_acceleration_first_derivatives_by_the_implicit_function_theorem(kin64, with_payload):
    """With grad mode on, ``acceleration`` carries ∂q̈/∂(q, q̇, τ) through the inverse-dynamics
    residual (not the Cholesky factor): equal to autograd through the explicit solve of the RNEA
    construction (1e-8), and its value to the plain solve (1e-10); under no_grad the plain path."""
    q, qd, tau, payload = _inputs(1, seed=6)
    p = kin64.link_params(payload if with_payload else None)

    def explicit(qq, vv, tt):
        M = mass_matrix_rnea(kin64, qq[None], p)
        h = kin64.rnea(qq[None], vv[None], torch.zeros_like(qq[None]), p)
        return torch.cholesky_solve((tt[None] - h)[..., None], torch.linalg.cholesky(M))[0, :, 0]

    def implicit(qq, vv, tt):
        return kin64.acceleration(qq[None], vv[None], tt[None], p)[0]

    jac = torch.autograd.functional.jacobian
    want = jac(explicit, (q[0], qd[0], tau[0]), vectorize=True)
    got = jac(implicit, (q[0], qd[0], tau[0]), vectorize=True)
    for a, b in zip(got, want):
        assert b.abs().max() > 0.05 and (a - b).abs().max() < 1e-8
    with torch.no_grad():
        plain = kin64.acceleration(q, qd, tau, p)
    assert (implicit(q[0], qd[0], tau[0]) - plain[0]).abs().max() < 1e-10
    assert (plain[0] - explicit(q[0], qd[0], tau[0])).abs().max() < 1e-10
