"""The router's `access_control` section for a set of identities: default deny, one subject per identity
(matched by certificate common name with mutual TLS and/or by username with user/password authentication; both
must match when both are on), one policy per identity: what every identity may read, and its role's writes under
its own client ids only (roles.identity_rules)."""

from __future__ import annotations

from collections.abc import Iterable

from teleproto.keys import Keys
from teleserver.security.roles import Identity, check_names, identity_rules, read_rules


def access_control(identities: Iterable[Identity], keys: Keys, *, by_certificate: bool,
                   by_username: bool) -> dict:
    """A Zenoh 1.x `access_control` object (JSON-able). Raises ValueError without any way to tell identities
    apart, or with a name used twice (or one that is another's prefix and a dash: roles.check_names)."""
    ids = list(identities)
    if not (by_certificate or by_username):
        raise ValueError("access control needs an authenticated identity: mutual TLS and/or user/password")
    check_names([i.name for i in ids])
    read = read_rules(keys)
    rules = {r.id: r for r in read}
    policies = []
    for i in ids:
        own = identity_rules(i, keys)
        rules.update({r.id: r for r in own})
        policies.append({"id": f"identity.{i.name}", "subjects": [i.name],
                         "rules": [r.id for r in read] + [r.id for r in own]})
    subjects = []
    for i in ids:
        subject: dict = {"id": i.name}
        if by_certificate:
            subject["cert_common_names"] = [i.name]
        if by_username:
            subject["usernames"] = [i.name]
        subjects.append(subject)
    return {"enabled": True, "default_permission": "deny", "rules": [r.to_json() for r in rules.values()],
            "subjects": subjects, "policies": policies}
