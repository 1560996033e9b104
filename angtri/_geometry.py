"""Inline geometric primitives of the compiled kernels (numba), written once.

Both kernel layouts of `_kernels` (a point per iteration, and structure of
arrays) and the track kernels of `tracks` are built from these. Vectors are
passed as scalars (a0, a1, a2): numba keeps them in registers.
"""
import math

import numpy as np
from numba import njit

_NAN = np.nan
# exact IEEE division and no reassociation: atan2_pos's offsets' order matters
_FM = {"contract", "nsz"}
_INLINE = dict(inline="always", cache=True, error_model="numpy", boundscheck=False, fastmath=_FM)


@njit(**_INLINE)
def cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(**_INLINE)
def dot(a0, a1, a2, b0, b1, b2):
    return a0 * b0 + a1 * b1 + a2 * b2


@njit(**_INLINE)
def angle_pair(a0, a1, a2, b0, b1, b2):
    """(|a x b|^2, a . b): the angle between a and b is atan2(sqrt(.), .)."""
    c0, c1, c2 = cross(a0, a1, a2, b0, b1, b2)
    return c0 * c0 + c1 * c1 + c2 * c2, dot(a0, a1, a2, b0, b1, b2)


# atan(r) = r + r z P(z), z = r^2, on |r| <= tan(pi/8): Chebyshev fit of
# degree 11 in z to the series, within 0.75 ulp there (see the tests).
_AT = (-0.33333333333333337, 0.1999999999999962, -0.14285714285602316, 0.11111111096894549,
       -0.09090908242076301, 0.07692279451938118, -0.06666091989865791, 0.05874844570771875,
       -0.05198885247394893, 0.0440217132138834, -0.030614755924315073, 0.011798947457864303)
_AT0, _AT1, _AT2, _AT3, _AT4, _AT5, _AT6, _AT7, _AT8, _AT9, _AT10, _AT11 = _AT
_TAN_PI_8 = 0.41421356237309503
# pi/4, pi/2 and pi as hi + lo: the offsets added to the reduced arctangent
_PI4_HI, _PI4_LO = 0.7853981633974483, 3.061616997868383e-17
_PI2_HI, _PI2_LO = 1.5707963267948966, 6.123233995736766e-17
_PI_HI, _PI_LO = 3.141592653589793, 1.2246467991473532e-16


@njit(**_INLINE)
def atan2_pos(y, x):
    """atan2(y, x) for y >= 0, within 3 ulp (numpy's within 1; the worst
    case, 2.5 measured, is just above tan(pi/8), where the reduction rounds);
    branch-free (selects only), so loops over it vectorise, which libm's
    atan2 does not.

    With b = max(y, |x|), s = min(y, |x|): atan(s/b), as atan((s-b)/(s+b))
    + pi/4 where s/b > tan(pi/8), then pi/2 minus it where y > |x| and pi
    minus that where x < 0; NaN in, NaN out."""
    ax = abs(x)
    sw = y > ax
    big = y if sw else ax
    small = ax if sw else y
    red = small > _TAN_PI_8 * big
    num = small - big if red else small
    den = small + big if red else big
    r = num / (den if den > 0.0 else 1.0)   # y = x = 0: 0, as numpy's
    z = r * r
    p = _AT11
    p = p * z + _AT10
    p = p * z + _AT9
    p = p * z + _AT8
    p = p * z + _AT7
    p = p * z + _AT6
    p = p * z + _AT5
    p = p * z + _AT4
    p = p * z + _AT3
    p = p * z + _AT2
    p = p * z + _AT1
    p = p * z + _AT0
    q = r + r * (z * p)
    hi = _PI4_HI if red else 0.0
    lo = _PI4_LO if red else 0.0
    hi, lo, q = (_PI2_HI - hi if sw else hi), (_PI2_LO - lo if sw else lo), (-q if sw else q)
    neg = x < 0.0
    hi, lo, q = (_PI_HI - hi if neg else hi), (_PI_LO - lo if neg else lo), (-q if neg else q)
    a = hi + (q + lo)
    return a if (x == x) & (y == y) else _NAN


@njit(**_INLINE)
def angle(y, x):
    """atan2(y, x) for y >= 0 in scalar code: below 0.05 rad (where inliers
    live) by the arctangent series of y/x to z^13, truncated under 1e-17
    relative (about an ulp, as atan2_pos), with one division and one branch;
    atan2_pos elsewhere. The vectorised loops take atan2_pos itself, whose
    selects LLVM can vectorise."""
    if x > 0.0 and y <= 0.05 * x:
        z = y / x
        z2 = z * z
        return z * (1.0 + z2 * (-1.0 / 3.0 + z2 * (0.2 + z2 * (-1.0 / 7.0 + z2 * (
            1.0 / 9.0 + z2 * (-1.0 / 11.0 + z2 * (1.0 / 13.0)))))))
    return atan2_pos(y, x)


@njit(**_INLINE)
def angle_between(a0, a1, a2, b0, b1, b2):
    """The angle (radians, [0, pi]) between vectors a and b, any lengths."""
    yy, x = angle_pair(a0, a1, a2, b0, b1, b2)
    return atan2_pos(math.sqrt(yy), x)


@njit(**_INLINE)
def ray_error(X, d, c):
    """Angle between the ray d (3,) and the direction from centre c (3,) to X
    (3,), in scalar code (`angle`)."""
    yy, x = angle_pair(d[0], d[1], d[2], X[0] - c[0], X[1] - c[1], X[2] - c[2])
    return angle(math.sqrt(yy), x)


@njit(cache=True, error_model="numpy", fastmath={"contract"})
def solve3(h00, h01, h02, h11, h12, h22, g0, g1, g2):
    """(-h^-1 g, whether symmetric h is positive definite)."""
    c00 = h11 * h22 - h12 * h12
    c01 = h12 * h02 - h01 * h22
    c02 = h01 * h12 - h11 * h02
    det = h00 * c00 + h01 * c01 + h02 * c02
    if not (h00 > 0 and h00 * h11 - h01 * h01 > 0 and det > 1e-300 and math.isfinite(det)):
        return 0.0, 0.0, 0.0, False
    c11 = h00 * h22 - h02 * h02
    c12 = h02 * h01 - h00 * h12
    c22 = h00 * h11 - h01 * h01
    return (-(g0 * c00 + g1 * c01 + g2 * c02) / det,
            -(g0 * c01 + g1 * c11 + g2 * c12) / det,
            -(g0 * c02 + g1 * c12 + g2 * c22) / det, True)
