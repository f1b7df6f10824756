"""Issue 31, items 4, 7, 9, 10, 11 and 12: inputs users bring, through the real command (a subprocess, its stderr
read as a shell sees it: exit 2 and one line naming the file) or the API."""
from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from rresm_infer import DepthEstimator
from rresm_infer.calibration import RectifiedCalibration, StereoCalibration, read_calibration
from rresm_infer.errors import CalibrationError, ImageError
from rresm_infer.images import load_image

from conftest import DEFAULT_METADATA, make_model

H, W = 48, 64


def cli(*args, env: dict[str, str] | None = None, script: str | None = None) -> subprocess.CompletedProcess:
    head = [sys.executable, "-c", script] if script else [sys.executable, "-m", "rresm_infer"]
    return subprocess.run([*head, *map(str, args)], capture_output=True, text=True, timeout=120,
                          env=None if env is None else {**os.environ, **env})


def one_line_error(res: subprocess.CompletedProcess, named: str | Path, *fragments: str) -> str:
    assert res.returncode == 2, res.stderr
    lines = res.stderr.splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"rresm-infer: error: {named}"), lines[0]
    assert all(f in lines[0] for f in fragments), lines[0]
    return lines[0]


def texture(seed: int, h: int = H, w: int = W) -> np.ndarray:
    noise = np.random.default_rng(seed).random((h // 4 + 1, w // 4 + 1, 3)).astype(np.float32)
    return (cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)


@pytest.fixture
def model(tmp_path) -> Path:
    return make_model(tmp_path / "model.onnx", c=10.0)


@pytest.fixture
def pair(tmp_path) -> tuple[Path, Path]:
    left, right = tmp_path / "left.png", tmp_path / "right.png"
    cv2.imwrite(str(left), texture(0))
    cv2.imwrite(str(right), texture(1))
    return left, right


# --- item 4: 12-bit data told by its histogram, not its maximum


def twelve_bit(hot: int, seed: int = 0) -> np.ndarray:
    """12-bit data in 16 bits with ``hot`` pixels at 65535."""
    image = np.random.default_rng(seed).integers(0, 4096, (H, W, 3), dtype=np.uint16)
    image.reshape(-1)[:hot] = 65535
    return image


def test_twelve_bit_image_with_a_hot_pixel_is_refused_by_the_command(tmp_path, model):
    left, right = tmp_path / "l.png", tmp_path / "r.png"
    cv2.imwrite(str(left), twelve_bit(1))
    cv2.imwrite(str(right), twelve_bit(0, seed=1))
    assert cv2.imread(str(left), cv2.IMREAD_UNCHANGED).max() == 65535  # the file holds what is meant
    one_line_error(cli(left, right, "--model", model, "-o", tmp_path / "out"), left,
                   "1 of its 9216 values above 4095", "10/12-bit data")


def test_the_refusal_stops_at_one_in_a_thousand_values_above_4095():
    n = H * W * 3
    with pytest.raises(ImageError, match=f"{n // 1000} of its {n} values above 4095"):
        load_image(twelve_bit(n // 1000))
    out = load_image(twelve_bit(n // 1000 + 1))  # beyond it the frame is taken as full-range 16-bit
    raw = twelve_bit(n // 1000 + 1)
    assert np.array_equal(out, ((raw.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8))


# --- item 7: what C libraries print never adds a line


def test_empty_and_unreadable_mp4_are_one_line(tmp_path, model):
    empty, junk = tmp_path / "empty.mp4", tmp_path / "junk.mp4"
    empty.touch()
    junk.write_bytes(b"\x00\x00\x00\x18ftypisom" + bytes(range(256)) * 8)
    one_line_error(cli(empty, empty, "--model", model, "-o", tmp_path / "out"), empty, "video file is empty")
    line = one_line_error(cli(junk, "--stacked", "vertical", "--model", model, "-o", tmp_path / "out"), junk,
                          "not a readable video")
    assert " @ 0x" not in line  # FFmpeg's component and address left out


def test_no_writable_home_adds_no_onnxruntime_line(tmp_path, model, pair):
    res = cli(*pair, "--model", model, "-o", tmp_path / "out", "--json", env={"HOME": "/dev/null"})
    assert res.returncode == 0, res.stderr
    assert "onnxruntime" not in res.stderr and "telemetry" not in res.stderr, res.stderr
    assert all(line.startswith("rresm-infer: warning: ") for line in res.stderr.splitlines()), res.stderr


def tiling_model(path: Path) -> Path:
    """disparity = red x max(red tiled 300 x 1000 times): a 3.4 GiB intermediate at 48 x 64."""
    inits = [helper.make_tensor("reps", TensorProto.INT64, [4], [1, 1, 300, 1000]),
             helper.make_tensor("starts", TensorProto.INT64, [1], [0]),
             helper.make_tensor("ends", TensorProto.INT64, [1], [1]),
             helper.make_tensor("axes", TensorProto.INT64, [1], [1])]
    nodes = [helper.make_node("Slice", ["left", "starts", "ends", "axes"], ["red"]),
             helper.make_node("Tile", ["red", "reps"], ["big"]),
             helper.make_node("ReduceMax", ["big"], ["top"], keepdims=1),
             helper.make_node("Mul", ["red", "top"], ["disparity"])]
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", 3, "H", "W"]) for n in ("left", "right")]
    output = helper.make_tensor_value_info("disparity", TensorProto.FLOAT, ["N", 1, "H", "W"])
    graph = helper.make_model(helper.make_graph(nodes, "tiling", inputs, [output], initializer=inits),
                              opset_imports=[helper.make_opsetid("", 17)])
    graph.ir_version = 8
    helper.set_model_props(graph, dict(DEFAULT_METADATA))
    onnx.save(graph, str(path))
    return path


# The process's address space is bounded 1.5 GiB above what it maps once onnxruntime is loaded: the 3.4 GiB tile
# cannot be allocated, whatever memory the machine has.
OUT_OF_MEMORY_SCRIPT = """
import resource, sys
import rresm_infer.session
with open("/proc/self/status") as f:
    mapped = next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmSize:"))
resource.setrlimit(resource.RLIMIT_AS, (mapped + (3 << 29), resource.RLIM_INFINITY))
from rresm_infer.cli import main
main()
"""


@pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads VmSize from Linux's /proc")
def test_onnxruntime_allocation_failure_is_one_line_saying_out_of_memory(tmp_path, pair):
    model = tiling_model(tmp_path / "tiling.onnx")
    line = one_line_error(cli(*pair, "--model", model, "-o", tmp_path / "out", script=OUT_OF_MEMORY_SCRIPT),
                          model, "out of memory: the network could not allocate 3.43 GiB")
    assert ".cc" not in line and "BFCArena" not in line


# --- item 9: EXIF orientation, the same rule as cv2.imread


def _tiff_with_orientation(orientation: int, order: str) -> bytes:
    head = (b"II" if order == "<" else b"MM") + struct.pack(order + "HI", 42, 8)
    entry = struct.pack(order + "HHIHH", 0x0112, 3, 1, orientation, 0)
    return head + struct.pack(order + "H", 1) + entry + struct.pack(order + "I", 0)


def oriented_file(path: Path, image: np.ndarray, orientation: int) -> Path:
    """``image`` as a JPEG (APP1 Exif, little-endian) or PNG (eXIf chunk, big-endian) recording ``orientation``."""
    data = cv2.imencode(path.suffix, image)[1].tobytes()
    if path.suffix == ".jpg":
        payload = b"Exif\x00\x00" + _tiff_with_orientation(orientation, "<")
        data = data[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + data[2:]
    else:
        exif = _tiff_with_orientation(orientation, ">")
        chunk = struct.pack(">I", len(exif)) + b"eXIf" + exif + struct.pack(">I", zlib.crc32(b"eXIf" + exif))
        at = data.index(b"IDAT") - 4
        data = data[:at] + chunk + data[at:]
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
@pytest.mark.parametrize("orientation", range(1, 9))
def test_images_from_a_path_are_turned_as_cv2_imread_turns_them(tmp_path, suffix, orientation):
    image = texture(orientation, 40, 56)
    path = oriented_file(tmp_path / f"o{suffix}", image, orientation)
    reference = cv2.imread(str(path))  # OpenCV's own rule, applied by its decoder
    assert reference.shape[:2] == ((56, 40) if orientation >= 5 else (40, 56))
    assert np.array_equal(load_image(path), reference)


def test_predict_gives_the_same_size_from_a_path_and_from_imread(tmp_path, model):
    left = oriented_file(tmp_path / "l.jpg", texture(0, 256, 320), 6)
    right = oriented_file(tmp_path / "r.jpg", texture(1, 256, 320), 6)
    est = DepthEstimator(model)
    from_path = est.predict(left, right)
    from_arrays = est.predict(cv2.imread(str(left)), cv2.imread(str(right)))
    assert from_path.disparity.shape == from_arrays.disparity.shape == (320, 256)


# --- item 10: every file a folder run leaves out is named with why


def test_folder_run_names_every_skipped_file(tmp_path, model):
    L, R = tmp_path / "L", tmp_path / "R"
    L.mkdir()
    R.mkdir()
    for name in ("a", "b"):
        cv2.imwrite(str(L / f"{name}.png"), texture(0))
        cv2.imwrite(str(R / f"{name}.png"), texture(1))
    for side in (L, R):
        (side / "loop.png").symlink_to("loop.png")
        (side / "broken.png").symlink_to("gone.png")
    (L / "c.png").symlink_to("c.png")  # a loop on one side only
    cv2.imwrite(str(R / "c.png"), texture(2))
    res = cli(L, R, "--model", model, "-o", tmp_path / "out", "--json")
    assert res.returncode == 0, res.stderr
    skipped = [line for line in res.stderr.splitlines() if line.startswith("rresm-infer: warning: skipped ")]
    expected = {
        L / "broken.png": "a broken symbolic link (to gone.png, which does not exist)",
        L / "c.png": "a symbolic link that loops",
        L / "loop.png": "a symbolic link that loops",
        R / "broken.png": "a broken symbolic link (to gone.png, which does not exist)",
        R / "c.png": f"its left partner {L / 'c.png'} is skipped",
        R / "loop.png": "a symbolic link that loops",
    }
    assert skipped == [f"rresm-infer: warning: skipped {p}: {why}" for p, why in expected.items()]
    doc = json.loads(res.stdout)
    assert doc["skipped"] == [{"path": str(p.parent.resolve() / p.name), "reason": why} for p, why in expected.items()]
    assert [Path(p["left"]).name for p in doc["pairs"]] == ["a.png", "b.png"]


def test_live_folder_source_logs_every_skipped_file(tmp_path, caplog):
    from rresm_infer.live import source_frames

    L, R = tmp_path / "L", tmp_path / "R"
    L.mkdir()
    R.mkdir()
    cv2.imwrite(str(L / "a.png"), texture(0))
    cv2.imwrite(str(R / "a.png"), texture(1))
    (L / "b.png").symlink_to("gone.png")
    cv2.imwrite(str(R / "b.png"), texture(2))
    with caplog.at_level("WARNING", logger="rresm_infer"):
        frames = list(source_frames(L, R)[0])
    assert len(frames) == 1 and np.array_equal(frames[0][1], texture(0))
    assert [r.getMessage() for r in caplog.records] == [
        f"skipped {L / 'b.png'}: a broken symbolic link (to gone.png, which does not exist)",
        f"skipped {R / 'b.png'}: its left partner {L / 'b.png'} is skipped",
    ]


def test_a_missing_right_folder_is_not_found(tmp_path, model):
    L = tmp_path / "L"
    L.mkdir()
    cv2.imwrite(str(L / "a.png"), texture(0))
    one_line_error(cli(L, tmp_path / "R", "--model", model, "-o", tmp_path / "out"), tmp_path / "R", "not found")


# --- item 11: the output folder probed, a BOM read, inputs of different kinds refused


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs Linux's /proc")
def test_output_folder_in_proc_is_refused_before_any_run(tmp_path, pair):
    res = cli(*pair, "--model", tmp_path / "never_loaded.onnx", "-o", "/proc/x")
    assert res.returncode == 2 and len(res.stderr.splitlines()) == 1, res.stderr
    assert "/proc/x: cannot create output folder" in res.stderr


def test_output_probe_leaves_nothing_behind(tmp_path):
    from rresm_infer.formats import check_output_folder

    check_output_folder(tmp_path / "a" / "b")
    assert list(tmp_path.iterdir()) == []


BOM = b"\xef\xbb\xbf"


def test_calibration_text_with_a_byte_order_mark_reads_as_without(tmp_path, toy_calibration):
    middlebury = b"cam0=[600 0 30; 0 600 24; 0 0 1]\ncam1=[600 0 32; 0 600 24; 0 0 1]\ndoffs=2\nbaseline=4\n" \
                 b"width=64\nheight=48\n"
    fs = cv2.FileStorage(str(tmp_path / "plain.yaml"), cv2.FILE_STORAGE_WRITE)
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        fs.write(key, getattr(toy_calibration, key))
    fs.release()
    js = json.dumps({k: getattr(toy_calibration, k).tolist() for k in ("K1", "D1", "K2", "D2", "R", "T")}).encode()
    for name, data in (("calib.txt", middlebury), ("c.yaml", (tmp_path / "plain.yaml").read_bytes()),
                       ("c.json", js)):
        plain, marked = tmp_path / f"plain_{name}", tmp_path / f"bom_{name}"
        plain.write_bytes(data)
        marked.write_bytes(BOM + data)
        a, b = read_calibration(plain), read_calibration(marked)
        assert type(a) is type(b) and a.focal_px == b.focal_px and a.baseline_mm == b.baseline_mm, name
    assert read_calibration(tmp_path / "bom_calib.txt").baseline_mm == 4.0


def test_an_image_with_stacked_is_refused(tmp_path, model, pair):
    one_line_error(cli(pair[0], "--stacked", "vertical", "--model", model, "-o", tmp_path / "out"), pair[0],
                   "is an image, not a video")


def test_a_video_and_an_image_are_refused_naming_both_kinds(tmp_path, model, pair):
    video = tmp_path / "left.mp4"
    video.write_bytes(b"\x00" * 64)
    one_line_error(cli(video, pair[1], "--model", model, "-o", tmp_path / "out"), video,
                   f"is a video but {pair[1]} is an image")


# --- item 12: calibration formats users bring


def q_for(focal: float, baseline_mm: float, cx: float, cy: float, doffs: float) -> np.ndarray:
    """OpenCV's Q, from cv2.stereoRectify of a rectified rig (the reference: OpenCV's own convention)."""
    K1 = np.array([[focal, 0, cx], [0, focal, cy], [0, 0, 1]])
    K2 = np.array([[focal, 0, cx + doffs], [0, focal, cy], [0, 0, 1]])
    zero = np.zeros(5)
    *_, Q, _, _ = cv2.stereoRectify(K1, zero, K2, zero, (W, H), np.eye(3), np.array([[-baseline_mm], [0.0], [0.0]]),
                                    flags=0, alpha=-1)
    return Q


def test_a_q_matrix_alone_gives_the_depth_opencv_reprojects(tmp_path):
    Q = q_for(600.0, 4.2, 31.0, 23.0, 3.0)
    assert Q[3, 3] != 0  # the principal points differ: doffs is read too
    path = tmp_path / "Q.dat"
    path.write_text("\n".join(" ".join(f"{v:.12e}" for v in row) for row in Q))
    c = read_calibration(path)
    assert isinstance(c, RectifiedCalibration)
    disparity = np.full((H, W), 12.5, np.float32)
    z = cv2.reprojectImageTo3D(disparity, Q)[..., 2]
    assert c.focal_px * c.baseline_mm / (12.5 + c.doffs_px) == pytest.approx(float(z[10, 10]), rel=1e-6)
    assert (c.cx, c.cy) == pytest.approx((31.0, 23.0))


def test_a_q_matrix_in_yaml_alone_is_read(tmp_path):
    Q = q_for(600.0, 4.2, 31.0, 23.0, 0.0)
    fs = cv2.FileStorage(str(tmp_path / "q.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("Q", Q)
    fs.release()
    c = read_calibration(tmp_path / "q.yaml")
    assert c.baseline_mm == pytest.approx(4.2) and c.focal_px == pytest.approx(600.0)


@pytest.mark.parametrize("text, fragment", [
    ("1 0 0 -30\n0 1 0 -24\n0 0 0 600\n0 0 2.5 0\n", "baseline of 0.4 (1/Q[3,2]), under 1: it is in metres"),
    ("1 0 0 -30\n0 1 0 -24\n0 0 0 600\n0 0 -0.25 0\n", "no positive baseline"),
    ("1 0 0 -30\n0 1 0 -24\n0 0 0 600\n0 0 0.25\n", "holds 15 numbers; an OpenCV Q matrix alone is 4 rows of 4"),
    ("1 0 0 -30\n0 1 0 -24\n0 0 1 600\n0 0 0.25 0\n", "is not the reprojection matrix of a rectified pair"),
    ("just some words\n", "not a calibration format rresm-infer reads"),
])
def test_bad_q_files_are_refused_in_words(tmp_path, text, fragment):
    path = tmp_path / "Q.dat"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=re.escape(fragment)):
        read_calibration(path)


KITTI_CAM_TO_CAM = """calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_02: 1.392000e+03 5.120000e+02
P_rect_00: 7.215377e+02 0.000000e+00 6.095593e+02 0.000000e+00 0.000000e+00 7.215377e+02 1.728540e+02 \
0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
S_rect_02: 1.242000e+03 3.750000e+02
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 \
2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 \
2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
"""


def test_kitti_calib_cam_to_cam_is_read_in_mm(tmp_path):
    path = tmp_path / "calib_cam_to_cam.txt"
    path.write_text(KITTI_CAM_TO_CAM)
    c = read_calibration(path)
    assert isinstance(c, RectifiedCalibration)
    assert c.focal_px == 721.5377 and c.doffs_px == 0.0 and c.image_size == (1242, 375)
    assert c.baseline_mm == pytest.approx((44.85728 + 339.5242) / 721.5377 * 1000, rel=1e-12)  # 532.7 mm


def test_kitti_odometry_p2_p3_are_read(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text("P0: 718.856 0 607.1928 0 0 718.856 185.2157 0 0 0 1 0\n"
                    "P2: 718.856 0 607.1928 45.38225 0 718.856 185.2157 -0.1130887 0 0 1 0.003779761\n"
                    "P3: 718.856 0 607.1928 -337.2877 0 718.856 185.2157 2.369057 0 0 1 0.004915215\n")
    c = read_calibration(path)
    assert c.focal_px == 718.856 and c.baseline_mm == pytest.approx((45.38225 + 337.2877) / 718.856 * 1000)


def test_calibration_parse_errors_carry_no_parser_internals(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("%YAML:1.0\n---\nK1: [ 1, 2\n")
    with pytest.raises(CalibrationError) as e:
        read_calibration(bad)
    message = str(e.value)
    assert message == f"{bad}: not a readable OpenCV YAML/XML calibration (line 3: Missing , between the elements)"


HOSTILE_CALIBRATIONS = [
    b"%YAML:1.0\n---\nK1: [ 1, 2\n", b"%YAML:1.0\n---\nK\xd61: [1, 2]\n", b"%YAML:1.0\n---\nT: \"\xd6\"\n",
    b"<?xml version='1.0'?>\n<opencv_storage>\n<K1 type_id=\n", b"{\"K1\": [1, 2,", b"\x89PNG\r\n\x1a\n\x00binary",
    b"P_rect_02: 1 2 3\n", b"Q: !!opencv-matrix\n", b"1 2 3\n4 5 6\n", b"\xef\xbb\xbf%YAML:1.0\n---\nQ: [1, 2]\n",
]


@pytest.mark.parametrize("suffix", [".yaml", ".xml", ".json", ".txt", ".dat"])
@pytest.mark.parametrize("content", HOSTILE_CALIBRATIONS)
def test_no_parser_internals_reach_a_calibration_message(tmp_path, suffix, content):
    path = tmp_path / f"calib{suffix}"
    path.write_bytes(content)
    with pytest.raises(CalibrationError) as e:
        read_calibration(path)
    message = str(e.value)
    assert message.startswith(f"{path}: ") and "\n" not in message
    for internal in (".cpp", "OpenCV(", "in function", "codec", "Error:", "(-2"):
        assert internal not in message, message


# --- item 12 on the shared folders' own files


def test_shared_q_files_in_metres_are_refused_and_agree_with_kitti_calib(shared_data):
    teddy = shared_data / "middlebury2014_teddy_H" / "Q.dat"
    with pytest.raises(CalibrationError, match=r"baseline of 0\.08 \(1/Q\[3,2\]\), under 1: it is in metres"):
        read_calibration(teddy)
    kitti = shared_data / "kitti2015_000005_10"
    with pytest.raises(CalibrationError, match=r"baseline of 0\.5327 .* --baseline-mm 532\.67"):
        read_calibration(kitti / "Q.dat")
    c = read_calibration(kitti / "Calib.txt")
    Q = np.loadtxt(kitti / "Q.dat")
    assert c.focal_px == pytest.approx(Q[2, 3], rel=1e-9)
    assert c.baseline_mm == pytest.approx(1000 / Q[3, 2], rel=2e-4)  # the two files, written to 7 digits


def test_shared_scared_reprojection_json_gives_opencv_depth(shared_data):
    path = shared_data / "scared_d1k1_f50_rectified" / "reprojection_data_frame_data000050.json"
    c = read_calibration(path)
    Q = np.array(json.loads(path.read_text())["reprojection-matrix"])
    z = cv2.reprojectImageTo3D(np.full((4, 4), 40.0, np.float32), Q)[..., 2]
    assert c.focal_px * c.baseline_mm / (40.0 + c.doffs_px) == pytest.approx(float(z[0, 0]), rel=1e-6)


def test_shared_hamlyn_files_are_one_stereo_calibration(shared_data, tmp_path, model):
    folder = shared_data / "hamlyn_phantom_f7_0100"
    names = ["calib.left.intrinsic.txt", "calib.right.intrinsic.txt", "calib.left.distortion.txt",
             "calib.right.distortion.txt", "calib.l2r.4x4"]
    reads = [read_calibration(folder / n) for n in names] + [read_calibration(folder)]
    pose = np.loadtxt(folder / "calib.l2r.4x4")
    for c in reads:
        assert isinstance(c, StereoCalibration)
        assert np.array_equal(c.K1, np.loadtxt(folder / names[0]))
        assert np.array_equal(c.K2, np.loadtxt(folder / names[1]))
        assert np.array_equal(c.R, pose[:3, :3]) and np.array_equal(c.T.ravel(), pose[:3, 3])
    assert reads[0].baseline_mm == pytest.approx(5.521, abs=1e-3)
    res = cli(folder / "f7_dynamic_deint_L_0100.png", folder / "f7_dynamic_deint_R_0100.png", "--calib", folder,
              "--model", model, "-o", tmp_path / "out", "--json", "--preset", "fast")
    assert res.returncode == 0, res.stderr
    assert "error" not in res.stderr


def test_hamlyn_set_with_a_file_missing_says_which(tmp_path, shared_data):
    for name in ("calib.left.intrinsic.txt", "calib.right.intrinsic.txt", "calib.l2r.4x4"):
        (tmp_path / name).write_bytes((shared_data / "hamlyn_phantom_f7_0100" / name).read_bytes())
    with pytest.raises(CalibrationError, match="calib.left.distortion.txt, calib.right.distortion.txt missing"):
        read_calibration(tmp_path / "calib.l2r.4x4")
