"""Franka Emika Panda (7-DOF, torque-controlled) moving its end effector past a cube: Newton
Featherstone on our mesh-free MJCF ``bundlewarp/assets/panda.xml``.

State ``x [N, 14] = [q (7) rad, q̇ (7) rad/s]``; learned state ``z = x`` (config_dim 7, relative
degree 2). Control ``u [N, 7]``: joint torques [N m] within ±(87, 87, 87, 87, 12, 12, 12).

Physics (:meth:`FrankaScene.step`, one control period ``dt = 1e-2 s``): ``substeps`` (default 4)
Featherstone steps of 2.5 ms with the torque held; before each one our kernel
(:func:`bundlewarp.kernels.franka.joint_torque`) writes ``τ = clamp(u) − b q̇ − f_c tanh(q̇/v_s)``
into ``control.joint_f``. Four substeps keep the MJCF joint-limit end stops (Newton's imported
limit spring 1e4 N m/rad, damper 10 N m s/rad) stable; the arm itself is stable at one 1e-2 s step.
Gravity 9.81 m/s², armature 0.1 kg m² (from the MJCF). Newton's own joint damping is set to 0:
the MJCF's damping (1 N m s/rad) is the nominal viscous coefficient ``b`` applied by our kernel.
Coulomb levels ``f_c = φ1/2`` and smoothing ``v_s = 2/φ2`` come from the sigmoid friction model of
Gaz, Cognetti, Oliva, Robuffo Giordano, De Luca, "Dynamic identification of the Franka Emika Panda
robot with retrieval of feasible parameters using penalty-based optimization", IEEE RA-L 2019
(``φ1/(1 + e^{−φ2 q̇}) − φ1/2 = (φ1/2) tanh(φ2 q̇/2)``; their offset φ3 is dropped).
Randomised per world and trial (``Episode.params``; the learner never reads them): payload
``m_p ~ U[0, 0.2] kg`` as a point mass at the flange (link 7 mass, COM and inertia updated, the
solver notified), viscous and Coulomb coefficients each × U[0.92, 1.08] per joint.

Gradients: Newton's Featherstone keeps one set of mass-matrix buffers (``M, J, P, H, L``) on the
solver and reuses them every step, so a multi-step tape's backward would read the last step's
matrices. When a step records a tape, :meth:`FrankaScene._integrate` installs fresh buffers on the
solver before every substep (Newton's files are not edited); the tape keeps each step's own
arrays alive. Without a tape the solver's original buffers are used.

Barrier derivatives: the HOCBF rows and their measurement worst case need first to third
derivatives of the flange position. :meth:`PandaKinematics.flange_position` goes through
:class:`_ScrewFrames`, whose backward is the closed-form screw Jacobian written in its own outputs,
so each order is one short vectorised pass (robust ``barrier_rows`` at 100 worlds: 8.2 s -> 1.0 s
per control step on this CPU). :meth:`FrankaScene.dynamics_prior` gives the nominal rigid-body
model (no per-world parameter) as a physics prior for the learner.

Protocol (:meth:`FrankaScene.reset`): start and goal configurations sampled uniformly in
``Q_SAMPLE_LOW..Q_SAMPLE_HIGH`` (≥ 0.3 rad inside every joint limit); the goal position is the
flange position of the goal configuration (so the IK solution the controller tracks is the sampled
goal configuration). The straight nominal controller moves along the straight joint-space line (a
velocity-limited PD in computed-torque form, so the path is that line). ``obstacles = K`` cubes
(edge 0.1 m, axis-aligned; K = 1 is the paper's protocol): cube 1 is centred on that line's
end-effector path at 40-60 % of it (the straight path is blocked), with its centre at
z ∈ [0.2, 0.4] m; cubes 2..K are uniform in the box spanned by the start and goal flange positions
widened by :data:`EXTRA_SPREAD` horizontally (z ∈ [0.2, 0.4] m), at least :data:`MIN_GAP` apart
from every other cube's surface. The start and goal flange positions are ≥ d_safe + 5 cm from every
cube and ≥ 0.1 m above the table, the straight path stays ≥ 0.1 m above the table, and start and
goal are ≥ 0.3 m apart. Trials are drawn by vectorised rejection sampling (rounds of candidates,
never a loop over worlds).

Constraints ``h(x) [N, 8 + K]``: joint limits ``h_j = r_j − |q_j − c_j|`` with centre ``c`` and
half range ``r`` of the MJCF range, i.e. ``min(q_max − q, q − q_min)`` (the Panda's ranges for
joints 4 and 6 are asymmetric, so the issue's ``q_max − |q|`` is written in this two-sided form; it
equals it for the symmetric joints); the table plane ``p_z − 0.05`` (the flange at least
:data:`TABLE_CLEARANCE` above the table top, z = 0, the base's mounting plane); and per cube the
signed distance from the flange to the cube minus d_safe = 5 cm. Success: flange within 2 cm of the
goal at the end.

Sensors (:class:`FrankaSensors`): joint angles (block of 7, ‖v‖ ≤ 0.02 rad), joint velocities
(block of 7, ‖v‖ ≤ 0.05 rad/s, an encoder-derived rate), flange position in the world
(block of 3, ‖v‖ ≤ 0.02 m, an external tracker; recorded and subject to faults, not used by the
barrier, which uses forward kinematics of the joint reading), and one block of 3 per cube: a
calibrated workspace camera's reading of the cube's centre in the world (‖v‖ ≤ 1 cm,
:data:`CUBE_RADIUS`). ``environment_estimate`` returns those readings ``[N, 3K]`` with their
radius per cube ``[N, K]``; the filter and the guidance (``bundlewarp.policies.guidance_franka``)
know the cubes only through them.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from importlib import resources

import newton
import torch
import warp as wp

from ..kernels import franka as kf
from ..mcbf import box_barrier
from ..sensors import SensorArray, SensorBlock
from ..sim import WarpOp, torch_stream, warp_call
from ..symmetry import Translation
from .base import Episode, Scene, SceneSpec, parse_device

__all__ = ["FrankaScene", "FrankaSensors", "NominalArmDynamics", "PandaKinematics", "panda_mjcf_path", "TAU_MAX", "HOME"]

DOF = 7
TAU_MAX = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # N m (Franka datasheet)
HOME = (0.0, 0.0, 0.0, -1.5708, 0.0, 1.5708, -0.7853)  # rad
GRAVITY = 9.81  # m/s²
# Gaz et al. 2019 sigmoid friction: Coulomb level φ1/2 [N m] and smoothing 2/φ2 [rad/s]
_PHI1 = (0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489)
_PHI2 = (5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336)
COULOMB = tuple(0.5 * p for p in _PHI1)
V_S = tuple(2.0 / p for p in _PHI2)
# protocol
Q_SAMPLE_LOW = (-1.2, -0.3, -0.6, -2.6, -0.8, 1.0, -0.8)  # rad
Q_SAMPLE_HIGH = (1.2, 0.9, 0.6, -1.0, 0.8, 2.6, 0.8)
CUBE_HALF = 0.05  # m (edge 0.1 m)
D_SAFE = 0.05  # m
CUBE_Z = (0.2, 0.4)  # m
START_CLEARANCE = 0.05  # m: start/goal distance to the cube beyond d_safe
MIN_PATH = 0.3  # m between start and goal
PAYLOAD_MAX = 0.2  # kg
FRICTION_SPREAD = 0.08
TABLE_CLEARANCE = 0.05  # m: flange above the table top (z = 0)
MAX_OBSTACLES = 8
EXTRA_SPREAD = 0.3  # m: cubes 2..K beyond the start-goal box, horizontally
MIN_GAP = 0.15  # m: least surface distance between two cubes
REACH = (0.3, 0.85)  # m: horizontal distance of a cube centre from the base axis
LIMIT_ZONE = 0.4  # rad: nominal controller's joint-limit avoidance zone (the sampling box lies >= 0.47 rad inside)
LIMIT_GAIN = 20.0  # 1/s: its velocity gain (20 rad/s per rad into the zone)
Q_RADIUS, QD_RADIUS, EE_RADIUS = 0.02, 0.05, 0.02  # rad, rad/s, m
CUBE_RADIUS = 0.01  # m: workspace camera, per cube centre


def panda_mjcf_path() -> str:
    """Path of the packaged mesh-free Panda MJCF."""
    return str(resources.files("bundlewarp.assets").joinpath("panda.xml"))


def _quat_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``[..., 4]`` xyzw -> rotation matrices ``[..., 3, 3]``."""
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).reshape(*q.shape[:-1], 3, 3)


def _skew(k: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix ``[3, 3]`` of a vector ``k [3]``."""
    z = torch.zeros((), dtype=k.dtype, device=k.device)
    return torch.stack([torch.stack([z, -k[2], k[1]]), torch.stack([k[2], z, -k[0]]),
                        torch.stack([-k[1], k[0], z])])


class _ScrewFrames(torch.autograd.Function):
    """``q [N, 7] -> (a, o, p)`` of :meth:`PandaKinematics.screw_frames`.

    Forward runs the link chain without a graph. Backward uses the screw derivatives of a serial
    revolute chain, written in the outputs themselves: a point or direction fixed to link ``k``
    moves with joint ``j ≤ k`` as ``∂a_k/∂q_j = a_j × a_k``, ``∂o_k/∂q_j = a_j × (o_k − o_j)``,
    ``∂p/∂q_j = a_j × (p − o_j)`` (these vanish for ``j = k``, so ``j ≤ k`` is exact). The
    vector-Jacobian product is then
    ``∂L/∂q_j = a_j · [Σ_{k≥j}(a_k × ḡa_k + o_k × ḡo_k) − o_j × Σ_{k≥j} ḡo_k + (p − o_j) × ḡp]``.
    The backward's operations read the saved outputs, which hang from this node, so autograd
    differentiates it again through the same rule: every derivative order is exact and costs
    one short vectorised pass instead of a pass through the chain's graph.
    """

    @staticmethod
    def forward(ctx, q, kin):
        with torch.no_grad():
            R, o = kin.fk(q)
            a = (R @ kin.axis.to(q.dtype)[:, :, None])[..., 0]
            p = o[:, -1] + (R[:, -1] @ kin.flange.to(q.dtype)[:, None])[..., 0]
        ctx.save_for_backward(a, o, p)
        return a, o, p

    @staticmethod
    def backward(ctx, ga, go, gp):
        a, o, p = ctx.saved_tensors
        cross = torch.linalg.cross

        def tail(t):  # Σ_{k≥j} over the joint axis of t [..., 7, 3]: a reversed cumulative sum, whose
            return t.flip(-2).cumsum(-2).flip(-2)  # own derivatives are the same (a 7x7 matmul here cost 1 ms a call
            # in the row-stacked double backward, where autograd expands the 7x7 factor per item)

        v = tail(cross(a, ga) + cross(o, go)) - cross(o, tail(go)) + cross(p.unsqueeze(-2) - o, gp.unsqueeze(-2))
        return (a * v).sum(-1), None


class PandaKinematics:
    """Torch kinematics and rigid-body dynamics of the arm, with constants read from a finalized
    Newton model of the MJCF (world 0) and the MJCF's ``flange`` site: the same numbers the
    simulator uses. All functions are batched over worlds and differentiable.

    Link ``i`` (1..7) hangs from joint ``i``; its frame is ``T_{i-1} X_p[i] Rot(a_i, q_i)``.
    """

    def __init__(self, model: newton.Model, mjcf_path: str, device):
        dev = torch.device(device)
        Xp = model.joint_X_p.numpy()[:DOF]
        Xc = model.joint_X_c.numpy()[:DOF]
        if abs(Xc[:, :3]).max() > 1e-9 or abs(abs(Xc[:, 6]) - 1).max() > 1e-9:
            raise ValueError("model: joint_X_c must be identity (child frame at the joint frame)")
        f = lambda a: torch.tensor(a, dtype=torch.float32, device=dev)  # copies: never a view of Newton arrays  # noqa: E731
        self.p_parent = f(Xp[:, :3])  # [7, 3] joint origin in the parent link frame
        self.R_parent = _quat_matrix(f(Xp[:, 3:7]))  # [7, 3, 3]
        self.axis = f(model.joint_axis.numpy()[:DOF])  # [7, 3] in the joint (= child) frame
        self._K = torch.stack([_skew(a) for a in self.axis])  # [7, 3, 3] for Rodrigues' formula
        self._K2 = self._K @ self._K
        self.mass = f(model.body_mass.numpy()[:DOF])  # [7] kg
        self.com = f(model.body_com.numpy()[:DOF])  # [7, 3] link frame
        self.inertia = f(model.body_inertia.numpy()[:DOF])  # [7, 3, 3] about the COM, link frame
        self.armature = f(model.joint_armature.numpy()[:DOF])
        site = next(s for s in ET.parse(mjcf_path).getroot().iter("site") if s.get("name") == "flange")
        self.flange = f([float(v) for v in site.get("pos").split()])  # link-7 frame
        self.device = dev

    def fk(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Link frames: ``(R [N, 7, 3, 3], o [N, 7, 3])`` world rotation and origin of each link
        (in ``q``'s dtype). Every joint's local rotation ``X_p[i] Rot(a_i, q_i)`` (Rodrigues) in one
        batched expression, then the chain's six products, then the origins
        ``o_i = Σ_{k≤i} R_{k−1} p_k`` in one batched product and a cumulative sum."""
        n, dt = q.shape[0], q.dtype
        p_parent, R_parent, K, K2 = (t.to(dt) for t in (self.p_parent, self.R_parent, self._K, self._K2))
        s, c = torch.sin(q)[..., None, None], torch.cos(q)[..., None, None]
        local = R_parent + s * (R_parent @ K) + (1 - c) * (R_parent @ K2)  # [N, 7, 3, 3]
        Rs = [local[:, 0]]
        for i in range(1, DOF):
            Rs.append(Rs[-1] @ local[:, i])
        R = torch.stack(Rs, 1)
        eye = torch.eye(3, dtype=dt, device=q.device).expand(n, 1, 3, 3)
        prev = torch.cat([eye, R[:, :-1]], 1)  # R_{i-1}, the base's identity first
        return R, (prev @ p_parent[:, :, None])[..., 0].cumsum(1)

    def screw_frames(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """World joint axes ``a [N, 7, 3]``, joint origins ``o [N, 7, 3]`` [m] and the flange
        position ``p [N, 3]`` [m], differentiable to any order at the cost of one vectorised
        pass per order (:class:`_ScrewFrames`)."""
        return _ScrewFrames.apply(q, self)

    def flange_position(self, q: torch.Tensor) -> torch.Tensor:
        """End-effector (flange) position ``[N, 3]`` m (derivatives by :meth:`screw_frames`)."""
        return self.screw_frames(q)[2]

    def link_params(self, payload: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-world link ``(mass [N, 7], com [N, 7, 3], inertia [N, 7, 3, 3])`` with a point
        ``payload [N]`` kg at the flange (parallel-axis theorem); ``None`` = the bare arm ``[1, …]``."""
        m, c, inertia = self.mass[None], self.com[None], self.inertia[None]
        if payload is None:
            return m, c, inertia
        n = payload.shape[0]
        m7, c7, f = self.mass[-1], self.com[-1], self.flange
        mt = m7 + payload  # [N]
        ct = (m7 * c7 + payload[:, None] * f) / mt[:, None]  # [N, 3]
        eye = torch.eye(3, device=payload.device)

        def shift(d):  # ‖d‖² I − d dᵀ
            return (d * d).sum(-1)[:, None, None] * eye - d[:, :, None] * d[:, None, :]

        It = self.inertia[-1] + m7 * shift(c7 - ct) + payload[:, None, None] * shift(f - ct)
        mass = torch.cat([m.expand(n, DOF)[:, :-1], mt[:, None]], 1)
        com = torch.cat([c.expand(n, DOF, 3)[:, :-1], ct[:, None]], 1)
        inertia = torch.cat([inertia.expand(n, DOF, 3, 3)[:, :-1], It[:, None]], 1)
        return mass, com, inertia

    def rnea(self, q, qd, qdd, params, gravity: bool = True) -> torch.Tensor:
        """Inverse dynamics ``τ [N, 7]`` (armature included) by the recursive Newton-Euler
        algorithm in the world frame; ``params`` from :meth:`link_params` (batch 1 or N)."""
        mass, com, inertia = params
        R, o = self.fk(q)
        a = (R @ self.axis[None, :, :, None])[..., 0]  # [N, 7, 3] joint axes, world
        n = q.shape[0]
        zero = torch.zeros(n, 3, dtype=q.dtype, device=q.device)
        w, dw = zero, zero
        acc = zero + torch.tensor([0.0, 0.0, GRAVITY if gravity else 0.0], dtype=q.dtype, device=q.device)
        o_prev = o[:, 0]
        forces, torques, rcs = [], [], []
        for i in range(DOF):
            d = o[:, i] - o_prev
            acc = acc + torch.cross(dw, d, dim=-1) + torch.cross(w, torch.cross(w, d, dim=-1), dim=-1)
            w_new = w + a[:, i] * qd[:, i:i + 1]
            dw = dw + a[:, i] * qdd[:, i:i + 1] + torch.cross(w, a[:, i] * qd[:, i:i + 1], dim=-1)
            w = w_new
            rc = (R[:, i] @ com[:, i, :, None])[..., 0]
            acc_c = acc + torch.cross(dw, rc, dim=-1) + torch.cross(w, torch.cross(w, rc, dim=-1), dim=-1)
            Iw = R[:, i] @ inertia[:, i] @ R[:, i].transpose(-1, -2)
            forces.append(mass[:, i:i + 1] * acc_c)
            torques.append((Iw @ dw[..., None])[..., 0] + torch.cross(w, (Iw @ w[..., None])[..., 0], dim=-1))
            rcs.append(rc)
            o_prev = o[:, i]
        f_next, n_next = zero, zero
        tau = []
        for i in reversed(range(DOF)):
            lever = (o[:, i + 1] - o[:, i]) if i + 1 < DOF else zero
            n_i = torques[i] + torch.cross(rcs[i], forces[i], dim=-1) + n_next + torch.cross(lever, f_next, dim=-1)
            f_next = forces[i] + f_next
            n_next = n_i
            tau.append((a[:, i] * n_i).sum(-1) + self.armature[i] * qdd[:, i])
        return torch.stack(tau[::-1], 1)

    def _spatial(self, q: torch.Tensor, params):
        """Per link, in the world frame about the world origin, from one :meth:`fk` pass: joint
        screws ``S_j = [a_j; v_j]`` (``a`` the axis, ``v = o × a``) ``[N, 7, 3]`` each, mass ``m
        [·, 7, 1]``, first moment ``h = m c`` ``[N, 7, 3]`` and rotational inertia about the origin
        ``R I Rᵀ + m(‖c‖² 1 − c cᵀ)`` ``[N, 7, 3, 3]`` (``params`` from :meth:`link_params`)."""
        dt = q.dtype
        mass, com, inertia = (p.to(dt) for p in params)
        R, o = self.fk(q)  # [N, 7, 3, 3], [N, 7, 3]
        a = (R @ self.axis.to(dt)[:, :, None])[..., 0]  # joint axes, world
        c = o + (R @ com[..., None])[..., 0]  # link COMs, world
        m = mass[..., None]
        eye = torch.eye(3, dtype=dt, device=q.device)
        inertia_o = (R @ inertia @ R.transpose(-1, -2)
                     + m[..., None] * ((c * c).sum(-1)[..., None, None] * eye - c[..., :, None] * c[..., None, :]))
        return a, torch.linalg.cross(o, a), m, m * c, inertia_o

    def _crba(self, a, v, m, h, inertia_o) -> torch.Tensor:
        """``M(q) [N, 7, 7]`` from :meth:`_spatial`'s terms (see :meth:`mass_matrix`)."""
        m_c, h_c, i_c = (t.flip(1).cumsum(1).flip(1) for t in (m, h, inertia_o))  # composites j..7
        n_j = (i_c @ a[..., None])[..., 0] + torch.linalg.cross(h_c, v)  # I^C_j S_j: moment about the origin
        f_j = m_c * v - torch.linalg.cross(h_c, a)  # and force
        g = a @ n_j.transpose(1, 2) + v @ f_j.transpose(1, 2)  # g[i, j] = S_i · I^C_j S_j
        upper = torch.ones(DOF, DOF, dtype=torch.bool, device=a.device).triu()
        return torch.where(upper, g, g.transpose(1, 2)) + torch.diag(self.armature.to(a.dtype))

    @staticmethod
    def _bias_spatial(a, v, m, h, inertia_o, qd, gravity: bool = True, qdd=None) -> torch.Tensor:
        """``h(q, q̇) [N, 7]`` from :meth:`_spatial`'s terms by Newton–Euler in spatial vectors at the
        world origin, every recursion a cumulative sum over the links (no loop): link velocities
        ``V_k = Σ_{j≤k} S_j q̇_j``, accelerations at ``q̈ = 0`` ``A_k = A_0 + Σ_{j≤k} (V_j × S_j) q̇_j``
        (``A_0 = [0; −g]``: gravity as a base acceleration), net forces ``F_k = I_k A_k + V_k ×* I_k
        V_k``, torques ``τ_i = S_iᵀ Σ_{k≥i} F_k``. With ``qdd`` the full inverse dynamics
        ``M q̈ + h`` without the armature (``A_k`` then also carries ``Σ_{j≤k} S_j q̈_j``)."""
        cross = torch.linalg.cross
        w = (a * qd[..., None]).cumsum(1)  # angular velocity of link k
        vo = (v * qd[..., None]).cumsum(1)  # linear velocity of the link-k point at the origin
        alpha = cross(w, a) * qd[..., None]
        acc = (cross(w, v) + cross(vo, a)) * qd[..., None]
        if qdd is not None:
            alpha = alpha + a * qdd[..., None]
            acc = acc + v * qdd[..., None]
        alpha, acc = alpha.cumsum(1), acc.cumsum(1)
        if gravity:
            acc = acc + torch.tensor([0.0, 0.0, GRAVITY], dtype=qd.dtype, device=qd.device)

        def inertia_times(x, y):  # I_k [x; y]: (moment about the origin, force)
            return (inertia_o @ x[..., None])[..., 0] + cross(h, y), m * y - cross(h, x)

        pn, pf = inertia_times(w, vo)  # momentum
        fn, ff = inertia_times(alpha, acc)
        fn = fn + cross(w, pn) + cross(vo, pf)
        ff = ff + cross(w, pf)
        fn, ff = (t.flip(1).cumsum(1).flip(1) for t in (fn, ff))  # everything carried from the tip
        return (a * fn).sum(-1) + (v * ff).sum(-1)

    def mass_matrix(self, q: torch.Tensor, params) -> torch.Tensor:
        """Joint-space inertia ``M(q) [N, 7, 7]`` (armature on the diagonal) by the composite
        rigid-body algorithm in the world frame, from :meth:`fk`'s frames: each link's spatial
        inertia about the world origin (mass ``m``, first moment ``h = m c``, rotational inertia
        ``R I Rᵀ + m(‖c‖² 1 − c cᵀ)``) summed from the tip by a reversed cumulative sum over links
        gives the composite ``I^C_j`` of links ``j..7``; with the joint screws
        ``S_i = [a_i; o_i × a_i]``, ``M_ij = S_iᵀ I^C_j S_j`` for ``i ≤ j`` (one batched
        contraction; the lower triangle mirrors it). The same function as the RNEA columns
        ``rnea(q, 0, e_j, gravity=False)``, in a few batched ops on N points instead of 7 RNEA
        passes on 7N; ``params`` from :meth:`link_params` (batch 1 or N)."""
        return self._crba(*self._spatial(q, params))

    def bias(self, q, qd, params) -> torch.Tensor:
        """Coriolis, centrifugal and gravity torque ``h(q, q̇) [N, 7]`` (:meth:`_bias_spatial`; the
        same function as ``rnea(q, q̇, 0)``, which stays as its reference)."""
        return self._bias_spatial(*self._spatial(q, params), qd)

    def dynamics_terms(self, q, qd, params) -> tuple[torch.Tensor, torch.Tensor]:
        """``(M(q) [N, 7, 7], h(q, q̇) [N, 7])`` from one forward-kinematics pass."""
        terms = self._spatial(q, params)
        return self._crba(*terms), self._bias_spatial(*terms, qd)

    def acceleration(self, q, qd, tau, params) -> torch.Tensor:
        """Forward dynamics ``q̈ = M⁻¹(τ − h) [N, 7]`` for net joint torques ``tau``, by a Cholesky
        solve (``M`` is symmetric positive definite). Not ``torch.linalg.solve``: in torch 2.13 its
        gradient under ``vmap(jacrev)`` inside an outer ``torch.no_grad`` (as in
        ``NeuralODE.control_jacobian``) is wrong by orders of magnitude (measured: 7e9 vs M⁻¹ ~ 10).

        With grad mode on, the result carries its first derivatives by the implicit function
        theorem instead of autograd through the Cholesky factor and the mass matrix: with ``q̈₀``
        the (detached) solution and ``r = ID(q, q̇, q̈₀) − τ`` the inverse-dynamics residual (zero up
        to rounding), ``q̈ = q̈₀ − M₀⁻¹ r`` has the value ``q̈₀`` (one Newton refinement) and the exact
        ``∂q̈/∂(q, q̇, τ) = −M⁻¹ ∂r/∂(q, q̇, τ)``, one backward pass through the cumulative-sum
        inverse dynamics. Second derivatives of ``q̈`` are not exact this way (no caller takes them:
        the barrier rows use the model to first order)."""
        terms = self._spatial(q, params)
        if not torch.is_grad_enabled():
            chol = torch.linalg.cholesky(self._crba(*terms))
            return torch.cholesky_solve((tau - self._bias_spatial(*terms, qd))[..., None], chol)[..., 0]
        fixed = tuple(t.detach() for t in terms)
        chol = torch.linalg.cholesky(self._crba(*fixed))
        qdd0 = torch.cholesky_solve((tau.detach() - self._bias_spatial(*fixed, qd.detach()))[..., None], chol)[..., 0]
        r = self._bias_spatial(*terms, qd, qdd=qdd0) + self.armature.to(q.dtype) * qdd0 - tau
        return qdd0 - torch.cholesky_solve(r[..., None], chol)[..., 0]


class NominalArmDynamics(torch.nn.Module):
    """The arm's rigid-body model with NOMINAL constants (bare arm, MJCF damping, nominal Coulomb
    friction; no per-world payload or spread): ``ż = [q̇, M₀(q)⁻¹(u − h₀(q, q̇) − b₀ q̇ − f_c0
    tanh(q̇/v_s))]`` ``[N, 14]`` for ``x [N, 14]``, ``u [N, 7]`` N m. Exactly affine in ``u`` (no
    torque clamp: the filter's box keeps ``u`` inside the motor limits). A physics prior for the
    learner (:class:`bundlewarp.dynamics.NeuralODE` ``prior=``): the network then learns only what
    the nominal model misses. It reads no per-world parameter; it has no trainable parameters."""

    def __init__(self, kin: "PandaKinematics", viscous: torch.Tensor, coulomb: torch.Tensor):
        super().__init__()
        self.kin = kin
        self.params = kin.link_params(None)
        self.viscous, self.coulomb = viscous.clone(), coulomb.clone()
        self.v_s = torch.tensor(V_S, device=viscous.device)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        q, qd = x[:, :DOF], x[:, DOF:]
        tau = u - self.viscous * qd - self.coulomb * torch.tanh(qd / self.v_s)
        return torch.cat([qd, self.kin.acceleration(q, qd, tau, self.params)], 1)


class FrankaSensors(SensorArray):
    """``y [N, 17 + 3K]``: ``q`` (7, ‖v‖ ≤ 0.02 rad), ``qd`` (7, ‖v‖ ≤ 0.05 rad/s), ``ee`` (3, flange
    position in the world, ‖v‖ ≤ 0.02 m), then ``cube1..cubeK`` (3 each, a workspace camera's
    reading of each cube's centre, ‖v‖ ≤ 0.01 m). State-independent radii, so the bound from ``y``
    equals the true radius. The cubes' true centres are installed by :meth:`set_environment`."""

    def __init__(self, kin: PandaKinematics, obstacles: int = 1, q_radius=Q_RADIUS, qd_radius=QD_RADIUS,
                 ee_radius=EE_RADIUS, cube_radius=CUBE_RADIUS):
        super().__init__([SensorBlock("q", DOF), SensorBlock("qd", DOF), SensorBlock("ee", 3)]
                         + [SensorBlock(f"cube{k + 1}", 3) for k in range(obstacles)])
        for name, v in (("q_radius", q_radius), ("qd_radius", qd_radius), ("ee_radius", ee_radius),
                        ("cube_radius", cube_radius)):
            if not (0.0 <= v < math.inf):
                raise ValueError(f"{name}: got {v!r}; accepted: finite, >= 0")
        self.kin, self.obstacles = kin, obstacles
        self.radii = torch.tensor([q_radius, qd_radius, ee_radius] + [cube_radius] * obstacles,
                                  dtype=torch.float32, device=kin.device)
        self.centres = None

    def set_environment(self, centres: torch.Tensor) -> None:
        """The cubes' true centres ``[N, K, 3]`` m (what the cameras look at)."""
        if centres.ndim != 3 or centres.shape[1:] != (self.obstacles, 3):
            raise ValueError(f"centres: got shape {tuple(centres.shape)}; accepted: (N, {self.obstacles}, 3)")
        self.centres = centres

    def h(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x[:, :DOF], x[:, DOF:], self.kin.flange_position(x[:, :DOF]),
                          self.centres.reshape(x.shape[0], -1)], 1)

    def block_radius(self, x: torch.Tensor) -> torch.Tensor:
        return self.radii.expand(x.shape[0], len(self.blocks))

    def block_radius_bound(self, y: torch.Tensor) -> torch.Tensor:
        return self.radii.expand(y.shape[0], len(self.blocks))


class FrankaScene(Scene):
    """N Panda arms in one Newton model (one world each), see the module docstring.

    Args:
        num_worlds: N >= 1. device: ``"cpu"`` or ``"cuda[:k]"``. seed: first episode's seed.
        dt: control period [s] (default 1e-2). substeps: Featherstone steps per control step
            (default 4; ``dt / substeps <= 2.5e-3 s`` keeps the end-stop springs stable).
        horizon: steps per protocol episode (default 400 = 4 s).
        payload_max [kg] (default 0.2), friction_spread (relative, default 0.08), coulomb_scale
            (multiplies the nominal Coulomb levels, default 1; 0 turns Coulomb friction off).
        gains: nominal controller ``(k_p [1/s²], k_d [1/s], v_max [rad/s])``.
        obstacles: number of cubes K, 1 (the paper's protocol, default) to 8.
    """

    # Data: excitation 0.1 of the half torque range (0.5 drives the arm into its end stops, whose
    # 1e4 N m/rad springs then dominate the derivative targets; at 0.1 with the nominal
    # controller's limit avoidance no sample is beyond a limit). The model is the nominal
    # rigid-body prior plus a learned residual, so few epochs suffice. Model-error bound: the 95 %
    # quantile of the per-sample residual (it includes the targets' noise, so it exceeds the true
    # held-out error at that level), not only the per-world mean bias: the residual of this arm is
    # state-dependent (payload through M(q)⁻¹, friction), not a per-world constant.
    RUN_SCALES = {
        "quick": {"data_worlds": 32, "data_steps": 300, "max_epochs": 10, "patience": 20, "window": 10,
                  "data_excitation": 0.1, "model_error_quantile": 0.95, "horizon": 400, "scene_params": {}},
        "paper": {"data_worlds": 256, "data_steps": 500, "max_epochs": 40, "patience": 10, "window": 10,
                  "data_excitation": 0.1, "model_error_quantile": 0.95, "horizon": 400, "scene_params": {}},
    }
    # HOCBF gains (1/s): slower than the nominal velocity loop (k_d = 20 /s) so the barrier's
    # second-order dynamics are trackable at dt = 10 ms, and α1·α2 = 100 /s² keeps the stand-off
    # that a constant error reserve m [m/s²] forces at rest (b ≥ m / (α1 α2)) at centimetres.
    CBF_GAINS = {"alpha1": 10.0, "alpha2": 10.0}
    DEFAULT_NOMINAL = "guidance"
    MAX_PHYSICS_DT = 2.5e-3
    #: Tube limit (rad, rad/s) for the fallback: 0.05 rad. The flange moves about 1 m per radian
    #: of joint error at the protocol's poses (the Panda's reach), so past it the flange is known
    #: no better than the 5 cm safety distance d_safe: brake and hold instead of moving on.
    FALLBACK_TUBE = 0.05

    def __init__(self, num_worlds: int, device="cpu", seed: int = 0, dt: float = 1e-2, substeps: int = 4,
                 horizon: int = 400, payload_max: float = PAYLOAD_MAX, friction_spread: float = FRICTION_SPREAD,
                 coulomb_scale: float = 1.0, gains=(100.0, 20.0, 1.0), obstacles: int = 1):
        if not isinstance(num_worlds, int) or num_worlds < 1:
            raise ValueError(f"num_worlds: got {num_worlds!r}; accepted: an int >= 1")
        if not isinstance(substeps, int) or substeps < 1:
            raise ValueError(f"substeps: got {substeps!r}; accepted: an int >= 1")
        if not (isinstance(dt, (int, float)) and 0.0 < dt and dt / substeps <= self.MAX_PHYSICS_DT + 1e-12):
            raise ValueError(f"dt: got {dt!r}; accepted: 0 < dt / substeps <= {self.MAX_PHYSICS_DT} s")
        if not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon: got {horizon!r}; accepted: an int >= 1")
        if not (0.0 <= payload_max <= 5.0):
            raise ValueError(f"payload_max: got {payload_max!r}; accepted: 0 <= payload_max <= 5 kg")
        if not (0.0 <= friction_spread < 1.0):
            raise ValueError(f"friction_spread: got {friction_spread!r}; accepted: 0 <= friction_spread < 1")
        if not (0.0 <= coulomb_scale < math.inf):
            raise ValueError(f"coulomb_scale: got {coulomb_scale!r}; accepted: finite, >= 0")
        if not isinstance(obstacles, int) or not 1 <= obstacles <= MAX_OBSTACLES:
            raise ValueError(f"obstacles: got {obstacles!r}; accepted: an int in [1, {MAX_OBSTACLES}]")
        gains = tuple(float(g) for g in gains)
        if len(gains) != 3 or min(gains) <= 0.0 or gains[1] * dt >= 1.0:
            raise ValueError(f"gains: got {gains!r}; accepted: (k_p, k_d, v_max) > 0 with k_d·dt < 1")
        self.device = parse_device(device)
        self.num_worlds = num_worlds
        self.substeps, self.physics_dt = substeps, float(dt) / substeps
        self.payload_max, self.friction_spread = float(payload_max), float(friction_spread)
        self.coulomb_scale = float(coulomb_scale)
        self.k_p, self.k_d, self.v_max = gains
        self.cube_half, self.d_safe = CUBE_HALF, D_SAFE
        self.num_obstacles = obstacles
        self.safety_margin = D_SAFE

        wp.init()
        self._wp_device = wp.device_from_torch(self.device)
        arm = newton.ModelBuilder(gravity=(0.0, 0.0, -GRAVITY))
        arm.add_mjcf(panda_mjcf_path(), floating=False, collapse_fixed_joints=True, parse_visuals=False,
                     parse_sites=False)
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, -GRAVITY))
        builder.replicate(arm, num_worlds)
        self.model = builder.finalize(device=self._wp_device)
        if self.model.joint_dof_count != DOF * num_worlds or self.model.body_count != DOF * num_worlds:
            raise RuntimeError("panda.xml: expected 7 revolute joints and 7 moving links per world")
        self.kin = PandaKinematics(self.model, panda_mjcf_path(), self.device)
        f = lambda a: torch.tensor(a, dtype=torch.float32, device=self.device)  # copies  # noqa: E731
        self.q_min = f(self.model.joint_limit_lower.numpy()[:DOF])
        self.q_max = f(self.model.joint_limit_upper.numpy()[:DOF])
        self.viscous_nominal = f(self.model.joint_damping.numpy()[:DOF])  # the MJCF damping
        self.coulomb_nominal = f(COULOMB) * self.coulomb_scale
        self.tau_max = f(TAU_MAX)
        self._v_s = wp.from_torch(f(V_S))
        self._tau_max = wp.from_torch(self.tau_max)
        with torch_stream(self.device):
            self.model.joint_damping.zero_()  # friction is applied by our kernel
        self._base_inertial = {k: getattr(self.model, k).numpy().copy() for k in
                               ("body_mass", "body_com", "body_inertia")}
        self.solver = newton.solvers.SolverFeatherstone(self.model, angular_damping=0.0)
        self._own_buffers = tuple(getattr(self.solver, k) for k in ("M", "J", "P", "H", "L"))
        self.control = self.model.control()
        self._fast_states = None

        self.spec = SceneSpec(
            name="franka", state_dim=2 * DOF, control_dim=DOF, measurement_dim=2 * DOF + 3 + 3 * obstacles,
            learn_dim=2 * DOF,
            config_dim=DOF, dt=float(dt), horizon=horizon, control_min=tuple(-t for t in TAU_MAX),
            control_max=TAU_MAX,
            constraint_names=tuple(f"joint{j + 1}_limit" for j in range(DOF)) + ("table",)
            + tuple(f"cube{k + 1}" for k in range(obstacles)), goal_tolerance=0.02, relative_degree=2)
        self.sensors = FrankaSensors(self.kin, obstacles)
        n = num_worlds
        self._step_op = WarpOp(self._step_fn, (wp.float32, wp.float32), (((n, 2 * DOF), wp.float32),))
        self.reset(seed)

    # -- episode ------------------------------------------------------------------------------
    def _sample_trials(self, g: torch.Generator, n: int):
        """Rejection-sample ``n`` (q_start [n, 7], q_goal [n, 7], cube centres [n, K, 3]) by the
        protocol, in rounds of candidate trials."""
        lo, hi = torch.tensor(Q_SAMPLE_LOW), torch.tensor(Q_SAMPLE_HIGH)
        kin_cpu = self.kin if self.device.type == "cpu" else None
        keep = []
        count, rounds = 0, 0
        s_grid = torch.linspace(0.0, 1.0, 21)
        half = torch.full((3,), self.cube_half)
        clear = self.d_safe + START_CLEARANCE
        while count < n:
            rounds += 1
            if rounds > 200:
                raise RuntimeError("reset: could not sample enough valid trials")
            m = 4 * n + 64
            q0 = lo + (hi - lo) * torch.rand(m, DOF, generator=g)
            qg = lo + (hi - lo) * torch.rand(m, DOF, generator=g)
            frac = 0.4 + 0.2 * torch.rand(m, generator=g)
            path_q = q0[:, None] + s_grid[None, :, None] * (qg - q0)[:, None]  # [m, S, 7]
            qs = q0 + frac[:, None] * (qg - q0)
            with torch.no_grad():
                pts = self._fk_cpu(torch.cat([path_q.reshape(-1, DOF), qs], 0), kin_cpu)
            path = pts[:m * len(s_grid)].reshape(m, len(s_grid), 3)
            centres = [pts[m * len(s_grid):]]
            p0, pg = path[:, 0], path[:, -1]
            ok = (((pg - p0).norm(dim=1) >= MIN_PATH)
                  & (path[:, :, 2].min(1).values >= TABLE_CLEARANCE + START_CLEARANCE))
            box_lo = torch.minimum(p0, pg) - torch.tensor([EXTRA_SPREAD, EXTRA_SPREAD, 0.0])
            box_hi = torch.maximum(p0, pg) + torch.tensor([EXTRA_SPREAD, EXTRA_SPREAD, 0.0])
            box_lo[:, 2], box_hi[:, 2] = CUBE_Z
            for k in range(self.num_obstacles):
                if k:  # candidates [m, C, 3] in the start-goal box; the first valid one per trial
                    cand = box_lo[:, None] + (box_hi - box_lo)[:, None] * torch.rand(m, 16, 3, generator=g)
                    valid = torch.ones(cand.shape[:2], dtype=torch.bool)
                    for c in centres:
                        valid &= box_barrier(cand, c[:, None], 2 * half) >= MIN_GAP
                    centres.append(cand[torch.arange(m), valid.int().argmax(1)])
                    ok &= valid.any(1)
                c = centres[-1]
                r_xy = c[:, :2].norm(dim=1)
                ok &= ((c[:, 2] >= CUBE_Z[0]) & (c[:, 2] <= CUBE_Z[1]) & (r_xy >= REACH[0]) & (r_xy <= REACH[1])
                       & (box_barrier(p0, c, half) >= clear) & (box_barrier(pg, c, half) >= clear))
            idx = torch.nonzero(ok)[:, 0]
            keep.append((q0[idx], qg[idx], torch.stack(centres, 1)[idx]))
            count += len(idx)
        q0, qg, centres = (torch.cat(t, 0)[:n] for t in zip(*keep))
        return q0, qg, centres

    def _fk_cpu(self, q: torch.Tensor, kin_cpu) -> torch.Tensor:
        if kin_cpu is not None:
            return kin_cpu.flange_position(q)
        return self.kin.flange_position(q.to(self.device)).cpu()

    def reset(self, seed: int) -> Episode:
        """Sample one trial per world (protocol in the module docstring), install it, return it."""
        g = torch.Generator().manual_seed(int(seed))
        n = self.num_worlds
        q0, qg, centres = self._sample_trials(g, n)

        def U(lo, hi, *shape):
            return lo + (hi - lo) * torch.rand(n, *shape, generator=g)

        s = self.friction_spread
        dev = self.device
        params = {
            "payload": U(0.0, self.payload_max),
            "viscous": self.viscous_nominal.cpu() * U(1 - s, 1 + s, DOF),
            "coulomb": self.coulomb_nominal.cpu() * U(1 - s, 1 + s, DOF),
        }
        with torch.no_grad():
            p_goal = self._fk_cpu(qg, self.kin if dev.type == "cpu" else None)
        x0 = torch.cat([q0, torch.zeros(n, DOF)], 1)
        episode = Episode(x0=x0.to(dev), goal=torch.cat([p_goal, qg], 1).to(dev),
                          obstacles=torch.cat([centres, torch.full((n, self.num_obstacles, 1), self.cube_half)],
                                              2).to(dev),
                          params={k: v.to(dev).float().contiguous() for k, v in params.items()}, seed=int(seed))
        self.set_episode(episode)
        return episode

    PARAM_SHAPES = {"payload": (), "viscous": (DOF,), "coulomb": (DOF,)}

    def set_episode(self, episode: Episode) -> None:
        """Install an episode's per-world parameters (payload into link 7's inertial properties,
        friction for the torque kernel)."""
        n, p = self.num_worlds, episode.params
        params = self.check_params(p)
        for k, t in params.items():
            if (t < 0).any():
                raise ValueError(f"params[{k!r}]: got a negative value; accepted: >= 0")
        k = self.num_obstacles
        if (episode.x0.shape != (n, 2 * DOF) or episode.goal.shape != (n, 3 + DOF)
                or episode.obstacles.shape != (n, k, 4)):
            raise ValueError(f"episode: x0, goal and obstacles need shapes ({n}, 14), ({n}, 10), ({n}, {k}, 4)")
        self.episode = episode
        self.sensors.set_environment(episode.obstacles[:, :, :3])
        self.params = params
        mass, com, inertia = self.kin.link_params(self.params["payload"])
        self.link_params = (mass, com, inertia)
        m = self.model
        with torch_stream(self.device):
            m.body_mass.assign(wp.from_torch(mass.reshape(-1).contiguous()))
            m.body_inv_mass.assign(wp.from_torch((1.0 / mass).reshape(-1).contiguous()))
            m.body_com.assign(wp.from_torch(com.reshape(-1, 3).contiguous(), dtype=wp.vec3))
            m.body_inertia.assign(wp.from_torch(inertia.reshape(-1, 3, 3).contiguous(), dtype=wp.mat33))
            m.body_inv_inertia.assign(wp.from_torch(torch.linalg.inv(inertia).reshape(-1, 3, 3).contiguous(),
                                                    dtype=wp.mat33))
        self.solver.notify_model_changed(newton.ModelFlags.BODY_INERTIAL_PROPERTIES)
        self._wp = {k: wp.from_torch(self.params[k]) for k in ("viscous", "coulomb")}

    # -- Warp program (run through sim.warp_call) ---------------------------------------------
    def _states(self, requires_grad: bool) -> list:
        if requires_grad:
            return [self.model.state(requires_grad=True) for _ in range(self.substeps + 1)]
        if self._fast_states is None:  # no tape: buffers may be reused between calls
            self._fast_states = [self.model.state(requires_grad=False) for _ in range(self.substeps + 1)]
        return self._fast_states

    def _integrate(self, x_in, u, x_out, requires_grad: bool) -> None:
        n, d = self.num_worlds, self._wp_device
        states = self._states(requires_grad)
        wp.launch(kf.state_to_joints, dim=(n, DOF), inputs=[x_in], outputs=[states[0].joint_q, states[0].joint_qd],
                  device=d)
        solver = self.solver
        for s in range(self.substeps):
            joint_f = wp.empty(n * DOF, dtype=float, device=d, requires_grad=requires_grad)
            wp.launch(kf.joint_torque, dim=(n, DOF),
                      inputs=[u, states[s].joint_qd, self._tau_max, self._wp["viscous"], self._wp["coulomb"],
                              self._v_s], outputs=[joint_f], device=d)
            self.control.joint_f = joint_f
            if requires_grad:  # this substep's own mass-matrix buffers (see the module docstring)
                solver.M, solver.J, solver.P, solver.H, solver.L = (
                    wp.zeros_like(b, requires_grad=True) for b in self._own_buffers)
            else:
                solver.M, solver.J, solver.P, solver.H, solver.L = self._own_buffers
            solver.step(states[s], states[s + 1], self.control, None, self.physics_dt)
        wp.launch(kf.joints_to_state, dim=(n, DOF), inputs=[states[-1].joint_q, states[-1].joint_qd],
                  outputs=[x_out], device=d)

    def _step_fn(self, ins, outs, requires_grad):
        self._integrate(ins[0], ins[1], outs[0], requires_grad)

    def newton_flange_position(self, q: torch.Tensor) -> torch.Tensor:
        """Flange position ``[N, 3]`` m from Newton's own forward kinematics (``newton.eval_fk``),
        an independent path to :meth:`position` (no gradient)."""
        self.check_tensor("q", q, DOF)
        n, d = self.num_worlds, self._wp_device
        state = self.model.state(requires_grad=False)
        x = torch.cat([q, torch.zeros_like(q)], 1).contiguous()
        out = torch.empty(n, 3, device=self.device)
        with torch_stream(self.device):
            wp.launch(kf.state_to_joints, dim=(n, DOF), inputs=[wp.from_torch(x)],
                      outputs=[state.joint_q, state.joint_qd], device=d)
            newton.eval_fk(self.model, state.joint_q, state.joint_qd, state)
            wp.launch(kf.flange_position, dim=n, inputs=[state.body_q, DOF - 1, wp.vec3(*self.kin.flange.tolist())],
                      outputs=[wp.from_torch(out, dtype=wp.vec3)], device=d)
        return out

    # -- dynamics -----------------------------------------------------------------------------
    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One control step: ``x [N, 14]``, joint torques ``u [N, 7]`` N m (clamped to ±τ_max:
        zero gradient beyond unless ``saturation="smooth"``, see
        :meth:`~bundlewarp.scenes.base.Scene.set_saturation`) -> ``x_next [N, 14]``.
        Differentiable in x and u (Warp tape, per-step solver buffers)."""
        self.check_tensor("x", x, 2 * DOF)
        self.check_tensor("u", u, DOF)
        return warp_call(self._step_op, x, self.saturate(u).contiguous())[0]

    def friction(self, qd: torch.Tensor, params: dict | None = None) -> torch.Tensor:
        """Joint friction torque ``b q̇ + f_c tanh(q̇ / v_s)`` [N m] ``[N, 7]`` (true per-world
        values, or ``params`` with ``viscous``/``coulomb``)."""
        p = self.params if params is None else params
        v_s = torch.tensor(V_S, device=qd.device)
        return p["viscous"] * qd + p["coulomb"] * torch.tanh(qd / v_s)

    def true_dynamics(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The true model ``ż = [q̇, q̈] [N, 14]`` of every world (payload, friction), by torch
        rigid-body dynamics of the same MJCF constants: usable as ``model`` in
        :func:`bundlewarp.mcbf.barrier_rows` (differentiable in z and u)."""
        q, qd = z[:, :DOF], z[:, DOF:]
        tau = torch.maximum(torch.minimum(u, self.tau_max), -self.tau_max) - self.friction(qd)
        return torch.cat([qd, self.kin.acceleration(q, qd, tau, self.link_params)], 1)

    # -- protocol -----------------------------------------------------------------------------
    def _joint_margin(self, q: torch.Tensor) -> torch.Tensor:
        c, r = 0.5 * (self.q_max + self.q_min), 0.5 * (self.q_max - self.q_min)
        return r - (q - c).abs()

    def _margins(self, q: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
        """``[N, 8 + K]``: joint margins [rad], the flange's height above the table minus
        :data:`TABLE_CLEARANCE` and its signed distance to each cube (``centres [N, K, 3]``)
        minus d_safe [m]."""
        p = self.kin.flange_position(q)
        cubes = box_barrier(p[:, None], centres, torch.full((3,), self.cube_half, device=q.device), self.d_safe)
        return torch.cat([self._joint_margin(q), p[:, 2:] - TABLE_CLEARANCE, cubes], 1)

    def constraints(self, x: torch.Tensor) -> torch.Tensor:
        """``h [N, 8 + K]``: joint-limit margins [rad], table and cube clearances [m] (true cubes)."""
        return self._margins(x[:, :DOF], self.episode.obstacles[:, :, :3])

    def dynamics_prior(self) -> NominalArmDynamics:
        """The nominal rigid-body model (:class:`NominalArmDynamics`) as a prior for the learner."""
        return NominalArmDynamics(self.kin, self.viscous_nominal, self.coulomb_nominal)

    def learn_state(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def symmetry(self) -> Translation:
        """Rotation of the whole arm about the vertical base axis: the joint-space dynamics do
        not depend on q1 (gravity is vertical; payload and friction are per joint)."""
        return Translation((0,))

    def position(self, x: torch.Tensor) -> torch.Tensor:
        """Flange position ``[N, 3]`` m (what the goal refers to)."""
        return self.kin.flange_position(x[:, :DOF])

    def constraint_units(self) -> tuple[str, ...]:
        """Joint limits in rad, the table and the cubes in m."""
        return ("rad",) * DOF + ("m",) * (len(self.spec.constraint_names) - DOF)

    def obstacle_boxes(self, episode: Episode):
        """The cubes: ``(centres [N, K, 3], half extents [N, K, 3])`` m."""
        centres = episode.obstacles[:, :, :3]
        return centres, episode.obstacles[:, :, 3:4].expand_as(centres)

    def obstacle_spheres(self, episode: Episode):
        """The cubes as their circumscribed spheres: ``(centres [N, K, 3], radii [N, K])`` m."""
        return episode.obstacles[:, :, :3], episode.obstacles[:, :, 3] * math.sqrt(3.0)

    def goal_velocity(self, q: torch.Tensor, q_goal: torch.Tensor) -> torch.Tensor:
        """Joint velocity ``[N, 7]`` rad/s along the straight joint-space line to ``q_goal``:
        ``(k_p/k_d)(q_goal − q)`` scaled uniformly so that its largest entry is ≤ v_max."""
        v = (self.k_p / self.k_d) * (q_goal - q)
        return v * (self.v_max / v.abs().max(dim=1, keepdim=True).values.clamp_min(1e-9)).clamp_max(1.0)

    def limit_velocity(self, q: torch.Tensor) -> torch.Tensor:
        """Per-joint limit-avoidance velocity ``k_lim [(ε − (q − q_min))₊ − (ε − (q_max − q))₊]``
        ``[N, 7]`` rad/s (``ε =`` :data:`LIMIT_ZONE`, ``k_lim =`` :data:`LIMIT_GAIN`)."""
        return LIMIT_GAIN * ((LIMIT_ZONE - (q - self.q_min)).clamp_min(0.0)
                             - (LIMIT_ZONE - (self.q_max - q)).clamp_min(0.0))

    def computed_torque(self, z: torch.Tensor, v_des: torch.Tensor) -> torch.Tensor:
        """Computed torque with NOMINAL constants (no payload, nominal friction) tracking the joint
        velocity ``v_des [N, 7]``: ``q̈_des = k_d(v_des − q̇)``, ``τ = M(q) q̈_des + h(q, q̇) + b q̇ +
        f_c tanh(v_des / v_s)`` [N m] ``[N, 7]``, clamped to ±τ_max. ``z = [q, q̇] [N, 14]``."""
        q, qd = z[:, :DOF], z[:, DOF:]
        a_des = self.k_d * (v_des - qd)
        M, h = self.kin.dynamics_terms(q, qd, self.kin.link_params(None))
        tau = (M @ a_des[..., None])[..., 0] + h
        v_s = torch.tensor(V_S, device=q.device)
        tau = tau + self.viscous_nominal * qd + self.coulomb_nominal * torch.tanh(v_des / v_s)
        return torch.maximum(torch.minimum(tau, self.tau_max), -self.tau_max)

    def fallback_action(self, obs, hold: torch.Tensor | None = None) -> torch.Tensor:
        """Brake and hold: :meth:`computed_torque` from ``obs.z_hat`` toward zero joint velocity,
        or with ``hold [N, 14]`` toward :meth:`goal_velocity` back to the held joints
        ``hold[:, :7]``; ``τ = M(q̂) k_d (v_des − q̂̇) + h(q̂, q̂̇) + b q̂̇`` [N m] ``[N, 7]``: gravity
        and Coriolis compensated with the nominal constants, clamped to ±τ_max. Joint speeds
        decay at k_d = 20 1/s (≤ v_max/k_d = 0.05 rad further per joint from the speed limit).
        The unmodelled payload (≤ 0.2 kg) makes the velocity loop alone sag at up to ~0.03 rad/s;
        the hold's position loop (k_p = 100 1/s²) leaves a static offset of a few mrad instead."""
        z = obs.z_hat
        v_des = torch.zeros_like(z[:, DOF:]) if hold is None else self.goal_velocity(z[:, :DOF], hold[:, :DOF])
        return self.computed_torque(z, v_des)

    def nominal_controller(self, z_hat: torch.Tensor, episode: Episode) -> torch.Tensor:
        """Straight at the goal configuration ``episode.goal[:, 3:]`` (blind to the cubes):
        :meth:`computed_torque` of :meth:`goal_velocity` (the path stays on the joint-space line)
        plus :meth:`limit_velocity` (zero on the sampling box, which lies ≥ 0.3 rad > ε inside
        every limit, so the protocol's path is unchanged). The uniform scaling alone leaves a joint
        with a small error almost no restoring action while others move, so a disturbance (the
        filter's correction, the data's excitation) could push it into its end stop."""
        q = z_hat[:, :DOF]
        return self.computed_torque(z_hat, self.goal_velocity(q, episode.goal[:, 3:]) + self.limit_velocity(q))

    def success(self, record: dict[str, torch.Tensor]) -> torch.Tensor:
        """Final flange position within ``goal_tolerance`` (2 cm) of the goal. ``record["x"]
        [T+1, N, 14]``; the goal is ``record["goal"]`` if present, else the current episode's."""
        goal = record.get("goal", self.episode.goal)
        return (self.position(record["x"][-1]) - goal[:, :3]).norm(dim=1) <= self.spec.goal_tolerance

    # -- mCBF hooks (measurements only) -------------------------------------------------------
    def state_measurement(self, y: torch.Tensor, radius: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``z_meas = [q, q̇]`` from the ``q`` and ``qd`` blocks; each component's error is at most
        its block's ball radius, so ``z_radius [N, 14]`` is that radius."""
        s = slice(0, 2 * DOF)
        return y[:, s], radius[:, s]

    def environment_estimate(self, y: torch.Tensor, radius: torch.Tensor, z_meas: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """The cameras' cube centres ``env [N, 3K]`` m (cube k in columns 3k..3k+2) and their
        radius bounds ``[N, K]`` m, from the ``cube1..cubeK`` blocks of ``y``."""
        s = slice(2 * DOF + 3, None)
        return y[:, s], radius[:, s][:, ::3]

    def barrier(self, z: torch.Tensor, env: torch.Tensor) -> torch.Tensor:
        """``b0 [N, 8 + K]``: joint-limit margins ``r − |q − c|`` [rad], the table clearance and the
        flange's signed distance to each cube centred at ``env [N, 3K]`` minus d_safe [m] (torch FK
        of the MJCF kinematics)."""
        return self._margins(z[:, :DOF], env.reshape(env.shape[0], -1, 3))
