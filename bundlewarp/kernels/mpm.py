"""3-D MLS-MPM (APIC transfer, quadratic B-splines) for many soft bodies at once. Pure Warp.

One body ("world") per grid: particles of all worlds live in one flat array ``[N*P]`` (world
``w`` owns ``[w*P, (w+1)*P)``), grids are ``[N, Gx, Gy, Gz]`` arrays. Each grid follows its body:
before every MPM step (a run of substeps with the actuation held) :meth:`MPMSolver.update_origins`
centres the grid's horizontal window on the body's bounding box, snapped to whole cells; the
vertical window is fixed so that the ground plane ``z = 0`` sits ``GROUND_LAYERS`` cells above the
grid's bottom. Walls bound the arena at ``|x|, |y| <= arena_half``.

Substep (dt, cell size dx, particle volume V, mass m = ρV):

- P2G: Kirchhoff stress ``τ = μ(F Fᵀ − I) + λ log(J) I + s·a·(F m_g)(F m_g)ᵀ`` (neo-Hookean,
  ``P = μ(F − F⁻ᵀ) + λ log(J) F⁻ᵀ`` with ``τ = P Fᵀ``, plus an active fibre tension of strength
  ``s`` [Pa] and activation ``a ∈ [0, 1]`` along the group's rest fibre direction ``m_g``);
  scatter ``w (m v + (m C − 4 dt V τ / dx²) Δx)`` and ``w m`` to the 3x3x3 stencil as one vec4
  (momentum, mass) per node: one atomic add instead of two.
- grid: ``v = p / m + dt g`` on nodes with ``m > 1e-6`` kg (smaller masses make gradients NaN);
  nodes at ``z <= 0`` obey Coulomb friction with coefficient ``friction`` against the ground when
  moving into it; wall nodes lose their outward velocity.
- G2P: ``v ← Σ w v_i``, ``C ← 4/dx² Σ w v_i ⊗ Δx``, ``x ← x + dt v``, ``F ← (I + dt C) F``.

Safety: Warp does no bounds checks on CPU, so every grid index is clamped into the grid and a NaN
position is mapped to a valid cell. A world whose particle leaves its grid window, turns
non-finite, moves more than one cell in a substep or reaches ``J ∉ [J_MIN, J_MAX]`` gets its
``fail`` flag set (an int per world); its numbers are then meaningless but the process is safe.

Gradients: every stencil loop has a compile-time bound (unrolled), so Warp's adjoints are exact;
:meth:`MPMSolver.run` with ``record=True`` gives every substep its own buffers so a ``wp.Tape``
replays correctly.
"""

from __future__ import annotations

import numpy as np
import warp as wp

__all__ = ["MPMSolver", "GROUND_LAYERS", "J_MIN", "J_MAX", "MASS_EPS"]

STENCIL = wp.constant(3)
GROUND_LAYERS = 3  # grid cells below the ground plane
MASS_EPS = wp.constant(1.0e-6)  # kg: grid nodes lighter than this are empty
J_MIN = 0.05
J_MAX = 20.0
BIG = 1 << 29


@wp.func
def _stencil_weights(fx: wp.vec3):
    """Quadratic B-spline weights: row r of the result holds the weights of offset r per axis."""
    a = wp.vec3(1.5) - fx
    b = fx - wp.vec3(1.0)
    c = fx - wp.vec3(0.5)
    return wp.mat33(0.5 * a[0] * a[0], 0.5 * a[1] * a[1], 0.5 * a[2] * a[2],
                    0.75 - b[0] * b[0], 0.75 - b[1] * b[1], 0.75 - b[2] * b[2],
                    0.5 * c[0] * c[0], 0.5 * c[1] * c[1], 0.5 * c[2] * c[2])


@wp.func
def _stencil(X: wp.vec3):
    """The 3x3x3 stencil of a point at ``X`` (cell units): its offset ``fx`` from the base node,
    the weights (:func:`_stencil_weights`) and the base node's integer indices."""
    base_f = wp.vec3(wp.floor(X[0] - 0.5), wp.floor(X[1] - 0.5), wp.floor(X[2] - 0.5))
    fx = X - base_f
    return fx, _stencil_weights(fx), int(base_f[0]), int(base_f[1]), int(base_f[2])


@wp.func
def _grid_coord(x: wp.vec3, origin: wp.vec3, inv_dx: float, gx: int, gy: int, gz: int):
    """Position in cell units relative to the grid origin, clamped so the stencil stays inside
    ``[0, G)`` per axis; returns ``(X, ok)`` with ``ok = 0`` if it had to clamp (or x was NaN)."""
    X = (x - origin) * inv_dx
    ok = int(1)
    hi = wp.vec3(float(gx) - 1.5001, float(gy) - 1.5001, float(gz) - 1.5001)
    for d in range(STENCIL):
        if not (X[d] >= 0.5 and X[d] <= hi[d]):  # NaN fails both tests
            ok = 0
            if X[d] > hi[d]:
                X[d] = hi[d]
            else:
                X[d] = 0.5
    return X, ok


@wp.kernel
def clear_bounds(lo: wp.array2d(dtype=wp.int32), hi: wp.array2d(dtype=wp.int32)):
    w, d = wp.tid()
    lo[w, d] = BIG
    hi[w, d] = -BIG


@wp.kernel
def particle_bounds(x: wp.array(dtype=wp.vec3), num_particles: int, inv_dx: float,
                    lo: wp.array2d(dtype=wp.int32), hi: wp.array2d(dtype=wp.int32)):
    """Per-world bounding box of the particles in whole cells (non-finite positions skipped)."""
    p = wp.tid()
    w = p // num_particles
    for d in range(2):
        c = x[p][d] * inv_dx
        if c > -1.0e6 and c < 1.0e6:
            ci = int(wp.floor(c))
            wp.atomic_min(lo, w, d, ci)
            wp.atomic_max(hi, w, d, ci)


@wp.kernel
def grid_origins(lo: wp.array2d(dtype=wp.int32), hi: wp.array2d(dtype=wp.int32), gx: int, gy: int, dx: float,
                 origin: wp.array(dtype=wp.vec3)):
    """Centre each world's horizontal window on its bounding box; the ground sits GROUND_LAYERS
    cells above the bottom of the window."""
    w = wp.tid()
    ox = float(0)
    oy = float(0)
    if lo[w, 0] <= hi[w, 0]:
        ox = float((lo[w, 0] + hi[w, 0]) // 2 - gx // 2) * dx
        oy = float((lo[w, 1] + hi[w, 1]) // 2 - gy // 2) * dx
    origin[w] = wp.vec3(ox, oy, -float(GROUND_LAYERS) * dx)


@wp.kernel
def p2g(x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), C: wp.array(dtype=wp.mat33),
        F: wp.array(dtype=wp.mat33), act: wp.array2d(dtype=float), group: wp.array(dtype=wp.int32),
        fibre: wp.array(dtype=wp.vec3), mu: wp.array(dtype=float), lam: wp.array(dtype=float),
        muscle: wp.array(dtype=float), origin: wp.array(dtype=wp.vec3), num_particles: int,
        dx: float, dt: float, p_vol: float, p_mass: float,
        grid_pm: wp.array4d(dtype=wp.vec4), fail: wp.array(dtype=wp.int32)):
    p = wp.tid()
    w = p // num_particles
    g = group[p % num_particles]
    inv_dx = 1.0 / dx
    X, ok = _grid_coord(x[p], origin[w], inv_dx, grid_pm.shape[1], grid_pm.shape[2], grid_pm.shape[3])
    Fp = F[p]
    J = wp.determinant(Fp)
    if ok == 0 or not (J >= J_MIN and J <= J_MAX):
        fail[w] = 1
    J = wp.clamp(J, J_MIN, J_MAX)
    ident = wp.identity(n=3, dtype=float)
    fm = Fp * fibre[g]
    a = wp.clamp(act[w, g], 0.0, 1.0)
    tau = mu[w] * (Fp * wp.transpose(Fp) - ident) + lam[w] * wp.log(J) * ident \
        + muscle[w] * a * wp.outer(fm, fm)
    affine = (-4.0 * dt * p_vol * inv_dx * inv_dx) * tau + p_mass * C[p]
    mv = p_mass * v[p]
    fx, W, b0, b1, b2 = _stencil(X)
    for i in range(STENCIL):
        for j in range(STENCIL):
            for k in range(STENCIL):
                weight = W[i, 0] * W[j, 1] * W[k, 2]
                dpos = (wp.vec3(float(i), float(j), float(k)) - fx) * dx
                q = weight * (mv + affine * dpos)
                wp.atomic_add(grid_pm, w, b0 + i, b1 + j, b2 + k, wp.vec4(q[0], q[1], q[2], weight * p_mass))


@wp.kernel
def grid_update(grid_pm: wp.array4d(dtype=wp.vec4),
                origin: wp.array(dtype=wp.vec3), dx: float, dt: float, gravity: float, friction: float,
                arena_half: float, grid_v: wp.array4d(dtype=wp.vec3)):
    w, i, j, k = wp.tid()
    pm = grid_pm[w, i, j, k]
    m = pm[3]
    out = wp.vec3(0.0)
    if m > MASS_EPS:
        vel = wp.vec3(pm[0], pm[1], pm[2]) / m + wp.vec3(0.0, 0.0, -dt * gravity)
        node = origin[w] + wp.vec3(float(i), float(j), float(k)) * dx
        if node[2] <= 0.0 and vel[2] < 0.0:
            vn = vel[2]
            vt = wp.vec3(vel[0], vel[1], 0.0)
            speed = wp.sqrt(wp.dot(vt, vt) + 1.0e-20)
            if speed <= -friction * vn:
                vel = wp.vec3(0.0)
            else:
                vel = vt * (1.0 + friction * vn / speed)
        if (node[0] <= -arena_half and vel[0] < 0.0) or (node[0] >= arena_half and vel[0] > 0.0):
            vel = wp.vec3(0.0, vel[1], vel[2])
        if (node[1] <= -arena_half and vel[1] < 0.0) or (node[1] >= arena_half and vel[1] > 0.0):
            vel = wp.vec3(vel[0], 0.0, vel[2])
        out = vel
    grid_v[w, i, j, k] = out


@wp.kernel
def g2p(x: wp.array(dtype=wp.vec3), F: wp.array(dtype=wp.mat33), grid_v: wp.array4d(dtype=wp.vec3),
        origin: wp.array(dtype=wp.vec3), num_particles: int, dx: float, dt: float,
        x_out: wp.array(dtype=wp.vec3), v_out: wp.array(dtype=wp.vec3), C_out: wp.array(dtype=wp.mat33),
        F_out: wp.array(dtype=wp.mat33), fail: wp.array(dtype=wp.int32)):
    p = wp.tid()
    w = p // num_particles
    inv_dx = 1.0 / dx
    X, ok = _grid_coord(x[p], origin[w], inv_dx, grid_v.shape[1], grid_v.shape[2], grid_v.shape[3])
    fx, W, b0, b1, b2 = _stencil(X)
    vel = wp.vec3(0.0)
    Cn = wp.mat33(0.0)
    for i in range(STENCIL):
        for j in range(STENCIL):
            for k in range(STENCIL):
                weight = W[i, 0] * W[j, 1] * W[k, 2]
                gv = grid_v[w, b0 + i, b1 + j, b2 + k]
                vel += weight * gv
                Cn += (4.0 * inv_dx * weight) * wp.outer(gv, wp.vec3(float(i), float(j), float(k)) - fx)
    if ok == 0 or not (wp.length(vel) * dt <= dx):  # also catches NaN
        fail[w] = 1
    x_out[p] = x[p] + dt * vel
    v_out[p] = vel
    C_out[p] = Cn
    F_out[p] = (wp.identity(n=3, dtype=float) + dt * Cn) * F[p]


class _Substep:
    """Buffers of one substep: grid (momentum + mass as vec4, velocity) and the particle state it makes."""

    def __init__(self, solver: "MPMSolver", requires_grad: bool):
        n, d, shape = solver.num_worlds, solver.device, solver.grid_shape
        full = (n, *shape)
        self.grid_pm = wp.zeros(full, dtype=wp.vec4, device=d, requires_grad=requires_grad)
        self.grid_v = wp.zeros(full, dtype=wp.vec3, device=d, requires_grad=requires_grad)
        m = n * solver.num_particles
        self.x = wp.empty(m, dtype=wp.vec3, device=d, requires_grad=requires_grad)
        self.v = wp.empty(m, dtype=wp.vec3, device=d, requires_grad=requires_grad)
        self.C = wp.empty(m, dtype=wp.mat33, device=d, requires_grad=requires_grad)
        self.F = wp.empty(m, dtype=wp.mat33, device=d, requires_grad=requires_grad)


class MPMSolver:
    """The substep driver for ``num_worlds`` copies of one particle body.

    Args:
        num_worlds: N. group: ``[P]`` int muscle group of each particle (0..G-1).
        fibres: ``[G, 3]`` unit fibre directions (rest frame = world frame at rest) per group.
        particle_volume: V [m³] per particle; density: ρ [kg/m³].
        dx: grid cell [m]. grid_shape: (Gx, Gy, Gz) cells per world window.
        gravity [m/s²], friction (Coulomb coefficient against the ground), arena_half [m].
        device: a Warp device.
    """

    def __init__(self, num_worlds: int, group: np.ndarray, fibres: np.ndarray, particle_volume: float,
                 density: float, dx: float, grid_shape: tuple[int, int, int], gravity: float = 9.81,
                 friction: float = 5.0, arena_half: float = 1.0, device=None):
        self.num_worlds = int(num_worlds)
        self.num_particles = int(len(group))
        self.device = wp.get_device(device)
        self.dx = float(dx)
        self.grid_shape = tuple(int(g) for g in grid_shape)
        self.p_vol = float(particle_volume)
        self.p_mass = float(particle_volume * density)
        self.gravity, self.friction, self.arena_half = float(gravity), float(friction), float(arena_half)
        self.group = wp.array(np.asarray(group, dtype=np.int32), dtype=wp.int32, device=self.device)
        self.fibre = wp.array(np.asarray(fibres, dtype=np.float32), dtype=wp.vec3, device=self.device)
        self._lo = wp.empty((self.num_worlds, 2), dtype=wp.int32, device=self.device)
        self._hi = wp.empty((self.num_worlds, 2), dtype=wp.int32, device=self.device)
        self._scratch = None  # two reusable substeps for runs without a tape

    def update_origins(self, x: wp.array, origin: wp.array) -> None:
        """Write each world's grid origin ``[N]`` (vec3, m) for particle positions ``x [N*P]``."""
        n, d = self.num_worlds, self.device
        wp.launch(clear_bounds, dim=(n, 2), inputs=[self._lo, self._hi], device=d, record_tape=False)
        wp.launch(particle_bounds, dim=x.shape[0], inputs=[x, self.num_particles, 1.0 / self.dx, self._lo, self._hi],
                  device=d, record_tape=False)
        wp.launch(grid_origins, dim=n, inputs=[self._lo, self._hi, self.grid_shape[0], self.grid_shape[1], self.dx],
                  outputs=[origin], device=d, record_tape=False)

    def substep(self, x, v, C, F, act, mu, lam, muscle, origin, dt: float, buf: _Substep, fail: wp.array) -> None:
        """One substep from ``(x, v, C, F)`` into ``buf.(x, v, C, F)``; ``act [N, G]``."""
        d, m = self.device, x.shape[0]
        if self._scratch is not None and buf in self._scratch:
            buf.grid_pm.zero_()
        wp.launch(p2g, dim=m, inputs=[x, v, C, F, act, self.group, self.fibre, mu, lam, muscle, origin,
                                      self.num_particles, self.dx, dt, self.p_vol, self.p_mass],
                  outputs=[buf.grid_pm, fail], device=d)
        wp.launch(grid_update, dim=(self.num_worlds, *self.grid_shape),
                  inputs=[buf.grid_pm, origin, self.dx, dt, self.gravity, self.friction, self.arena_half],
                  outputs=[buf.grid_v], device=d)
        wp.launch(g2p, dim=m, inputs=[x, F, buf.grid_v, origin, self.num_particles, self.dx, dt],
                  outputs=[buf.x, buf.v, buf.C, buf.F, fail], device=d)

    def run(self, state, acts, mu, lam, muscle, substeps: int, dt: float, fail: wp.array, record: bool,
            origins: list | None = None):
        """Advance ``len(acts)`` MPM steps of ``substeps`` substeps each.

        state: ``(x, v, C, F)`` Warp arrays ``[N*P]``; acts: a list of ``[N, G]`` activation arrays,
        one per step (held across its substeps). ``record=True``: every substep gets fresh
        buffers (call it under a ``wp.Tape``); otherwise two scratch buffers are reused.
        origins: grid origins per step to replay (from an earlier run); ``None`` computes them.
        Returns ``(final_state, origins, buffers)``; ``buffers`` keeps the recorded arrays alive.
        """
        if not record and self._scratch is None:
            self._scratch = (_Substep(self, False), _Substep(self, False))
        new_origins = origins is None
        origins = [] if new_origins else origins
        kept = []
        x, v, C, F = state
        k = 0
        for s, act in enumerate(acts):
            if new_origins:
                o = wp.empty(self.num_worlds, dtype=wp.vec3, device=self.device)
                self.update_origins(x, o)
                origins.append(o)
            for _ in range(substeps):
                buf = _Substep(self, True) if record else self._scratch[k % 2]
                k += 1
                self.substep(x, v, C, F, act, mu, lam, muscle, origins[s], dt, buf, fail)
                if record:
                    kept.append(buf)
                x, v, C, F = buf.x, buf.v, buf.C, buf.F
        return (x, v, C, F), origins, kept
