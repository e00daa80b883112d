"""Configuration files and flags (teleserver/settings/): round trips, overrides, every error, the shipped examples.

The commands' trees (`ServeConfig`, `TeleclientConfig`) are the real ones; the flags are parsed by the commands'
own parsers, so a test here fails when a command's file or flags stop meaning what the docs say.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from clients.config import TeleclientConfig
from clients.teleclient import build_parser as teleclient_parser
from clients.teleclient import config_from_args as teleclient_config
from teleserver.commands import build_parser
from teleserver.commands.serve import FLAGS as SERVE_FLAGS
from teleserver.commands.serve import config_from_args as serve_config
from teleserver.server.deployment import ServeConfig
from teleserver.settings import SettingsError, dump_config, from_dict, load_config, to_dict
from teleserver.settings.flags import _UNSET, _text
from teleserver.settings.tree import field_type, get_path

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def serve(argv: list[str]) -> ServeConfig:
    return serve_config(build_parser().parse_args(["serve", *argv]))


def client(argv: list[str]) -> TeleclientConfig:
    return teleclient_config(teleclient_parser().parse_args(argv))


def roundtrip(cfg, tmp_path: Path):
    path = tmp_path / "c.toml"
    path.write_text(dump_config(cfg, "a header"))
    return load_config(type(cfg)(), path)


# ------------------------------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("cls", [ServeConfig, TeleclientConfig])
def test_defaults_dump_and_load_back_unchanged(cls, tmp_path):
    cfg = cls()
    back = roundtrip(cfg, tmp_path)
    assert back == cfg
    assert dump_config(back) == dump_config(cfg)  # show -> load -> show is identical


def test_every_kind_of_value_survives_the_round_trip(tmp_path):
    cfg = serve(["--robot", "lab-2", "--no-cameras", "--camera-size", "240x320", "--policy-ensemble", "off",
                 "--haptics", "off", "--duration", "12.5", "--record-dir", "/data/eps", "--calibration", "mine.json",
                 "--backend", "xarm+inspire", "--arm-ip", "10.0.0.7", "--zenoh-config", "deploy/s.json5",
                 "--listen", "tls/0.0.0.0:7447", "--listen", "tcp/127.0.0.1:7448", "--realtime", "off", "-v"])
    # Literal, None from a value, Path, bool, tuple[str, ...], fixed tuples and nested tables all change
    assert cfg.server.policy.ensemble_m is None and cfg.server.recorder.directory == Path("/data/eps")
    assert cfg.server.transport.listen == ("tls/0.0.0.0:7447", "tcp/127.0.0.1:7448")
    assert cfg.server.transport.config_file == Path("deploy/s.json5") and cfg.run.verbose
    cfg = dataclasses.replace(cfg, server=dataclasses.replace(
        cfg.server, safety=dataclasses.replace(cfg.server.safety, workspace_lower=(-0.2, -0.5, 0.03))))
    assert roundtrip(cfg, tmp_path) == cfg
    c = client(["--source", "webxr", "--webxr-bind", "0.0.0.0:9443", "--webxr-host", "quest.local",
                "--webxr-smoothing-ms", "0", "--seed", "4", "--quiet", "--glove", "dk1"])
    assert roundtrip(c, tmp_path) == c
    assert c.source.webxr.server.port == 9443 and c.source.webxr.smoothing.fingers_tau_s == 0
    assert c.source.scripted.seed == c.source.operator.seed == 4 and c.client.print_hz == 0


def test_show_prints_toml_that_the_command_loads_back(tmp_path):
    run = [sys.executable, "-m", "teleserver", "config", "show", "--port", "7501", "--seed", "3"]
    first = subprocess.run(run, capture_output=True, text=True, timeout=60, check=True).stdout
    path = tmp_path / "shown.toml"
    path.write_text(first)
    again = subprocess.run([sys.executable, "-m", "teleserver", "serve", "--config", str(path), "--show-config"],
                           capture_output=True, text=True, timeout=60, check=True).stdout
    body = lambda text: [ln for ln in text.splitlines() if not ln.startswith("#")]  # noqa: E731  the header names the file
    assert body(again) == body(first)
    cfg = load_config(ServeConfig(), path)
    assert cfg.server.transport.listen == ("tcp/127.0.0.1:7501",) and cfg.server.sim.seed == 3


# --------------------------------------------------------------------------------------------------- overrides
def test_flags_override_the_file_and_the_file_overrides_the_defaults(tmp_path):
    path = tmp_path / "d.toml"
    path.write_text('[server.arbiter]\nsilence_timeout_s = 0.5\npolicy_silence_timeout_s = 2.0\n'
                    '[server.sim]\nseed = 9\n[viewer]\nenabled = false\n')
    cfg = serve(["--config", str(path), "--silence-timeout", "0.3"])
    assert cfg.server.arbiter.silence_timeout_s == 0.3  # the flag
    assert cfg.server.arbiter.policy_silence_timeout_s == 2.0 and cfg.server.sim.seed == 9  # the file
    assert not cfg.viewer.enabled
    assert cfg.server.clutch.scale == ServeConfig().server.clutch.scale  # neither: the default
    assert serve(["--config", str(path), "--seed", "0"]).server.sim.seed == 0  # a flag equal to the default wins


def test_no_flag_given_means_no_override():
    args = build_parser().parse_args(["serve"])
    assert not [k for k in vars(args) if k.startswith("flag_")]  # argparse holds no defaults of its own
    assert serve([]) == ServeConfig()
    assert client([]) == TeleclientConfig()


def test_later_transport_flags_win():
    assert serve(["--port", "7600"]).server.transport.listen == ("tcp/127.0.0.1:7600",)
    cfg = serve(["--port", "7600", "--zenoh-config", "s.json5"])  # the file's endpoints, not the loopback one
    assert cfg.server.transport.listen == () and cfg.server.transport.config_file == Path("s.json5")
    cfg = serve(["--zenoh-config", "s.json5", "--listen", "tls/0.0.0.0:7447"])
    assert cfg.server.transport.listen == ("tls/0.0.0.0:7447",)
    assert client(["--port", "7600"]).client.transport.connect == ("tcp/127.0.0.1:7600",)


def test_the_help_shows_the_dataclass_defaults():
    """No default is written twice: each flag's help shows the value the tree holds by default."""
    defaults = ServeConfig()
    serve_parser = build_parser()._subparsers._group_actions[0].choices["serve"]
    actions = {a.dest: a for a in serve_parser._actions}
    checked = 0
    for f in SERVE_FLAGS:
        field_type(ServeConfig, f.paths[0])  # every flag names a real field
        if f.const is not _UNSET:
            continue  # a switch sets a value, it has no default to show
        values = tuple(get_path(defaults, p) for p in f.paths)
        shown = f.show(values if len(values) > 1 else values[0]) if f.show else _text(values[0])
        assert actions[f.dest].help.endswith(f"(default {shown})") or actions[f.dest].help == f"default {shown}", f
        checked += 1
    assert checked > 30
    assert actions["flag_silence_timeout"].help.endswith("(default 0.25)")


# ------------------------------------------------------------------------------------------------------ errors
def error(tmp_path: Path, text: str, cls=ServeConfig) -> str:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SettingsError) as e:
        load_config(cls(), path)
    assert str(path) in str(e.value)
    return str(e.value)


def test_a_misspelt_key_is_named_with_the_valid_ones(tmp_path):
    msg = error(tmp_path, "[server.arbiter]\nsilence_timeout = 0.5\n")
    assert "unknown key 'server.arbiter.silence_timeout'" in msg and "did you mean 'silence_timeout_s'" in msg
    assert "valid keys here: silence_timeout_s, policy_silence_timeout_s" in msg
    assert "unknown key 'srever'" in error(tmp_path, "[srever]\nrobot = 'x'\n")
    assert "unknown key 'glov'" in error(tmp_path, "glov = 'dk1'\n", TeleclientConfig)


def test_wrong_types_and_shapes_are_named(tmp_path):
    assert "server.arbiter.silence_timeout_s: expected float, got str 'fast'" in error(
        tmp_path, "[server.arbiter]\nsilence_timeout_s = 'fast'\n")
    assert "server.publish_cameras: expected bool, got int 1" in error(tmp_path, "[server]\npublish_cameras = 1\n")
    assert "server.jpeg_quality: expected int, got float 80.5" in error(tmp_path, "[server]\njpeg_quality = 80.5\n")
    assert "backend.kind: 'ur5' is not one of 'sim', 'xarm+inspire'" in error(tmp_path, "[backend]\nkind = 'ur5'\n")
    assert "server.safety.workspace_lower: expected 3 values, got 2" in error(
        tmp_path, "[server.safety]\nworkspace_lower = [0.1, 0.2]\n")
    assert "server.sim.cameras[1]: expected str, got int 3" in error(tmp_path, "[server.sim]\ncameras = ['front', 3]\n")
    assert "server.arbiter: expected a table ([server.arbiter]), got int 3" in error(tmp_path, "[server]\narbiter = 3\n")
    assert "server.robot: expected str, got dict" in error(tmp_path, "[server.robot]\nx = 1\n")


def test_range_checks_of_the_dataclasses_name_their_table(tmp_path):
    msg = error(tmp_path, "[server.clutch]\nscale = 100.0\n")
    assert "server.clutch: scale must be in (0, 10], got 100.0" in msg
    msg = error(tmp_path, "[server]\nrobot = 'a/b'\n")
    assert "robot name 'a/b' must match" in msg


def test_bad_files_are_one_clear_line(tmp_path):
    assert "no such configuration file" in str(pytest.raises(SettingsError, load_config, ServeConfig(),
                                                             tmp_path / "nope.toml").value)
    assert "not valid TOML" in error(tmp_path, "[server\nrobot = 1\n")
    with pytest.raises(SettingsError, match="--scale: scale must be in"):
        serve(["--scale", "100"])
    path = tmp_path / "bad.toml"
    path.write_text("[server.arbiter]\nsilence_timeout = 0.5\n")
    for cmd in (["-m", "teleserver", "serve", "--no-viewer", "--config", str(path)],
                ["-m", "teleserver", "config", "show", "--config", str(path)]):
        p = subprocess.run([sys.executable, *cmd], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and "unknown key 'server.arbiter.silence_timeout'" in p.stderr, p.stderr
        assert "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "clients.teleclient", "--config", str(path)], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 1 and "teleclient: " in p.stderr and "unknown key 'server'" in p.stderr, p.stderr


def test_fields_that_are_not_configuration_are_neither_written_nor_accepted(tmp_path):
    d = to_dict(ServeConfig())
    assert "opener" not in d["server"]["recorder"]  # a callable
    assert "page_dir" not in to_dict(TeleclientConfig())["source"]["webxr"]["server"]  # an install path
    assert "glove" not in to_dict(TeleclientConfig())["client"]  # a profile object: the file names it instead
    with pytest.raises(SettingsError, match="unknown key 'server.recorder.opener'"):
        from_dict(ServeConfig(), {"server": {"recorder": {"opener": "open"}}})


def test_a_zenoh_file_in_a_transport_table_brings_its_own_endpoints(tmp_path):
    """As `--zenoh-config`: a table that names a Zenoh file drops the default loopback endpoints (which would
    override the file's); endpoints the same table names still apply."""
    path = tmp_path / "d.toml"
    path.write_text('[server.transport]\nconfig_file = "deploy/server.json5"\n')
    t = load_config(ServeConfig(), path).server.transport
    assert (t.config_file, t.listen, t.connect) == (Path("deploy/server.json5"), (), ())
    assert ServeConfig().server.transport.listen  # the default without a file is the loopback endpoint
    path.write_text('[server.transport]\nconfig_file = "s.json5"\nlisten = ["tcp/127.0.0.1:7501"]\n')
    assert load_config(ServeConfig(), path).server.transport.listen == ("tcp/127.0.0.1:7501",)
    path.write_text('[client.transport]\nmode = "client"\nconfig_file = "op.json5"\n')
    t = load_config(TeleclientConfig(), path).client.transport
    assert (t.listen, t.connect) == ((), ())


# ---------------------------------------------------------------------------------------------- the examples
def test_the_shipped_examples_load_and_say_what_they_claim():
    sim = load_config(ServeConfig(), CONFIGS / "sim.toml")
    assert sim == ServeConfig()  # "every value here is the default"
    robot = load_config(ServeConfig(), CONFIGS / "xarm7-inspire.toml")
    assert robot.backend.kind == "xarm+inspire" and robot.backend.arm.ip and robot.server.realtime.mode == "require"
    assert not robot.server.publish_cameras and robot.backend.calibration == "inspire_rh56_table1"
    op = load_config(TeleclientConfig(), CONFIGS / "secured-operator.toml")
    assert op.client.transport.mode == "client" and op.client.transport.listen == ()
    assert op.client.transport.config_file == Path("deploy/operator/operator.json5")
    assert op.source.kind == "webxr"
    assert len(list(CONFIGS.rglob("*.toml"))) >= 5
    for path in CONFIGS.rglob("*.toml"):  # every example names the command it is for on its first line
        first = path.read_text().splitlines()[0]
        assert first.startswith(("# teleserver serve --config", "# teleclient --config", "# policy ")), path


# ------------------------------------------------------------------------------------------------- policy
def policy_args(argv: list[str]):
    from policy.cli import build_parser as policy_parser

    return policy_parser().parse_args(argv)


def test_policy_eval_infers_on_one_thread_unless_told():
    """Two threads on a 2-core machine with anything else running made a query 2-4x slower (docs/policy.md)."""
    from policy.evaluate import EvalConfig

    assert policy_args(["eval", "x.pt", "--out", "r"]).threads == 1 and EvalConfig().threads == 1
    assert policy_args(["eval", "x.pt", "--out", "r", "--threads", "2"]).threads == 2


def test_policy_study_options_override_the_budget():
    from policy.cli import study_config

    tiny = study_config(policy_args(["study", "--budget", "tiny", "--out", "x"]))
    assert (tiny.preset, tiny.epochs, tiny.demos, tiny.batch_size, tiny.image_size) == ("tiny", 2, 2, None, None)
    # scripts/gpu_study.sh --dry-run: the paper's model on the tiny budget, at the batch and image size given
    dry = study_config(policy_args(["study", "--budget", "tiny", "--preset", "paper", "--image-size", "48x64",
                                    "--batch-size", "2", "--out", "x", "--task", "heavy"]))
    assert (dry.preset, dry.batch_size, dry.image_size, dry.epochs, dry.task) == ("paper", 2, (48, 64), 2, "heavy")
    cpu = study_config(policy_args(["study", "--out", "x"]))
    assert (cpu.preset, cpu.batch_size, cpu.demos, cpu.train_seeds) == ("cpu-small", None, 50, (0, 1))


@pytest.mark.parametrize("name", ["paper", "cpu-small", "tiny"])
def test_the_act_presets_as_files_are_the_presets(name):
    from policy.act.config import PolicyConfig, preset

    assert load_config(PolicyConfig(), CONFIGS / "act" / f"{name}.toml") == preset(name, haptic=True)


def test_policy_train_preset_then_file_then_flags(tmp_path):
    from policy.commands import train_config

    path = tmp_path / "t.toml"
    path.write_text("task = 'fragile'\n[train]\nepochs = 77\nlr = 0.002\n[model]\nhidden = 128\nheads = 4\n")
    cfg = train_config(policy_args(["train", "--preset", "cpu-small", "--config", str(path), "--model", "act",
                                    "--epochs", "5", "--image-size", "64x80"]))
    assert cfg.task == "fragile" and cfg.train.lr == 0.002 and cfg.model.hidden == 128  # the file
    assert cfg.train.epochs == 5 and not cfg.model.haptic and cfg.model.image_size == (64, 80)  # the flags
    assert cfg.model.ff == 1024 and cfg.train.checkpoint_every == 50  # the preset (cpu-small), not the paper's
    assert train_config(policy_args(["train", "--lr", "0.5"])).train.lr_backbone == 0.5  # one flag, two fields
    with pytest.raises(SettingsError, match="--task: unknown task 'glass'; choose from pick_place, fragile"):
        train_config(policy_args(["train", "--task", "glass"]))


def test_policy_serve_config_and_its_errors(tmp_path):
    from policy.commands import ServeWorkerConfig, serve_config

    cfg = serve_config(policy_args(["serve", "--checkpoint", "x.pt", "--client-id", "policy-2", "--quiet",
                                    "--port", "7700"]))
    assert cfg.worker.checkpoint == Path("x.pt") and cfg.worker.print_hz == 0 and not cfg.worker.scripted
    assert cfg.worker.transport.connect == ("tcp/127.0.0.1:7700",)
    assert roundtrip(cfg, tmp_path) == cfg
    with pytest.raises(SettingsError, match="not both"):
        serve_config(policy_args(["serve", "--checkpoint", "x.pt", "--scripted"]))
    path = tmp_path / "w.toml"
    path.write_text("[worker]\nthreds = 2\n")
    p = subprocess.run([sys.executable, "-m", "policy.cli", "serve", "--config", str(path)], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "unknown key 'worker.threds' (did you mean 'threads'?)" in p.stderr, p.stderr
    assert ServeWorkerConfig().worker.print_hz == 0.2  # the command's status line every 5 s (a library's: none)
