"""Evaluation core with plain-function predictors, data discovery, result files and the rresm-eval CLI."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from rresm_infer.errors import ImageError, InferenceError
from rresm_infer.evaluate import (
    StereoSample,
    evaluate_pairs,
    find_pairs,
    format_table,
    load_sample,
    main,
    rows_to_csv,
    select_pairs,
    sgbm_predictors,
    summarize,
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


def test_cli_end_to_end_on_a_plain_layout(tmp_path, constant_model):
    # The toy model answers 10 px everywhere, which is exactly the synthetic pairs' disparity.
    data = write_plain_layout(tmp_path / "data", 3)
    out = tmp_path / "out"
    result = CliRunner().invoke(
        main, [str(data), "--model", str(constant_model), "--limit", "2", "--out", str(out), "--providers", "cpu"]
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


def test_cli_missing_model_is_one_line_and_exit_2(tmp_path):
    data = write_plain_layout(tmp_path / "data", 1)
    result = CliRunner().invoke(main, [str(data), "--model", str(tmp_path / "missing.onnx")])
    assert result.exit_code == 2
    assert len(result.output.strip().splitlines()) == 1 and "missing.onnx" in result.output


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
