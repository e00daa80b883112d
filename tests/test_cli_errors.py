"""Startup errors of the commands are one clear line (no traceback)."""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest


def test_unreachable_router_is_one_clear_line():
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = subprocess.run([sys.executable, "-m", "clients.teleclient", "--source", "scripted", "--mode", "client",
                        "--connect", f"tcp/127.0.0.1:{port}", "--duration", "2", "--quiet"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 1
    assert f"could not open a Zenoh session via tcp/127.0.0.1:{port}" in p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize("args, text", [
    (["--scale", "100"], "scale must be in (0, 10]"),
    (["--policy-blend", "20"], "blend_s must be in [0.0, 10.0]"),
    (["--policy-ensemble", "much"], "a weight M >= 0 or off"),
    (["--camera-size", "10x3"], "at least 16x16"),
    (["--camera-size", "big"], "HEIGHTxWIDTH"),
    (["--cameras", "front,top"], "unknown cameras ['top']"),
])
def test_bad_server_options_are_one_clear_line(args, text):
    p = subprocess.run([sys.executable, "-m", "teleserver", "serve", "--no-viewer", "--duration", "1", *args],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert text in p.stderr and "Traceback" not in p.stderr


def test_policy_serve_needs_a_checkpoint_or_scripted():
    for args, text in (([], "give --checkpoint PATH or --scripted (exactly one)"),
                       (["--scripted", "--checkpoint", "x.pt"], "give a checkpoint or scripted=True, not both")):
        p = subprocess.run([sys.executable, "-m", "policy.cli", "serve", "--duration", "1", *args],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        assert text in p.stderr and "Traceback" not in p.stderr


def test_status_lines_print_a_dash_before_there_is_a_figure():
    from teleserver.commands.serve import _ms

    assert _ms(None) == "-" and _ms(float("nan")) == "-" and _ms(1.234) == "1.23ms"
