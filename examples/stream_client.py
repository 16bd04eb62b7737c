"""Watch the LIMPACT telemetry stream from a script: rate and latency, once a second.

Gets a bearer token (``POST /api/v1/auth/token``), opens ``/api/v1/stream`` (docs/stream.md),
optionally subscribes to some channels, decodes the binary sample frames with numpy and prints,
every second, the samples and frames received, the gaps (frames dropped, samples missing) and
the latency of the newest sample (now - (epoch_unix_s + t_s)), median and largest. At the end
it prints one summary line starting with ``summary``::

    python examples/stream_client.py --url http://127.0.0.1:8000 --user alice \\
        --password-file ~/.limpact-pw --seconds 10 --channels q_q4 tau_meas_q4

Needs ``httpx``, ``numpy`` and ``websockets`` (all dependencies of the server).
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from websockets.sync.client import connect

HEADER = struct.Struct("<4sHHIIIHHd")  # magic, version, flags, seq, dropped, n, c, 0, epoch


def decode(buf: bytes) -> tuple[int, int, int, np.ndarray, np.ndarray]:
    """One sample frame: (seq, dropped total, flags, t_s (n,), values (c, n))."""
    magic, version, flags, seq, dropped, n, c, _, _epoch = HEADER.unpack_from(buf, 0)
    if magic != b"LMS1" or version != 1:
        raise ValueError(f"not a version 1 sample frame (magic {magic!r}, version {version})")
    off = HEADER.size + -(-2 * c // 8) * 8
    t = np.frombuffer(buf, dtype="<f8", count=n, offset=off)
    vals = np.frombuffer(buf, dtype="<f4", count=n * c, offset=off + 8 * n).reshape(c, n)
    return seq, dropped, flags, t, vals


def token(url: str, user: str, password: str) -> str:
    """A bearer token for ``user``."""
    r = httpx.post(
        f"{url}/api/v1/auth/token", data={"username": user, "password": password}, timeout=30
    )
    if r.status_code != 200:
        raise SystemExit(f"login refused ({r.status_code}): {r.text[:300]}")
    return str(r.json()["access_token"])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", required=True, help="the server, e.g. http://127.0.0.1:8000")
    p.add_argument("--user", required=True, help="user name")
    p.add_argument("--password-file", required=True, type=Path, help="file with the password")
    p.add_argument("--seconds", type=float, default=10.0, help="how long to watch (s)")
    p.add_argument("--channels", nargs="*", default=None, help="channel names (default all)")
    p.add_argument("--max-fps", type=int, default=60, help="frames per second, 1..60")
    args = p.parse_args(argv)
    password = args.password_file.read_text(encoding="utf-8").strip()
    url = args.url.rstrip("/")
    bearer = token(url, args.user, password)
    ws_url = "ws" + url[len("http") :] + "/api/v1/stream"
    epoch = 0.0
    rate = 0.0
    samples = frames = dropped = missing = 0
    total_samples = total_frames = 0
    lat_all: list[float] = []
    lat_sec: list[float] = []
    last_seq: int | None = None
    last_t: float | None = None
    end = time.monotonic() + args.seconds
    next_print = time.monotonic() + 1.0
    with connect(ws_url, additional_headers={"Authorization": f"Bearer {bearer}"}) as ws:
        sub: dict[str, Any] = {"type": "subscribe", "channels": args.channels}
        sub["max_fps"] = args.max_fps
        ws.send(json.dumps(sub))
        while time.monotonic() < end:
            try:
                msg = ws.recv(timeout=max(0.01, min(1.0, end - time.monotonic())))
            except TimeoutError:
                continue
            if isinstance(msg, str):
                m = json.loads(msg)
                if m["type"] == "hello":
                    epoch, rate = float(m["epoch_unix_s"]), float(m["rate_hz"])
                    last_seq = last_t = None
                    print(f"hello: station {m['station']}, {rate:g} Hz, {len(m['channels'])} ch")
                elif m["type"] == "error":
                    print(f"error: {m['detail']}", file=sys.stderr)
                    return 2
                elif m["type"] == "dropped":
                    print(f"dropped: {m['frames']} frames (total {m['total']})")
                continue
            seq, _dropped_total, flags, t, _vals = decode(msg)
            if not t.size:
                continue
            now = time.time()
            if last_seq is not None and seq != last_seq + 1:
                dropped += seq - last_seq - 1
            if last_t is not None and rate and not flags & 1:
                missing += max(0, round((t[0] - last_t) * rate) - 1)
            last_seq, last_t = seq, float(t[-1])
            frames += 1
            samples += int(t.size)
            lat = now - (epoch + float(t[-1]))
            lat_sec.append(lat)
            lat_all.append(lat)
            if time.monotonic() >= next_print:
                next_print += 1.0
                print(
                    f"rate {samples} samples/s, {frames} frames/s, latency median "
                    f"{1e3 * statistics.median(lat_sec):.1f} ms, max {1e3 * max(lat_sec):.1f} ms"
                )
                total_samples += samples
                total_frames += frames
                samples = frames = 0
                lat_sec = []
    total_samples += samples
    total_frames += frames
    if not lat_all:
        print("summary no frames received")
        return 1
    lat_ms = np.array(lat_all) * 1e3
    print(
        f"summary seconds={args.seconds:g} frames={total_frames} samples={total_samples} "
        f"samples_per_s={total_samples / args.seconds:.1f} "
        f"frames_per_s={total_frames / args.seconds:.1f} dropped_frames={dropped} "
        f"missing_samples={missing} latency_median_ms={np.median(lat_ms):.2f} "
        f"latency_p99_ms={np.percentile(lat_ms, 99):.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
