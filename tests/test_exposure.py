"""No accidental exposure (transport/exposure.py): a server, router or client that would listen on a non-loopback
endpoint without TLS and access control refuses to start unless --insecure, and then warns in one line; loopback
and a secured router's configuration (`teleserver certs init`) need nothing."""

from __future__ import annotations

import json

import pytest
import zenoh

from teleserver.cli import main as teleserver_main
from teleserver.security.deployment import DeploymentSpec, create
from teleproto.exposure import exposure, is_loopback
from teleproto.session import ExposureRefused, TransportConfig, open_session

from test_teleop_e2e import free_port


def _conf(listen: list[str], **extra) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("listen/endpoints", json.dumps(listen))
    for k, v in extra.items():
        c.insert_json5(k, json.dumps(v))
    return c


def test_loopback_is_recognised():
    for e in ("tcp/127.0.0.1:7447", "tcp/127.3.2.1:0", "tcp/[::1]:7447", "tls/localhost:7447",
              "udp/127.0.0.1:9?rel=0", "unixsock-stream//tmp/zenoh.sock"):
        assert is_loopback(e), e
    for e in ("tcp/0.0.0.0:7447", "tcp/[::]:7447", "tcp/192.0.2.10:7447", "tls/robot-pc:7447",
              "tcp/10.0.0.1:1#iface=eth0"):
        assert not is_loopback(e), e


def test_what_counts_as_secured(tmp_path):
    assert exposure(_conf(["tcp/127.0.0.1:7447"])).endpoints == ()
    assert not exposure(_conf(["tcp/0.0.0.0:7447"])).secure
    assert not exposure(_conf(["tls/0.0.0.0:7447"])).secure  # TLS alone: any certificate holder may do anything
    assert not exposure(_conf(["tcp/0.0.0.0:7447"], access_control={"enabled": True})).secure  # ACL on plain TCP
    assert exposure(_conf(["tcp/0.0.0.0:7447"], mode="client")).endpoints == ()  # a Zenoh client never listens
    dep = create(DeploymentSpec(port=free_port()), tmp_path / "d")  # listens on tls/0.0.0.0 with access control
    ex = exposure(zenoh.Config.from_file(str(dep.router_config)))
    assert ex.endpoints and ex.secure


def test_a_session_on_the_network_is_refused_unless_insecure_then_warns_once(capsys):
    listen = (f"tcp/0.0.0.0:{free_port()}",)
    with pytest.raises(ExposureRefused, match="without TLS and access control.*--insecure"):
        open_session(TransportConfig(listen=listen))
    with open_session(TransportConfig(listen=listen, insecure=True)):
        pass
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "WARNING --insecure" in err[0] and "anyone who reaches it can drive the robot" in err[0]
    with open_session(TransportConfig(listen=(f"tcp/127.0.0.1:{free_port()}",))):  # loopback: nothing said
        pass
    assert capsys.readouterr().err == ""


def test_the_router_command_refuses_an_unsecured_network_listener(capsys):
    port = free_port()
    assert teleserver_main(["router", "--listen", f"tcp/0.0.0.0:{port}", "--duration", "0.1",
                            "--no-denial-report"]) == 2
    captured = capsys.readouterr()
    assert "without TLS and access control" in captured.err and "listening on" not in captured.out
    assert teleserver_main(["router", "--listen", f"tcp/0.0.0.0:{port}", "--duration", "0.1", "--insecure",
                            "--no-denial-report"]) == 0
    captured = capsys.readouterr()
    assert sum("WARNING --insecure" in ln for ln in captured.err.splitlines()) == 1 and "listening on" in captured.out
