"""The kernel path: two network namespaces of our own joined by a veth pair, with tc-netem delay / jitter / loss
on both ends, so a server and a client run in separate network stacks as if across a real link.

Needs root, `ip` and a kernel with the netem queueing discipline (`sch_netem`). `netem_available()` says whether
this machine has it (by trying in a throwaway namespace) and why not; callers skip otherwise. Nothing here
touches the host's interfaces: the addresses (10.213.0.1/30 and 10.213.0.2/30 by default) live only inside the
two namespaces, which are deleted on exit.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid
from dataclasses import dataclass

DEFAULT_SUBNET = "10.213.0"


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(argv), capture_output=True, text=True, check=check, timeout=20)


def namespaces_available() -> tuple[bool, str]:
    """(True, "") if we can create network namespaces here (root and `ip`), else (False, why)."""
    if shutil.which("ip") is None:
        return False, "the `ip` tool (iproute2) is missing"
    if os.geteuid() != 0:
        return False, "network namespaces need root"
    name = f"tfz-probe-{uuid.uuid4().hex[:6]}"
    r = _run("ip", "netns", "add", name, check=False)
    if r.returncode != 0:
        return False, f"`ip netns add` failed: {r.stderr.strip()}"
    _run("ip", "netns", "del", name, check=False)
    return True, ""


def netem_available() -> tuple[bool, str]:
    """(True, "") if `tc qdisc add ... netem` works (tried on the loopback of a throwaway namespace)."""
    ok, why = namespaces_available()
    if not ok:
        return False, why
    if shutil.which("tc") is None:
        return False, "the `tc` tool (iproute2) is missing"
    name = f"tfz-probe-{uuid.uuid4().hex[:6]}"
    _run("ip", "netns", "add", name)
    try:
        _run("ip", "-n", name, "link", "set", "lo", "up")
        r = _run("tc", "-n", name, "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms", check=False)
        if r.returncode != 0:
            return False, f"tc netem is not available on this kernel: {r.stderr.strip() or r.stdout.strip()}"
        return True, ""
    finally:
        _run("ip", "netns", "del", name, check=False)


@dataclass(frozen=True)
class NetemLink:
    """netem on one veth end (egress, i.e. what leaves that namespace): delay_ms [ms] with jitter_ms [ms]
    (normal distribution, netem's), loss [0, 1], duplicate [0, 1], reorder [0, 1] (with a delay)."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0

    def tc_args(self) -> list[str]:
        args = ["netem", "delay", f"{self.delay_ms:g}ms"]
        if self.jitter_ms:
            args += [f"{self.jitter_ms:g}ms", "distribution", "normal"]
        if self.loss:
            args += ["loss", f"{self.loss * 100:g}%"]
        if self.duplicate:
            args += ["duplicate", f"{self.duplicate * 100:g}%"]
        if self.reorder:
            args += ["reorder", f"{self.reorder * 100:g}%"]
        return args


class NetnsPair:
    """Namespaces `<tag>-a` (address SUBNET.1) and `<tag>-b` (SUBNET.2) joined by veth; netem on each end where
    given (a_to_b shapes what A sends, b_to_a what B sends). Use as a context manager; `popen(side, argv)` runs a
    command inside a namespace."""

    def __init__(self, a_to_b: NetemLink | None = None, b_to_a: NetemLink | None = None,
                 subnet: str = DEFAULT_SUBNET, tag: str | None = None) -> None:
        self.tag = tag or f"tfz{uuid.uuid4().hex[:6]}"
        self.ns = {"a": f"{self.tag}-a", "b": f"{self.tag}-b"}
        self.addr = {"a": f"{subnet}.1", "b": f"{subnet}.2"}
        self.links = {"a": a_to_b, "b": b_to_a}
        self._up = False

    def __enter__(self) -> "NetnsPair":
        try:
            for side in ("a", "b"):
                _run("ip", "netns", "add", self.ns[side])
                _run("ip", "-n", self.ns[side], "link", "set", "lo", "up")
            va, vb = f"{self.tag}a", f"{self.tag}b"  # interface names <= 15 characters
            _run("ip", "link", "add", va, "netns", self.ns["a"], "type", "veth", "peer", "name", vb, "netns",
                 self.ns["b"])
            for side, dev in (("a", va), ("b", vb)):
                ns = self.ns[side]
                _run("ip", "-n", ns, "addr", "add", f"{self.addr[side]}/30", "dev", dev)
                _run("ip", "-n", ns, "link", "set", dev, "up")
                link = self.links[side]
                if link is not None:
                    _run("tc", "-n", ns, "qdisc", "add", "dev", dev, "root", *link.tc_args())
            self._up = True
            return self
        except BaseException:
            self.close()
            raise

    def popen(self, side: str, argv: list[str], **kw: object) -> subprocess.Popen[str]:
        """Run argv inside namespace `side` ("a" or "b")."""
        return subprocess.Popen(["ip", "netns", "exec", self.ns[side], *argv], text=True, **kw)  # type: ignore

    def run(self, side: str, argv: list[str], timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["ip", "netns", "exec", self.ns[side], *argv], capture_output=True, text=True,
                              timeout=timeout_s)

    def close(self) -> None:
        for ns in self.ns.values():  # deleting a namespace deletes its end of the veth, and so the pair
            _run("ip", "netns", "del", ns, check=False)
        self._up = False

    def __exit__(self, *exc: object) -> None:
        self.close()
