"""Secure multi-machine deployment: a certificate authority, identities and roles, Zenoh access-control rules,
router and node configurations, the `teleserver router` command and its denial report (docs/deployment.md)."""

from teleserver.security.acl import access_control
from teleserver.security.ca import CertificateAuthority, CertSpec, IssuedCert, common_name
from teleserver.security.denials import Denial, DenialLog
from teleserver.security.deployment import (Deployment, DeploymentSpec, add_identity, create, load_spec,
                                            remove_identity)
from teleserver.security.roles import (ROLES, Identity, Role, Rule, check_names, identity_rules, may_speak_as,
                                       own_ids, read_rules)
from teleserver.security.zconfig import TlsFiles, node_config, router_config, write_config

__all__ = [
    "CertSpec", "CertificateAuthority", "Denial", "DenialLog", "Deployment", "DeploymentSpec", "Identity",
    "IssuedCert", "ROLES", "Role", "Rule", "TlsFiles", "access_control", "add_identity", "check_names", "common_name",
    "create", "identity_rules", "load_spec", "may_speak_as", "node_config", "own_ids", "read_rules", "remove_identity",
    "router_config", "write_config",
]
