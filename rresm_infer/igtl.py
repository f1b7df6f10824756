"""``rresm-stream``: live depth to 3D Slicer (or any OpenIGTLink client) over OpenIGTLink, with ``pyigtl``.

Per computed pair the server sends IMAGE ``RRESM_Depth`` (float32 mm on the rectified-left grid, 0 where not
valid), IMAGE ``RRESM_Left`` (the rectified left view, uint8 RGB), IMAGE ``RRESM_Confidence`` (float32 in [0, 1]),
STRING ``RRESM_Frame`` (JSON: the source frame's index, its capture and publish times, the network size, its
source: network or warm) and, with ``--points``, POLYDATA ``RRESM_Points`` (valid points in mm, rectified-left
camera frame, decimated to a budget).
Every message of one frame carries that frame's capture time as its timestamp. The protocol is pyigtl's; what is ours is when messages are sent: a sender thread holds one frame's
messages at most, so a slow or absent client costs dropped frames, never memory or the compute loop's time.
``pip install 'rresm-infer[stream]'``.
"""
from __future__ import annotations

import errno
import json
import logging
import re
import signal
import socket
import socketserver
import struct
import sys
import threading
import time
from pathlib import Path

import click
import numpy as np

from .cli import (WARM_START_OPTION, OneLineErrors, build_estimator, estimator_options, quiet_sdk_log,
                  raise_stopped)
from .errors import RRESMError

log = logging.getLogger(__name__)

PROG = "rresm-stream"
DEFAULT_PORT = 18944  # OpenIGTLink's registered port, Slicer's default
DEVICES = ("RRESM_Depth", "RRESM_Left", "RRESM_Confidence", "RRESM_Points", "RRESM_Frame")
# How long a client may take to receive one frame's messages before the frame is given up (it then gets the next).
SEND_TIMEOUT_S = 2.0


class StreamError(RRESMError):
    """The stream cannot start: the extra is missing, or the port is taken."""


def require_pyigtl():
    try:
        import pyigtl
    except ImportError:
        raise StreamError("rresm-stream needs pyigtl: pip install 'rresm-infer[stream]'") from None
    return pyigtl


def image_to_camera(result, reference_mm: float) -> np.ndarray:
    """4x4 ijk -> rectified-left camera frame (mm; x right, y down, z forward) that lays the image's pixels on the
    plane z = ``reference_mm`` where the camera sees them: pixel (i, j) at ((i - cx) s, (j - cy) s, z), s = z / f.
    A point at that depth lies on its own pixel; the POLYDATA carries the true 3-D positions."""
    q = result.Q
    cx, cy, f = -q[0, 3], -q[1, 3], q[2, 3]
    s = reference_mm / f
    return np.array([[s, 0, 0, -cx * s], [0, s, 0, -cy * s], [0, 0, 1, reference_mm], [0, 0, 0, 1]], np.float64)


def frame_messages(live, points: int = 0) -> list:
    """The OpenIGTLink messages of one :class:`rresm_infer.live.LiveResult` (its capture time as their timestamp)."""
    pyigtl = require_pyigtl()
    r = live.result
    depth = np.where(r.valid, np.nan_to_num(r.depth, nan=0.0), 0.0).astype(np.float32)
    reference = float(np.median(depth[r.valid])) if r.valid.any() else 100.0
    matrix = image_to_camera(r, reference)
    rgb = r.rectified_left[..., ::-1] if r.color_order == "BGR" else r.rectified_left
    stamp = live.captured
    out = [
        pyigtl.ImageMessage(depth[None], ijk_to_world_matrix=matrix, timestamp=stamp, device_name=DEVICES[0]),
        pyigtl.ImageMessage(np.ascontiguousarray(rgb)[None], ijk_to_world_matrix=matrix, timestamp=stamp,
                            device_name=DEVICES[1]),
    ]
    if r.confidence is not None:
        out.append(pyigtl.ImageMessage(np.ascontiguousarray(r.confidence, np.float32)[None],
                                       ijk_to_world_matrix=matrix, timestamp=stamp, device_name=DEVICES[2]))
    if points > 0:
        xyz = r.points()
        xyz = xyz[:: max(1, -(-len(xyz) // points))]  # every k-th valid point, row-major: at most ``points``
        out.append(point_cloud_message(pyigtl, xyz, stamp))
    # Last, so that a client that has it has the whole frame.
    about = {"index": live.index, "captured": live.captured, "published": live.published,
             "network_size": list(r.network_size) if r.network_size else None, "preset": r.preset, "source": r.source,
             "median_depth_mm": reference if r.valid.any() else None, "valid_fraction": float(r.valid.mean())}
    out.append(pyigtl.StringMessage(json.dumps(about), timestamp=stamp, device_name=DEVICES[4]))
    return out


def point_cloud_message(pyigtl, xyz: np.ndarray, timestamp: float):
    """POLYDATA ``RRESM_Points``: the points and one vertex cell per point, so that a viewer draws them.

    pyigtl 0.3 packs the vertex cells in the machine's byte order where OpenIGTLink's are big-endian, so the
    message is packed by pyigtl without them and the cells are added after its points, with their count and size
    in its header (the protocol's fields 2 and 3)."""

    class PointCloud(pyigtl.PolyDataMessage):
        def _pack_content(self):
            body = bytearray(super()._pack_content())
            cells = np.stack([np.ones(len(xyz)), np.arange(len(xyz))], 1).astype(">u4")  # (1, point id) each
            struct.pack_into("> I I", body, 4, len(xyz), cells.nbytes)
            return bytes(body) + cells.tobytes()

    return PointCloud(points=np.ascontiguousarray(xyz, np.float32), timestamp=timestamp, device_name=DEVICES[3])


class _ClientHandler(socketserver.BaseRequestHandler):
    """pyigtl's server loop for one client, ending when the client leaves: pyigtl's own prints a traceback for
    every vanished client and keeps a closed socket (and the server) busy until something is sent."""

    def handle(self) -> None:
        server, sock = self.server, self.request
        server._connected = True
        sock.settimeout(0.01)
        log.info("client %s:%d connected", *self.client_address[:2])
        try:
            while not server.communication_thread_stop_requested:
                try:
                    peek = sock.recv(1, socket.MSG_PEEK)
                except socket.timeout:
                    peek = None
                if peek == b"":
                    break  # the client closed its end
                if peek:
                    server._receive_message_from_socket(sock)
                while server._send_queued_message_from_socket(sock):
                    pass
        except OSError as e:
            log.info("client %s:%d left: %s", *self.client_address[:2], e)
        finally:
            server._connected = False
            with server.lock_outgoing_messages:  # what was meant for this client is not kept for the next
                server.outgoing_messages.clear()


class Publisher:
    """An OpenIGTLink server on ``port`` (127.0.0.1 unless ``host`` says otherwise) with a one-frame slot.

    ``publish(messages)`` replaces whatever frame is waiting; a sender thread hands the newest frame to the
    connected client and waits until it is sent (at most SEND_TIMEOUT_S). Without a client frames are dropped.
    """

    def __init__(self, port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> None:
        pyigtl = require_pyigtl()
        try:
            server = pyigtl.OpenIGTLinkServer(port=port, local_server=host == "127.0.0.1", iface=host,
                                              start_now=False)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise StreamError(f"port {port} is in use (another server, or an earlier rresm-stream)") from None
            raise StreamError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
        server.RequestHandlerClass = _ClientHandler
        self.server = server
        self.sent = 0
        self.dropped = 0
        self._slot: list | None = None
        self._ready = threading.Condition()
        self._closing = False
        self._serving = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05},
                                         name="rresm-igtl-server", daemon=True)
        self._sender = threading.Thread(target=self._send_loop, name="rresm-igtl-sender", daemon=True)
        self._serving.start()
        self._sender.start()

    @property
    def connected(self) -> bool:
        return self.server.is_connected()

    def publish(self, messages: list) -> None:
        with self._ready:
            if self._slot is not None:
                self.dropped += 1
            self._slot = messages
            self._ready.notify()

    def _send_loop(self) -> None:
        while True:
            with self._ready:
                self._ready.wait_for(lambda: self._slot is not None or self._closing)
                if self._slot is None:
                    return
                messages, self._slot = self._slot, None
            if not self.connected:
                self.dropped += 1
                continue
            for m in messages:
                self.server.send_message(m, wait=False)
            if self._drained(SEND_TIMEOUT_S):
                self.sent += 1
            else:
                self.dropped += 1

    def _drained(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self.server.lock_outgoing_messages:
                if not self.server.outgoing_messages:
                    return True
            if not self.connected:
                return False
            time.sleep(0.002)
        with self.server.lock_outgoing_messages:  # a client too slow for this frame: it gets the next one
            self.server.outgoing_messages.clear()
        return False

    def close(self, flush_s: float = 1.0) -> None:
        """Send what is waiting (at most ``flush_s``), then stop serving."""
        with self._ready:
            self._closing = True
            self._ready.notify_all()
        self._sender.join(flush_s + SEND_TIMEOUT_S)
        self.server.communication_thread_stop_requested = True
        self.server.shutdown()
        self.server.server_close()


class _StreamCommand(OneLineErrors):
    prog = PROG
    stopped_message = "stopped by {signal}"


@click.command(cls=_StreamCommand, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="rresm-infer", prog_name=PROG)
@click.argument("source")
@click.argument("right", required=False)
@estimator_options
@click.option("--stacked", type=click.Choice(["vertical", "horizontal"]),
              help="SOURCE is one video (or one camera) with both views per frame (vertical: left on top).")
@click.option("--port", type=click.IntRange(1, 65535), default=DEFAULT_PORT, show_default=True,
              help="OpenIGTLink port to listen on (127.0.0.1).")
@click.option("--frames", type=click.IntRange(min=1), default=None, help="Stop after computing N pairs.")
@click.option("--fps", type=click.FloatRange(min=0), default=None,
              help="Read a file source at this rate (a camera's); 0: as fast as it decodes.  [default: the file's]")
@click.option("--points", type=click.IntRange(min=0), default=0, show_default=True,
              help="Also send POLYDATA RRESM_Points with at most this many valid points (0: none).")
@WARM_START_OPTION
def main(source, right, stacked, port, frames, fps, points, warm_start, **estimator) -> None:
    """Live depth over OpenIGTLink: SOURCE [RIGHT] are two videos, one stacked video (--stacked), two camera
    indices (0 1), one side-by-side camera (0 --stacked horizontal) or two folders of images.

    Sends RRESM_Depth (float32 mm, 0 = not valid), RRESM_Left (uint8 RGB) and RRESM_Confidence (float32) per
    computed pair, newest frame first: frames that arrive while a pair is computed replace each other. One status
    line per second on stderr, and each distinct warning once."""
    from .live import LiveDepth, source_frames

    quiet_sdk_log()
    require_pyigtl()
    if estimator["calib"] is None:
        raise click.UsageError("--calib is needed: depth in mm needs the cameras' calibration")
    if right is not None and Path(str(source)).is_dir():  # the SDK log is silenced here: the command says it
        from .cli import folder_pairs

        for path, why in folder_pairs(Path(str(source)), Path(str(right)))[1]:
            click.echo(f"{PROG}: warning: skipped {path}: {why}", err=True)
    frames_in, file_fps = source_frames(source, right, stacked)
    live = LiveDepth(build_estimator(**estimator), frames_in, fps=file_fps if fps is None else fps,
                     max_frames=frames, warm_start=warm_start)
    publisher = Publisher(port)
    for s in (signal.SIGINT, signal.SIGTERM):  # pyigtl's server installs handlers of its own; ours stop the loop
        signal.signal(s, raise_stopped)
    click.echo(f"{PROG}: listening on 127.0.0.1:{port}", err=True)
    last, warned = time.monotonic(), set()
    try:
        for result in live:
            publisher.publish(frame_messages(result, points))
            for w in result.result.warnings:  # each kind once: a video repeats them, with other numbers
                kind = re.sub(r"\d[\d.]*", "#", w)
                if kind not in warned:
                    click.echo(f"{PROG}: warning: frame {result.index}: {w}", err=True)
                    warned.add(kind)
            if time.monotonic() - last >= 1.0:
                last = time.monotonic()
                click.echo(f"{PROG}: {live.status()}, sent {publisher.sent}", err=True)
    finally:
        live.close()
        publisher.close()
    click.echo(f"{PROG}: {live.status()}, sent {publisher.sent}", err=True)


if __name__ == "__main__":
    sys.exit(main())
