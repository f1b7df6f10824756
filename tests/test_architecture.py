"""The layers of docs/architecture.md, enforced: runtime <- evaluation <- tools <- export, never the other way.

Every module's imports are read with ``ast`` (absolute and relative, at module level and inside functions, and the
literal module names given to ``importlib.import_module``), so a lazy import inside a function is caught too.
"""
from __future__ import annotations

import ast
import email.parser
import importlib.util
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "rresm_infer"

RUNTIME_MODULES = {"__init__", "__main__", "alignment", "arguments", "calibration", "calibration_formats", "cascade",
                   "cli", "depth", "diagnostics", "edge_snap", "errors", "estimator", "field_stop", "formats", "igtl",
                   "images", "latency", "live", "manifest", "memory", "network", "openvino_session", "padding",
                   "photometric", "range_check", "ray_batch", "rectification", "result", "session", "stream",
                   "warm_start", "writers"}

# What each layer may not import. "onnx" is the package itself, not onnxruntime.
FORBIDDEN = {
    "runtime": {"tools", "evaluation", "export", "onnx", "torch"},
    "evaluation": {"tools", "export", "onnx", "torch"},
    "tools": {"export"},
}

# Repo-only features of the tools that need the training code: each imports export inside this function only (the
# wheel does not install export/; tools.require_export says so in one line first). A new site fails the test.
TOOLS_EXPORT_SITES = {
    ("rresm_infer/tools/benchmark.py", "_TorchSession.__init__"),  # the torch-fp32 row: PyTorch eager on a .pt
    ("rresm_infer/tools/benchmark.py", "random_weight_model"),  # the row set when no model is installed at all
    ("rresm_infer/tools/quantize.py", "calibration_pairs"),  # synthetic calibration scenes (export.synthetic)
}


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def layer_of(module: str) -> str | None:
    """The layer (or forbidden third party) a dotted module name belongs to; None for everything else."""
    top = module.split(".")[0]
    if top == "rresm_infer":
        sub = module.split(".")[1] if "." in module else ""
        return {"tools": "tools", "evaluation": "evaluation", "models": "models"}.get(sub, "runtime")
    return top if top in ("export", "onnx", "torch") else None


def imports_of(path: Path, root: Path) -> list[tuple[str, str, int]]:
    """(imported module, enclosing function or "<module>", line) for every import in ``path``.

    ``from P import n`` counts as importing P and P.n (n may be a submodule: ``from .. import tools``)."""
    tree = ast.parse(path.read_text(), str(path))
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[tuple[str, str, int]] = []

    def resolve(level: int, module: str | None) -> str:
        if not level:
            return module or ""
        base = package.split(".")[: len(package.split(".")) - (level - 1)]
        return ".".join(base + ([module] if module else []))

    def visit(node: ast.AST, scope: str) -> None:
        for child in ast.iter_child_nodes(node):
            inner = scope
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                inner = child.name if scope == "<module>" else f"{scope}.{child.name}"
            if isinstance(child, ast.Import):
                found.extend((a.name, scope, child.lineno) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                source = resolve(child.level, child.module)
                found.append((source, scope, child.lineno))
                found.extend((f"{source}.{a.name}", scope, child.lineno) for a in child.names if a.name != "*")
            elif (isinstance(child, ast.Call) and getattr(child.func, "attr", getattr(child.func, "id", None))
                  in ("import_module", "__import__") and child.args and isinstance(child.args[0], ast.Constant)
                  and isinstance(child.args[0].value, str)):
                name = child.args[0].value
                if name.startswith("."):  # import_module(".x", __name__): relative to this module's package
                    dots = len(name) - len(name.lstrip("."))
                    name = resolve(dots, name.lstrip(".") or None)
                found.append((name, scope, child.lineno))
            visit(child, inner)

    visit(tree, "<module>")
    return found


def violations(package: Path = PACKAGE) -> list[str]:
    """"file:line (layer, in scope) imports module (layer)" for every import that goes against the layers."""
    out: dict[tuple[str, int], str] = {}  # one report per statement (``from P import n`` names P and P.n)
    for path in sorted(package.rglob("*.py")):
        inner = path.relative_to(package).parts
        layer = inner[0] if len(inner) > 1 else "runtime"
        rel = str(path.relative_to(package.parent))
        for module, scope, line in imports_of(path, package.parent):
            target = layer_of(module)
            if target not in FORBIDDEN.get(layer, set()):
                continue
            if layer == "tools" and target == "export" and (rel, scope) in TOOLS_EXPORT_SITES:
                continue
            out.setdefault((rel, line), f"{rel}:{line} ({layer}, in {scope}) imports {module} ({target})")
    return list(out.values())


def test_the_runtime_is_the_listed_sdk_modules():
    top = {p.stem for p in PACKAGE.glob("*.py")}
    assert top == RUNTIME_MODULES
    subpackages = {p.parent.name for p in PACKAGE.glob("*/__init__.py")}
    assert subpackages == {"tools", "evaluation"}
    for sub in subpackages:  # each layer says what it is and what it may import
        doc = ast.get_docstring(ast.parse((PACKAGE / sub / "__init__.py").read_text()))
        assert doc and "import" in doc


def test_imports_go_one_way():
    assert violations() == []


def test_the_sessions_share_the_contract_and_import_one_way():
    """session -> openvino_session -> network: the OpenVINO session takes the graph contract from network.py,
    never from the onnxruntime session, and the contract imports neither session."""
    def imported(name: str) -> set[str]:
        return {m for m, _, _ in imports_of(PACKAGE / f"{name}.py", PACKAGE.parent)}

    assert not {m for m in imported("openvino_session") if m.startswith("rresm_infer.session")}
    assert "rresm_infer.network" in imported("openvino_session") and "rresm_infer.network" in imported("session")
    assert not {m for m in imported("network") if m.startswith(("rresm_infer.session", "rresm_infer.openvino"))}


def test_the_checker_catches_each_kind_of_forbidden_import(tmp_path):
    """A copy of the package with one forbidden import per kind planted: every one is reported, with its line."""
    import shutil

    copy = tmp_path / "rresm_infer"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    planted = {
        "depth.py": "from .tools import optimize\n",  # runtime -> tools, relative
        "writers.py": "def f():\n    import onnx\n",  # runtime -> onnx, inside a function
        "padding.py": "from rresm_infer.evaluation.metrics import depth_mae\n",  # runtime -> evaluation, absolute
        "errors.py": "from importlib import import_module\nx = import_module('export.train')\n",  # dynamic
        "evaluation/metrics.py": "from .. import tools\n",  # evaluation -> tools, as a name of the package
        "tools/flops.py": "class A:\n    def g(self):\n        from export import synthetic\n",  # not a listed site
    }
    assert violations(copy) == []  # the copy itself is clean before planting
    for name, code in planted.items():
        path = copy / name
        path.write_text(path.read_text() + "\n" + code)
    found = violations(copy)
    assert len(found) == len(planted), found
    for name in planted:
        assert any(f.startswith(f"rresm_infer/{name}:") for f in found), (name, found)
    assert any("(tools, in A.g) imports export (export)" in f for f in found)  # the scope is named


def _blocked_run(code: str, blocked: tuple[str, ...] = ("onnx", "torch", "export")) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter where ``blocked`` cannot be imported (None in sys.modules: ImportError)."""
    prelude = "import sys\n" + "".join(f"sys.modules[{m!r}] = None\n" for m in blocked)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, "-c", prelude + textwrap.dedent(code)], capture_output=True, text=True,
                          env=env, cwd=REPO / "tests", timeout=120)


def test_the_runtime_and_evaluation_run_without_onnx_torch_or_export(red_model):
    """A tiny predict (disparity = 100 x red / 255, depth = f B / d) and rresm-eval's module, with onnx, torch and
    export unimportable."""
    import numpy as np

    rng = np.random.default_rng(3)
    left = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)  # the subprocess draws the same pair from the seed
    left[..., 2] = rng.integers(26, 52, (48, 64))  # red: disparities of 10-20 px, inside the 64 px wide view
    out = red_model.with_suffix(".npy")
    code = f"""
        import numpy as np
        import rresm_infer
        from rresm_infer import DepthEstimator
        rng = np.random.default_rng(3)
        left = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        left[..., 2] = rng.integers(26, 52, (48, 64))
        right = np.roll(left, -5, axis=1)
        est = DepthEstimator({str(red_model)!r}, focal_px=60.0, baseline_mm=4.0, min_network_side=0,
                             alignment_check=False)
        r = est.predict(left, right)
        import rresm_infer.evaluation.evaluate, rresm_infer.cli, rresm_infer.writers, rresm_infer.stream
        loaded = sorted(m for m, v in sys.modules.items() if v is not None
                        and (m.split('.')[0] in ('onnx', 'torch', 'export') or m.startswith('rresm_infer.tools')))
        print(repr(loaded))
        np.save({str(out)!r}, np.stack([r.disparity, r.depth]))
    """
    proc = _blocked_run(code)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
    disparity, depth = np.load(out)
    expected = 100.0 * left[..., 2].astype(np.float64) / 255.0  # BGR input: red is channel 2
    np.testing.assert_allclose(disparity, expected, atol=1e-3)
    shown = np.isfinite(depth)  # NaN where the runtime calls a disparity invalid (e.g. past the image's left edge)
    assert shown.mean() > 0.5
    np.testing.assert_allclose(depth[shown], 60.0 * 4.0 / expected[shown], rtol=1e-4)


@pytest.mark.parametrize("command, code", [
    ("rresm-quantize", "from rresm_infer.tools.quantize import main\nmain(['in.onnx', 'out.onnx'])"),
    ("rresm-bench", "from rresm_infer.tools.benchmark import main\nmain(['--quick'])"),
    ("python -m rresm_infer.tools.optimize",
     "import runpy\nsys.argv = ['optimize', 'a.onnx', 'b.onnx']\nrunpy.run_module('rresm_infer.tools.optimize', "
     "run_name='__main__')"),
    ("python -m rresm_infer.tools.profile",
     "import runpy\nsys.argv = ['profile', 'a.onnx']\nrunpy.run_module('rresm_infer.tools.profile', run_name='__main__')"),
])
def test_a_tool_without_onnx_says_which_extra_in_one_line(command, code):
    proc = _blocked_run(code, ("onnx",))
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip() == f'{command}: onnx is not installed; the graph tools need it: pip install "rresm-infer[tools]"'


def test_a_tools_module_imported_without_onnx_names_the_extra():
    proc = _blocked_run("""
        try:
            import rresm_infer.tools.optimize
        except ModuleNotFoundError as e:
            print(e.name, '|', e)
    """, ("onnx",))
    assert proc.stdout.strip() == 'onnx | onnx is not installed; the graph tools need it: pip install "rresm-infer[tools]"'


def test_quantize_outside_a_checkout_says_so_in_one_line():
    proc = _blocked_run("from rresm_infer.tools.quantize import main\nmain(['in.onnx', 'out.onnx'])", ("export",))
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("rresm-quantize: synthetic calibration pairs needs the training package export/, "
                                   "which only a repository checkout has: run python -m rresm_infer.tools.quantize "
                                   "from the checkout's root")


def test_the_wheel_is_the_runtime_with_its_layers_and_no_export(tmp_path):
    if importlib.util.find_spec("setuptools") is None:  # its bdist_wheel builds without the wheel package
        pytest.skip("setuptools is needed to build the wheel without network (--no-build-isolation)")
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                            str(tmp_path), str(REPO)], capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = tmp_path.glob("rresm_infer-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        meta_name = next(n for n in names if n.endswith(".dist-info/METADATA"))
        metadata = email.parser.Parser().parsestr(z.read(meta_name).decode())
        entry_points = z.read(meta_name.replace("METADATA", "entry_points.txt")).decode()
    tops = {n.split("/")[0] for n in names}
    assert "export" not in tops and tops == {"rresm_infer", meta_name.split("/")[0]}, tops
    assert {f"rresm_infer/{m}.py" for m in RUNTIME_MODULES} <= set(names)
    assert {"rresm_infer/tools/quantize.py", "rresm_infer/evaluation/evaluate.py", "rresm_infer/models/rresm_default.onnx"} <= set(names)
    base = [r.split(";")[0].strip() for r in metadata.get_all("Requires-Dist") if "extra ==" not in r]
    assert sorted(r.split(">")[0].split("=")[0].split("<")[0] for r in base) == [
        "click", "numpy", "onnxruntime", "opencv-python-headless", "tqdm"]
    tools = [r for r in metadata.get_all("Requires-Dist") if 'extra == "tools"' in r]
    assert [t.split(";")[0].strip() for t in tools] == ["onnx>=1.15"]
    for script, target in (("rresm-infer", "rresm_infer.cli:main"), ("rresm-eval", "rresm_infer.evaluation.evaluate:main"),
                           ("rresm-bench", "rresm_infer.tools.benchmark:main"),
                           ("rresm-quantize", "rresm_infer.tools.quantize:main")):
        assert f"{script} = {target}" in entry_points
