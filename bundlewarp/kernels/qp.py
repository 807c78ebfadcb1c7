"""Batched exact small QPs, one world per thread: the safety filter's projection

    minimise ‖w − w_nom‖²  subject to  a_j·w ≥ l_j (c rows),  w_lo ≤ w ≤ w_hi,   w = u / scale,

solved by the Goldfarb–Idnani dual active-set method (H = I, so J is orthogonal; rank-one QR
updates by Givens rotations; the box as 2n one-sided constraints, started from the box-only
optimum), in float64, on a per-world rescaled problem (box centred, widest half-width 1, rows of
unit norm computed safely: divided by max |a| before the norm).

When the rows and the box have no common point (certified by a Farkas combination of the rows),
the world gets the slack problem instead,

    minimise ‖v − v_nom‖² + ρ Σ_j max(0, l̂_j − â_j·v)²  over the box,

solved as the same QP in (v, s') with s' = √ρ s ≥ 0 and rows â_j·v + s'_j/√ρ ≥ l̂_j (H stays I).
For float32 outputs the hard problem is first solved against rows tightened by the rounding of u,
so that they still hold after the cast; the final check runs on the rounded u.

Every world ends with a KKT certificate (primal feasibility, dual feasibility, complementarity,
stationarity in rescaled units); a world whose certificate fails gets status REDO (for the
caller's reference path) and is counted in ``redo[0]``. A world with invalid input (NaN, +inf in
l, u_min > u_max, scale ≤ 0) is counted in ``bad[0]``. Float64 throughout; written for CPU and
CUDA alike, tested on CPU.

Shapes: N worlds, n controls, c rows, K = n + c (the slack problem's dimension); see :class:`Batch`.
"""

import ctypes
from typing import Callable

import warp as wp

MAX_CONTROLS = 16  # n the kernel accepts (beyond: the filter's general backend)
MAX_ROWS = 16  # c the kernel accepts

SOLVED = wp.constant(0)
SLACK = wp.constant(1)
FAILED = wp.constant(2)
REDO = wp.constant(3)  # certificate failed: re-solve by the reference path

ROW_TOL = wp.constant(wp.float64(1e-8))  # accepted row violation, rescaled units
KKT_TOL = wp.constant(wp.float64(1e-7))  # accepted stationarity / complementarity residual
ADD_TOL = wp.constant(wp.float64(1e-13))  # a constraint violated by more than this enters
DEP_TOL = wp.constant(wp.float64(1e-24))  # ‖J₂ᵀn‖² below this: n depends on the active normals
STEP_TOL = wp.constant(wp.float64(1e-14))  # dual direction entries above this limit the step
COMP_TOL = wp.constant(wp.float64(1e-12))  # an active constraint's gap, relative to max(1, |x|)
REL_TOL = wp.constant(wp.float64(1e-13))  # stationarity residual relative to the size of its terms
TINY = wp.constant(wp.float64(1e-290))  # magnitudes below this are lifted before taking a reciprocal
FAR = wp.constant(wp.float64(1e3))  # |v_nom| beyond this: a nominal far outside the box
FARKAS_TOL = wp.constant(wp.float64(1e-12))  # certified infeasibility margin per unit multiplier
F32_EPS = wp.constant(wp.float64(2.0**-23))  # float32 rounding bound (relative), with margin 2x


@wp.func
def _ndot(i: int, j: int, n: int, c: int, w: wp.float64, ah: wp.array3d(dtype=wp.float64),
          x: wp.array2d(dtype=wp.float64)):
    """n_j · x[i] for constraint j: rows [â_j, w e_j] (j < c), +e (box low), −e (box high), e_{n+j} (s' ≥ 0)."""
    if j < c:
        s = wp.float64(0.0)
        for m in range(n):
            s += ah[i, j, m] * x[i, m]
        if w > wp.float64(0.0):
            s += w * x[i, n + j]
        return s
    if j < c + n:
        return x[i, j - c]
    if j < c + 2 * n:
        return -x[i, j - c - n]
    return x[i, n + j - c - 2 * n]


@wp.func
def _bound(i: int, j: int, n: int, c: int, lh: wp.array2d(dtype=wp.float64),
           lo: wp.array2d(dtype=wp.float64), hi: wp.array2d(dtype=wp.float64)):
    """Right-hand side b_j of constraint j (−inf: inactive)."""
    INF = wp.float64(wp.inf)
    if j < c:
        return lh[i, j]
    if j < c + n:
        return lo[i, j - c]
    if j < c + 2 * n:
        return -hi[i, j - c - n]
    if lh[i, j - c - 2 * n] == -INF:
        return -INF
    return wp.float64(0.0)


@wp.func
def _jtn(i: int, j: int, n: int, c: int, K: int, w: wp.float64, ah: wp.array3d(dtype=wp.float64),
         J: wp.array3d(dtype=wp.float64), d: wp.array2d(dtype=wp.float64)):
    """d[i] = Jᵀ n_j."""
    for k in range(K):
        if j < c:
            s = wp.float64(0.0)
            for m in range(n):
                s += J[i, m, k] * ah[i, j, m]
            if w > wp.float64(0.0):
                s += w * J[i, n + j, k]
            d[i, k] = s
        elif j < c + n:
            d[i, k] = J[i, j - c, k]
        elif j < c + 2 * n:
            d[i, k] = -J[i, j - c - n, k]
        else:
            d[i, k] = J[i, n + j - c - 2 * n, k]


@wp.func
def _rotate_J(i: int, K: int, k1: int, k2: int, cg: wp.float64, sg: wp.float64, J: wp.array3d(dtype=wp.float64)):
    for m in range(K):
        a = J[i, m, k1]
        b = J[i, m, k2]
        J[i, m, k1] = cg * a + sg * b
        J[i, m, k2] = -sg * a + cg * b


@wp.func
def _goldfarb_idnani(i: int, n: int, c: int, K: int, w: wp.float64, max_iter: int,
                     ah: wp.array3d(dtype=wp.float64), lh: wp.array2d(dtype=wp.float64),
                     lo: wp.array2d(dtype=wp.float64), hi: wp.array2d(dtype=wp.float64),
                     x0: wp.array2d(dtype=wp.float64), x: wp.array2d(dtype=wp.float64),
                     J: wp.array3d(dtype=wp.float64), R: wp.array3d(dtype=wp.float64),
                     act: wp.array2d(dtype=wp.int32), lam: wp.array2d(dtype=wp.float64),
                     d: wp.array2d(dtype=wp.float64), z: wp.array2d(dtype=wp.float64),
                     r: wp.array2d(dtype=wp.float64), info: wp.array2d(dtype=wp.int32)):
    """min ½‖x − x0‖² s.t. n_j·x ≥ b_j over the constraints of _ndot (the slack set when w > 0).

    Writes x[i], the active set act[i, :q] with multipliers lam[i, :q] and info[i] = (outcome,
    q, iterations, p): outcome 0 optimal, 1 infeasible (n_p = Σ r_k n_act_k with r ≤ 0 in r[i]),
    2 iteration limit.
    """
    INF = wp.float64(wp.inf)
    M = c + 2 * n
    if w > wp.float64(0.0):
        M = 2 * c + 2 * n
    # start from the box-only optimum clip(x0): its violated bounds are active with multipliers
    # |x0 − clip(x0)| (dual feasible), J a signed permutation with them first, R = I
    q = int(0)
    for a in range(K):
        x[i, a] = x0[i, a]
        for e in range(K):
            J[i, a, e] = wp.float64(0.0)
    for m in range(n):
        if x0[i, m] < lo[i, m] or x0[i, m] > hi[i, m]:
            if x0[i, m] < lo[i, m]:
                act[i, q] = c + m
                lam[i, q] = lo[i, m] - x0[i, m]
                x[i, m] = lo[i, m]
                J[i, m, q] = wp.float64(1.0)
            else:
                act[i, q] = c + n + m
                lam[i, q] = x0[i, m] - hi[i, m]
                x[i, m] = hi[i, m]
                J[i, m, q] = wp.float64(-1.0)
            q += 1
    col = int(q)
    for a in range(K):
        if a >= n or (x0[i, a] >= lo[i, a] and x0[i, a] <= hi[i, a]):
            J[i, a, col] = wp.float64(1.0)
            col += 1
    for a in range(q):
        for e in range(q):
            R[i, a, e] = wp.float64(0.0)
        R[i, a, a] = wp.float64(1.0)
    it = int(0)
    outcome = int(-1)
    p = int(-1)
    while outcome < 0:
        p = int(-1)
        sp = wp.float64(-ADD_TOL)
        for j in range(M):
            b = _bound(i, j, n, c, lh, lo, hi)
            if b > -INF:
                s = _ndot(i, j, n, c, w, ah, x) - b
                if s < sp:
                    sp = s
                    p = j
        if p < 0:
            outcome = 0
            break
        lp = wp.float64(0.0)
        added = int(0)
        while added == 0:
            it += 1
            if it > max_iter:
                outcome = 2
                break
            _jtn(i, p, n, c, K, w, ah, J, d)
            zn = wp.float64(0.0)
            for k in range(q, K):
                zn += d[i, k] * d[i, k]
            for kk in range(q):
                k = q - 1 - kk
                s = d[i, k]
                for m in range(k + 1, q):
                    s -= R[i, k, m] * r[i, m]
                r[i, k] = s / R[i, k, k]
            t1 = wp.float64(INF)
            drop = int(-1)
            for k in range(q):
                if r[i, k] > STEP_TOL:
                    tk = lam[i, k] / r[i, k]
                    if tk < t1:
                        t1 = tk
                        drop = k
            t2 = wp.float64(INF)
            if zn > DEP_TOL:
                t2 = wp.max(-sp / zn, wp.float64(0.0))
            t = wp.min(t1, t2)
            if t == INF:
                outcome = 1
                break
            for k in range(q):
                lam[i, k] = lam[i, k] - t * r[i, k]
            lp += t
            if t2 < INF:
                for a in range(K):
                    za = wp.float64(0.0)
                    for k in range(q, K):
                        za += J[i, a, k] * d[i, k]
                    x[i, a] = x[i, a] + t * za
            if t2 <= t1:  # full step: p joins the active set
                for kk in range(K - 1 - q):
                    k = K - 1 - kk
                    ga = d[i, k - 1]
                    gb = d[i, k]
                    if gb != wp.float64(0.0):
                        h = wp.sqrt(ga * ga + gb * gb)
                        _rotate_J(i, K, k - 1, k, ga / h, gb / h, J)
                        d[i, k - 1] = h
                        d[i, k] = wp.float64(0.0)
                for m in range(q + 1):
                    R[i, m, q] = d[i, m]
                act[i, q] = p
                lam[i, q] = lp
                q += 1
                added = 1
            else:  # partial step: drop the blocking constraint, restore R's triangle
                for k in range(drop, q - 1):
                    for m in range(k + 2):
                        R[i, m, k] = R[i, m, k + 1]
                    act[i, k] = act[i, k + 1]
                    lam[i, k] = lam[i, k + 1]
                q -= 1
                for k in range(drop, q):
                    ga = R[i, k, k]
                    gb = R[i, k + 1, k]
                    if gb != wp.float64(0.0):
                        h = wp.sqrt(ga * ga + gb * gb)
                        cg = ga / h
                        sg = gb / h
                        for col in range(k, q):
                            r1 = R[i, k, col]
                            r2 = R[i, k + 1, col]
                            R[i, k, col] = cg * r1 + sg * r2
                            R[i, k + 1, col] = -sg * r1 + cg * r2
                        _rotate_J(i, K, k, k + 1, cg, sg, J)
                sp = _ndot(i, p, n, c, w, ah, x) - _bound(i, p, n, c, lh, lo, hi)
        if outcome >= 0:
            break
    info[i, 0] = outcome
    info[i, 1] = q
    info[i, 2] = it
    info[i, 3] = p


@wp.func
def _kkt_ok(i: int, n: int, c: int, K: int, w: wp.float64, q: int,
            ah: wp.array3d(dtype=wp.float64), lh: wp.array2d(dtype=wp.float64),
            lo: wp.array2d(dtype=wp.float64), hi: wp.array2d(dtype=wp.float64),
            x0: wp.array2d(dtype=wp.float64), x: wp.array2d(dtype=wp.float64),
            act: wp.array2d(dtype=wp.int32), lam: wp.array2d(dtype=wp.float64), z: wp.array2d(dtype=wp.float64),
            g: wp.array2d(dtype=wp.float64)):
    """KKT certificate of the optimum x[i] that _goldfarb_idnani returned (its last scan is the primal
    check: no constraint violated by more than ADD_TOL) with active set act[i, :q] and multipliers
    lam[i, :q]: dual feasibility, complementarity, stationarity (z[i], g[i]: scratch).
    Stationarity is measured against the size of its terms (1e-13 of them, or KKT_TOL·max(1, |x0|));
    an active constraint holds to 1e-12·max(1, |x|) or has |λ·gap| ≤ KKT_TOL."""
    ok = bool(True)
    scale = wp.float64(1.0)
    xmax = wp.float64(1.0)
    for a in range(K):
        z[i, a] = x[i, a] - x0[i, a]
        g[i, a] = wp.abs(x[i, a]) + wp.abs(x0[i, a])
        scale = wp.max(scale, wp.abs(x0[i, a]))
        xmax = wp.max(xmax, wp.abs(x[i, a]))
    for k in range(q):
        j = act[i, k]
        mu = lam[i, k]
        if mu < -KKT_TOL:
            ok = False
        gap = _ndot(i, j, n, c, w, ah, x) - _bound(i, j, n, c, lh, lo, hi)
        if wp.abs(mu * gap) > KKT_TOL and wp.abs(gap) > COMP_TOL * xmax:
            ok = False
        # subtract mu n_j from the stationarity residual
        if j < c:
            for m in range(n):
                z[i, m] = z[i, m] - mu * ah[i, j, m]
                g[i, m] = g[i, m] + wp.abs(mu * ah[i, j, m])
            if w > wp.float64(0.0):
                z[i, n + j] = z[i, n + j] - mu * w
                g[i, n + j] = g[i, n + j] + wp.abs(mu * w)
        elif j < c + n:
            z[i, j - c] = z[i, j - c] - mu
            g[i, j - c] = g[i, j - c] + wp.abs(mu)
        elif j < c + 2 * n:
            z[i, j - c - n] = z[i, j - c - n] + mu
            g[i, j - c - n] = g[i, j - c - n] + wp.abs(mu)
        else:
            z[i, n + j - c - 2 * n] = z[i, n + j - c - 2 * n] - mu
            g[i, n + j - c - 2 * n] = g[i, n + j - c - 2 * n] + wp.abs(mu)
    for a in range(K):
        if not (wp.abs(z[i, a]) <= wp.max(KKT_TOL * scale, REL_TOL * g[i, a])):  # also catches NaN
            ok = False
    return ok


@wp.func
def _farkas_ok(i: int, n: int, c: int, q: int, p: int, ah: wp.array3d(dtype=wp.float64),
               lh: wp.array2d(dtype=wp.float64), lo: wp.array2d(dtype=wp.float64),
               hi: wp.array2d(dtype=wp.float64), act: wp.array2d(dtype=wp.int32),
               r: wp.array2d(dtype=wp.float64), g: wp.array2d(dtype=wp.float64)):
    """Certified infeasibility: row multipliers y ≥ 0 (1 for p, −r for the active rows) with
    Σ y_j l̂_j − max over the box of (Σ y_j â_j)·v > FARKAS_TOL Σ y_j (g[i]: scratch)."""
    for m in range(n):
        g[i, m] = wp.float64(0.0)
    total = wp.float64(0.0)
    rhs = wp.float64(0.0)
    for k in range(q + 1):
        j = int(p)
        y = wp.float64(1.0)
        if k < q:
            j = act[i, k]
            y = -r[i, k]
        if j < c:
            y = wp.max(y, wp.float64(0.0))
            total += y
            rhs += y * lh[i, j]
            for m in range(n):
                g[i, m] = g[i, m] + y * ah[i, j, m]
    box = wp.float64(0.0)
    for m in range(n):
        box += wp.max(g[i, m] * lo[i, m], g[i, m] * hi[i, m])
    return total > wp.float64(0.0) and rhs - box > FARKAS_TOL * total


@wp.func
def _rescale(i: int, n: int, c: int, out_f32: int, u_nom: wp.array2d(dtype=wp.float64), A: wp.array3d(dtype=wp.float64),
             l: wp.array2d(dtype=wp.float64), u_min: wp.array2d(dtype=wp.float64),
             u_max: wp.array2d(dtype=wp.float64), scale: wp.array2d(dtype=wp.float64),
             center: wp.array2d(dtype=wp.float64), sigma: wp.array1d(dtype=wp.float64),
             x0: wp.array2d(dtype=wp.float64), lo: wp.array2d(dtype=wp.float64),
             hi: wp.array2d(dtype=wp.float64), ah: wp.array3d(dtype=wp.float64),
             lh: wp.array2d(dtype=wp.float64), lt: wp.array2d(dtype=wp.float64)):
    """World i in rescaled units: w = u/scale = center + sigma v; lt = lh, or with out_f32 the rows
    tightened by the float32 rounding of u (so that they hold after the cast). Returns 0 valid
    input, 1 invalid, 2 infeasible already (a zero row with l > 0, or a row the box alone cannot meet)."""
    INF = wp.float64(wp.inf)
    valid = bool(True)
    half = wp.float64(0.0)
    for m in range(n):
        s = scale[i, m]
        a = u_min[i, m] / s
        b = u_max[i, m] / s
        if not (wp.isfinite(u_nom[i, m]) and wp.isfinite(s) and s > wp.float64(0.0) and wp.isfinite(a)
                and wp.isfinite(b) and a <= b):
            valid = False
        center[i, m] = wp.float64(0.5) * a + wp.float64(0.5) * b
        half = wp.max(half, wp.float64(0.5) * b - wp.float64(0.5) * a)
    if half <= wp.float64(0.0):
        half = wp.float64(1.0)
    half = wp.max(half, TINY)  # keeps 1/half finite
    sigma[i] = half
    inv_half = wp.float64(1.0) / half
    for m in range(n):
        inv_s = wp.float64(1.0) / scale[i, m]
        x0[i, m] = (u_nom[i, m] * inv_s - center[i, m]) * inv_half
        lo[i, m] = (u_min[i, m] * inv_s - center[i, m]) * inv_half
        hi[i, m] = (u_max[i, m] * inv_s - center[i, m]) * inv_half
    pre = bool(False)
    for j in range(c):
        if wp.isnan(l[i, j]) or l[i, j] == INF:
            valid = False
        big = wp.float64(0.0)
        for m in range(n):
            if not wp.isfinite(A[i, j, m]):
                valid = False
            big = wp.max(big, wp.abs(A[i, j, m] * scale[i, m]))
        if l[i, j] == -INF or not (big > wp.float64(0.0)) or not wp.isfinite(big):
            if big == wp.float64(0.0) and l[i, j] > wp.float64(0.0):
                pre = True
            lh[i, j] = -INF
            for m in range(n):
                ah[i, j, m] = wp.float64(0.0)
        else:
            norm2 = wp.float64(0.0)
            dot = wp.float64(0.0)
            lift = wp.where(big < TINY, wp.float64(1.0) / TINY, wp.float64(1.0))  # 1/big stays finite
            inv_big = wp.float64(1.0) / (big * lift)
            for m in range(n):
                a = A[i, j, m] * scale[i, m] * lift * inv_big
                ah[i, j, m] = a
                norm2 += a * a
                dot += a * center[i, m]
            norm = wp.sqrt(norm2)
            inv_norm = wp.float64(1.0) / norm  # norm >= 1: max |a| is 1
            reach = wp.float64(0.0)
            for m in range(n):
                a = ah[i, j, m] * inv_norm
                ah[i, j, m] = a
                reach += wp.max(a * lo[i, m], a * hi[i, m])
            lh[i, j] = (l[i, j] / big - dot) * inv_norm * inv_half
            if reach < lh[i, j] - FARKAS_TOL:
                pre = True
        lt[i, j] = lh[i, j]
        if out_f32 != 0 and lh[i, j] > -INF:
            for m in range(n):
                lt[i, j] = lt[i, j] + wp.abs(ah[i, j, m]) * F32_EPS * wp.max(
                    wp.abs(u_min[i, m]), wp.abs(u_max[i, m])) / (scale[i, m] * half)
    if not valid:
        return 1
    if pre:
        return 2
    return 0


@wp.func
def _finish(i: int, n: int, c: int, out_f32: int, prestatus: int, v: wp.array2d(dtype=wp.float64),
            A: wp.array3d(dtype=wp.float64), l: wp.array2d(dtype=wp.float64),
            u_min: wp.array2d(dtype=wp.float64), u_max: wp.array2d(dtype=wp.float64),
            scale: wp.array2d(dtype=wp.float64), center: wp.array2d(dtype=wp.float64),
            sigma: wp.array1d(dtype=wp.float64), ah: wp.array3d(dtype=wp.float64),
            lh: wp.array2d(dtype=wp.float64), u_out: wp.array2d(dtype=wp.float64),
            status: wp.array1d(dtype=wp.int8), solved: wp.array1d(dtype=wp.bool),
            infeasible: wp.array1d(dtype=wp.bool), slack: wp.array1d(dtype=wp.float64),
            vr: wp.array2d(dtype=wp.float64), redo: wp.array1d(dtype=wp.int32)):
    """u = scale (center + sigma v) in the box, rounded to the output dtype (float32 when out_f32),
    then checked AFTER the rounding: SOLVED needs every row to ROW_TOL (else FAILED); a non-finite
    v gives FAILED with u the box centre. slack[i]: max_j (l_j − a_j·u)⁺ in the rows' units.
    A world with prestatus REDO keeps that status and is counted in redo[0]."""
    INF = wp.float64(wp.inf)
    st = int(prestatus)
    inv_sigma = wp.float64(1.0) / sigma[i]
    finite = bool(True)
    for m in range(n):
        if not wp.isfinite(v[i, m]):
            finite = False
    if not finite:
        st = FAILED
    for m in range(n):
        vm = wp.float64(0.0)
        if finite:
            vm = v[i, m]
        u = scale[i, m] * (center[i, m] + sigma[i] * vm)
        if out_f32 != 0:
            u = wp.float64(wp.float32(u))
        u = wp.min(wp.max(u, u_min[i, m]), u_max[i, m])
        u_out[i, m] = u
        vr[i, m] = (u / scale[i, m] - center[i, m]) * inv_sigma
    worst = wp.float64(0.0)
    for j in range(c):
        if lh[i, j] > -INF:
            s = wp.float64(0.0)
            for m in range(n):
                s += ah[i, j, m] * vr[i, m]
            worst = wp.max(worst, lh[i, j] - s)
        if l[i, j] > -INF:
            s = wp.float64(0.0)
            for m in range(n):
                s += A[i, j, m] * u_out[i, m]
            slack[i] = wp.max(slack[i], l[i, j] - s)
    if st == SOLVED and worst > ROW_TOL:
        st = FAILED
    if st == REDO:
        wp.atomic_add(redo, 0, 1)
    status[i] = wp.int8(st)
    solved[i] = st == SOLVED
    infeasible[i] = st == SLACK


@wp.func
def _hard(i: int, n: int, c: int, max_iter: int, ah: wp.array3d(dtype=wp.float64),
          lb: wp.array2d(dtype=wp.float64), lo: wp.array2d(dtype=wp.float64), hi: wp.array2d(dtype=wp.float64),
          x0: wp.array2d(dtype=wp.float64), x: wp.array2d(dtype=wp.float64),
          J: wp.array3d(dtype=wp.float64), R: wp.array3d(dtype=wp.float64),
          act: wp.array2d(dtype=wp.int32), lam: wp.array2d(dtype=wp.float64),
          d: wp.array2d(dtype=wp.float64), z: wp.array2d(dtype=wp.float64),
          r: wp.array2d(dtype=wp.float64), info: wp.array2d(dtype=wp.int32), v: wp.array2d(dtype=wp.float64)):
    """The hard problem with row bounds lb[i]: SOLVED (certified optimum), SLACK (certified
    infeasible) or REDO (v[i]: scratch)."""
    zero = wp.float64(0.0)
    _goldfarb_idnani(i, n, c, n, zero, max_iter, ah, lb, lo, hi, x0, x, J, R, act, lam, d, z, r, info)
    if info[i, 0] == 0:
        if _kkt_ok(i, n, c, n, zero, info[i, 1], ah, lb, lo, hi, x0, x, act, lam, z, r):
            return SOLVED
        far = wp.float64(0.0)
        for m in range(n):
            far = wp.max(far, wp.abs(x0[i, m]))
        if far > FAR:
            # a far nominal cancels to O(|x0|·eps) off the rows: project that point again (well
            # scaled; the projection is nonexpansive, so no less accurate), in v as the new x0
            for m in range(n):
                v[i, m] = x[i, m]
            iters = info[i, 2]
            _goldfarb_idnani(i, n, c, n, zero, max_iter, ah, lb, lo, hi, v, x, J, R, act, lam, d, z, r, info)
            info[i, 2] = info[i, 2] + iters
            if info[i, 0] == 0 and _kkt_ok(i, n, c, n, zero, info[i, 1], ah, lb, lo, hi, v, x, act, lam, z, r):
                return SOLVED
    elif info[i, 0] == 1:
        if _farkas_ok(i, n, c, info[i, 1], info[i, 3], ah, lb, lo, hi, act, r, z):
            return SLACK
    return REDO


@wp.struct
class Batch:
    """Every array of one batch shape. Inputs (caller's units, float64): u_nom, u_min, u_max,
    scale [N,n]; A [N,c,n]; l [N,c] (−inf: inactive). Rescaled problem: center, x0 (v_nom, then
    zeros for the slack variables), lo, hi [N,n] / [N,K]; sigma [N]; ah [N,c,n]; lh, lt [N,c].
    Solver workspace: x, lam, d, z, r, v [N,K]; J, R [N,K,K]; act [N,K]; info [N,4]; prestatus [N]
    (a backend's status before the final check); pre [N] (1: infeasibility certain from the rescaling).
    Outputs: u_out [N,n], status, solved, infeasible, slack, iterations [N]; counters bad[0]
    (invalid input) and redo[0] (certificate failed), zeroed by the caller."""

    u_nom: wp.array2d(dtype=wp.float64)
    A: wp.array3d(dtype=wp.float64)
    l: wp.array2d(dtype=wp.float64)
    u_min: wp.array2d(dtype=wp.float64)
    u_max: wp.array2d(dtype=wp.float64)
    scale: wp.array2d(dtype=wp.float64)
    center: wp.array2d(dtype=wp.float64)
    sigma: wp.array1d(dtype=wp.float64)
    x0: wp.array2d(dtype=wp.float64)
    lo: wp.array2d(dtype=wp.float64)
    hi: wp.array2d(dtype=wp.float64)
    ah: wp.array3d(dtype=wp.float64)
    lh: wp.array2d(dtype=wp.float64)
    lt: wp.array2d(dtype=wp.float64)
    x: wp.array2d(dtype=wp.float64)
    J: wp.array3d(dtype=wp.float64)
    R: wp.array3d(dtype=wp.float64)
    act: wp.array2d(dtype=wp.int32)
    lam: wp.array2d(dtype=wp.float64)
    d: wp.array2d(dtype=wp.float64)
    z: wp.array2d(dtype=wp.float64)
    r: wp.array2d(dtype=wp.float64)
    info: wp.array2d(dtype=wp.int32)
    v: wp.array2d(dtype=wp.float64)
    prestatus: wp.array1d(dtype=wp.int32)
    pre: wp.array1d(dtype=wp.int32)
    u_out: wp.array2d(dtype=wp.float64)
    status: wp.array1d(dtype=wp.int8)
    solved: wp.array1d(dtype=wp.bool)
    infeasible: wp.array1d(dtype=wp.bool)
    slack: wp.array1d(dtype=wp.float64)
    iterations: wp.array1d(dtype=wp.int32)
    bad: wp.array1d(dtype=wp.int32)
    redo: wp.array1d(dtype=wp.int32)


@wp.kernel(enable_backward=False)
def solve_kernel(n: int, c: int, rho: wp.float64, out_f32: int, max_iter: int, b: Batch):
    """Rescale, solve (hard, else certified-infeasible slack), certify and finish world i.
    rho: slack penalty ρ > 0; out_f32: round u to float32 before the final check (and solve
    against the rows tightened by that rounding first); max_iter: active-set iterations per solve."""
    i = wp.tid()
    INF = wp.float64(wp.inf)
    b.slack[i] = wp.float64(0.0)
    kind = _rescale(i, n, c, out_f32, b.u_nom, b.A, b.l, b.u_min, b.u_max, b.scale, b.center, b.sigma, b.x0,
                    b.lo, b.hi, b.ah, b.lh, b.lt)
    b.pre[i] = wp.where(kind == 2, 1, 0)
    if kind == 1:
        wp.atomic_add(b.bad, 0, 1)
        for m in range(n):
            b.u_out[i, m] = wp.float64(0.0)
        b.status[i] = wp.int8(FAILED)
        b.solved[i] = False
        b.infeasible[i] = False
        b.iterations[i] = 0
        return
    K = n + c
    st = int(SLACK)  # kind 2: infeasible already
    iters = int(0)
    if kind == 0:
        st = -1
        if out_f32 != 0:  # first against the rows tightened by the float32 rounding of u
            st = _hard(i, n, c, max_iter, b.ah, b.lt, b.lo, b.hi, b.x0, b.x, b.J, b.R, b.act, b.lam, b.d, b.z,
                       b.r, b.info, b.v)
            iters = b.info[i, 2]
            if st != SOLVED:
                st = -1
        if st < 0:
            st = _hard(i, n, c, max_iter, b.ah, b.lh, b.lo, b.hi, b.x0, b.x, b.J, b.R, b.act, b.lam, b.d, b.z,
                       b.r, b.info, b.v)
            iters += b.info[i, 2]
    if st == SLACK:
        for j in range(c):
            b.x0[i, n + j] = wp.float64(0.0)
        w = wp.float64(1.0) / wp.sqrt(rho)
        _goldfarb_idnani(i, n, c, K, w, max_iter, b.ah, b.lh, b.lo, b.hi, b.x0, b.x, b.J, b.R, b.act, b.lam,
                         b.d, b.z, b.r, b.info)
        iters += b.info[i, 2]
        if b.info[i, 0] != 0 or not _kkt_ok(i, n, c, K, w, b.info[i, 1], b.ah, b.lh, b.lo, b.hi, b.x0, b.x,
                                            b.act, b.lam, b.z, b.r):
            st = REDO
    b.iterations[i] = iters
    for m in range(n):
        b.v[i, m] = b.x[i, m]
    b.prestatus[i] = st
    _finish(i, n, c, out_f32, st, b.v, b.A, b.l, b.u_min, b.u_max, b.scale, b.center, b.sigma, b.ah, b.lh,
            b.u_out, b.status, b.solved, b.infeasible, b.slack, b.z, b.redo)


@wp.kernel(enable_backward=False)
def rescale_kernel(n: int, c: int, out_f32: int, b: Batch):
    """The rescaled problem alone, for the other backends (they solve against lt)."""
    i = wp.tid()
    kind = _rescale(i, n, c, out_f32, b.u_nom, b.A, b.l, b.u_min, b.u_max, b.scale, b.center, b.sigma, b.x0,
                    b.lo, b.hi, b.ah, b.lh, b.lt)
    if kind == 1:
        wp.atomic_add(b.bad, 0, 1)
    b.pre[i] = wp.where(kind == 2, 1, 0)


@wp.kernel(enable_backward=False)
def finish_kernel(n: int, c: int, out_f32: int, b: Batch):
    """u, status and slack from another backend's rescaled solution v[:, :n] and status (prestatus)."""
    i = wp.tid()
    b.slack[i] = wp.float64(0.0)
    _finish(i, n, c, out_f32, b.prestatus[i], b.v, b.A, b.l, b.u_min, b.u_max, b.scale, b.center, b.sigma,
            b.ah, b.lh, b.u_out, b.status, b.solved, b.infeasible, b.slack, b.z, b.redo)


def cpu_invoker(cmd) -> Callable[[], None]:
    """A zero-argument callable that runs the recorded launch ``cmd`` (``wp.launch(..., record_cmd=True)``)
    as ``cmd.launch()`` does, with its ctypes argument struct built once: on CPU Warp's ``invoke``
    rebuilds that struct field by field on every call, about half of a one-world launch's 8 µs.
    Rebuild the invoker after ``cmd.set_param_at_index``. Where the launch is not a plain CPU
    forward launch (CUDA, adjoint, tiled), or Warp's recorded-launch internals differ, it is
    ``cmd.launch`` itself."""
    try:
        if not cmd.device.is_cpu or cmd.adjoint or cmd.block_dim > 1:
            return cmd.launch
        params = cmd.params
        fields = [(arg.label, type(value)) for arg, value in zip(cmd.kernel.adj.args, params[1:], strict=True)]
        args = type("Args", (ctypes.Structure,), {"_fields_": fields})(*params[1:])
        forward, bounds, ref = cmd.hooks.forward, ctypes.byref(params[0]), ctypes.byref(args)
    except (AttributeError, TypeError, ValueError):
        return cmd.launch
    if forward is None:
        return cmd.launch
    return lambda: forward(bounds, ref)
