"""No pickles: a pickle runs code of the file's choosing, and the SDK reads files it did not write.

Checked three ways: the runtime sources contain no pickle loading (by syntax tree, so comments do not count and
spelling tricks like ``np.load(p, allow_pickle=1)`` do), a pickled .npy is refused without its payload running, and a
full predict/CLI run with every pickle entry point booby-trapped completes. The training side may load its own
checkpoints only with ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

import ast
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from rresm_infer.errors import ImageError
from rresm_infer.formats import read_disparity

REPO = Path(__file__).parents[1]
PICKLE_MODULES = {"pickle", "_pickle", "cPickle", "dill", "joblib", "shelve", "marshal", "cloudpickle"}


def _calls(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
            owner = f.value.id if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) else None
            yield node, owner, name


def _keyword(call: ast.Call, name: str):
    for kw in call.keywords:
        if kw.arg == name:
            return kw.value.value if isinstance(kw.value, ast.Constant) else "<not a constant>"
    return None


def _sources(folder: str) -> list[Path]:
    paths = sorted((REPO / folder).glob("*.py"))
    assert paths, folder
    return paths


@pytest.mark.parametrize("path", _sources("rresm_infer"), ids=lambda p: p.name)
def test_runtime_source_loads_no_pickles(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    problems = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            problems += [f"line {node.lineno}: imports {n}" for n in names if n.split(".")[0] in PICKLE_MODULES]
    for call, owner, name in _calls(tree):
        if name == "load" and owner == "torch":
            problems.append(f"line {call.lineno}: torch.load in the runtime")
        if name == "load" and owner in ("np", "numpy") and _keyword(call, "allow_pickle") is not False:
            problems.append(f"line {call.lineno}: np.load without allow_pickle=False")
        if name in ("loads", "load") and owner in PICKLE_MODULES:
            problems.append(f"line {call.lineno}: {owner}.{name}")
    assert "allow_pickle=True" not in path.read_text(encoding="utf-8")
    assert not problems, f"{path.name}: {problems}"


@pytest.mark.parametrize("path", _sources("export"), ids=lambda p: p.name)
def test_training_side_uses_torch_load_weights_only(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    bad = [call.lineno for call, owner, name in _calls(tree)
           if name == "load" and owner == "torch" and _keyword(call, "weights_only") is not True]
    assert not bad, f"{path.name}: torch.load without weights_only=True at lines {bad}"


class _Payload:
    """Unpickling this creates a file: proof that the pickle ran."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def test_pickled_npy_is_refused_and_its_payload_never_runs(tmp_path):
    marker = tmp_path / "payload_ran"
    path = tmp_path / "disp.npy"
    np.save(path, np.array([_Payload(str(marker))], dtype=object), allow_pickle=True)
    with pytest.raises(ImageError, match="not a readable numeric .npy") as e:
        read_disparity(path)
    assert str(e.value).startswith(f"{path}: ") and "\n" not in str(e.value)
    assert not marker.exists()


def test_a_full_run_never_touches_pickle(tmp_path, monkeypatch, constant_model, toy_calibration):
    def trap(*args, **kwargs):
        raise AssertionError("pickle used")

    for name in ("load", "loads", "Unpickler"):
        monkeypatch.setattr(pickle, name, trap)
    np.save(tmp_path / "d.npy", np.full((4, 4), 3.0, np.float32))
    np.testing.assert_array_equal(read_disparity(tmp_path / "d.npy"), 3.0)

    from click.testing import CliRunner

    from rresm_infer.cli import main

    rng = np.random.default_rng(0)
    for side in ("l", "r"):
        cv2.imwrite(str(tmp_path / f"{side}.png"), rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    calib = tmp_path / "cam.yaml"
    fs = cv2.FileStorage(str(calib), cv2.FILE_STORAGE_WRITE)
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        fs.write(key, getattr(toy_calibration, key))
    fs.release()
    res = CliRunner().invoke(main, [str(tmp_path / "l.png"), str(tmp_path / "r.png"), "--calib", str(calib),
                                    "--model", str(constant_model), "-o", str(tmp_path / "out"), "--ply", "--json"])
    assert res.exit_code == 0, res.output
