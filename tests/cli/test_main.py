"""The command line in process: help, usage errors, one-line failures, the damaged-input corpus, process state."""
import json
import signal
import sys
import warnings

import numpy as np
import pytest

from tests.helpers import FIXTURES, REALDATA, binary_model, cli, one_error_line, run, text_model
from tests.io.test_colmap import damaged_models


@pytest.mark.parametrize("command, options", [
    ("retriangulate", ("--method", "--max-error", "--min-parallax", "--max-pairs", "--refine", "--no-refine",
                       "--max-reproj-error", "--output", "--overwrite", "--images")),
    ("pair", ("--pose", "--model", "--method", "--features", "--matcher", "x1 = R x0 + t")),
    ("triangulate", ("--images", "--pairs", "--cache", "--min-track-length", "--max-reproj-error")),
    ("evaluate", ("--quick", "--realdata", "--seed"))])
def test_help_lists_the_options(command, options):
    p = cli(command, "--help")
    assert p.returncode == 0
    for opt in options:
        assert opt in p.stdout, opt


def test_version_and_python_dash_m():
    p = run("--version")
    assert p.returncode == 0 and p.stdout.startswith("angtri ")


@pytest.mark.parametrize("args, words", [
    (("retriangulate", FIXTURES / "pinhole_model", "-o", "o", "--max-error", "abc"), "'abc' is not a number"),
    (("retriangulate", FIXTURES / "pinhole_model", "-o", "o", "--max-error", "120"), "between 0 and 90"),
    (("retriangulate", FIXTURES / "pinhole_model"), "-o/--output"),
    (("pair", "a.jpg", "b.jpg", "-o", "o"), "--pose"),
    (("frobnicate",), "invalid choice")])
def test_usage_errors_exit_2_with_a_plain_message(args, words):
    p = cli(*args)
    assert p.returncode == 2 and words in p.stderr and "_positive" not in p.stderr and "Traceback" not in p.stderr


def test_summary_without_quiet():
    p = cli("retriangulate", FIXTURES / "pinhole_model", "-o", "/tmp/../tmp/angtri-summary-test", "--overwrite")
    assert p.returncode == 0, p.stderr
    assert "kept" in p.stdout and "reprojection" in p.stdout and "wrote" in p.stdout


def test_every_damaged_model_is_one_error_line_and_nothing_written(tmp_path):
    """The seeded corpus of damaged models through the command: exit 1, one
    `angtri: error:` line naming the file, no output, no traceback."""
    for name, (model, words) in damaged_models(tmp_path).items():
        for command in ("retriangulate", "triangulate"):
            out = tmp_path / f"out-{command}"
            args = [command, model, "-o", out, "-q"] + (["--images", FIXTURES / "pinhole_model"]
                                                         if command == "triangulate" else [])
            p = cli(*args)
            if command == "triangulate" and p.returncode == 1 and "images" in p.stderr:
                continue   # a points3D-only problem: triangulate does not read points3D
            line = one_error_line(p)
            assert words in line or command == "triangulate", (name, line)
            assert not out.exists(), name


def test_odd_inputs_are_one_error_line(tmp_path):
    nopoints = text_model(tmp_path, "nopoints")
    (nopoints / "points3D.txt").write_text("# no points\n")   # the points2D then name no existing point
    empty = tmp_path / "empty"
    empty.mkdir()
    garbage = text_model(tmp_path, "garbage")
    (garbage / "images.txt").write_text("# header\n1 this is not a COLMAP image line\n")
    ws = tmp_path / "ws"
    binary_model(ws / "sparse", "0")
    cases = {"missing": (tmp_path / "nope", "no such folder"), "a file": (FIXTURES / "make_fixtures.py", "is a file"),
             "empty folder": (empty, "not a COLMAP model"), "no points": (nopoints, "no 3D points"),
             "garbage text": (garbage, "line 2"), "a sparse folder": (ws / "sparse", "sparse/0")}
    for name, (model, words) in cases.items():
        p = cli("retriangulate", model, "-o", tmp_path / "out", "-q")
        assert words in one_error_line(p), name
        assert not (tmp_path / "out").exists()


def test_pair_inputs_are_checked(tmp_path):
    d = json.loads((FIXTURES / "pair_fisheye" / "pose.json").read_text())
    fx = FIXTURES / "pair_fisheye"
    cases = {"width": ({"width": 10**30}, "width and height"), "focal": ({"params": [-1.0] + d["camera0"]["params"][1:]},
                                                                           "focal length"),
             "model": ({"model": "PINHOLE_9000"}, "unknown camera model"), "size": ({"width": 640}, "image is")}
    for name, (change, words) in cases.items():
        pose = tmp_path / "pose.json"
        pose.write_text(json.dumps(dict(d, camera0=dict(d["camera0"], **change))))
        p = cli("pair", fx / "image0.jpg", fx / "image1.jpg", "--pose", pose, "-o", tmp_path / "o", "-q")
        assert words in one_error_line(p), name
        assert not (tmp_path / "o").exists()
    for R, words in (([[1, 0, 0], [0, 1, 0], [0, 0, 1.001]], "not a rotation"), ([[1, 0, 0], [0, 1, 0], [0, 0, -1]],
                                                                                  "not a rotation")):
        pose.write_text(json.dumps(dict(d, R=R)))
        assert words in one_error_line(cli("pair", fx / "image0.jpg", fx / "image1.jpg", "--pose", pose, "-o",
                                           tmp_path / "o", "-q"))
    for text, words in (("{camera0: ", "not valid JSON"), ('{"camera0": {}, "R": 1, "t": [0, 0, 0]}', "lacks")):
        pose.write_text(text)
        assert words in one_error_line(cli("pair", fx / "image0.jpg", fx / "image1.jpg", "--pose", pose, "-o",
                                           tmp_path / "o", "-q"))
    (tmp_path / "x.jpg").write_text("hello")
    for img, words in ((tmp_path / "nope.jpg", "no such image"), (tmp_path / "x.jpg", "not a readable image")):
        assert words in one_error_line(cli("pair", img, fx / "image1.jpg", "--pose", fx / "pose.json", "-o",
                                           tmp_path / "o", "-q"))


def test_pair_warns_when_the_pose_looks_wrong(tmp_path):
    from angtri import synthetic
    d = json.loads((FIXTURES / "pair_fisheye" / "pose.json").read_text())
    fx = FIXTURES / "pair_fisheye"
    p = cli("pair", fx / "image0.jpg", fx / "image1.jpg", "-o", tmp_path / "right", "--pose", fx / "pose.json", "-q")
    assert p.returncode == 0 and p.stderr == "", p.stderr
    d["R"] = (np.array(d["R"]) @ synthetic.rotation([0.0, 0.06, 0.0])).tolist()   # 3.4 degrees off
    pose = tmp_path / "wrong.json"
    pose.write_text(json.dumps(d))
    p = cli("pair", fx / "image0.jpg", fx / "image1.jpg", "-o", tmp_path / "wrong", "--pose", pose, "-q")
    assert p.returncode == 0
    assert p.stderr.startswith("angtri: warning:") and "pose" in p.stderr
    assert json.loads((tmp_path / "wrong" / "report.json").read_text())["warnings"]


def test_same_image_twice_says_zero_baseline(tmp_path):
    model = REALDATA / "lund_door_colmap" / "colmap_ground_truth"
    if not model.is_dir():
        pytest.skip("real data not found")
    img = REALDATA / "lund_door_colmap" / "images" / "DSC_0003.JPG"
    p = cli("pair", img, img, "--model", model, "-o", tmp_path / "o", "-q")
    assert "zero baseline" in one_error_line(p)


def test_library_warnings_stay_off_stderr(tmp_path):
    """A truncated JPEG (libjpeg: "Premature end of JPEG file") and a pose
    with a huge translation (numpy overflow warnings) give no warning lines."""
    fx = FIXTURES / "pair_fisheye"
    data = (fx / "image1.jpg").read_bytes()
    cut = tmp_path / "image1.jpg"
    cut.write_bytes(data[: int(len(data) * 0.9)])
    p = run("pair", fx / "image0.jpg", cut, "--pose", fx / "pose.json", "-o", tmp_path / "o1", "-q")
    assert "JPEG" not in p.stderr and "Warning" not in p.stderr, p.stderr
    assert p.returncode == 0 or len(p.stderr.strip().splitlines()) == 1
    d = json.loads((fx / "pose.json").read_text())
    d["t"] = [1e300, 0.0, 0.0]
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps(d))
    p = cli("pair", fx / "image0.jpg", fx / "image1.jpg", "--pose", pose, "-o", tmp_path / "o2", "-q")
    assert "Warning" not in p.stderr and len(p.stderr.strip().splitlines()) <= 1, p.stderr


def test_main_in_process_restores_what_it_changed(tmp_path):
    """main(argv) in a caller's process: signal handlers, the signal mask
    and the warning filters are as they were afterwards, also after a failure."""
    def state():
        return (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM),
                signal.pthread_sigmask(signal.SIG_BLOCK, []), list(warnings.filters), sys.excepthook,
                sys.unraisablehook)
    before = state()
    assert cli("retriangulate", FIXTURES / "pinhole_model", "-o", tmp_path / "o", "-q").returncode == 0
    assert state() == before
    assert cli("retriangulate", tmp_path / "nope", "-o", tmp_path / "o2", "-q").returncode == 1
    assert state() == before
