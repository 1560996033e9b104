"""Compiled two-view kernels (numba). Internal: use `angtri.triangulate`.

Every kernel takes rays f0 (N,3) in camera 0 and f1 (N,3) in camera 1, R
(K,3,3) and t (L,3) with K, L in {1, N} (x1 = R x0 + t), the thresholds
`th` = (cos, sin) of the max error and (cos, sin) of the min parallax, and
fills points (N,3) in camera 1's frame and status (N,) int8: one pass per
point, discard rules included.

Speed notes (the loop is bound by divisions and square roots, not memory):
- Rays are never normalised: every test below is written so that it is
  invariant to the rays' lengths, so corrected rays are left scaled by any
  positive factor that saves a division.
- L2 takes four points per iteration (see kernel_l2). Doing the same for
  every method with everything inlined measured L2 1.8x, L-infinity 1.1x,
  L1 and midpoint 1.05-1.15x faster, but numba then compiles each kernel in
  25-30 s instead of 3 s.
- Angles are not evaluated in the triangulation kernels. Each angle is
  written as the pair (|a x b|^2, a . b) into (yy_e, x_e) (N,2) for the
  errors and (yy_p, x_p) (N,) for the parallax; the caller takes one
  vectorised sqrt and arctan2. Thresholds are tested on the pairs
  (`_above`). With one pose, the errors and parallax a caller reads come
  from the returned points instead (`soa_angles`, at the end).
"""
import math

import numpy as np
from numba import njit, prange

from ._geometry import angle_between, angle_pair as _angle_pair, cross as _cross, dot as _dot

OK, BEHIND, LARGE_ERROR, LOW_PARALLAX, DEGENERATE = 0, 1, 2, 3, 4
# Corrected rays closer to parallel than this (sin of their angle) have no
# meaningful finite intersection in float64.
_SIN_PARALLEL = 1e-12
_NAN = np.nan
_INLINE = dict(inline="always", cache=True, error_model="numpy",
               fastmath={"contract", "arcp", "nsz"})


@njit(**_INLINE)
def _load(f0, f1, R, t, i):
    """m0 = R f0, m1 = f1 and t of point i, all in camera 1's frame."""
    j = np.intp(i)  # prange's index may be unsigned; keep index math signed
    r = j if R.shape[0] > 1 else 0
    k = j if t.shape[0] > 1 else 0
    a0, a1, a2 = f0[j, 0], f0[j, 1], f0[j, 2]
    return (R[r, 0, 0] * a0 + R[r, 0, 1] * a1 + R[r, 0, 2] * a2,
            R[r, 1, 0] * a0 + R[r, 1, 1] * a1 + R[r, 1, 2] * a2,
            R[r, 2, 0] * a0 + R[r, 2, 1] * a1 + R[r, 2, 2] * a2,
            f1[j, 0], f1[j, 1], f1[j, 2], t[k, 0], t[k, 1], t[k, 2])


@njit(**_INLINE)
def _above(yy, x, c, s):
    """atan2(sqrt(yy), x) > eps, given c = cos(eps), s = sin(eps), eps in [0, pi].

    The angle exceeds eps iff y c - x s > 0 with y = sqrt(yy) >= 0; both sides
    are compared squared, by sign, to keep the square root out of the loop.
    """
    b = x * s
    if c >= 0.0:
        return b < 0.0 or yy * c * c > b * b
    return b < 0.0 and yy * c * c < b * b


@njit(**_INLINE)
def _project2(m00, m01, m02, m10, m11, m12, n0, n1, n2):
    """Both rays minus their components along n (n need not be unit), each
    scaled by |n|^2 > 0: no division (see the speed notes)."""
    w = _dot(n0, n1, n2, n0, n1, n2)
    s = _dot(m00, m01, m02, n0, n1, n2)
    q = _dot(m10, m11, m12, n0, n1, n2)
    return (w * m00 - s * n0, w * m01 - s * n1, w * m02 - s * n2,
            w * m10 - q * n0, w * m11 - q * n1, w * m12 - q * n2)


@njit(**_INLINE)
def _put(out_x, out_s, i, x0, x1, x2, st):
    out_s[i] = st
    out_x[i, 0] = x0
    out_x[i, 1] = x1
    out_x[i, 2] = x2


@njit(**_INLINE)
def _classify(i, x0, x1, x2, lam0, lam1, e0, e1, par, th, out_x, out_s):
    """Status by precedence, from the depths and the angle pairs."""
    ce, se, cp, sp = th
    if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)):
        _put(out_x, out_s, i, _NAN, _NAN, _NAN, DEGENERATE)
    elif lam0 <= 0.0 or lam1 <= 0.0:
        _put(out_x, out_s, i, x0, x1, x2, BEHIND)
    elif _above(e0[0], e0[1], ce, se) or _above(e1[0], e1[1], ce, se):
        _put(out_x, out_s, i, x0, x1, x2, LARGE_ERROR)
    elif not _above(par[0], par[1], cp, sp):
        _put(out_x, out_s, i, x0, x1, x2, LOW_PARALLAX)
    else:
        _put(out_x, out_s, i, x0, x1, x2, OK)


@njit(**_INLINE)
def _store(i, e0, e1, par, yy_e, x_e, yy_p, x_p):
    yy_e[i, 0], x_e[i, 0] = e0
    yy_e[i, 1], x_e[i, 1] = e1
    yy_p[i], x_p[i] = par


@njit(**_INLINE)
def _finish(i, m, c, th, out_x, out_s, yy_e, x_e, yy_p, x_p):
    """Intersect the corrected rays c = (m0', m1') and apply the discard rules.

    Errors are the angles between observed and corrected rays, the parallax
    the angle between the corrected rays; the point is t + lam0 m0' (eq. 11).
    """
    m00, m01, m02, m10, m11, m12, t0, t1, t2 = m
    c00, c01, c02, c10, c11, c12 = c
    e0 = _angle_pair(m00, m01, m02, c00, c01, c02)
    e1 = _angle_pair(m10, m11, m12, c10, c11, c12)
    z0, z1, z2 = _cross(c10, c11, c12, c00, c01, c02)
    zz = z0 * z0 + z1 * z1 + z2 * z2
    par = (zz, _dot(c00, c01, c02, c10, c11, c12))
    _store(i, e0, e1, par, yy_e, x_e, yy_p, x_p)
    n0 = _dot(c00, c01, c02, c00, c01, c02)
    n1 = _dot(c10, c11, c12, c10, c11, c12)
    if not (zz > _SIN_PARALLEL * _SIN_PARALLEL * n0 * n1):  # also catches NaN
        _put(out_x, out_s, i, _NAN, _NAN, _NAN, DEGENERATE)
        return
    w = 1.0 / zz
    u0, u1, u2 = _cross(t0, t1, t2, c10, c11, c12)
    v0, v1, v2 = _cross(t0, t1, t2, c00, c01, c02)
    lam0 = _dot(z0, z1, z2, u0, u1, u2) * w
    lam1 = _dot(z0, z1, z2, v0, v1, v2) * w
    _classify(i, t0 + lam0 * c00, t1 + lam0 * c01, t2 + lam0 * c02,
              lam0, lam1, e0, e1, par, th, out_x, out_s)


# --- ray corrections: (m0, m1, t) -> (m0', m1') on one epipolar plane ------
# Written once for both layouts: the per-point kernels call them on a
# point's nine numbers, the structure-of-arrays kernels inside their
# vectorised loops.

@njit(**_INLINE)
def correct_l1(m00, m01, m02, m10, m11, m12, t0, t1, t2):
    """Lemma 2: move only the ray that needs the smaller pivot, onto the plane
    of the other ray and t. |m0^ x t| <= |m1^ x t| is tested as
    |m0 x t|^2 |m1|^2 <= |m1 x t|^2 |m0|^2; the moved ray comes scaled by
    |n|^2 (no division, see the speed notes). Choices are selects, so that
    the structure-of-arrays loops vectorise."""
    a0, a1, a2 = _cross(m00, m01, m02, t0, t1, t2)
    b0, b1, b2 = _cross(m10, m11, m12, t0, t1, t2)
    aa = _dot(a0, a1, a2, a0, a1, a2) * _dot(m10, m11, m12, m10, m11, m12)
    bb = _dot(b0, b1, b2, b0, b1, b2) * _dot(m00, m01, m02, m00, m01, m02)
    s0 = aa <= bb            # move m0 onto the plane of m1 (normal b), else m1
    q0, q1, q2 = (b0 if s0 else a0), (b1 if s0 else a1), (b2 if s0 else a2)
    p0, p1, p2 = (m00 if s0 else m10), (m01 if s0 else m11), (m02 if s0 else m12)
    w = _dot(q0, q1, q2, q0, q1, q2)
    s = _dot(p0, p1, p2, q0, q1, q2)
    c0, c1, c2 = w * p0 - s * q0, w * p1 - s * q1, w * p2 - s * q2
    return ((c0 if s0 else m00), (c1 if s0 else m01), (c2 if s0 else m02),
            (m10 if s0 else c0), (m11 if s0 else c1), (m12 if s0 else c2))


@njit(**_INLINE)
def correct_linf(m00, m01, m02, m10, m11, m12, t0, t1, t2):
    """Lemma 4: the plane at equal angle to both rays, the better of two.
    Its normal is (m0^ +- m1^) x t, the sign that gives the longer normal.
    With a = m0 x t and b = m1 x t that normal is a/|m0| +- b/|m1|, which
    points along |m1|^2 a +- |m0||m1| b (one square root, no division), and
    |a/|m0| + b/|m1||^2 - |a/|m0| - b/|m1||^2 has the sign of a . b, so no
    second candidate is built."""
    a0, a1, a2 = _cross(m00, m01, m02, t0, t1, t2)
    b0, b1, b2 = _cross(m10, m11, m12, t0, t1, t2)
    n1 = _dot(m10, m11, m12, m10, m11, m12)
    r = math.sqrt(_dot(m00, m01, m02, m00, m01, m02) * n1)
    r = -r if _dot(a0, a1, a2, b0, b1, b2) < 0.0 else r
    return _project2(m00, m01, m02, m10, m11, m12,
                     n1 * a0 + r * b0, n1 * a1 + r * b1, n1 * a2 + r * b2)


@njit(**_INLINE)
def correct_l2(m00, m01, m02, m10, m11, m12, t0, t1, t2):
    """Lemma 3 without the SVD. The unit normal n perpendicular to t that
    minimises (n.m0^)^2 + (n.m1^)^2 is the eigenvector of the smallest
    eigenvalue of the 2x2 matrix M = sum_i p_i p_i^T / |m_i|^2, p_i = m_i in
    a basis (a, b) of the plane normal to t: exact also at zero residual,
    where the paper's SVD form is ambiguous. a = t x e_k (e_k the axis where
    |t| is smallest) and b = t x a / |t| have equal lengths, so M is only
    scaled, which leaves its eigenvectors as they are; the eigenvector comes
    in the form free of cancellation."""
    x, y, z = abs(t0), abs(t1), abs(t2)
    kx = (x <= y) & (x <= z)
    ky = (~kx) & (y <= z)
    a0 = 0.0 if kx else (-t2 if ky else t1)
    a1 = t2 if kx else (0.0 if ky else -t0)
    a2 = -t1 if kx else (t0 if ky else 0.0)
    b0, b1, b2 = _cross(t0, t1, t2, a0, a1, a2)
    w = 1.0 / math.sqrt(_dot(t0, t1, t2, t0, t1, t2))
    b0, b1, b2 = b0 * w, b1 * w, b2 * w
    w0 = 1.0 / _dot(m00, m01, m02, m00, m01, m02)
    w1 = 1.0 / _dot(m10, m11, m12, m10, m11, m12)
    p0, q0 = _dot(a0, a1, a2, m00, m01, m02), _dot(b0, b1, b2, m00, m01, m02)
    p1, q1 = _dot(a0, a1, a2, m10, m11, m12), _dot(b0, b1, b2, m10, m11, m12)
    A = p0 * p0 * w0 + p1 * p1 * w1
    B = p0 * q0 * w0 + p1 * q1 * w1
    C = q0 * q0 * w0 + q1 * q1 * w1
    h = math.sqrt(0.25 * (A - C) * (A - C) + B * B)
    g = -0.5 * abs(A - C) - h
    ge = A >= C
    u = B if ge else g
    v = g if ge else B
    u = 1.0 if (u == 0.0) & (v == 0.0) else u
    return _project2(m00, m01, m02, m10, m11, m12,
                     u * a0 + v * b0, u * a1 + v * b1, u * a2 + v * b2)


@njit(**_INLINE)
def _finish_midpoint(i, m, th, out_x, out_s, yy_e, x_e, yy_p, x_p):
    """Midpoint of the closest points of the two observed rays (eqs. 5, 6)."""
    m00, m01, m02, m10, m11, m12, t0, t1, t2 = m
    z0, z1, z2 = _cross(m10, m11, m12, m00, m01, m02)
    zz = z0 * z0 + z1 * z1 + z2 * z2
    w = 1.0 / zz
    u0, u1, u2 = _cross(t0, t1, t2, m10, m11, m12)
    v0, v1, v2 = _cross(t0, t1, t2, m00, m01, m02)
    lam0 = _dot(z0, z1, z2, u0, u1, u2) * w
    lam1 = _dot(z0, z1, z2, v0, v1, v2) * w
    x0 = 0.5 * (t0 + lam0 * m00 + lam1 * m10)
    x1 = 0.5 * (t1 + lam0 * m01 + lam1 * m11)
    x2 = 0.5 * (t2 + lam0 * m02 + lam1 * m12)
    e0 = _angle_pair(m00, m01, m02, x0 - t0, x1 - t1, x2 - t2)
    e1 = _angle_pair(m10, m11, m12, x0, x1, x2)
    par = _angle_pair(x0 - t0, x1 - t1, x2 - t2, x0, x1, x2)
    _store(i, e0, e1, par, yy_e, x_e, yy_p, x_p)
    n0 = _dot(m00, m01, m02, m00, m01, m02)
    n1 = _dot(m10, m11, m12, m10, m11, m12)
    if not (zz > _SIN_PARALLEL * _SIN_PARALLEL * n0 * n1):  # also catches NaN
        _put(out_x, out_s, i, _NAN, _NAN, _NAN, DEGENERATE)
        return
    _classify(i, x0, x1, x2, lam0, lam1, e0, e1, par, th, out_x, out_s)


@njit(**_INLINE)
def _corrected(m, which):
    """The correction `which` (1: l1, 2: l2, 3: linf) of a point's (m0, m1, t)."""
    if which == 1:
        return correct_l1(m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8])
    if which == 2:
        return correct_l2(m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8])
    return correct_linf(m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8])


# --- one compiled pass per method ------------------------------------------

_OPTS = dict(parallel=True, cache=True, error_model="numpy", nogil=True,
             fastmath={"contract", "arcp", "nsz"})


@njit(**_OPTS)
def kernel_midpoint(f0, f1, R, t, th, out_x, out_s, yy_e, x_e, yy_p, x_p):
    for i in prange(f0.shape[0]):
        _finish_midpoint(i, _load(f0, f1, R, t, i), th,
                         out_x, out_s, yy_e, x_e, yy_p, x_p)


@njit(**_OPTS)
def kernel_l1(f0, f1, R, t, th, out_x, out_s, yy_e, x_e, yy_p, x_p):
    for i in prange(f0.shape[0]):
        m = _load(f0, f1, R, t, i)
        _finish(i, m, _corrected(m, 1), th, out_x, out_s, yy_e, x_e, yy_p, x_p)


@njit(cache=True, error_model="numpy", fastmath={"contract", "arcp", "nsz"})
def _finish_call(i, m, c, th, out_x, out_s, yy_e, x_e, yy_p, x_p):
    """`_finish` as a function of its own (compiled once, called)."""
    _finish(i, m, c, th, out_x, out_s, yy_e, x_e, yy_p, x_p)


@njit(**_OPTS)
def kernel_l2(f0, f1, R, t, th, out_x, out_s, yy_e, x_e, yy_p, x_p):
    # Four points a quarter of the array apart per iteration: the L2
    # correction is one long chain of dependent operations, and four
    # independent chains side by side overlap in the CPU (1.4-1.6x measured;
    # two points per iteration gained nothing). _finish stays a call so that
    # numba compiles it once, not four times: 8 s to compile, not 30.
    n = f0.shape[0]
    q = n // 4
    for i in prange(q):
        j = i + q
        k = i + 2 * q
        l = i + 3 * q
        m = _load(f0, f1, R, t, i)
        mj = _load(f0, f1, R, t, j)
        mk = _load(f0, f1, R, t, k)
        ml = _load(f0, f1, R, t, l)
        c = _corrected(m, 2)
        cj = _corrected(mj, 2)
        ck = _corrected(mk, 2)
        cl = _corrected(ml, 2)
        _finish_call(i, m, c, th, out_x, out_s, yy_e, x_e, yy_p, x_p)
        _finish_call(j, mj, cj, th, out_x, out_s, yy_e, x_e, yy_p, x_p)
        _finish_call(k, mk, ck, th, out_x, out_s, yy_e, x_e, yy_p, x_p)
        _finish_call(l, ml, cl, th, out_x, out_s, yy_e, x_e, yy_p, x_p)
    for i in range(4 * q, n):
        m = _load(f0, f1, R, t, i)
        _finish_call(i, m, _corrected(m, 2), th, out_x, out_s, yy_e, x_e, yy_p, x_p)


@njit(**_OPTS)
def kernel_linf(f0, f1, R, t, th, out_x, out_s, yy_e, x_e, yy_p, x_p):
    for i in prange(f0.shape[0]):
        m = _load(f0, f1, R, t, i)
        _finish(i, m, _corrected(m, 3), th, out_x, out_s, yy_e, x_e, yy_p, x_p)


KERNELS = {"midpoint": kernel_midpoint, "l1": kernel_l1, "l2": kernel_l2,
           "linf": kernel_linf}


# --- structure-of-arrays kernels (one pose for all points) ------------------
# The same corrections and discard rules, written for LLVM's vectoriser: each
# chunk of CH points is transposed into x/y/z rows in cache, the inner loop is
# branch-free (choices are selects, the status integer arithmetic on the
# comparisons), and nothing is stored that the caller did not ask for: the
# angle pairs are written only when `want` is set (the errors and parallax
# of a `Triangulation` are computed on first access by a second call).

CH = 1024
_SOA = dict(parallel=True, cache=True, error_model="numpy", nogil=True, boundscheck=False,
            fastmath={"contract", "arcp", "nsz", "afn", "reassoc"})
_SOA_INLINE = dict(inline="always", cache=True, error_model="numpy", boundscheck=False,
                   fastmath={"contract", "arcp", "nsz", "afn", "reassoc"})


@njit(**_SOA_INLINE)
def _soa_above(yy, x, c, s):
    """`_above` without branches: angle atan2(sqrt(yy), x) > eps."""
    b = x * s
    pos = (b < 0.0) | (yy * c * c > b * b)
    neg = (b < 0.0) & (yy * c * c < b * b)
    return pos if c >= 0.0 else neg


@njit(**_SOA_INLINE)
def _soa_status(x0, x1, x2, deg, lam0, lam1, e0, e1, par, ce, se, cp, sp):
    """(status, point) by precedence, as integer arithmetic on the tests."""
    deg = deg | ~(math.isfinite(x0) & math.isfinite(x1) & math.isfinite(x2))
    behind = (lam0 <= 0.0) | (lam1 <= 0.0)
    large = _soa_above(e0[0], e0[1], ce, se) | _soa_above(e1[0], e1[1], ce, se)
    low = ~_soa_above(par[0], par[1], cp, sp)
    code = 3 * np.int8(low)
    code = 2 if large else code
    code = 1 if behind else code
    code = 4 if deg else code
    return np.int8(code), (_NAN if deg else x0), (_NAN if deg else x1), (_NAN if deg else x2)


@njit(**_SOA_INLINE)
def _soa_transpose_in(f0, f1, a, m, buf):
    for k in range(m):
        i = a + k
        buf[0, k] = f0[i, 0]
        buf[1, k] = f0[i, 1]
        buf[2, k] = f0[i, 2]
        buf[3, k] = f1[i, 0]
        buf[4, k] = f1[i, 1]
        buf[5, k] = f1[i, 2]


@njit(**_SOA_INLINE)
def _soa_transpose_out(a, m, buf, st, out_x, out_s, want, pairs, yy_e, x_e, yy_p, x_p):
    for k in range(m):
        i = a + k
        out_x[i, 0] = buf[6, k]
        out_x[i, 1] = buf[7, k]
        out_x[i, 2] = buf[8, k]
        out_s[i] = st[k]
    if want:
        for k in range(m):
            i = a + k
            yy_e[i, 0], x_e[i, 0] = pairs[0, k], pairs[1, k]
            yy_e[i, 1], x_e[i, 1] = pairs[2, k], pairs[3, k]
            yy_p[i], x_p[i] = pairs[4, k], pairs[5, k]


@njit(**_SOA_INLINE)
def _soa_finish(k, m, c, t0, t1, t2, th, buf, st, pairs):
    """`_finish` for chunk row k: point, status and the angle pairs."""
    m00, m01, m02, m10, m11, m12 = m
    c00, c01, c02, c10, c11, c12 = c
    e0 = _angle_pair(m00, m01, m02, c00, c01, c02)
    e1 = _angle_pair(m10, m11, m12, c10, c11, c12)
    z0, z1, z2 = _cross(c10, c11, c12, c00, c01, c02)
    zz = z0 * z0 + z1 * z1 + z2 * z2
    par = (zz, _dot(c00, c01, c02, c10, c11, c12))
    n0 = _dot(c00, c01, c02, c00, c01, c02)
    n1 = _dot(c10, c11, c12, c10, c11, c12)
    deg = ~(zz > _SIN_PARALLEL * _SIN_PARALLEL * n0 * n1)
    w = 1.0 / zz
    u0, u1, u2 = _cross(t0, t1, t2, c10, c11, c12)
    v0, v1, v2 = _cross(t0, t1, t2, c00, c01, c02)
    lam0 = _dot(z0, z1, z2, u0, u1, u2) * w
    lam1 = _dot(z0, z1, z2, v0, v1, v2) * w
    code, x0, x1, x2 = _soa_status(t0 + lam0 * c00, t1 + lam0 * c01, t2 + lam0 * c02, deg,
                                   lam0, lam1, e0, e1, par, th[0], th[1], th[2], th[3])
    st[k] = code
    buf[6, k], buf[7, k], buf[8, k] = x0, x1, x2
    pairs[0, k], pairs[1, k] = e0
    pairs[2, k], pairs[3, k] = e1
    pairs[4, k], pairs[5, k] = par


@njit(**_SOA_INLINE)
def _soa_rays(R, buf, k):
    x0, x1, x2 = buf[0, k], buf[1, k], buf[2, k]
    return (R[0, 0] * x0 + R[0, 1] * x1 + R[0, 2] * x2,
            R[1, 0] * x0 + R[1, 1] * x1 + R[1, 2] * x2,
            R[2, 0] * x0 + R[2, 1] * x1 + R[2, 2] * x2,
            buf[3, k], buf[4, k], buf[5, k])


# One kernel per correction, alike but for the call in the inner loop: the
# correction must be inlined there for LLVM to vectorise the loop, and numba
# inlines a function passed as an argument only per compiled kernel anyway.

@njit(**_SOA)
def soa_l1(f0, f1, R, t, th, out_x, out_s, want, yy_e, x_e, yy_p, x_p):
    n = f0.shape[0]
    t0, t1, t2 = t[0], t[1], t[2]
    for ch in prange((n + CH - 1) // CH):
        a = ch * CH
        m = min(n, a + CH) - a
        buf, pairs, st = np.empty((9, CH)), np.empty((6, CH)), np.empty(CH, np.int8)
        _soa_transpose_in(f0, f1, a, m, buf)
        for k in range(m):
            r = _soa_rays(R, buf, k)
            c = correct_l1(r[0], r[1], r[2], r[3], r[4], r[5], t0, t1, t2)
            _soa_finish(k, r, c, t0, t1, t2, th, buf, st, pairs)
        _soa_transpose_out(a, m, buf, st, out_x, out_s, want, pairs, yy_e, x_e, yy_p, x_p)


@njit(**_SOA)
def soa_linf(f0, f1, R, t, th, out_x, out_s, want, yy_e, x_e, yy_p, x_p):
    n = f0.shape[0]
    t0, t1, t2 = t[0], t[1], t[2]
    for ch in prange((n + CH - 1) // CH):
        a = ch * CH
        m = min(n, a + CH) - a
        buf, pairs, st = np.empty((9, CH)), np.empty((6, CH)), np.empty(CH, np.int8)
        _soa_transpose_in(f0, f1, a, m, buf)
        for k in range(m):
            r = _soa_rays(R, buf, k)
            c = correct_linf(r[0], r[1], r[2], r[3], r[4], r[5], t0, t1, t2)
            _soa_finish(k, r, c, t0, t1, t2, th, buf, st, pairs)
        _soa_transpose_out(a, m, buf, st, out_x, out_s, want, pairs, yy_e, x_e, yy_p, x_p)


@njit(**_SOA)
def soa_l2(f0, f1, R, t, th, out_x, out_s, want, yy_e, x_e, yy_p, x_p):
    n = f0.shape[0]
    t0, t1, t2 = t[0], t[1], t[2]
    for ch in prange((n + CH - 1) // CH):
        a = ch * CH
        m = min(n, a + CH) - a
        buf, pairs, st = np.empty((9, CH)), np.empty((6, CH)), np.empty(CH, np.int8)
        _soa_transpose_in(f0, f1, a, m, buf)
        for k in range(m):
            r = _soa_rays(R, buf, k)
            c = correct_l2(r[0], r[1], r[2], r[3], r[4], r[5], t0, t1, t2)
            _soa_finish(k, r, c, t0, t1, t2, th, buf, st, pairs)
        _soa_transpose_out(a, m, buf, st, out_x, out_s, want, pairs, yy_e, x_e, yy_p, x_p)


@njit(**_SOA)
def soa_midpoint(f0, f1, R, t, th, out_x, out_s, want, yy_e, x_e, yy_p, x_p):
    n = f0.shape[0]
    t0, t1, t2 = t[0], t[1], t[2]
    for ch in prange((n + CH - 1) // CH):
        a = ch * CH
        m = min(n, a + CH) - a
        buf, pairs, st = np.empty((9, CH)), np.empty((6, CH)), np.empty(CH, np.int8)
        _soa_transpose_in(f0, f1, a, m, buf)
        for k in range(m):
            m00, m01, m02, m10, m11, m12 = _soa_rays(R, buf, k)
            z0, z1, z2 = _cross(m10, m11, m12, m00, m01, m02)
            zz = z0 * z0 + z1 * z1 + z2 * z2
            w = 1.0 / zz
            u0, u1, u2 = _cross(t0, t1, t2, m10, m11, m12)
            v0, v1, v2 = _cross(t0, t1, t2, m00, m01, m02)
            lam0 = _dot(z0, z1, z2, u0, u1, u2) * w
            lam1 = _dot(z0, z1, z2, v0, v1, v2) * w
            x0 = 0.5 * (t0 + lam0 * m00 + lam1 * m10)
            x1 = 0.5 * (t1 + lam0 * m01 + lam1 * m11)
            x2 = 0.5 * (t2 + lam0 * m02 + lam1 * m12)
            e0 = _angle_pair(m00, m01, m02, x0 - t0, x1 - t1, x2 - t2)
            e1 = _angle_pair(m10, m11, m12, x0, x1, x2)
            par = _angle_pair(x0 - t0, x1 - t1, x2 - t2, x0, x1, x2)
            n0 = _dot(m00, m01, m02, m00, m01, m02)
            n1 = _dot(m10, m11, m12, m10, m11, m12)
            deg = ~(zz > _SIN_PARALLEL * _SIN_PARALLEL * n0 * n1)
            code, y0, y1, y2 = _soa_status(x0, x1, x2, deg, lam0, lam1, e0, e1, par,
                                           th[0], th[1], th[2], th[3])
            st[k] = code
            buf[6, k], buf[7, k], buf[8, k] = y0, y1, y2
            pairs[0, k], pairs[1, k] = e0
            pairs[2, k], pairs[3, k] = e1
            pairs[4, k], pairs[5, k] = par
        _soa_transpose_out(a, m, buf, st, out_x, out_s, want, pairs, yy_e, x_e, yy_p, x_p)


SOA_KERNELS = {"midpoint": soa_midpoint, "l1": soa_l1, "l2": soa_l2, "linf": soa_linf}


# --- angles from the returned points (the lazy errors and parallax) ---------
# A `Triangulation`'s errors are the angles between each observed ray and the
# ray from its camera centre to the returned point, its parallax the angle at
# that point: for a point in front of both cameras they follow from the point
# itself, so reading them costs one pass over rays and points, not the
# correction again. The arctangent is our own, branch-free (selects only), so
# that the loop vectorises; libm's atan2 does not.

# exact IEEE division and no reassociation (see _geometry.atan2_pos)
_ANG_FM = {"contract", "nsz"}
_ANG = dict(parallel=True, cache=True, error_model="numpy", nogil=True, boundscheck=False,
            fastmath=_ANG_FM)


@njit(inline="always", cache=True, error_model="numpy", boundscheck=False, fastmath=_ANG_FM)
def _rows_in(flat, a, m, buf, r):
    """Columns of rows a .. a+m-1 of an (N, 3) array, as its flat view, into
    buf[r], buf[r+1], buf[r+2]: the constant stride of 3 lets LLVM vectorise
    the de-interleave (2D indexing has a run-time stride; measured 1.6x
    slower)."""
    b0, b1, b2 = buf[r], buf[r + 1], buf[r + 2]
    o = 3 * a
    for k in range(m):
        b0[k] = flat[o + 3 * k]
        b1[k] = flat[o + 3 * k + 1]
        b2[k] = flat[o + 3 * k + 2]


@njit(**_ANG)
def soa_angles(f0, f1, R, t, X, errors, parallax):
    """errors (N, 2) and parallax (N,) of points X (N, 3) in camera 1's frame:
    angle(R f0, X - t), angle(f1, X) and angle(X - t, X). All C-contiguous."""
    n = f0.shape[0]
    F0, F1, XX, E = f0.reshape(-1), f1.reshape(-1), X.reshape(-1), errors.reshape(-1)
    t0, t1, t2 = t[0], t[1], t[2]
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    for ch in prange((n + CH - 1) // CH):
        a = ch * CH
        m = min(n, a + CH) - a
        buf, out = np.empty((9, CH)), np.empty((3, CH))
        _rows_in(F0, a, m, buf, 0)
        _rows_in(F1, a, m, buf, 3)
        _rows_in(XX, a, m, buf, 6)
        o0, o1, o2 = out[0], out[1], out[2]
        for k in range(m):
            y0, y1, y2 = buf[0, k], buf[1, k], buf[2, k]
            m0 = r00 * y0 + r01 * y1 + r02 * y2
            m1 = r10 * y0 + r11 * y1 + r12 * y2
            m2 = r20 * y0 + r21 * y1 + r22 * y2
            x0, x1, x2 = buf[6, k], buf[7, k], buf[8, k]
            d0, d1, d2 = x0 - t0, x1 - t1, x2 - t2
            o0[k] = angle_between(m0, m1, m2, d0, d1, d2)
            o1[k] = angle_between(buf[3, k], buf[4, k], buf[5, k], x0, x1, x2)
            o2[k] = angle_between(d0, d1, d2, x0, x1, x2)
        for k in range(m):
            E[2 * (a + k)] = o0[k]
            E[2 * (a + k) + 1] = o1[k]
            parallax[a + k] = o2[k]
