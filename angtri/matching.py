"""OpenCV features and pose-aware matching of an image pair, on rays.

Matching works on unit rays, so every COLMAP camera model (fisheye beyond
90 degrees and 360-degree panoramas included) is treated alike:

- candidates of a keypoint are the keypoints of the other image whose rays
  can be made coplanar with the baseline by moving one ray by at most `tol`
  (the paper's L1 correction, Lemma 2: |[t, m0, m1]| <= sin(tol) max(|t x m0|,
  |t x m1|) for unit t, m0 = R f0, m1 = f1) and that meet in front of both
  cameras (or are parallel within a few tol, i.e. far away);
- the best candidate by descriptor distance must pass Lowe's ratio test
  against the second best candidate (not against the whole image), in both
  directions, and the two directions must agree (mutual best).
"""
import math

import numpy as np
from numba import njit, prange

from .cameras import cam_rays

FEATURES = ("sift", "orb", "akaze", "brisk")


def detect(img, kind="sift", max_features=8192):
    """Keypoints (N, 2) pixels (COLMAP convention: pixel centres at +0.5) and
    float32 descriptors (binary ones unpacked to 0/1, so that squared L2 is
    the Hamming distance). Returns (xy, desc, binary)."""
    import cv2
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if kind == "sift":
        # contrastThreshold 0.02: the DoG peak threshold of COLMAP (0.02 / 3 per layer)
        det = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=0.02)
    elif kind == "orb":
        det = cv2.ORB_create(nfeatures=max_features)
    elif kind in ("akaze", "brisk"):  # in xfeatures2d since OpenCV 5
        name = {"akaze": "AKAZE_create", "brisk": "BRISK_create"}[kind]
        det = getattr(cv2, name, None) or getattr(cv2.xfeatures2d, name)
        det = det()
    else:
        raise ValueError(f"unknown features {kind!r}; choose from {', '.join(FEATURES)}")
    kps, desc = det.detectAndCompute(gray, None)
    if desc is None or not kps:
        return np.empty((0, 2)), np.empty((0, 128), np.float32), kind != "sift"
    if len(kps) > max_features:  # detectors without a feature budget
        keep = np.argsort([-k.response for k in kps], kind="stable")[:max_features]
        kps, desc = [kps[i] for i in keep], desc[keep]
    xy = np.array([k.pt for k in kps], dtype=np.float64) + 0.5
    binary = desc.dtype == np.uint8 and kind != "sift"
    if binary:
        desc = np.unpackbits(desc, axis=1).astype(np.float32)
    else:  # RootSIFT (Arandjelovic & Zisserman 2012), as COLMAP normalises SIFT
        desc = np.sqrt(desc.astype(np.float32) / np.maximum(desc.sum(1, keepdims=True, dtype=np.float32), 1e-12))
    return xy, np.ascontiguousarray(desc), binary


@njit(parallel=True, cache=True)
def _best_two(mq, cq, sq, mk, sk, t, dq, dk, sin_tol, sin_far, q_is_0,
              out_best, out_d1, out_d2, out_n):
    """For each query ray, its two nearest candidates by descriptor
    (squared L2), and how many candidates it had.

    mq, mk: unit rays (camera 1 frame) of queries and targets, t the unit
    baseline (x1 = R x0 + t); cq = t x mq, sq = |cq|, sk = |t x mk|. A target
    is a candidate when the L1 correction angle is within tol and the rays
    meet in front of both cameras or are within sin_far of parallel.
    """
    for q in prange(mq.shape[0]):
        best, d1, d2, n = -1, np.inf, np.inf, 0
        for k in range(mk.shape[0]):
            triple = cq[q, 0] * mk[k, 0] + cq[q, 1] * mk[k, 1] + cq[q, 2] * mk[k, 2]
            if abs(triple) > sin_tol * max(sq[q], sk[k]):
                continue
            # z = m1 x m0: the closest points of the two rays have depths of
            # the signs of z . (t x m1) (ray 0) and z . (t x m0) (ray 1).
            if q_is_0:
                z0 = mk[k, 1] * mq[q, 2] - mk[k, 2] * mq[q, 1]
                z1 = mk[k, 2] * mq[q, 0] - mk[k, 0] * mq[q, 2]
                z2 = mk[k, 0] * mq[q, 1] - mk[k, 1] * mq[q, 0]
            else:
                z0 = mq[q, 1] * mk[k, 2] - mq[q, 2] * mk[k, 1]
                z1 = mq[q, 2] * mk[k, 0] - mq[q, 0] * mk[k, 2]
                z2 = mq[q, 0] * mk[k, 1] - mq[q, 1] * mk[k, 0]
            if z0 * z0 + z1 * z1 + z2 * z2 > sin_far * sin_far:
                ck0 = t[1] * mk[k, 2] - t[2] * mk[k, 1]
                ck1 = t[2] * mk[k, 0] - t[0] * mk[k, 2]
                ck2 = t[0] * mk[k, 1] - t[1] * mk[k, 0]
                u = z0 * cq[q, 0] + z1 * cq[q, 1] + z2 * cq[q, 2]
                v = z0 * ck0 + z1 * ck1 + z2 * ck2
                if not (u > 0 and v > 0):
                    continue
            n += 1
            d = 0.0
            for j in range(dq.shape[1]):
                e = dq[q, j] - dk[k, j]
                d += e * e
            if d < d1:
                best, d2, d1 = k, d1, d
            elif d < d2:
                d2 = d
        out_best[q], out_d1[q], out_d2[q], out_n[q] = best, d1, d2, n


def epipolar_match(f0, f1, d0, d1, R, t, tol, ratio=0.7, binary=False):
    """Mutual, ratio-tested best matches among epipolar candidates.

    f0 (N0, 3), f1 (N1, 3) rays of cameras 0 and 1; d0, d1 float32
    descriptors; x1 = R x0 + t; tol radians. Returns (i0, i1, n_candidates)
    with n_candidates per keypoint of image 0.
    """
    def unit(v):
        v = np.asarray(v, dtype=np.float64)
        return np.ascontiguousarray(v / np.linalg.norm(v, axis=-1, keepdims=True))
    t = unit(t)
    m0, m1 = unit(np.asarray(f0) @ np.asarray(R).T), unit(f1)
    c0, c1 = np.cross(t, m0), np.cross(t, m1)
    s0, s1 = np.linalg.norm(c0, axis=1), np.linalg.norm(c1, axis=1)
    sin_tol, sin_far = math.sin(tol), math.sin(min(4 * tol, math.pi / 2))
    out = []
    for mq, cq, sq, mk, sk, dq, dk, q0 in ((m0, c0, s0, m1, s1, d0, d1, True),
                                           (m1, c1, s1, m0, s0, d1, d0, False)):
        n = len(mq)
        best, e1, e2, cnt = np.empty(n, np.int64), np.empty(n), np.empty(n), np.empty(n, np.int64)
        _best_two(mq, np.ascontiguousarray(cq), sq, mk, sk, t, dq, dk, sin_tol, sin_far, q0,
                  best, e1, e2, cnt)
        # Lowe's ratio on distances: squared L2 for float descriptors,
        # Hamming (the squared L2 of the unpacked bits) for binary ones.
        passes = (e1 < ratio * e2) if binary else (e1 < ratio * ratio * e2)
        out.append((best, passes, cnt))
    (b0, p0, n0), (b1, p1, _) = out
    i0 = np.flatnonzero((b0 >= 0) & p0)
    i1 = b0[i0]
    mutual = (b1[i1] == i0) & p1[i1]
    return i0[mutual], i1[mutual], n0


def pixel_angle(cam):
    """Angle (radians) one pixel spans at the image centre."""
    c = np.array([[cam.width / 2, cam.height / 2], [cam.width / 2 + 1, cam.height / 2]])
    r = cam_rays(cam, c)
    return float(np.arctan2(np.linalg.norm(np.cross(r[0], r[1])), r[0] @ r[1]))
