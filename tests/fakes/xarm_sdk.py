"""A fake of the vendor SDK's `XArmAPI` (xarm-python-sdk), recording every call.

Same names and return conventions as the SDK (methods return an int code, 0 = success; `get_servo_angle`
returns (code, angles), `get_err_warn_code` (code, [error, warn]); properties `angles`, `realtime_joint_speeds`, `error_code`, `warn_code`, `connected`,
`default_is_radian`, `mode`, `state`). Servo commands are only accepted after motion_enable(True), set_mode(1),
set_state(0) (otherwise code 9 "not ready", and `servo_before_ready` counts them). The measured joints jump to
each accepted command. Test knobs: `stall_s` (the next set_servo_angle_j blocks that long), `inject_error(code)`.
"""

from __future__ import annotations

import threading
import time
from typing import Any

NOT_READY = 9


class FakeXArmAPI:
    def __init__(self, port: str | None = None, is_radian: bool = False, do_not_open: bool = False,
                 q0: list[float] | None = None, **kwargs: Any) -> None:
        self.ip = port
        self.kwargs = dict(kwargs, is_radian=is_radian)
        self._radian = is_radian
        self._q = list(q0) if q0 is not None else [0.0, -0.247, 0.0, 0.909, 0.0, 1.15644, 0.0]
        self._dq = [0.0] * 7
        self._lock = threading.Lock()
        self.calls: list[tuple[str, tuple, dict, float]] = []
        self.servo_commands: list[tuple[float, list[float]]] = []  # (perf_counter at call start, angles rad)
        self.servo_before_ready = 0
        self.stall_s = 0.0
        self._error_code = 0
        self._warn_code = 0
        self._enabled = False
        self._mode = 0
        self._state = 4
        self._connected = not do_not_open

    # -- properties (the report cache) --------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def default_is_radian(self) -> bool:
        return self._radian

    @property
    def angles(self) -> list[float]:
        with self._lock:
            return list(self._q) if self._radian else [v * 57.29577951308232 for v in self._q]

    @property
    def realtime_joint_speeds(self) -> list[float]:
        with self._lock:
            return list(self._dq)

    @property
    def error_code(self) -> int:
        return self._error_code

    @property
    def warn_code(self) -> int:
        return self._warn_code

    @property
    def mode(self) -> int:
        return self._mode

    @property
    def state(self) -> int:
        return self._state

    # -- methods ----------------------------------------------------------------------------------------------
    def _record(self, name: str, *args: Any, **kwargs: Any) -> None:
        with self._lock:
            self.calls.append((name, args, kwargs, time.perf_counter()))

    def call_names(self) -> list[str]:
        with self._lock:
            return [c[0] for c in self.calls]

    def inject_error(self, code: int) -> None:
        """The controller raises an error: it stops accepting motion until clean_error + re-enable."""
        self._error_code = code
        self._state = 4

    def clean_error(self) -> int:
        self._record("clean_error")
        self._error_code = 0
        return 0

    def clean_warn(self) -> int:
        self._record("clean_warn")
        self._warn_code = 0
        return 0

    def motion_enable(self, enable: bool = True, servo_id: int | None = None) -> int:
        self._record("motion_enable", enable=enable, servo_id=servo_id)
        self._enabled = bool(enable)
        return 0

    def set_mode(self, mode: int = 0) -> int:
        self._record("set_mode", mode)
        self._mode = mode
        return 0

    def set_state(self, state: int = 0) -> int:
        self._record("set_state", state=state)
        self._state = 0 if state == 0 and self._enabled and not self._error_code else 4
        return 0

    def get_err_warn_code(self, show: bool = False, lang: str = "en") -> tuple[int, list[int]]:
        self._record("get_err_warn_code")
        return 0, [self._error_code, self._warn_code]

    def get_servo_angle(self, servo_id: int | None = None, is_radian: bool | None = None) -> tuple[int, list[float]]:
        self._record("get_servo_angle", servo_id=servo_id, is_radian=is_radian)
        with self._lock:
            q = list(self._q)
        return 0, q if (is_radian if is_radian is not None else self._radian) else [v * 57.29577951308232 for v in q]

    def set_servo_angle_j(self, angles: list[float], speed: Any = None, mvacc: Any = None, mvtime: Any = None,
                          is_radian: bool | None = None, **kwargs: Any) -> int:
        t0 = time.perf_counter()
        self._record("set_servo_angle_j", list(angles), is_radian=is_radian)
        if self.stall_s:
            stall, self.stall_s = self.stall_s, 0.0
            time.sleep(stall)
        if self._error_code:
            return 1  # the SDK's "has error" code
        if not (self._enabled and self._mode == 1 and self._state == 0):
            self.servo_before_ready += 1
            return NOT_READY
        radian = is_radian if is_radian is not None else self._radian
        q = [float(a) if radian else float(a) / 57.29577951308232 for a in angles]
        with self._lock:
            self.servo_commands.append((t0, q))
            self._q = q
        return 0

    def disconnect(self) -> None:
        self._record("disconnect")
        self._connected = False
