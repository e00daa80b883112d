"""The UFACTORY xArm7 through the vendor SDK (`xarm-python-sdk`, `XArmAPI`) in servo mode, on its own threads.

The SDK's servo mode executes only the newest `set_servo_angle_j` at the arm's full speed, so this driver streams
small steps at a fixed rate: a command thread at `command_rate_hz` (100 Hz) moves the last command toward the
newest set-point (which arrives at ~120 Hz from the twin), each step limited to `max_joint_velocity / rate` per
joint and to `max_tcp_step_m` of motion of the flange and of a point `tool_offset_m` ahead of it (the hand), both
measured with the vendor's DH model. Users report ~190 ms stalls of `set_servo_angle_j`: the call runs on that
thread only, so `set_target` never waits for it, and after a stall the thread resumes from its last command
toward the newest target (no burst of stale commands). A state thread reads the SDK's report cache (joints
and state, 100 Hz with report_type='real'), derives joint velocities from it, and polls the error / warning codes
(`get_err_warn_code`, which that report does not carry) at `error_poll_hz` and at once when the arm stops.

On an SDK error code != 0, the arm stopping (state 4), or a lost connection, commanding stops and `read()`
reports it; `recover()` clears the error, re-enables servo mode and resumes from the measured pose.

Threads: `connect` / `disconnect` / `recover` block; `set_target`, `read` and `health` are thread-safe and
non-blocking. Units: rad, rad/s; the SDK is opened with is_radian=True.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from teleserver.drivers.base import DriverError, TargetError, join_threads
from teleserver.robot import xarm7
from teleserver.robot.kinematics import xarm7_dh_flange
from teleserver.timing import SYSTEM_CLOCK, Clock, Pacer

log = logging.getLogger(__name__)

N_ARM = 7
REPORT_TYPES = ("real", "rich", "normal")
STOPPED_STATES = (4, 5)  # SDK `state`: 4 stopped, 5 (the SDK treats it as not ready too)


@dataclass(frozen=True)
class XArmConfig:
    ip: str = ""  # the controller's address: no default, so nothing is contacted by accident
    command_rate_hz: float = 100.0  # servo stream; the SDK allows <= 250 Hz
    state_rate_hz: float = 100.0
    max_tcp_step_m: float = 0.01  # per command, flange and tool point
    max_joint_velocity: float = xarm7.SAFE_JOINT_VELOCITY  # rad/s, per joint
    tool_offset_m: float = 0.137  # a point this far along flange +z (the hand's finger roots) is step-limited too
    report_type: str = "real"  # 'real' = the 100 Hz report port; the SDK's default 'rich' reports at 5 Hz
    joint4: str = "current"  # joint-4 range of the arm generation (xarm7.JOINT4_LIMITS)
    stall_s: float = 0.05  # a set_servo_angle_j call longer than this counts as a stall
    error_poll_hz: float = 5.0  # get_err_warn_code() polls (a round trip each)
    ready_timeout_s: float = 2.0  # connect: wait this long for the report to show the arm ready
    clear_errors_on_connect: bool = True
    settle_s: float = 0.1  # wait after set_state(0) before the first servo command
    max_command_failures: int = 10  # consecutive non-zero return codes, then stop commanding

    def __post_init__(self) -> None:
        if not 1 <= self.command_rate_hz <= 250:
            raise ValueError(f"command_rate_hz must be in [1, 250] (SDK servo limit), got {self.command_rate_hz}")
        if not 1 <= self.state_rate_hz <= 500:
            raise ValueError(f"state_rate_hz must be in [1, 500], got {self.state_rate_hz}")
        if not 0 < self.max_tcp_step_m <= 0.01:
            raise ValueError(f"max_tcp_step_m must be in (0, 0.01] (vendor: < 10 mm a command), "
                             f"got {self.max_tcp_step_m}")
        if not 0 < self.max_joint_velocity <= 3.14:
            raise ValueError(f"max_joint_velocity must be in (0, 3.14] rad/s, got {self.max_joint_velocity}")
        if self.report_type not in REPORT_TYPES:
            raise ValueError(f"report_type must be one of {REPORT_TYPES}, got {self.report_type!r}")
        if self.joint4 not in xarm7.JOINT4_LIMITS:
            raise ValueError(f"joint4 variant {self.joint4!r} unknown; valid: {sorted(xarm7.JOINT4_LIMITS)}")
        if (self.tool_offset_m < 0 or self.stall_s <= 0 or self.settle_s < 0 or self.max_command_failures < 1
                or not 0.1 <= self.error_poll_hz <= 50 or self.ready_timeout_s <= 0):
            raise ValueError("need tool_offset_m, settle_s >= 0; stall_s, ready_timeout_s > 0; "
                             "max_command_failures >= 1; error_poll_hz in [0.1, 50]")


@dataclass(frozen=True)
class ArmCounters:
    commands_sent: int = 0
    late_commands: int = 0  # command ticks that started more than half a period late
    stalls: int = 0  # set_servo_angle_j calls longer than stall_s
    step_limited: int = 0  # commands shortened by the joint or TCP step limit
    command_errors: int = 0  # non-zero return codes of set_servo_angle_j
    state_errors: int = 0  # exceptions while reading the report cache
    max_call_ms: float = 0.0  # longest set_servo_angle_j call


@dataclass(frozen=True)
class ArmReading:
    q: np.ndarray  # (7,) rad, measured
    dq: np.ndarray  # (7,) rad/s, finite differences of the reported joints (the 'real' report has no speeds)
    error_code: int  # controller error code (xArm manual ch. 7); != 0 stops commanding
    warn_code: int
    timestamp_ns: int  # wall clock of the report-cache read
    counters: ArmCounters
    command: np.ndarray  # (7,) rad, the last command sent
    commanding: bool  # False after a fault (until recover())
    fault: str = ""


ApiFactory = Callable[..., Any]


def sdk_factory(ip: str, **kwargs: Any) -> Any:
    """The vendor SDK's XArmAPI (imported lazily: only the real arm needs the `hardware` extra)."""
    if not ip:
        raise DriverError("no xArm address configured (XArmConfig.ip / teleserver serve --arm-ip)")
    try:
        from xarm.wrapper import XArmAPI
    except ImportError as e:
        raise DriverError("the xArm SDK is not installed: pip install 'haptic-act-teleop[hardware]'") from e
    return XArmAPI(ip, **kwargs)


def arm_limits(joint4: str = "current") -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) joint limits [rad] of the 7 arm joints for a joint-4 variant."""
    js = [j for j in xarm7.joints(joint4) if j.type == "revolute"]
    return np.array([j.lower for j in js]), np.array([j.upper for j in js])


def _tcp_points(q: np.ndarray, tool_offset_m: float) -> np.ndarray:
    """(2, 3) base-frame positions [m] of the flange origin and the tool point on its +z axis."""
    T = xarm7_dh_flange(q)
    return np.stack([T[:3, 3], T[:3, 3] + tool_offset_m * T[:3, 2]])


def tcp_step(q_from: np.ndarray, q_to: np.ndarray, tool_offset_m: float = 0.137) -> float:
    """Largest displacement [m] of the flange or the tool point between two joint vectors."""
    return float(np.max(np.linalg.norm(_tcp_points(q_to, tool_offset_m) - _tcp_points(q_from, tool_offset_m),
                                       axis=1)))


def limit_step(q_from: np.ndarray, q_to: np.ndarray, max_joint_step: float, max_tcp_step: float,
               tool_offset_m: float = 0.137) -> tuple[np.ndarray, bool]:
    """The command toward `q_to` from `q_from` on the straight joint-space line, shortened so that no joint moves
    more than `max_joint_step` [rad] and neither TCP point more than `max_tcp_step` [m]; (command, was_limited)."""
    delta = np.asarray(q_to, float) - q_from
    s = 1.0
    biggest = float(np.max(np.abs(delta)))
    if biggest > max_joint_step:
        s = max_joint_step / biggest
    limit = 0.99 * max_tcp_step  # a margin for the DH model vs the controller's own kinematics
    d = tcp_step(q_from, q_from + s * delta, tool_offset_m)
    if d > limit:
        s *= limit / d  # displacement is ~linear in s for small steps
        for _ in range(30):  # large arcs are not: shrink until it holds
            if tcp_step(q_from, q_from + s * delta, tool_offset_m) <= limit:
                break
            s *= 0.8
    if s >= 1.0:
        return np.array(q_to, dtype=float), False  # exactly the target (q_from + delta may differ by rounding)
    return q_from + s * delta, True


class XArmArm:
    """The arm part: `set_target(q7)` / `read()`; see the module docstring for threads, limits and faults.
    `clock`: the time source of the threads' pacing, the call timing and the timestamps (a FakeClock in tests)."""

    def __init__(self, config: XArmConfig | None = None, api_factory: ApiFactory | None = None,
                 clock: Clock = SYSTEM_CLOCK) -> None:
        self.config = config or XArmConfig()
        self.clock = clock
        self._factory = api_factory or sdk_factory
        self._lower, self._upper = arm_limits(self.config.joint4)
        self._api: Any = None
        self._lock = threading.Lock()  # guards the fields below; never held during an SDK call
        self._lifecycle = threading.Lock()
        self._target: np.ndarray | None = None
        self._cmd = np.zeros(N_ARM)
        self._fault = ""
        self._codes = (0, 0)  # (error_code, warn_code), last polled
        self._epoch = 0  # bumped by connect / recover
        self._reading: ArmReading | None = None
        self._counts = dict(vars(ArmCounters()))
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # -- lifecycle --------------------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return bool(self._threads) and all(t.is_alive() for t in self._threads)

    def connect(self) -> None:
        """Open the SDK, clear errors, enable servo mode (motion_enable, set_mode(1), set_state(0)), start threads.

        Blocks ~settle_s plus the SDK's own connect; raises DriverError with the SDK's code on failure. Sends no
        motion: the arm holds until the first set_target.
        """
        with self._lifecycle:
            if self.is_connected:
                return
            cfg = self.config
            try:
                api = self._factory(cfg.ip, is_radian=True, report_type=cfg.report_type)
            except DriverError:
                raise
            except Exception as e:
                raise DriverError(f"cannot connect to the xArm at {cfg.ip}: {e!r}") from e
            if not getattr(api, "connected", True):
                raise DriverError(f"cannot connect to the xArm at {cfg.ip} (SDK reports not connected)")
            self._api = api
            try:
                q0, codes = self._enable(api)
            except Exception as e:
                self._close_api()
                if isinstance(e, DriverError):
                    raise
                raise DriverError(f"enabling the xArm at {cfg.ip} failed: {e!r}") from e
            with self._lock:
                self._target, self._cmd, self._fault = None, q0.copy(), ""
                self._codes, self._epoch = codes, self._epoch + 1
                self._counts = dict(vars(ArmCounters()))
                self._reading = ArmReading(q0, np.zeros(N_ARM), 0, 0, self.clock.time_ns(), ArmCounters(), q0.copy(),
                                           True)
            stop = self._stop = threading.Event()
            self._threads = [threading.Thread(target=self._command_loop, args=(api, stop), name="xarm-command",
                                              daemon=True),
                             threading.Thread(target=self._state_loop, args=(api, stop), name="xarm-state",
                                              daemon=True)]
            for t in self._threads:
                t.start()

    def disconnect(self) -> None:
        with self._lifecycle:
            stuck = join_threads(self._stop, self._threads, 2.0)
            self._threads = []
            self._close_api()
            if stuck:
                raise DriverError(f"xArm threads did not stop within 2 s: {stuck}")

    def recover(self) -> None:
        """After a fault: clear errors and warnings, re-enable servo mode, resume from the measured pose.

        Blocking. The arm then moves (step-limited) toward the newest target: send a fresh one first if the old
        one should not be followed.
        """
        api = self._api
        if api is None:
            raise DriverError("xArm is not connected")
        q0, codes = self._enable(api, force_clear=True)
        with self._lock:
            # A new epoch: error codes polled before the clean-up are stale and must not fault again.
            self._cmd, self._fault, self._codes, self._epoch = q0.copy(), "", codes, self._epoch + 1
        log.info("xArm recovered; commanding resumes from %s", np.round(q0, 3))

    def __enter__(self) -> "XArmArm":
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # -- the part API (thread-safe, non-blocking) --------------------------------------------------------------
    def set_target(self, q7: np.ndarray) -> np.ndarray:
        """Store the newest 7-joint target [rad] (clipped to the joint limits); returns what was stored."""
        q = np.asarray(q7, dtype=float)
        if q.shape != (N_ARM,) or not np.all(np.isfinite(q)):
            raise TargetError(f"arm target must be 7 finite joint angles [rad], got {q!r}")
        q = np.clip(q, self._lower, self._upper)
        with self._lock:
            self._target = q
        return q

    def read(self) -> ArmReading:
        with self._lock:
            r = self._reading
        if r is None:
            raise DriverError("xArm is not connected")
        return r

    def health(self) -> str:
        try:
            r = self.read()
        except DriverError as e:
            return str(e)
        c = r.counters
        detail = (f"{c.commands_sent} commands, {c.stalls} stalls, {c.late_commands} late, "
                  f"{c.step_limited} step-limited, max call {c.max_call_ms:.0f} ms")
        if not self.is_connected:
            return f"stopped ({detail})"
        if not r.commanding:
            return f"fault: {r.fault} ({detail})"
        return f"ok{f', warning {r.warn_code}' if r.warn_code else ''} ({detail})"

    # -- internals --------------------------------------------------------------------------------------------
    def _enable(self, api: Any, force_clear: bool = False) -> tuple[np.ndarray, tuple[int, int]]:
        """The SDK's servo-mode sequence; returns the measured joint angles [rad] and (error, warn) codes."""
        def check(code: Any, what: str) -> None:
            if code != 0:
                raise DriverError(f"xArm {what} returned code {code} (error_code {getattr(api, 'error_code', '?')}, "
                                  f"warn_code {getattr(api, 'warn_code', '?')})")

        if self.config.clear_errors_on_connect or force_clear:
            check(api.clean_warn(), "clean_warn()")
            check(api.clean_error(), "clean_error()")
        check(api.motion_enable(enable=True), "motion_enable(True)")
        check(api.set_mode(1), "set_mode(1) (servo mode)")
        check(api.set_state(state=0), "set_state(0)")
        clock = self.clock
        if self.config.settle_s:
            clock.sleep(self.config.settle_s)
        # The report may still show the state from before set_state(0): wait for it, or the state thread would
        # take the stale "stopped" for a fault.
        deadline_ns = clock.monotonic_ns() + round(self.config.ready_timeout_s * 1e9)
        while int(getattr(api, "state", 0) or 0) in STOPPED_STATES:
            if clock.monotonic_ns() > deadline_ns:
                raise DriverError(f"xArm did not become ready within {self.config.ready_timeout_s} s "
                                  f"(state {api.state}, error_code {getattr(api, 'error_code', '?')})")
            clock.sleep(0.01)
        code, codes = api.get_err_warn_code()
        check(code, "get_err_warn_code()")
        if codes[0]:
            raise DriverError(f"xArm reports error code {codes[0]} after enabling (see the xArm manual, ch. 7; "
                              f"clear it and retry)")
        code, angles = api.get_servo_angle(is_radian=True)
        check(code, "get_servo_angle()")
        return np.asarray(angles[:N_ARM], dtype=float), (0, int(codes[1]))

    def _command_loop(self, api: Any, stop: threading.Event) -> None:
        cfg, clock = self.config, self.clock
        pacer = Pacer(cfg.command_rate_hz, clock, max_behind_periods=0.0)  # after a stall: resynchronise, never burst
        max_joint_step = cfg.max_joint_velocity * pacer.period_s
        failures = 0
        late = False  # the last wake-up came more than half a period late (a resync is not a late wake-up)
        while not stop.is_set():
            if late:
                self._counts["late_commands"] += 1
            with self._lock:
                target, cmd, fault = self._target, self._cmd, self._fault
            if not fault and target is not None and not np.array_equal(target, cmd):
                new, limited = limit_step(cmd, target, max_joint_step, cfg.max_tcp_step_m, cfg.tool_offset_m)
                t0 = clock.monotonic_ns()
                try:
                    code = api.set_servo_angle_j(new.tolist(), is_radian=True)
                except Exception as e:  # the SDK raising is a lost link as far as we can tell: stop commanding
                    code = None
                    self._set_fault(f"set_servo_angle_j raised {e!r}")
                dt = (clock.monotonic_ns() - t0) * 1e-9
                c = self._counts
                c["commands_sent"] += 1
                c["step_limited"] += int(limited)
                c["max_call_ms"] = max(c["max_call_ms"], dt * 1e3)
                if dt > cfg.stall_s:
                    c["stalls"] += 1
                if code == 0:
                    failures = 0
                    with self._lock:
                        self._cmd = new
                elif code is not None:
                    c["command_errors"] += 1
                    failures += 1
                    err = getattr(api, "error_code", 0)
                    if err:
                        self._set_fault(f"SDK error code {err} (set_servo_angle_j returned {code})")
                    elif failures >= cfg.max_command_failures:
                        self._set_fault(f"set_servo_angle_j returned {code} {failures} times in a row")
            tick = pacer.wait(stop)
            if tick is None:
                break
            late = not tick.resynced and tick.lateness_ns > pacer.period_ns / 2

    def _state_loop(self, api: Any, stop: threading.Event) -> None:
        """Joints from the report cache every tick; error / warning codes polled at error_poll_hz (the 'real'
        report carries joints, state and mode, not the codes), and at once when the arm leaves the ready state."""
        cfg, clock = self.config, self.clock
        pacer = Pacer(cfg.state_rate_hz, clock, max_behind_periods=0.0)  # resynchronise after any overrun
        poll_period_ns = round(1e9 / cfg.error_poll_hz)
        to_rad = 1.0 if getattr(api, "default_is_radian", True) else np.pi / 180.0
        last_q: np.ndarray | None = None
        last_t = 0
        dq = np.zeros(N_ARM)
        next_poll = clock.monotonic_ns()  # [ns]: at once
        while not stop.is_set():
            try:
                q = np.asarray(api.angles[:N_ARM], dtype=float) * to_rad
                t_ns = clock.time_ns()
                # Velocity by finite differences between report updates (the 'real' report has no speeds).
                if last_q is None:
                    last_q, last_t = q, t_ns
                elif not np.array_equal(q, last_q):
                    dq = (q - last_q) / max((t_ns - last_t) * 1e-9, 1e-4)
                    last_q, last_t = q, t_ns
                elif t_ns - last_t > 3e7:  # no change for 30 ms (3 report periods): at rest
                    dq = np.zeros(N_ARM)
                state = int(getattr(api, "state", 0) or 0)
                now = clock.monotonic_ns()
                stopped = state in STOPPED_STATES
                if now >= next_poll or (stopped and not self._fault):
                    epoch = self._epoch
                    code, codes = api.get_err_warn_code()
                    with self._lock:
                        if code == 0 and epoch == self._epoch:
                            self._codes = (int(codes[0]), int(codes[1]))
                    next_poll = now + poll_period_ns
                err, warn = self._codes
                if err:
                    self._set_fault(f"SDK error code {err}")
                elif stopped:
                    self._set_fault(f"the arm stopped (state {state}) without an error code")
                elif not getattr(api, "connected", True):
                    self._set_fault("connection to the arm lost")
                with self._lock:
                    self._reading = ArmReading(q, dq, err, warn, t_ns, ArmCounters(**self._counts), self._cmd.copy(),
                                               not self._fault, self._fault)
            except Exception:
                self._counts["state_errors"] += 1
                log.exception("reading the xArm report failed")
            pacer.wait(stop)

    def _set_fault(self, reason: str) -> None:
        with self._lock:
            if self._fault:
                return
            self._fault = reason
        log.error("xArm: %s; commanding stopped (recover() to resume)", reason)

    def _close_api(self) -> None:
        api, self._api = self._api, None
        if api is not None:
            try:
                api.disconnect()
            except Exception:
                log.exception("xArm SDK disconnect failed")


__all__ = ["ArmCounters", "ArmReading", "XArmArm", "XArmConfig", "arm_limits", "limit_step", "sdk_factory",
           "tcp_step"]
