"""Rendering with MuJoCo (Mesa's software OpenGL) and importing torch's triton-loading modules, in either order,
in fresh interpreters: no order may crash (issue 20; render-then-`import torchvision.ops` segfaulted, exit 139,
because Mesa's global libLLVM captured libtriton's LLVM symbols; see teleserver/sim/llvm_guard.py)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import sys
    import teleserver  # the guard is installed here, as MUJOCO_GL is chosen
    import mujoco
    import numpy as np

    XML = ('<mujoco><worldbody><light pos="0 0 2"/><camera name="cam" pos="0 -1 0.5" xyaxes="1 0 0 0 0.5 1"/>'
           '<geom type="box" size=".1 .1 .1" rgba="1 0 0 1"/></worldbody></mujoco>')

    def render():
        from teleserver.sim.render import CameraRig
        model = mujoco.MjModel.from_xml_string(XML)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        rig = CameraRig(model, 64, 64, ("cam",))
        img = rig.render(data, "cam")
        rig.close()
        raw = mujoco.Renderer(model, 64, 64)  # a user's own renderer, not ours
        raw.update_scene(data, camera="cam")
        assert raw.render().shape == (64, 64, 3)
        raw.close()
        assert img.shape == (64, 64, 3) and int(img[..., 0].max()) > 100, "the red box is not in the image"

    def torch_side(compile_too):
        global llvm_before_torch
        from teleserver.sim.llvm_guard import foreign_llvm_loaded
        llvm_before_torch = foreign_llvm_loaded()  # osmesa: `import mujoco` already loads Mesa
        import torch
        import torchvision.ops  # imports torch._dynamo, which imports triton when it may
        x = torch.rand(4, 4)
        assert torchvision.ops.box_area(torch.tensor([[0.0, 0.0, 2.0, 3.0]])).item() == 6.0
        if compile_too:
            f = torch.compile(lambda t: torch.sin(t) * 2 + 1)
            torch.testing.assert_close(f(x), torch.sin(x) * 2 + 1)

    order, compile_too = sys.argv[1], sys.argv[2] == "1"
    if order == "render-import":
        render(); torch_side(compile_too)
    else:
        torch_side(compile_too); render()
    print("OK", "triton" in sys.modules, llvm_before_torch)
""")


def _run(gl: str, order: str, compile_too: bool) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL=gl, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if gl == "osmesa":
        env["PYOPENGL_PLATFORM"] = "osmesa"
    return subprocess.run([sys.executable, "-c", SCRIPT, order, "1" if compile_too else "0"], check=False, cwd=ROOT,
                          env=env,
                          capture_output=True, text=True, timeout=300)


def _available(gl: str) -> bool:
    probe = "import teleserver, mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); mujoco.Renderer(m, 8, 8)"
    env = dict(os.environ, MUJOCO_GL=gl, PYOPENGL_PLATFORM=gl if gl == "osmesa" else "egl",
               PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", probe], check=False, env=env, capture_output=True, timeout=120)
    return r.returncode == 0


@pytest.mark.parametrize("gl", ["egl", "osmesa"])
@pytest.mark.parametrize("order", ["render-import", "import-render"])
def test_render_and_torch_in_either_order_exit_cleanly(gl, order):
    if not _available(gl):
        pytest.skip(f"no MUJOCO_GL={gl} rendering on this machine")
    r = _run(gl, order, compile_too=(gl == "egl" and order == "render-import"))
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout}\n{r.stderr[-3000:]}"
    _, triton_loaded, llvm_before_torch = r.stdout.split()[-3:]
    if llvm_before_torch == "True":  # Mesa's LLVM came first: triton is kept out, torch runs without it
        assert triton_loaded == "False"
        assert "not importing triton" in r.stderr
    else:  # triton (when installed) loaded first and keeps working
        pytest.importorskip("triton")
        assert triton_loaded == "True"


def test_guard_is_installed_once_and_ignores_other_modules():
    import teleserver  # noqa: F401
    from teleserver.sim import llvm_guard

    guards = [f for f in sys.meta_path if isinstance(f, llvm_guard.TritonGuard)]
    assert len(guards) == 1 and llvm_guard.install() is guards[0]
    assert guards[0].find_spec("numpy") is None and guards[0].find_spec("tritonclient") is None
