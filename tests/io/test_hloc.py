"""hloc's features.h5 / matches.h5 as hloc's extract_features and
match_features write them: keypoints to COLMAP's pixels, pairs found in
either order and in the older `_` naming, reversed as hloc's get_matches
reverses them, one-line errors."""
import h5py
import numpy as np
import pytest

from angtri.io import hloc
from angtri.io.colmap import ModelError


def write_hloc_features(path, keypoints, descriptors=None, sizes=None):
    """hloc's layout: a group per image name ("/" as sub-groups), keypoints
    (N, 2) float32 in hloc's pixels, descriptors (D, N), scores, image_size."""
    with h5py.File(path, "w") as f:
        for name, kp in keypoints.items():
            g = f.create_group(name)
            g.create_dataset("keypoints", data=np.asarray(kp, np.float32))
            g.create_dataset("scores", data=np.ones(len(kp), np.float32))
            if descriptors is not None:
                g.create_dataset("descriptors", data=np.asarray(descriptors[name], np.float16))
            if sizes is not None:
                g.create_dataset("image_size", data=np.array(sizes[name]))


def write_hloc_matches(path, pairs, scores=True, reverse=(), old=()):
    """hloc's layout: per pair a group `name0/name1` ("/" in a name as "-"),
    matches0 int16 (-1: none) and matching_scores0 float16; pairs in
    `reverse` stored as (name1, name0), those in `old` as `name0_name1`."""
    with h5py.File(path, "w") as f:
        for (n0, n1), (i0, i1, s, na, nb) in pairs.items():
            if (n0, n1) in reverse:
                n0, n1, i0, i1, na, nb = n1, n0, i1, i0, nb, na
            sep = "_" if (n0, n1) in old or (n1, n0) in old else "/"
            key = sep.join((n0.replace("/", "-"), n1.replace("/", "-")))
            g = f.create_group(key)
            m = np.full(na, -1, np.int16)
            m[i0] = i1
            g.create_dataset("matches0", data=m)
            if scores:
                sc = np.zeros(na, np.float16)
                sc[i0] = s
                g.create_dataset("matching_scores0", data=sc)


def test_keypoints_descriptors_and_sizes(tmp_path):
    rng = np.random.default_rng(0)
    kp = {"a.jpg": rng.uniform(0, 100, (7, 2)), "sub/b.jpg": rng.uniform(0, 50, (4, 2))}
    desc = {n: rng.normal(size=(16, len(k))) for n, k in kp.items()}
    write_hloc_features(tmp_path / "f.h5", kp, desc, {"a.jpg": (640, 480), "sub/b.jpg": (320, 240)})
    with hloc.HlocFeatures(tmp_path / "f.h5") as f:
        for name in kp:
            np.testing.assert_allclose(f.keypoints(name), np.float32(kp[name]) + 0.5)   # hloc's +0.5 to COLMAP
            g = f.get(name)
            assert g.desc.shape == (len(kp[name]), 16) and g.desc.dtype == np.float32
            np.testing.assert_allclose(g.desc, np.float16(desc[name]).T)
        f.check_size("a.jpg", 640, 480)
        with pytest.raises(ModelError, match=r"a.jpg/image_size is 640x480, its camera is 600x480"):
            f.check_size("a.jpg", 600, 480)
        with pytest.raises(ModelError, match=r"no keypoints for image 'c.jpg'"):
            f.keypoints("c.jpg")
        assert f.has_descriptors(list(kp))


@pytest.mark.parametrize("layout", ["new", "reversed", "old", "old_reversed", "no_scores"])
def test_pairs_in_either_order_and_naming(tmp_path, layout):
    rng = np.random.default_rng(1)
    n0, n1 = 30, 40
    i0 = np.sort(rng.choice(n0, 12, replace=False))
    i1 = rng.choice(n1, 12, replace=False)
    s = rng.uniform(0, 1, 12)
    pair = ("sub/a.jpg", "b.jpg")
    write_hloc_matches(tmp_path / "m.h5", {pair: (i0, i1, s, n0, n1)}, scores=layout != "no_scores",
                       reverse=[pair] if "reversed" in layout else [],
                       old=[pair] if layout.startswith("old") else [])
    with hloc.HlocMatches(tmp_path / "m.h5") as m:
        for (a, b), (x0, x1, na, nb) in (((pair[0], pair[1]), (i0, i1, n0, n1)), ((pair[1], pair[0]), (i1, i0, n1, n0))):
            g0, g1, sc = m.get(a, b, na, nb)
            got = sorted(zip(g0.tolist(), g1.tolist()))
            assert got == sorted(zip(x0.tolist(), x1.tolist()))
            if layout == "no_scores":
                assert sc is None
            else:
                by = dict(zip(zip(i0.tolist(), i1.tolist()), np.float16(s)))
                key = list(zip(g0.tolist(), g1.tolist())) if a == pair[0] else list(zip(g1.tolist(), g0.tolist()))
                np.testing.assert_array_equal(sc, [by[k] for k in key])
        with pytest.raises(ModelError, match="no matches for the pair b.jpg c.jpg"):
            m.get("b.jpg", "c.jpg", 40, 5)
        with pytest.raises(ModelError, match="names keypoint .* of an image with 10"):
            m.get(pair[0], pair[1], n0, 10) if "reversed" not in layout else m.get(pair[1], pair[0], n1, 10)


def test_not_hdf5_is_one_line(tmp_path):
    (tmp_path / "x.h5").write_text("not hdf5")
    with pytest.raises(ModelError, match=r"not an HDF5 file \(hloc's features.h5\)"):
        hloc.HlocFeatures(tmp_path / "x.h5")
    with pytest.raises(ModelError, match="no such matches.h5 file"):
        hloc.HlocMatches(tmp_path / "none.h5")
    assert hloc.is_h5("feats-superpoint.h5") and not hloc.is_h5("sift")
