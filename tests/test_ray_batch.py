"""rresm-infer --ray: the same files as a serial run, a worker killed mid-run, a stopped job resumed, Ray missing.

Each test runs the real command in a subprocess on a local Ray of 2 workers x 1 thread, over 20 pairs cut from the
shipped sample (320 x 256, preset fast: these tests are about the orchestration, not the network's accuracy).
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from rresm_infer.manifest import MANIFEST_NAME

ROOT = Path(__file__).parents[1]
SAMPLE = ROOT / "examples" / "sample"
PAIRS = 20
# The sample's geometry (README): the crops are rectified views of it, so they need no calibration.
GEOMETRY = ["--focal-px", "517.5", "--baseline-mm", "4.1", "--preset", "fast"]
RAY = ["--ray", "--workers", "2", "--threads-per-worker", "1"]
RUN_TIMEOUT_S = 240  # about 10x a run on two loaded cores: catches a hang only

try:
    import ray  # noqa: F401

    HAVE_RAY = True
except ImportError:
    HAVE_RAY = False
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="Ray is not installed (pip install 'rresm-infer[ray]')")


def command(*args: object) -> list[str]:
    return [sys.executable, "-m", "rresm_infer", *map(str, args)]


def run(*args: object, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(command(*args), capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=ROOT, env=env)


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> Path:
    """20 pairs of 320 x 256 crops of the sample at different offsets, in left/ and right/."""
    root = tmp_path_factory.mktemp("pairs")
    left, right = cv2.imread(str(SAMPLE / "left.png")), cv2.imread(str(SAMPLE / "right.png"))
    for side in ("left", "right"):
        (root / side).mkdir()
    for i in range(PAIRS):
        y, x = (i % 4) * 64, (i // 4) * 40
        for side, image in (("left", left), ("right", right)):
            assert cv2.imwrite(str(root / side / f"p{i:02d}.png"), image[y:y + 256, x:x + 320])
    return root


@pytest.fixture(scope="module")
def serial(pairs, tmp_path_factory) -> Path:
    """The serial command's outputs at one thread: the reference every Ray run must match byte for byte."""
    out = tmp_path_factory.mktemp("serial")
    done = run(pairs / "left", pairs / "right", *GEOMETRY, "--threads-per-worker", "1", "--json", "-o", out)
    assert done.returncode == 0, done.stderr
    assert len(json.loads(done.stdout)["pairs"]) == PAIRS
    return out


def outputs(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.name != MANIFEST_NAME}


def manifest_entries(folder: Path) -> list[dict]:
    path = folder / MANIFEST_NAME
    if not path.exists():
        return []
    lines = path.read_text().splitlines()
    assert set(json.loads(lines[0])) == {"settings"}
    return [json.loads(line) for line in lines[1:] if line.endswith("}")]


def assert_same_as_serial(folder: Path, serial: Path) -> None:
    """Every file of the serial run, byte-identical, nothing else (no temporaries), each pair once in the manifest
    with the right sizes and digests."""
    got, want = outputs(folder), outputs(serial)
    assert sorted(got) == sorted(want)
    assert [name for name in got if got[name] != want[name]] == []
    entries = manifest_entries(folder)
    assert sorted(e["stem"] for e in entries) == [f"p{i:02d}" for i in range(PAIRS)]  # each written once
    for entry in entries:
        for name, f in entry["files"].items():
            assert (f["size"], f["sha256"]) == (len(want[name]), hashlib.sha256(want[name]).hexdigest())


def wait_for_entries(folder: Path, count: int, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while len(manifest_entries(folder)) < count:
        assert proc.poll() is None, "the job ended before it could be interrupted"
        assert time.monotonic() < deadline, "the job did not get going"
        time.sleep(0.05)


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of a process from /proc, or None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return None
    return fields[0], int(fields[1])


def ray_processes(driver_pid: int) -> list[int]:
    """The driver's local Ray: the pids of every process below it (GCS, raylet, workers)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and (stat := _stat(int(entry.name))) is not None:
            parents[int(entry.name)] = stat[1]
    found, frontier = [], [driver_pid]
    while frontier:
        children = [pid for pid, parent in parents.items() if parent in frontier]
        found += children
        frontier = children
    return found


def alive(pid: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[0] != "Z"


def pair_workers(driver_pid: int) -> list[int]:
    """The pids of the job's actors: Ray names an actor's process after its class (ray::PairWorker, .run)."""
    workers = []
    for pid in ray_processes(driver_pid):
        try:
            name = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0]
        except OSError:  # ended meanwhile
            continue
        if name.startswith(b"ray::PairWorker") and alive(pid):
            workers.append(pid)
    return workers


def two_pair_workers(proc: subprocess.Popen) -> list[int]:
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while len(workers := pair_workers(proc.pid)) != 2:
        assert proc.poll() is None, "the job ended before its worker could be killed"
        assert time.monotonic() < deadline, workers
        time.sleep(0.05)
    return workers


def progress_lines(stderr: str) -> list[str]:
    """stderr less the progress bar's redraws: what a user would read as messages."""
    lines = [line.strip() for chunk in stderr.split("\r") for line in chunk.split("\n")]
    return [line for line in lines if line and "pair/s]" not in line and "s/pair]" not in line]


@needs_ray
def test_ray_writes_the_serial_files_and_names_a_failed_pair(pairs, serial, tmp_path):
    # A 21st pair that is no image: named on its own line, the other 20 written, exit status 2.
    mixed = tmp_path / "in"
    for side in ("left", "right"):
        (mixed / side).mkdir(parents=True)
        for p in (pairs / side).iterdir():
            (mixed / side / p.name).symlink_to(p)
        (mixed / side / "p20.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    done = run(mixed / "left", mixed / "right", *GEOMETRY, *RAY, "--json", "-o", out)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 2, done.stderr  # no Ray start-up or shutdown chatter
    assert lines[0].startswith("rresm-infer: error: p20: ") and "p20.png" in lines[0]
    assert lines[1].startswith("rresm-infer: error: ") and "1 of 21 pairs failed" in lines[1]
    doc = json.loads(done.stdout)
    assert len(doc["pairs"]) == PAIRS and doc["complete_before"] == []
    assert [f["left"] for f in doc["failed"]] == [str(mixed / "left" / "p20.png")]
    assert doc["ray"]["workers"] == 2 and doc["ray"]["threads_per_worker"] == 1
    assert_same_as_serial(out, serial)

    # The serial run at onnxruntime's own thread count (2 here): its float sums run in another order, and its uint16
    # maps are within one step (1/256 mm or px) of the 1-thread workers'.
    serial_default = tmp_path / "serial"
    done = run(pairs / "left", pairs / "right", *GEOMETRY, "--json", "-o", serial_default)
    assert done.returncode == 0, done.stderr
    for i in range(PAIRS):
        for kind in ("depth", "disparity"):
            a, b = (cv2.imread(str(f / f"p{i:02d}_{kind}.png"), cv2.IMREAD_UNCHANGED) for f in (serial_default, out))
            assert a.dtype == b.dtype == np.uint16 and a.shape == b.shape == (256, 320)
            both = (a > 0) & (b > 0)
            assert np.mean(both) > 0.5 and np.mean((a > 0) != (b > 0)) < 1e-3
            assert np.abs(a[both].astype(np.int32) - b[both]).max() <= 1


@needs_ray
def test_a_worker_killed_mid_run_has_its_pairs_retried(pairs, serial, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(command(pairs / "left", pairs / "right", *GEOMETRY, *RAY, "-o", out),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    killed = []
    try:
        # Both workers at once (every pair in flight is lost), then one of the two restarted ones.
        for after, victims in ((3, slice(0, 2)), (6, slice(0, 1))):
            wait_for_entries(out, after, proc)
            for pid in two_pair_workers(proc)[victims]:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
        stdout, stderr = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    assert not any(alive(w) for w in killed)
    assert stdout.splitlines()[-1].startswith(f"{PAIRS} written, 0 complete before, 0 failed")
    assert len([line for line in stdout.splitlines() if "files in" in line]) == PAIRS
    assert all(line.startswith("rresm-infer: warning: ") for line in progress_lines(stderr)), stderr
    assert f"{PAIRS}/{PAIRS}" in stderr  # the progress bar got to the end
    assert_same_as_serial(out, serial)


@needs_ray
def test_a_stopped_job_resumed_writes_only_the_missing_pairs(pairs, serial, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(command(pairs / "left", pairs / "right", *GEOMETRY, *RAY, "--json", "-o", out),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        wait_for_entries(out, 5, proc)
        below = ray_processes(proc.pid)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        proc.kill()
    assert proc.returncode == 143, stderr
    assert stderr.splitlines() == ["rresm-infer: error: stopped by SIGTERM; every output written is whole, no "
                                   "partial pair or temporary is left"]
    assert stdout == ""
    deadline = time.monotonic() + 30
    while any(alive(p) for p in below):
        assert time.monotonic() < deadline, "the job's Ray outlived it"
        time.sleep(0.2)
    before = {e["stem"]: e for e in manifest_entries(out)}
    assert 5 <= len(before) < PAIRS
    stamps = {name: (out / name).stat() for e in before.values() for name in e["files"]}
    written = set(outputs(out))
    assert not [n for n in written if n.startswith(".")]  # no temporaries
    # Every file there belongs to a pair the manifest holds, or to one being written at the stop (done again).
    done = run(pairs / "left", pairs / "right", *GEOMETRY, *RAY, "--json", "-o", out)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert sorted(doc["complete_before"]) == sorted(before)
    assert sorted(Path(p["left"]).stem for p in doc["pairs"]) == sorted(
        f"p{i:02d}" for i in range(PAIRS) if f"p{i:02d}" not in before)
    for name, st in stamps.items():  # the complete pairs' files were not written again
        now = (out / name).stat()
        assert (now.st_ino, now.st_mtime_ns) == (st.st_ino, st.st_mtime_ns), name
    assert_same_as_serial(out, serial)

    # The same folder under other settings is refused before Ray starts: the jobs' outputs would mix.
    other = run(pairs / "left", pairs / "right", *GEOMETRY[:-1], "balanced", *RAY, "-o", out)
    assert other.returncode == 2
    assert other.stderr.splitlines() == [
        f"rresm-infer: error: {out / MANIFEST_NAME}: was written by a job with other settings (preset: 'fast' "
        "there, 'balanced' now); give the same options to resume, or another -o"]


def test_without_ray_the_command_names_the_extra(pairs, tmp_path):
    shim = tmp_path / "shim" / "ray"
    shim.mkdir(parents=True)
    (shim / "__init__.py").write_text("raise ModuleNotFoundError(\"No module named 'ray'\", name='ray')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(shim.parent), str(ROOT)])}
    out = tmp_path / "out"
    done = run(pairs / "left", pairs / "right", *GEOMETRY, "--ray", "-o", out, env=env)
    assert done.returncode == 2
    assert done.stderr.splitlines() == [
        "rresm-infer: error: --ray needs Ray, which is not installed: pip install 'rresm-infer[ray]'"]
    assert not out.exists() or not any(out.iterdir())


def test_the_command_and_its_ray_module_import_no_ray_until_asked():
    code = "import sys, rresm_infer.cli, rresm_infer.ray_batch; print(sorted(m for m in sys.modules if m == 'ray'))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


@pytest.fixture
def cluster(tmp_path):
    """A Ray head of 2 CPUs started as a cluster's is (``ray start --head``), its host:port; stopped after."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ray_cli = Path(sys.executable).with_name("ray")
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    started = subprocess.run([str(ray_cli), "start", "--head", "--port", str(port), "--num-cpus", "2",
                              "--include-dashboard", "false", "--disable-usage-stats"],
                             capture_output=True, text=True, timeout=RUN_TIMEOUT_S, env=env)
    assert started.returncode == 0, started.stderr
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([str(ray_cli), "stop", "--force"], capture_output=True, timeout=RUN_TIMEOUT_S, env=env)


@needs_ray
def test_a_job_joins_a_running_cluster_and_fits_itself_to_it(pairs, serial, cluster, tmp_path):
    out = tmp_path / "out"
    done = run(pairs / "left", pairs / "right", *GEOMETRY, "--ray-address", cluster, "--workers", "2",
               "--threads-per-worker", "1", "--json", "-o", out)
    assert done.returncode == 0, done.stderr
    doc = json.loads(done.stdout)
    assert doc["ray"]["address"] == cluster and doc["ray"]["workers"] == 2 and len(doc["pairs"]) == PAIRS
    assert_same_as_serial(out, serial)
    # The cluster has 2 CPUs: 3 one-thread workers are refused before any pair runs, not left waiting for room.
    done = run(pairs / "left", pairs / "right", *GEOMETRY, "--ray-address", cluster, "--workers", "3",
               "--threads-per-worker", "1", "-o", tmp_path / "three")
    assert done.returncode == 2
    assert done.stderr.splitlines() == [f"rresm-infer: error: Ray at {cluster} has 2 CPUs, 3 workers need 3; give "
                                        "fewer --workers or --threads-per-worker"]
    assert not (tmp_path / "three").exists() or not any((tmp_path / "three").glob("*.png"))


@needs_ray
def test_an_address_nothing_listens_on_is_one_line_at_once(pairs, tmp_path):
    import socket

    with socket.socket() as s:  # a port that was free a moment ago, and is closed again
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    done = run(pairs / "left", pairs / "right", *GEOMETRY, "--ray-address", f"127.0.0.1:{port}", "-o", tmp_path)
    assert done.returncode == 2
    assert done.stderr.splitlines() == [f"rresm-infer: error: cannot reach Ray at 127.0.0.1:{port} (Connection "
                                        "refused); is the cluster's head running there?"]
    assert time.monotonic() - start < 60  # Ray itself would retry for minutes


def test_workers_without_ray_is_a_usage_error(pairs, tmp_path):
    done = run(pairs / "left", pairs / "right", *GEOMETRY, "--workers", "2", "-o", tmp_path / "out")
    assert done.returncode == 2
    assert done.stderr.splitlines() == ["rresm-infer: error: --workers needs --ray or --ray-address"]


def _record(manifest, stem: str, contents: dict[str, bytes]) -> None:
    for name, data in contents.items():
        (manifest.path.parent / name).write_bytes(data)
    manifest.record(stem, f"/in/left/{stem}.png", f"/in/right/{stem}.png", contents)


def test_a_pair_is_complete_only_while_its_files_are_as_recorded(tmp_path):
    from rresm_infer.manifest import Manifest

    settings = {"preset": "fast", "sizes": (1, 2)}
    _record(Manifest(tmp_path, settings), "a", {"a_depth.png": b"depth", "a_disparity.png": b"disp"})
    reopened = Manifest(tmp_path, settings)
    assert reopened.is_complete("a", "/in/left/a.png", "/in/right/a.png")
    assert not reopened.is_complete("a", "/in/left/other.png", "/in/right/a.png")  # other inputs, same stem
    assert not reopened.is_complete("b", "/in/left/b.png", "/in/right/b.png")
    (tmp_path / "a_disparity.png").write_bytes(b"dis!")  # same size, other content: the sha256 tells
    assert not Manifest(tmp_path, settings).is_complete("a", "/in/left/a.png", "/in/right/a.png")
    (tmp_path / "a_disparity.png").unlink()
    assert not Manifest(tmp_path, settings).is_complete("a", "/in/left/a.png", "/in/right/a.png")


def test_a_manifest_line_cut_short_is_ignored_and_the_next_one_stands_alone(tmp_path):
    from rresm_infer.manifest import Manifest

    manifest = Manifest(tmp_path, {"preset": "fast"})
    _record(manifest, "a", {"a_depth.png": b"1"})
    _record(manifest, "b", {"b_depth.png": b"22"})
    path = tmp_path / MANIFEST_NAME
    path.write_bytes(path.read_bytes()[:-20])  # a crash in the middle of b's line
    resumed = Manifest(tmp_path, {"preset": "fast"})
    assert sorted(resumed.pairs) == ["a"]
    _record(resumed, "b", {"b_depth.png": b"22"})
    again = Manifest(tmp_path, {"preset": "fast"})
    assert all(again.is_complete(s, f"/in/left/{s}.png", f"/in/right/{s}.png") for s in ("a", "b"))
    assert len(path.read_text().splitlines()) == 4  # settings, a, the cut line, b


def test_a_manifest_of_other_settings_or_none_at_all_is_refused(tmp_path):
    from rresm_infer.errors import RRESMError
    from rresm_infer.manifest import Manifest

    _record(Manifest(tmp_path, {"preset": "fast", "ply": False}), "a", {"a_depth.png": b"1"})
    with pytest.raises(RRESMError, match=r"rresm_manifest.jsonl: was written by a job with other settings \(ply: "
                                         r"False there, True now\)"):
        Manifest(tmp_path, {"preset": "fast", "ply": True})
    (tmp_path / MANIFEST_NAME).write_text("a_depth.png\n")
    with pytest.raises(RRESMError, match="is not an rresm-infer manifest"):
        Manifest(tmp_path, {"preset": "fast", "ply": False})
