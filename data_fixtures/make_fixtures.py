"""Regenerate the bundled fixtures from scratch. Run `make fixtures` (or this
file) from the repository root.

- {pinhole,fisheye,equirect}_model/: small synthetic COLMAP models (text)
  with ground_truth.txt, for `angtri retriangulate`;
- pair_{fisheye,equirect}/: a rendered image pair of a textured box room
  (OPENCV_FISHEYE with a 220-degree field of view, EQUIRECTANGULAR 360),
  pose.json for `angtri pair`, and scene.json with the room and camera 0's
  pose, the geometry the pair is checked against;
- multiview_{fisheye,equirect}/: a rendered walk through the room, its
  COLMAP model (cameras and poses) and images for `angtri triangulate`;
  multiview_fisheye/transforms.json: the same poses as nerfstudio writes
  them (OpenGL camera-to-world);
- multiview_pinhole/: also its poses as LLFF, NeuS/IDR and instant-ngp
  write them (poses_bounds.npy, cameras_sphere.npz, transforms_ngp.json).
"""
import json
import sys
from pathlib import Path

import angtri  # noqa: F401  (loads zlib before pycolmap)
import cv2

from angtri import synthetic
from angtri.io import colmap
from angtri.io.nerfstudio import camera_to_world

HERE = Path(sys.argv[2]) if len(sys.argv) > 2 else Path(__file__).resolve().parent


def models():
    for kind in ("pinhole", "fisheye", "equirect"):
        scene, truth = synthetic.synthetic_model(kind, n_points=300, n_images=6, seed=1)
        out = HERE / f"{kind}_model"
        out.mkdir(parents=True, exist_ok=True)
        colmap.to_reconstruction(scene).write_text(str(out))   # COLMAP's own text layout
        with open(out / "ground_truth.txt", "w") as f:
            f.write("# POINT3D_ID X Y Z (true positions)\n")
            for pid, x in zip(scene.point_ids, truth):
                f.write(f"{pid} {x[0]:.12g} {x[1]:.12g} {x[2]:.12g}\n")
        print(f"{out}: {scene.num_images} images, {scene.num_points} points")


def pairs():
    textures = synthetic.room_textures(seed=5)
    for kind in synthetic.PAIR_KINDS:
        cam, (R0, t0), (R1, t1) = synthetic.room_pair(kind)
        out = HERE / f"pair_{kind}"
        out.mkdir(parents=True, exist_ok=True)
        for name, (R, t) in (("image0.jpg", (R0, t0)), ("image1.jpg", (R1, t1))):
            cv2.imwrite(str(out / name), synthetic.render_room(cam, R, t, textures),
                        [cv2.IMWRITE_JPEG_QUALITY, 92])
        R, t = R1 @ R0.T, t1 - R1 @ R0.T @ t0
        camera = {"model": cam.model_name, "width": cam.width, "height": cam.height,
                  "params": [float(p) for p in cam.params]}
        (out / "pose.json").write_text(json.dumps(
            {"camera0": camera, "R": R.tolist(), "t": t.tolist()}, indent=1) + "\n")
        (out / "scene.json").write_text(json.dumps(
            {"room_half_size": synthetic.ROOM.tolist(), "cam0_from_world": {"R": R0.tolist(), "t": t0.tolist()},
             "note": "box room [-h, h]^3; points of angtri pair are in camera 0's frame"}, indent=1) + "\n")
        print(f"{out}: {cam.model_name} {cam.width}x{cam.height} pair")


def sequences(n=4, kinds=tuple(synthetic.SEQUENCE_KINDS)):
    """multiview_{fisheye,equirect,pinhole}/: a rendered walk of n images
    through the textured room, a COLMAP text model of its cameras and poses
    (no points) for `angtri triangulate`, and scene.json with the room."""
    textures = synthetic.room_textures(seed=5)
    for kind in kinds:
        cam, poses = synthetic.room_sequence(kind, n)
        out = HERE / f"multiview_{kind}"
        (out / "images").mkdir(parents=True, exist_ok=True)
        names = [f"view{k}.jpg" for k in range(n)]
        for name, (R, t) in zip(names, poses):
            cv2.imwrite(str(out / "images" / name), synthetic.render_room(cam, R, t, textures),
                        [cv2.IMWRITE_JPEG_QUALITY, 90])
        synthetic.write_text_model(out / "model", cam, poses, names)
        (out / "scene.json").write_text(json.dumps(
            {"room_half_size": synthetic.ROOM.tolist(),
             "note": "box room [-h, h]^3, world frame of model/"}, indent=1) + "\n")
        print(f"{out}: {cam.model_name} {cam.width}x{cam.height}, {n} views")


def transforms():
    """multiview_fisheye/transforms.json from its model (`io.nerfstudio.camera_to_world`)."""
    out = HERE / "multiview_fisheye"
    scene = colmap.read_model(out / "model", points=False)
    cam = scene.camera(0)
    fx, fy, cx, cy, k1, k2, k3, k4 = (float(p) for p in cam.params)
    frames = []
    for k, name in enumerate(scene.names):
        frames.append({"file_path": f"images/{name}", "transform_matrix": camera_to_world(*scene.pose(k)).tolist()})
    d = {"camera_model": "OPENCV_FISHEYE", "w": cam.width, "h": cam.height, "fl_x": fx, "fl_y": fy,
         "cx": cx, "cy": cy, "k1": k1, "k2": k2, "k3": k3, "k4": k4, "frames": frames}
    (out / "transforms.json").write_text(json.dumps(d, indent=1) + "\n")
    print(f"{out / 'transforms.json'}: {len(frames)} frames")


def formats():
    """multiview_pinhole/'s poses in the other formats `angtri triangulate`
    reads, written from its COLMAP model by their documented layouts:
    poses_bounds.npy (LLFF; images/ beside it), cameras_sphere.npz (NeuS/IDR,
    world_mat_i scaled per image, a scale_mat to a sphere round the room)
    and transforms_ngp.json (instant-ngp's form: camera_angle_x, no w, h or
    camera_model, aabb_scale)."""
    import numpy as np
    from angtri.io import llff, neus
    out = HERE / "multiview_pinhole"
    scene = colmap.read_model(out / "model", points=False)
    llff.write_llff(scene, out / llff.POSES, bounds=np.tile([0.2, 3.0], (scene.num_images, 1)))
    S = np.diag([1.8, 1.8, 1.8, 1.0])
    S[:3, 3] = (0.05, -0.1, 0.1)
    neus.write_neus(scene, out / "cameras_sphere.npz", scale_mat=S)
    cam = scene.camera(0)
    f, cx, cy = (float(p) for p in cam.params)
    frames = []
    for k, name in enumerate(scene.names):
        frames.append({"file_path": f"./images/{name}", "sharpness": 100.0,
                       "transform_matrix": camera_to_world(*scene.pose(k)).tolist()})
    d = {"camera_angle_x": 2 * float(np.arctan(cam.width / 2 / f)), "aabb_scale": 4, "frames": frames}
    (out / "transforms_ngp.json").write_text(json.dumps(d, indent=1) + "\n")
    print(f"{out}: {llff.POSES}, cameras_sphere.npz, transforms_ngp.json")


if __name__ == "__main__":   # make_fixtures.py [models|pairs|sequences|transforms|formats|all [FOLDER]]
    todo = (["models", "pairs", "sequences", "transforms", "formats"] if len(sys.argv) < 2 or sys.argv[1] == "all"
            else [sys.argv[1]])
    for name in todo:
        globals()[name]()
