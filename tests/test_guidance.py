"""The generic guidance field (bundlewarp.policies.guidance): it reaches the goal around inflated
balls in 2-D and 3-D (also when the goal lies straight behind a ball), never enters them, stays in
the arena, and rejects bad input by name."""

import pytest
import torch

from bundlewarp.policies.guidance import GuidanceField, inflated_radii


def fly(field, p, goal, centres, radii, dt=0.01, steps=800):
    """Integrate ṗ = v(p) with forward Euler; the path ``[T+1, N, D]``."""
    path = [p]
    for _ in range(steps):
        p = p + dt * field.velocity(p, goal, centres, radii)
        path.append(p)
    return torch.stack(path)


def clearance(path, centres, radii):
    """Smallest ``‖p − c‖ − R`` over the path and every ball, per world ``[N]``."""
    return ((path[:, :, None, :] - centres[None]).norm(dim=-1) - radii[None]).amin(dim=(0, 2))


@pytest.mark.parametrize("dim", [2, 3])
def test_reaches_goal_around_balls_on_the_straight_path(dim):
    g = torch.Generator().manual_seed(3)
    n, k = 64, 3
    start = torch.zeros(n, dim)
    goal = torch.zeros(n, dim)
    goal[:, 0] = 1.2
    # the first ball exactly on the straight path (the degenerate case), the others beside it
    centres = torch.rand(n, k, dim, generator=g) * 0.6 - 0.3
    centres[:, :, 0] = torch.tensor([0.6, 0.3, 0.9])
    centres[:, 0, 1:] = 0.0
    radii = torch.full((n, k), 0.12)
    field = GuidanceField(gain=2.0, v_max=0.5)
    path = fly(field, start, goal, centres, radii)
    assert (clearance(path, centres, radii) > -0.01).all()           # one Euler step of slack
    assert ((path[-1] - goal).norm(dim=1) < 0.02).all()
    # the obstacle-blind field would have gone straight through the first ball
    blind = fly(field, start, goal, centres[:, :0], radii[:, :0])
    assert (clearance(blind, centres[:, :1], radii[:, :1]) < -0.1).all()


def test_tie_break_direction_decides_the_side():
    start, goal = torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]])
    centre, radius = torch.tensor([[[0.5, 0.0, 0.0]]]), torch.tensor([[0.2]])
    up = fly(GuidanceField(), start, goal, centre, radius, steps=400)
    left = fly(GuidanceField(prefer=(0.0, 1.0, 0.0)), start, goal, centre, radius, steps=400)
    assert up[:, 0, 2].max() > 0.15 and up[:, 0, 1].abs().max() < 1e-4
    assert left[:, 0, 1].max() > 0.15 and left[:, 0, 2].abs().max() < 1e-4


def test_stays_in_the_arena_and_pushes_back_in():
    field = GuidanceField(lower=(0.0, 0.0, 0.05), upper=(1.0, 1.0, 2.0), wall_band=0.1)
    # a goal below the floor and a ball forcing the path downwards
    start = torch.tensor([[0.2, 0.5, 0.3]])
    goal = torch.tensor([[0.9, 0.5, -0.2]])
    centre, radius = torch.tensor([[[0.55, 0.5, 0.3]]]), torch.tensor([[0.15]])
    path = fly(field, start, goal, centre, radius)
    assert path[:, 0, 2].min() > 0.05 - 0.01
    outside = torch.tensor([[0.5, 0.5, -0.1]])
    v = field.velocity(outside, torch.tensor([[0.5, 0.5, -0.5]]), centre[:, :0], radius[:, :0])
    assert v[0, 2] > 0


def test_speed_is_bounded_and_no_ball_swallows_the_goal():
    field = GuidanceField(gain=5.0, v_max=0.4)
    g = torch.Generator().manual_seed(0)
    p = torch.rand(256, 3, generator=g) * 2 - 1
    goal = torch.rand(256, 3, generator=g) * 2 - 1
    centres = torch.rand(256, 2, 3, generator=g) * 2 - 1
    radii = torch.rand(256, 2, generator=g) * 0.5
    v = field.velocity(p, goal, centres, radii)
    assert (v.norm(dim=1) <= 0.4 + 1e-5).all()
    # a goal inside an (over-inflated) ball is still reached: the ball shrinks short of it
    start, goal = torch.zeros(1, 2), torch.tensor([[1.0, 0.0]])
    centre, radius = torch.tensor([[[0.8, 0.0]]]), torch.tensor([[0.5]])
    path = fly(GuidanceField(), start, goal, centre, radius)
    assert (path[-1] - goal).norm() < 0.03


def test_goal_close_behind_a_ball_is_reached_round_the_whole_ball():
    """The goal lies inside the ball's inflated radius, on its far side: the field keeps the full
    radius on the near side (no shortcut) and comes in to the goal from the goal's side."""
    start, goal = torch.zeros(1, 2), torch.tensor([[0.65, 0.0]])
    centre, radius = torch.tensor([[[0.5, 0.0]]]), torch.tensor([[0.2]])
    path = fly(GuidanceField(), start, goal, centre, radius)
    assert (path[-1] - goal).norm() < 0.03
    near_side = path[:, 0, 0] < 0.5
    assert ((path[near_side, 0] - centre[0, 0]).norm(dim=1) > 0.2 - 0.01).all()


def test_inflated_radii_add_every_term():
    r = inflated_radii(0.07, 0.15, torch.tensor([[0.01, 0.02]]), 0.03)
    torch.testing.assert_close(r, torch.tensor([[0.26, 0.27]]))
    with pytest.raises(ValueError, match="clearance"):
        inflated_radii(0.07, 0.15, torch.zeros(1, 1), -0.01)


@pytest.mark.parametrize("kwargs, name", [({"gain": 0.0}, "gain"), ({"v_max": -1.0}, "v_max"),
                                          ({"band": float("nan")}, "band"), ({"tie_break": -0.1}, "tie_break"),
                                          ({"lower": (0.0, 0.0)}, "lower, upper"),
                                          ({"lower": (0.0, 1.0), "upper": (1.0, 0.5)}, "lower, upper")])
def test_bad_parameters_raise(kwargs, name):
    with pytest.raises(ValueError, match=name):
        GuidanceField(**kwargs)


def test_bad_shapes_raise():
    f = GuidanceField()
    p, c, r = torch.zeros(2, 3), torch.zeros(2, 1, 3), torch.ones(2, 1)
    with pytest.raises(ValueError, match="p:"):
        f.velocity(torch.zeros(2, 4), torch.zeros(2, 4), c, r)
    with pytest.raises(ValueError, match="goal"):
        f.velocity(p, torch.zeros(3, 3), c, r)
    with pytest.raises(ValueError, match="centres"):
        f.velocity(p, p, torch.zeros(2, 3), r)
    with pytest.raises(ValueError, match="radii"):
        f.velocity(p, p, c, -r)
    with pytest.raises(ValueError, match="prefer"):
        GuidanceField(prefer=(0.0, 1.0)).velocity(p, p, c, r)
