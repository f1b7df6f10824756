"""Evaluation core with plain-function predictors, data discovery, result files and the rresm-eval CLI."""
from __future__ import annotations

import csv
import json
import math
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rresm_infer.errors import ImageError, InferenceError
from rresm_infer.evaluation.evaluate import (
    StereoSample,
    depth_png_scales,
    evaluate_keyframes,
    evaluate_pairs,
    evaluate_sequences,
    find_keyframes,
    find_pairs,
    find_sequences,
    format_table,
    keyframe_predictors,
    load_keyframe,
    load_sample,
    main,
    method_label,
    read_gt_depth,
    rows_to_csv,
    scaled_sample,
    select_pairs,
    sgbm_predictors,
    summarize,
    summarize_keyframes,
    summarize_sequences,
    write_results,
)
from rresm_infer.formats import write_pfm, write_uint16_png

SHIFT = 10  # px, the constant disparity of the synthetic pairs


def shifted_pair(seed: int = 0, height: int = 48, width: int = 160) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random texture seen with constant disparity SHIFT: right(x - SHIFT) = left(x). Returns BGR left, right, GT."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (height, width + SHIFT, 3), dtype=np.uint8), (3, 3), 0)
    left, right = texture[:, :-SHIFT].copy(), texture[:, SHIFT:].copy()
    return left, right, np.full((height, width), float(SHIFT), np.float32)


def visible(shape: tuple[int, int]) -> np.ndarray:
    """Non-occluded mask of a shifted pair: the leftmost SHIFT columns have no match in the right image."""
    mask = np.ones(shape, bool)
    mask[:, :SHIFT] = False
    return mask


def sample(seed: int = 0, with_mask: bool = True) -> StereoSample:
    left, right, gt = shifted_pair(seed)
    return StereoSample(f"pair{seed}", left, right, gt, visible(gt.shape) if with_mask else None)


def write_plain_layout(root: Path, n: int, occlusion: bool = True, gt: bool = True) -> Path:
    for sub in ("left", "right", "disparity", "occlusion"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        left, right, disp = shifted_pair(i)
        cv2.imwrite(str(root / "left" / f"{i:03d}.png"), left)
        cv2.imwrite(str(root / "right" / f"{i:03d}.png"), right)
        if gt:
            write_uint16_png(root / "disparity" / f"{i:03d}.png", disp)
        if occlusion:
            occluded = np.where(visible(disp.shape), 0, 255).astype(np.uint8)
            cv2.imwrite(str(root / "occlusion" / f"{i:03d}.png"), occluded)
    return root


def write_middlebury_scene(scene: Path, seed: int = 0) -> Path:
    scene.mkdir(parents=True)
    left, right, disp = shifted_pair(seed)
    cv2.imwrite(str(scene / "im0.png"), left)
    cv2.imwrite(str(scene / "im1.png"), right)
    write_pfm(scene / "disp0GT.pfm", disp)
    cv2.imwrite(str(scene / "mask0nocc.png"), np.where(visible(disp.shape), 255, 128).astype(np.uint8))
    return scene


def test_ground_truth_predictor_scores_zero():
    s = sample()
    rows = evaluate_pairs([s], {"oracle": lambda left, right: s.gt})
    (row,) = rows
    assert (row["pair"], row["method"]) == ("pair0", "oracle")
    assert row["epe"] == 0.0 and row["bad1"] == 0.0 and row["d1"] == 0.0 and row["coverage"] == 1.0
    assert row["noc_epe"] == 0.0 and row["noc_n_gt"] == s.gt.size - SHIFT * s.gt.shape[0]
    assert row["seconds"] >= 0.0


def test_missing_mask_gives_nan_noc_columns():
    s = sample(with_mask=False)
    (row,) = evaluate_pairs([s], {"constant": lambda left, right: np.full(s.gt.shape, SHIFT + 1.0)})
    assert row["epe"] == pytest.approx(1.0) and row["bad1"] == 0.0
    assert math.isnan(row["noc_epe"])


def test_sgbm_recovers_the_shift_of_a_synthetic_pair():
    rows = evaluate_pairs([sample(0), sample(1)], sgbm_predictors())
    assert [(r["pair"], r["method"]) for r in rows] == [
        ("pair0", "sgbm_filled"), ("pair0", "sgbm_raw"), ("pair1", "sgbm_filled"), ("pair1", "sgbm_raw"),
    ]
    filled = [r for r in rows if r["method"] == "sgbm_filled"]
    raw = [r for r in rows if r["method"] == "sgbm_raw"]
    assert all(r["noc_epe_valid"] < 0.05 for r in rows)
    assert all(r["coverage"] == 1.0 and r["noc_bad1"] < 0.5 for r in filled)
    assert all(r["noc_coverage"] > 0.9 for r in raw)


def test_wrong_sized_prediction_is_an_error():
    with pytest.raises(InferenceError):
        evaluate_pairs([sample()], {"bad": lambda left, right: np.zeros((4, 4), np.float32)})


def test_summarize_means_per_method_skipping_nan():
    rows = [
        {"pair": "a", "method": "m", "seconds": 1.0, "epe": 1.0, "noc_epe": math.nan},
        {"pair": "b", "method": "m", "seconds": 3.0, "epe": 2.0, "noc_epe": 4.0},
        {"pair": "a", "method": "n", "seconds": 1.0, "epe": 5.0, "noc_epe": math.nan},
    ]
    summary = summarize(rows)
    assert summary["m"] == {"pairs": 2, "seconds": 2.0, "epe": 1.5, "noc_epe": 4.0}
    assert summary["n"]["pairs"] == 1 and math.isnan(summary["n"]["noc_epe"])
    assert list(csv.DictReader(rows_to_csv(rows).splitlines()))[0]["noc_epe"] == ""


def test_find_pairs_in_each_layout(tmp_path):
    plain = find_pairs(write_plain_layout(tmp_path / "plain", 2))
    assert [p.name for p in plain] == ["000", "001"] and all(p.mask is not None for p in plain)
    assert [p.name for p in find_pairs(write_middlebury_scene(tmp_path / "scenes" / "Toy"))] == ["Toy"]
    write_middlebury_scene(tmp_path / "scenes" / "Other", seed=1)
    assert [p.name for p in find_pairs(tmp_path / "scenes")] == ["Other", "Toy"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(ImageError, match="not an evaluation set"):
        find_pairs(tmp_path / "empty")
    with pytest.raises(ImageError, match="no such folder"):
        find_pairs(tmp_path / "missing")


def test_both_mask_conventions_load_to_the_same_nonoccluded_mask(tmp_path):
    plain = load_sample(find_pairs(write_plain_layout(tmp_path / "plain", 1))[0])  # 255 = occluded
    midd = load_sample(find_pairs(write_middlebury_scene(tmp_path / "Toy"))[0])  # 255 = non-occluded
    np.testing.assert_array_equal(plain.nonoccluded, visible(plain.gt.shape))
    np.testing.assert_array_equal(midd.nonoccluded, plain.nonoccluded)
    np.testing.assert_allclose(midd.gt, plain.gt)


def test_select_pairs_needs_gt_and_applies_limit(tmp_path):
    assert len(select_pairs(write_plain_layout(tmp_path / "a", 3), limit=2)) == 2
    with pytest.raises(ImageError, match="ground-truth"):
        select_pairs(write_plain_layout(tmp_path / "b", 1, gt=False))


def test_size_mismatch_is_reported(tmp_path):
    root = write_plain_layout(tmp_path / "plain", 1)
    write_uint16_png(root / "disparity" / "000.png", np.ones((8, 8), np.float32))
    with pytest.raises(ImageError, match="differs from the left image"):
        load_sample(find_pairs(root)[0])


def test_result_files(tmp_path):
    rows = evaluate_pairs([sample(0), sample(1)], {"oracle": lambda left, right: np.full((48, 160), 10.0)})
    summary = summarize(rows)
    write_results(tmp_path / "out", rows, {"methods": summary})
    with open(tmp_path / "out" / "per_pair.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["pair"] for r in table] == ["pair0", "pair1"] and float(table[0]["epe"]) == 0.0
    document = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert document["methods"]["oracle"]["pairs"] == 2 and document["methods"]["oracle"]["epe"] == 0.0
    assert "oracle" in format_table(summary)


def test_cli_bad_data_is_one_line_and_exit_2(tmp_path):
    (tmp_path / "empty").mkdir()
    result = CliRunner().invoke(main, [str(tmp_path / "empty"), "--model", str(tmp_path / "none.onnx")])
    assert result.exit_code == 2
    assert len(result.output.strip().splitlines()) == 1 and "not an evaluation set" in result.output
    assert result.stderr.startswith(f"rresm-eval: error: {tmp_path / 'empty'}: ")


def test_cli_end_to_end_on_a_plain_layout(tmp_path, constant_model):
    # The toy model answers 10 px everywhere, which is exactly the synthetic pairs' disparity.
    data = write_plain_layout(tmp_path / "data", 3)
    out = tmp_path / "out"
    result = CliRunner().invoke(
        main, [str(data), "--model", str(constant_model), "--limit", "2", "--out", str(out), "--provider", "cpu"]
    )
    assert result.exit_code == 0, result.output
    with open(out / "per_pair.csv") as f:
        table = list(csv.DictReader(f))
    assert [(r["pair"], r["method"]) for r in table] == [
        (p, m) for p in ("000", "001") for m in ("model", "sgbm_filled", "sgbm_raw")
    ]
    summary = json.loads((out / "summary.json").read_text())
    model = summary["methods"]["model"]
    assert model["pairs"] == 2 and model["epe"] == 0.0 and model["noc_d1"] == 0.0 and model["coverage"] == 1.0
    assert summary["methods"]["sgbm_filled"]["noc_epe"] < 0.05
    assert summary["sgbm"]["num_disparities"] == 192
    assert "sgbm_raw" in result.output


def test_cli_target_disparity_reaches_the_model(tmp_path, constant_model):
    """The toy model's 10 px are the pairs' truth at 160 x 48; with a target of 13 px it runs again at 1.3x
    (208 x 62), where its 10 network px come back as 10 * 160 / 208: the EPE is exactly the difference."""
    data = write_plain_layout(tmp_path / "data", 1)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, [str(data), "--model", str(constant_model), "--out", str(out),
                                       "--provider", "cpu", "--target-disparity", "13"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["target_disparity"] == 13.0
    assert summary["methods"]["model"]["epe"] == pytest.approx(10.0 - 10.0 * 160 / 208, abs=1e-4)


def test_cli_missing_model_is_one_line_and_exit_2(tmp_path):
    data = write_plain_layout(tmp_path / "data", 1)
    result = CliRunner().invoke(main, [str(data), "--model", str(tmp_path / "missing.onnx")])
    assert result.exit_code == 2
    assert len(result.output.strip().splitlines()) == 1 and "missing.onnx" in result.output
    assert result.stderr.startswith(f"rresm-eval: error: {tmp_path / 'missing.onnx'}: ")


MOTORCYCLE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "middlebury2014_motorcycle_Q"


@pytest.mark.skipif(not MOTORCYCLE.is_dir(), reason=f"shared test data not found at {MOTORCYCLE}")
def test_cli_on_the_middlebury_scene(tmp_path, constant_model):
    # Odd 741 x 497 size goes through the model's padding; SGBM numbers are the real ones (see test_baseline).
    out = tmp_path / "out"
    result = CliRunner().invoke(main, [str(MOTORCYCLE), "--model", str(constant_model), "--out", str(out)])
    assert result.exit_code == 0, result.output
    methods = json.loads((out / "summary.json").read_text())["methods"]
    assert methods["sgbm_raw"]["noc_epe_valid"] == pytest.approx(0.65, abs=0.08)
    assert methods["sgbm_filled"]["noc_epe"] < 1.0 and methods["sgbm_filled"]["coverage"] == 1.0
    assert methods["model"]["pairs"] == 1 and methods["model"]["epe"] > 10  # a constant 10 px is far off (9..63)


# --- SCARED keyframes: raw pair + calibration + GT 3-D image, scored as depth (mm) on the original left grid

F_PX = 60.0  # focal length of the toy keyframes (px); no distortion, R = I: rectification is the identity


def write_xyz_tiff(path: Path, xyz: np.ndarray) -> None:
    """An uncompressed little-endian float32 TIFF with 3 samples per pixel in array order (X, Y, Z): the layout of
    SCARED's left_depth_map.tiff. Written by hand so that the reader's channel order is checked against the file,
    not against OpenCV's own writer."""
    data = np.ascontiguousarray(xyz, dtype="<f4")
    h, w, _ = data.shape
    payload = data.tobytes()
    bits_at, format_at = 8 + len(payload), 8 + len(payload) + 6
    ifd_at = format_at + 6
    # (tag, type 3 = SHORT / 4 = LONG, count, value or offset)
    tags = [(256, 4, 1, w), (257, 4, 1, h), (258, 3, 3, bits_at), (259, 3, 1, 1), (262, 3, 1, 2), (273, 4, 1, 8),
            (277, 3, 1, 3), (278, 4, 1, h), (279, 4, 1, len(payload)), (284, 3, 1, 1), (339, 3, 3, format_at)]
    ifd = struct.pack("<H", len(tags))
    for tag, kind, count, value in tags:
        inline_short = kind == 3 and count == 1
        ifd += struct.pack("<HHIHH" if inline_short else "<HHII", tag, kind, count, *((value, 0) if inline_short
                                                                                     else (value,)))
    ifd += struct.pack("<I", 0)
    path.write_bytes(b"II*\0" + struct.pack("<I", ifd_at) + payload + struct.pack("<3H", 32, 32, 32)
                     + struct.pack("<3H", 3, 3, 3) + ifd)


def write_scared_calibration(path: Path, baseline_mm: float, width: int = 160, height: int = 48) -> None:
    """SCARED's endoscope_calibration.yaml keys (M1 D1 M2 D2 R T) for two equal, undistorted, parallel cameras."""
    K = np.array([[F_PX, 0, (width - 1) / 2], [0, F_PX, (height - 1) / 2], [0, 0, 1]])
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in (("M1", K), ("D1", np.zeros((1, 5))), ("M2", K), ("D2", np.zeros((1, 5))), ("R", np.eye(3)),
                       ("T", np.array([[-baseline_mm], [0.0], [0.0]]))):
        fs.write(key, value)
    fs.release()


def write_scared_keyframe(folder: Path, seed: int, z_mm: float, baseline_mm: float, known: np.ndarray,
                          gt_format: str = "tiff") -> Path:
    """A keyframe whose scene has disparity SHIFT everywhere and GT Z = ``z_mm`` where ``known`` (else NaN / 0).

    X and Y are set far from Z so that reading the wrong channel of the 3-D image cannot go unnoticed.
    """
    folder.mkdir(parents=True)
    left, right, _ = shifted_pair(seed)
    cv2.imwrite(str(folder / "Left_Image.png"), left)
    cv2.imwrite(str(folder / "Right_Image.png"), right)
    write_scared_calibration(folder / "endoscope_calibration.yaml", baseline_mm)
    z = np.where(known, z_mm, np.nan).astype(np.float32)
    if gt_format == "png":
        write_uint16_png(folder / "left_depth_map.png", z)
    else:
        xyz = np.stack([np.where(known, 1000.0, np.nan), np.where(known, -500.0, np.nan), z], axis=-1)
        write_xyz_tiff(folder / "left_depth_map.tiff", xyz)
    return folder


@pytest.fixture
def scared_root(tmp_path) -> Path:
    """Three keyframes; with the toy model's constant 10 px disparity, f = 60 px and no rectification:

    - dataset_1/keyframe_1: B = 4 mm -> Z_pred = 60 * 4 / 10 = 24 mm; GT 30 mm on rows 12..47 (75 % coverage). The
      10 leftmost columns have no match (x - d < 0), so no prediction: each costs the full 30 mm. MAE = (10 * 30 +
      150 * |24 - 30|) / 160 = 7.5 mm.
    - dataset_1/keyframe_2 (GT as the toolkit's uint16 PNG): B = 5 mm -> Z_pred = 30 mm against GT 20 mm everywhere:
      MAE = (10 * 20 + 150 * 10) / 160 = 10.625 mm. A run that kept keyframe 1's calibration would give 5.0 mm.
    - dataset_2/keyframe_1: GT on 100 of 7680 pixels (1.3 % < 10 %): skipped.

    SCARED MAE = (7.5 + 10.625) / 2 = 9.0625 mm.
    """
    root = tmp_path / "scared"
    rows = np.zeros((48, 160), bool)
    rows[12:] = True
    sparse = np.zeros((48, 160), bool)
    sparse[20, 30:130] = True
    write_scared_keyframe(root / "dataset_1" / "keyframe_1", 0, 30.0, 4.0, rows)
    write_scared_keyframe(root / "dataset_1" / "keyframe_2", 1, 20.0, 5.0, np.ones((48, 160), bool), "png")
    write_scared_keyframe(root / "dataset_2" / "keyframe_1", 2, 30.0, 4.0, sparse)
    return root


def test_find_keyframes_in_both_layouts(scared_root, tmp_path):
    names = [k.name for k in find_keyframes(scared_root)]
    assert names == ["dataset_1/keyframe_1", "dataset_1/keyframe_2", "dataset_2/keyframe_1"]
    (one,) = find_keyframes(scared_root / "dataset_1" / "keyframe_2")
    assert one.name == "keyframe_2" and one.gt.name == "left_depth_map.png"
    assert find_keyframes(write_plain_layout(tmp_path / "plain", 1)) == []
    (scared_root / "dataset_2" / "keyframe_1" / "endoscope_calibration.yaml").unlink()
    with pytest.raises(ImageError, match="without endoscope_calibration.yaml"):
        find_keyframes(scared_root)


def test_gt_depth_is_the_z_of_the_3d_image(scared_root):
    z = read_gt_depth(scared_root / "dataset_1" / "keyframe_1" / "left_depth_map.tiff")
    assert z.shape == (48, 160) and np.isnan(z[:12]).all() and (z[12:] == 30.0).all()
    png = read_gt_depth(scared_root / "dataset_1" / "keyframe_2" / "left_depth_map.png")
    assert (png == 20.0).all()


def test_toolkit_keyframe_pngs_at_mm_x_128(tmp_path):
    """The SCARED toolkit's keyframe script writes mm x 128: 100 mm is 12800, which x 256 would read as 50 mm."""
    write_uint16_png(tmp_path / "d.png", np.full((4, 6), 100.0, np.float32), scale=128)
    assert (read_gt_depth(tmp_path / "d.png", 128) == 100.0).all()
    assert (read_gt_depth(tmp_path / "d.png") == 50.0).all()


def test_scared_mae_of_the_toy_model_is_the_hand_computed_one(scared_root, constant_model):
    samples = [load_keyframe(k) for k in find_keyframes(scared_root)]
    rows = evaluate_keyframes(samples, keyframe_predictors(constant_model, "cpu"))
    model = {r["pair"]: r for r in rows if r["method"] == "model"}
    assert model["dataset_1/keyframe_1"]["depth_mae_mm"] == pytest.approx(7.5, abs=1e-4)
    assert model["dataset_1/keyframe_1"]["coverage"] == pytest.approx(150 / 160)
    assert model["dataset_1/keyframe_1"]["gt_coverage"] == pytest.approx(0.75)
    assert model["dataset_1/keyframe_2"]["depth_mae_mm"] == pytest.approx(10.625, abs=1e-4)
    assert math.isnan(model["dataset_2/keyframe_1"]["depth_mae_mm"])
    summary = summarize_keyframes(rows)
    assert summary["model"]["depth_mae_mm"] == pytest.approx(9.0625, abs=1e-4)
    assert summary["model"]["scored"] == 2 and summary["model"]["pairs"] == 3
    # SGBM finds the same 10 px through the same rectify/depth path, so it lands on (nearly) the same numbers.
    assert summary["sgbm_filled"]["depth_mae_mm"] == pytest.approx(9.0625, abs=0.5)


def test_missing_depth_counts_as_error_not_as_skipped(scared_root):
    (sample,) = [load_keyframe(k) for k in find_keyframes(scared_root / "dataset_1" / "keyframe_2")]
    rows = evaluate_keyframes([sample], lambda calibration: {"none": lambda l, r: np.full((48, 160), np.nan)})
    assert rows[0]["depth_mae_mm"] == pytest.approx(20.0) and rows[0]["coverage"] == 0.0


def test_cli_on_scared_keyframes(scared_root, constant_model, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(main, [str(scared_root), "--model", str(constant_model), "--out", str(out),
                                       "--provider", "cpu"])
    assert result.exit_code == 0, result.output
    with open(out / "per_pair.csv") as f:
        table = list(csv.DictReader(f))
    assert [(r["pair"], r["method"]) for r in table][:3] == [
        ("dataset_1/keyframe_1", m) for m in ("model", "sgbm_filled", "sgbm_raw")]
    assert len(table) == 9 and table[-3]["depth_mae_mm"] == ""  # skipped keyframe: empty cell
    assert float(table[0]["depth_mae_mm"]) == pytest.approx(7.5, abs=1e-3)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["kind"] == "scared" and summary["alpha"] == -1.0
    assert summary["methods"]["model"]["depth_mae_mm"] == pytest.approx(9.0625, abs=1e-4)
    assert "MAE mm" in result.output and "sgbm_filled" in result.output


# --- SCARED sequences: every frame with GT of a keyframe's interpolated sequence (the toolkit's and papers' protocol)


def write_sequence(folder: Path, frames: list[tuple[int, np.ndarray]], baseline_mm: float | None) -> Path:
    """left/ right/ depthmap/ frames 000000, 000001, ... of the toy scene (disparity SHIFT), GT Z as the toolkit's
    uint16 PNG at mm x 128 (0 = unknown); the calibration beside them unless ``baseline_mm`` is None (already
    there: a keyframe folder the toolkit extracted into)."""
    for side in ("left", "right", "depthmap"):
        (folder / side).mkdir(parents=True, exist_ok=True)
    if baseline_mm is not None:
        write_scared_calibration(folder / "endoscope_calibration.yaml", baseline_mm)
    for i, (seed, z) in enumerate(frames):
        left, right, _ = shifted_pair(seed)
        cv2.imwrite(str(folder / "left" / f"{i:06d}.png"), left)
        cv2.imwrite(str(folder / "right" / f"{i:06d}.png"), right)
        write_uint16_png(folder / "depthmap" / f"{i:06d}.png", z, scale=128)
    return folder


@pytest.fixture
def sequence_root(tmp_path) -> Path:
    """Three keyframes; the toy model answers Z = 60 * B / 10 mm, and the 10 leftmost columns (no match) cost the
    full GT each (see scared_root):

    - dataset_8/keyframe_1 (B = 4 mm, Z_pred 24 mm; a release keyframe folder the toolkit extracted its sequence
      into, so it holds Left_Image.png and its tiff too): frame 0 GT 30 mm on rows 12..47 -> (10 * 30 + 150 * 6) /
      160 = 7.5 mm; frame 1 GT 24 mm everywhere -> 10 * 24 / 160 = 1.5 mm; frame 2 GT on 100 px (1.3 %): skipped.
      Keyframe mean (7.5 + 1.5) / 2 = 4.5 mm. A left/right frame 3 without a depth map is not part of the GT sequence.
    - dataset_8/keyframe_2 (B = 5 mm, Z_pred 30 mm), sequence only: one frame, GT 20 mm -> (10 * 20 + 150 * 10) / 160
      = 10.625 mm.
    - dataset_9/keyframe_5 (B = 4 mm), keyframe files only (as keyframe 5 of each dataset, a single frame): GT 30 mm
      on rows 12..47 -> 7.5 mm.

    Sequence mean = (4.5 + 10.625 + 7.5) / 3 = 7.541667 mm over 4 frames (the frames pooled would give
    (7.5 + 1.5 + 10.625 + 7.5) / 4 = 6.78125); keyframe protocol = (7.5 + 7.5) / 2 = 7.5 mm over keyframe_1 and _5.
    """
    root = tmp_path / "sequences"
    rows = np.zeros((48, 160), bool)
    rows[12:] = True
    sparse = np.zeros((48, 160), bool)
    sparse[20, 30:130] = True
    kf1 = write_scared_keyframe(root / "dataset_8" / "keyframe_1", 0, 30.0, 4.0, rows)
    nan = np.float32(np.nan)
    frames = [(0, np.where(rows, 30.0, nan)), (3, np.full((48, 160), 24.0)), (4, np.where(sparse, 30.0, nan))]
    write_sequence(kf1, frames, None)
    extra_left, extra_right, _ = shifted_pair(5)
    cv2.imwrite(str(kf1 / "left" / "000003.png"), extra_left)
    cv2.imwrite(str(kf1 / "right" / "000003.png"), extra_right)
    write_sequence(root / "dataset_8" / "keyframe_2", [(1, np.full((48, 160), 20.0))], 5.0)
    write_scared_keyframe(root / "dataset_9" / "keyframe_5", 2, 30.0, 4.0, rows)
    return root


def test_find_sequences_pairs_frames_by_name_and_keeps_a_single_keyframe(sequence_root, tmp_path):
    sequences = find_sequences(sequence_root)
    assert [s.name for s in sequences] == ["dataset_8/keyframe_1", "dataset_8/keyframe_2", "dataset_9/keyframe_5"]
    assert [f.name for f in sequences[0].frames] == ["000000", "000001", "000002"]
    assert [f.sequence for f in sequences[0].frames] == [True] * 3
    (single,) = sequences[2].frames
    assert single.gt.name == "left_depth_map.tiff" and not single.sequence
    (one,) = find_sequences(sequence_root / "dataset_8" / "keyframe_2")
    assert one.name == "keyframe_2" and one.calibration.name == "endoscope_calibration.yaml"
    assert find_sequences(sequence_root / "dataset_9") == []  # keyframes only: the keyframe protocol's data


def test_sequence_mean_is_the_hand_computed_one(sequence_root, constant_model):
    rows = evaluate_sequences(find_sequences(sequence_root), keyframe_predictors(constant_model, "cpu"))
    model = [r for r in rows if r["method"] == "model"]
    assert [(r["pair"], r["frame"]) for r in model] == [
        ("dataset_8/keyframe_1", "000000"), ("dataset_8/keyframe_1", "000001"), ("dataset_8/keyframe_1", "000002"),
        ("dataset_8/keyframe_2", "000000"), ("dataset_9/keyframe_5", "Left_Image")]
    maes = [r["depth_mae_mm"] for r in model]
    assert maes[0] == pytest.approx(7.5, abs=1e-4) and maes[1] == pytest.approx(1.5, abs=1e-4)
    assert math.isnan(maes[2]) and math.isnan(model[2]["seconds"])  # skipped: not run
    assert model[2]["gt_coverage"] == pytest.approx(100 / 7680)
    assert maes[3] == pytest.approx(10.625, abs=1e-4) and maes[4] == pytest.approx(7.5, abs=1e-4)
    keyframes, summary = summarize_sequences(rows)
    assert summary["model"]["keyframe_mae_mm"] == pytest.approx(
        {"dataset_8/keyframe_1": 4.5, "dataset_8/keyframe_2": 10.625, "dataset_9/keyframe_5": 7.5}, abs=1e-4)
    assert summary["model"]["depth_mae_mm"] == pytest.approx((4.5 + 10.625 + 7.5) / 3, abs=1e-4)
    assert summary["model"]["depth_mae_mm"] != pytest.approx(6.78125, abs=0.1)  # not the pooled frame mean
    assert (summary["model"]["pairs"], summary["model"]["scored"]) == (3, 3)
    assert (summary["model"]["frames"], summary["model"]["skipped"]) == (4, 1)
    first = next(r for r in keyframes if r["pair"] == "dataset_8/keyframe_1" and r["method"] == "model")
    assert (first["frames"], first["skipped"]) == (2, 1)
    assert first["coverage"] == pytest.approx((150 / 160 + 150 / 160) / 2)


def test_frame_step_and_a_keyframe_with_no_scored_frame(sequence_root):
    truth = {"truth": lambda left, right: np.full(left.shape[:2], 24.0)}  # Z 24 mm on every pixel
    (seq,) = find_sequences(sequence_root / "dataset_8" / "keyframe_1")
    rows = evaluate_sequences([seq], lambda calibration: truth, frame_step=2)
    assert [r["frame"] for r in rows] == ["000000", "000002"]
    assert rows[0]["depth_mae_mm"] == pytest.approx(6.0)  # |24 - 30| on rows 12..47, no column missing
    assert math.isnan(rows[1]["depth_mae_mm"])
    assert [r["frame"] for r in evaluate_sequences([seq], lambda calibration: truth, frame_step=3)] == ["000000"]
    _, summary = summarize_sequences(rows[1:])  # the skipped frame alone: the keyframe is not scored
    assert math.isnan(summary["truth"]["depth_mae_mm"]) and summary["truth"]["scored"] == 0
    assert summary["truth"]["skipped"] == 1


def test_sequence_pngs_read_at_mm_x_128_unless_told(sequence_root):
    assert depth_png_scales("auto") == {"sequence": 128.0, "keyframe": 256.0}
    assert depth_png_scales("256") == {"sequence": 256.0, "keyframe": 256.0}
    (seq,) = find_sequences(sequence_root / "dataset_8" / "keyframe_2")
    gt_reader = {"truth": lambda left, right: np.full(left.shape[:2], 20.0)}
    auto = evaluate_sequences([seq], lambda calibration: gt_reader)
    at_256 = evaluate_sequences([seq], lambda calibration: gt_reader, depth_png_scales("256"))
    assert auto[0]["depth_mae_mm"] == pytest.approx(0.0) and at_256[0]["depth_mae_mm"] == pytest.approx(10.0)


@pytest.mark.parametrize("break_it, needle", [
    (lambda kf: (kf / "right" / "000001.png").unlink(), "frame 000001 has GT depth but no right image"),
    (lambda kf: [p.unlink() for p in (kf / "right").iterdir()] and (kf / "right").rmdir(), "without right/"),
    (lambda kf: (kf / "endoscope_calibration.yaml").unlink(), "without endoscope_calibration.yaml or stereo_calib"),
])
def test_a_broken_sequence_is_named(tmp_path, break_it, needle):
    kf = write_sequence(tmp_path / "kf", [(0, np.full((48, 160), 20.0)), (1, np.full((48, 160), 20.0))], 4.0)
    break_it(kf)
    with pytest.raises(ImageError, match=needle):
        find_sequences(kf)


def test_cli_on_scared_sequences(sequence_root, constant_model, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(main, [str(sequence_root), "--model", str(constant_model), "--out", str(out),
                                       "--provider", "cpu"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["protocol"] == "sequence mean" and summary["depth_png_scale"] == {"sequence": 128.0,
                                                                                     "keyframe": 256.0}
    model = summary["methods"]["model"]
    assert model["depth_mae_mm"] == pytest.approx(22.625 / 3, abs=1e-4)
    assert (model["frames"], model["skipped"], model["pairs"]) == (4, 1, 3)
    with open(out / "per_frame.csv") as f:
        frames = list(csv.DictReader(f))
    assert len(frames) == 5 * 3 and frames[6]["depth_mae_mm"] == ""  # frame 000002 of keyframe 1, skipped
    with open(out / "per_pair.csv") as f:
        keyframes = list(csv.DictReader(f))
    assert [float(r["depth_mae_mm"]) for r in keyframes if r["method"] == "model"] == pytest.approx(
        [4.5, 10.625, 7.5], abs=1e-3)
    assert "protocol: sequence mean" in result.output and "dataset_8/keyframe_2" in result.output

    result = CliRunner().invoke(main, [str(sequence_root), "--model", str(constant_model), "--out", str(out),
                                       "--provider", "cpu", "--protocol", "keyframe"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["protocol"] == "keyframe" and summary["methods"]["model"]["pairs"] == 2
    assert summary["methods"]["model"]["depth_mae_mm"] == pytest.approx(7.5, abs=1e-4)
    assert "protocol: keyframe" in result.output

    result = CliRunner().invoke(main, [str(sequence_root), "--model", str(constant_model), "--out", str(out),
                                       "--provider", "cpu", "--frame-step", "2"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["protocol"] == "sequence mean, 1 frame in 2"
    # keyframe_1: frames 0 and 2 (skipped) -> 7.5; the others keep their one frame
    assert summary["methods"]["model"]["depth_mae_mm"] == pytest.approx((7.5 + 10.625 + 7.5) / 3, abs=1e-4)


def test_cli_sequence_protocol_without_a_sequence_is_one_line(scared_root, constant_model):
    result = CliRunner().invoke(main, [str(scared_root), "--model", str(constant_model), "--protocol", "sequence"])
    assert result.exit_code == 2
    assert result.stderr.strip().startswith("rresm-eval: error: ") and "no SCARED sequence" in result.stderr


def test_cli_help_states_the_cut_off_and_the_png_scales():
    text = CliRunner().invoke(main, ["--help"]).output
    assert "[default: 192.0; x>0]" in text and "[default: auto]" in text
    helps = {p.name: p.help for p in main.params}  # click re-wraps the printed text (and splits at hyphens)
    assert "192 is the cut-off of the STTR and SCARED evaluation scripts" in helps["max_disparity"]
    assert "--max-disparity inf" in helps["max_disparity"]
    assert "128 for a sequence's depthmap/ frames" in helps["depth_png_scale"]


def test_max_disparity_inf_scores_every_gt_pixel(tmp_path, constant_model):
    """KITTI/Middlebury score GT beyond 192 px too: a 250 px GT pixel counts only without the cut-off."""
    gt = np.full((48, 160), 10.0, np.float32)
    gt[:, :16] = 250.0  # 10 % of the pixels beyond the cut-off
    pair = StereoSample("wide", *shifted_pair(0)[:2], gt)
    constant = {"ten": lambda left, right: np.full(left.shape[:2], 10.0)}
    cut = evaluate_pairs([pair], constant)[0]
    none = evaluate_pairs([pair], constant, max_disparity=math.inf)[0]
    assert cut["epe"] == pytest.approx(0.0) and cut["n_gt"] == 144 * 48
    assert none["epe"] == pytest.approx(0.1 * 240.0) and none["n_gt"] == 160 * 48
    data = write_plain_layout(tmp_path / "data", 1)
    result = CliRunner().invoke(main, [str(data), "--model", str(constant_model), "--out", str(tmp_path / "o"),
                                       "--max-disparity", "inf"])
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["max_disparity"] == "none"


def test_cli_providers_alias_is_hidden(tmp_path, constant_model):
    data = write_plain_layout(tmp_path / "data", 1)
    result = CliRunner().invoke(main, [str(data), "--model", str(constant_model), "--out", str(tmp_path / "o"),
                                       "--providers", "cpu"])
    assert result.exit_code == 0, result.output
    help_text = CliRunner().invoke(main, ["--help"]).output
    assert "--provider " in help_text and "--providers" not in help_text


@pytest.mark.parametrize("args, needle", [
    (["--alpha", "2"], "--alpha"),
    (["--provider", "gpu"], "--provider"),
])
def test_cli_bad_option_is_one_line_naming_the_command(scared_root, constant_model, args, needle):
    result = CliRunner().invoke(main, [str(scared_root), "--model", str(constant_model), *args])
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("rresm-eval: error: ") and needle in lines[0], result.stderr


SCARED_D5K1 = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "scared_d5k1_toolkit_depth"


@pytest.mark.skipif(not SCARED_D5K1.is_dir(), reason=f"shared test data not found at {SCARED_D5K1}")
def test_cli_on_the_real_scared_keyframe(tmp_path, constant_model, caplog):
    """SCARED dataset 5 keyframe 1 (the toolkit's copy: depth PNG, and a rebuilt calibration that misfits the
    images by ~16 px vertically) laid out as a keyframe folder. The constant 10 px model answers Z ~ f B / 10 for
    every pixel, so its MAE follows from the GT file alone. SGBM cannot match rows that do not line up: it runs and
    is scored, and the misfit is reported (measured: sgbm_filled 571 mm, sgbm_raw 101 mm at 22 % coverage)."""
    kf = tmp_path / "data" / "dataset_5" / "keyframe_1"
    kf.mkdir(parents=True)
    for name, source in (("Left_Image.png", "left_51.png"), ("Right_Image.png", "right_51.png"),
                         ("endoscope_calibration.yaml", "endoscope_calibration_RECONSTRUCTED.yaml"),
                         ("left_depth_map.png", "left_depthmap_51.png")):
        (kf / name).symlink_to(SCARED_D5K1 / source)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, [str(tmp_path / "data"), "--model", str(constant_model), "--out", str(out),
                                       "--provider", "cpu", "--preset", "full"])
    assert result.exit_code == 0, result.output
    methods = json.loads((out / "summary.json").read_text())["methods"]
    assert methods["model"]["gt_coverage"] == pytest.approx(0.554, abs=0.005)  # its README: 55.4 % have GT
    gt = read_gt_depth(kf / "left_depth_map.png")
    from rresm_infer.calibration import StereoCalibration
    from rresm_infer.rectification import StereoRectifier

    rect = StereoRectifier(StereoCalibration.from_file(kf / "endoscope_calibration.yaml"), (1280, 1024))
    expected = float(np.nanmean(np.abs(rect.focal_px * rect.baseline_mm / 10 - gt)))  # ~ 468 - 65 mm
    assert methods["model"]["depth_mae_mm"] == pytest.approx(expected, rel=0.05)
    assert all(math.isfinite(methods[m]["depth_mae_mm"]) for m in ("sgbm_filled", "sgbm_raw"))
    assert "the calibration does not fit these images" in caplog.text


def test_scaled_sample_halves_the_images_and_the_disparities():
    s = sample(0)
    half = scaled_sample(s, 0.5)
    assert half.left.shape == (24, 80, 3) and half.right.shape == (24, 80, 3) and half.gt.shape == (24, 80)
    np.testing.assert_array_equal(half.gt, SHIFT / 2)
    assert half.nonoccluded.shape == (24, 80) and not half.nonoccluded[:, :SHIFT // 2].any()
    np.testing.assert_allclose(half.left.astype(float).mean(), s.left.astype(float).mean(), atol=1.0)
    assert scaled_sample(s, 1.0) is s


def test_scaled_gt_keeps_unknown_pixels_unknown():
    s = sample(0)
    gt = s.gt.copy()
    gt[:, :40] = np.inf  # Middlebury's unknown
    half = scaled_sample(StereoSample("x", s.left, s.right, gt), 0.5)
    assert np.isnan(half.gt[:, :20]).all() and (half.gt[:, 20:] == SHIFT / 2).all()


def test_rows_per_scale_and_their_labels():
    rows = evaluate_pairs([sample(0)], {"truth": lambda l, r: np.full(l.shape[:2], SHIFT * l.shape[1] / 160.0)},
                          scales=(1.0, 0.5))
    assert [(r["method"], r["scale"]) for r in rows] == [("truth", 1.0), ("truth", 0.5)]
    assert [method_label(r) for r in rows] == ["truth", "truth@0.5"]
    assert all(r["epe"] == 0.0 and r["epe_d8_16"] == 0.0 for r in rows[:1])
    assert rows[1]["epe_d0_8"] == 0.0 and math.isnan(rows[1]["epe_d8_16"])
    assert set(summarize(rows)) == {"truth", "truth@0.5"}


def write_named_pair(folder: Path, stems: tuple[str, str, str], disparity_suffix: str) -> Path:
    folder.mkdir(parents=True)
    left, right, disp = shifted_pair(1)
    cv2.imwrite(str(folder / f"{stems[0]}.png"), left)
    cv2.imwrite(str(folder / f"{stems[1]}.png"), right)
    if disparity_suffix == ".png":
        write_uint16_png(folder / f"{stems[2]}.png", disp)
    else:
        cv2.imwrite(str(folder / f"{stems[2]}{disparity_suffix}"), disp)
    return folder


def test_named_pair_folders_cones_and_kitti(tmp_path):
    cones = write_named_pair(tmp_path / "cones", ("left", "right", "disp_left"), ".tif")
    kitti = write_named_pair(tmp_path / "kitti", ("stereo_left", "stereo_right", "gt_disparity"), ".png")
    for folder in (cones, kitti):
        (pair,) = find_pairs(folder)
        np.testing.assert_array_equal(load_sample(pair).gt, SHIFT)
    assert [p.name for p in find_pairs(tmp_path)] == ["cones", "kitti"]


def test_cli_several_folders_and_scales(tmp_path, constant_model):
    cones = write_named_pair(tmp_path / "cones", ("left", "right", "disp_left"), ".tif")
    scene = write_middlebury_scene(tmp_path / "scene")
    out = tmp_path / "out"
    result = CliRunner().invoke(main, [str(cones), str(scene), "--model", str(constant_model), "--out", str(out),
                                       "--scale", "1", "--scale", "0.5", "--provider", "cpu"])
    assert result.exit_code == 0, result.output
    methods = json.loads((out / "summary.json").read_text())["methods"]
    assert methods["model"]["pairs"] == 2 and methods["model"]["epe"] == 0.0  # the toy model answers 10 px
    assert methods["model@0.5"]["epe"] == pytest.approx(SHIFT / 2)  # ... also at half size, where the truth is 5
    assert "EPE<8" in result.output and "model@0.5" in result.output


def test_cli_limit_applies_to_each_data_folder(tmp_path, constant_model):
    """--limit 1 with two folders scores the first pair of each, not the first pair of all (which dropped the second
    folder without a word)."""
    a = write_plain_layout(tmp_path / "a", 3)
    b = write_middlebury_scene(tmp_path / "b" / "Toy")
    write_middlebury_scene(tmp_path / "b" / "Zed", seed=1)
    out = tmp_path / "out"
    result = CliRunner().invoke(main, [str(a), str(b.parent), "--model", str(constant_model), "--limit", "1",
                                       "--out", str(out), "--provider", "cpu"])
    assert result.exit_code == 0, result.output
    with open(out / "per_pair.csv") as f:
        pairs = sorted({row["pair"] for row in csv.DictReader(f)})
    assert pairs == ["000", "Toy"]


def test_cli_says_nothing_of_depth_on_disparity_sets(tmp_path, constant_model):
    """A disparity set has no depth geometry on purpose: the estimator's "depth not computed" line is not shown."""
    import subprocess
    import sys

    data = write_plain_layout(tmp_path / "plain", 1)
    done = subprocess.run([sys.executable, "-m", "rresm_infer.evaluation.evaluate", str(data), "--model",
                           str(constant_model), "--out", str(tmp_path / "out"), "--provider", "cpu"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "depth not computed" not in done.stderr and (tmp_path / "out" / "summary.json").is_file()


def test_the_toolkit_naming_of_a_keyframe_is_accepted(tmp_path):
    """left_<N>.png right_<N>.png left_depthmap_<N>.png and an endoscope_calibration*.yaml (the SCARED toolkit's
    copy of dataset 5 keyframe 1): a keyframe; what is missing is named."""
    folder = tmp_path / "d5"
    folder.mkdir()
    for name in ("left_51.png", "right_51.png", "endoscope_calibration_RECONSTRUCTED.yaml"):
        (folder / name).write_bytes(b"x")
    with pytest.raises(ImageError, match="SCARED keyframe without left_depthmap_51.png"):
        find_keyframes(folder)
    (folder / "left_depthmap_51.png").write_bytes(b"x")
    (kf,) = find_keyframes(folder)
    assert (kf.name, kf.left.name, kf.right.name, kf.gt.name, kf.calibration.name) == (
        "d5", "left_51.png", "right_51.png", "left_depthmap_51.png", "endoscope_calibration_RECONSTRUCTED.yaml")
    (folder / "endoscope_calibration_other.yaml").write_bytes(b"x")
    with pytest.raises(ImageError, match="2 endoscope_calibration"):
        find_keyframes(folder)


def test_cli_on_the_shared_scared_folder_as_it_is(shared_data, tmp_path, constant_model):
    """The shared folder itself (left_51.png ...), no renaming: scored as the keyframe laid out by hand above is."""
    out = tmp_path / "out"
    result = CliRunner().invoke(main, [str(SCARED_D5K1), "--model", str(constant_model), "--out", str(out),
                                       "--provider", "cpu", "--preset", "full"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["protocol"] == "keyframe"
    gt = read_gt_depth(SCARED_D5K1 / "left_depthmap_51.png")
    from rresm_infer.calibration import StereoCalibration
    from rresm_infer.rectification import StereoRectifier

    calibration = StereoCalibration.from_file(SCARED_D5K1 / "endoscope_calibration_RECONSTRUCTED.yaml")
    rect = StereoRectifier(calibration, (1280, 1024))
    expected = float(np.nanmean(np.abs(rect.focal_px * rect.baseline_mm / 10 - gt)))
    assert summary["methods"]["model"]["depth_mae_mm"] == pytest.approx(expected, rel=0.05)
