"""docker/: what can be checked without a container engine. The compose file's commands parse with the real
command-line parsers, the files they name exist in a deployment made by the compose file's own `certs` command and
are mounted into the service that reads them (certificate paths inside the configs too), the viewer is published
on loopback only, the build targets exist, and docs/deployment.md shows the same commands."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest

from clients.teleclient import build_parser as teleclient_parser
from teleserver.commands import build_parser as teleserver_parser
from teleserver.cli import main as teleserver_main

yaml = pytest.importorskip("yaml")

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"


def _compose() -> dict:
    return yaml.safe_load((DOCKER / "compose.yaml").read_text())


def _targets() -> dict[str, list[str]]:
    """Dockerfile stage name -> its CMD (exec form)."""
    stages: dict[str, list[str]] = {}
    current = None
    for line in (DOCKER / "Dockerfile").read_text().splitlines():
        if m := re.match(r"FROM\s+\S+\s+AS\s+(\S+)", line, re.I):
            current = m.group(1)
            stages[current] = []
        elif line.startswith("CMD") and current:
            stages[current] = json.loads(line[3:].strip())
    return stages


def _parse(command: list[str]):
    prog, *args = command
    parser = {"teleserver": teleserver_parser, "teleclient": teleclient_parser}[prog]()
    return parser.parse_args(args)  # SystemExit on an unknown subcommand or flag


def _host_path(service: dict, container_path: str, base: Path = DOCKER) -> Path | None:
    """Where a container path of `service` lies on the host (through its bind mounts, relative to `base`, the
    compose file's folder), None if not mounted."""
    best = None
    for vol in service.get("volumes", []):
        src, dst, *_ = vol.split(":")
        if not src.startswith((".", "/")):
            continue  # a named volume
        if container_path == dst or container_path.startswith(dst.rstrip("/") + "/"):
            if best is None or len(dst) > len(best[1]):
                best = (src, dst)
    if best is None:
        return None
    return (base / best[0]).resolve() / Path(container_path).relative_to(best[1])


def test_compose_commands_exist_and_their_files_are_mounted(tmp_path):
    services = _compose()["services"]
    assert {"router", "server", "client"} <= set(services)
    targets = _targets()
    assert set(targets) >= {"client", "server"}
    for name, svc in services.items():
        assert svc["build"]["target"] in targets, name
        assert (DOCKER / svc["build"]["context"] / svc["build"]["dockerfile"]).resolve() == DOCKER / "Dockerfile"
        _parse(svc["command"])
    for target in ("client", "server"):
        _parse(targets[target])
    # Make the deployment with the compose file's own certs command, into a copy of the repository layout.
    base = tmp_path / "docker"
    base.mkdir()
    certs = services["certs"]
    deploy_host = _host_path(certs, "/deploy", base)
    assert deploy_host == tmp_path / "deploy"
    cmd = list(certs["command"][1:])
    cmd[cmd.index("/deploy")] = str(deploy_host)  # the folder argument; --mount-path /deploy stays
    assert teleserver_main(cmd) == 0
    assert teleserver_main(cmd) == 0  # --exist-ok: running it again is harmless
    for name in ("router", "server", "client"):
        svc = services[name]
        for arg in svc["command"]:
            if not arg.startswith("/deploy/"):
                continue
            host = _host_path(svc, arg, base)
            assert host is not None and host.is_file(), f"{name}: {arg} is not mounted or missing"
            # ... and every file that config names is visible in the same container.
            conf = json.loads("".join(ln for ln in host.read_text().splitlines(True) if not ln.startswith("//")))
            tls = conf.get("transport", {}).get("link", {}).get("tls", {})
            files = [v for k, v in tls.items() if isinstance(v, str) and k.endswith(("certificate", "key"))]
            files += [conf.get("transport", {}).get("auth", {}).get("usrpwd", {}).get("dictionary_file")]
            for f in filter(None, files):
                seen = _host_path(svc, f, base)
                assert seen is not None and seen.is_file(), f"{name}: {f} (named in {arg}) is not mounted"
        assert all(v.endswith(":ro") for v in svc["volumes"] if v.startswith("../deploy")), name  # read-only
    # The server dials the router by the name the router's certificate carries.
    server_conf = _host_path(services["server"], "/deploy/server/server.json5", base)
    assert "tls/router:7447" in server_conf.read_text()
    assert "7447:7447" in services["router"]["ports"]


def test_the_viewer_is_published_on_loopback_only_and_exposing_it_is_explicit():
    from teleserver.commands.serve import config_from_args

    server = _compose()["services"]["server"]
    viewer = config_from_args(_parse(server["command"])).viewer  # the configuration the command runs with
    assert viewer.expose and viewer.host == "0.0.0.0"  # inside the container, said out loud
    assert server["ports"] == [f"127.0.0.1:{viewer.port}:{viewer.port}"]  # the host: loopback only
    assert str(viewer.zenoh_config) == "/deploy/viewer/viewer.json5"  # the viewer's own, read-only identity


def test_docs_show_the_compose_commands_and_keys_stay_out_of_images():
    docs = (ROOT / "docs" / "deployment.md").read_text()
    flat = " ".join(docs.split())
    for name, svc in _compose()["services"].items():
        assert shlex.join(svc["command"]) in flat, f"docs/deployment.md lacks the {name} command"
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert "deploy" in ignored  # certificates and keys never enter a build context
    dockerfile = (DOCKER / "Dockerfile").read_text()
    for src in re.findall(r"^COPY\s+(.+?)\s+\S+$", dockerfile, re.M):
        for part in src.split():
            assert (ROOT / part).exists(), f"Dockerfile copies {part}, which does not exist"


def test_example_configs_are_what_the_generator_writes_and_zenoh_loads_them():
    import runpy

    import zenoh

    configs = runpy.run_path(str(ROOT / "examples" / "deployment" / "regenerate.py"))["configs"]()
    for name, conf in configs.items():
        path = ROOT / "examples" / "deployment" / f"{name}.json5"
        text = "".join(ln for ln in path.read_text().splitlines(True) if not ln.startswith("//"))
        assert json.loads(text) == conf, f"{path} is stale: run python examples/deployment/regenerate.py"
        zenoh.Config.from_file(str(path))


def test_the_image_copies_every_package_the_project_installs():
    """`pip install .` in the image builds from what was copied: a package left out (teleproto once was) would
    make every image fail at its first import."""
    import tomllib

    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = {p.rstrip("*") for p in include}
    copied = set()
    for line in (DOCKER / "Dockerfile").read_text().splitlines():
        if line.startswith("COPY "):
            *sources, _ = line.split()[1:]
            copied |= {s.rstrip("/") for s in sources if not s.startswith("--")}
    assert packages and all((ROOT / p).is_dir() for p in packages)
    assert packages <= copied, f"the Dockerfile does not COPY {sorted(packages - copied)}"
    assert {"pyproject.toml", "README.md"} <= copied
