"""`teleclient`'s options as one typed tree (`teleclient --config FILE.toml`, flags override it, `--show-config`
prints it): the client (ClientConfig: ids, rates, transport), the hand source and its own settings, the glove."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from clients.sources.operators import OperatorConfig
from clients.sources.scripted import ScriptedConfig
from clients.sources.webxr import WebXRSourceConfig
from clients.client import ClientConfig
from teleserver.recording.replay import ReplayConfig
from teleserver.settings import Flag, flag
from teleserver.settings.transport import transport_flags


@dataclass(frozen=True)
class UdpOptions:
    """The udp source: JSON datagrams received on host:port (clients/sources/udp.py)."""

    host: str = "127.0.0.1"
    port: int = 9870


@dataclass(frozen=True)
class ReplayOptions:
    """The replay source: the operator of a recording, at its original timing."""

    file: Path | None = None  # the recording (.mcap); required with kind = "replay"
    playback: ReplayConfig = field(default_factory=ReplayConfig)


@dataclass(frozen=True)
class SourceOptions:
    # operator: a simulated operator doing the pick-and-place (clients/sources/operators.py)
    kind: Literal["scripted", "udp", "replay", "webxr", "operator"] = "scripted"
    scripted: ScriptedConfig = field(default_factory=ScriptedConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    replay: ReplayOptions = field(default_factory=ReplayOptions)
    udp: UdpOptions = field(default_factory=UdpOptions)
    webxr: WebXRSourceConfig = field(default_factory=WebXRSourceConfig)


@dataclass(frozen=True)
class TeleclientConfig:
    client: ClientConfig = field(default_factory=ClientConfig)
    source: SourceOptions = field(default_factory=SourceOptions)
    glove: str = "nova"  # glove profile: dk1, nova or a profile JSON file
    duration_s: float | None = None  # stop after this long; none: until Ctrl-C
    inject: str = ""  # latency / loss on this client's streams, e.g. "operator=300ms+-60ms,loss=20%"; "": none
    inject_seed: int = 0

    def __post_init__(self) -> None:
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0 s (or none), got {self.duration_s}")


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host or "127.0.0.1", int(port)


def _smoothing_ms(text: str) -> tuple[float, float, float]:
    tau = float(text) / 1e3
    return tau, tau, tau and max(tau, 0.05)  # the fingers' flexion is noisier: at least 50 ms unless off


def _skill(text: str) -> str:
    from clients.sources.operators import get_skill

    get_skill(text)  # ValueError naming the skills
    return text


FLAGS: list[Flag] = [
    flag("--source", "source.kind", "where the operator's hand comes from"),
    flag("--operator-model", "source.operator.skill", "operator source: skill (expert | intermediate | beginner: "
         "tremor, path noise, timing, how hard it grasps)", type=_skill),
    flag("--grasp", "source.operator.grasp", "operator source: close until the glove duty reaches a threshold "
         "(feel), regulate the closure on the felt duty (servo), regulate each finger on its own (fingers), or "
         "close to a fixed flexion (sight)"),
    flag("--grip", "source.operator.grip_n", "operator source, --grasp fingers: the summed grip it means to press "
         "[N] (default: its skill's duty threshold)", metavar="N"),
    flag("--file", "source.replay.file", "replay source: the recording (.mcap) whose operator to replay"),
    flag("--speed", "source.replay.playback.speed", "replay source: speed factor"),
    flag("--loop", "source.replay.playback.loop", "replay source: start over at the end", const=True),
    flag("--robot", "client.robot", "robot name: the key prefix tele/<robot>/"),
    flag("--client-id", "client.client_id", "this client's id (under a deployment identity N: N or N-...)"),
    flag("--operator-id", "client.operator_id", "who is operating (recorded with demonstrations)"),
    flag("--rate", "client.rate_hz", "publish rate [Hz] (the headset's)"),
    flag("--seed", ("source.scripted.seed", "source.operator.seed"),
         "scripted source: trajectory seed; operator source: its noise and timing", type=lambda t: (int(t),) * 2),
    flag("--amplitude", "source.scripted.amplitude", "scripted source: motion scale"),
    flag("--udp-bind", ("source.udp.host", "source.udp.port"), "udp source: HOST:PORT to receive JSON datagrams",
         type=_host_port, show=lambda v: f"{v[0]}:{v[1]}", metavar="HOST:PORT"),
    flag("--webxr-bind", ("source.webxr.server.host", "source.webxr.server.port"), "webxr source: HOST:PORT "
         "serving the headset page (0.0.0.0:8443 for a headset on Wi-Fi)", type=_host_port,
         show=lambda v: f"{v[0]}:{v[1]}", metavar="HOST:PORT"),
    flag("--webxr-host", "source.webxr.server.cert_names", "webxr source: an address the headset uses, added to "
         "the certificate (repeatable)", append=True, metavar="NAME_OR_IP"),
    flag("--webxr-cert-dir", "source.webxr.server.cert_dir", "webxr source: certificate and token directory "
         "(none: ~/.config/haptic-act/webxr)"),
    flag("--webxr-no-tls", "source.webxr.server.tls", "webxr source: plain http (only for http://localhost, e.g. "
         "through adb reverse)", const=False),
    flag("--webxr-camera", "source.webxr.camera", "webxr source: the robot camera shown on the page"),
    flag("--webxr-smoothing-ms", ("source.webxr.smoothing.position_tau_s", "source.webxr.smoothing.rotation_tau_s",
                                  "source.webxr.smoothing.fingers_tau_s"),
         "webxr source: low-pass time constant [ms] (the lag it adds to a steady motion; 0: off)",
         type=_smoothing_ms, show=lambda v: f"{v[0] * 1e3:g}", metavar="MS"),
    flag("--duration", "duration_s", "stop after this many seconds"),
    flag("--no-engage", "client.engage", "do not ask for control", const=False),
    flag("--idle-release", "client.idle_release_s", "give control back after S s without a hand from the source "
         "(0: never)", metavar="S"),
    flag("--glove", "glove", "glove profile: dk1, nova or a profile JSON file"),
    flag("--inject", "inject", "inject latency / loss on this client's streams, e.g. "
         "'operator=300ms+-60ms,loss=20%'", metavar="SPEC"),
    flag("--inject-seed", "inject_seed", "seed of the injected faults"),
    flag("--quiet", "client.print_hz", "no status lines", const=0.0),
    *transport_flags("client.transport", "client"),
]
