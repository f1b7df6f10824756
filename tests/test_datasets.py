"""Dataset loaders: each source's files are written here in their exact format and read back, values checked."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from export import datasets, synthetic
from export.datasets import (FolderStereoDataset, SCAREDKeyframeDataset, SCAREDLayout, SCAREDVideoDataset,
                             SERVCTDataset, SyntheticStereoDataset, build_dataset, scared_disparity)
from export.synthetic import render_pair
from rresm_infer.formats import write_pfm, write_uint16_png

FOCAL, BASELINE = 500.0, 4.0


def _check_item(item: dict[str, torch.Tensor], shape: tuple[int, int]) -> None:
    assert set(item) == {"left", "right", "disparity", "occlusion"}
    for key in ("left", "right"):
        assert item[key].shape == (3, *shape) and item[key].dtype == torch.float32
        assert 0.0 <= float(item[key].min()) and float(item[key].max()) <= 1.0
    assert item["disparity"].shape == shape and item["disparity"].dtype == torch.float32
    assert item["occlusion"].shape == shape and item["occlusion"].dtype == torch.bool
    assert float(item["disparity"].min()) >= 0.0


def write_float_rgb_tiff(path: Path, values: np.ndarray) -> None:
    """A baseline, uncompressed 3-sample float32 TIFF with the samples in array order (X, Y, Z), as SCARED's 3-D
    images are stored; written by hand so the loader's channel order is tested against the file, not OpenCV."""
    data = np.ascontiguousarray(values, dtype="<f4")
    h, w, _ = data.shape
    payload = data.tobytes()
    bps_at = 8 + len(payload)
    fmt_at = bps_at + 6
    ifd_at = fmt_at + 6
    tags = [(256, 3, 1, w), (257, 3, 1, h), (258, 3, 3, bps_at), (259, 3, 1, 1), (262, 3, 1, 2), (273, 4, 1, 8),
            (277, 3, 1, 3), (278, 3, 1, h), (279, 4, 1, len(payload)), (284, 3, 1, 1), (339, 3, 3, fmt_at)]
    ifd = struct.pack("<H", len(tags))
    for tag, kind, count, value in tags:
        ifd += struct.pack("<HHIHH", tag, kind, count, value, 0) if kind == 3 and count == 1 \
            else struct.pack("<HHII", tag, kind, count, value)
    path.write_bytes(b"II*\x00" + struct.pack("<I", ifd_at) + payload + struct.pack("<3H", 32, 32, 32)
                     + struct.pack("<3H", 3, 3, 3) + ifd + struct.pack("<I", 0))


def test_synthetic_items_are_the_rendered_pairs():
    ds = SyntheticStereoDataset(4, seed=3, height=48, width=64, focal_range=(400.0, 800.0))
    assert len(ds) == 4
    for i in range(len(ds)):
        item = ds[i]
        _check_item(item, (48, 64))
        scene_seed, focal = ds.scene(i)
        assert 400.0 <= focal <= 800.0
        ref = render_pair(scene_seed, 48, 64, focal)
        np.testing.assert_allclose(item["left"].numpy().transpose(1, 2, 0) * 255, ref.left, atol=1e-3)
        np.testing.assert_array_equal(item["disparity"].numpy(), ref.disparity_left)
        np.testing.assert_array_equal(item["occlusion"].numpy(), ref.occlusion_left)
        assert torch.equal(ds[i]["right"], item["right"])  # deterministic
    assert not torch.equal(ds[0]["left"], ds[1]["left"])
    assert ds.scene(0) != SyntheticStereoDataset(4, seed=4, height=48, width=64).scene(0)
    with pytest.raises(IndexError):
        ds[4]


def test_folder_dataset_reads_what_the_generator_writes(tmp_path):
    synthetic.main(["--out", str(tmp_path), "--count", "2", "--seed", "5", "--height", "40", "--width", "56",
                    "--focal", "450"])
    ds = FolderStereoDataset(tmp_path)
    assert len(ds) == 2
    ref = render_pair(6, 40, 56, 450.0)
    s = ds.sample(1)
    np.testing.assert_allclose(s.left * 255, ref.left, atol=1e-3)
    np.testing.assert_allclose(s.right * 255, ref.right, atol=1e-3)
    np.testing.assert_allclose(s.disparity, ref.disparity_left, atol=0.5 / 256)
    np.testing.assert_allclose(s.disparity_right, ref.disparity_right, atol=0.5 / 256)
    np.testing.assert_array_equal(s.occlusion, ref.occlusion_left)
    _check_item(ds[0], (40, 56))


def test_folder_dataset_unknown_values_become_zero(tmp_path):
    for sub in ("left", "right", "disparity"):
        (tmp_path / sub).mkdir()
    grey16 = np.full((6, 8), 65535, np.uint16)
    grey16[0, 0] = 0
    for side in ("left", "right"):
        cv2.imwrite(str(tmp_path / side / "a.png"), grey16)
        cv2.imwrite(str(tmp_path / side / "b.png"), np.zeros((6, 8, 3), np.uint8))
    disp = np.full((6, 8), 7.5, np.float32)
    disp[1, 2], disp[3, 4] = np.inf, np.nan
    write_pfm(tmp_path / "disparity" / "a.pfm", disp)
    ds = FolderStereoDataset(tmp_path)
    a, b = ds.sample(0), ds.sample(1)
    assert a.left.shape == (6, 8, 3) and a.left[0, 0].tolist() == [0, 0, 0] and a.left[1, 1].tolist() == [1, 1, 1]
    assert a.disparity[1, 2] == 0 and a.disparity[3, 4] == 0 and a.disparity[0, 0] == 7.5
    assert not a.occlusion.any() and a.disparity_right is None
    assert (b.disparity == 0).all()  # no disparity file: no ground truth


def _servct_tree(root: Path, calibration_style: str) -> dict[str, np.ndarray]:
    """One SERV-CT sample in the release's layout, with a known disparity, right depth and occlusion colours."""
    h, w = 12, 16
    exp = root / "Experiment_1"
    for sub in ("Left_rectified", "Right_rectified", "Rectified_calibration", "Ground_truth_CT/Disparity",
                "Ground_truth_CT/OcclusionL", "Ground_truth_CT/OcclusionR", "Ground_truth_CT/DepthR"):
        (exp / sub).mkdir(parents=True)
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    cv2.imwrite(str(exp / "Left_rectified" / "001.png"), left)
    cv2.imwrite(str(exp / "Right_rectified" / "001.png"), left[:, ::-1])
    disparity = rng.uniform(10, 40, (h, w)).astype(np.float32)
    write_uint16_png(exp / "Ground_truth_CT" / "Disparity" / "001.png", disparity)
    depth_right = rng.uniform(40, 120, (h, w)).astype(np.float32)
    write_uint16_png(exp / "Ground_truth_CT" / "DepthR" / "001.png", depth_right)
    occ = np.zeros((h, w, 3), np.uint8)  # BGR: black = fine
    occ[0, :] = (255, 0, 0)  # blue: no reference
    occ[1, 0] = (0, 255, 255)  # yellow: outside the right image
    occ[2, 3] = (0, 0, 255)  # red: hidden in the right view
    occ[3, 5] = (0, 255, 0)  # green
    cv2.imwrite(str(exp / "Ground_truth_CT" / "OcclusionL" / "001.png"), occ)
    occ_r = np.zeros((h, w, 3), np.uint8)
    occ_r[-1, :] = (255, 0, 0)
    cv2.imwrite(str(exp / "Ground_truth_CT" / "OcclusionR" / "001.png"), occ_r)
    p1 = [[FOCAL, 0, 8, 0], [0, FOCAL, 6, 0], [0, 0, 1, 0]]
    p2 = [[FOCAL, 0, 8, -FOCAL * BASELINE], [0, FOCAL, 6, 0], [0, 0, 1, 0]]
    if calibration_style == "opencv":
        doc = {k: {"type_id": "opencv-matrix", "rows": 3, "cols": 4, "dt": "d", "data": sum(m, [])}
               for k, m in (("P1", p1), ("P2", p2))}
    else:
        doc = {"p1": p1, "p2": p2, "Q": np.eye(4).tolist()}
    (exp / "Rectified_calibration" / "001.json").write_text(json.dumps(doc))
    return {"left": left, "disparity": disparity, "depth_right": depth_right, "occlusion": occ}


@pytest.mark.parametrize("calibration_style", ["opencv", "lists"])
def test_servct_sample_values(tmp_path, calibration_style):
    ref = _servct_tree(tmp_path, calibration_style)
    ds = SERVCTDataset(tmp_path)
    assert len(ds) == 1
    s = ds.sample(0)
    np.testing.assert_allclose(s.left * 255, ref["left"][..., ::-1], atol=1e-3)
    expected = np.round(ref["disparity"] * 256) / 256
    expected[0, :] = 0  # blue: no reference
    np.testing.assert_allclose(s.disparity, expected, atol=1e-6)
    occluded = np.zeros(s.shape, bool)
    occluded[1, 0] = occluded[2, 3] = occluded[3, 5] = True
    np.testing.assert_array_equal(s.occlusion, occluded)
    depth_r = np.round(ref["depth_right"] * 256) / 256
    expected_right = FOCAL * BASELINE / depth_r
    expected_right[-1, :] = 0
    np.testing.assert_allclose(s.disparity_right, expected_right, rtol=1e-5)
    _check_item(ds[0], (12, 16))


def test_servct_missing_folders_are_reported(tmp_path):
    with pytest.raises(datasets.ImageError, match="no SERV-CT samples"):
        SERVCTDataset(tmp_path)


def _reference_disparity(points, R1, P1, P2, shape):
    """Point by point in float64 with a dict z-buffer: the definition, written the slow way."""
    out = np.zeros(shape, np.float32)
    nearest: dict[tuple[int, int], float] = {}
    for p in points.reshape(-1, 3):
        if not np.all(np.isfinite(p)) or not np.any(p):
            continue
        q = np.append(R1 @ p, 1.0)
        a, b = P1 @ q, P2 @ q
        if a[2] <= 0:
            continue
        x1, y1 = a[0] / a[2], a[1] / a[2]
        d = x1 - b[0] / b[2]
        col, row = int(np.rint(x1)), int(np.rint(y1))
        if 0 <= row < shape[0] and 0 <= col < shape[1] and d > 0 and a[2] < nearest.get((row, col), np.inf):
            nearest[(row, col)] = a[2]
            out[row, col] = d
    return out


def test_scared_disparity_matches_the_pointwise_definition():
    rng = np.random.default_rng(1)
    h, w = 30, 40
    angle = 0.05
    R1 = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    P1 = np.array([[300.0, 0, 21, 0], [0, 300, 14, 0], [0, 0, 1, 0]])
    P2 = P1.copy()
    P2[0, 3] = -300 * 4.2
    z = rng.uniform(30, 90, (h, w))
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    u, v = u + rng.uniform(-0.5, 0.5, (h, w)), v + rng.uniform(-0.5, 0.5, (h, w))
    points = np.stack([(u - 20) / 300 * z, (v - 15) / 300 * z, z], axis=-1)
    points[rng.random((h, w)) < 0.1] = np.nan
    points[0, :3] = 0.0  # the interpolated SCARED frames mark unknown with zeros
    points[5, 5] = points[5, 6] * 1.5  # farther along the same ray: lands on the same pixel, must lose
    got = scared_disparity(points, R1, P1, P2, (h, w))
    expected = _reference_disparity(points, R1, P1, P2, (h, w))
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)
    assert (got > 0).mean() > 0.5


def _write_scared_calibration(path: Path, w: int, h: int) -> None:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    K = np.array([[FOCAL, 0, (w - 1) / 2], [0, FOCAL, (h - 1) / 2], [0, 0, 1]])
    for name, value in (("M1", K), ("D1", np.zeros((1, 5))), ("M2", K), ("D2", np.zeros((1, 5))),
                        ("R", np.eye(3)), ("T", np.array([[-BASELINE], [0.0], [0.0]]))):
        fs.write(name, value)
    fs.release()


def _plane_points(w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (X, Y, Z mm) seen at every pixel of an ideal camera looking at a slanted plane, and their Z."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = 50.0 + 0.2 * u + 0.1 * v
    points = np.stack([(u - (w - 1) / 2) / FOCAL * z, (v - (h - 1) / 2) / FOCAL * z, z], axis=-1)
    return points.astype(np.float32), z


def _scared_keyframe(folder: Path, w: int = 64, h: int = 48) -> tuple[np.ndarray, np.ndarray]:
    folder.mkdir(parents=True)
    _write_scared_calibration(folder / "endoscope_calibration.yaml", w, h)
    rng = np.random.default_rng(2)
    left = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 1.5)
    cv2.imwrite(str(folder / "Left_Image.png"), left)
    cv2.imwrite(str(folder / "Right_Image.png"), left)
    points, z = _plane_points(w, h)
    points[0, 0] = np.nan
    write_float_rgb_tiff(folder / "left_depth_map.tiff", points)
    return left, z


def test_scared_keyframe_projects_the_points_to_rectified_disparity(tmp_path):
    left_bgr, z = _scared_keyframe(tmp_path / "dataset_1" / "keyframe_1")
    ds = SCAREDKeyframeDataset(tmp_path)
    assert len(ds) == 1
    s = ds.sample(0)
    from rresm_infer.calibration import StereoCalibration
    from rresm_infer.rectification import StereoRectifier

    rectifier = StereoRectifier(StereoCalibration.from_file(tmp_path / "dataset_1" / "keyframe_1" /
                                                            "endoscope_calibration.yaml"), (64, 48), alpha=0.0)
    f, b = rectifier.focal_px, rectifier.baseline_mm
    # Ideal, parallel cameras: rectification keeps the rays, so each pixel's disparity is f b / Z of the point it
    # sees, up to the half-pixel rounding of where the point lands (the plane's Z changes 0.1 % per pixel).
    known = s.disparity > 0
    assert known.mean() > 0.6
    cx, cy = rectifier.P1[0, 2], rectifier.P1[1, 2]
    ys, xs = np.nonzero(known)
    # Z of the plane along the rectified ray through each pixel (R1 = I for parallel cameras).
    np.testing.assert_allclose(rectifier.R1, np.eye(3), atol=1e-9)
    u0 = (xs - cx) / f * FOCAL + (64 - 1) / 2
    v0 = (ys - cy) / f * FOCAL + (48 - 1) / 2
    plane_z = 50.0 + 0.2 * u0 + 0.1 * v0
    np.testing.assert_allclose(s.disparity[ys, xs], f * b / plane_z, rtol=3e-3)
    rect_left, _ = rectifier.rectify(left_bgr, left_bgr)
    np.testing.assert_allclose(s.left * 255, rect_left[..., ::-1], atol=1e-3)
    assert not s.occlusion.any()
    _check_item(ds[0], (48, 64))


def test_scared_points_channel_order_is_x_y_z(tmp_path):
    values = np.zeros((2, 3, 3), np.float32)
    values[..., 0], values[..., 1], values[..., 2] = 1.0, 2.0, 3.0
    write_float_rgb_tiff(tmp_path / "p.tiff", values)
    np.testing.assert_array_equal(datasets.read_scared_points(tmp_path / "p.tiff")[1, 2], [1.0, 2.0, 3.0])


def test_scared_video_frames_and_optional_points(tmp_path):
    w, h = 64, 48
    kf = tmp_path / "keyframe_2"
    left_bgr, _ = _scared_keyframe(kf, w, h)
    (kf / "data" / "scene_points").mkdir(parents=True)
    layout = SCAREDLayout(video="data/rgb.avi")  # FFV1 in AVI: lossless, so frames compare exactly
    writer = cv2.VideoWriter(str(kf / "data" / "rgb.avi"), cv2.VideoWriter_fourcc(*"FFV1"), 10, (w, 2 * h))
    frames = [left_bgr, left_bgr[::-1].copy()]
    for frame in frames:
        writer.write(np.concatenate([frame, frame], axis=0))
    writer.release()
    points, _ = _plane_points(w, h)
    write_float_rgb_tiff(kf / "data" / "scene_points" / "scene_points000000.tiff", points)
    ds = SCAREDVideoDataset(tmp_path, layout=layout)
    assert len(ds) == 2
    first, second = ds.sample(0), ds.sample(1)
    keyframe = SCAREDKeyframeDataset(kf).sample(0)
    np.testing.assert_allclose(first.left, keyframe.left, atol=1e-6)
    np.testing.assert_allclose(first.disparity[1:, 1:], keyframe.disparity[1:, 1:], rtol=1e-6)
    assert (first.disparity > 0).mean() > 0.6
    assert (second.disparity == 0).all()  # no points file for frame 1: no ground truth
    np.testing.assert_allclose(np.flip(second.left, 0).mean(), first.left.mean(), atol=0.02)


def test_build_dataset_mixes_sources(tmp_path):
    synthetic.main(["--out", str(tmp_path), "--count", "2", "--height", "40", "--width", "56", "--focal", "400"])
    train = build_dataset(f"synthetic:3, folder:{tmp_path}*2", crop=(32, 48), seed=1, train=True)
    assert len(train) == 3 + 2 * 2
    for i in (0, 3, 6):
        _check_item(train[i], (32, 48))
    torch.manual_seed(0)
    a = train[4]
    torch.manual_seed(0)
    b = train[4]
    assert torch.equal(a["left"], b["left"])  # reproducible from torch's RNG state...
    c = train[4]
    assert not torch.equal(a["left"], c["left"])  # ...and fresh on the next call (next epoch)

    val = build_dataset("synthetic-val:2", crop=(32, 48), seed=1, train=False)
    assert torch.equal(val[1]["left"], val[1]["left"])
    plain = build_dataset("synthetic:2", crop=(32, 48), seed=1, train=False)
    assert not torch.equal(val[0]["disparity"], plain[0]["disparity"])  # held-out scenes
    full = build_dataset(f"folder:{tmp_path}", train=False)
    _check_item(full[0], (40, 56))
    with pytest.raises(ValueError, match="unknown data source"):
        build_dataset("middlebury:/x")
    with pytest.raises(ValueError, match="kind:argument"):
        build_dataset("synthetic")


def test_synthetic_spec_with_a_focal_range():
    wide = build_dataset("synthetic:4@130-260", crop=(32, 48), seed=1, train=False)
    focals = [wide.source.scene(i)[1] for i in range(4)]
    assert all(130 <= f <= 260 for f in focals)
    with pytest.raises(ValueError, match="focal range"):
        build_dataset("synthetic:4@300-200", crop=(32, 48))


def test_endoscopic_spec_renders_the_endoscopic_look_from_other_scenes():
    from export.synthetic import ENDOSCOPIC, render_pair
    endo = build_dataset("endoscopic:2@300-400", crop=(32, 48), seed=1, train=False)
    plain = build_dataset("synthetic:2@300-400", crop=(32, 48), seed=1, train=False)
    scene_seed, focal = endo.source.scene(1)
    assert 300 <= focal <= 400 and scene_seed != plain.source.scene(1)[0]
    pair = render_pair(scene_seed, 32, 48, focal, look=ENDOSCOPIC)
    np.testing.assert_allclose(endo[1]["left"].permute(1, 2, 0).numpy(), pair.left / 255.0, atol=1e-6)
    val = build_dataset("endoscopic-val:2", crop=(32, 48), seed=1, train=False)
    assert val.source.scene(0)[0] not in (endo.source.scene(0)[0], plain.source.scene(0)[0])


@pytest.mark.parametrize("kind", ["sutured", "crowded"])
def test_look_spec_renders_its_look_from_scenes_of_its_own(kind):
    from export.synthetic import LOOKS, render_pair
    data = build_dataset(f"{kind}:2@300-400", crop=(32, 48), seed=1, train=False)
    others = [build_dataset(f"{k}:2@300-400", crop=(32, 48), seed=1, train=False).source.scene(1)[0]
              for k in ("synthetic", "endoscopic", "sutured", "crowded") if k != kind]
    scene_seed, focal = data.source.scene(1)
    assert 300 <= focal <= 400 and scene_seed not in others
    pair = render_pair(scene_seed, 32, 48, focal, look=LOOKS[kind])
    np.testing.assert_allclose(data[1]["left"].permute(1, 2, 0).numpy(), pair.left / 255.0, atol=1e-6)
    val = build_dataset(f"{kind}-val:2", crop=(32, 48), seed=1, train=False)
    assert val.source.scene(0)[0] != data.source.scene(0)[0]
