"""Zenoh key expressions of the teleoperation protocol: everything for one robot lives under `tele/<robot>/`.

One prefix per robot lets several twins share a Zenoh network and lets a tool subscribe to `tele/<robot>/**`.
Names that become a key chunk (robot, client id, camera, role) are restricted to `[A-Za-z0-9_-]{1,64}`: no `/`
(it would add chunks), no `*`/`**`/`$*` (wildcards) and nothing Zenoh reserves (`#`, `?`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import NamedTuple

PREFIX = "tele"
DEFAULT_ROBOT = "xarm7"
MAX_NAME_LEN = 64
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-]+")


def is_valid_name(value: object) -> bool:
    """True for a non-empty str of at most MAX_NAME_LEN characters from `[A-Za-z0-9_-]`."""
    return isinstance(value, str) and len(value) <= MAX_NAME_LEN and NAME_PATTERN.fullmatch(value) is not None


def validate_name(value: object, what: str = "name") -> str:
    """Return `value` if it can be one key chunk, else raise ValueError naming `what`."""
    if not is_valid_name(value):
        raise ValueError(f"invalid {what} {value!r}: must be 1..{MAX_NAME_LEN} characters from [A-Za-z0-9_-]")
    return value  # type: ignore[return-value]  (checked above)


# Fixed key suffixes -> stream tag. Data streams are tagged with the message type they carry (messages.py).
_FIXED = {
    "twin/setpoint": "twin_setpoint",
    "robot/state": "robot_state",
    "glove/haptics": "haptic_command",
    "server/status": "server_status",
}
# Keys of messages that act: each names its sender in a last chunk, `<base>/<client_id>` (protocol version 2).
# Version 1 used the bare base (no id): parse_key still recognises it, with no args, so a server can count (and
# answer) an old client clearly.
PER_CLIENT = {
    "operator/hand": "operator_hand",
    "policy/action": "policy_action",
    "control/request": "control_request",  # a queryable: replies carry control_reply
    "recorder/request": "record_request",  # a queryable: replies carry record_reply
    "scene/reset": "scene_request",  # a queryable (simulation only; operators): replies carry scene_reply
    "scene/status": "scene_request",  # a queryable (simulation only; anyone): replies carry scene_reply
}


@dataclass(frozen=True)
class Keys:
    """All key expressions for one robot. `Keys()` is the default robot, `Keys("lab2")` another one."""

    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        validate_name(self.robot, "robot name")

    @property
    def prefix(self) -> str:
        return f"{PREFIX}/{self.robot}"

    @property
    def all(self) -> str:
        """Every key of this robot (for recorders and debugging tools)."""
        return f"{self.prefix}/**"

    def operator_hand(self, client_id: str) -> str:
        return f"{self.prefix}/operator/hand/{validate_name(client_id, 'client id')}"

    @property
    def operator_hand_any(self) -> str:
        """Every client's `operator/hand/<client_id>` key."""
        return f"{self.prefix}/operator/hand/*"

    def heartbeat(self, client_id: str) -> str:
        return f"{self.prefix}/heartbeat/{validate_name(client_id, 'client id')}"

    @property
    def heartbeat_any(self) -> str:
        return f"{self.prefix}/heartbeat/*"

    @property
    def setpoint(self) -> str:
        return f"{self.prefix}/twin/setpoint"

    @property
    def robot_state(self) -> str:
        return f"{self.prefix}/robot/state"

    @property
    def haptics(self) -> str:
        return f"{self.prefix}/glove/haptics"

    def camera(self, name: str) -> str:
        return f"{self.prefix}/camera/{validate_name(name, 'camera name')}"

    @property
    def camera_any(self) -> str:
        return f"{self.prefix}/camera/*"

    def policy_action(self, client_id: str) -> str:
        return f"{self.prefix}/policy/action/{validate_name(client_id, 'client id')}"

    @property
    def policy_action_any(self) -> str:
        """Every client's `policy/action/<client_id>` key."""
        return f"{self.prefix}/policy/action/*"

    def control(self, client_id: str) -> str:
        """The server's queryable for this client: query payload ControlRequest, reply payload ControlReply."""
        return f"{self.prefix}/control/request/{validate_name(client_id, 'client id')}"

    @property
    def control_any(self) -> str:
        """Every client's `control/request/<client_id>` key."""
        return f"{self.prefix}/control/request/*"

    def recorder(self, client_id: str) -> str:
        """The recorder's queryable for this client: query payload RecordRequest, reply payload RecordReply."""
        return f"{self.prefix}/recorder/request/{validate_name(client_id, 'client id')}"

    @property
    def recorder_any(self) -> str:
        """Every client's `recorder/request/<client_id>` key."""
        return f"{self.prefix}/recorder/request/*"

    def scene_reset(self, client_id: str) -> str:
        """The simulation's scene queryable for resets (and status): query SceneRequest, reply SceneReply."""
        return f"{self.prefix}/scene/reset/{validate_name(client_id, 'client id')}"

    @property
    def scene_reset_any(self) -> str:
        """Every client's `scene/reset/<client_id>` key."""
        return f"{self.prefix}/scene/reset/*"

    def scene_status(self, client_id: str) -> str:
        """The simulation's scene queryable for the score only (a reset there is refused)."""
        return f"{self.prefix}/scene/status/{validate_name(client_id, 'client id')}"

    @property
    def scene_status_any(self) -> str:
        """Every client's `scene/status/<client_id>` key."""
        return f"{self.prefix}/scene/status/*"

    def served(self, any_key: str) -> str:
        """What the server declares for a per-client `..._any` key: `<base>/**`, which also matches the bare
        version-1 key `<base>` (so an old client is counted and answered, never silently ignored)."""
        if not any_key.endswith("/*"):
            raise ValueError(f"not a per-client key: {any_key!r}")
        return any_key + "*"

    @property
    def status(self) -> str:
        return f"{self.prefix}/server/status"

    def liveliness(self, role: str, client_id: str) -> str:
        """A client's Zenoh liveliness token; `role` is conventionally one of messages.ROLES."""
        return f"{self.prefix}/alive/{validate_name(role, 'role')}/{validate_name(client_id, 'client id')}"

    @property
    def liveliness_any(self) -> str:
        return f"{self.prefix}/alive/**"


class KeyInfo(NamedTuple):
    """A parsed concrete key. `stream` is the message type tag the key carries (or "liveliness"); `args` holds
    the variable chunks: (client_id,) for heartbeats and the keys of messages that act (PER_CLIENT), () for a
    version-1 key of those (it names no sender), (camera,) for cameras, (role, client_id) for liveliness."""

    robot: str
    stream: str
    args: tuple[str, ...] = ()


def sender(key: str, stream: str) -> str | None:
    """The client id a concrete key of `stream` names (heartbeats, PER_CLIENT keys), or None when it names none
    (a version-1 key, another stream's key, a wildcard, anything else)."""
    info = parse_key(key)
    if info is None or info.stream != stream or len(info.args) != 1 or not is_valid_name(info.args[0]):
        return None
    return info.args[0]


def parse_key(key: str) -> KeyInfo | None:
    """Parse a concrete (wildcard-free) protocol key; None if it is not one."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != PREFIX or not all(is_valid_name(p) for p in parts[1:]):
        return None
    robot, rest = parts[1], parts[2:]
    if len(rest) == 2 and (tag := _FIXED.get("/".join(rest))) is not None:
        return KeyInfo(robot, tag)
    if len(rest) == 3 and (tag := PER_CLIENT.get("/".join(rest[:2]))) is not None:
        return KeyInfo(robot, tag, (rest[2],))
    if len(rest) == 2 and (tag := PER_CLIENT.get("/".join(rest))) is not None:
        return KeyInfo(robot, tag)  # version 1: no sender named
    if len(rest) == 2 and rest[0] == "heartbeat":
        return KeyInfo(robot, "heartbeat", (rest[1],))
    if len(rest) == 2 and rest[0] == "camera":
        return KeyInfo(robot, "camera_frame", (rest[1],))
    if len(rest) == 3 and rest[0] == "alive":
        return KeyInfo(robot, "liveliness", (rest[1], rest[2]))
    return None
