"""COLMAP models <-> Scene, with pycolmap's reading and writing as the reference."""
import shutil
import struct
import subprocess

import numpy as np
import pycolmap
import pytest

from angtri.io import colmap
from angtri.scene import INVALID_POINT3D
from tests.helpers import FIXTURES, PY, binary_model, edit_data_line, text_model


def as_pycolmap_reads(rec):
    """points3D {id: (xyz, rgb, error, track)}, images {id: (name, camera, pose (3, 4), xy, point3D ids)}."""
    pts = {int(i): (np.asarray(p.xyz), np.asarray(p.color), p.error,
                    [(e.image_id, e.point2D_idx) for e in p.track.elements]) for i, p in rec.points3D.items()}
    ims = {int(i): (im.name, im.camera_id, im.cam_from_world().matrix(),
                    np.array([p.xy for p in im.points2D]).reshape(-1, 2),
                    [p.point3D_id if p.has_point3D() else 2**64 - 1 for p in im.points2D])
           for i, im in rec.images.items()}
    return pts, ims


def as_angtri_reads(scene):
    pts = {}
    for k, pid in enumerate(scene.point_ids):
        s, e = scene.track_ptr[k], scene.track_ptr[k + 1]
        pts[int(pid)] = (scene.xyz[k], scene.rgb[k], scene.error[k],
                         [(int(scene.image_ids[i]), int(j)) for i, j in zip(scene.track_image[s:e], scene.track_kp[s:e])])
    back = scene.point3D_of_keypoints()
    ims = {}
    for k, iid in enumerate(scene.image_ids):
        R, t = scene.pose(k)
        a, b = scene.kp_ptr[k], scene.kp_ptr[k + 1]
        ims[int(iid)] = (scene.names[k], int(scene.camera_ids[k]), np.column_stack([R, t]), scene.kp_xy[a:b],
                         [int(v) for v in back[a:b]])
    return pts, ims


def assert_same(a, b, pose_atol=0.0):
    assert a[0].keys() == b[0].keys() and a[1].keys() == b[1].keys()
    for i in a[0]:
        assert np.array_equal(a[0][i][0], b[0][i][0]) and np.array_equal(a[0][i][1], b[0][i][1])
        assert a[0][i][2] == b[0][i][2] and a[0][i][3] == b[0][i][3]
    for i in a[1]:
        assert a[1][i][:2] == b[1][i][:2]
        np.testing.assert_allclose(a[1][i][2], b[1][i][2], rtol=0, atol=pose_atol)
        assert np.array_equal(a[1][i][3], b[1][i][3]) and a[1][i][4] == b[1][i][4]


@pytest.mark.parametrize("kind", ["pinhole", "fisheye", "equirect"])
@pytest.mark.parametrize("fmt", ["txt", "bin"])
def test_reads_as_pycolmap_reads(tmp_path, kind, fmt):
    src = FIXTURES / f"{kind}_model"
    model = src if fmt == "txt" else binary_model(tmp_path, source=src)
    assert colmap.model_format(model) == fmt
    scene = colmap.read_model(model)
    assert_same(as_angtri_reads(scene), as_pycolmap_reads(pycolmap.Reconstruction(str(model))), 1e-15)
    assert (np.diff(scene.point_ids.astype(np.float64)) > 0).all()   # points in id order
    assert {c.model_name for c in scene.cameras.values()} == {cam.model_name for cam in
                                                              pycolmap.Reconstruction(str(model)).cameras.values()}


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["lund_door_colmap/colmap_ground_truth", "phone_beer_video_colmap/sparse/0"])
def test_real_models_read_as_pycolmap_reads(realdata, name):
    """Lund door's text quaternions are printed to 7 digits (|q| 1 +- 5e-7):
    angtri normalises them, as COLMAP's reader did, so its rotations are
    pycolmap's (which takes them as they are) to 4e-7."""
    model = realdata / name
    scene = colmap.read_model(model)
    rec = pycolmap.Reconstruction(str(model))
    assert_same(as_angtri_reads(scene), as_pycolmap_reads(rec), 4e-7)
    R = scene.rotations
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-15)


def test_written_model_reads_back_as_written(tmp_path):
    """write_model -> pycolmap reads the same model; angtri reads it back
    bit for bit; cameras and (unit) poses are the bytes read."""
    for kind in ("pinhole", "fisheye", "equirect"):
        scene = colmap.read_model(FIXTURES / f"{kind}_model")
        out = tmp_path / kind
        out.mkdir()
        colmap.write_model(scene, out)
        rec = pycolmap.Reconstruction(str(out))
        assert_same(as_angtri_reads(scene), as_pycolmap_reads(rec), 1e-15)
        back = colmap.read_model(out)
        for f in ("image_ids", "camera_ids", "quats", "trans", "kp_ptr", "kp_xy", "point_ids", "xyz", "rgb",
                  "error", "track_ptr", "track_image", "track_kp"):
            assert np.array_equal(getattr(back, f), getattr(scene, f)), f
        ref = binary_model(tmp_path / "ref", kind, FIXTURES / f"{kind}_model")
        assert (out / "cameras.bin").read_bytes() == (ref / "cameras.bin").read_bytes()


def test_legacy_text_model_gets_colmaps_own_rigs_and_frames(tmp_path):
    """A text model without rigs.txt and frames.txt (COLMAP before 3.12,
    Lund door): angtri writes rigs.bin and frames.bin byte for byte as
    pycolmap's writer makes them, here with three cameras (one unused) and
    images out of id order."""
    model = tmp_path / "m"
    shutil.copytree(FIXTURES / "pinhole_model", model, ignore=shutil.ignore_patterns("rigs.txt", "frames.txt"))
    cams = (model / "cameras.txt").read_text().splitlines()
    line = [ln for ln in cams if ln and not ln.startswith("#")][0].split()
    cams += [" ".join(["7"] + line[1:]), " ".join(["3"] + line[1:])]
    (model / "cameras.txt").write_text("\n".join(cams) + "\n")
    lines = (model / "images.txt").read_text().splitlines()
    head = [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")][::2]
    for n, i in enumerate(head):
        tok = lines[i].split(" ")
        tok[8] = "7" if n % 2 else tok[8]
        lines[i] = " ".join(tok)
    blocks = [lines[i:i + 2] for i in head]
    (model / "images.txt").write_text("\n".join(lines[:head[0]] + sum(blocks[::-1], [])) + "\n")
    scene = colmap.read_model(model)
    assert scene.rigs is None
    (tmp_path / "ours").mkdir()
    colmap.write_model(scene, tmp_path / "ours")
    rec = pycolmap.Reconstruction(str(model))
    assert {rec.images[i].camera_id for i in rec.images} == {1, 7}
    rec.write_binary(str(tmp_path))
    for f in ("rigs.bin", "frames.bin"):
        assert (tmp_path / "ours" / f).read_bytes() == (tmp_path / f).read_bytes(), f


def _rig_model(folder, fmt):
    """Two cameras on a rig (the second with its own sensor pose), three frames."""
    from angtri.synthetic import random_rotation
    rng = np.random.default_rng(0)
    rec = pycolmap.Reconstruction()
    for cid in (1, 2):
        rec.add_camera(pycolmap.Camera.create_from_model_name(cid, "PINHOLE", 500.0, 640, 480))
    sensor = lambda cid: pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=cid)  # noqa: E731
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(sensor(1))
    rig.add_sensor(sensor(2), pycolmap.Rigid3d(pycolmap.Rotation3d(random_rotation(rng)), np.array([0.3, 0.0, 0.1])))
    rec.add_rig(rig)
    for fid in range(1, 4):
        fr = pycolmap.Frame(frame_id=fid, rig_id=1)
        fr.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(random_rotation(rng)), rng.normal(size=3))
        for cid in (1, 2):
            fr.add_data_id(pycolmap.data_t(sensor_id=sensor(cid), id=2 * fid + cid - 2))
        rec.add_frame(fr)
        for cid in (1, 2):
            im = pycolmap.Image(name=f"im{fid}_{cid}.png", keypoints=np.array([[10.0, 20.0]]), camera_id=cid,
                                image_id=2 * fid + cid - 2)
            im.frame_id = fid
            rec.add_image(im)
        rec.register_frame(fid)
    folder.mkdir(parents=True)
    getattr(rec, "write_binary" if fmt == "bin" else "write_text")(str(folder))
    return rec


@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_rigs_and_frames_read_and_written_as_pycolmaps(tmp_path, fmt):
    """A non-trivial rig: poses equal pycolmap's composed sensor_from_rig *
    rig_from_world; rigs.bin and frames.bin written as pycolmap writes them
    (also from rigs.txt and frames.txt, parsed here)."""
    rec = _rig_model(tmp_path / "m", fmt)
    scene = colmap.read_model(tmp_path / "m", points=False)
    assert scene.rigs is not None and len(scene.frames) == 3
    for k, iid in enumerate(scene.image_ids):
        R, t = scene.pose(k)
        np.testing.assert_allclose(np.column_stack([R, t]), rec.images[int(iid)].cam_from_world().matrix(),
                                   rtol=0, atol=1e-15)
    assert not np.allclose(scene.rotations[0], scene.rotations[1])   # the rig is not trivial
    (tmp_path / "ours").mkdir()
    colmap.write_model(scene, tmp_path / "ours")
    rec.write_binary(str(tmp_path))
    for f in ("rigs.bin", "frames.bin"):
        assert (tmp_path / "ours" / f).read_bytes() == (tmp_path / f).read_bytes(), f


def test_camera_model_table_is_pycolmaps():
    assert colmap.CAMERA_MODELS == colmap.pycolmap_camera_models()
    assert colmap.MODEL_ID == {v[0]: k for k, v in colmap.CAMERA_MODELS.items()}


def test_a_camera_model_the_table_lacks_comes_from_pycolmap(tmp_path, monkeypatch):
    monkeypatch.setattr(colmap, "CAMERA_MODELS", {k: v for k, v in colmap.CAMERA_MODELS.items()
                                                  if v[0] != "SIMPLE_RADIAL"})
    monkeypatch.setattr(colmap, "MODEL_ID", {v[0]: k for k, v in colmap.CAMERA_MODELS.items()})
    rec = pycolmap.Reconstruction(str(FIXTURES / "pinhole_model"))
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 500.0, 640, 480)
    rec.cameras[1].model, rec.cameras[1].params = cam.model, [500.0, 320.0, 240.0, 0.01]
    for fmt in ("bin", "txt"):
        (tmp_path / fmt).mkdir()
        getattr(rec, "write_binary" if fmt == "bin" else "write_text")(str(tmp_path / fmt))
        assert colmap.read_model(tmp_path / fmt).cameras[1].model_name == "SIMPLE_RADIAL"


# --- text models in one pass ------------------------------------------------------------------

def test_text_models_read_exactly_as_pycolmap_reads_them(tmp_path):
    """The one-pass text reader (integers exact, floats by Python's float)
    gives pycolmap's values bit for bit, on models with comments between
    the lines, CRLF line ends, tabs, and point ids of 2^53 + 1 (read in the
    one pass, not a float64) and 2^62 + 5 (19 digits: the line-by-line parse)."""
    d = text_model(tmp_path, "plain")
    assert colmap._points3D_text((d / "points3D.txt").read_bytes()) is not None   # the fast path
    truth = as_pycolmap_reads(pycolmap.Reconstruction(str(d)))
    assert_same(as_angtri_reads(colmap.read_model(d)), truth, 1e-15)
    for name, edit in (("crlf", lambda t: t.replace("\n", "\r\n")),
                       ("comments", lambda t: t.replace("\n", "\n# a comment 1 2 3\n\n   # indented\n")),
                       ("tabs", lambda t: t.replace(" ", "\t"))):
        m = text_model(tmp_path, name)
        p = m / "points3D.txt"
        p.write_bytes(edit(p.read_text()).encode())
        assert_same(as_angtri_reads(colmap.read_model(m)), truth, 1e-15)
    m = text_model(tmp_path, "big_ids")
    big = {"1": str(2**53 + 1), "2": str(2**62 + 5)}
    edit_data_line(m / "points3D.txt", 0, lambda ln: " ".join([big["1"]] + ln.split()[1:]))
    edit_data_line(m / "points3D.txt", 1, lambda ln: " ".join([big["2"]] + ln.split()[1:]))
    lines = (m / "images.txt").read_text().splitlines()
    for i in [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")][1::2]:
        t = lines[i].split()
        t[2::3] = [big.get(v, v) for v in t[2::3]]
        lines[i] = " ".join(t)
    (m / "images.txt").write_text("\n".join(lines) + "\n")
    got = as_angtri_reads(colmap.read_model(m))
    assert {2**53 + 1, 2**62 + 5} <= set(got[0])
    assert_same(got, as_pycolmap_reads(pycolmap.Reconstruction(str(m))), 1e-15)


@pytest.mark.parametrize("edit, message", [
    (lambda ln: " ".join(ln.split()[:1] + ["1.2.3"] + ln.split()[2:]), "not a number"),
    (lambda ln: ln + " +1 0", None),   # int() reads "+1": the line-by-line parse takes it
    (lambda ln: ln + " 1 -1", "out of range"),
    (lambda ln: ln + " 1", "a point needs"),
])
def test_odd_points3D_lines_go_to_the_line_by_line_parse(tmp_path, edit, message):
    d = text_model(tmp_path)
    edit_data_line(d / "points3D.txt", 3, edit)
    assert colmap._points3D_text((d / "points3D.txt").read_bytes()) is None
    if message is None:   # read; then the added element's point2D names another point
        with pytest.raises(colmap.ModelError, match="track in points3D.txt holds it"):
            colmap.read_model(d)
    else:
        with pytest.raises(colmap.ModelError, match=f"line .*{message}"):
            colmap.read_model(d)


def test_extreme_ids(tmp_path):
    """Image id 2^31 + 5 and point ids 2^63 + 1 and 2^64 - 3, written by
    angtri's writer: pycolmap reads them, and so does angtri, exactly."""
    scene = colmap.read_model(FIXTURES / "pinhole_model")
    ids = scene.image_ids.copy()
    ids[-1] = 2**31 + 5
    pids = scene.point_ids.copy()
    pids[-2:] = [2**63 + 1, 2**64 - 3]
    from dataclasses import replace
    big = replace(scene, image_ids=ids, point_ids=pids, rigs=None, frames=None)
    (tmp_path / "m").mkdir()
    colmap.write_model(big, tmp_path / "m")
    rec = pycolmap.Reconstruction(str(tmp_path / "m"))
    assert 2**31 + 5 in rec.images and {2**63 + 1, 2**64 - 3} <= set(rec.point3D_ids())
    back = colmap.read_model(tmp_path / "m")
    assert back.image_ids[-1] == 2**31 + 5 and set(back.point_ids[-2:].tolist()) == {2**63 + 1, 2**64 - 3}


# --- damaged and odd models ------------------------------------------------------------------

def _camera_field(k, value):
    def fn(ln):
        t = ln.split()
        t[k] = value
        return " ".join(t)
    return fn


def _image_points_line(model, image_index):
    lines = (model / "images.txt").read_text().splitlines()
    return [i for i, ln in enumerate(lines) if ln and not ln.startswith("#")][2 * image_index + 1], lines


def damaged_models(tmp_path):
    """{case: (model folder, words the refusal must hold)}: each must be
    refused with one ModelError line."""
    cases = {}
    for cut in (1, 7, 40, 100):
        for f in ("cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin"):
            d = binary_model(tmp_path, f"cut{cut}-{f}")
            data = (d / f).read_bytes()
            if cut < len(data):
                (d / f).write_bytes(data[:-cut])
                cases[f"{f} short by {cut}"] = (d, f)
    d = binary_model(tmp_path, "huge")
    data = bytearray((d / "points3D.bin").read_bytes())
    data[:8] = struct.pack("<Q", 2**62)
    (d / "points3D.bin").write_bytes(bytes(data))
    cases["huge point count"] = (d, "points3D.bin")
    d = binary_model(tmp_path, "tracklen")
    data = bytearray((d / "points3D.bin").read_bytes())
    data[8 + 43:8 + 51] = struct.pack("<Q", 2**40)
    (d / "points3D.bin").write_bytes(bytes(data))
    cases["huge track length"] = (d, "points3D.bin")
    for label, k, value in (("f NaN", 4, "nan"), ("f inf", 4, "inf"), ("f zero", 4, "0"),
                            ("f negative", 4, "-500"), ("width zero", 2, "0"),
                            ("width negative", 2, "-640"), ("principal point NaN", 6, "nan")):
        d = text_model(tmp_path, label.replace(" ", "_"))
        edit_data_line(d / "cameras.txt", 0, _camera_field(k, value))
        cases[f"camera {label}"] = (d, "cameras.txt")
    for label, k, value in (("pose NaN", 5, "nan"), ("pose inf", 1, "inf")):
        d = text_model(tmp_path, label.replace(" ", "_"))
        edit_data_line(d / "images.txt", 0, _camera_field(k, value))
        cases[label] = (d, "images.txt")
    d = text_model(tmp_path, "zero_quaternion")
    edit_data_line(d / "images.txt", 0, lambda ln: " ".join(["1", "0", "0", "0", "0"] + ln.split()[5:]))
    cases["zero quaternion"] = (d, "quaternion is zero")
    d = text_model(tmp_path, "bad_track")
    edit_data_line(d / "points3D.txt", 0, lambda ln: ln + " 1 99999")
    cases["track names a missing point2D"] = (d, "point2D 99999")
    d = text_model(tmp_path, "unknown_image")
    edit_data_line(d / "points3D.txt", 0, lambda ln: ln + " 77 0")
    cases["track names a missing image"] = (d, "image 77")
    # back-references: a point2D naming another point than the track that holds it
    d = text_model(tmp_path, "backref")
    i, lines = _image_points_line(d, 0)
    tok = lines[i].split()
    j = next(k for k in range(2, len(tok), 3) if tok[k] != "-1")
    held, tok[j] = tok[j], "14876703"
    lines[i] = " ".join(tok)
    (d / "images.txt").write_text("\n".join(lines) + "\n")
    cases["back-reference to another point"] = (d, f"point2D {j // 3} names point3D 14876703, but point3D {held}")
    d = text_model(tmp_path, "backref_none")
    i, lines = _image_points_line(d, 1)
    tok = lines[i].split()
    j = next(k for k in range(2, len(tok), 3) if tok[k] != "-1")
    tok[j] = "-1"
    lines[i] = " ".join(tok)
    (d / "images.txt").write_text("\n".join(lines) + "\n")
    cases["back-reference missing"] = (d, "names point3D none")
    d = text_model(tmp_path, "backref_extra")
    i, lines = _image_points_line(d, 2)
    lines[i] += " 10.5 20.5 1"   # a new point2D naming point 1
    (d / "images.txt").write_text("\n".join(lines) + "\n")
    cases["back-reference a track lacks"] = (d, "whose track in points3D.txt does not hold it")
    d = text_model(tmp_path, "twice")
    edit_data_line(d / "points3D.txt", 0, lambda ln: ln + " " + " ".join(ln.split()[8:10]))
    cases["a track holds a point2D twice"] = (d, "twice")
    # rigs and frames (COLMAP 3.12)
    for gone in ("rigs.bin", "frames.bin"):
        d = binary_model(tmp_path, f"no-{gone}")
        (d / gone).unlink()
        cases[f"{gone} missing"] = (d, f"without {gone}")
    d = text_model(tmp_path, "no-frames-txt")
    (d / "frames.txt").unlink()
    cases["frames.txt missing beside rigs.txt"] = (d, "rigs.txt without frames.txt")
    d = text_model(tmp_path, "empty-rigs-txt")
    (d / "rigs.txt").write_text("# no rigs\n")
    cases["empty rigs.txt"] = (d, "names rig 1, which is not in rigs.txt")
    d = text_model(tmp_path, "empty-frames-txt")
    (d / "frames.txt").write_text("")
    cases["empty frames.txt"] = (d, "is in no frame")
    d = text_model(tmp_path, "frame-unknown-image")
    edit_data_line(d / "frames.txt", 0, lambda ln: " ".join(ln.split()[:-1] + ["99"]))
    cases["frame names an unknown image"] = (d, "names image 99")
    d = text_model(tmp_path, "frame-pose-differs")
    edit_data_line(d / "frames.txt", 0, lambda ln: " ".join(ln.split()[:6] + ["5.0"] + ln.split()[7:]))
    cases["frame's pose differs from the image's"] = (d, "differs from its frame")
    return cases


def test_damaged_models_are_refused_with_one_line_naming_the_problem(tmp_path):
    cases = damaged_models(tmp_path)
    assert len(cases) >= 40
    for name, (model, words) in cases.items():
        with pytest.raises(colmap.ModelError) as e:
            colmap.read_model(model)
        msg = str(e.value)
        assert "\n" not in msg and words in msg, (name, msg)


def test_quaternions_not_of_unit_length_are_normalised(tmp_path):
    """A quaternion scaled x2 (COLMAP normalises it as it reads it): the
    same poses as the original, written back of unit length, so that
    pycolmap reads them as angtri does."""
    d = text_model(tmp_path)
    for f in ("rigs.txt", "frames.txt"):   # a pre-3.12 model: the pose is the image's own
        (d / f).unlink()
    edit_data_line(d / "images.txt", 0, lambda ln: " ".join(
        ln.split()[:1] + [repr(2 * float(v)) for v in ln.split()[1:5]] + ln.split()[5:]))
    scaled, plain = colmap.read_model(d), colmap.read_model(FIXTURES / "pinhole_model")
    np.testing.assert_allclose(scaled.rotations, plain.rotations, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(scaled.quats, axis=1), 1.0, rtol=0, atol=1e-15)
    (tmp_path / "out").mkdir()
    colmap.write_model(scaled, tmp_path / "out")
    rec = pycolmap.Reconstruction(str(tmp_path / "out"))
    for k, iid in enumerate(scaled.image_ids):
        np.testing.assert_allclose(rec.images[int(iid)].cam_from_world().rotation.matrix(), scaled.rotations[k],
                                   rtol=0, atol=1e-15)


def test_a_point2D_naming_no_existing_point_is_read_as_naming_none(tmp_path):
    """As pycolmap reads it (a model whose points3D lost points): the point
    and its observations are gone, the dangling references too."""
    d = text_model(tmp_path)
    lines = (d / "points3D.txt").read_text().splitlines()
    first = next(i for i, ln in enumerate(lines) if ln and not ln.startswith("#"))
    gone = int(lines[first].split()[0])
    (d / "points3D.txt").write_text("\n".join(lines[:first] + lines[first + 1:]) + "\n")
    scene = colmap.read_model(d)
    assert gone not in scene.point_ids and scene.num_points == pycolmap.Reconstruction(str(d)).num_points3D()
    assert gone not in scene.point3D_of_keypoints()


def test_a_model_before_rigs_and_frames_stays_valid(tmp_path):
    d = binary_model(tmp_path)
    for f in ("rigs.bin", "frames.bin"):
        (d / f).unlink()
    scene = colmap.read_model(d)
    assert scene.rigs is None and scene.num_points > 0


def test_bit_flips_give_a_refusal_or_a_model_pycolmap_reads(tmp_path):
    """Random bit flips in every binary file: ModelError, or (a flip that
    leaves a valid model) a scene whose rewrite pycolmap reads (in a process
    of its own: pycolmap aborts on some damaged files)."""
    rng = np.random.default_rng(7)
    src = binary_model(tmp_path, "src")
    accepted = []
    for n in range(40):
        d = tmp_path / f"flip{n}"
        shutil.copytree(src, d)
        f = d / ["cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin"][n % 5]
        data = bytearray(f.read_bytes())
        data[int(rng.integers(0, len(data)))] ^= 1 << int(rng.integers(0, 8))
        f.write_bytes(bytes(data))
        try:
            scene = colmap.read_model(d)
        except colmap.ModelError as e:
            assert "\n" not in str(e)
            continue
        out = tmp_path / f"out{n}"
        out.mkdir()
        colmap.write_model(scene, out)
        accepted.append(out)
    code = "import zlib, sys, pycolmap\nfor d in sys.argv[1:]:\n    pycolmap.Reconstruction(d)\nprint('ok')"
    p = subprocess.run([PY, "-c", code, *map(str, accepted)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "ok" in p.stdout, p.stderr[-500:]


def test_scene_of_a_reconstruction_and_back():
    rec = pycolmap.Reconstruction(str(FIXTURES / "fisheye_model"))
    scene = colmap.from_reconstruction(rec)
    assert_same(as_angtri_reads(scene), as_pycolmap_reads(rec), 1e-15)
    assert_same(as_pycolmap_reads(colmap.to_reconstruction(scene)), as_pycolmap_reads(rec), 1e-15)
    assert scene.point3D_of_keypoints().dtype == np.uint64 and INVALID_POINT3D in scene.point3D_of_keypoints()
