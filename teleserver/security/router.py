"""`teleserver router`: a Zenoh router in this process (for machines without `zenohd`), configured by a Zenoh
configuration file (`teleserver certs init` writes one with TLS, authentication and access control) or by
`--listen` endpoints, and reporting what its access control refused.

Zenoh writes its log to this process's stdout (fd 1). To report denials the router puts a pipe in front of fd 1:
a reader thread passes warnings and errors through, turns access-control denials into one `router: DENIED ...`
line per new (identity, message, key) and counts the rest (`DenialLog`); this command's own lines go to the
original stdout. Zenoh's log writes are synchronous: the pipe is enlarged to 1 MiB so that a stalled reader
(this VM stalls processes for 100-300 ms) does not stall routing; `--no-denial-report` takes the pipe away.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from teleserver.security.denials import DenialLog
from teleserver.stop_signals import stop_on
from teleproto.exposure import check

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
# TRACE: the interceptor's per-message decisions (denials included); DEBUG: who connects (TLS common name) and why
# a session was refused (user/password). Both are a few lines per connection.
PIPE_BYTES = 1 << 20  # ~4000 log lines: several seconds of ACL decisions at full rate
LOG_FILTER = (f"warn,{ACL_TARGET}=trace,zenoh_link_tls::unicast=debug,"
              "zenoh_transport::unicast::establishment::accept=debug")


@dataclass(frozen=True)
class RouterConfig:
    """config_file: a Zenoh configuration (JSON5; mode is forced to router). listen: endpoints that replace the
    file's (default, without a file: tcp/127.0.0.1:7447, plain TCP on loopback). report_denials: read Zenoh's
    access-control log (costs one log line per routed message at TRACE: see benchmarks/router_benchmark.py).
    status_every_s: print the denial counters this often when they changed (0: only at exit)."""

    config_file: Path | None = None
    listen: tuple[str, ...] = ()
    report_denials: bool = True
    status_every_s: float = 10.0
    insecure: bool = False  # listen on the network without TLS and access control anyway (transport/exposure.py)

    def __post_init__(self) -> None:
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"router config {self.config_file} is not a file")
        for e in self.listen:
            if "/" not in e:
                raise ValueError(f"endpoint {e!r} must look like proto/address:port, e.g. tls/0.0.0.0:7447")
        if self.status_every_s < 0:
            raise ValueError("status_every_s must be >= 0")


def zenoh_router_config(cfg: RouterConfig):
    import zenoh

    conf = zenoh.Config.from_file(str(cfg.config_file)) if cfg.config_file else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    if cfg.listen or cfg.config_file is None:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen or (DEFAULT_LISTEN,))))
    if cfg.config_file is None:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def describe(conf) -> str:
    """One line: where the router listens and which security it runs with."""
    get = lambda key: json.loads(conf.get_json(key))  # noqa: E731
    tls = get("transport/link/tls")
    parts = [", ".join(get("listen/endpoints") or [])]
    if tls.get("listen_certificate"):
        parts.append("mutual TLS" if tls.get("enable_mtls") else "TLS")
    if get("transport/auth/usrpwd").get("dictionary_file"):
        parts.append("user/password")
    acl = get("access_control")
    if acl.get("enabled"):
        parts.append(f"access control (default {acl.get('default_permission')}, "
                     f"{len(acl.get('subjects') or [])} identities)")
    else:
        parts.append("no access control")
    return "; ".join(parts)


class _LogTap:
    """A pipe in front of fd 1 (where Zenoh logs); our own output goes to `out`, the original stdout."""

    def __init__(self, log: DenialLog) -> None:
        self.log = log
        sys.stdout.flush()
        self._saved = os.dup(1)
        self.out: TextIO = os.fdopen(os.dup(self._saved), "w", buffering=1)
        r, w = os.pipe()
        try:  # Zenoh's log writes block when the pipe is full: room for seconds of lines if this reader stalls
            fcntl.fcntl(w, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_BYTES)
        except OSError:
            pass  # the default 64 KiB (pipe-max-size lower, or not Linux)
        os.dup2(w, 1)
        os.close(w)
        self._reader = os.fdopen(r, "r", errors="replace")
        self._thread = threading.Thread(target=self._pump, name="router-log", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        for line in self._reader:
            report = self.log.feed(line)
            if report is not None:
                print(f"router: {report}", file=self.out, flush=True)
            elif (" WARN " in line or " ERROR " in line) and "zenoh_link_tls" not in line:  # TLS ones: reported
                self.out.write(line)
                self.out.flush()

    def close(self) -> None:
        sys.stdout.flush()
        os.dup2(self._saved, 1)  # the pipe's last writer closes: the pump sees EOF
        os.close(self._saved)
        self._thread.join(2.0)


def run(cfg: RouterConfig, stop: threading.Event, duration_s: float | None = None) -> DenialLog:
    import zenoh

    log = DenialLog()
    tap = _LogTap(log) if cfg.report_denials else None
    out = tap.out if tap else sys.stdout
    # RUST_LOG, when set, replaces the filter (and then decides what the report can see).
    zenoh.init_log_from_env_or(LOG_FILTER if cfg.report_denials else "warn")
    try:
        conf = zenoh_router_config(cfg)
        check(conf, "teleserver router", cfg.insecure)  # PermissionError: refused (main says why)
        with zenoh.open(conf) as session:
            print(f"router: {session.zid()} listening on {describe(conf)}; Ctrl-C stops", file=out, flush=True)
            t0 = time.monotonic()
            last_total, next_status = 0, t0 + cfg.status_every_s
            while not stop.wait(0.2):
                now = time.monotonic()
                if duration_s is not None and now - t0 >= duration_s:
                    break
                if cfg.status_every_s > 0 and now >= next_status:
                    next_status = now + cfg.status_every_s
                    total = log.total + sum(log.refused.values())
                    if total != last_total:
                        last_total = total
                        print(f"router: {log.total} messages denied, {sum(log.refused.values())} connections "
                              "refused so far", file=out, flush=True)
        busy = log.total or log.unmatched or log.refused
        print("router: stopped; denials:" if busy else "router: stopped; no denials",
              file=out, flush=True)
        for line in log.summary():
            print(f"router: {line}", file=out, flush=True)
    finally:
        if tap is not None:
            tap.close()
    return log


def main(config_file: Path | None, listen: list[str] | None, report_denials: bool, status_every_s: float,
         duration_s: float | None, insecure: bool = False) -> int:
    try:
        cfg = RouterConfig(config_file=config_file, listen=tuple(listen or ()), report_denials=report_denials,
                           status_every_s=status_every_s, insecure=insecure)
    except ValueError as e:
        print(f"teleserver router: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    stop_on(stop, signal.SIGINT, signal.SIGTERM)
    try:
        run(cfg, stop, duration_s)
    except PermissionError as e:  # would listen on the network unsecured
        print(f"teleserver router: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # a bad config or a port in use: one clear line
        print(f"teleserver router: could not run: {e}", file=sys.stderr)
        return 1
    return 0
