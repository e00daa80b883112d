"""The command line and the built package, as a user gets them."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from teleserver.cli import main
from teleserver.robot.urdf import packaged_urdf_path

pytestmark = pytest.mark.realtime  # retried once on failure (tests/conftest.py)

ROOT = Path(__file__).resolve().parents[1]


def test_urdf_command_writes_the_packaged_description(tmp_path, capsys):
    out = tmp_path / "robot.urdf"
    assert main(["urdf", "-o", str(out)]) == 0
    assert out.read_text() == packaged_urdf_path().read_text()
    assert main(["urdf", "--path"]) == 0
    assert capsys.readouterr().out.strip() == str(packaged_urdf_path())


def test_mjcf_command_gives_a_loadable_scene(tmp_path):
    import mujoco

    out = tmp_path / "scene.xml"
    assert main(["mjcf", "--seed", "3", "-o", str(out)]) == 0
    model = mujoco.MjModel.from_xml_path(str(out))
    assert model.nu == 13 and model.ncam == 2


def test_sim_demo_runs_in_real_time_and_writes_frames(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "teleserver", "sim-demo", "--duration", "2", "--frames", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "rtf=" in proc.stdout
    assert (tmp_path / "front.png").stat().st_size > 1000 and (tmp_path / "wrist.png").exists()


def test_wheel_ships_the_description_and_profiles(tmp_path):
    import shutil

    src = tmp_path / "src"  # build from a copy: setuptools leaves build/ behind in the source tree
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "__pycache__"))
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path),
         str(src)],
        check=True, capture_output=True, timeout=300,
    )
    (wheel,) = tmp_path.glob("*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "teleserver/robot/assets/xarm7_inspire.urdf" in names
    assert {"teleserver/haptics/profiles/inspire_rh56_table1.json", "teleserver/haptics/profiles/sim_inspire.json"} <= names
    assert {"clients/__init__.py", "policy/__init__.py", "web_assets/__init__.py"} <= names
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "teleserver = teleserver.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()


def test_serve_renders_the_chosen_cameras_at_the_chosen_size():
    """`teleserver serve --cameras front --camera-size 120x160`: only that camera, at that size, on the wire."""
    import socket
    import time

    from teleproto.keys import Keys
    from teleproto.messages import CameraFrameMsg
    from teleproto.session import client_default, open_session

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "teleserver", "serve", "--no-viewer", "--duration", "30",
                             "--port", str(port), "--cameras", "front", "--camera-size", "120x160"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    frames: list[CameraFrameMsg] = []
    try:
        with open_session(client_default(port)) as session:
            sub = session.declare_subscriber(Keys().camera_any,
                                             lambda smp: frames.append(CameraFrameMsg.decode(smp.payload.to_bytes())))
            deadline = time.monotonic() + 30
            while len(frames) < 10 and time.monotonic() < deadline and proc.poll() is None:
                time.sleep(0.1)
            sub.undeclare()
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    assert len(frames) >= 10, err
    assert {f.camera for f in frames} == {"front"}
    assert {(f.height, f.width) for f in frames} == {(120, 160)}
