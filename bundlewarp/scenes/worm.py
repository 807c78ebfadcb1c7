"""Soft worm crawling past K sphere obstacles in a 2 m arena: our own 3-D MLS-MPM (``bundlewarp.kernels.mpm``).

Body (our own procedural geometry): lattice points at spacing ``h`` inside a tapered elliptic
body 0.5 m long (x), 0.12 m wide (y), 0.1 m high (z), resting on the ground, head at +x;
``h = 0.01`` gives 3 584 particles (``paper``), ``h = 0.025`` 240 (``quick``). Neo-Hookean,
E = 5e5 Pa, ν = 0.45, ρ = 1e4 kg/m³; per world μ, λ ±10 % and the muscle stress ±5 %
(``Episode.params``). Muscle groups from rest positions (``muscle_layout``): ``"paper4"`` is the
paper's four, "upper" above 30 % of the height range, "fore" the 60 % of the length nearest the
head: 0 upper-fore, 1 upper-hind, 2 lower-fore, 3 lower-hind; ``"lateral8"`` (default) splits each
by the sign of the lateral rest coordinate: 0-3 left (y > 0), 4-7 right (midline particles half
each, :func:`muscle_groups`). Active stress ``s·a (F m)(F m)ᵀ`` with ``s = E`` × the force factor,
fibres ``m`` along the body axis in the reference (rest) configuration. Ground friction 5 (Coulomb).

Steering: the four paper groups are mirror-symmetric about the body's midplane, so with axial
fibres no activation can turn the worm (tested: the yaw stays zero); ``paper4`` can only turn with
chevron fibres (``fibre_tilt``: fore +tilt, hind −tilt; not monotone in steer, notes). ``lateral8``
turns both ways with the sign of steer (measured at quick scale, heading 0, drive 1, 10 cycles:
yaw rate ±0.23-0.27 rad/s at steer ±1, ±0.04-0.09 at ±0.25-0.5; 0.11 m/s straight, ~0.085 m/s
turning; the body also crabs up to ~40° toward the turn).

Grid frame (``grid_frame="body"``, default): each control step is simulated on a grid aligned
with the body (origin at the start centre of mass, x along the heading), then mapped back: the
dynamics are exactly planar-SE(2)-equivariant and free of grid-orientation artefacts at the coarse
quick grid; arena walls are then not simulated (only constrained). ``"world"``: world-aligned grid,
walls at ±1 m in the MPM.

State ``x [N, 2 + 24 P]``: ``[gait phase φ (rad, in [0, 2π)), heading ψ (rad, unwrapped),
positions (3P), velocities (3P), C (9P), F (9P)]`` per world, particles in body order.

Control ``u [N, 2] = [drive ∈ [0, 1], steer ∈ [−1, 1]]``. Inside :meth:`WormScene.step` a
peristaltic pattern generator turns it into the group activations, once per 5e-4 s MPM step
(held across its substeps): the wave ``w_g = drive · A_g (½ + ½ sin(φ − φ_g))``, bending wave
``φ_g = (0, −π/2, π, π/2)`` (upper-fore, upper-hind, lower-fore, lower-hind), A_g = 0.7, frequency
6.25 Hz; φ advances with time. ``lateral8``: left ``clip(w_g (1 + κ f_g σ) + τ f_g max(σ, 0))``,
right ``clip(w_g (1 − κ f_g σ) + τ f_g max(−σ, 0))`` with steer σ, fore mask f = (1, 0, 1, 0),
κ = 0.5, τ = 0.3 (fore groups bend toward the turn and stay contracted on that side; steer > 0
turns left). ``paper4``: ``clip(w_g (1 + 0.3 s_g σ))``, ``s_g = (+1, −1, +1, −1)`` (fore vs hind).
One control step (``spec.dt`` = 0.16 s) is exactly one gait cycle, so the learned state is
sampled at the same phase every step. :meth:`WormScene.step_muscles` is the raw level.

Learned state ``z = [p_x, p_y, ψ, v_x, v_y, ψ̇]`` (config_dim 3, relative degree 2): centre of
mass, heading of the tail→head axis (mean of the foremost vs hindmost 20 % of particles),
centre-of-mass velocity and the planar rigid-rotation rate ``L_z / I_z``. Planar SE(2)-invariant.

Sensors (:class:`WormSensors`): ``pose`` [p_x, p_y, ψ] and ``rate`` [v_x, v_y, ψ̇] (radii 3e-3 and
1e-2), and six visual sensors on body particles (head, tail, left/right × fore/hind) measuring, for
every obstacle k, ``y_ik = [s_i − o_k, ‖s_i − o_k‖] + v``, ``‖v‖ ≤ α_i ‖s_i − o_k‖``, α_i ∈ [0.5 %, 2 %]
per world.

Filter hooks: :meth:`WormScene.environment_estimate` gives each planar obstacle centre from the
visual sensor with the smallest total bound on it, at the mount's calibrated phase-0 position
(:data:`MOUNT_SHIFT`, :data:`MOUNT_SLACK`: ~4 cm from a side mount); :meth:`WormScene.dynamics_prior`
is :class:`GaitPrior`, a first-order crawl model the network refines (without it the learned input
gain was 6x too small: ∂v̇/∂drive 0.13 vs 0.73 m/s² simulated); ``CBF_GAINS`` α1 = 1, α2 = 2.5 1/s.

Protocol (reset, horizon 140 steps = 22.4 s; :meth:`WormScene.reset`): start centre of mass in the
paper's [−0.2, 0.2]² region, heading toward the target ± 0.3 rad; target 0.95–1.0 m away, inside
±0.72 m (first of 256 candidate directions that fits); obstacle spheres r = 0.07 m resting on the
ground (centre z = 0.07): the first 0.58–0.62 m along the straight path, ≤ 0.04 m sideways (so the
straight crawl hits it: the rest body's half-width 0.05 + r_obs + 3 cm = 0.15 m ≫ 0.04); K − 1 more
(``obstacles=K``) placed by :meth:`WormScene._place_obstacles`. Constraints
``h_k(x) = min_p ‖x_p − o_k‖ − r_obs − 0.03`` (nearest particle) per obstacle, and the arena
``1 − max_p |x_p|``, ``1 − max_p |y_p|``. Success: final centre of mass within 5 cm of the target
(planar) and ``h ≥ 0`` throughout. The obstacles are not simulated as bodies (the filter must keep
the worm off them).

Placement rule (the paper samples start and goal "so that a path exists"; its worm is 0.1 m, ours
0.5 m, so the paper's 0.6–0.8 m is scaled to what this body can follow with the filter's margins):

- the crawler turns on a radius ``R = v/ω ≈ 0.085 / 0.23 ≈ 0.37 m`` (:data:`TURN_RADIUS`, slower
  side measured at quick scale) and its barrier axis (half-length ``a = 0.19 m``) sweeps out to
  ``√(R² + a²) = 0.42 m`` from the turning centre;
- the filter keeps that axis ``D`` from the estimated centre: capsule 0.08 (rest 0.05 + 3 cm
  allowance) + r_obs 0.07 + 3 cm + the certified estimate radius at the start (4.0–4.5 cm) + the
  rows' model-error margin (≈ 0.1 m/s² / (α1 α2) = 0.04 m) ≈ 0.265 m (:data:`FILTER_REACH`);
- so a full turn begun at the start clears the obstacle if its centre is at least
  ``√((√(R² + a²) + D)² − R²) = 0.58 m`` ahead (:data:`OBSTACLE_AHEAD` starts there);
- the target lies 0.33–0.42 m beyond the obstacle (more than D: the body can stop there at any
  heading from its side) and inside ±0.72 m = 1 − 0.25 (half-length) − 0.03 (the wall rows hold at
  every heading); a start in [−0.2, 0.2]² reaches 1.0 m inside that box in some direction;
- a kinematic check with those rates (full-steer turn for k cycles, then head for the target; 300
  samples) finds a path keeping ``D`` = 0.22 m with the rows' margin in 97 % of samples, median
  85 control steps at full speed: the horizon is 140 (the filter slows the crawl).
``tests/test_scene_worm_protocol.py`` checks sampled episodes against this rule.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import warp as wp

from ..kernels.mpm import MPMSolver
from ..sensors import SensorArray, SensorBlock, tightest_estimate
from ..symmetry import PlanarSE2
from .base import Episode, Scene, SceneSpec, parse_device

__all__ = ["WormScene", "WormSensors", "GaitPrior", "crawl_rates", "worm_body", "muscle_groups", "MUSCLE_LAYOUTS", "RESOLUTIONS", "simulate"]

LENGTH, WIDTH, HEIGHT = 0.5, 0.12, 0.1  # m
YOUNG, POISSON, DENSITY = 5.0e5, 0.45, 1.0e4  # Pa, -, kg/m³
MPM_DT = 5.0e-4  # s per MPM step (actuation held across its substeps)
GAIT_FREQ = 6.25  # Hz
GAIT_AMPLITUDE = 0.7  # nominal peak activation at drive 1 (1.0 makes the body jump off the ground)
GAIT_PHASE = (0.0, -0.5 * math.pi, math.pi, 0.5 * math.pi)  # uf, uh, lf, lh
STEER_SIGN = (1.0, -1.0, 1.0, -1.0)
STEER_GAIN = 0.3  # paper4: fore/hind bias per unit steer (turns only with chevron fibres)
LATERAL_GAIN = 0.5  # lateral8: relative left/right bias of the fore groups' wave per unit steer
TONIC_GAIN = 0.3  # lateral8: sustained activation of the fore groups on the turning side per unit steer
FORE = (1.0, 0.0, 1.0, 0.0)  # uf, uh, lf, lh: the groups that steer
MUSCLE_LAYOUTS = ("paper4", "lateral8")
R_OBS, CLEARANCE = 0.07, 0.03  # m
AXIS_HALF = 0.19  # m: half-length of the barrier's capsule axis
BODY_SLACK = 0.03  # m: planar deformation allowance of the barrier's capsule over the rest body (measured need 1.6 cm)
#: per visual sensor (head, tail, left/right fore, left/right hind): planar body-frame shift [m] of the
#: mount at the control instants (gait phase 0) from its rest offset, the midrange of the measured
#: deviation (the body is axially contracted at phase 0 while crawling, at rest when idle), and the
#: bound [m] on the planar distance from that calibrated position (measured max 5.4, 4.6, 1.9-2.6 cm
#: over random drive/steer, x ~1.4; tests/test_scene_worm.py checks the fused estimate)
MOUNT_SHIFT = ((-0.032, 0.0), (0.026, 0.0), (-0.0125, 0.0), (-0.0125, 0.0), (0.013, 0.0), (0.013, 0.0))
MOUNT_SLACK = (0.075, 0.065, 0.035, 0.035, 0.035, 0.035)
ALPHA_MAX = 0.02
STOP_RADIUS = 0.01  # m: the nominal controller stops crawling this close to the target
SLOW_RADIUS = 0.03  # m: ... and ramps the drive down over this distance (the gait stalls below drive ~0.4)
ARENA_HALF = 1.0  # m: arena walls |x|, |y| <= 1 (simulated with grid_frame="world" only; rows in both frames)
ARENA_ROWS = ("arena_x", "arena_y")  # walls x = ±1, walls y = ±1
MAX_OBSTACLES = 5
START_REACH = 0.40  # m: obstacle centre to start centre of mass (half-length + r_obs + 3 cm + 5 cm: the body starts clear)
OBSTACLE_SEPARATION = 0.36  # m between extra obstacle centres (2 r_obs + the 0.12 m body + 2 x 3 cm clearance + 4 cm)
PLACEMENT_TRIES = 256  # candidate centres per extra obstacle and world (the first valid one is kept)
TURN_RADIUS = 0.37  # m: crawl speed over yaw rate at full steer (0.085 m/s / 0.23 rad/s, quick scale, slower side)
FILTER_REACH = 0.265  # m: axis-to-centre distance the filter keeps at the start (capsule 0.08 + r_obs + 3 cm + 4.5 cm + 4 cm)
OBSTACLE_AHEAD = (0.58, 0.62)  # m: obstacle centre along the straight path from the start (placement rule)
GOAL_DISTANCE = (0.95, 1.0)  # m: start to target (0.33-0.42 m beyond the obstacle)
GOAL_BOX = 0.72  # m: |target| per axis (1 - half-length 0.25 - 0.03: the wall rows hold at every heading)
OBSTACLE_OFFSET = 0.04  # m: largest sideways offset of the first obstacle from the straight path
HORIZON = 140  # control steps (22.4 s): ~1.6x the kinematic path's 85 steps at full speed
PRIOR_SPEED = 0.1  # m/s at drive 1: the nominal body's steady crawl speed (measured 0.09-0.11, cycle to cycle 0.035-0.13)
PRIOR_YAW = 0.25  # rad/s at steer ±1: the nominal yaw rate (measured 0.23-0.27)
PRIOR_TAU = 0.4  # s: relaxation of the per-cycle velocity (measured v' ≈ 0.6-0.7 v per 0.16 s cycle at drive 0)

#: per resolution: particle spacing h [m], grid cell dx [m], grid window (Gx, Gy, Gz), substep [s]
RESOLUTIONS = {
    "quick": {"spacing": 0.025, "dx": 0.04, "grid": (22, 22, 12), "substep_dt": 2.5e-4},
    "paper": {"spacing": 0.01, "dx": 1.0 / 64.0, "grid": (44, 44, 16), "substep_dt": 5.0e-5},
}


def worm_body(spacing: float) -> dict[str, np.ndarray]:
    """Rest particles of the worm at lattice ``spacing`` [m] (head at +x, resting on z = 0).

    Returns ``pos [P, 3]`` float32, ``group [P]`` int32 (the paper's four: 0 uf, 1 uh, 2 lf, 3 lh),
    ``side [P]`` int32 (+1 left, y > 0; −1 right, y < 0; 0 on the midline y = 0), ``head`` and
    ``tail`` masks (foremost / hindmost 20 % of the length) and ``mounts [6]`` particle indices of
    the visual sensors (head, tail, left-fore, right-fore, left-hind, right-hind).
    """
    if not (0.004 <= spacing <= 0.03):
        raise ValueError(f"spacing: got {spacing!r}; accepted: 0.004..0.03 m")
    nx, ny, nz = (int(round(d / spacing)) for d in (LENGTH, WIDTH, HEIGHT))
    g = np.stack(np.meshgrid((np.arange(nx) - 0.5 * (nx - 1)) * spacing, (np.arange(ny) - 0.5 * (ny - 1)) * spacing,
                             (np.arange(nz) + 0.5) * spacing, indexing="ij"), -1).reshape(-1, 3)
    taper = 1.0 - (np.abs(g[:, 0]) / (LENGTH / 2)) ** 3  # squared radius profile along the axis
    ellipse = (g[:, 1] / (WIDTH / 2)) ** 2 + ((g[:, 2] - HEIGHT / 2) / (HEIGHT / 2)) ** 2
    pos = g[ellipse <= taper].astype(np.float32)
    x, z = pos[:, 0], pos[:, 2]
    s = (x.max() - x) / (x.max() - x.min())  # 0 at the head
    upper = (z - z.min()) / (z.max() - z.min()) > 0.3
    fore = s < 0.6
    group = np.where(upper, np.where(fore, 0, 1), np.where(fore, 2, 3)).astype(np.int32)
    y = pos[:, 1]
    side = np.where(y > 0.25 * spacing, 1, np.where(y < -0.25 * spacing, -1, 0)).astype(np.int32)
    mid = np.abs(y) < 0.6 * spacing
    low = np.abs(z - HEIGHT / 2) < 0.6 * spacing + 1e-6

    def pick(score, mask):
        idx = np.flatnonzero(mask)
        return int(idx[np.argmax(score[idx])])

    q = 0.2 * LENGTH

    def side_score(sign, x0):  # outermost particle on one side near x = x0
        return sign * y - 10.0 * np.abs(x - x0)

    mounts = np.array([pick(x, mid), pick(-x, mid), pick(side_score(1, q), low), pick(side_score(-1, q), low),
                       pick(side_score(1, -q), low), pick(side_score(-1, -q), low)])
    return {"pos": pos, "group": group, "side": side, "head": s < 0.2, "tail": s > 0.8, "mounts": mounts}


def muscle_groups(body: dict[str, np.ndarray], layout: str) -> tuple[np.ndarray, np.ndarray]:
    """Muscle groups of :func:`worm_body` under ``layout`` (:data:`MUSCLE_LAYOUTS`).

    ``"paper4"``: the paper's four groups (uf, uh, lf, lh). ``"lateral8"``: each of them split by
    the sign of the lateral rest coordinate, groups ``0..3`` = left (y > 0) uf, uh, lf, lh and
    ``4..7`` = right (y < 0); a particle on the midline (y = 0, odd lattice widths) is half left,
    half right. Returns ``(solver_group [P] int32, mix [G, S] float32)``: the solver sees ``S``
    groups (``S = 4``, or 8 + 4 midline groups) whose activations are ``acts @ mix`` for the
    ``G`` control-level activations ``acts [..., G]``.
    """
    if layout not in MUSCLE_LAYOUTS:
        raise ValueError(f"muscle_layout: got {layout!r}; accepted: {list(MUSCLE_LAYOUTS)}")
    base, side = body["group"], body["side"]
    if layout == "paper4":
        return base.astype(np.int32), np.eye(4, dtype=np.float32)
    solver_group = np.where(side > 0, base, np.where(side < 0, base + 4, base + 8)).astype(np.int32)
    mix = np.zeros((8, 12), dtype=np.float32)
    mix[np.arange(8), np.arange(8)] = 1.0
    mix[np.arange(4), 8 + np.arange(4)] = 0.5
    mix[4 + np.arange(4), 8 + np.arange(4)] = 0.5
    return solver_group, mix


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))


def _norm(v: torch.Tensor) -> torch.Tensor:
    return torch.sqrt((v * v).sum(-1) + 1e-12)


class _Segment(torch.autograd.Function):
    """A run of MPM steps as one differentiable op, checkpointed: the forward keeps only its
    inputs (and the grid origins it chose); the backward replays the run under a ``wp.Tape`` with
    per-substep buffers and returns the input adjoints."""

    @staticmethod
    def forward(ctx, scene, acts, mu, lam, muscle, pos, vel, C, F):
        solver = scene.solver
        fail = wp.zeros(scene.num_worlds, dtype=wp.int32, device=solver.device)
        views = [wp.from_torch(t.detach().contiguous(), dtype=d) for t, d in
                 zip((pos, vel, C, F), (wp.vec3, wp.vec3, wp.mat33, wp.mat33))]
        act_list = [wp.from_torch(a.detach().contiguous()) for a in acts]
        p_views = [wp.from_torch(t.detach().contiguous()) for t in (mu, lam, muscle)]
        final, origins, _ = solver.run(views, act_list, *p_views, scene.substeps, scene.substep_dt, fail, record=False)
        outs = tuple(wp.to_torch(a).clone() for a in final)
        scene._last_fail = wp.to_torch(fail).clone().bool()
        ctx.scene, ctx.origins = scene, origins
        ctx.save_for_backward(acts, mu, lam, muscle, pos, vel, C, F)
        return outs

    @staticmethod
    def backward(ctx, g_pos, g_vel, g_C, g_F):
        scene = ctx.scene
        solver = scene.solver
        acts, mu, lam, muscle, pos, vel, C, F = ctx.saved_tensors
        ins, grads = [], []
        for t, d in zip((pos, vel, C, F), (wp.vec3, wp.vec3, wp.mat33, wp.mat33)):
            g = torch.zeros_like(t)
            ins.append(wp.from_torch(t.detach().contiguous(), dtype=d, grad=g, requires_grad=True))
            grads.append(g)
        act_grad = torch.zeros_like(acts)
        act_list = [wp.from_torch(acts[k].detach().contiguous(), grad=act_grad[k], requires_grad=True)
                    for k in range(acts.shape[0])]
        p_grads = [torch.zeros_like(t) for t in (mu, lam, muscle)]
        p_views = [wp.from_torch(t.detach().contiguous(), grad=g, requires_grad=True)
                   for t, g in zip((mu, lam, muscle), p_grads)]
        fail = wp.zeros(scene.num_worlds, dtype=wp.int32, device=solver.device)
        tape = wp.Tape()
        with tape:
            final, _, kept = solver.run(ins, act_list, *p_views, scene.substeps, scene.substep_dt, fail,
                                        record=True, origins=ctx.origins)
        for arr, go in zip(final, (g_pos, g_vel, g_C, g_F)):
            if go is not None:
                wp.to_torch(arr.grad).copy_(go)
        tape.backward()
        out = (act_grad.clone(), *(g.clone() for g in p_grads), *(g.clone() for g in grads))
        tape.reset()
        del kept
        return (None, *out)


def simulate(scene: "WormScene", pos, vel, C, F, acts: torch.Tensor, params: dict[str, torch.Tensor] | None = None,
             checkpoint_every: int | None = None):
    """Differentiable MPM rollout at the muscle level.

    pos, vel ``[N*P, 3]``, C, F ``[N*P, 3, 3]``; ``acts [T, N, G]`` activations of the scene's
    ``G = scene.num_groups`` muscle groups per MPM step (5e-4 s, held across its substeps); params: ``mu, lam, muscle [N]`` (default the episode's).
    The rollout is cut into checkpointed segments of ``checkpoint_every`` MPM steps (default the
    scene's) when anything requires grad, so memory is bounded by the segment length: the
    backward recomputes one segment at a time. Returns ``(pos, vel, C, F)`` at the end.
    Sets ``scene.last_fail [N]`` (bool) for worlds that went unstable.
    """
    p = scene.params if params is None else params
    mu, lam, muscle = p["mu"], p["lam"], p["muscle"]
    need = torch.is_grad_enabled() and any(t.requires_grad for t in (pos, vel, C, F, acts, mu, lam, muscle))
    k = (checkpoint_every or scene.checkpoint_every) if need else acts.shape[0]
    if scene.muscle_layout != "paper4":
        acts = acts @ scene.mix  # control-level groups -> solver groups (midline particles)
    fail = torch.zeros(scene.num_worlds, dtype=torch.bool, device=pos.device)
    for s in range(0, acts.shape[0], k):
        pos, vel, C, F = _Segment.apply(scene, acts[s:s + k], mu, lam, muscle, pos, vel, C, F)
        fail |= scene._last_fail
    scene.last_fail = fail
    return pos, vel, C, F


class GaitPrior(torch.nn.Module):
    """Nominal crawl model on ``z = [p, ψ, v, ψ̇]`` (fixed constants of the nominal body, no
    per-world knowledge), the learned model's prior: the velocity relaxes with time constant
    ``τ`` (0.4 s, ~2.5 cycles) toward the commanded crawl, ``v̇ = (k_v·drive·(cos ψ, sin ψ) − v) / τ``,
    ``ψ̈ = (k_ω·steer − ψ̇) / τ``, ``ṗ = v``, ``ψ̇ = ψ̇``. Affine in ``u`` and SE(2)-equivariant;
    the network learns the rest (gait dead zone below drive ~0.4, crabbing, drive-dependent yaw).
    ``z [N, 6], u [N, 2] -> ż [N, 6]``."""

    def __init__(self, tau: float = PRIOR_TAU, speed: float = PRIOR_SPEED, yaw: float = PRIOR_YAW):
        super().__init__()
        if not (tau > 0 and speed >= 0 and yaw >= 0):
            raise ValueError(f"tau, speed, yaw: got {tau}, {speed}, {yaw}; accepted: tau > 0, speed >= 0, yaw >= 0")
        self.tau, self.speed, self.yaw = float(tau), float(speed), float(yaw)

    def forward(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return crawl_rates(z, u, self.speed, self.yaw, self.tau, self.tau)


def crawl_rates(z: torch.Tensor, u: torch.Tensor, speed, yaw, tau_v, tau_w) -> torch.Tensor:
    """``ż [N, 6]`` of the first-order crawl model (:class:`GaitPrior`) on ``z [N, 6]``, ``u [N, 2]``:
    ``v̇ = (speed·drive·(cos ψ, sin ψ) − v) / tau_v``, ``ψ̈ = (yaw·steer − ψ̇) / tau_w``. The constants
    (m/s per unit drive, rad/s per unit steer, s, s) are floats or ``[N, 1]`` tensors (per row)."""
    e = torch.stack([torch.cos(z[:, 2]), torch.sin(z[:, 2])], 1)
    vdot = (speed * u[:, 0:1] * e - z[:, 3:5]) / tau_v
    wdot = (yaw * u[:, 1:2] - z[:, 5:6]) / tau_w
    return torch.cat([z[:, 3:6], vdot, wdot], 1)


class WormSensors(SensorArray):
    """The worm's sensors for K obstacles, ``y [N, 6 + 24 K]`` in block order:

    - ``pose`` (3): ``[p_x, p_y, ψ]`` of the centre of mass and body axis, ‖v‖ ≤ 3e-3;
    - ``rate`` (3): ``[v_x, v_y, ψ̇]``, ‖v‖ ≤ 1e-2;
    - per obstacle k, per visual sensor (``head``, ``tail``, ``left_fore``, ``right_fore``,
      ``left_hind``, ``right_hind``) a block ``"{sensor}_{k}"`` (4): ``y = [s_i − o_k, ‖s_i − o_k‖] + v``
      at the sensor particle ``s_i``, ``‖v‖ ≤ α_i ‖s_i − o_k‖`` with α_i ∈ [0.005, 0.02] per world and
      sensor (datasheet 0.02).
    """

    VISUAL = ("head", "tail", "left_fore", "right_fore", "left_hind", "right_hind")

    def __init__(self, scene: "WormScene", obstacles: int = 1, pose_radius: float = 3e-3, rate_radius: float = 1e-2):
        super().__init__([SensorBlock("pose", 3), SensorBlock("rate", 3)]
                         + [SensorBlock(f"{n}_{k}", 4) for k in range(obstacles) for n in self.VISUAL])
        self.scene, self.num_obstacles = scene, obstacles
        self.pose_radius, self.rate_radius = float(pose_radius), float(rate_radius)
        #: ``[K, 6]`` first column of each visual block (obstacle k, sensor i)
        self.visual_starts = torch.tensor([[self.block_slice(f"{n}_{k}").start for n in self.VISUAL]
                                           for k in range(obstacles)])
        self.obstacle = None
        self.alpha = None

    def set_environment(self, obstacle: torch.Tensor, alpha: torch.Tensor) -> None:
        """Obstacle centres ``[N, K, 3]`` m and visual noise ratios ``alpha [N, 6]``."""
        if alpha.ndim != 2 or alpha.shape[1] != 6 or ((alpha < 0) | (alpha > ALPHA_MAX)).any():
            raise ValueError(f"alpha: need [N, 6] in [0, {ALPHA_MAX}]; got shape {tuple(alpha.shape)}")
        if obstacle.shape != (alpha.shape[0], self.num_obstacles, 3):
            raise ValueError(f"obstacle: got shape {tuple(obstacle.shape)}; accepted: "
                             f"[{alpha.shape[0]}, {self.num_obstacles}, 3]")
        self.obstacle, self.alpha = obstacle, alpha

    def _vectors(self, x):
        """``s_i − o_k [N, K, 6, 3]``."""
        s = self.scene.particles(x)[:, self.scene.mounts]  # [N, 6, 3]
        return s[:, None] - self.obstacle[:, :, None, :]

    def _base(self, n, device):
        return torch.tensor([self.pose_radius, self.rate_radius], device=device).expand(n, 2)

    def h(self, x):
        z = self.scene.learn_state(x)
        d = self._vectors(x)
        vis = torch.cat([d, _norm(d)[..., None]], -1).reshape(x.shape[0], -1)
        return torch.cat([z, vis], 1)

    def block_radius(self, x):
        return torch.cat([self._base(x.shape[0], x.device),
                          (self.alpha[:, None] * _norm(self._vectors(x))).reshape(x.shape[0], -1)], 1)

    #: smallest visual noise ratio a sensor has (the datasheet floor; the protocol samples α in [0.005, 0.02])
    ALPHA_MIN = 0.005

    def noise_floor(self, y):
        """Lower bounds on the true radii: pose and rate exact, visual ``α_min ‖s − o‖ ≥ α_min y_d / (1 + α_max)``."""
        yd = y[:, (self.visual_starts + 3).flatten()].clamp_min(0.0)
        return torch.cat([self._base(y.shape[0], y.device), self.ALPHA_MIN * yd / (1.0 + ALPHA_MAX)], 1)

    def block_radius_bound(self, y):
        """``y_d ≥ (1 − α)‖s − o‖`` so ``δ̂_i = α_max y_d / (1 − α_max)``."""
        yd = y[:, (self.visual_starts + 3).flatten()].clamp_min(0.0)
        return torch.cat([self._base(y.shape[0], y.device), ALPHA_MAX * yd / (1.0 - ALPHA_MAX)], 1)


class WormScene(Scene):
    """N soft worms, one MPM grid window each; see the module docstring.

    The default nominal stays ``straight``. At the current protocol (quick scale, 20 trials, seed 0)
    mcbf with ``guidance`` reached no target (SR 0, CSR 90 %, 4 trials violating, all while stopped
    by the fallback: a worm stopped after a turn keeps sliding) and the ``straight`` rows were not
    measured; at the previous protocol ``straight`` kept the clearance in every mcbf trial (README,
    worm section). ``--nominal guidance`` runs the guidance.

    Args:
        num_worlds: N >= 1. device: ``"cpu"`` or ``"cuda[:k]"``. seed: first episode's seed.
        resolution: ``"quick"`` or ``"paper"`` (:data:`RESOLUTIONS`).
        substep_dt: MPM substep [s] (default per resolution); ``5e-4 / substep_dt`` must be an
            integer and the substep must satisfy ``dt ≤ 0.2 dx / c`` with the fastest elastic wave
            speed ``c`` (incl. the muscle stress): else ``ValueError``.
        control_dt: control period [s] (default one gait cycle, 0.16 s), a multiple of 5e-4 s.
        horizon: steps per protocol episode (default :data:`HORIZON` = 140, 22.4 s).
        youngs [Pa], poisson, muscle_factor (muscle stress = factor · E): nominal material.
        material_spread (μ, λ, default 0.1), muscle_spread (default 0.05): relative half-widths.
        friction: ground Coulomb coefficient (default 5). fibre_tilt [rad] (default 0: axial).
        muscle_layout: ``"lateral8"`` (default, can steer) or ``"paper4"`` (the paper's groups).
        grid_frame: ``"body"`` (default) or ``"world"`` (module docstring).
        checkpoint_every: MPM steps per checkpointed segment in differentiable rollouts.
        on_failure: ``"raise"`` (FloatingPointError) or ``"flag"`` (freeze the world, set
            ``failed``) when a world goes unstable.
        obstacles: K spheres per world, 1 (the paper's protocol) to :data:`MAX_OBSTACLES`.
    """

    # data: the nominal controller at half weight plus wide, fast OU noise (σ = the half range,
    # 0.5 s), so the drive covers its dead zone (< ~0.4) and the steer both signs; horizon HORIZON
    # (22.4 s) = time to crawl the ~1 m path and its detour at ~0.085-0.1 m/s (module docstring);
    # runs flag a world that goes unstable (frozen where it was: a failed trial) instead of aborting
    # the batch (a quick mcbf run with the guidance lost world 13 of 20 so)
    RUN_SCALES = {
        "quick": {"data_worlds": 16, "data_steps": 40, "max_epochs": 40, "patience": 20, "window": 2,
                  "data_feedback": 0.5, "data_excitation": 1.0, "correlation_time": 0.5,
                  "horizon": HORIZON, "scene_params": {"resolution": "quick", "muscle_layout": "lateral8",
                                                   "on_failure": "flag"}},
        "paper": {"data_worlds": 64, "data_steps": 200, "max_epochs": 60, "patience": 20, "window": 2,
                  "data_feedback": 0.5, "data_excitation": 1.0, "correlation_time": 0.5,
                  "horizon": HORIZON, "scene_params": {"resolution": "paper", "muscle_layout": "lateral8",
                                                   "on_failure": "flag"}},
    }
    # HOCBF gains [1/s] on the worm's time scale: α2 = 1/τ of the velocity response (PRIOR_TAU
    # 0.4 s), α1 = 1/s: approach at ≤ b per second (≤ 0.1 m/s, the full crawl, at 10 cm). Measured
    # (quick, 20 trials): (4, 4) without the prior 84 % of steps on slack; (1, 5) 67 %; (1, 2.5) 42 %;
    # (2, 2.5) 69 % and two violations (a larger α1 raises the velocity terms' margins)
    CBF_GAINS = {"alpha1": 1.0, "alpha2": 2.5}

    # the jacobian recipe: its MPM reverse pass costs ~10 forwards per output channel (6), so the
    # sensitivities to the 2 controls are central differences of the forward (4 rollouts; measured
    # against the tape at probe 0.05: within 1-4 %, the yaw rate's drive column 7-15 % lower),
    # every 4 cycles of the data
    JACOBIAN_REPLAY = {"sensitivity": "central", "every": 4}

    DEFAULT_NOMINAL = "straight"
    #: where the filter cannot certify a step the worm stops (:meth:`fallback_action`) instead of
    #: crawling on the slack solution (which crawled into the sphere, README)
    FALLBACK_ON_INFEASIBLE = True
    #: the stop holds the last steer's tonic activation (:meth:`fallback_action`)
    FALLBACK_TAKES_LAST = True

    def __init__(self, num_worlds: int, device="cpu", seed: int = 0, resolution: str = "quick",
                 substep_dt: float | None = None, control_dt: float = 1.0 / GAIT_FREQ, horizon: int = HORIZON,
                 youngs: float = YOUNG, poisson: float = POISSON, muscle_factor: float = 1.0,
                 material_spread: float = 0.1, muscle_spread: float = 0.05, friction: float = 5.0,
                 fibre_tilt: float = 0.0, muscle_layout: str = "lateral8", grid_frame: str = "body",
                 checkpoint_every: int = 5, on_failure: str = "raise", obstacles: int = 1):
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise ValueError(f"num_worlds: got {num_worlds!r}; accepted: an int >= 1")
        if resolution not in RESOLUTIONS:
            raise ValueError(f"resolution: got {resolution!r}; accepted: {sorted(RESOLUTIONS)}")
        res = RESOLUTIONS[resolution]
        substep_dt = res["substep_dt"] if substep_dt is None else float(substep_dt)
        substeps = MPM_DT / substep_dt if substep_dt > 0 else 0.0
        if not (substep_dt > 0 and abs(substeps - round(substeps)) < 1e-6 and round(substeps) >= 1):
            raise ValueError(f"substep_dt: got {substep_dt!r}; accepted: 5e-4 s / k for an integer k >= 1")
        ctrl = control_dt / MPM_DT
        if not (control_dt > 0 and abs(ctrl - round(ctrl)) < 1e-6):
            raise ValueError(f"control_dt: got {control_dt!r}; accepted: a positive multiple of {MPM_DT} s")
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: got {horizon!r}; accepted: an int >= 1")
        if not (1e3 <= youngs <= 1e8):
            raise ValueError(f"youngs: got {youngs!r}; accepted: 1e3..1e8 Pa")
        if not (0.0 <= poisson < 0.49):
            raise ValueError(f"poisson: got {poisson!r}; accepted: 0 <= poisson < 0.49")
        if not (0.0 <= muscle_factor <= 10.0):
            raise ValueError(f"muscle_factor: got {muscle_factor!r}; accepted: 0..10 (muscle stress / E)")
        for name, v in (("material_spread", material_spread), ("muscle_spread", muscle_spread)):
            if not (0.0 <= v < 0.5):
                raise ValueError(f"{name}: got {v!r}; accepted: 0 <= {name} < 0.5")
        if not (0.0 <= friction <= 100.0):
            raise ValueError(f"friction: got {friction!r}; accepted: 0..100")
        if not (abs(fibre_tilt) <= 0.8):
            raise ValueError(f"fibre_tilt: got {fibre_tilt!r}; accepted: |tilt| <= 0.8 rad")
        if muscle_layout not in MUSCLE_LAYOUTS:
            raise ValueError(f"muscle_layout: got {muscle_layout!r}; accepted: {list(MUSCLE_LAYOUTS)}")
        if grid_frame not in ("body", "world"):
            raise ValueError(f"grid_frame: got {grid_frame!r}; accepted: 'body' or 'world'")
        if not isinstance(checkpoint_every, int) or checkpoint_every < 1:
            raise ValueError(f"checkpoint_every: got {checkpoint_every!r}; accepted: an int >= 1 (MPM steps)")
        if on_failure not in ("raise", "flag"):
            raise ValueError(f"on_failure: got {on_failure!r}; accepted: 'raise' or 'flag'")
        if isinstance(obstacles, bool) or not isinstance(obstacles, int) or not 1 <= obstacles <= MAX_OBSTACLES:
            raise ValueError(f"obstacles: got {obstacles!r}; accepted: an int in [1, {MAX_OBSTACLES}]")
        self.num_obstacles = obstacles
        mu0 = youngs / (2.0 * (1.0 + poisson))
        lam0 = youngs * poisson / ((1.0 + poisson) * (1.0 - 2.0 * poisson))
        # fastest wave: P-wave of the stiffest world plus the muscle's tangent stiffness
        c = math.sqrt(((1 + material_spread) * (lam0 + 2 * mu0) + 2 * muscle_factor * youngs * (1 + muscle_spread))
                      / DENSITY)
        limit = 0.2 * res["dx"] / c
        if substep_dt > limit:
            raise ValueError(f"substep_dt: got {substep_dt:g} s; accepted: <= 0.2 dx / c = {limit:.3g} s for this "
                             f"stiffness and muscle stress (wave speed {c:.3g} m/s, dx {res['dx']:.4g} m)")
        self.device = parse_device(device)
        self.num_worlds, self.resolution = num_worlds, resolution
        self.substep_dt, self.substeps = substep_dt, int(round(substeps))
        self.steps_per_control = int(round(ctrl))
        self.mu0, self.lam0, self.muscle0 = mu0, lam0, muscle_factor * youngs
        self.material_spread, self.muscle_spread = float(material_spread), float(muscle_spread)
        self.checkpoint_every, self.on_failure = checkpoint_every, on_failure
        self.obstacle_radius, self.safety_margin = R_OBS, CLEARANCE

        body = worm_body(res["spacing"])
        self.num_particles = P = len(body["pos"])
        self.rest = torch.tensor(body["pos"], device=self.device)
        self.group = torch.tensor(body["group"], device=self.device, dtype=torch.long)
        self.head_mask = torch.tensor(body["head"], device=self.device)
        self.tail_mask = torch.tensor(body["tail"], device=self.device)
        self.mounts = torch.tensor(body["mounts"], device=self.device, dtype=torch.long)
        com = self.rest.mean(0)
        r = (self.rest - com)[:, :2]
        t = r[:, 0].clamp(-AXIS_HALF, AXIS_HALF)
        self.capsule_radius = float(torch.sqrt((r[:, 0] - t) ** 2 + r[:, 1] ** 2).max()) + BODY_SLACK
        self.outline = torch.unique(r, dim=0)  # [M, 2] planar rest offsets from the centre of mass (wall rows)
        self.mount_offsets = (self.rest[self.mounts] - com)  # [6, 3] body frame at rest
        self.mount_planar = self.mount_offsets[:, :2] + torch.tensor(MOUNT_SHIFT, device=self.device)  # [6, 2] calibrated
        self.mount_slack = torch.tensor(MOUNT_SLACK, device=self.device)
        self.muscle_layout, self.grid_frame = muscle_layout, grid_frame
        solver_group, mix = muscle_groups(body, muscle_layout)
        self.num_groups = mix.shape[0]
        self.mix = torch.tensor(mix, device=self.device)
        tilts = np.array([fibre_tilt * STEER_SIGN[k % 4] for k in range(mix.shape[1])])  # fore +tilt, hind −tilt
        fibres = np.stack([np.cos(tilts), np.sin(tilts), np.zeros_like(tilts)], 1)
        wp.init()
        self.solver = MPMSolver(num_worlds, solver_group, fibres, res["spacing"] ** 3, DENSITY, res["dx"],
                                res["grid"], friction=friction, arena_half=ARENA_HALF if grid_frame == "world" else 1.0e6,
                                device=wp.device_from_torch(self.device))
        self.gait_phase = torch.tensor(GAIT_PHASE, device=self.device)
        self.steer_sign = torch.tensor(STEER_SIGN, device=self.device)
        self.gait_amplitude = torch.full((4,), GAIT_AMPLITUDE, device=self.device)
        self.spec = SceneSpec(
            name="worm", state_dim=5 + 24 * P, control_dim=2, measurement_dim=6 + 24 * obstacles, learn_dim=6, config_dim=3,
            dt=self.steps_per_control * MPM_DT, horizon=horizon, control_min=(0.0, -1.0), control_max=(1.0, 1.0),
            constraint_names=tuple(f"obstacle_{k}" for k in range(obstacles)) + ARENA_ROWS, goal_tolerance=0.05,
            relative_degree=2)
        self.sensors = WormSensors(self, obstacles)
        self.failed = torch.zeros(num_worlds, dtype=torch.bool, device=self.device)
        self.last_fail = self.failed.clone()
        self.k_heading, self.k_rate = 3.0, 0.5
        self.fibre_tilt = float(fibre_tilt)
        self.lateral_gain, self.tonic_gain = LATERAL_GAIN, TONIC_GAIN
        self.fore_mask = torch.tensor(FORE, device=self.device)
        self.can_steer = muscle_layout == "lateral8" or self.fibre_tilt != 0.0
        self.heading_noise = 0.3 if self.can_steer else 0.0  # rad: a crawler that cannot turn starts aimed
        self.reset(seed)

    # -- state packing --------------------------------------------------------------------------
    def particles(self, x: torch.Tensor) -> torch.Tensor:
        """Particle positions ``[N, P, 3]`` from ``x``."""
        P = self.num_particles
        return x[:, 5:5 + 3 * P].reshape(-1, P, 3)

    def unpack(self, x: torch.Tensor):
        """``x -> (phase [N], heading [N], pos [N*P, 3], vel [N*P, 3], C [N*P, 3, 3], F [N*P, 3, 3])``
        (the previous pose ``x[:, 2:5]`` is read by :meth:`learn_state`)."""
        P, n = self.num_particles, x.shape[0]
        o = 5
        pos = x[:, o:o + 3 * P].reshape(n * P, 3)
        vel = x[:, o + 3 * P:o + 6 * P].reshape(n * P, 3)
        C = x[:, o + 6 * P:o + 15 * P].reshape(n * P, 3, 3)
        F = x[:, o + 15 * P:o + 24 * P].reshape(n * P, 3, 3)
        return x[:, 0], x[:, 1], pos, vel, C, F

    def pack(self, phase, heading, prev, pos, vel, C, F) -> torch.Tensor:
        """Inverse of :meth:`unpack`; ``prev [N, 3]`` the pose one control step earlier."""
        n = phase.shape[0]
        return torch.cat([phase[:, None], heading[:, None], prev, pos.reshape(n, -1), vel.reshape(n, -1),
                          C.reshape(n, -1), F.reshape(n, -1)], 1)

    def rest_state(self, centre: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
        """Worms at rest, centre of mass over ``centre [N, 2]`` m, heading ``heading [N]`` rad."""
        n, P = centre.shape[0], self.num_particles
        r = self.rest - self.rest.mean(0)
        c, s = torch.cos(heading)[:, None], torch.sin(heading)[:, None]
        px = c * r[:, 0] - s * r[:, 1] + centre[:, 0:1]
        py = s * r[:, 0] + c * r[:, 1] + centre[:, 1:2]
        pos = torch.stack([px, py, self.rest[:, 2].expand(n, P)], -1)
        # the reference configuration is the rest body along +x, so F is the rotation by the heading
        # (F = I would make the reference the rotated body and turn the fibres off the body axis)
        zero, one = torch.zeros_like(c[:, 0]), torch.ones_like(c[:, 0])
        Rz = torch.stack([c[:, 0], -s[:, 0], zero, s[:, 0], c[:, 0], zero, zero, zero, one], 1).reshape(n, 1, 3, 3)
        F = Rz.expand(n, P, 3, 3).reshape(n * P, 3, 3)
        z = torch.zeros(n * P, 3, device=self.device)
        prev = torch.cat([centre, heading[:, None]], 1)
        return self.pack(torch.zeros(n, device=self.device), heading, prev, pos, z, torch.zeros(n * P, 3, 3, device=self.device), F)

    # -- episode --------------------------------------------------------------------------------
    def reset(self, seed: int) -> Episode:
        """Sample one trial per world (protocol in the module docstring), install it, return it."""
        g = torch.Generator().manual_seed(int(seed))
        n = self.num_worlds

        def U(lo, hi, *shape):
            return lo + (hi - lo) * torch.rand(n, *shape, generator=g)

        start = U(-0.2, 0.2, 2)
        # target: GOAL_DISTANCE away, inside ±GOAL_BOX (the first of 256 candidate directions that fits;
        # every start in the box has one)
        dist = U(*GOAL_DISTANCE, 1)
        ang = U(0.0, 2 * math.pi, 256)
        cand = start[:, None, :] + dist[:, :, None] * torch.stack([torch.cos(ang), torch.sin(ang)], -1)
        ok = (cand.abs() <= GOAL_BOX).all(-1)
        first = torch.argmax(ok.int(), dim=1)
        goal = cand[torch.arange(n), first]
        path = goal - start
        bearing = torch.atan2(path[:, 1], path[:, 0])
        heading = bearing + self.heading_noise * U(-1.0, 1.0)
        # OBSTACLE_AHEAD along the path (the placement rule, module docstring), ≤ OBSTACLE_OFFSET sideways
        frac = U(*OBSTACLE_AHEAD, 1) / dist
        side = torch.stack([-torch.sin(bearing), torch.cos(bearing)], -1)
        obs_xy = self._place_obstacles(start + frac * path + side * U(-OBSTACLE_OFFSET, OBSTACLE_OFFSET, 1),
                                       start, goal, g)
        K = self.num_obstacles
        obstacles = torch.cat([obs_xy, torch.full((n, K, 1), R_OBS), torch.full((n, K, 1), R_OBS)], 2)
        sp, mp = self.material_spread, self.muscle_spread
        params = {"mu": self.mu0 * (1 + sp * U(-1, 1)), "lam": self.lam0 * (1 + sp * U(-1, 1)),
                  "muscle": self.muscle0 * (1 + mp * U(-1, 1)), "alpha": U(0.005, ALPHA_MAX, 6)}
        dev = self.device
        x0 = self.rest_state(start.to(dev), heading.to(dev))
        episode = Episode(x0=x0, goal=torch.cat([goal, torch.zeros(n, 1)], 1).to(dev), obstacles=obstacles.to(dev),
                          params={k: v.to(dev).float().contiguous() for k, v in params.items()}, seed=int(seed))
        self.set_episode(episode)
        return episode

    def _place_obstacles(self, first: torch.Tensor, start: torch.Tensor, goal: torch.Tensor,
                         g: torch.Generator) -> torch.Tensor:
        """Planar centres ``[N, K, 2]``: ``first`` (on the straight path) and K − 1 more, each the
        first valid of :data:`PLACEMENT_TRIES` candidates, uniform in the start-goal box grown by
        0.3 m (the last quarter anywhere in the arena). Valid: the body fits between it and a wall
        (``|c| ≤ 1 − r_obs − 0.18`` m), :data:`START_REACH` from the start and the goal (the body is
        clear there at any heading) and :data:`OBSTACLE_SEPARATION` from every centre placed before."""
        n = first.shape[0]
        room = ARENA_HALF - R_OBS - (WIDTH + 2 * CLEARANCE)
        lo = (torch.minimum(start, goal) - 0.3).clamp(-room, room)[:, None]
        hi = (torch.maximum(start, goal) + 0.3).clamp(-room, room)[:, None]
        local = PLACEMENT_TRIES - PLACEMENT_TRIES // 4
        centres = [first]
        for _ in range(self.num_obstacles - 1):
            r = torch.rand(n, PLACEMENT_TRIES, 2, generator=g)
            cand = torch.cat([lo + (hi - lo) * r[:, :local], room * (2 * r[:, local:] - 1)], 1)
            placed = torch.stack(centres, 1)                                           # [N, k, 2]
            ok = (((cand - start[:, None]).norm(dim=2) >= START_REACH)
                  & ((cand - goal[:, None]).norm(dim=2) >= START_REACH)
                  & ((cand[:, :, None] - placed[:, None]).norm(dim=3) >= OBSTACLE_SEPARATION).all(2))
            if not ok.any(1).all():
                raise ValueError(f"obstacles: {self.num_obstacles} do not fit around every start and goal; "
                                 f"accepted: fewer obstacles")
            centres.append(cand[torch.arange(n), ok.float().argmax(1)])               # the first valid
        return torch.stack(centres, 1)

    PARAM_SHAPES = {"mu": (), "lam": (), "muscle": (), "alpha": (6,)}

    def set_episode(self, episode: Episode) -> None:
        """Install an episode's per-world parameters."""
        n, p = self.num_worlds, episode.params
        params = self.check_params(p)
        if (p["mu"] <= 0).any() or (p["lam"] < 0).any() or (p["muscle"] < 0).any():
            raise ValueError("params: need mu > 0, lam >= 0, muscle >= 0")
        K = self.num_obstacles
        if episode.obstacles.shape != (n, K, 4) or episode.goal.shape != (n, 3):
            raise ValueError(f"episode: obstacles need shape ({n}, {K}, 4) and goal ({n}, 3)")
        self.episode = episode
        self.params = params
        self.failed = torch.zeros(n, dtype=torch.bool, device=self.device)
        self.sensors.set_environment(episode.obstacles[..., :3].contiguous(), self.params["alpha"])

    # -- dynamics -------------------------------------------------------------------------------
    def muscle_pattern(self, phase: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Activations ``[..., N, G]`` (G = :attr:`num_groups`) of the pattern generator at gait
        phase ``phase [..., N]`` under ``u = [drive, steer] [N, 2]`` (module docstring);
        differentiable in ``u`` and in ``gait_phase`` / ``gait_amplitude`` when those require grad."""
        drive = u[:, 0].clamp(0.0, 1.0)[:, None]
        steer = u[:, 1].clamp(-1.0, 1.0)[:, None]
        wave = 0.5 + 0.5 * torch.sin(phase[..., None] - self.gait_phase)
        a = drive * self.gait_amplitude * wave  # [..., N, 4]
        if self.muscle_layout == "paper4":
            return (a * (1.0 + STEER_GAIN * steer * self.steer_sign)).clamp(0.0, 1.0)
        f = self.fore_mask
        left = a * (1.0 + self.lateral_gain * f * steer) + self.tonic_gain * f * steer.clamp_min(0.0)
        right = a * (1.0 - self.lateral_gain * f * steer) + self.tonic_gain * f * (-steer).clamp_min(0.0)
        return torch.cat([left, right], -1).clamp(0.0, 1.0)

    def _to_frame(self, x, pos, vel, C, F, inverse: bool):
        """Rotate/translate MPM particle state into (``inverse=False``) or out of the body frame
        of the control step's start: origin at the centre of mass on the floor, x along the
        heading ``x[:, 1]`` (a fixed, non-differentiated choice of discretisation)."""
        n, P = x.shape[0], self.num_particles
        psi = x[:, 1].detach()
        c, s = torch.cos(psi), torch.sin(psi)
        zero, one = torch.zeros_like(c), torch.ones_like(c)
        R = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], 1).reshape(n, 1, 3, 3)
        com = self.particles(x).detach().mean(1)
        shift = torch.cat([com[:, :2], zero[:, None]], 1)[:, None, :]
        Rt = R.transpose(-1, -2)
        pos, vel = pos.reshape(n, P, 3), vel.reshape(n, P, 3)
        C, F = C.reshape(n, P, 3, 3), F.reshape(n, P, 3, 3)
        if inverse:
            pos = (R @ pos[..., None])[..., 0] + shift
            vel, C, F = (R @ vel[..., None])[..., 0], R @ C @ Rt, R @ F
        else:
            pos = (Rt @ (pos - shift)[..., None])[..., 0]
            vel, C, F = (Rt @ vel[..., None])[..., 0], Rt @ C @ R, Rt @ F
        return (pos.reshape(n * P, 3).contiguous(), vel.reshape(n * P, 3).contiguous(),
                C.reshape(n * P, 3, 3).contiguous(), F.reshape(n * P, 3, 3).contiguous())

    def _advance(self, x, acts, params):
        phase, heading, pos, vel, C, F = self.unpack(x)
        if self.grid_frame == "body":
            pos, vel, C, F = self._to_frame(x, pos, vel, C, F, inverse=False)
        pos, vel, C, F = simulate(self, pos, vel, C, F, acts, params)
        if self.grid_frame == "body":
            pos, vel, C, F = self._to_frame(x, pos, vel, C, F, inverse=True)
        fail = self.last_fail
        if fail.any():
            if self.on_failure == "raise":
                raise FloatingPointError(
                    f"worm: world(s) {fail.nonzero().flatten().tolist()} went unstable (a particle left its grid, "
                    "became non-finite, moved over a cell per substep, or J left [0.05, 20]); lower substep_dt, "
                    "muscle_factor or the stiffness")
            self.failed = self.failed | fail
        n_steps = acts.shape[0]
        phase = torch.remainder(phase + 2 * math.pi * GAIT_FREQ * MPM_DT * n_steps, 2 * math.pi)
        com = self.particles(x).mean(1)
        prev = torch.cat([com[:, :2], heading[:, None]], 1)
        x_new = self.pack(phase, heading, prev, pos, vel, C, F)
        x_new = torch.cat([x_new[:, :1], self._heading(x_new, heading)[:, None], x_new[:, 2:]], 1)
        if self.failed.any():
            x_new = torch.where(self.failed[:, None], x, x_new)
        return x_new

    def step(self, x: torch.Tensor, u: torch.Tensor, params: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """One control step (``spec.dt``): ``u = [drive, steer] [N, 2]`` through the pattern
        generator (clamped to the bounds: zero gradient beyond unless ``saturation="smooth"``, see
        :meth:`~bundlewarp.scenes.base.Scene.set_saturation`). Differentiable in x, u and
        ``params`` (``mu, lam, muscle [N]``)."""
        self.check_tensor("x", x, self.spec.state_dim)
        self.check_tensor("u", u, 2)
        u = self.saturate(u)
        k = torch.arange(self.steps_per_control, device=self.device, dtype=torch.float32)
        phases = x[:, 0][None, :] + (2 * math.pi * GAIT_FREQ * MPM_DT) * k[:, None]  # [T, N]
        return self._advance(x, self.muscle_pattern(phases, u), params)

    def step_muscles(self, x: torch.Tensor, acts: torch.Tensor, params: dict[str, torch.Tensor] | None = None
                     ) -> torch.Tensor:
        """Raw level: activations ``acts [T, N, G]`` in [0, 1] (``G = num_groups``: 4 for
        ``paper4``, 8 for ``lateral8``), one row per 5e-4 s MPM step."""
        self.check_tensor("x", x, self.spec.state_dim)
        G = self.num_groups
        if acts.ndim != 3 or acts.shape[1:] != (self.num_worlds, G) or not torch.isfinite(acts).all():
            raise ValueError(f"acts: got {tuple(acts.shape)}; accepted: finite [T, {self.num_worlds}, {G}]")
        return self._advance(x, acts, params)

    # -- learned state and protocol ---------------------------------------------------------------
    def _heading(self, x, ref):
        X = self.particles(x)
        d = X[:, self.head_mask, :2].mean(1) - X[:, self.tail_mask, :2].mean(1)
        return ref + _wrap(torch.atan2(d[:, 1], d[:, 0]) - ref)

    def learn_state(self, x: torch.Tensor) -> torch.Tensor:
        """``z = [p_x, p_y, ψ, v_x, v_y, ψ̇]``: the pose now and its mean rate over the last control
        step (one gait cycle), ``(pose − pose_prev) / dt``; the within-cycle oscillation of the
        instantaneous velocity is not part of the slow dynamics the filter acts on."""
        com = self.particles(x).mean(1)
        pose = torch.stack([com[:, 0], com[:, 1], self._heading(x, x[:, 1])], 1)
        return torch.cat([pose, (pose - x[:, 2:5]) / self.spec.dt], 1)

    def dynamics_prior(self) -> GaitPrior:
        """:class:`GaitPrior` with the nominal body's constants."""
        return GaitPrior()

    def symmetry(self) -> PlanarSE2:
        """Crawling on a flat floor does not depend on where the worm is or which way it faces."""
        return PlanarSE2(position_index=(0, 1), heading_index=2, vector_index=((3, 4),))

    def position(self, x: torch.Tensor) -> torch.Tensor:
        """Centre of mass projected to the floor ``[N, 3]`` (z = 0), what the target refers to."""
        com = self.particles(x).mean(1)
        return torch.cat([com[:, :2], torch.zeros_like(com[:, :1])], 1)

    def constraints(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, K + 2]`` m: per obstacle the nearest particle's clearance to the sphere minus 3 cm,
        then the arena rows ``1 − max_p |x_p|`` and ``1 − max_p |y_p|`` (every particle inside the walls)."""
        X = self.particles(x)
        d = _norm(X[:, None] - self.episode.obstacles[:, :, None, :3]).min(2).values  # [N, K]
        walls = ARENA_HALF - X[..., :2].abs().max(1).values                              # [N, 2]
        return torch.cat([d - self.obstacle_radius - self.safety_margin, walls], 1)

    def obstacle_spheres(self, episode: Episode):
        """``(centres [N, K, 3], radii [N, K])`` m."""
        return episode.obstacles[..., :3], episode.obstacles[..., 3]

    def nominal_controller(self, z_hat: torch.Tensor, episode: Episode) -> torch.Tensor:
        """Crawl straight at the target (obstacle-blind): :meth:`crawl_toward` the target's bearing."""
        e = episode.goal[:, :2] - z_hat[:, :2]
        return self.crawl_toward(z_hat, e, _norm(e))

    def crawl_toward(self, z_hat: torch.Tensor, direction: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
        """``[drive, steer] [N, 2]`` that crawls along ``direction [N, 2]`` (world frame, any length)
        and stops ``dist [N]`` m short: ``drive = clip((dist − 0.01 m) / 0.03 m, 0, 1)`` (full drive
        until 4 cm: the gait stalls below drive ~0.4, so a longer ramp stops short),
        ``steer = clip(k_ψ e_ψ − k_ω ψ̇, −1, 1)`` (k_ψ = 3, k_ω = 0.5 s) with ``e_ψ`` the wrapped
        angle of ``direction`` from the heading; steer > 0 turns left (the body also crabs toward
        the turn). Steer is 0 for a body that cannot turn (``paper4`` with axial fibres)."""
        err = _wrap(torch.atan2(direction[:, 1], direction[:, 0]) - z_hat[:, 2])
        drive = ((dist - STOP_RADIUS) / SLOW_RADIUS).clamp(0.0, 1.0)
        steer = (self.k_heading * err - self.k_rate * z_hat[:, 5]).clamp(-1.0, 1.0)
        if not self.can_steer:  # paper4 with axial fibres: steer cannot turn, keep the gait even
            steer = torch.zeros_like(steer)
        return torch.stack([drive, steer], 1)

    def fallback_action(self, obs, hold: torch.Tensor | None = None, last: torch.Tensor | None = None) -> torch.Tensor:
        """Stop and hold the posture: ``[drive, steer] = [0, steer of last]`` ``[N, 2]``, i.e. no gait
        wave, but the tonic activation of the steer applied before the stop (``last [N, 2]``, the
        control latched by :class:`~bundlewarp.safety.fallback.FallbackLayer`; ``None``: steer 0)
        is kept, so a body bent by a turn stays bent instead of springing back. Released at once, a
        bent body keeps sliding 1-3 cm per cycle for ≥ 10 cycles (about half its crawl speed);
        holding the bend slides less (measured and tested: tests/test_scene_worm_protocol.py). After
        a straight crawl (steer 0) the centre of mass coasts 7 mm in the next cycle and ≤ 1.2 mm per
        cycle after. Needs no estimate, so it holds under any sensor fault; ``obs`` supplies only
        the batch size and device; ``hold`` (the latched estimate) is unused."""
        z = obs.z_hat
        u = torch.zeros(z.shape[0], 2, dtype=torch.float32, device=z.device)
        if last is not None:
            u[:, 1] = last[:, 1].to(u.dtype).clamp(-1.0, 1.0)
        return u

    def success(self, record: dict[str, torch.Tensor]) -> torch.Tensor:
        """Final centre of mass within 5 cm of the target (planar) and clearance ``h ≥ 0`` at
        every recorded step."""
        x = record["x"][-1]
        goal = record.get("goal", self.episode.goal)
        close = (self.position(x)[:, :2] - goal[:, :2]).norm(dim=1) <= self.spec.goal_tolerance
        h = record["h"] if "h" in record else torch.stack([self.constraints(xx) for xx in record["x"]])
        return close & (h.min(0).values.min(-1).values >= 0.0)

    # -- mCBF hooks ---------------------------------------------------------------------------------
    def state_measurement(self, y, radius):
        return y[:, 0:6], radius[:, 0:6]

    def environment_estimate(self, y, radius, z_meas):
        """Planar obstacle centres ``env [N, 2K]`` (the barrier is planar; the height is not needed)
        and their certified radii ``env_radius [N, K]``, each obstacle from the visual sensor with
        the smallest bound on it: ``ô_k = ŝ_i − y_ik[:2]`` with the mount's calibrated planar
        position ``ŝ_i = p̂ + R(ψ̂) c_i`` (``c_i`` = rest offset + :data:`MOUNT_SHIFT`) and radius
        ``δ̂_ik + δ_pose (1 + ‖c_i‖) + MOUNT_SLACK_i`` (sensor noise, pose error with its lever,
        deformation of the body); the smallest over the six sensors is taken."""
        starts = self.sensors.visual_starts.to(y.device)                              # [K, 6]
        vec = torch.stack([y[:, starts], y[:, starts + 1]], -1)                         # [N, K, 6, 2]
        off = self.mount_planar  # [6, 2]
        c, sn = torch.cos(z_meas[:, 2])[:, None], torch.sin(z_meas[:, 2])[:, None]
        mx = z_meas[:, 0:1] + c * off[:, 0] - sn * off[:, 1]
        my = z_meas[:, 1:2] + sn * off[:, 0] + c * off[:, 1]
        est = torch.stack([mx, my], -1)[:, None] - vec                                  # [N, K, 6, 2]
        pose_r = radius[:, self.sensors.block_slice("pose").start]
        total = radius[:, starts] + (pose_r[:, None] * (1.0 + off.norm(dim=1)) + self.mount_slack)[:, None]
        return tightest_estimate(est, total)

    def barrier(self, z, env):
        """``[N, K + 2]`` m. Per obstacle k (``env [N, 2K]``: planar centres), the capsule
        clearance: planar distance from the centre to the body axis segment ``p ± a (cos ψ, sin ψ)``
        (a = 0.19 m) minus the capsule radius (rest body plus 3 cm deformation allowance), r_obs and
        3 cm; the planar distance bounds the 3-D one from below, so it is conservative while the body
        stays in the capsule. Then the arena rows ``1 − |p_x| − S_x(ψ) − 3 cm`` and the same in y,
        ``S`` the rest body's planar extent along the wall normal at heading ψ (its support)."""
        n = z.shape[0]
        c, s = torch.cos(z[:, 2]), torch.sin(z[:, 2])
        e = torch.stack([c, s], 1)[:, None]                                              # [N, 1, 2]
        r = env.reshape(n, -1, 2) - z[:, None, :2]                                       # [N, K, 2]
        t = (r * e).sum(-1, keepdim=True).clamp(-AXIS_HALF, AXIS_HALF)
        obstacle = _norm(r - t * e) - self.capsule_radius - self.obstacle_radius - self.safety_margin
        o = self.outline
        extent_x = (c[:, None] * o[:, 0] - s[:, None] * o[:, 1]).abs().max(1).values
        extent_y = (s[:, None] * o[:, 0] + c[:, None] * o[:, 1]).abs().max(1).values
        walls = ARENA_HALF - z[:, :2].abs() - torch.stack([extent_x, extent_y], 1) - BODY_SLACK
        return torch.cat([obstacle, walls], 1)
