import json

import cv2
import numpy as np
import pytest

from rresm_infer.calibration import StereoCalibration
from rresm_infer.errors import CalibrationError

D1K1 = "scared_d1k1_raw_rectified"
# Values copied by hand from the yaml's text, so the parser is checked against the file, not against itself.
D1K1_M1 = [[1.03530811e03, 0.0, 5.96955017e02], [0.0, 1.03508765e03, 5.20410034e02], [0.0, 0.0, 1.0]]
D1K1_T = [-4.14339018e00, -2.38197036e-02, -1.90685259e-03]
D1K1_D2 = [-2.34280655e-04, -7.68933969e-04, 0.0, 0.0, 7.76395318e-04]


def write_yaml(path, **mats):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in mats.items():
        if isinstance(v, (int, float)):
            fs.write(k, v)
        else:
            fs.write(k, np.asarray(v, dtype=np.float64))
    fs.release()
    return path


def good(**over):
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 512], [0, 0, 1]])
    base = dict(M1=K, D1=np.zeros((1, 5)), M2=K, D2=np.zeros((1, 5)), R=np.eye(3), T=np.array([[-4.2], [0], [0]]))
    base.update(over)
    return {k: v for k, v in base.items() if v is not None}


def test_scared_yaml_values(shared_data):
    c = StereoCalibration.from_file(shared_data / D1K1 / "endoscope_calibration_RECONSTRUCTED.yaml")
    np.testing.assert_array_equal(c.K1, D1K1_M1)
    np.testing.assert_array_equal(c.T.ravel(), D1K1_T)
    np.testing.assert_array_equal(c.D2.ravel(), D1K1_D2)
    assert c.K1.dtype == np.float64 and c.T.shape == (3, 1) and c.D1.shape == (1, 5)
    assert c.image_size is None
    assert c.focal_px == pytest.approx(1035.30811)
    assert c.baseline_mm == pytest.approx(4.1434, abs=1e-4)  # README: |T| = 4.1434 mm


def test_toolkit_json_equals_yaml_and_reads_image_size_in_rows_cols(shared_data):
    y = StereoCalibration.from_file(shared_data / D1K1 / "endoscope_calibration_RECONSTRUCTED.yaml")
    j = StereoCalibration.from_file(shared_data / D1K1 / "scared_toolkit_test_calib.json")
    for name in ("K1", "D1", "K2", "D2", "R", "T"):
        np.testing.assert_array_equal(getattr(j, name), getattr(y, name))
    assert j.image_size == (1280, 1024)  # the file holds [1024, 1280] = (rows, cols)


@pytest.mark.parametrize("name", ["endoscope_calibration_RECONSTRUCTED.yaml", "scared_toolkit_4_1_experimental.json"])
def test_dataset5_files(shared_data, name):
    c = StereoCalibration.from_file(shared_data / "scared_d5k1_toolkit_depth" / name)
    expected = 4.3637 if name.endswith(".yaml") else 3.35
    assert c.baseline_mm == pytest.approx(expected, abs=0.01)
    assert c.K1[0, 0] == pytest.approx(1073.64844)


def test_plain_json_nested_lists_and_k_spelling(tmp_path):
    doc = {k: np.asarray(v).tolist() for k, v in good().items()}
    doc["K1"], doc["K2"] = doc.pop("M1"), doc.pop("M2")
    doc["image_width"], doc["image_height"] = 1280, 1024
    p = tmp_path / "c.json"
    p.write_text(json.dumps(doc))
    c = StereoCalibration.from_file(p)
    assert c.image_size == (1280, 1024)
    assert c.baseline_mm == pytest.approx(4.2)
    assert c.source == str(p)


def test_filestorage_json_written_by_opencv(tmp_path):
    p = write_yaml(tmp_path / "cv.json", **good(), image_size=np.array([1280.0, 1024.0]))
    c = StereoCalibration.from_file(p)
    assert c.image_size == (1280, 1024)  # (width, height) order is recognised too
    np.testing.assert_array_equal(c.K2, good()["M2"])


def test_arrays_are_read_only(tmp_path):
    c = StereoCalibration.from_file(write_yaml(tmp_path / "c.yaml", **good()))
    with pytest.raises(ValueError):
        c.K1[0, 0] = 1.0


@pytest.mark.parametrize(
    "over, fragment",
    [
        (dict(T=np.array([[-0.0042], [0], [0]])), "metres"),
        (dict(T=np.zeros((3, 1))), "zero"),
        (dict(R=np.diag([1.0, 1.0, -1.0])), "rotation"),
        (dict(R=np.eye(3) * 1.1), "rotation"),
        (dict(M1=np.array([[-1000.0, 0, 640], [0, 1000.0, 512], [0, 0, 1]])), "focal"),
        (dict(M2=np.array([[1000.0, 0, np.nan], [0, 1000.0, 512], [0, 0, 1]])), "non-finite"),
        (dict(M1=np.eye(4)), "3x3"),
        (dict(D1=np.zeros((1, 3))), "coefficients"),
        (dict(T=np.zeros((2, 1)) - 4), "3 values"),
        (dict(R=None), "missing key R"),
        (dict(M2=None), "missing key K2 or M2"),
    ],
)
def test_invalid_calibrations(tmp_path, over, fragment):
    p = write_yaml(tmp_path / "bad.yaml", **good(**over))
    with pytest.raises(CalibrationError) as e:
        StereoCalibration.from_file(p)
    msg = str(e.value)
    assert fragment in msg
    assert msg.startswith(f"{p}: ") and "\n" not in msg


@pytest.mark.parametrize(
    "content, fragment",
    [(b"", "empty"), (b"%YAML:1.0\n---\nK1: [ oops\n", "not a readable"), (b"{ not json", "not a readable JSON"),
     (b"[1, 2, 3]", "must be an object"), (b"\x89PNG\r\n\x1a\n\x00\x00binary", "not a readable")],
)
def test_unreadable_files(tmp_path, content, fragment):
    suffix = ".json" if content.startswith((b"{", b"[")) else ".yaml"
    p = tmp_path / f"c{suffix}"
    p.write_bytes(content)
    with pytest.raises(CalibrationError, match=fragment) as e:
        StereoCalibration.from_file(p)
    assert "\n" not in str(e.value) and str(p) in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        StereoCalibration.from_file(tmp_path / "nope.yaml")


def test_direct_construction_validates():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    with pytest.raises(CalibrationError, match="metres"):
        StereoCalibration(K1=K, D1=np.zeros(5), K2=K, D2=np.zeros(5), R=np.eye(3), T=np.array([-0.004, 0, 0]))
