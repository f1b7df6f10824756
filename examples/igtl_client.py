"""Receive live depth from ``rresm-stream`` with pyigtl and print each frame's median depth and latency.

    rresm-stream rgb.mp4 --stacked vertical --calib endoscope_calibration.yaml &
    python examples/igtl_client.py [--port 18944] [--frames 10]
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=18944)
    p.add_argument("--frames", type=int, default=10, help="stop after this many frames")
    p.add_argument("--timeout", type=float, default=60.0, help="give up after this many seconds")
    args = p.parse_args()
    try:
        import pyigtl
    except ImportError:
        print("igtl_client: error: needs pyigtl: pip install 'rresm-infer[stream]'", file=sys.stderr)
        return 2
    client = pyigtl.OpenIGTLinkClient(args.host, args.port)
    seen, end = 0, time.time() + args.timeout
    depth = None
    try:
        while seen < args.frames and time.time() < end:
            for m in client.get_latest_messages():
                if m.device_name == "RRESM_Depth":
                    depth = m.image[0]  # (k=1, j=rows, i=columns): mm, 0 where not valid
                elif m.device_name == "RRESM_Frame" and depth is not None:
                    about = json.loads(m.string)
                    valid = depth[depth > 0]
                    median = f"{np.median(valid):.1f} mm" if valid.size else "no valid depth"
                    late = (time.time() - about["captured"]) * 1e3
                    print(f"frame {about['index']}: median depth {median}, {valid.size / depth.size:.0%} valid, "
                          f"{late:.0f} ms after capture", flush=True)
                    seen, depth = seen + 1, None
            time.sleep(0.005)
    finally:
        client.stop()
    if seen == 0:
        print(f"igtl_client: error: no depth from {args.host}:{args.port} in {args.timeout:g} s", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
