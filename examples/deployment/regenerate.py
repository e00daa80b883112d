"""Writes the example Zenoh configurations of this folder from the same code `teleserver certs init` uses, with
paths as mounted at /deploy (docker/compose.yaml) and a placeholder instead of each password.

    .venv/bin/python examples/deployment/regenerate.py

A real deployment comes from `teleserver certs init` (a CA, certificates, random passwords); these files show
what it writes. tests/test_security_docker.py checks they are up to date.
"""

from __future__ import annotations

from pathlib import Path

from teleproto.keys import Keys
from teleserver.security.acl import access_control
from teleserver.security.deployment import DEFAULT_IDENTITIES, DeploymentSpec
from teleserver.security.limits import RateLimits, interceptors
from teleserver.security.zconfig import TlsFiles, node_config, router_config, write_config

HERE = Path(__file__).resolve().parent
PASSWORD = "PASSWORD-FROM-teleserver-certs-init"


def configs() -> dict[str, dict]:
    spec = DeploymentSpec(router_hosts=("router", "localhost"), mount_path="/deploy")
    out = {}
    for name in ("operator", "policy", "viewer", "server"):
        d = f"/deploy/{name}"
        tls = TlsFiles(root_ca=f"{d}/ca.pem", certificate=f"{d}/{name}.pem", private_key=f"{d}/{name}.key")
        out[name] = node_config((spec.connect_endpoint,), tls, user=name, password=PASSWORD,
                                identity=(name, name))  # each default identity has the role of its name
    tls = TlsFiles(root_ca="/deploy/router/ca.pem", certificate="/deploy/router/router.pem",
                   private_key="/deploy/router/router.key")
    acl = access_control(DEFAULT_IDENTITIES, Keys(spec.robot), by_certificate=True, by_username=True)
    out["router"] = router_config((spec.listen_endpoint,), tls, users_file="/deploy/router/users.txt",
                                  access_control=acl, interceptors=interceptors(RateLimits(), Keys(spec.robot)))
    return out


def main() -> None:
    for name, conf in configs().items():
        role = "the router" if name == "router" else f"the {name!r} identity"
        write_config(conf, HERE / f"{name}.json5",
                     comment=f"Example: the Zenoh configuration of {role}, as `teleserver certs init deploy "
                             "--router-host router --mount-path /deploy` writes it\n(a real one has its own "
                             "random password). Regenerate: python examples/deployment/regenerate.py")


if __name__ == "__main__":
    main()
