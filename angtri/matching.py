"""OpenCV features and pose-aware matching of an image pair, on rays.

`features.detect(img)` runs once per image; `match(f0, f1, cam0, cam1, R, t)` for any
pair with known cameras and relative pose (x1 = R x0 + t). Everything works
on unit rays and camera projection, so every COLMAP camera model (fisheye
beyond 90 degrees and 360-degree panoramas included) is treated alike.

The matcher ("verified", the default) runs these stages, each counted:
1. candidates: keypoints of the other image whose rays one move of at most
   `tol` makes coplanar with the baseline (the paper's L1 correction, Lemma 2:
   |[t, m0, m1]| <= sin(tol) max(|t x m0|, |t x m1|) for unit t, m0 = R f0,
   m1 = f1) and that meet in front of both cameras (or are near-parallel);
   searched in tiers of distance to the epipole, each sorted by epipolar-
   plane angle and visited within a window that holds every candidate, so
   exactly the brute-force candidates;
2. mutual: the best candidate by descriptor in both directions (no ratio
   test by default: the stages below judge ambiguity better);
3. triangulated: the method and the discard rules, and a reprojection error
   under `max_px` in both images;
4. orientation/scale: keypoint 1's orientation and scale predicted from
   keypoint 0's through the local plane at the point (normal to ray 0); the
   residual, relative to the consensus of the 8 nearest matches, within
   20 degrees and 0.35 octaves; then one match per pixel pair (SIFT gives
   a keypoint one entry per dominant orientation);
5. dense: a 9x9 patch warped by that plane, slid along the epipolar line
   (+-8 px) in the other image, NCC over the window and its four halves,
   both ways: in no profile may a shift beyond 1 px beat the best within
   1 px by more than half a standard error (Fisher's z), so a clear peak
   elsewhere rejects the match and a flat profile on weak texture does not;
   in the pixels SIFT worked in (enlarged images enlarged here too);
6. depth support: at least 4 of the 16 nearest survivors in image 0 at a
   depth within 2% of the point's own.
The "fast" matcher stops after stage 2 and keeps one match per pixel pair
(angtri 0.1's behaviour, with the ratio 0.7).
"""
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from .cameras import cam_rays, pixel_angle, project
from .features import Features, enlarged_size

MATCHERS = ("verified", "fast")
CANDIDATE_RATIO = 0.95  # Lowe's ratio for the unverified candidates (`match`): loose, a track's geometry judges them


def cache_settings():
    """What a matches.h5 made earlier must agree on to be reused, beyond the
    options (`matches.settings`)."""
    return {"candidate_ratio": CANDIDATE_RATIO}


# --- stage 1-2: candidates along the epipolar planes, mutual best ------------------

@njit(cache=True, inline="always")
def _candidate(mq, cq, sq, mk, sk, t, sin_tol, sin_far, q, k):
    """The L1 test and the cheirality test of query q (image 0) against
    target k (image 1); both symmetric in the two."""
    triple = cq[q, 0] * mk[k, 0] + cq[q, 1] * mk[k, 1] + cq[q, 2] * mk[k, 2]
    if abs(triple) > sin_tol * max(sq[q], sk[k]):
        return False
    # z = m1 x m0: the closest points of the two rays have depths of the
    # signs of z . (t x m1) (ray 0) and z . (t x m0) (ray 1).
    z0 = mk[k, 1] * mq[q, 2] - mk[k, 2] * mq[q, 1]
    z1 = mk[k, 2] * mq[q, 0] - mk[k, 0] * mq[q, 2]
    z2 = mk[k, 0] * mq[q, 1] - mk[k, 1] * mq[q, 0]
    if z0 * z0 + z1 * z1 + z2 * z2 > sin_far * sin_far:
        ck0 = t[1] * mk[k, 2] - t[2] * mk[k, 1]
        ck1 = t[2] * mk[k, 0] - t[0] * mk[k, 2]
        ck2 = t[0] * mk[k, 1] - t[1] * mk[k, 0]
        u = z0 * cq[q, 0] + z1 * cq[q, 1] + z2 * cq[q, 2]
        v = z0 * ck0 + z1 * ck1 + z2 * ck2
        if not (u > 0 and v > 0):
            return False
    return True


@njit(cache=True, fastmath=True, inline="always")
def _dist(dq, dk, q, k):
    """Squared L2 distance of the uint8 descriptors dq[q] and dk[k], exact
    in int32 (up to 33,000 dimensions of 0..255). Each step is cast back to
    its narrow type: numba widens integer arithmetic to int64, which halves
    the SIMD lanes (8.2 ns against 17.5 ns for 128 bytes alone on this VM's
    Zen 4; the search kernel, bound by its tests, gained about 4%)."""
    d = np.int32(0)
    for j in range(dq.shape[1]):
        e = np.int16(np.int16(dq[q, j]) - np.int16(dk[k, j]))
        d = np.int32(d + np.int32(np.int32(e) * np.int32(e)))
    return d


@njit(parallel=True, cache=True)
def _best_two(mq, cq, sq, phq, mk, sk, blocks, block_s, phk, t, dq, dk,
              sin_tol, sin_far, order, chunks, out_best, out_d1, out_d2, out_n, rev_best, rev_d1, rev_d2, rev_n):
    """For each query ray (image 0) and each target ray (image 1) its two
    nearest candidates in the other image by descriptor (squared L2) and
    its number of candidates, from one pass over the candidate pairs (the
    test is symmetric: the same pairs from either side). The targets (mk,
    sk, dk, phk) come in blocks (rows blocks[b]:blocks[b+1]) of |t x m| >=
    block_s[b], each sorted by epipolar-plane angle phk in [0, pi): a
    candidate of a query lies within asin(sin_tol / min(|t x m_q|,
    block_s[b])) of its plane angle (the L1 test below, with |t x m_k| >=
    block_s[b]), so each block is visited in that window only, over
    contiguous rows. The queries are taken in `order` (by plane angle:
    neighbours read the same targets, from the cache rather than memory),
    split into `chunks` runs on the threads, each with its own best two of
    the targets, merged in order at the end (the result does not depend on
    the number of threads)."""
    NQ, NK = mq.shape[0], mk.shape[0]
    cb = np.full((chunks, NK), -1, np.int64)
    c1 = np.full((chunks, NK), np.inf)
    c2 = np.full((chunks, NK), np.inf)
    cn = np.zeros((chunks, NK), np.int64)
    for c in prange(chunks):
        for i in range(c * NQ // chunks, (c + 1) * NQ // chunks):
            q = order[i]
            best, d1, d2, n = -1, np.inf, np.inf, 0
            for blk in range(len(blocks) - 1):
                lo_row, hi_row = blocks[blk], blocks[blk + 1]
                if hi_row == lo_row:
                    continue
                b = sin_tol / max(min(sq[q], block_s[blk]), 1e-300)
                if b >= 1.0:
                    ranges = ((-1.0, 4.0), (0.0, 0.0))
                else:
                    w = math.asin(b)
                    lo, hi = phq[q] - w, phq[q] + w
                    if lo < 0:
                        ranges = ((0.0, hi), (lo + np.pi, 4.0))
                    elif hi > np.pi:
                        ranges = ((lo, 4.0), (0.0, hi - np.pi))
                    else:
                        ranges = ((lo, hi), (0.0, 0.0))
                ph = phk[lo_row:hi_row]
                for r in range(2):
                    a, z = ranges[r]
                    if not z > a:
                        continue
                    k0 = lo_row + np.searchsorted(ph, a)
                    k1 = lo_row + np.searchsorted(ph, z, side="right")
                    for k in range(k0, k1):
                        if not _candidate(mq, cq, sq, mk, sk, t, sin_tol, sin_far, q, k):
                            continue
                        n += 1
                        d = _dist(dq, dk, q, k)
                        if d < d1:
                            best, d2, d1 = k, d1, d
                        elif d < d2:
                            d2 = d
                        cn[c, k] += 1
                        if d < c1[c, k]:
                            cb[c, k], c2[c, k], c1[c, k] = q, c1[c, k], d
                        elif d < c2[c, k]:
                            c2[c, k] = d
            out_best[q], out_d1[q], out_d2[q], out_n[q] = best, d1, d2, n
    for k in prange(NK):
        best, d1, d2, n = -1, np.inf, np.inf, 0
        for c in range(chunks):
            n += cn[c, k]
            if c1[c, k] < d1:
                d2 = min(d1, c2[c, k])
                best, d1 = cb[c, k], c1[c, k]
            elif c1[c, k] < d2:
                d2 = c1[c, k]
        rev_best[k], rev_d1[k], rev_d2[k], rev_n[k] = best, d1, d2, n


CHUNKED_FROM = 2048   # query keypoints from which `_best_two` splits them over the threads


def _plane_angles(c, t):
    """Angle in [0, pi) of each epipolar plane (normal c = t x m) about t."""
    u = np.cross(t, [1.0, 0, 0] if abs(t[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(t, u)
    return np.mod(np.arctan2(c @ v, c @ u), np.pi)


def _uint8(d):
    d = np.asarray(d)
    if d.dtype != np.uint8:
        if d.size and (d.min() < 0 or d.max() > 255 or not np.array_equal(d, np.round(d))):
            raise ValueError("descriptors must be integers in 0..255")
        d = d.astype(np.uint8)
    return np.ascontiguousarray(d)


def epipolar_match(f0, f1, d0, d1, R, t, tol, ratio=0.7, binary=False, with_ratio=False):
    """Mutual, ratio-tested best matches among epipolar candidates.

    f0 (N0, 3), f1 (N1, 3) rays of cameras 0 and 1; d0, d1 descriptors of
    integers in 0..255 (uint8: SIFT's, or a binary one's bits); x1 = R x0 + t; tol radians. Returns (i0, i1,
    n_candidates) with n_candidates per keypoint of image 0; with_ratio also
    each match's Lowe ratio (its distance over the second best's, the
    larger of the two directions; 0 where a keypoint has one candidate).
    """
    def unit(v):
        v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
        return np.ascontiguousarray(v / np.linalg.norm(v, axis=-1, keepdims=True))
    d0, d1 = _uint8(d0), _uint8(d1)
    t = unit(t)[0]
    m0, m1 = unit(np.asarray(f0) @ np.asarray(R).T), unit(f1)
    c0, c1 = np.cross(t, m0), np.cross(t, m1)
    s0, s1 = np.linalg.norm(c0, axis=1), np.linalg.norm(c1, axis=1)
    ph0, ph1 = _plane_angles(c0, t), _plane_angles(c1, t)
    sin_tol, sin_far = math.sin(tol), math.sin(min(4 * tol, math.pi / 2))
    # tiers of |t x m| (sine of the angle to the epipole), a factor sqrt(2)
    # apart down to 2 sin_tol: a query's window in a tier is at most sqrt(2)
    # wider than the band its candidates there lie in. (Four tiers, 0.5,
    # 0.1, 0.1 and 0, tested 12.6 rays per candidate on a video walking
    # forward, where many rays lie near the epipole; these test 3.7, half of
    # them on the wrong side of the epipole, which the cheirality test drops.)
    steps = int(max(1, math.ceil(2 * math.log2(1 / max(2 * sin_tol, 1e-6)))))
    tiers = np.array([2 ** (-k / 2) for k in range(1, steps)] + [0.0])
    n0_, n1_ = len(m0), len(m1)
    tier = np.searchsorted(-tiers, -np.nan_to_num(s1), side="left")   # s1 >= tiers[tier]
    perm = np.lexsort((ph1, tier))
    blocks = np.searchsorted(tier[perm], np.arange(len(tiers) + 1)).astype(np.int64)
    b0, e10, e20, cnt0 = np.full(n0_, -1, np.int64), np.full(n0_, np.inf), np.full(n0_, np.inf), np.zeros(n0_, np.int64)
    b1, e11, e21, cnt1 = np.full(n1_, -1, np.int64), np.full(n1_, np.inf), np.full(n1_, np.inf), np.zeros(n1_, np.int64)
    if n0_ and n1_:
        import numba
        chunks = min(16, numba.get_num_threads() * 4) if n0_ >= CHUNKED_FROM else 1
        _best_two(m0, np.ascontiguousarray(c0), s0, ph0, m1[perm], s1[perm], blocks, tiers,
                  np.ascontiguousarray(ph1[perm]), t, d0, d1[perm], sin_tol, sin_far,
                  np.argsort(ph0, kind="stable"), chunks, b0, e10, e20, cnt0, b1, e11, e21, cnt1)
        b0 = np.where(b0 >= 0, perm[np.maximum(b0, 0)], -1)
        inv = np.empty(n1_, np.int64)
        inv[perm] = np.arange(n1_)
        b1, e11, e21, cnt1 = b1[inv], e11[inv], e21[inv], cnt1[inv]
    out = []
    for best, e1, e2, cnt in ((b0, e10, e20, cnt0), (b1, e11, e21, cnt1)):
        # Lowe's ratio on distances: squared L2 for float descriptors,
        # Hamming (the squared L2 of the unpacked bits) for binary ones.
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(np.isfinite(e2), e1 / e2, 0.0) if binary else np.sqrt(np.where(np.isfinite(e2), e1 / e2, 0.0))
        passes = r < ratio
        out.append((best, passes, cnt, r))
    (b0, p0, n0, r0), (b1, p1, _, r1) = out
    i0 = np.flatnonzero((b0 >= 0) & p0)
    i1 = b0[i0]
    mutual = (b1[i1] == i0) & p1[i1]
    i0, i1 = i0[mutual], i1[mutual]
    if with_ratio:
        return i0, i1, n0, np.maximum(r0[i0], r1[i1])
    return i0, i1, n0


# --- stage 4-6: verification through the local plane ---------------------------------

def local_geometry(cam0, cam1, R, t, xy0, X0, h=0.5):
    """Per match: the 2x2 Jacobian J (pixels of image 0 -> image 1) of the
    plane through X0 (camera 0 frame) normal to ray 0, and the unit
    epipolar directions e1 (image 1, at the projection of X0) and e0 (image
    0): how each image point moves as the depth along the other ray grows."""
    n = len(xy0)
    r0 = cam_rays(cam0, xy0)
    depth = np.linalg.norm(X0, axis=1)
    nrm = r0                                     # plane normal (unit)
    off = np.array([[h, 0.0], [0.0, h]])
    # the differences start where ray 0 meets the plane: X0 itself lies off
    # ray 0 where the method moved ray 0 (l1 moves one ray), and a start at
    # X0 would add that offset, over h, to every entry
    base = r0 * ((nrm * X0).sum(1) / (nrm * r0).sum(1))[:, None]
    x1c = project(cam1, base @ R.T + t, check_cheirality=False)
    J = np.empty((n, 2, 2))
    for a in range(2):
        ra = cam_rays(cam0, xy0 + off[a])
        lam = (nrm * X0).sum(1) / (nrm * ra).sum(1)
        Y = ra * lam[:, None]
        J[:, :, a] = (project(cam1, Y @ R.T + t, check_cheirality=False) - x1c) / h
    step = 1e-3 * depth[:, None]
    x1f = project(cam1, (base + step * r0) @ R.T + t, check_cheirality=False)
    e1 = x1f - x1c
    # ray 1 in camera 0's frame, from camera 1's centre c1 = -R^T t
    c1 = -(R.T @ t)
    r1 = X0 - c1
    r1 /= np.linalg.norm(r1, axis=1, keepdims=True)
    x0c = project(cam0, X0, check_cheirality=False)
    e0 = project(cam0, X0 + step * r1, check_cheirality=False) - x0c
    unit = lambda v: v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)  # noqa: E731
    return J, unit(e1), unit(e0)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def orientation_scale_residuals(f0, f1, i0, i1, J, k=8):
    """(dtheta radians, dlog2 scale) of each match against the prediction
    through J, each relative to the consensus (circular mean / median) of
    its k nearest matches in image 0."""
    from scipy.spatial import cKDTree
    a0, a1 = f0.angle[i0], f1.angle[i1]
    d = np.stack([np.cos(a0), np.sin(a0)], 1)
    p = np.einsum("nij,nj->ni", J, d)
    dth = _wrap(a1 - np.arctan2(p[:, 1], p[:, 0]))
    det = np.abs(np.linalg.det(J))
    dls = np.log2(f1.scale[i1] / (f0.scale[i0] * np.sqrt(np.maximum(det, 1e-300))))
    n = len(i0)
    if n < 2:
        return dth, dls
    _, nb = cKDTree(f0.xy[i0]).query(f0.xy[i0], min(k + 1, n))
    nb = nb[:, 1:]
    ok_t = np.isfinite(dth)
    c, s = np.where(ok_t, np.cos(dth), 0)[nb].sum(1), np.where(ok_t, np.sin(dth), 0)[nb].sum(1)
    dth = _wrap(dth - np.arctan2(s, c))
    near = dls[nb]
    dls = dls - (np.median(near, axis=1) if np.isfinite(near).all() else np.nanmedian(near, axis=1))
    return dth, dls


@njit(cache=True)
def _bilinear(img, x, y):
    """img at (x, y) in COLMAP pixel coordinates (centres at +0.5); NaN outside."""
    u, v = x - 0.5, y - 0.5
    if not (u >= 0 and v >= 0 and u <= img.shape[1] - 1 and v <= img.shape[0] - 1):
        return np.nan
    i, j = min(int(v), img.shape[0] - 2), min(int(u), img.shape[1] - 2)
    a, b = v - i, u - j
    return ((1 - a) * ((1 - b) * img[i, j] + b * img[i, j + 1])
            + a * ((1 - b) * img[i + 1, j] + b * img[i + 1, j + 1]))


@njit(cache=True, inline="always")
def _in_window(w, i, j, radius):
    """Window 0: the whole patch; 1, 2: its left, right halves; 3, 4: top,
    bottom (each half includes the centre line)."""
    if w == 0:
        return True
    if w == 1:
        return j <= radius
    if w == 2:
        return j >= radius
    if w == 3:
        return i <= radius
    return i >= radius


@njit(parallel=True, cache=True)
def _dense_check(imgA, imgB, xa, xb, e, J, radius, reach, tol_px, margin):
    """For each match: patch of imgA around xa (offsets in [-radius,
    radius]^2), compared by NCC with imgB sampled at xb + s e + J offset for
    shifts s in [-reach, reach] (0.5 px steps); True when, for the whole
    window and each of its four halves, no shift further than tol_px from
    s = 0 correlates better than the best within tol_px by more than
    `margin` standard errors.
    A match whose patches at s = 0 do not lie inside both images cannot be
    checked and passes (shifts that leave the image are skipped)."""
    side = 2 * radius + 1
    P = side * side
    steps = 4 * reach + 1
    ok = np.zeros(len(xa), np.bool_)
    for m in prange(len(xa)):
        # window 0 is the whole patch, 1-4 its left, right, top, bottom halves
        p = np.empty(P)
        n = np.zeros(5)
        sp = np.zeros(5)
        spp = np.zeros(5)
        good = True
        for i in range(side):
            for j in range(side):
                v = _bilinear(imgA, xa[m, 0] + j - radius, xa[m, 1] + i - radius)
                if not np.isfinite(v):
                    good = False
                p[i * side + j] = v
                for w in range(5):
                    if _in_window(w, i, j, radius):
                        n[w] += 1
                        sp[w] += v
                        spp[w] += v * v
        if not good:
            ok[m] = True
            continue
        inside = True
        for i in range(side):
            for j in range(side):
                dx, dy = j - radius, i - radius
                x = xb[m, 0] + J[m, 0, 0] * dx + J[m, 0, 1] * dy
                y = xb[m, 1] + J[m, 1, 0] * dx + J[m, 1, 1] * dy
                if not np.isfinite(_bilinear(imgB, x, y)):
                    inside = False
        if not inside:
            ok[m] = True
            continue
        near = np.full(5, -np.inf)   # best NCC within tol_px of the match
        far = np.full(5, -np.inf)    # best NCC further along the epipolar line
        sq = np.empty(5)
        sqq = np.empty(5)
        spq = np.empty(5)
        for si in range(steps):
            s = -reach + 0.5 * si
            sq[:] = 0.0
            sqq[:] = 0.0
            spq[:] = 0.0
            valid = True
            for i in range(side):
                for j in range(side):
                    dx, dy = j - radius, i - radius
                    x = xb[m, 0] + s * e[m, 0] + J[m, 0, 0] * dx + J[m, 0, 1] * dy
                    y = xb[m, 1] + s * e[m, 1] + J[m, 1, 0] * dx + J[m, 1, 1] * dy
                    v = _bilinear(imgB, x, y)
                    if not np.isfinite(v):
                        valid = False
                        break
                    pv = p[i * side + j]
                    for w in range(5):
                        if _in_window(w, i, j, radius):
                            sq[w] += v
                            sqq[w] += v * v
                            spq[w] += pv * v
                if not valid:
                    break
            if not valid:
                continue
            for w in range(5):
                vp = spp[w] - sp[w] * sp[w] / n[w]
                vq = sqq[w] - sq[w] * sq[w] / n[w]
                if not (vp > 1e-6 and vq > 1e-6):
                    continue
                c = (spq[w] - sp[w] * sq[w] / n[w]) / math.sqrt(vp * vq)
                if abs(s) <= tol_px:
                    near[w] = max(near[w], c)
                else:
                    far[w] = max(far[w], c)
        # A profile fails when a peak away from the match beats the best near
        # it by more than `margin` standard errors of a correlation (Fisher's
        # z, se = sqrt(2 / (n - 3)) for the difference of two): a flat
        # profile on weak texture is not evidence against the match.
        good = True
        for w in range(5):
            n_w = P if w == 0 else side * (radius + 1)
            zn = math.atanh(min(near[w], 0.999999)) if near[w] > -1 else -np.inf
            zf = math.atanh(min(far[w], 0.999999)) if far[w] > -1 else -np.inf
            if not (near[w] > -np.inf) or zf - zn > margin * math.sqrt(2.0 / (n_w - 3)):
                good = False
        ok[m] = good
    return ok


def dense_factor(f0, f1, cam0, cam1):
    """The factor both images of a pair are enlarged by for the dense check:
    the one SIFT ran at, where both were enlarged alike, else none."""
    same = f0.upsample == f1.upsample and (cam0.width, cam0.height) == (cam1.width, cam1.height)
    return f0.upsample if same else 1.0


def dense_image(gray, upsample):
    """The pixels the dense check compares: the gray image at the resolution
    SIFT ran at (enlarged by the factor `upsample`, as float32), or the uint8
    image itself where SIFT took it as it is (the same values, a quarter of
    the bytes: 2 MB a 1080p frame, in each worker's image cache)."""
    if upsample == 1.0 and gray.dtype == np.uint8:
        return np.ascontiguousarray(gray)
    g = np.ascontiguousarray(gray, dtype=np.float32)
    if upsample != 1.0:
        import cv2
        g = cv2.resize(g, enlarged_size(g.shape[1], g.shape[0], upsample), interpolation=cv2.INTER_LINEAR)
    return g


def dense_check(g0, g1, xy0, xy1, J, e0, e1, scale0=1.0, scale1=1.0, radius=4, reach=8, tol_px=1.0, margin=0.5):
    """Left-right dense check of `_dense_check`, image 0 -> 1 and back, of
    the `dense_image`s g0, g1: pixels xy0, xy1 of the images map to theirs
    by the factors scale0, scale1 (per axis; the window and the search range
    are in their pixels, J and the unit epipolar directions e0, e1 taken as
    they are: the two images enlarged alike)."""
    xy0, xy1 = xy0 * scale0, xy1 * scale1
    Jinv = np.linalg.inv(np.where(np.isfinite(J), J, 0) + 1e-12 * np.eye(2))
    fwd = _dense_check(g0, g1, np.ascontiguousarray(xy0), np.ascontiguousarray(xy1),
                       np.ascontiguousarray(e1), np.ascontiguousarray(J), radius, reach, tol_px, margin)
    bwd = _dense_check(g1, g0, np.ascontiguousarray(xy1), np.ascontiguousarray(xy0),
                       np.ascontiguousarray(e0), np.ascontiguousarray(Jinv), radius, reach, tol_px, margin)
    return fwd & bwd


def depth_support(xy, depth, k=16, need=4, rel=0.02, query=None):
    """True where at least `need` of the k nearest others (in image 0) have
    a depth within `rel` of the point's own; for the points `query`
    (indices) only, if given (their neighbours still among all)."""
    from scipy.spatial import cKDTree
    n = len(xy)
    q = np.arange(n) if query is None else np.asarray(query, np.int64)
    if n <= need:
        return np.zeros(len(q), bool)
    _, nb = cKDTree(xy).query(xy[q], min(k + 1, n))
    nb = nb[:, 1:]
    d = depth[q][:, None]
    return (np.abs(depth[nb] - d) <= rel * d).sum(1) >= need


# --- the matcher ------------------------------------------------------------------------

def _first_of_each(xy0, xy1):
    """Rows holding the first match of each distinct pixel pair, in order."""
    if not len(xy0):
        return np.empty(0, np.int64)
    key = np.round(np.column_stack([xy0, xy1]), 2)
    order = np.lexsort(key.T[::-1])
    k = key[order]
    new = np.r_[True, (k[1:] != k[:-1]).any(1)]
    return np.sort(order[new])

@dataclass
class PairMatches:
    """Matches of an image pair that survived every stage.

    i0, i1 (K,) keypoint indices; points (K, 3) in camera 0's frame;
    result: the `Triangulation` of the kept matches (camera 1's frame);
    stages: {stage: matches left after it}; n_candidates (N0,) epipolar
    candidates per keypoint of image 0; tol radians; verified (K,) which
    passed every stage of the matcher (see `match`'s candidates)."""
    i0: np.ndarray
    i1: np.ndarray
    points: np.ndarray
    result: object
    stages: dict = field(default_factory=dict)
    n_candidates: np.ndarray = None
    tol: float = 0.0
    discarded: dict = field(default_factory=dict)
    verified: np.ndarray = None   # (K,) bool: passed every stage (all of them without `candidates`)
    pending: np.ndarray = None    # (K,) bool: to go through the deferred stages (`verify_dense`)


def gray(img):
    """The gray uint8 image the dense check compares (of a BGR or gray image)."""
    import cv2
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def match(f0: Features, f1: Features, cam0, cam1, R, t, *, gray0=None, gray1=None, method="l1",
          max_error=math.radians(2.0), min_parallax=math.radians(1.5), epipolar_px=2.0, ratio=None,
          matcher="verified", max_px=1.0, candidates=False, rays=None, dense=None,
          defer_dense=False) -> PairMatches:
    """Match two images' features with their known cameras and pose (x1 = R
    x0 + t) and triangulate; see the module docstring for the stages.
    gray0, gray1: the images' gray uint8 pixels (`gray`), for the verified
    matcher's dense check; or dense: their `dense_image`s, made once per
    image by a caller that matches many pairs (as rays: each image's
    keypoints' `cam_rays`).
    candidates: also return, unverified, the distinct mutual matches that
    pass Lowe's ratio (CANDIDATE_RATIO) and meet the discard rules within
    `epipolar_px` in both images (a track across three or more views judges
    them by its geometry); `verified` then says which passed every stage.
    defer_dense: stop before the dense check and the depth support: nothing
    is verified then, and `pending` says which matches are to go through
    them (`verify_dense`), for a caller that needs them only for some.
    ratio: Lowe's ratio against the second-best candidate; default none
    (1.0) with "verified", whose later stages judge ambiguity by geometry
    and appearance (on the nine Middlebury scenes a ratio of 0.9 there cost
    336 correct points to save 7 wrong ones), 0.7 with "fast"."""
    from .twoview import Status, triangulate
    if matcher not in MATCHERS:
        raise ValueError(f"unknown matcher {matcher!r}; choose from {', '.join(MATCHERS)}")
    ratio = (1.0 if matcher == "verified" else 0.7) if ratio is None else ratio
    R, t = np.asarray(R, float), np.asarray(t, float)
    tol = epipolar_px * 0.5 * (pixel_angle(cam0) + pixel_angle(cam1))
    r0, r1 = (cam_rays(cam0, f0.xy), cam_rays(cam1, f1.xy)) if rays is None else rays
    i0, i1, n_cand, lowe = epipolar_match(r0, r1, f0.desc, f1.desc, R, t, tol, 1.0 if candidates else ratio,
                                          f0.binary, with_ratio=True)
    strict = lowe < ratio
    stages = {"keypoints": [len(f0), len(f1)], "candidates": int((n_cand > 0).sum()),
              "mutual": int(strict.sum())}
    res = triangulate(r0[i0], r1[i1], R, t, method, max_error=max_error, min_parallax=min_parallax)
    from .report import discarded
    disc = discarded(res.status)
    keep = res.valid & strict
    X0 = (res.points - t) @ R
    loose, pending = np.zeros(len(i0), bool), np.zeros(len(i0), bool)
    if (matcher == "verified" or candidates) and len(i0):
        e0 = np.linalg.norm(project(cam0, X0) - f0.xy[i0], axis=1)
        e1 = np.linalg.norm(project(cam1, res.points) - f1.xy[i1], axis=1)
        if candidates:   # low parallax is no fault of a match that links a track's views
            usable = res.valid | (res.status == Status.LOW_PARALLAX)
            loose = usable & (lowe < min(ratio, CANDIDATE_RATIO)) & (np.fmax(e0, e1) < max(max_px, epipolar_px))
            k = np.flatnonzero(loose)
            loose[k] = False
            loose[k[_first_of_each(f0.xy[i0[k]], f1.xy[i1[k]])]] = True
        if matcher == "verified":
            keep &= (np.fmax(e0, e1) < max_px)
    stages["triangulated"] = int(keep.sum())
    if matcher == "verified" and keep.any():
        k = np.flatnonzero(keep)
        J, e1, e0 = local_geometry(cam0, cam1, R, t, f0.xy[i0[k]], X0[k])
        if np.isfinite(f0.angle[i0[k]]).all() and np.isfinite(f1.angle[i1[k]]).all():
            dth, dls = orientation_scale_residuals(f0, f1, i0[k], i1[k], J)
            good = (np.abs(dth) < math.radians(20)) & (np.abs(dls) < 0.35)
        else:
            good = np.ones(len(k), bool)
        keep[k[~good]] = False
        stages["orientation_scale"] = int(keep.sum())
        # SIFT gives a keypoint one entry per dominant orientation: a pixel
        # pair that matched with more than one (and agreed in orientation)
        # is one point, counted once.
        g = np.flatnonzero(good)
        g = g[_first_of_each(f0.xy[i0[k[g]]], f1.xy[i1[k[g]]])]
        keep[k] = False
        keep[k[g]] = True
        stages["distinct"] = int(keep.sum())
        if defer_dense:   # the caller runs `verify_dense` on those it still needs
            pending = keep.copy()
            keep[:] = False
        else:
            if dense is None:
                if gray0 is None or gray1 is None:
                    raise ValueError('matcher="verified" needs the gray images (gray0, gray1)')
                up = dense_factor(f0, f1, cam0, cam1)
                dense = dense_image(gray0, up), dense_image(gray1, up)
            passed = np.zeros(len(keep), bool)
            passed[k[g]] = _dense_passed(dense, cam0, cam1, f0.xy[i0[k[g]]], f1.xy[i1[k[g]]], J[g], e0[g], e1[g])
            keep &= passed
            stages["dense"] = int(keep.sum())
            k3 = np.flatnonzero(keep)
            sup = depth_support(f0.xy[i0[k3]], np.linalg.norm(X0[k3], axis=1))
            keep[k3[~sup]] = False
            stages["depth_support"] = int(keep.sum())
    elif keep.any():
        k = np.flatnonzero(keep)
        keep[k] = False
        keep[k[_first_of_each(f0.xy[i0[k]], f1.xy[i1[k]])]] = True
        stages["distinct"] = int(keep.sum())
    first = keep | pending   # one match per pixel pair, a verified (or pending) one where there is
    idx = np.flatnonzero(first)
    if candidates:
        union = np.flatnonzero(first | loose)
        union = union[np.argsort(~first[union], kind="stable")]
        idx = np.sort(union[_first_of_each(f0.xy[i0[union]], f1.xy[i1[union]])])
        stages["unverified"] = int((~first[idx]).sum())
    from .twoview import Triangulation
    kept = Triangulation(res.points[idx], res.status[idx], res.errors[idx], res.parallax[idx])
    return PairMatches(i0[idx], i1[idx], X0[idx], kept, stages, n_cand, tol, disc, keep[idx], pending[idx])


def _dense_passed(dense, cam0, cam1, xy0, xy1, J, e0, e1):
    """`dense_check` of the `dense_image`s `dense` of two cameras' images."""
    s0 = np.array([dense[0].shape[1] / cam0.width, dense[0].shape[0] / cam0.height])
    s1 = np.array([dense[1].shape[1] / cam1.width, dense[1].shape[0] / cam1.height])
    return dense_check(dense[0], dense[1], xy0, xy1, J, e0, e1, s0, s1)


def verify_dense(pm: PairMatches, f0, f1, cam0, cam1, R, t, dense, which, support):
    """The last two stages of the verified matcher (`match`), deferred
    (defer_dense): of the matches `which` (indices into pm), those that
    pass the dense check and have depth support among the matches
    `support` (bool (K,): the others known good) and those of `which` that
    passed. Returns bool (len(which),)."""
    which = np.asarray(which, np.int64)
    out = np.zeros(len(which), bool)
    if not len(which):
        return out
    xy0, xy1 = f0.xy[pm.i0[which]], f1.xy[pm.i1[which]]
    J, e1, e0 = local_geometry(cam0, cam1, np.asarray(R, float), np.asarray(t, float), xy0, pm.points[which])
    out = _dense_passed(dense, cam0, cam1, xy0, xy1, J, e0, e1)
    good = np.asarray(support, bool).copy()
    good[which[out]] = True
    g = np.flatnonzero(good)
    asked = np.searchsorted(g, which[out])   # the passed ones' places among the good
    out[out] = depth_support(f0.xy[pm.i0[g]], np.linalg.norm(pm.points[g], axis=1), query=asked)
    return out
