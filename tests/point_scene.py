"""A test double for the Scene contract: a 3-D point mass ṗ = v, v̇ = u − c·v in pure torch, with a
localisation fix and one obstacle-range sensor whose radius grows with distance. Used to test the
episode loop and the methods without compiling Warp kernels; it is not shipped as a scene."""

import torch

from bundlewarp.mcbf import sphere_barrier
from bundlewarp.scenes.base import Episode, Scene, SceneSpec
from bundlewarp.sensors import SensorArray, SensorBlock


class PointSensors(SensorArray):
    def __init__(self, scene):
        super().__init__([SensorBlock("loc_p", 3), SensorBlock("loc_v", 3), SensorBlock("obs", 3)])
        self.scene = scene

    def h(self, x):
        return torch.cat([x[:, :3], x[:, 3:], self.scene.obstacle[:, :3] - x[:, :3]], 1)

    def block_radius(self, x):
        d = (self.scene.obstacle[:, :3] - x[:, :3]).norm(dim=1)
        n = x.shape[0]
        return torch.stack([torch.full((n,), 0.002), torch.full((n,), 0.01), self.scene.gamma * d], 1)

    def block_radius_bound(self, y):
        d = y[:, 6:9].norm(dim=1)
        n = y.shape[0]
        g = self.scene.gamma_max
        return torch.stack([torch.full((n,), 0.002), torch.full((n,), 0.01), g * d / (1 - g)], 1)


class PointScene(Scene):
    def __init__(self, num_worlds, device="cpu", seed=0, gamma_max=0.1, drag=0.5):
        self.num_worlds, self.device = num_worlds, torch.device(device)
        self.gamma_max, self.drag, self.safety_margin = gamma_max, drag, 0.1
        self.spec = SceneSpec("point", 6, 3, 9, 6, 3, dt=0.01, horizon=300, control_min=(-3.0,) * 3,
                              control_max=(3.0,) * 3, constraint_names=("obstacle",), goal_tolerance=0.05)
        self.sensors = PointSensors(self)
        self.reset(seed)

    def reset(self, seed):
        g = torch.Generator().manual_seed(seed)
        n = self.num_worlds
        start = torch.zeros(n, 3)
        goal = torch.tensor([1.0, 0.0, 0.0]) + 0.05 * torch.randn(n, 3, generator=g)
        side = torch.randn(n, 3, generator=g) * torch.tensor([0.0, 1.0, 1.0])
        side = side / side.norm(dim=1, keepdim=True)
        centre = 0.5 * goal + (0.05 + 0.05 * torch.rand(n, 1, generator=g)) * side  # inside the safety zone
        self.obstacle = torch.cat([centre, torch.full((n, 1), 0.1)], 1)
        self.gamma = self.gamma_max * (0.5 + 0.5 * torch.rand(n, generator=g))
        self.x0 = torch.cat([start, torch.zeros(n, 3)], 1)
        self.goal = goal
        return Episode(self.x0, goal, self.obstacle, {"gamma": self.gamma}, seed)

    def step(self, x, u):
        v = x[:, 3:] + self.spec.dt * (u - self.drag * x[:, 3:])
        return torch.cat([x[:, :3] + self.spec.dt * v, v], 1)

    def constraints(self, x):
        return (sphere_barrier(x[:, :3], self.obstacle[:, :3], self.obstacle[:, 3]) - self.safety_margin).unsqueeze(1)

    def learn_state(self, x):
        return x

    def position(self, x):
        return x[:, :3]

    def nominal_controller(self, z_hat, episode):
        return 4.0 * (episode.goal - z_hat[:, :3]) - 3.0 * z_hat[:, 3:]

    def success(self, record):
        return (record["x"][-1, :, :3] - self.goal).norm(dim=1) < self.spec.goal_tolerance

    def state_measurement(self, y, radius):
        return y[:, :6], radius[:, :6]

    def environment_estimate(self, y, radius, z_meas):
        return z_meas[:, :3] + y[:, 6:9], radius[:, 6] + radius[:, 0]

    def barrier(self, z, env):
        return (sphere_barrier(z[:, :3], env, self.obstacle[:, 3]) - self.safety_margin).unsqueeze(1)

    def fallback_action(self, obs, hold=None):
        """Brake (and with ``hold`` return to the held position): ``u = 4 (p_hold − p̂) − 3 v̂``."""
        u = -3.0 * obs.z_hat[:, 3:]
        return u if hold is None else u + 4.0 * (hold[:, :3] - obs.z_hat[:, :3])

    def true_model(self, z, u):
        return torch.cat([z[:, 3:], u - self.drag * z[:, 3:]], 1)
