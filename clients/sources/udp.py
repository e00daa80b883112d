"""UDP JSON bridge: a native headset / glove app (a Unity app, a SenseGlove bridge) sends one JSON object per
datagram; the shim turns the newest one into an OperatorHand message.

Datagram (UTF-8 JSON, at most 4096 bytes):
    {"wrist_position": [x, y, z],            metres, in `frame`
     "wrist_quaternion": [x, y, z, w],       unit quaternion, (x, y, z, w) order
     "flexion": [thumb, index, middle, ring, pinky],   0 extended .. 1 flexed
     "thumb_abduction": 0.5,                 0..1
     "engaged": true,                        clutch held
     "frame": "openxr",                      optional: "openxr" (default) or "robot"
     "t_ns": 1700000000000000000}            optional: capture time (Unix ns, same clock as the shim)
Unity sends its left-handed coordinates converted to OpenXR: negate position z and quaternion x and y.
Malformed datagrams are counted (`rejected`) and dropped; they never stop the shim.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import numpy as np

from clients.sources import HandSample

MAX_DATAGRAM = 4096


class DatagramError(ValueError):
    pass


def _vector(obj: dict, key: str, n: int) -> np.ndarray:
    v = obj.get(key)
    if not isinstance(v, list) or len(v) != n or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v
    ):
        raise DatagramError(f"{key!r} must be a list of {n} finite numbers")
    return np.array(v, dtype=float)


def parse_datagram(data: bytes) -> HandSample:
    if len(data) > MAX_DATAGRAM:
        raise DatagramError(f"datagram of {len(data)} bytes exceeds {MAX_DATAGRAM}")
    try:
        obj = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatagramError(f"not UTF-8 JSON: {e}") from None
    if not isinstance(obj, dict):
        raise DatagramError("datagram must be a JSON object")
    flexion = _vector(obj, "flexion", 5)
    abd = obj.get("thumb_abduction", 0.0)
    if isinstance(abd, bool) or not isinstance(abd, (int, float)) or not math.isfinite(abd):
        raise DatagramError("'thumb_abduction' must be a finite number")
    engaged = obj.get("engaged", False)
    if not isinstance(engaged, bool):
        raise DatagramError("'engaged' must be true or false")
    frame = obj.get("frame", "openxr")
    if frame not in ("openxr", "robot"):
        raise DatagramError("'frame' must be 'openxr' or 'robot'")
    t_ns = obj.get("t_ns")
    if t_ns is not None and (isinstance(t_ns, bool) or not isinstance(t_ns, int)):
        raise DatagramError("'t_ns' must be an integer")
    return HandSample(
        _vector(obj, "wrist_position", 3), _vector(obj, "wrist_quaternion", 4),
        np.clip(flexion, 0.0, 1.0), float(np.clip(abd, 0.0, 1.0)), engaged, frame, t_ns,
    )


class UdpSource:
    def __init__(self, host: str = "127.0.0.1", port: int = 9870, max_age_s: float = 0.25) -> None:
        """Listen on host:port (loopback by default). A sample older than `max_age_s` is not republished, so a
        dead app goes silent and the server holds."""
        self.max_age_s = max_age_s
        self._received_at = 0.0
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.settimeout(0.2)
        self.address = self._sock.getsockname()
        self._lock = threading.Lock()
        self._latest: HandSample | None = None
        self.received = 0
        self.rejected = 0
        self.last_error = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-source", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._sock.recv(MAX_DATAGRAM + 1)
            except socket.timeout:
                continue
            except OSError:
                return
            try:
                s = parse_datagram(data)
            except DatagramError as e:
                self.rejected += 1
                self.last_error = str(e)
                continue
            with self._lock:
                self._latest = s if s.t_ns is not None else HandSample(**{**s.__dict__, "t_ns": time.time_ns()})
                self._received_at = time.monotonic()
                self.received += 1

    def sample(self, t: float) -> HandSample | None:
        with self._lock:
            if self._latest is None or time.monotonic() - self._received_at > self.max_age_s:
                return None
            return self._latest

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._sock.close()
