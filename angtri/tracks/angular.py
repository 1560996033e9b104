"""Each track's point polished to the optimum of the method's own criterion.

The criteria, over a track's inlier observations, are the multi-view forms
of the paper's: l1 the sum of angular errors, l2 (and midpoint) the sum of
their squared sines, linf the largest (`refine_angular`).
"""
import math

import numpy as np
from numba import njit, prange

from .._geometry import angle, ray_error, solve3

_NJ = dict(cache=True, error_model="numpy", fastmath={"contract"})

# --- refinement in the method's own criterion ---------------------------------
#
# Each inlier o of a track sees X along v = X - c_o, n = |v|, u = v / n; its
# angular error is theta = atan2(|d x v|, d.v), with grad theta = -q / (n sin
# theta), q = d - (d.u) u. The criteria: l1 sum theta, l2 (and midpoint) sum
# sin^2 theta, linf max theta. Each step is Newton's on the exact gradient and
# Hessian (`_derivatives`); where the Hessian is indefinite (angles are not
# convex along depth) a ridge is added as in Levenberg-Marquardt, and a
# positive semi-definite model is the last resort:
#   sum rho(theta): H = sum rho'(theta)/theta (Q + max(p - 2, 0) g^ g^T) / n^2
# with Q = I - u u^T, g^ the unit gradient and rho = theta^p (the IRLS /
# Weiszfeld majoriser for p = 1; 2 sum Q / n^2 for sin^2). An Armijo
# backtracking line search on the criterion itself follows, so every
# accepted step lowers it.
#   l1: its optimum often lies exactly on one observation's ray (always with
# two views, the paper's result), where theta has a kink. Each term is
# smoothed as sqrt(theta^2 + 1e-24), and `_descend_l1` handles the rays
# explicitly (1D optimum along the ray, the subgradient test, a guided step
# off it), since Newton's method alone creeps near a kink.
#   linf (quasi-convex) is the limit of (sum theta^p)^(1/p): p rises from 16
# to 2^22 by factors of 8, each stage warm-started from the last, so max
# theta is within ln(n) / 2^22 of its minimum (relative) at worst. A
# stage's minimiser moves as 1/p: from the third stage on, each starts from
# the extrapolation of the last two where that is lower, a third fewer
# Newton steps in all.

_KINK = 1e-12
# Newton stops where its own predicted decrease is below this share of the
# criterion: the rounding of a sum of a few terms is ~1e-15 of it, so a
# line search below it only compares rounding errors.
_FLAT = 1e-14
# A polished point is not taken within this share of its mean distance to
# its inliers' cameras from one of them (`refine_angular`): there that
# observation's angle is undefined. The descent ends there only where the
# criterion's infimum is at that camera, as where two views' rays meet
# behind the other camera (the paper's cheirality failure): l1's sum then
# falls along the first ray all the way to its centre.
_CENTRE = 1e-6
_LINF_P = (16.0, 128.0, 1024.0, 8192.0, 65536.0, 524288.0, 4194304.0)


@njit(**_NJ)
def _criterion(x0, x1, x2, s, e, inlier, dirs, centres, kind, p, scale, skip=-1):
    """(sum rho over the inliers, max theta): kind 0 rho = (theta/scale)^p
    (p = 1: sqrt(theta^2 + scale^2)), kind 1 rho = sin^2 theta; without
    observation `skip`."""
    f, mx = 0.0, 0.0
    for o in range(s, e):
        if not inlier[o] or o == skip:
            continue
        d, c = dirs[o], centres[o]
        v0, v1, v2 = x0 - c[0], x1 - c[1], x2 - c[2]
        w0 = d[1] * v2 - d[2] * v1
        w1 = d[2] * v0 - d[0] * v2
        w2 = d[0] * v1 - d[1] * v0
        ww = w0 * w0 + w1 * w1 + w2 * w2
        th = angle(math.sqrt(ww), d[0] * v0 + d[1] * v1 + d[2] * v2)
        mx = max(mx, th)
        if kind == 1:
            f += ww / (v0 * v0 + v1 * v1 + v2 * v2)
        elif p == 1.0:
            f += math.sqrt(th * th + scale * scale)
        else:
            f += (th / scale) ** p
    return f, mx


@njit(inline="always", **_NJ)
def _sym(cvv, cvd, cdd, ci, v0, v1, v2, d0, d1, d2):
    """The 6 entries (00 01 02 11 12 22) of cvv v v^T + cvd (v d^T + d v^T)
    + cdd d d^T + ci I, as v_i (cvv v_j + cvd d_j) + d_i (cvd v_j + cdd d_j)."""
    p0, p1, p2 = cvv * v0 + cvd * d0, cvv * v1 + cvd * d1, cvv * v2 + cvd * d2
    q0, q1, q2 = cvd * v0 + cdd * d0, cvd * v1 + cdd * d1, cvd * v2 + cdd * d2
    return (v0 * p0 + d0 * q0 + ci, v0 * p1 + d0 * q1, v0 * p2 + d0 * q2,
            v1 * p1 + d1 * q1 + ci, v1 * p2 + d1 * q2, v2 * p2 + d2 * q2 + ci)


@njit(inline="always", **_NJ)
def _geometry(x0, x1, x2, o, dirs, centres):
    """Observation o's ray d, v = X - c, |v|^2, a = d.v, s = |d x v| and s^2
    at X."""
    d0, d1, d2 = dirs[o, 0], dirs[o, 1], dirs[o, 2]
    v0, v1, v2 = x0 - centres[o, 0], x1 - centres[o, 1], x2 - centres[o, 2]
    n2 = v0 * v0 + v1 * v1 + v2 * v2
    a = d0 * v0 + d1 * v1 + d2 * v2
    w0 = d1 * v2 - d2 * v1
    w1 = d2 * v0 - d0 * v2
    w2 = d0 * v1 - d1 * v0
    ww = w0 * w0 + w1 * w1 + w2 * w2
    return d0, d1, d2, v0, v1, v2, n2, a, math.sqrt(ww), ww


@njit(inline="always", **_NJ)
def _smooth_l1(sn, a, in2, scale):
    """(rho', rho'', 1/rho) of rho = sqrt(theta^2 + scale^2). They only
    depend on theta where it is near scale (1e-12), and there sin theta =
    theta to 1e-24: no atan2 in front of the camera."""
    th = sn * math.sqrt(in2) if a > 0 else angle(sn, a)
    irk = 1.0 / math.sqrt(th * th + scale * scale)
    return th * irk, scale * scale * irk * irk * irk, irk


@njit(**_NJ)
def _derivatives(x0, x1, x2, s, e, inlier, dirs, centres, kind, p, scale, skip=-1, level=2):
    """Gradient (3), exact Hessian (6: 00 01 02 11 12 22), its positive
    semi-definite model (6) and the criterion itself (as `_criterion`) at X,
    without observation skip; level 0 fills the gradient only, 1 also the
    exact Hessian (zeros for the model: the Hessians cost two thirds of the
    pass). The criterion comes with the derivatives so that a Newton step's
    trial point, once accepted, needs no second pass for its own step.

    With a = d.v, s = |d x v| = n sin theta: grad theta = alpha v + beta d,
    alpha = a / (s n^2), beta = -1/s, and its Hessian is
    -a (1/(s^3 n^2) + 2/(s n^4)) v v^T + (v d^T + d v^T) / s^3
    - a d d^T / s^3 + alpha I; every term below is a combination of v v^T,
    v d^T + d v^T, d d^T and I."""
    g0 = g1 = g2 = 0.0
    e00 = e01 = e02 = e11 = e12 = e22 = 0.0   # exact Hessian
    m00 = m01 = m02 = m11 = m12 = m22 = 0.0   # model
    f = 0.0
    for o in range(s, e):
        if not inlier[o] or o == skip:
            continue
        d0, d1, d2, v0, v1, v2, n2, a, sn, ww = _geometry(x0, x1, x2, o, dirs, centres)
        in2 = 1.0 / n2   # inverses once: divisions are the slow part here
        # rho' (r1), rho'' (r2); the model: m (I - v v^T / n^2) / n^2 + b g g^T
        if kind == 1:
            f += ww / n2
            r1, r2 = 2.0 * sn * a * in2, 2.0 * (a * a - sn * sn) * in2
            m, b = 2.0, 0.0
        elif p == 1.0:
            th = angle(sn, a)
            f += math.sqrt(th * th + scale * scale)
            r1, r2, m = _smooth_l1(sn, a, in2, scale)
            b = 0.0
        else:
            u = angle(sn, a) / scale   # as `_criterion`; one power for both
            up = u ** (p - 2.0)
            f += up * u * u
            m = p * up / (scale * scale)
            r1 = m * u * scale
            r2 = (p - 1.0) * m
            b = (p - 2.0) * m
        m *= in2
        alpha = beta = is3 = isn = 0.0
        if sn > 0:
            isn = 1.0 / sn
            alpha, beta = a * isn * in2, -isn
            is3 = isn * isn * isn
            g0 += r1 * (alpha * v0 + beta * d0)
            g1 += r1 * (alpha * v1 + beta * d1)
            g2 += r1 * (alpha * v2 + beta * d2)
        if level >= 1:
            # exact: r2 g g^T + r1 Hessian(theta)
            if sn > 0:
                cvv = r2 * alpha * alpha - r1 * a * (is3 * in2 + 2.0 * isn * in2 * in2)
                cvd = r2 * alpha * beta + r1 * is3
                cdd = r2 * beta * beta - r1 * a * is3
                ci = r1 * alpha
            else:   # X on the ray: the gradient is 0 (l2, linf) or a kink (l1)
                cvv, cvd, cdd, ci = -m * in2, 0.0, 0.0, m
            h = _sym(cvv, cvd, cdd, ci, v0, v1, v2, d0, d1, d2)
            e00, e01, e02 = e00 + h[0], e01 + h[1], e02 + h[2]
            e11, e12, e22 = e11 + h[3], e12 + h[4], e22 + h[5]
        if level >= 2:
            # the model: m Q + b g g^T
            mvv, mvd, mdd = b * alpha * alpha - m * in2, b * alpha * beta, b * beta * beta
            h = _sym(mvv, mvd, mdd, m, v0, v1, v2, d0, d1, d2)
            m00, m01, m02 = m00 + h[0], m01 + h[1], m02 + h[2]
            m11, m12, m22 = m11 + h[3], m12 + h[4], m22 + h[5]
    return (g0, g1, g2, e00, e01, e02, e11, e12, e22, m00, m01, m02, m11, m12, m22, f)


@njit(**_NJ)
def _newton_step(r, x0, x1, x2, s, e, inlier, dirs, centres, kind, p, scale):
    """(step, gradient . step, whether exact) at X from its `_derivatives` r
    (level 1 or more): Newton's on the exact Hessian where it is positive
    definite, else on the positive semi-definite model above (a second pass
    there); step 0 if both are singular."""
    g0, g1, g2, e00, e01, e02, e11, e12, e22 = r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]
    y0, y1, y2, exact = solve3(e00, e01, e02, e11, e12, e22, g0, g1, g2)
    if not exact:
        # indefinite (angles are not convex in depth): the exact Hessian with
        # the smallest ridge that makes it positive definite, as in
        # Levenberg-Marquardt; the model (which near a ray has the kink's
        # 1/theta curvature in every direction normal to it) only after
        tr = abs(e00) + abs(e11) + abs(e22)
        for mu in (1e-9, 1e-7, 1e-5, 1e-3, 1e-1):
            ridge = mu * tr
            y0, y1, y2, ok = solve3(e00 + ridge, e01, e02, e11 + ridge, e12, e22 + ridge,
                                     g0, g1, g2)
            if ok:
                return y0, y1, y2, g0 * y0 + g1 * y1 + g2 * y2, False
    if not exact:
        # the model is singular along a ray when one observation carries all
        # the weight (linf's largest error): add a growing ridge
        q = _derivatives(x0, x1, x2, s, e, inlier, dirs, centres, kind, p, scale)
        m00, m01, m02, m11, m12, m22 = q[9], q[10], q[11], q[12], q[13], q[14]
        ridge = 0.0
        tr = (m00 + m11 + m22) / 3.0
        for mu in (0.0, 1e-12, 1e-8, 1e-4, 1.0):
            ridge = mu * tr
            y0, y1, y2, ok = solve3(m00 + ridge, m01, m02, m11 + ridge, m12, m22 + ridge,
                                     g0, g1, g2)
            if ok:
                break
    return y0, y1, y2, g0 * y0 + g1 * y1 + g2 * y2, exact


@njit(**_NJ)
def _descend(x, s, e, inlier, dirs, centres, kind, p, scale, iters, size, more=0):
    """Newton steps with Armijo backtracking from x (3,), in place. Returns
    (the criterion at the end, whether it converged: no decrease left, or a
    step below 1e-13 of the track's size; the criterion at the start).
    more: up to this many steps beyond `iters` while each step is a full
    step on the exact Hessian (Newton's quadratic phase). The full step's
    trial point is evaluated with its derivatives in one pass: accepted (as
    it mostly is), that pass also gives the next step."""
    r = _derivatives(x[0], x[1], x[2], s, e, inlier, dirs, centres, kind, p, scale, -1, 1)
    f = f0 = r[15]
    it = 0
    while it < iters:
        it += 1
        y0, y1, y2, gd, exact = _newton_step(r, x[0], x[1], x[2], s, e, inlier, dirs, centres,
                                             kind, p, scale)
        if not gd < 0:
            return f, gd == 0, f0
        if exact and -0.5 * gd <= _FLAT * f:
            return f, True, f0   # Newton's own prediction: nothing left to gain
        t = 1.0
        r1 = _derivatives(x[0] + y0, x[1] + y1, x[2] + y2, s, e, inlier, dirs, centres, kind, p,
                          scale, -1, 1)
        f1, here = r1[15], True   # here: r1 is at the point taken
        if not f1 <= f + 1e-4 * gd:
            here, moved = False, False
            for _ in range(39):
                t *= 0.5
                f1, _ = _criterion(x[0] + t * y0, x[1] + t * y1, x[2] + t * y2, s, e, inlier,
                                   dirs, centres, kind, p, scale)
                if f1 <= f + 1e-4 * t * gd:
                    moved = True
                    break
            if not moved:
                return f, abs(y0) + abs(y1) + abs(y2) <= 1e-10 * size, f0
        elif not exact:
            # a regularised step may be far too short along a flat valley
            # (the depth of a low-parallax track): expand while it pays
            for _ in range(12):
                f2, _ = _criterion(x[0] + 2 * t * y0, x[1] + 2 * t * y1, x[2] + 2 * t * y2, s, e,
                                   inlier, dirs, centres, kind, p, scale)
                if not f2 < f1:
                    break
                t, f1, here = 2 * t, f2, False
        x[0] += t * y0
        x[1] += t * y1
        x[2] += t * y2
        done = f - f1 <= 1e-15 * f or t * (abs(y0) + abs(y1) + abs(y2)) <= 1e-13 * size
        f = f1
        if done:
            return f, True, f0
        if it == iters and more > 0 and exact and t == 1.0:
            iters += 1
            more -= 1
        if it < iters:
            r = r1 if here else _derivatives(x[0], x[1], x[2], s, e, inlier, dirs, centres, kind,
                                             p, scale, -1, 1)
    return f, False, f0


@njit(**_NJ)
def _along_ray(x0, x1, x2, j, s, e, inlier, dirs, centres):
    """The smoothed l1 sum (without observation j, as `_criterion`) at X and
    its first and second derivative along ray j's direction u:
    `_derivatives`' gradient and exact Hessian (kind 0, p 1) contracted with
    u term by term, g.u and u^T H u, in a third of its work (the 1D Newton
    of `_on_ray`)."""
    u0, u1, u2 = dirs[j, 0], dirs[j, 1], dirs[j, 2]
    uu = u0 * u0 + u1 * u1 + u2 * u2
    f = f1 = f2 = 0.0
    for o in range(s, e):
        if not inlier[o] or o == j:
            continue
        d0, d1, d2, v0, v1, v2, n2, a, sn, _ = _geometry(x0, x1, x2, o, dirs, centres)
        in2 = 1.0 / n2
        th = angle(sn, a)
        f += math.sqrt(th * th + _KINK * _KINK)
        r1, r2, irk = _smooth_l1(sn, a, in2, _KINK)
        vu = v0 * u0 + v1 * u1 + v2 * u2
        du = d0 * u0 + d1 * u1 + d2 * u2
        if sn > 0:
            isn = 1.0 / sn
            alpha, beta = a * isn * in2, -isn
            is3 = isn * isn * isn
            f1 += r1 * (alpha * vu + beta * du)
            cvv = r2 * alpha * alpha - r1 * a * (is3 * in2 + 2.0 * isn * in2 * in2)
            cvd = r2 * alpha * beta + r1 * is3
            cdd = r2 * beta * beta - r1 * a * is3
            f2 += cvv * vu * vu + 2.0 * cvd * vu * du + cdd * du * du + r1 * alpha * uu
        else:   # X on ray o: the kink's model, as `_derivatives`
            m = irk * in2
            f2 += m * uu - m * in2 * vu * vu
    return f, f1, f2


@njit(**_NJ)
def _on_ray(x, j, s, e, inlier, dirs, centres, size):
    """l1 restricted to the ray of observation j (where theta_j = 0), from
    x's projection onto it: 1D Newton on the other observations' sum, x
    set to the result. Returns (whether that point is the 3D optimum, the
    component of the others' gradient normal to the ray (3), the criterion
    there): optimal iff
    that component is at most 1/n_j long, since theta_j's subdifferential on
    its ray is the disc of that radius normal to it."""
    d0, d1, d2 = dirs[j, 0], dirs[j, 1], dirs[j, 2]
    c0, c1, c2 = centres[j, 0], centres[j, 1], centres[j, 2]
    lam = d0 * (x[0] - c0) + d1 * (x[1] - c1) + d2 * (x[2] - c2)
    if not lam > 0:
        return False, (0.0, 0.0, 0.0), np.inf
    f, f1, f2 = _along_ray(c0 + lam * d0, c1 + lam * d1, c2 + lam * d2, j, s, e, inlier, dirs,
                           centres)
    for _ in range(30):
        if not f2 > 0:
            r = _derivatives(c0 + lam * d0, c1 + lam * d1, c2 + lam * d2, s, e, inlier, dirs,
                             centres, 0, 1.0, _KINK, j)
            f2 = (r[9] * d0 * d0 + r[12] * d1 * d1 + r[14] * d2 * d2
                  + 2.0 * (r[10] * d0 * d1 + r[11] * d0 * d2 + r[13] * d1 * d2))
        if not f2 > 0 or f1 == 0 or 0.5 * f1 * f1 / f2 <= _FLAT * f:
            break
        # the full step with its derivatives in one pass (`_descend`)
        step, t, moved, here = -f1 / f2, 1.0, False, False
        y, fy, g1, g2 = lam + step, f, f1, f2
        if y > 0:
            fy, g1, g2 = _along_ray(c0 + y * d0, c1 + y * d1, c2 + y * d2, j, s, e, inlier, dirs,
                                    centres)
            moved = here = fy <= f + 1e-4 * step * f1
        for _ in range(39):
            if moved:
                break
            t *= 0.5
            y = lam + t * step
            if y > 0:
                fy, _ = _criterion(c0 + y * d0, c1 + y * d1, c2 + y * d2, s, e, inlier, dirs,
                                   centres, 0, 1.0, _KINK, j)
                moved = fy <= f + 1e-4 * t * step * f1
        if not moved:
            break
        lam = y
        done = f - fy <= 1e-15 * f or abs(t * step) <= 1e-13 * size
        f = fy
        if done:
            break
        if here:
            f1, f2 = g1, g2
        else:
            _, f1, f2 = _along_ray(c0 + lam * d0, c1 + lam * d1, c2 + lam * d2, j, s, e, inlier,
                                   dirs, centres)
    x[0], x[1], x[2] = c0 + lam * d0, c1 + lam * d1, c2 + lam * d2
    r = _derivatives(x[0], x[1], x[2], s, e, inlier, dirs, centres, 0, 1.0, _KINK, j, 0)
    gd = r[0] * d0 + r[1] * d1 + r[2] * d2
    gp = (r[0] - gd * d0, r[1] - gd * d1, r[2] - gd * d2)
    # theta_j = 0 on the ray: its smoothed term is the kink's 1e-12
    return math.sqrt(gp[0] ** 2 + gp[1] ** 2 + gp[2] ** 2) * lam <= 1.0, gp, f + _KINK


@njit(**_NJ)
def _nearest_ray(x, s, e, inlier, dirs, centres):
    """(row, angle) of the inlier whose ray passes closest in angle to x,
    and the smoothed l1 sum there (as `_criterion`, in the same pass)."""
    j, best, f = -1, np.inf, 0.0
    for o in range(s, e):
        if inlier[o]:
            th = ray_error(x, dirs[o], centres[o])
            f += math.sqrt(th * th + _KINK * _KINK)
            if th < best:
                j, best = o, th
    return j, best, f


@njit(**_NJ)
def _ray_gradient(x, j, s, e, inlier, dirs, centres):
    """(|component normal to ray j of the others' gradient| n_j, that
    component (3)) at x's projection onto the ray: <= 1 where the point on
    the ray is a minimum of l1 in 3D."""
    d0, d1, d2 = dirs[j, 0], dirs[j, 1], dirs[j, 2]
    c0, c1, c2 = centres[j, 0], centres[j, 1], centres[j, 2]
    lam = d0 * (x[0] - c0) + d1 * (x[1] - c1) + d2 * (x[2] - c2)
    if not lam > 0:
        return np.inf, (0.0, 0.0, 0.0)
    r = _derivatives(c0 + lam * d0, c1 + lam * d1, c2 + lam * d2, s, e, inlier, dirs, centres,
                     0, 1.0, _KINK, j, 0)
    gd = r[0] * d0 + r[1] * d1 + r[2] * d2
    gp = (r[0] - gd * d0, r[1] - gd * d1, r[2] - gd * d2)
    return math.sqrt(gp[0] ** 2 + gp[1] ** 2 + gp[2] ** 2) * lam, gp


@njit(**_NJ)
def _leave_ray(x, j, gp, step, f, s, e, inlier, dirs, centres):
    """Step x, on ray j where l1 is not minimal, off the ray against gp (the
    others' gradient normal to it), to the best of the distances `step` rad
    x 2^k: doubled while the sum falls from f, halved until it does. Newton
    cannot do this from the ray: there theta_j's curvature normal to the ray
    is ~1/theta_j, so its steps would grow the distance by a few percent
    each. Returns the criterion at x."""
    gn = math.sqrt(gp[0] ** 2 + gp[1] ** 2 + gp[2] ** 2)
    v = math.sqrt((x[0] - centres[j, 0]) ** 2 + (x[1] - centres[j, 1]) ** 2
                  + (x[2] - centres[j, 2]) ** 2)
    if not gn > 0 or not v > 0:
        return f
    t = step * v / gn
    # first guess: the minimum along -gp of the others' quadratic model plus
    # theta_j's slope 1/n_j (one pass, instead of many doublings)
    r = _derivatives(x[0], x[1], x[2], s, e, inlier, dirs, centres, 0, 1.0, _KINK, j, 1)
    w0, w1, w2 = -gp[0] / gn, -gp[1] / gn, -gp[2] / gn
    c = (r[3] * w0 * w0 + r[6] * w1 * w1 + r[8] * w2 * w2
         + 2.0 * (r[4] * w0 * w1 + r[5] * w0 * w2 + r[7] * w1 * w2))
    slope = r[0] * w0 + r[1] * w1 + r[2] * w2 + 1.0 / v
    if c > 0 and slope < 0:
        t = -slope / c / gn
    best, fb = 0.0, f
    for _ in range(60):
        f1, _ = _criterion(x[0] - t * gp[0], x[1] - t * gp[1], x[2] - t * gp[2], s, e, inlier, dirs,
                           centres, 0, 1.0, _KINK)
        if f1 < fb:
            best, fb = t, f1
            t *= 2.0
        elif best > 0:
            break
        else:
            t *= 0.5
    x[0] -= best * gp[0]
    x[1] -= best * gp[1]
    x[2] -= best * gp[2]
    return fb


@njit(**_NJ)
def _descend_l1(x, xr, s, e, inlier, dirs, centres, size, n_in):
    """The sum of angular errors minimised from x, in place. Its minimum is
    either smooth (gradient 0) or on one observation's ray (a kink: with two
    views always, with more about a quarter of the time). Each round looks
    at the ray x is nearest to: where the others' gradient normal to it is
    short enough for its best point to be the optimum, that point is found
    exactly (`_on_ray`); otherwise, if x is on or near the ray (within a
    thousandth of the mean error), it leaves it (`_leave_ray`); then up to
    3 Newton steps on the smooth sum (sqrt(theta^2 + 1e-24) per term), up to
    6 more while they are full steps on the exact Hessian (converging, not
    creeping towards a ray), the round's end where they converge. Returns
    the smoothed sum at the start and at the end."""
    tried = -1   # xr (3,): scratch for the point on a ray, tried
    start = f = np.inf
    for rnd in range(10):
        j, th, fx = _nearest_ray(x, s, e, inlier, dirs, centres)
        if rnd == 0:
            start = f = fx
        if j < 0:
            return start, f
        ratio, gp = _ray_gradient(x, j, s, e, inlier, dirs, centres)
        if j != tried and ratio <= 2.0:
            tried = j
            xr[:] = x
            optimal, gp, fr = _on_ray(xr, j, s, e, inlier, dirs, centres, size)
            if fr <= f:
                x[:] = xr
                f, th = fr, 0.0
                if optimal:
                    return start, f
        if th < 1e-3 * f / n_in:   # on or near the ray: Newton would creep away from it
            f = _leave_ray(x, j, gp, 1e-3 * f / n_in, f, s, e, inlier, dirs, centres)
        f, converged, _ = _descend(x, s, e, inlier, dirs, centres, 0, 1.0, _KINK, 3, size, 6)
        if converged:   # a smooth minimum
            return start, f
    return start, f


@njit(parallel=True, **_NJ)
def refine_angular(X, ptr, inlier, dirs, centres, norm, eps, out, out_err, out_take):
    """Each track's point polished over its inliers in the method's criterion
    (norm 0 l1, 1 l2, 2 linf; see above). A track takes the polished point
    (out_take) only if its criterion fell, no inlier left eps and it is not
    at an inlier's camera centre (`_CENTRE`); out_err
    holds every observation's angular error against the point kept."""
    P = np.array(_LINF_P)
    scratch = np.empty((len(ptr) - 1, 2, 3))   # each track's point and l1's point on a ray: no allocation per track
    for k in prange(len(ptr) - 1):
        s, e = ptr[k], ptr[k + 1]
        n_in = 0
        size = 0.0
        for o in range(s, e):
            if inlier[o]:
                n_in += 1
                size += abs(X[k, 0] - centres[o, 0]) + abs(X[k, 1] - centres[o, 1]) \
                    + abs(X[k, 2] - centres[o, 2])
        out_take[k] = False
        if n_in < 2:
            continue
        x = scratch[k, 0]
        x[:] = X[k]
        if norm == 2:
            _, start = _criterion(x[0], x[1], x[2], s, e, inlier, dirs, centres, 0, 1.0, 1.0)
            if not start > 0:
                continue
            q0, q1, q2 = x[0], x[1], x[2]   # the last stage's minimiser
            for i in range(len(P)):
                p = P[i]
                _, scale = _criterion(x[0], x[1], x[2], s, e, inlier, dirs, centres, 0, 1.0, 1.0)
                f = -1.0
                if i >= 2:
                    # the stages' minimisers move as 1/p: start from the
                    # extrapolation of the last two where it is lower
                    r = (1.0 / p - 1.0 / P[i - 1]) / (1.0 / P[i - 1] - 1.0 / P[i - 2])
                    y0, y1, y2 = x[0] + r * (x[0] - q0), x[1] + r * (x[1] - q1), x[2] + r * (x[2] - q2)
                    f, _ = _criterion(x[0], x[1], x[2], s, e, inlier, dirs, centres, 0, p, scale)
                    fy, _ = _criterion(y0, y1, y2, s, e, inlier, dirs, centres, 0, p, scale)
                    q0, q1, q2 = x[0], x[1], x[2]
                    if fy < f:
                        x[0], x[1], x[2], f = y0, y1, y2, fy
                else:
                    q0, q1, q2 = x[0], x[1], x[2]
                _descend(x, s, e, inlier, dirs, centres, 0, p, scale, 12, size)
            _, end = _criterion(x[0], x[1], x[2], s, e, inlier, dirs, centres, 0, 1.0, 1.0)
        elif norm == 1:
            end, _, start = _descend(x, s, e, inlier, dirs, centres, 1, 1.0, 1.0, 30, size)
        else:
            start, end = _descend_l1(x, scratch[k, 1], s, e, inlier, dirs, centres, size, n_in)
        take = end < start and np.isfinite(x).all()
        for o in range(s, e):   # not onto a camera centre, where its angular error is undefined
            if take and inlier[o] and abs(x[0] - centres[o, 0]) + abs(x[1] - centres[o, 1]) \
                    + abs(x[2] - centres[o, 2]) <= _CENTRE * size / n_in:
                take = False
        if take:   # the errors at x, kept unless an inlier left eps (rare)
            for o in range(s, e):
                out_err[o] = ray_error(x, dirs[o], centres[o])
                if inlier[o] and not out_err[o] <= eps:
                    take = False
            if not take:
                for o in range(s, e):
                    out_err[o] = ray_error(X[k], dirs[o], centres[o])
        out_take[k] = take
        if take:
            out[k] = x

