"""struct-cbf (Taylor, Singletary, Yue & Ames 2020): a known residual of ḣ, affine in u, is
recovered from data, the learned-residual filter keeps the point safe where the nominal-model CBF
does not, and each filtered episode is learned from at the next reset."""

import sys

import pytest
import torch

from bundlewarp.safety.cbf import CBFLayer, FilterSettings
from bundlewarp.safety.structured import StructuredCBFLayer

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from line_scene import line_scene, model, push_at_wall, step  # noqa: E402

GAIN, PUSH = 0.6, 0.5  # the truth: ẍ = 0.6 u + 0.5; the model: ẍ = u -> residual a = 0.5, b = −0.4

pytestmark = pytest.mark.usefixtures("float64_default")


def episodes_data(push, worlds=8, steps=300, seed=0):
    """Exploratory trajectories (random input plus a weak position loop) of ẍ = GAIN u + push."""
    g = torch.Generator().manual_seed(seed)
    z = torch.zeros(worlds, 2)
    zs, us = [z], []
    for _ in range(steps):
        u = (2.0 * torch.randn(worlds, 1, generator=g) - 2.0 * z[:, :1] - z[:, 1:]).clamp(-3, 3)
        z = step(z, u, torch.full((worlds,), GAIN), push)
        zs.append(z)
        us.append(u)
    return {"z_meas": torch.stack(zs), "z_radius": torch.full((steps + 1, worlds, 2), 1e-3), "u": torch.stack(us),
            "dt": torch.tensor(0.01)}


def test_known_residual_is_recovered_and_keeps_the_point_safe():
    scene, s = line_scene(), FilterSettings(2.0, 2.0)
    layer = StructuredCBFLayer(scene, model, episodes_data(PUSH), s, window=1, iters=300, hidden=(32, 32))
    zs = layer.samples[0].z                                         # the states the data visited
    with torch.no_grad():
        for uu in (-2.0, 0.0, 2.0):
            got = layer.residual.predict(zs, torch.full((len(zs), 1), uu))[:, 0]
            assert torch.allclose(got, torch.full_like(got, PUSH + (GAIN - 1) * uu), atol=0.05), uu
    gain = torch.full((3,), GAIN)
    h_cbf, _ = push_at_wall(CBFLayer(scene, model, s, measurement_aware=False), gain, PUSH)
    assert (h_cbf < -0.05).all()                                   # the model's CBF overshoots the wall
    h_st, _ = push_at_wall(layer, gain, PUSH)
    assert (h_st >= 0).all() and (h_st < 0.05).all()                # safe, and it still reaches the wall


def test_each_filtered_episode_is_learned_from():
    # the first data saw no push: the first episode overshoots; its own data teach the push
    scene, s = line_scene(), FilterSettings(2.0, 2.0)
    layer = StructuredCBFLayer(scene, model, episodes_data(0.0, worlds=2, steps=150), s, window=1, iters=300, hidden=(32, 32))
    gain = torch.full((4,), GAIN)
    h1, _ = push_at_wall(layer, gain, PUSH, steps=250)
    n1 = sum(len(x.z) for x in layer.samples)
    h2, _ = push_at_wall(layer, gain, PUSH, steps=250)
    assert layer.episodes == 1 and sum(len(x.z) for x in layer.samples) > n1
    assert (h1 < -0.01).all() and (h2 > h1 + 0.01).all()


def test_residual_samples_name_a_non_finite_field_and_ignore_the_radii():
    from bundlewarp.safety.residual_data import residual_samples

    data = episodes_data(PUSH, worlds=2, steps=40)
    base = residual_samples(data, model, 1, window=5)
    # the samples carry no weights: radii, even unusable ones, change nothing
    blind = dict(data, z_radius=torch.full_like(data["z_radius"], float("nan")))
    assert torch.equal(residual_samples(blind, model, 1, window=5).residual, base.residual)
    no_radius = {k: v for k, v in data.items() if k != "z_radius"}
    assert torch.equal(residual_samples(no_radius, model, 1, window=5).residual, base.residual)
    assert base.residual.shape == (2 * (40 + 1 - 5), 1) and torch.isfinite(base.residual).all()
    for name in ("z_meas", "u"):
        bad = {k: v.clone() for k, v in data.items()}
        bad[name][3, 1, 0] = float("nan")
        with pytest.raises(ValueError, match=rf"data\['{name}'\]: 1 non-finite entries"):
            residual_samples(bad, model, 1, window=5)
