"""`angtri retriangulate` end to end: against COLMAP's estimator and ground truth, its outputs read by other tools."""
import json

import numpy as np
import pycolmap
import pytest

import angtri
from angtri.cameras import reprojection_errors
from angtri.commands import retriangulate
from angtri.io import colmap
from tests.helpers import FIXTURES, cli
from tests.tracks.test_tracks import colmap_estimator


def pycolmap_reprojection(model):
    """Every observation's reprojection error (px) in a written model, by
    pycolmap's own projection (inf behind a camera)."""
    rec = pycolmap.Reconstruction(str(model))
    out = []
    for im in rec.images.values():
        pts = [p for p in im.points2D if p.has_point3D()]
        if not pts:
            continue
        X = np.array([rec.points3D[p.point3D_id].xyz for p in pts])
        xc = im.cam_from_world() * X
        uv = im.camera.img_from_cam(xc, check_cheirality=False)
        e = np.linalg.norm(uv - np.array([p.xy for p in pts]), axis=1)
        e[xc[:, 2] <= 0] = np.inf
        out.append(e)
    return np.concatenate(out), rec


@pytest.mark.realdata
def test_lund_door_matches_or_beats_colmap(realdata):
    scene = colmap.read_model(realdata / "lund_door_colmap" / "colmap_ground_truth")
    ours = retriangulate.compute(scene, max_reproj_error=None).tracks
    theirs = colmap_estimator(scene)
    kept_theirs = np.isfinite(theirs).all(1)
    assert ours.kept.sum() >= 0.97 * kept_theirs.sum()
    rows = (ours.kept & kept_theirs)[scene.track_of]
    e_ours = reprojection_errors(scene, np.nan_to_num(ours.points))[rows]
    e_theirs = reprojection_errors(scene, np.nan_to_num(theirs))[rows]
    assert np.isfinite(e_ours).all()
    assert np.mean(e_ours) <= 1.02 * np.nanmean(e_theirs), (np.mean(e_ours), np.nanmean(e_theirs))
    assert np.median(e_ours) <= np.nanmedian(e_theirs), (np.median(e_ours), np.nanmedian(e_theirs))


@pytest.mark.realdata
@pytest.mark.parametrize("name", ["lund_door_colmap/colmap_ground_truth", "phone_beer_video_colmap/sparse/0"])
@pytest.mark.parametrize("method", ["l1", "l2", "linf"])
def test_real_models_keep_their_observations_within_the_pixel_bound(realdata, tmp_path, name, method):
    """COLMAP's own models hold no observation above 4 px: the output holds
    none either (by pycolmap's projection of the written model), and keeps
    at least 99% of the input's observations."""
    out = tmp_path / "out"
    p = cli("retriangulate", realdata / name, "-o", out, "-q", "--method", method)
    assert p.returncode == 0, p.stderr
    err, rec = pycolmap_reprojection(out / "sparse")
    assert err.max() <= 4.0 + 1e-9, err.max()
    n_in = pycolmap.Reconstruction(str(realdata / name)).compute_num_observations()
    assert rec.compute_num_observations() >= 0.99 * n_in
    rep = json.loads((out / "report.json").read_text())
    assert rep["counts"]["inlier_observations"] == rec.compute_num_observations() == len(err)


@pytest.mark.parametrize("kind", ["pinhole", "fisheye", "equirect"])
def test_writes_whole_outputs_that_other_tools_read(tmp_path, kind):
    import open3d as o3d
    import trimesh
    out = tmp_path / "out"
    p = cli("retriangulate", FIXTURES / f"{kind}_model", "-o", out, "-q")
    assert p.returncode == 0, p.stderr
    rec_in = pycolmap.Reconstruction(str(FIXTURES / f"{kind}_model"))
    rep = json.loads((out / "report.json").read_text())
    for part in ("input", "ours"):
        for metric in ("angular_error_deg", "reprojection_error_px"):
            assert set(rep[part][metric]) >= {"mean", "median", "p90", "max"}
    c = rep["counts"]
    assert c["tracks"] == rec_in.num_points3D()
    assert c["kept"] + sum(c["discarded"].values()) == c["tracks"]
    assert rep["ours"]["reprojection_error_px"]["median"] < rep["input"]["reprojection_error_px"]["median"]
    pcd = o3d.t.io.read_point_cloud(str(out / "points.ply"))
    assert pcd.point.positions.shape[0] == c["kept"]
    for field in ("error", "parallax", "n_inliers", "point3D_id", "colors"):
        assert field in pcd.point
    np.testing.assert_allclose(trimesh.load(out / "points.ply").vertices, pcd.point.positions.numpy(), rtol=1e-12)
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    assert rec.num_points3D() == c["kept"] and rec.num_images() == rec_in.num_images()
    ids = pcd.point.point3D_id.numpy().ravel()
    assert set(ids) == set(rec.point3D_ids()) <= set(rec_in.point3D_ids())
    # the PLY and the model agree point by point
    order = np.argsort(ids)
    X = np.array([rec.points3D[int(i)].xyz for i in ids[order]])
    np.testing.assert_array_equal(pcd.point.positions.numpy()[order], X)
    np.testing.assert_array_equal(pcd.point.n_inliers.numpy().ravel()[order],
                                  [rec.points3D[int(i)].track.length() for i in ids[order]])
    gt = {int(ln.split()[0]): np.array(ln.split()[1:], float)
          for ln in (FIXTURES / f"{kind}_model" / "ground_truth.txt").read_text().splitlines()
          if not ln.startswith("#")}
    err = [np.linalg.norm(rec.points3D[i].xyz - gt[i]) for i in rec.point3D_ids()]
    assert np.median(err) < 0.1  # points 3-8 units away, 0.5-1 px noise
    # pycolmap 4.2 folds fisheye projections beyond 90 degrees: angtri's own there
    e = pycolmap_reprojection(out / "sparse")[0] if kind == "pinhole" else \
        reprojection_errors(colmap.read_model(out / "sparse"))
    assert e.max() <= 4.0 + 1e-9
    html = (out / "report.html").read_text()
    assert html.count("<svg") >= 6 and "Per image" in html and '<div id="view3d"' in html


def test_method_refine_and_pixel_bound_options_change_the_result(tmp_path):
    clouds = {}
    for args in (("--method", "l1"), ("--method", "l2"), ("--refine", "none"), ("--refine", "reprojection"),
                 ("--no-refine",), ("--max-reproj-error", "0"), ("--max-reproj-error", "1")):
        out = tmp_path / "-".join(a.strip("-") for a in args)
        p = cli("retriangulate", FIXTURES / "pinhole_model", "-o", out, "-q", *args)
        assert p.returncode == 0, p.stderr
        rep = json.loads((out / "report.json").read_text())
        if args[0] == "--refine":
            assert rep["options"]["refine"] == args[1]
        rec = pycolmap.Reconstruction(str(out / "sparse"))
        clouds[args] = ({i: rec.points3D[i].xyz for i in rec.point3D_ids()}, rec.compute_num_observations(), rep)
    for a, b in ((("--method", "l1"), ("--method", "l2")), (("--method", "l1"), ("--refine", "none")),
                 (("--method", "l1"), ("--refine", "reprojection"))):
        common = sorted(set(clouds[a][0]) & set(clouds[b][0]))
        assert np.median([np.linalg.norm(clouds[a][0][i] - clouds[b][0][i]) for i in common]) > 1e-4, (a, b)
    assert clouds[("--no-refine",)][0].keys() == clouds[("--refine", "none")][0].keys()
    off, tight = clouds[("--max-reproj-error", "0")], clouds[("--max-reproj-error", "1")]
    assert off[2]["options"]["max_reproj_error"] is None and off[2]["counts"]["observations_over_max_reproj_error"] == 0
    assert tight[1] < off[1] and tight[2]["counts"]["observations_over_max_reproj_error"] > 0
    assert cli("retriangulate", FIXTURES / "pinhole_model", "-o", tmp_path / "bad", "--refine", "pixels").returncode == 2


def test_images_colour_the_points_and_missing_ones_keep_the_models(tmp_path):
    import cv2
    model = FIXTURES / "pinhole_model"
    rec = pycolmap.Reconstruction(str(model))
    empty = tmp_path / "empty"
    empty.mkdir()
    p = cli("retriangulate", model, "-o", tmp_path / "o1", "--images", empty, "-q")
    assert p.returncode == 1 and "none of the model's" in p.stderr
    assert not (tmp_path / "o1").exists()
    part = tmp_path / "part"   # one image of six present, painted pure green
    part.mkdir()
    im = next(iter(rec.images.values()))
    cam = rec.cameras[im.camera_id]
    green = np.zeros((cam.height, cam.width, 3), np.uint8)
    green[..., 1] = 255
    cv2.imwrite(str(part / im.name), green)
    out = tmp_path / "o2"
    p = cli("retriangulate", model, "-o", out, "--images", part)
    assert p.returncode == 0, p.stderr
    assert "5 image(s) missing" in p.stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["images"]["found"] == 1 and rep["images"]["missing"] == 5
    out_rec = pycolmap.Reconstruction(str(out / "sparse"))
    for pid, pt in out_rec.points3D.items():
        seen = any(e.image_id == im.image_id for e in pt.track.elements)
        assert tuple(pt.color) == ((0, 255, 0) if seen else tuple(rec.points3D[pid].color))


def test_large_point_ids_carry_end_to_end(tmp_path):
    """Point ids 2^31 and 2^32 + 7: read, written to sparse/ and to the PLY exactly."""
    from trimesh.exchange.ply import load_ply
    from dataclasses import replace
    scene = colmap.read_model(FIXTURES / "pinhole_model")
    ids = scene.point_ids.copy()
    ids[-2:] = [2**31, 2**32 + 7]
    (tmp_path / "m").mkdir()
    colmap.write_model(replace(scene, point_ids=ids), tmp_path / "m")
    out = tmp_path / "out"
    assert cli("retriangulate", tmp_path / "m", "-o", out, "-q").returncode == 0
    assert {2**31, 2**32 + 7} <= set(pycolmap.Reconstruction(str(out / "sparse")).point3D_ids())
    with open(out / "points.ply", "rb") as f:
        v = load_ply(f)["metadata"]["_ply_raw"]["vertex"]["data"]
    full = (v["point3D_id_hi"].astype(np.uint64) << np.uint64(32)) | v["point3D_id_lo"].astype(np.uint64)
    assert {2**31, 2**32 + 7} <= set(int(i) for i in full)


def test_python_api_matches_the_command(tmp_path):
    scene = angtri.read_model(FIXTURES / "fisheye_model")
    res = angtri.retriangulate(scene, method="l2")
    assert cli("retriangulate", FIXTURES / "fisheye_model", "-o", tmp_path / "o", "-q", "--method", "l2").returncode == 0
    back = angtri.read_model(tmp_path / "o" / "sparse")
    np.testing.assert_array_equal(back.xyz, res.scene.xyz)
    np.testing.assert_array_equal(back.track_kp, res.scene.track_kp)


def test_python_api_takes_and_gives_pycolmap_reconstructions(tmp_path):
    """hloc's and pycolmap's users hold a pycolmap.Reconstruction: the same
    result as from the Scene and from the folder's path, given back as one
    (pycolmap's own reading of the points is the reference)."""
    import pycolmap
    model = FIXTURES / "fisheye_model"
    ref = angtri.retriangulate(angtri.read_model(model), method="l2")
    for given in (pycolmap.Reconstruction(str(model)), model, str(model)):
        res = angtri.retriangulate(given, method="l2")
        np.testing.assert_array_equal(res.scene.xyz, ref.scene.xyz)
        np.testing.assert_array_equal(res.scene.track_kp, ref.scene.track_kp)
    rec = ref.to_pycolmap()
    assert isinstance(rec, pycolmap.Reconstruction) and rec.num_points3D() == ref.scene.num_points
    got = np.array([rec.points3D[int(i)].xyz for i in ref.scene.point_ids])
    np.testing.assert_array_equal(got, ref.scene.xyz)
    for bad in ({"cameras": {}}, 3, None):
        with pytest.raises(TypeError, match="expected an angtri Scene, a pycolmap.Reconstruction or the path"):
            angtri.retriangulate(bad)


def test_undistort_needs_every_image(tmp_path):
    """retriangulate --undistort: the model's images undistorted beside the
    retriangulated model (the phone video's case is in test_triangulate);
    without --images, or with an image missing, one line and nothing
    written."""
    import shutil
    from tests.commands.test_triangulate import assert_undistorted
    from tests.helpers import one_error_line
    fx = FIXTURES / "multiview_fisheye"
    model = tmp_path / "model"
    res = angtri.triangulate_images(angtri.read_model(fx / "model", points=False), fx / "images",
                                    pairs=[("view0.jpg", "view1.jpg"), ("view1.jpg", "view2.jpg")])
    model.mkdir()
    colmap.write_model(res.scene, model)
    out = tmp_path / "out"
    p = cli("retriangulate", model, "--images", fx / "images", "-o", out, "--undistort")
    assert p.returncode == 0, p.stderr
    assert_undistorted(out, pycolmap.Reconstruction(str(out / "sparse")))
    p = cli("retriangulate", model, "-o", tmp_path / "a", "--undistort", "-q")
    assert "--undistort needs --images" in one_error_line(p) and not (tmp_path / "a").exists()
    imgs = tmp_path / "imgs"
    shutil.copytree(fx / "images", imgs)
    (imgs / "view2.jpg").unlink()
    p = cli("retriangulate", model, "--images", imgs, "-o", tmp_path / "b", "--undistort", "-q")
    assert "1 of the model's images are not under" in one_error_line(p) and not (tmp_path / "b").exists()
