"""The match step (`angtri.matches`): third-view confirmation against brute force, and the step over
files (features.h5 -> matches.h5) against the composed command."""
import numpy as np


def test_third_view_confirmation_is_a_triangle_of_matches():
    """Against brute force over random match graphs: a match is confirmed
    exactly when some keypoint of a third image is matched to both ends."""
    from angtri.matches import third_view_confirmed
    rng = np.random.default_rng(3)
    n_kp = [30, 25, 40, 20]
    off = np.concatenate([[0], np.cumsum(n_kp)])
    image_of = np.repeat(np.arange(4), n_kp)
    matches = []
    for i in range(4):
        for j in range(i + 1, 4):
            k = rng.integers(10, 30)
            matches.append((i, rng.integers(0, n_kp[i], k).astype(np.int32), j,
                            rng.integers(0, n_kp[j], k).astype(np.int32)))
    a = np.concatenate([off[m[0]] + m[1] for m in matches])
    b = np.concatenate([off[m[2]] + m[3] for m in matches])
    got = third_view_confirmed(n_kp, matches)
    nbr = {}
    for u, v in zip(a, b):
        nbr.setdefault(u, set()).add(v)
        nbr.setdefault(v, set()).add(u)
    want = np.array([any(image_of[w] not in (image_of[u], image_of[v]) for w in nbr[u] & nbr[v])
                     for u, v in zip(a, b)])
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < len(want)
