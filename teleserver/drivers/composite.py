"""A RobotDriver from an arm part and a hand part: the real xArm + Inspire hand, or either one simulated.

Parts follow a small protocol (`ArmPart`, `HandPart`: connect / disconnect / set_target / read / health), so a
real hand can ride a simulated arm and vice versa. `SimArmPart` / `SimHandPart` drive one shared `SimDriver`
through its public API (the sim takes the whole 13-vector: each part sends its own entries and keeps the other
part's last ones).

`ArmHandDriver.send_target` validates the 13-vector (`validate_target`, joint limits) before splitting it, and
only stores targets in the parts (non-blocking: the parts' own threads talk to the hardware). `read_state` joins
the parts' newest readings: fingertip forces are the hand's FORCE_ACT motor values (FORCE_DOF entries) through
the calibration profile (Table 1 by default for a real hand, the simulator's own for the simulated one). Its
timestamp is the older of the two parts' samples. Thread-safe: send_target, read_state, read_cameras, health.

A part that faults (arm SDK error, hand link down) does not make send_target or read_state raise (the server
would log it 120 times a second): the part stops acting on targets and `health()` says why.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import weakref
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from teleserver.drivers.base import AppliedTarget, CameraFrame, DriverError, RobotDriver, RobotState
from teleserver.drivers.sim import SimDriver
from teleserver.drivers.target import OutOfRange, validate_target
from teleserver.haptics.calibration import ForceProfile, load_profile
from teleserver.robot import inspire_hand
from teleserver.robot.robot import JOINT_NAMES, JointLimits, build_robot

N_ARM = 7
ARM = slice(0, N_ARM)
HAND = slice(N_ARM, N_ARM + len(inspire_hand.ACTUATED))
REAL_HAND_PROFILE = "inspire_rh56_table1"


class ArmSampleLike(Protocol):
    q: np.ndarray  # (7,) rad
    dq: np.ndarray  # (7,) rad/s
    timestamp_ns: int


class HandSampleLike(Protocol):
    q: np.ndarray  # (6,) rad, ACTUATED order
    dq: np.ndarray  # (6,) rad/s
    motor_values: np.ndarray  # (6,) FORCE_ACT, ACTUATED order
    timestamp_ns: int


class Part(Protocol):
    @property
    def is_connected(self) -> bool: ...

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def set_target(self, q: np.ndarray) -> object:
        """Store the newest target; must not block on I/O."""

    def health(self) -> str:
        """One line: 'ok ...' or what is wrong."""


class ArmPart(Part, Protocol):
    def read(self) -> ArmSampleLike: ...


class HandPart(Part, Protocol):
    def read(self) -> HandSampleLike: ...


@dataclass(frozen=True)
class ArmSample:
    q: np.ndarray
    dq: np.ndarray
    timestamp_ns: int


@dataclass(frozen=True)
class HandSample:
    q: np.ndarray
    dq: np.ndarray
    motor_values: np.ndarray
    timestamp_ns: int


# -- simulated parts ---------------------------------------------------------------------------------------------
class _SimLink:
    """What the sim parts of one SimDriver share: the 13-vector last sent, and who has connected the sim."""

    def __init__(self, sim: SimDriver) -> None:
        self.sim = sim
        self.lock = threading.Lock()
        self.users = 0
        self.owned = False  # we connected the sim, so we disconnect it
        self.q: np.ndarray | None = None

    def connect(self) -> None:
        with self.lock:
            if not self.sim.is_connected:
                self.sim.connect()
                self.owned = True
            if self.q is None:
                self.q = self.sim.read_state().q.copy()  # the other part holds where the sim is
            self.users += 1

    def disconnect(self) -> None:
        with self.lock:
            self.users = max(0, self.users - 1)
            if self.users == 0:
                self.q = None
                if self.owned:
                    self.owned = False
                    self.sim.disconnect()

    def send(self, part: slice, q: np.ndarray) -> None:
        with self.lock:
            if self.q is None:
                raise DriverError("simulated part is not connected")
            self.q[part] = q
            self.sim.send_target(self.q.copy())


_links: "weakref.WeakKeyDictionary[SimDriver, _SimLink]" = weakref.WeakKeyDictionary()
_links_lock = threading.Lock()


def _link_for(sim: SimDriver) -> _SimLink:
    with _links_lock:
        link = _links.get(sim)
        if link is None:
            link = _links[sim] = _SimLink(sim)
        return link


class _SimPart:
    _slice = ARM

    def __init__(self, sim: SimDriver) -> None:
        self.sim = sim
        self._link = _link_for(sim)
        self._connected = False

    @property
    def is_connected(self) -> bool:
        return self._connected and self.sim.is_connected

    def connect(self) -> None:
        if not self._connected:
            self._link.connect()
            self._connected = True

    def disconnect(self) -> None:
        if self._connected:
            self._connected = False
            self._link.disconnect()

    def set_target(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        self._link.send(self._slice, q)
        return q

    def health(self) -> str:
        if not self.is_connected:
            return "not connected"
        st = self.sim.stats
        return f"ok (simulated; {st.late_bursts} late physics bursts)"


class SimArmPart(_SimPart):
    """The simulated arm: joints 1-7 of a SimDriver (shared with a SimHandPart of the same driver)."""

    _slice = ARM

    @property
    def camera_names(self) -> tuple[str, ...]:
        return self.sim.camera_names

    def read_cameras(self) -> dict[str, CameraFrame]:
        return self.sim.read_cameras()

    def read(self) -> ArmSample:
        s = self.sim.read_state()
        return ArmSample(s.q[ARM].copy(), s.dq[ARM].copy(), s.timestamp_ns)


class SimHandPart(_SimPart):
    """The simulated hand: the 6 hand DoF of a SimDriver; its motor values follow the sim's own profile."""

    _slice = HAND

    @property
    def profile(self) -> ForceProfile:
        return self.sim.profile

    def read(self) -> HandSample:
        s = self.sim.read_state()
        return HandSample(s.q[HAND].copy(), s.dq[HAND].copy(), s.motor_values.copy(), s.timestamp_ns)


def robot_limits(joint4: str = "current") -> JointLimits:
    """Joint limits of the 13-vector for an arm generation's joint-4 variant."""
    robot = build_robot(joint4)
    js = [robot.joint(n) for n in JOINT_NAMES]
    return JointLimits(lower=np.array([j.lower for j in js]), upper=np.array([j.upper for j in js]),
                       velocity=np.array([j.velocity for j in js]), effort=np.array([j.effort for j in js]))


# -- the composite driver -------------------------------------------------------------------------------------------
class ArmHandDriver(RobotDriver):
    def __init__(self, arm: ArmPart, hand: HandPart, *, profile: ForceProfile | str | None = None,
                 limits: JointLimits | None = None, out_of_range: OutOfRange = "clamp") -> None:
        """`profile`: motor value -> N for the hand (a ForceProfile, a packaged name or a path); default: the
        hand part's own `profile` attribute if it has one (the simulator), else Table 1 (the real RH56)."""
        self.arm, self.hand = arm, hand
        if isinstance(profile, ForceProfile):
            self.profile = profile
        elif profile is not None:
            self.profile = load_profile(profile)
        else:
            self.profile = getattr(hand, "profile", None) or load_profile(REAL_HAND_PROFILE)
        self._limits = limits or robot_limits()
        self._out_of_range = out_of_range
        self._lifecycle = threading.Lock()
        self._connected = False

    @property
    def name(self) -> str:
        """The parts, e.g. 'XArmArm+InspireHand' (for metadata and logs)."""
        return f"{type(self.arm).__name__}+{type(self.hand).__name__}"

    # -- RobotDriver ----------------------------------------------------------------------------------------------
    @property
    def camera_names(self) -> tuple[str, ...]:
        # Cameras come with a simulated arm only: frames of a simulated arm next to a real one would mislead.
        return tuple(getattr(self.arm, "camera_names", ()))

    @property
    def is_connected(self) -> bool:
        return self._connected and self.arm.is_connected and self.hand.is_connected

    def connect(self) -> None:
        with self._lifecycle:
            if self._connected:
                return
            self.arm.connect()
            try:
                self.hand.connect()
            except BaseException:
                self.arm.disconnect()
                raise
            self._connected = True

    def disconnect(self) -> None:
        with self._lifecycle:
            self._connected = False
            errors = []
            for part in (self.hand, self.arm):
                try:
                    part.disconnect()
                except Exception as e:
                    errors.append(f"{type(part).__name__}: {e}")
            if errors:
                raise DriverError(f"disconnect failed: {'; '.join(errors)}")

    def send_target(self, q: np.ndarray) -> AppliedTarget:
        self._check()
        target, clamped = validate_target(q, self._limits, self._out_of_range)
        self.arm.set_target(target[ARM])
        self.hand.set_target(target[HAND])
        return AppliedTarget(target, clamped, time.time_ns())

    def read_state(self) -> RobotState:
        self._check()
        a, h = self.arm.read(), self.hand.read()
        motor = np.asarray(h.motor_values, dtype=float)
        sim_state = self._sim_state()
        hand_is_sim = isinstance(self.hand, SimHandPart)
        return RobotState(
            timestamp_ns=min(a.timestamp_ns, h.timestamp_ns),
            q=np.concatenate([a.q, h.q]),
            dq=np.concatenate([a.dq, h.dq]),
            motor_values=motor,
            fingertip_forces=self.profile.to_newtons(motor[list(inspire_hand.FORCE_DOF)]),
            contact_forces=sim_state.contact_forces if sim_state is not None and hand_is_sim else None,
            objects=dict(sim_state.objects) if sim_state is not None else {},
            sim_time=sim_state.sim_time if sim_state is not None else None,
        )

    def read_cameras(self) -> dict[str, CameraFrame]:
        self._check()
        read = getattr(self.arm, "read_cameras", None)
        return read() if read is not None else {}

    # -- status -------------------------------------------------------------------------------------------------
    def health(self) -> dict[str, str]:
        """Part status lines for the server status: {'arm': ..., 'hand': ..., 'forces': profile}."""
        return {"arm": self.arm.health(), "hand": self.hand.health(), "forces": f"profile {self.profile.name}"}

    def counters(self) -> dict[str, int]:
        """Integer counters of the real parts for the server status: arm.stalls, hand.crc_errors, ..."""
        out: dict[str, int] = {}
        for name, part in (("arm", self.arm), ("hand", self.hand)):
            try:
                reading = part.read()
            except DriverError:
                continue
            for group in ("counters", "comms"):  # ArmReading.counters, HandReading.comms
                values = getattr(reading, group, None)
                if dataclasses.is_dataclass(values):
                    out |= {f"{name}.{k}": int(v) for k, v in dataclasses.asdict(values).items()
                            if isinstance(v, (int, float)) and not isinstance(v, bool)}
        return out

    def _sim_state(self) -> RobotState | None:
        for part in (self.arm, self.hand):
            if isinstance(part, _SimPart):
                return part.sim.read_state()
        return None

    def _check(self) -> None:
        if not self._connected:
            raise DriverError("arm+hand driver is not connected (use connect() or a with block)")


__all__ = ["ArmHandDriver", "ArmPart", "ArmSample", "HandPart", "HandSample", "SimArmPart", "SimHandPart",
           "robot_limits"]
