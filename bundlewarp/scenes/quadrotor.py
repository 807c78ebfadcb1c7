"""Quadrotor (Crazyflie-class) navigating past K sphere obstacles in an arena: a Newton free rigid body.

State ``x [N, 13] = [p (3) m world, q (4) unit quaternion xyzw body->world, v (3) m/s world,
ω (3) rad/s BODY frame]``; body axes x forward, y left, z up.

Control ``u = a_cmd [N, 3]``: the commanded world-frame acceleration [m/s²], within
``spec.control_min/max``. Inside :meth:`QuadrotorScene.step` an onboard geometric SO(3) tracking
controller (Lee et al. 2010) turns it into four rotor speeds with the FIRMWARE constants
(nominal mass, k_f, k_m, g), which differ from each world's true values; the rotors then act on the
true body. :meth:`QuadrotorScene.step_rotors` is the raw level (rotor speeds in rpm).

Physics per step of ``dt / substeps`` (SolverSemiImplicit, no angular damping): thrust
``k_f ω²`` along +z_body, X-layout roll/pitch torques, yaw torque ``±k_m ω²`` (rotor order and
spin in ``bundlewarp.kernels.quadrotor``), linear drag ``−c_d v``, a gust field and per-world
gravity ``−g e3``. Randomised per world and trial (``Episode.params``): mass ±5 % (inertia scaled
with it), k_f ±5 %, g ∈ [9.71, 9.91] m/s², c_d ∈ [0.003, 0.01] N s/m, the gust, the depth-noise
ratios; k_m and the arm stay nominal. The learner never reads these.

Gust (a frozen field, so ``step`` stays a pure function of ``(x, u)``): strength s ~ U[0, gust_max]
(0.2 N), ``F(p) = b(p)(F_c + F_w sin(κ·p + φ))`` with ‖F_c‖ = 0.6 s, ‖F_w‖ = 0.4 s in random
directions, wavelength 2π/‖κ‖ = 0.3 m (the force varies slowly along the flight), and a smooth bump
``b`` over a zone centred on the start->goal path (at 30-70 % of it, radius ≤ 0.3 m and ≤ 0.8 of
the distance to the nearer end), so ‖F‖ ≤ gust_max and the start and goal are calm: a steady
horizontal force tilts a hovering drone by atan(F/mg), 5° at only 0.023 N, which would make the
attitude goal unreachable.

Protocol (reset): arena [−1, 1]² x [0, 2] m; start x, y ~ U[−0.45, 0.45], z ~ U[0.05, 0.15],
level, random yaw, at rest; goal z ~ U[0.5, 0.7] within 0.5 m horizontally (path length ≥ 0.52 m),
goal yaw ~ U[−π, π]; K spheres (``obstacles``, default 1 = the paper's protocol) of r_obs = 0.07 m:
the first at 40-60 % of the straight path, offset ≤ 0.03 m sideways, at least 0.26 m from the start
and goal (4 cm outside the safety zone), so the straight path is blocked; the others uniform near
the path (see ``_place_obstacles``), as far from the start and goal, inside the arena and with at
least a 0.1 m passage between any two safety zones.
Constraints ``h(x) [N, K + 6]`` metres: ``‖p − p_k‖ − r_obs − d_safe`` per obstacle (d_safe = 0.15 m),
then one row per arena face (``ARENA_ROWS``): ``0.95 − x``, ``0.95 + x``, ``0.95 − y``, ``0.95 + y``,
``1.95 − z``, ``z − 0.05``, i.e. the body's centre keeps ARENA_CLEARANCE = 0.05 m from the walls,
the ceiling and the floor (the arm is 0.046 m). A row per face, not one for the nearer face of
each pair: that row switched faces at mid-arena, where a drone under full thrust already flies
~2.5 m/s toward the new face, too late for the a_cmd bound to stop it. The barrier rows pass each
face's distance through :func:`braking_barrier` for the same reason (a plain HOCBF row on the
distance asks ``α1² d`` of braking). The paper's start range z ∈ [0.05, 0.15] m is kept:
its lowest start lies on the floor row's boundary (h = 0 is safe, and the start itself is not
scored), and every goal is above the start, so the take-off climbs away from it.
Learned state ``z = [p, v]`` (6): the closed-loop translational dynamics ``ż = [v, v̇(v, a_cmd)]``.
Success: ``‖p(T) − p_goal‖ ≤ 0.10 m`` and the attitude within 5° of level at the goal yaw.

Sensors (:class:`QuadrotorSensors`): localisation of p and v, exact IMU attitude, four depth
sensors at the arm tips, each reading every obstacle. The barrier rows (:meth:`QuadrotorScene.barrier`)
are the constraints on the measured state and the estimated centres (the face rows shaped),
all relative degree 2 in a_cmd; their measurement margins come from the fiber radii through
``barrier_rows``.
"""

from __future__ import annotations

import math

import newton
import torch
import warp as wp

from ..kernels import quadrotor as kq
from ..sensors import SensorArray, SensorBlock, tightest_estimate
from ..symmetry import Translation
from ..sim import WarpOp, torch_stream, warp_call
from .base import Episode, Scene, SceneSpec, parse_device

__all__ = ["QuadrotorScene", "QuadrotorSensors", "braking_barrier", "quat_rotate", "yaw_quat"]

# Crazyflie 2.x, public figures (the firmware's nominal constants)
MASS = 0.027  # kg
INERTIA = (1.4e-5, 1.4e-5, 2.17e-5)  # kg m², diagonal
K_F = 3.16e-10  # N / rpm²
K_M = 7.94e-12  # N m / rpm²
ARM = 0.046  # m, centre to rotor
GRAVITY = 9.81  # m/s², nominal
# onboard attitude loop, angular-acceleration gains per body axis (ζ = 0.9; 50, 50, 10 rad/s: a
# fast roll/pitch loop so the commanded acceleration is tracked within ~40 ms)
K_ATT = (2500.0, 2500.0, 100.0)  # 1/s²
K_RATE = (90.0, 90.0, 18.0)  # 1/s
YAW_ERROR_MAX = 0.5  # rad, largest heading step the attitude set-point takes toward the goal yaw
# protocol
ARENA_HALF = 1.0  # m: arena [-1, 1]² x [0, 2]
ARENA_HEIGHT = 2.0  # m
ARENA_CLEARANCE = 0.05  # m the body's centre keeps from the floor, the walls and the ceiling (arm 0.046 m)
OBSTACLE_GAP = 0.1  # m, smallest passage between two obstacles' safety zones
MAX_OBSTACLES = 8
PLACEMENT_TRIES = 64  # candidate centres per extra obstacle and world (the first valid one is kept)
BEACON = (0.0, 0.0, 0.0)  # localisation beacon: arena centre, floor
START_CLEARANCE = 0.04  # m between the start/goal and the obstacle's safety zone
GUST_WAVELENGTH = 0.3  # m
MAX_PHYSICS_DT = 1e-2  # s, largest physics step accepted (the attitude loop diverges near 5e-2 s)
HOVER_SAG = 0.05  # m, the hover's steady sag bound: the thrust residual (<= ~1.1 m/s²) over k_p = 25 1/s²
HOLD_CLIMB_MAX = 0.3  # m, the most height uncertainty the fallback's hold altitude climbs for
# the hold's integral action: k_i = 25 1/s³ with k_p = 25, k_d = 9 puts the poles at -5, -2 ± 1j;
# its term is capped at 1.5 m/s² (above the thrust residual, <= ~1.1 m/s², it cancels)
HOLD_INTEGRAL_GAIN, HOLD_INTEGRAL_MAX = 25.0, 1.5
# m the hold point keeps outside each obstacle's safety zone: the hover's sag (<= HOVER_SAG) plus
# as much again for a biased estimate (a late reading carried with the model's error b over the lag
# τ holds the body up to ~0.15 b off while the integral builds: 4.5 cm at b = 0.3 m/s², τ = 0.3 s)
HOLD_STANDOFF = 2 * HOVER_SAG
ARENA_ROWS = ("wall_+x", "wall_-x", "wall_+y", "wall_-y", "ceiling", "floor")  # one row per face
BRAKE_SHARE = 0.5  # share of the a_cmd bound that holding an arena row may ask for braking (the rest: margins, lag)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate ``v [..., 3]`` by unit quaternions ``q [..., 4]`` (xyzw)."""
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Level attitude with heading ``yaw [N]`` rad -> quaternion ``[N, 4]`` xyzw."""
    z = torch.zeros_like(yaw)
    return torch.stack([z, z, torch.sin(0.5 * yaw), torch.cos(0.5 * yaw)], dim=-1)


def braking_barrier(d: torch.Tensor, reach: float) -> torch.Tensor:
    """Barrier value of a face distance ``d`` [m] (any shape) for a relative-degree-2 HOCBF with
    gain α1, ``reach = 2 a_brake / α1²`` [m]: with ``x = d / reach`` and ``s = √(1 + x) − 1``,
    ``b = 4 reach · s e^{2s} / (s + 2)`` for d > 0 (``b = d + d²/(2 reach) + O(d³)``: metres near
    the face) and ``b = d`` for d ≤ 0; increasing, b = 0 exactly where d = 0.

    Why: ``b'/b = √(1 + x)/d``, so the first HOCBF condition ``ḃ + α1 b ≥ 0`` admits the approach
    speed ``v̄(d) = α1 b/b' = α1 d / √(1 + d/reach)``, below ``√(2 a_brake d)`` (the speed from which
    a_brake stops within d) and equal to the plain ``α1 d`` near the face. Riding the boundary
    ``ḋ = −v̄(d)`` decelerates at ``½ d(v̄²)/dd = α1² reach · x(1 + x/2)/(1 + x)² < α1² reach / 2 =
    a_brake`` [m/s²], so holding the row never asks more than a_brake; the plain ``b = d`` asks
    ``α1² d`` (15 m/s² at mid-arena with α1 = 4 1/s)."""
    x = d.clamp_min(0.0) / reach
    s = x / (torch.sqrt(1.0 + x) + 1.0)  # √(1 + x) − 1 without the cancellation near 0
    return torch.where(d > 0.0, 4.0 * reach * s * torch.exp(2.0 * s) / (s + 2.0), d)


def _norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last axis, smooth at 0 (keeps gradients finite)."""
    return torch.sqrt((v * v).sum(-1) + 1e-12)


class QuadrotorSensors(SensorArray):
    """The drone's sensors for K obstacles; ``y [N, 10 + 16 K]`` laid out in block order:

    - ``loc_p`` (3): position from onboard localisation, ‖v‖ ≤ δ_p = 0.002 m (1 + ‖p − b‖/1 m),
      beacon ``b`` at the arena centre floor;
    - ``loc_v`` (3): velocity, ‖v‖ ≤ δ_v = 0.01 m/s (1 + ‖p − b‖/1 m);
    - ``att`` (4): attitude quaternion xyzw from the IMU, exact (radius 0);
    - per obstacle k = 0..K−1, ``depth_front_k``, ``depth_back_k``, ``depth_left_k``,
      ``depth_right_k`` (4 each): the four depth sensors mounted at the arm tips
      ``s_i = p + R ℓ e_i`` (e_i = +x, −x, +y, −y body, ℓ = 0.046 m) each report every obstacle,
      ``y_ik = [p_k − s_i, ‖p_k − s_i‖] + v_ik``, ``‖v_ik‖ ≤ γ_i ‖p_k − s_i‖`` with per-world,
      per-sensor ratios γ_i ∈ [0.01, 0.03] unknown to the controller (datasheet γ_max = 0.03).

    ``set_environment`` installs each world's obstacle centres and γ (the scene does it on reset).

    Datasheet facts for a fault monitor: range (localisation ±3 m, ±10 m/s; depth cameras 0.02-4 m,
    each component within ±4 m), no latency, and the noise floor ``γ_min`` (``gamma_min``, the
    smallest noise ratio a depth sensor has; the scene passes its ``gamma_range[0]``).
    """

    RANGE_P, RANGE_V, RANGE_DEPTH, RANGE_DEPTH_MIN = 3.0, 10.0, 4.0, 0.02

    DEPTH = ("depth_front", "depth_back", "depth_left", "depth_right")
    MOUNT = ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0))

    def __init__(self, device, obstacles: int = 1, loc_p_radius: float = 0.002, loc_v_radius: float = 0.01,
                 gamma_max: float = 0.03, arm: float = ARM, gamma_min: float = 0.0):
        super().__init__([SensorBlock("loc_p", 3), SensorBlock("loc_v", 3), SensorBlock("att", 4)]
                         + [SensorBlock(f"{n}_{k}", 4) for k in range(obstacles) for n in self.DEPTH])
        self.num_obstacles = obstacles
        if not (0.0 < gamma_max < 1.0):
            raise ValueError(f"gamma_max: got {gamma_max}; accepted: 0 < gamma_max < 1")
        if not (0.0 <= gamma_min <= gamma_max):
            raise ValueError(f"gamma_min: got {gamma_min}; accepted: 0 <= gamma_min <= gamma_max")
        self.gamma_min = float(gamma_min)
        self.device = torch.device(device)
        self.loc_p_radius, self.loc_v_radius = float(loc_p_radius), float(loc_v_radius)
        self.gamma_max = float(gamma_max)
        self.beacon = torch.tensor(BEACON, dtype=torch.float32, device=self.device)
        self.mount = torch.tensor(self.MOUNT, dtype=torch.float32, device=self.device) * arm  # [4, 3] body
        self._depth_start = 10  # depth blocks [N, K, 4 sensors, 4] follow loc_p, loc_v, att
        self.obstacle = None
        self.gamma = None

    def set_environment(self, obstacle_centre: torch.Tensor, gamma: torch.Tensor) -> None:
        """Per-world obstacle centres ``[N, K, 3]`` m and depth noise ratios ``gamma [N, 4]``."""
        if gamma.ndim != 2 or gamma.shape[1] != 4 or ((gamma < 0) | (gamma > self.gamma_max)).any():
            raise ValueError(f"gamma: need [N, 4] in [0, {self.gamma_max}]; got shape {tuple(gamma.shape)}")
        if obstacle_centre.shape != (gamma.shape[0], self.num_obstacles, 3):
            raise ValueError(f"obstacle_centre: need [{gamma.shape[0]}, {self.num_obstacles}, 3]; "
                             f"got {tuple(obstacle_centre.shape)}")
        self.obstacle, self.gamma = obstacle_centre, gamma

    def mount_points(self, p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Sensor positions ``[N, 4, 3]`` in the world frame from position and attitude."""
        n = p.shape[0]
        return p[:, None, :] + quat_rotate(q[:, None, :].expand(n, 4, 4), self.mount.expand(n, 4, 3))

    def _depth_vectors(self, x: torch.Tensor) -> torch.Tensor:
        """``p_k − s_i`` ``[N, K, 4, 3]``: obstacle k from sensor i."""
        q = x[:, 3:7] / x[:, 3:7].norm(dim=1, keepdim=True)
        return self.obstacle[:, :, None, :] - self.mount_points(x[:, 0:3], q)[:, None]

    def h(self, x: torch.Tensor) -> torch.Tensor:
        d = self._depth_vectors(x)
        depth = torch.cat([d, _norm(d)[..., None]], dim=-1).reshape(x.shape[0], -1)
        q = x[:, 3:7] / x[:, 3:7].norm(dim=1, keepdim=True)
        return torch.cat([x[:, 0:3], x[:, 7:10], q, depth], dim=1)

    def block_radius(self, x: torch.Tensor) -> torch.Tensor:
        dist = (x[:, 0:3] - self.beacon).norm(dim=1, keepdim=True)
        depth = self.gamma[:, None, :] * _norm(self._depth_vectors(x))  # [N, K, 4]
        return torch.cat([self.loc_p_radius * (1.0 + dist), self.loc_v_radius * (1.0 + dist),
                          torch.zeros_like(dist), depth.reshape(x.shape[0], -1)], dim=1)

    def valid_range(self, device=None):
        lo = [-self.RANGE_P] * 3 + [-self.RANGE_V] * 3 + [-1.0] * 4 + [-self.RANGE_DEPTH] * 3 + [self.RANGE_DEPTH_MIN]
        hi = [self.RANGE_P] * 3 + [self.RANGE_V] * 3 + [1.0] * 4 + [self.RANGE_DEPTH] * 4
        k = self.num_obstacles * len(self.DEPTH)
        lo, hi = lo[:10] + lo[10:] * k, hi[:10] + hi[10:] * k
        return torch.tensor(lo, device=device), torch.tensor(hi, device=device)

    def noise_floor(self, y: torch.Tensor) -> torch.Tensor:
        """Lower bounds on the true radii: ``δ_p = c_p(1 + d) ≥ c_p(1 + d̂)/(1 + c_p)`` (d ≥ d̂ − δ_p),
        ``δ_v ≥ c_v(1 + d̂ − δ̂_p)``, depth ``γ_min ‖p_k − s_i‖ ≥ γ_min y_d / (1 + γ_max)``."""
        d_hat = (y[:, 0:3] - self.beacon).norm(dim=1, keepdim=True)
        rp_hi = self.block_radius_bound(y)[:, 0:1]
        rp = self.loc_p_radius * (1.0 + d_hat) / (1.0 + self.loc_p_radius)
        rv = self.loc_v_radius * (1.0 + d_hat - rp_hi).clamp_min(1.0)
        y_d = y[:, self._depth_start + 3::4].clamp_min(0.0)
        return torch.cat([rp, rv, torch.zeros_like(rp), self.gamma_min * y_d / (1.0 + self.gamma_max)], dim=1)

    def block_radius_bound(self, y: torch.Tensor) -> torch.Tensor:
        """From y alone: δ_p = c_p(1 + d) with d ≤ d̂ + δ_p gives δ̂_p = c_p(1 + d̂)/(1 − c_p);
        δ̂_v = c_v(1 + d̂ + δ̂_p); depth: y_d ≥ (1 − γ)d, so δ̂_i = γ_max y_d / (1 − γ_max)."""
        d_hat = (y[:, 0:3] - self.beacon).norm(dim=1, keepdim=True)
        c_p = self.loc_p_radius
        rp = c_p * (1.0 + d_hat) / (1.0 - c_p)
        rv = self.loc_v_radius * (1.0 + d_hat + rp)
        y_d = y[:, self._depth_start + 3::4].clamp_min(0.0)  # every depth block's ‖·‖ reading
        rd = self.gamma_max * y_d / (1.0 - self.gamma_max)
        return torch.cat([rp, rv, torch.zeros_like(rp), rd], dim=1)


class QuadrotorScene(Scene):
    """N Crazyflie-class drones in one Newton model (one world each), see the module docstring.

    Args:
        num_worlds: N >= 1. device: ``"cpu"`` or ``"cuda[:k]"``. seed: first episode's seed.
        dt: control period [s] (default 2e-3). substeps: physics steps per control step (the
            onboard controller runs every physics step; ``dt / substeps <= 1e-2 s``).
        horizon: steps per protocol episode (default 2000 = 4 s).
        gust_max: bound on the gust force [N] (default 0.2). mass_spread, k_f_spread: relative
            half-widths of the true mass and thrust coefficient (default 0.05).
        gravity_range [m/s²], drag_range [N s/m], gamma_range (depth noise ratios): uniform ranges.
        accel_limit: control bounds ±a per axis [m/s²] (default (4, 4, 4); a_z < 0.8 g).
        omega_max: rotor speed limit [rpm] (default 22 000).
        obstacles: K spheres per world, 1 (the paper's protocol) to 8.

    Training data are flown with the nominal controller at 0.2 of its strength plus the
    exploratory noise (``RUN_SCALES``): the onboard attitude loop lags the commanded acceleration
    by ~30 ms, and under the full-strength PD (k_d = 9 1/s) a static model of the recorded data
    would see only ~0.75 of the true input gain; at 0.2 the least-squares gain is ~0.9. The quick
    scale collects 64 data worlds (the runner's 16 are too few): the model-error bound is the worst
    data world's mean residual, and each world's thrust bias (mass, k_f, g) spreads over about
    ±1 m/s²; from 16 worlds the bound (0.79 m/s² on v̇_z) missed evaluation worlds, and two of eight
    straight-nominal mcbf trials, held under an obstacle against the floor, sank 1.9 cm into the
    floor's clearance; from 64 worlds none did.
    """

    RUN_SCALES = {"quick": {"data_feedback": 0.2, "data_worlds": 64}, "paper": {"data_feedback": 0.2}}
    DEFAULT_NOMINAL = "guidance"
    #: Tube limit (m, m/s) for the fallback: the safety buffer d_safe = 0.15 m. A position known
    #: no better than the buffer around each obstacle cannot tell which side of it the body is on;
    #: hover there rather than fly on.
    FALLBACK_TUBE = 0.15
    #: The HOCBF gains [1/s] the arena rows' braking shape is sized for (``brake_reach``).
    CBF_GAINS = {"alpha1": 4.0, "alpha2": 4.0}

    def __init__(self, num_worlds: int, device="cpu", seed: int = 0, dt: float = 2e-3, substeps: int = 1,
                 horizon: int = 2000, gust_max: float = 0.2, mass_spread: float = 0.05, k_f_spread: float = 0.05,
                 gravity_range=(9.71, 9.91), drag_range=(0.003, 0.01), gamma_range=(0.01, 0.03),
                 accel_limit=(4.0, 4.0, 4.0), omega_max: float = 22000.0, obstacles: int = 1):
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise ValueError(f"num_worlds: got {num_worlds!r}; accepted: an int >= 1")
        if not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps: got {substeps!r}; accepted: an int >= 1")
        if not (isinstance(dt, (int, float)) and 0.0 < dt and dt / substeps <= MAX_PHYSICS_DT):
            raise ValueError(f"dt: got {dt!r}; accepted: 0 < dt / substeps <= {MAX_PHYSICS_DT} s")
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: got {horizon!r}; accepted: an int >= 1")
        if not (0.0 <= gust_max < math.inf):
            raise ValueError(f"gust_max: got {gust_max!r}; accepted: finite, >= 0 N")
        for name, val in (("mass_spread", mass_spread), ("k_f_spread", k_f_spread)):
            if not (0.0 <= val < 0.5):
                raise ValueError(f"{name}: got {val!r}; accepted: 0 <= {name} < 0.5")
        for name, rng, lo in (("gravity_range", gravity_range, 1.0), ("drag_range", drag_range, 0.0),
                              ("gamma_range", gamma_range, 0.0)):
            if len(rng) != 2 or not (lo <= rng[0] <= rng[1] < math.inf):
                raise ValueError(f"{name}: got {rng!r}; accepted: (lo, hi) with {lo} <= lo <= hi, finite")
        if gamma_range[1] > 0.03:
            raise ValueError(f"gamma_range: got {gamma_range!r}; accepted: hi <= 0.03 (the datasheet bound)")
        accel_limit = tuple(float(a) for a in accel_limit)
        if len(accel_limit) != 3 or min(accel_limit) <= 0.0 or accel_limit[2] >= 0.8 * GRAVITY:
            raise ValueError(f"accel_limit: got {accel_limit!r}; accepted: 3 values > 0 with a_z < {0.8 * GRAVITY}")
        if not (0.0 < omega_max < math.inf):
            raise ValueError(f"omega_max: got {omega_max!r}; accepted: finite rpm > 0")
        if isinstance(obstacles, bool) or not isinstance(obstacles, int) or not 1 <= obstacles <= MAX_OBSTACLES:
            raise ValueError(f"obstacles: got {obstacles!r}; accepted: an int in [1, {MAX_OBSTACLES}]")
        self.num_obstacles = obstacles
        self.device = parse_device(device)
        self.num_worlds = num_worlds
        self.substeps, self.physics_dt = substeps, float(dt) / substeps
        self.gust_max, self.mass_spread, self.k_f_spread = float(gust_max), float(mass_spread), float(k_f_spread)
        self.gravity_range, self.drag_range = tuple(gravity_range), tuple(drag_range)
        self.gamma_range = tuple(gamma_range)
        self.omega_max = float(omega_max)
        self.obstacle_radius, self.d_safe = 0.07, 0.15
        # nominal translational PD (flies straight at the goal), speed limit
        self.k_p, self.k_d, self.v_max = 25.0, 9.0, 0.5
        #: m, the arena rows' braking reach ``2 a_brake / α1²``, a_brake = BRAKE_SHARE · the smallest a_cmd bound
        self.brake_reach = 2.0 * BRAKE_SHARE * min(accel_limit) / self.CBF_GAINS["alpha1"] ** 2
        self.spec = SceneSpec(
            name="quadrotor", state_dim=13, control_dim=3, measurement_dim=10 + 16 * obstacles, learn_dim=6,
            config_dim=3, dt=float(dt), horizon=horizon, control_min=tuple(-a for a in accel_limit),
            control_max=accel_limit, goal_tolerance=0.10,
            constraint_names=tuple(f"obstacle_{k}" for k in range(obstacles)) + ARENA_ROWS)
        self.sensors = QuadrotorSensors(self.device, obstacles, gamma_min=self.gamma_range[0])

        wp.init()
        self._wp_device = wp.device_from_torch(self.device)
        drone = newton.ModelBuilder(gravity=(0.0, 0.0, -GRAVITY))
        drone.add_body(mass=MASS, inertia=wp.mat33(INERTIA[0], 0.0, 0.0, 0.0, INERTIA[1], 0.0, 0.0, 0.0, INERTIA[2]),
                       label="crazyflie")
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, -GRAVITY))
        builder.replicate(drone, num_worlds)
        self.model = builder.finalize(device=self._wp_device)
        self.solver = newton.solvers.SolverSemiImplicit(self.model, angular_damping=0.0)
        self.control = self.model.control()
        n = num_worlds
        self._step_op = WarpOp(self._step_fn, (wp.float32, wp.vec3), (((n, 13), wp.float32),))
        self._rotor_op = WarpOp(self._rotor_fn, (wp.float32, wp.vec4), (((n, 13), wp.float32),))
        self._wrench_op = WarpOp(self._wrench_fn, (wp.float32, wp.vec4), (((n, 6), wp.spatial_vector),))
        self._command_op = WarpOp(self._command_fn, (wp.float32, wp.vec3), (((n, 4), wp.vec4),))
        self.reset(seed)

    # -- episode ------------------------------------------------------------------------------
    def reset(self, seed: int) -> Episode:
        """Sample one trial per world (protocol in the module docstring), install it, return it."""
        g = torch.Generator().manual_seed(int(seed))
        n = self.num_worlds

        def U(lo, hi, *shape):
            return lo + (hi - lo) * torch.rand(n, *shape, generator=g)

        def unit(*shape):
            v = torch.randn(n, *shape, 3, generator=g)
            return v / v.norm(dim=-1, keepdim=True)

        r_obs = self.obstacle_radius
        start = torch.cat([U(-0.45, 0.45, 2), U(0.05, 0.15, 1)], dim=1)
        goal_z = U(0.5, 0.7, 1)
        dz = goal_z - start[:, 2:3]
        reach = r_obs + self.d_safe + START_CLEARANCE  # start/goal distance to the obstacle centre
        rho_min2 = ((2.0 * reach) ** 2 - dz ** 2).clamp_min(0.0)  # path length >= 2 reach
        rho = torch.sqrt(rho_min2 + (0.25 - rho_min2) * torch.rand(n, 1, generator=g))
        ang = U(0.0, 2.0 * math.pi, 1)
        goal_p = torch.cat([start[:, :2] + rho * torch.cat([torch.cos(ang), torch.sin(ang)], 1), goal_z], dim=1)
        path = goal_p - start
        length = path.norm(dim=1, keepdim=True)
        along = path / length
        f_lo = torch.maximum(torch.full_like(length, 0.4), reach / length)
        f_hi = torch.minimum(torch.full_like(length, 0.6), 1.0 - reach / length)
        frac = f_lo + (f_hi - f_lo) * torch.rand(n, 1, generator=g)
        side = unit()
        side = side - (side * along).sum(1, keepdim=True) * along
        side = side / side.norm(dim=1, keepdim=True)
        centre = start + frac * path + side * U(0.0, 0.03, 1)
        centres = self._place_obstacles(centre, start, goal_p, g)

        gust_frac = U(0.3, 0.7, 1)
        strength = U(0.0, self.gust_max, 1)
        yaw_start, yaw_goal = U(-math.pi, math.pi), U(-math.pi, math.pi)
        mass = MASS * (1.0 + self.mass_spread * U(-1.0, 1.0))
        params = {
            "mass": mass,
            "inertia": torch.tensor(INERTIA) * (mass / MASS)[:, None],
            "k_f": K_F * (1.0 + self.k_f_spread * U(-1.0, 1.0)),
            "k_m": torch.full((n,), K_M),
            "gravity": U(*self.gravity_range),
            "drag": U(*self.drag_range),
            "gust_const": 0.6 * strength * unit(),
            "gust_wave": 0.4 * strength * unit(),
            "gust_wavevector": (2.0 * math.pi / GUST_WAVELENGTH) * unit(),
            "gust_phase": U(0.0, 2.0 * math.pi),
            "gust_centre": start + gust_frac * path,
            "gust_radius": (0.8 * torch.minimum(gust_frac, 1.0 - gust_frac) * length).clamp_max(0.3)[:, 0],
            "gamma": U(*self.gamma_range, 4),
            "yaw_goal": yaw_goal,
        }
        zeros3 = torch.zeros(n, 3)
        x0 = torch.cat([start, yaw_quat(yaw_start), zeros3, zeros3], dim=1)
        dev = self.device
        episode = Episode(
            x0=x0.to(dev), goal=torch.cat([goal_p, yaw_goal[:, None]], 1).to(dev),
            obstacles=torch.cat([centres, torch.full((n, self.num_obstacles, 1), r_obs)], 2).to(dev),
            params={k: v.to(dev).float().contiguous() for k, v in params.items()}, seed=int(seed))
        self.set_episode(episode)
        return episode

    def _place_obstacles(self, first: torch.Tensor, start: torch.Tensor, goal: torch.Tensor,
                         g: torch.Generator) -> torch.Tensor:
        """Centres ``[N, K, 3]``: ``first`` (on the straight path) and K − 1 more, each the first
        valid of ``PLACEMENT_TRIES`` candidates, uniform in the start-goal box grown by 0.3 m (the
        last quarter of the candidates anywhere in the arena). Valid: inside the arena,
        ``r_obs + d_safe + START_CLEARANCE`` from the start and the goal, and ``2 (r_obs + d_safe)
        + OBSTACLE_GAP`` from every centre placed before it (so the drone fits between)."""
        n, r_obs = first.shape[0], self.obstacle_radius
        reach = r_obs + self.d_safe + START_CLEARANCE
        separation = 2.0 * (r_obs + self.d_safe) + OBSTACLE_GAP
        room_lo = torch.tensor([-ARENA_HALF + r_obs, -ARENA_HALF + r_obs, r_obs])
        room_hi = torch.tensor([ARENA_HALF - r_obs, ARENA_HALF - r_obs, ARENA_HEIGHT - r_obs])
        lo = torch.maximum(torch.minimum(start, goal) - 0.3, room_lo)[:, None]
        hi = torch.minimum(torch.maximum(start, goal) + 0.3, room_hi)[:, None]
        local = PLACEMENT_TRIES - PLACEMENT_TRIES // 4
        centres = [first]
        for _ in range(self.num_obstacles - 1):
            r = torch.rand(n, PLACEMENT_TRIES, 3, generator=g)
            cand = torch.cat([lo + (hi - lo) * r[:, :local], room_lo + (room_hi - room_lo) * r[:, local:]], 1)
            placed = torch.stack(centres, 1)                                           # [N, k, 3]
            ok = (((cand - start[:, None]).norm(dim=2) >= reach) & ((cand - goal[:, None]).norm(dim=2) >= reach)
                  & ((cand[:, :, None] - placed[:, None]).norm(dim=3) >= separation).all(2))
            if not ok.any(1).all():
                raise ValueError(f"obstacles: {self.num_obstacles} do not fit around every start and goal; "
                                 f"accepted: fewer obstacles")
            pick = ok.float().argmax(1)                                                # first valid
            centres.append(cand[torch.arange(n), pick])
        return torch.stack(centres, 1)

    PARAM_SHAPES = {"mass": (), "inertia": (3,), "k_f": (), "k_m": (), "gravity": (), "drag": (),
                    "gust_const": (3,), "gust_wave": (3,), "gust_wavevector": (3,), "gust_phase": (),
                    "gust_centre": (3,), "gust_radius": (), "gamma": (4,), "yaw_goal": ()}

    def set_episode(self, episode: Episode) -> None:
        """Install an episode's per-world parameters (e.g. after editing ``episode.params``)."""
        n, p = self.num_worlds, episode.params
        params = self.check_params(p)  # later edits of episode.params need set_episode
        if any((p[k] <= 0).any() for k in ("mass", "inertia", "k_f", "gust_radius")):
            raise ValueError("params: mass, inertia, k_f and gust_radius must be > 0")
        if episode.obstacles.shape != (n, self.num_obstacles, 4) or episode.goal.shape != (n, 4):
            raise ValueError(f"episode: obstacles and goal need shapes ({n}, {self.num_obstacles}, 4), ({n}, 4)")
        self.episode = episode
        self.params = params
        m = self.model
        inertia = torch.diag_embed(self.params["inertia"])
        grav = torch.zeros(m.gravity.shape[0], 3, device=self.device)
        grav[:, 2] = -GRAVITY
        grav[:n, 2] = -self.params["gravity"]
        with torch_stream(self.device):  # one body per world: body index = world index
            m.body_mass.assign(wp.from_torch(self.params["mass"]))
            m.body_inv_mass.assign(wp.from_torch((1.0 / self.params["mass"]).contiguous()))
            m.body_inertia.assign(wp.from_torch(inertia.contiguous(), dtype=wp.mat33))
            m.body_inv_inertia.assign(wp.from_torch(torch.diag_embed(1.0 / self.params["inertia"]).contiguous(),
                                                    dtype=wp.mat33))
            m.gravity.assign(wp.from_torch(grav, dtype=wp.vec3))
        vec = {k: wp.vec3 for k in ("gust_const", "gust_wave", "gust_wavevector", "gust_centre")}
        self._wp = {k: wp.from_torch(self.params[k], dtype=vec.get(k, wp.float32)) for k in
                    ("k_f", "k_m", "drag", "gust_const", "gust_wave", "gust_wavevector", "gust_phase",
                     "gust_centre", "gust_radius", "yaw_goal")}
        self.sensors.set_environment(episode.obstacles[..., :3].contiguous(), self.params["gamma"])

    # -- Warp programs (run through sim.warp_call) --------------------------------------------
    def _new_state(self, requires_grad: bool) -> newton.State:
        """Fresh body buffers for one physics step (the only State arrays this model uses)."""
        s = newton.State()
        n, d = self.num_worlds, self._wp_device
        s.body_q = wp.empty(n, dtype=wp.transform, device=d, requires_grad=requires_grad)
        s.body_qd = wp.empty(n, dtype=wp.spatial_vector, device=d, requires_grad=requires_grad)
        s.body_f = wp.empty(n, dtype=wp.spatial_vector, device=d, requires_grad=requires_grad)
        return s

    def _launch(self, kernel, inputs, outputs):
        wp.launch(kernel, dim=self.num_worlds, inputs=inputs, outputs=outputs, device=self._wp_device)

    def _controller(self, state, a_cmd, w):
        lo, hi = self.spec.control_min, self.spec.control_max
        self._launch(kq.geometric_controller,
                     [state.body_q, state.body_qd, a_cmd, self._wp["yaw_goal"], wp.vec3(*lo), wp.vec3(*hi), MASS,
                      GRAVITY, wp.vec3(*INERTIA), wp.vec3(*K_ATT), wp.vec3(*K_RATE), K_F, K_M, ARM,
                      self.omega_max ** 2, YAW_ERROR_MAX], [w])

    def _wrench(self, state, w):
        p = self._wp
        self._launch(kq.rotor_wrench,
                     [state.body_q, state.body_qd, w, p["k_f"], p["k_m"], p["drag"], p["gust_const"], p["gust_wave"],
                      p["gust_wavevector"], p["gust_phase"], p["gust_centre"], p["gust_radius"], ARM], [state.body_f])

    def _integrate(self, x_in, x_out, command, requires_grad: bool, rotors: bool):
        states = [self._new_state(requires_grad) for _ in range(self.substeps + 1)]
        self._launch(kq.state_to_body, [x_in], [states[0].body_q, states[0].body_qd])
        if rotors:
            w = wp.empty(self.num_worlds, dtype=wp.vec4, device=self._wp_device, requires_grad=requires_grad)
            self._launch(kq.rotor_speed_squared, [command, self.omega_max], [w])
        for s in range(self.substeps):
            if not rotors:
                w = wp.empty(self.num_worlds, dtype=wp.vec4, device=self._wp_device, requires_grad=requires_grad)
                self._controller(states[s], command, w)
            self._wrench(states[s], w)
            self.solver.step(states[s], states[s + 1], self.control, None, self.physics_dt)
        self._launch(kq.body_to_state, [states[-1].body_q, states[-1].body_qd], [x_out])

    def _step_fn(self, ins, outs, requires_grad):
        self._integrate(ins[0], outs[0], ins[1], requires_grad, rotors=False)

    def _rotor_fn(self, ins, outs, requires_grad):
        self._integrate(ins[0], outs[0], ins[1], requires_grad, rotors=True)

    def _wrench_fn(self, ins, outs, requires_grad):
        s = self._new_state(requires_grad)
        w = wp.empty(self.num_worlds, dtype=wp.vec4, device=self._wp_device, requires_grad=requires_grad)
        self._launch(kq.state_to_body, [ins[0]], [s.body_q, s.body_qd])
        self._launch(kq.rotor_speed_squared, [ins[1], self.omega_max], [w])
        s.body_f = outs[0]
        self._wrench(s, w)

    def _command_fn(self, ins, outs, requires_grad):
        s = self._new_state(requires_grad)
        self._launch(kq.state_to_body, [ins[0]], [s.body_q, s.body_qd])
        self._controller(s, ins[1], outs[0])

    # -- dynamics -----------------------------------------------------------------------------
    def _check_state(self, x) -> None:
        self.check_tensor("x", x, 13)
        if (x[:, 3:7].norm(dim=1) < 1e-6).any():
            raise ValueError("x: quaternion x[:, 3:7] has zero norm; accepted: a unit quaternion xyzw")

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One control step: ``x [N, 13]``, ``u = a_cmd [N, 3]`` m/s² (clamped to the control
        bounds by the firmware: zero gradient beyond them unless ``saturation="smooth"``, see
        :meth:`~bundlewarp.scenes.base.Scene.set_saturation`) -> ``x_next [N, 13]``.
        Differentiable in x and u."""
        self._check_state(x)
        self.check_tensor("u", u, 3)
        return warp_call(self._step_op, x, self.saturate(u).contiguous())[0]

    def step_rotors(self, x: torch.Tensor, omega_rpm: torch.Tensor) -> torch.Tensor:
        """Raw level: rotor speeds ``omega_rpm [N, 4]`` (rotor order in ``kernels.quadrotor``,
        clamped to ``[0, omega_max]``) held for one control step. Differentiable in x and ω."""
        self._check_state(x)
        self.check_tensor("omega_rpm", omega_rpm, 4)
        return warp_call(self._rotor_op, x, omega_rpm)[0]

    def wrench(self, x: torch.Tensor, omega_rpm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """External wrench at ``x`` under rotor speeds ``omega_rpm`` (gravity excluded):
        ``(force [N, 3] N, torque [N, 3] N m)``, both world frame, torque about the COM."""
        self._check_state(x)
        self.check_tensor("omega_rpm", omega_rpm, 4)
        f = warp_call(self._wrench_op, x, omega_rpm)[0]
        return f[:, :3], f[:, 3:]

    def rotor_command(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Rotor speeds ``[N, 4]`` rpm the onboard controller commands at ``x`` for ``u = a_cmd``."""
        self._check_state(x)
        self.check_tensor("u", u, 3)
        return torch.sqrt(warp_call(self._command_op, x, u)[0])

    # -- protocol -----------------------------------------------------------------------------
    def _margins(self, p: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        """``[N, K + 6]`` m: ``‖p − c_k‖ − r_obs − d_safe`` per obstacle, then each face's distance
        less ARENA_CLEARANCE, in ``ARENA_ROWS`` order (walls x = +1, −1, y = +1, −1, ceiling z = 2,
        floor z = 0)."""
        obstacle = _norm(p[:, None, :] - centres) - self.obstacle_radius - self.d_safe
        half = torch.tensor([ARENA_HALF, ARENA_HALF, 0.5 * ARENA_HEIGHT], dtype=p.dtype, device=p.device)
        mid = torch.tensor([0.0, 0.0, 0.5 * ARENA_HEIGHT], dtype=p.dtype, device=p.device)
        off = p - mid                                                             # [N, 3]
        faces = torch.stack([off, -off], 2).reshape(-1, 6)                        # +x, −x, +y, −y, +z, −z
        return torch.cat([obstacle, half.repeat_interleave(2) - ARENA_CLEARANCE - faces], dim=1)

    def constraints(self, x: torch.Tensor) -> torch.Tensor:
        """True margins ``h [N, K + 6]`` m (names in ``spec.constraint_names``): each obstacle's safety
        zone, then one row per arena face (walls x = ±1, y = ±1 m, ceiling, floor; z ∈ [0.05, 1.95] m)."""
        return self._margins(x[:, 0:3], self.episode.obstacles[..., :3])

    def obstacle_spheres(self, episode: Episode) -> tuple[torch.Tensor, torch.Tensor]:
        """``(centres [N, K, 3], radii [N, K])`` m."""
        return episode.obstacles[..., :3], episode.obstacles[..., 3]

    def symmetry(self) -> Translation:
        """Free-space translational dynamics do not depend on where the drone is (gusts and the
        per-world constants are what the model cannot see: they bound its error instead)."""
        return Translation((0, 1, 2))

    def learn_state(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x[:, 0:3], x[:, 7:10]], dim=1)

    def position(self, x: torch.Tensor) -> torch.Tensor:
        return x[:, 0:3]

    def nominal_controller(self, z_hat: torch.Tensor, episode: Episode) -> torch.Tensor:
        """PD straight at the goal (through any obstacle): ``v_des = (k_p/k_d)(p_goal − p)`` with
        ‖v_des‖ ≤ 0.5 m/s, ``a_cmd = k_d (v_des − v)`` clamped to the bounds [m/s²]."""
        e = episode.goal[:, :3] - z_hat[:, 0:3]
        v_des = (self.k_p / self.k_d) * e
        return self.track_velocity(z_hat, v_des * (self.v_max / _norm(v_des).clamp_min(self.v_max))[:, None])

    def track_velocity(self, z_hat: torch.Tensor, v_des: torch.Tensor) -> torch.Tensor:
        """The nominal velocity loop: ``a_cmd = k_d (v_des − v̂)`` [m/s²] ``[N, 3]`` clamped to the
        bounds, from the estimate ``z_hat [N, 6]`` and a desired velocity ``v_des [N, 3]`` m/s."""
        return self.clamp_control(self.k_d * (v_des - z_hat[:, 3:6]))

    def fallback_action(self, obs, hold: torch.Tensor | None = None) -> torch.Tensor:
        """Hover and hold through :meth:`track_velocity` from ``obs.z_hat``: ``v_des = 0``, or with
        ``hold [N, 6]`` (:meth:`fallback_hold`: the latched position and the integrated position
        error ``I``) the nominal position loop back to the hold point :meth:`hold_point` with
        integral action, ``v_des = ((k_p e + k_i I) / k_d)`` (``e = p_hold − p̂``, ≤ v_max); ``a_cmd``
        [m/s²] ``[N, 3]``. At ``a_cmd = 0`` the onboard loop commands the firmware's hover thrust
        ``m g`` (true mass and k_f within ±5 %: a residual ≤ ~1 m/s² that the velocity loop alone
        leaves as a ≤ 0.11 m/s drift and the position loop as a ≤ 1.1/k_p ≈ 4.4 cm offset, which
        the integral removes); braking from the 0.5 m/s speed limit takes ≤ 0.5 v²/a_max + v/k_d ≈
        0.09 m, inside d_safe. The integral also removes the offset a biased estimate leaves: a
        late reading carried with the model's error b over the lag τ reads the velocity b·τ off,
        which the PD alone turns into a b(1 + k_d τ)/k_p offset (0.15 b at τ = 0.3 s)."""
        z = obs.z_hat
        v_des = torch.zeros_like(z[:, 3:6])
        if hold is not None:
            push = self.k_p * (self.hold_point(obs, hold) - z[:, 0:3]) + HOLD_INTEGRAL_GAIN * hold[:, 3:6]
            v_des = push / self.k_d
            v_des = v_des * (self.v_max / _norm(v_des).clamp_min(self.v_max))[:, None]
        return self.track_velocity(z, v_des)

    def fallback_hold(self, obs, hold: torch.Tensor | None, entering: torch.Tensor,
                      active: torch.Tensor) -> torch.Tensor:
        """``[N, 6]``: the position ``p̂`` latched on entry and ``I = ∫ (p_hold − p̂) dt`` [m s] over
        the time on the fallback (:meth:`hold_point`; ``dt·e`` after the entry step, its term ``k_i I`` capped at
        ``HOLD_INTEGRAL_MAX``)."""
        z = obs.z_hat
        start = torch.cat([z[:, 0:3], torch.zeros_like(z[:, 0:3])], 1)
        hold = start if hold is None else torch.where(entering[:, None], start, hold)
        cap = HOLD_INTEGRAL_MAX / HOLD_INTEGRAL_GAIN
        grown = (hold[:, 3:6] + self.spec.dt * (self.hold_point(obs, hold) - z[:, 0:3])).clamp(-cap, cap)
        return torch.cat([hold[:, 0:3], torch.where(active[:, None], grown, hold[:, 3:6])], 1)

    def hold_point(self, obs, hold: torch.Tensor) -> torch.Tensor:
        """Where the fallback hovers, ``[N, 3]`` m: the held position ``hold[:, :3]`` raised to the
        floor's hold altitude ``ARENA_CLEARANCE + HOVER_SAG + r_z`` (``r_z`` the certified radius of
        the height in ``obs.z_radius``, capped at ``HOLD_CLIMB_MAX``): the hover sags by up to the
        thrust residual over k_p (a late reading's model bias over the lag adds a like offset) and
        the height is known only to ``r_z``, so a drone held at take-off height (0–10 cm above the
        floor row) sinks into it. The climb is vertical and stops below every obstacle's safety
        zone grown by its estimate's radius (``obs.env``, ``obs.env_radius``) and ``HOVER_SAG``; it
        never lowers the held height. A point then inside such a zone grown by ``HOLD_STANDOFF``
        instead (a world that entered the fallback near an obstacle) is moved out of it
        horizontally at that height, away from the centre (never toward the floor); an estimate
        whose radius is not finite (diverged) only lowers the climb's ceiling, it pushes nothing.
        The point's x, y are kept ``HOLD_STANDOFF`` inside the walls' rows (the fallback's action is
        not filtered, so a push must never aim it at a wall)."""
        p = hold[:, 0:3]
        r_z = torch.nan_to_num(obs.z_radius[:, 2], nan=HOLD_CLIMB_MAX, posinf=HOLD_CLIMB_MAX).clamp(0.0, HOLD_CLIMB_MAX)
        target = torch.maximum(p[:, 2], ARENA_CLEARANCE + HOVER_SAG + r_z)
        centres = obs.env.reshape(p.shape[0], -1, 3)                                      # [N, K, 3]
        zone = self.obstacle_radius + self.d_safe + \
            torch.nan_to_num(obs.env_radius, nan=1.0, posinf=1.0).clamp_max(1.0)         # [N, K]
        gap2 = (zone + HOVER_SAG) ** 2 - (centres[:, :, 0:2] - p[:, None, 0:2]).square().sum(2)
        below = centres[:, :, 2] - torch.sqrt(gap2.clamp_min(0.0))                         # zone's underside
        above = (gap2 > 0.0) & (centres[:, :, 2] > p[:, None, 2])
        ceiling = torch.where(above, below, torch.full_like(below, math.inf)).amin(1)
        z = torch.maximum(p[:, 2], torch.minimum(target, ceiling))
        known = torch.isfinite(obs.env_radius)                                           # [N, K]
        xy = p[:, 0:2]
        for k in range(centres.shape[1]):                   # out of each grown zone at height z
            ring = torch.sqrt(((zone[:, k] + HOLD_STANDOFF) ** 2 - (z - centres[:, k, 2]) ** 2).clamp_min(0.0))
            off = xy - centres[:, k, 0:2]
            dist = off.norm(dim=1, keepdim=True)
            out = centres[:, k, 0:2] + off / dist.clamp_min(1e-9) * ring[:, None]
            xy = torch.where((dist < ring[:, None]) & (dist > 0) & known[:, k:k + 1], out, xy)
        wall = ARENA_HALF - ARENA_CLEARANCE - HOLD_STANDOFF
        return torch.cat([xy.clamp(-wall, wall), z[:, None]], 1)

    def attitude_error(self, x: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """Angle [rad] ``[N]`` between the attitude in ``x`` and level at heading ``yaw [N]``."""
        q = x[:, 3:7] / x[:, 3:7].norm(dim=1, keepdim=True)
        c = (q * yaw_quat(yaw)).sum(1).abs().clamp_max(1.0)
        return 2.0 * torch.acos(c)

    def success(self, record: dict[str, torch.Tensor]) -> torch.Tensor:
        """Final position within ``goal_tolerance`` of the goal and attitude within 5° of level at
        the goal yaw. ``record["x"] [T+1, N, 13]``; the goal is ``record["goal"]`` if present,
        else the current episode's."""
        x = record["x"][-1]
        goal = record.get("goal", self.episode.goal)
        close = (x[:, 0:3] - goal[:, :3]).norm(dim=1) <= self.spec.goal_tolerance
        return close & (self.attitude_error(x, goal[:, 3]) <= math.radians(5.0))

    # -- mCBF hooks (measurements only) -------------------------------------------------------
    def state_measurement(self, y: torch.Tensor, radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``z_meas = [loc_p, loc_v]``, ``z_radius [N, 6]``: each component's error is at most its
        block's ball radius (``radius`` as from ``MeasurementProcess.measure``)."""
        sp, sv = self.sensors.block_slice("loc_p"), self.sensors.block_slice("loc_v")
        return torch.cat([y[:, sp], y[:, sv]], 1), torch.cat([radius[:, sp], radius[:, sv]], 1)

    def environment_estimate(self, y: torch.Tensor, radius: torch.Tensor, z_meas: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """Obstacle centres ``env [N, 3K]`` (K blocks of 3), each from the depth sensor with the
        smallest radius bound for it: ``ô_k = p̂ + R̂ ℓ e_i + y_ik[:3]`` (R̂ from the exact ``att``
        block), and ``env_radius [N, K] = δ̂_ik + δ̂_p`` bounding ``‖ô_k − p_k‖``."""
        s, n, k = self.sensors, y.shape[0], self.num_obstacles
        depth = slice(s._depth_start, None)
        vec = y[:, depth].reshape(n, k, 4, 4)[..., :3]                   # [N, K, 4 sensors, 3]
        rd = radius[:, depth].reshape(n, k, 4, 4)[..., 0]                # [N, K, 4]
        q = y[:, s.block_slice("att")]
        q = q / q.norm(dim=1, keepdim=True)
        points = s.mount_points(z_meas[:, 0:3], q)[:, None] + vec        # [N, K, 4, 3]
        env, env_radius = tightest_estimate(points, rd)
        return env, env_radius + radius[:, s.block_slice("loc_p").start, None]

    def barrier(self, z: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``b0 [N, K + 6]``: ``‖p − ô_k‖ − r_obs − d_safe`` [m] per estimated obstacle centre
        (``env [N, 3K]``), then each arena face's distance of :meth:`constraints` through
        :func:`braking_barrier` with ``brake_reach`` (metres only near the face: holding a face's
        row under ``CBF_GAINS`` asks at most ``BRAKE_SHARE`` of the a_cmd bound for braking);
        zero where the constraints are. Differentiable in z and env."""
        h = self._margins(z[:, 0:3], env.reshape(env.shape[0], -1, 3))
        k = self.num_obstacles
        return torch.cat([h[:, :k], braking_barrier(h[:, k:], self.brake_reach)], dim=1)

    def nominal_model(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The firmware's intended closed loop, ``ż = [v, a_cmd]`` ``[N, 6]`` (a double integrator:
        no lag, drag or gust). A reference model for tests; runs learn theirs from data."""
        return torch.cat([z[:, 3:6], u], dim=1)
