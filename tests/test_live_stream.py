"""Live depth: the one-frame slot (rresm_infer/live.py), and rresm-stream through the real command in a subprocess
with pyigtl clients on 127.0.0.1. Every loop here is bounded in time and stops by itself."""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from rresm_infer.live import Frame, LatestFrame, LiveDepth

pyigtl = pytest.importorskip("pyigtl")

SAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sample"
CALIB = SAMPLE / "endoscope_calibration.yaml"


def test_the_slot_keeps_the_newest_frame_and_counts_the_rest_as_dropped():
    slot = LatestFrame()
    for i in range(5):
        slot.put(Frame(i, np.zeros(1), np.zeros(1), float(i)))
    assert slot.take().index == 4 and (slot.read, slot.dropped) == (5, 4)
    assert slot.take(timeout=0.01) is None  # empty, not closed: waited and gave up
    slot.put(Frame(5, np.zeros(1), np.zeros(1), 5.0))
    slot.close()
    assert slot.take().index == 5 and slot.take() is None  # what was there, then the end


def test_a_reader_error_reaches_the_consumer():
    slot = LatestFrame()
    slot.close(ValueError("camera unplugged"))
    with pytest.raises(ValueError, match="unplugged"):
        slot.take()


def test_a_source_faster_than_the_estimator_is_dropped_not_queued():
    """A stub estimator that takes 20 ms; 200 frames as fast as they come: a few computed, the rest dropped, each
    result the newest frame at the time it was taken, and nothing lost track of."""

    class Slow:
        def predict(self, left, right, rows=None):
            time.sleep(0.02)
            return int(left[0])

    frames = ((i, np.array([i]), np.array([i])) for i in range(200))
    live = LiveDepth(Slow(), frames, fps=2000)  # a camera at 2 kHz: 40 frames per computed pair
    results = list(live)
    assert results[-1].index == 199 and 3 < len(results) < 100
    assert live.slot.read == 200 and live.slot.dropped == 200 - len(results)
    assert [r.result for r in results] == [r.index for r in results]
    assert all(b.index > a.index for a, b in zip(results, results[1:]))
    assert all(r.latency_ms >= 20 for r in results)


def stacked_video(path: Path, frames: int) -> Path:
    """A vertically stacked MJPG clip of the sample pair, both views shifted down by i % 5 px in frame i."""
    left, right = cv2.imread(str(SAMPLE / "left.png")), cv2.imread(str(SAMPLE / "right.png"))
    h, w = left.shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, 2 * h))
    for i in range(frames):
        shift = np.float32([[1, 0, 0], [0, 1, i % 5]])
        writer.write(np.vstack([cv2.warpAffine(v, shift, (w, h), borderMode=cv2.BORDER_REPLICATE)
                                for v in (left, right)]))
    writer.release()
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """rresm-stream in a subprocess; ``listening`` waits for its first stderr line."""

    def __init__(self, *args, port: int):
        self.port = port
        self.proc = subprocess.Popen([sys.executable, "-m", "rresm_infer.igtl", *map(str, args), "--port", str(port)],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def listening(self, timeout: float = 60) -> None:
        end = time.time() + timeout
        while time.time() < end and not any("listening" in line for line in self.lines):
            assert self.proc.poll() is None, self.lines
            time.sleep(0.05)
        assert any("listening" in line for line in self.lines), self.lines

    def wait(self, timeout: float = 120) -> int:
        rc = self.proc.wait(timeout)
        self._reader.join(5)
        return rc


class PolyData(pyigtl.messages.MessageBase):
    """POLYDATA as OpenIGTLink's spec lays it out (pyigtl 0.3 receives none): ten big-endian uint32 counts and
    sizes, then the points (big-endian float32 x, y, z) and the vertex cells (big-endian uint32), here only."""

    def _unpack_content(self, content):
        counts = np.frombuffer(content[:40], ">u4")
        n, size_vertices = int(counts[0]), int(counts[2])
        assert counts[3:].tolist() == [0] * 7  # no lines, polygons, strips or attributes
        self.points = np.frombuffer(content[40:40 + 12 * n], ">f4").reshape(n, 3)
        self.cells = np.frombuffer(content[40 + 12 * n:40 + 12 * n + size_vertices], ">u4").reshape(-1, 2)
        assert int(counts[1]) == len(self.cells)


pyigtl.messages.message_type_to_class_constructor.setdefault("POLYDATA", PolyData)


def receive(port: int, frames: int, timeout: float = 90) -> dict[int, dict[str, object]]:
    """Messages of at least ``frames`` whole frames, by source frame index (the RRESM_Frame JSON), paired by their
    common timestamp; a POLYDATA as (points, cells)."""
    client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
    by_stamp: dict[float, dict[str, object]] = {}
    end = time.time() + timeout
    try:
        while time.time() < end:
            for m in client.get_latest_messages():
                value = (m.points, m.cells) if isinstance(m, PolyData) else m
                by_stamp.setdefault(round(m.timestamp, 3), {})[m.device_name] = value
            whole = {k: v for k, v in by_stamp.items() if {"RRESM_Depth", "RRESM_Left", "RRESM_Frame"} <= set(v)}
            if len(whole) >= frames:
                break
            time.sleep(0.005)
    finally:
        client.stop()
    return {json.loads(v["RRESM_Frame"].string)["index"]: v for v in whole.values()}


def test_depth_and_left_arrive_and_equal_predict_on_the_same_frames(tmp_path):
    from rresm_infer import DepthEstimator, iter_stereo_video

    video = stacked_video(tmp_path / "clip.avi", 12)
    port = free_port()
    server = Server(video, "--stacked", "vertical", "--calib", CALIB, "--preset", "fast", "--fps", 2, port=port)
    server.listening()
    got = receive(port, 3)
    assert server.wait() == 0, server.lines
    assert len(got) >= 3, sorted(got)
    frames = {i: (l, r) for i, l, r in iter_stereo_video(video, stacked="vertical")}
    estimator = DepthEstimator(calibration=CALIB, preset="fast")
    for index, messages in got.items():
        expected = estimator.predict(*frames[index])
        depth = messages["RRESM_Depth"].image[0]
        want = np.where(expected.valid, np.nan_to_num(expected.depth), 0.0)
        np.testing.assert_allclose(depth, want, atol=1e-3, rtol=0)
        assert 70 < float(np.median(depth[depth > 0])) < 100  # the sample's tissue is ~83 mm away
        np.testing.assert_array_equal(messages["RRESM_Left"].image[0], expected.rectified_left[..., ::-1])
        matrix = messages["RRESM_Depth"].ijk_to_world_matrix
        assert matrix[0, 0] == pytest.approx(float(np.median(depth[depth > 0])) / expected.focal_px, rel=1e-3)
    status = [line for line in server.lines if "frames in" in line]
    assert status
    # Every frame read is either computed or dropped (how many are dropped depends on the machine's load, not on
    # the code), and every frame the client got was computed.
    counts = dict(re.findall(r"(frames in|computed|dropped) (\d+)", status[-1]))
    read, computed, dropped = (int(counts[k]) for k in ("frames in", "computed", "dropped"))
    assert read == 12 and computed + dropped == 12 and computed >= len(got), status[-1]


def test_a_late_client_gets_the_next_frames_and_a_vanished_one_stops_nothing(tmp_path):
    video = stacked_video(tmp_path / "clip.avi", 16)
    port = free_port()
    server = Server(video, "--stacked", "vertical", "--calib", CALIB, "--preset", "fast", "--fps", 3,
                    "--points", 1000, port=port)
    server.listening()
    # One client comes and goes without reading; it must not stall the server nor leave a traceback.
    quitter = socket.create_connection(("127.0.0.1", port))
    time.sleep(1.0)
    quitter.close()
    time.sleep(0.5)
    got = receive(port, 2)  # the late client
    assert len(got) >= 2 and min(got) >= 2, sorted(got)  # it did not get the frames from before it came
    assert server.wait() == 0
    from rresm_infer import DepthEstimator, iter_stereo_video

    index = min(got)
    frame = next((l, r) for i, l, r in iter_stereo_video(video, stacked="vertical") if i == index)
    expected = DepthEstimator(calibration=CALIB, preset="fast").predict(*frame).points()
    step = -(-len(expected) // 1000)
    points, cells = got[index]["RRESM_Points"]
    assert len(points) <= 1000 and len(points) == len(expected[::step])
    np.testing.assert_allclose(points, expected[::step], atol=1e-3)
    np.testing.assert_array_equal(cells, np.stack([np.ones(len(points)), np.arange(len(points))], 1))
    assert not any("Traceback" in line for line in server.lines), server.lines


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_the_server_with_128_plus_its_number(tmp_path, signum):
    video = stacked_video(tmp_path / "clip.avi", 200)
    server = Server(video, "--stacked", "vertical", "--calib", CALIB, "--preset", "fast", "--fps", 5,
                    port=free_port())
    server.listening()
    time.sleep(1.0)
    start = time.time()
    server.proc.send_signal(signum)
    rc = server.wait(30)
    assert rc == 128 + signum and time.time() - start < 3.0  # the bound catches a hang; a pair is ~0.2 s
    assert server.lines[-1] == f"rresm-stream: error: stopped by {signal.Signals(signum).name}", server.lines


def test_a_port_in_use_is_refused_in_one_line(tmp_path):
    video = stacked_video(tmp_path / "clip.avi", 2)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        done = subprocess.run([sys.executable, "-m", "rresm_infer.igtl", str(video), "--stacked", "vertical",
                               "--calib", str(CALIB), "--port", str(port)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip() == f"rresm-stream: error: port {port} is in use (another server, or an earlier rresm-stream)"


def test_without_pyigtl_the_extra_is_named_in_one_line(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    (tmp_path / "pyigtl.py").write_text("raise ImportError('not installed')\n")
    done = subprocess.run([sys.executable, "-m", "rresm_infer.igtl", "x.avi", "--calib", str(CALIB)],
                          capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 2
    assert done.stderr.strip() == "rresm-stream: error: rresm-stream needs pyigtl: pip install 'rresm-infer[stream]'"


SOAK = """
import json, os, sys, time
import cv2, numpy as np, pyigtl
from rresm_infer import DepthEstimator
from rresm_infer.igtl import Publisher, frame_messages
from rresm_infer.live import LiveDepth

def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024

seconds, port, sample, calib = float(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
left, right = cv2.imread(sample + "/left.png"), cv2.imread(sample + "/right.png")

def camera():
    end, i = time.time() + seconds, 0
    while time.time() < end:
        yield i, left, right
        i += 1

publisher = Publisher(port)
client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
live = LiveDepth(DepthEstimator(calibration=calib, preset="fast"), camera(), fps=30.0)
computes, received, rss_at_10, start = [], 0, None, time.time()
for result in live:
    publisher.publish(frame_messages(result))
    computes.append(sum(result.result.timings.values()))
    received += sum(m.device_name == "RRESM_Depth" for m in client.get_latest_messages())
    if rss_at_10 is None and time.time() - start > 10:
        rss_at_10 = rss_mb()
client.stop()
publisher.close()
print(json.dumps({"growth_mb": rss_mb() - rss_at_10, "median_compute_ms": float(np.median(computes)),
                  "median_latency_ms": live.median_latency_ms, "read": live.slot.read, "computed": live.computed,
                  "dropped": live.slot.dropped, "received": received, "sent": publisher.sent}))
"""


@pytest.mark.slow
def test_soak_a_source_faster_than_the_estimator_for_a_minute():
    """The sample pair as a 30 fps camera for RRESM_SOAK_SECONDS (60), through LiveDepth and the OpenIGTLink
    publisher to a pyigtl client on 127.0.0.1, in a process of its own (so that its memory is its own): latency
    stays within two frame times of the compute time, memory stays flat after the first 10 s, and every frame is
    either computed or counted as dropped."""
    seconds = float(os.environ.get("RRESM_SOAK_SECONDS", "60"))
    done = subprocess.run([sys.executable, "-c", SOAK, str(seconds), str(free_port()), str(SAMPLE), str(CALIB)],
                          capture_output=True, text=True, timeout=seconds + 120)
    assert done.returncode == 0, done.stderr[-2000:]
    stats = json.loads(done.stdout.strip().splitlines()[-1])
    assert stats["median_latency_ms"] <= stats["median_compute_ms"] + 2 * 1000 / 30 + 20, stats
    assert stats["growth_mb"] < 50, stats
    assert stats["read"] == stats["computed"] + stats["dropped"] and stats["dropped"] > stats["computed"], stats
    assert stats["received"] > 0.5 * stats["computed"] and stats["sent"] > 0.5 * stats["computed"], stats


def test_the_example_client_prints_each_frames_median(tmp_path):
    video = stacked_video(tmp_path / "clip.avi", 10)
    port = free_port()
    server = Server(video, "--stacked", "vertical", "--calib", CALIB, "--preset", "fast", "--fps", 2, port=port)
    server.listening()
    example = Path(__file__).resolve().parents[1] / "examples" / "igtl_client.py"
    done = subprocess.run([sys.executable, str(example), "--port", str(port), "--frames", "2", "--timeout", "60"],
                          capture_output=True, text=True, timeout=120)
    assert server.wait() == 0
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 2
    for line in lines:
        median = float(line.split("median depth ")[1].split(" mm")[0])
        assert 70 < median < 100, line  # the sample is ~83 mm away


def test_later_frames_reuse_the_first_frames_row_fit(tmp_path):
    """The sample's rows need re-aligning; after the first pair, LiveDepth applies that pair's fit (no tracking):
    the same fit object on every result, and the right view resampled as the first one was."""
    from rresm_infer import DepthEstimator

    left, right = cv2.imread(str(SAMPLE / "left.png")), cv2.imread(str(SAMPLE / "right.png"))
    live = LiveDepth(DepthEstimator(calibration=CALIB, preset="fast"), ((i, left, right) for i in range(4)), fps=4)
    results = list(live)
    assert len(results) >= 2 and live.rows is results[0].result.rows is not None
    assert all(r.result.rows is live.rows for r in results[1:])
    np.testing.assert_array_equal(results[-1].result.rectified_right, results[0].result.rectified_right)


def test_a_folder_source_names_each_file_it_skips(tmp_path):
    """rresm-stream silences the SDK's log (it prints its own lines): a folder entry left out is still said, once,
    on stderr, as rresm-infer says it, and the good pair streams."""
    left, right = tmp_path / "left", tmp_path / "right"
    left.mkdir()
    right.mkdir()
    for folder, view in ((left, "left.png"), (right, "right.png")):
        (folder / "a.png").write_bytes((SAMPLE / view).read_bytes())
    (left / "b.png").symlink_to(tmp_path / "nowhere.png")  # a broken link
    (right / "b.png").write_bytes((SAMPLE / "right.png").read_bytes())
    server = Server(left, right, "--calib", CALIB, "--preset", "fast", "--fps", 5, port=free_port())
    assert server.wait() == 0, server.lines
    skipped = [line for line in server.lines if "skipped" in line]
    assert len(skipped) == 2, server.lines
    assert any(str(left / "b.png") in line and "broken" in line for line in skipped), skipped
    assert any(str(right / "b.png") in line and "partner" in line for line in skipped), skipped
    assert all(line.startswith("rresm-stream: warning: skipped ") for line in skipped)
    status = [line for line in server.lines if "frames in" in line]
    assert status and "frames in 1," in status[-1], status
