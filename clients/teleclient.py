"""`teleclient`: the operator-side shim as a command. Publishes the operator's hand (from a source) to the server
over Zenoh, with a heartbeat and a liveliness token, asks for control, and shows the haptic duty cycles it receives.

Every option is a field of `TeleclientConfig` (clients/config.py): `--config FILE.toml` loads a file (e.g.
configs/secured-operator.toml), the flags override it, `--show-config` prints the result as TOML.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import threading
from pathlib import Path

from clients.client import ClientConfig, TeleClient
from clients.config import FLAGS, TeleclientConfig
from clients.sources import HandSource
from teleserver.settings import SettingsError, add_flags, apply_flags, dump_config, load_config


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="teleclient", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=None, metavar="FILE.toml",
                   help="a configuration file (configs/secured-operator.toml); the flags below override it")
    p.add_argument("--show-config", action="store_true",
                   help="print the effective configuration (file, flags, defaults) as TOML and exit")
    add_flags(p, FLAGS, TeleclientConfig, TeleclientConfig())
    return p


def config_from_args(args: argparse.Namespace) -> TeleclientConfig:
    cfg = load_config(TeleclientConfig(), args.config) if args.config is not None else TeleclientConfig()
    return apply_flags(cfg, FLAGS, args)


def _webxr_source(cfg: TeleclientConfig) -> HandSource:
    from clients.sources.webxr import WebXRSource

    try:
        source = WebXRSource(cfg.source.webxr)
    except (ValueError, OSError) as e:
        raise SystemExit(f"teleclient: --source webxr: {e}") from None
    srv, server_cfg = source.server, cfg.source.webxr.server
    local = server_cfg.host in ("127.0.0.1", "localhost", "::1")
    hosts = list(server_cfg.cert_names) or ([] if local else ["<this machine's address>"])
    print(f"teleclient: WebXR page on {srv.url}", flush=True)
    for h in hosts:
        print(f"teleclient:   on the headset open {srv.url_for(h)}", flush=True)
    if srv.cert is not None:
        print(f"teleclient:   certificate {srv.cert.cert} (SHA-256 {srv.cert.fingerprint_sha256[:23]}...), "
              f"covers {', '.join(srv.cert.names)}", flush=True)
    return source


def make_source(cfg: TeleclientConfig) -> HandSource:
    src = cfg.source
    if src.kind == "scripted":
        from clients.sources.scripted import ScriptedSource

        return ScriptedSource(src.scripted)
    if src.kind == "operator":
        from clients.sources.operators import OperatorSource

        return OperatorSource(src.operator)
    if src.kind == "replay":
        from clients.sources.replay import ReplaySource

        if src.replay.file is None:
            raise SystemExit("teleclient: --source replay needs --file RECORDING.mcap (source.replay.file)")
        source = ReplaySource(src.replay.file, src.replay.playback)
        print(f"teleclient: replaying {source.duration:.1f} s of operator input from {src.replay.file}", flush=True)
        return source
    if src.kind == "webxr":
        return _webxr_source(cfg)
    from clients.sources.udp import UdpSource

    udp = UdpSource(src.udp.host, src.udp.port)
    print(f"teleclient: listening for JSON datagrams on udp {udp.address[0]}:{udp.address[1]}", flush=True)
    return udp


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from teleserver.realtime import drop_inherited_realtime

    drop_inherited_realtime("teleclient")
    try:
        cfg = config_from_args(args)
    except SettingsError as e:
        raise SystemExit(f"teleclient: {e}") from None
    if args.show_config:
        origin = f"{args.config}, the flags given, the defaults" if args.config else "the flags given, the defaults"
        sys.stdout.write(dump_config(cfg, f"teleclient: the effective configuration ({origin}).\n`teleclient "
                                          "--config FILE` loads it back unchanged; \"none\" stands for no value."))
        return 0
    logging.basicConfig(level=logging.WARNING)
    from teleserver.haptics.glove_profiles import get_glove_profile
    from teleserver.security.zconfig import check_client_id

    try:
        client_cfg: ClientConfig = dataclasses.replace(cfg.client, glove=get_glove_profile(cfg.glove))
        check_client_id(client_cfg.transport.config_file, client_cfg.client_id)
    except ValueError as e:
        raise SystemExit(f"teleclient: {e}") from None
    source = make_source(cfg)
    session = None
    if cfg.inject:
        from teleproto.session import open_session
        from teleserver.faults.shaper import ShapedSession
        from teleserver.faults.spec import InjectSpecError, parse_inject

        try:
            links = parse_inject(cfg.inject, seed=cfg.inject_seed)
        except InjectSpecError as e:
            source.close()
            raise SystemExit(f"teleclient: --inject: {e}") from None
        session = ShapedSession(open_session(client_cfg.transport), links, client_cfg.robot)
    stop = threading.Event()
    from teleproto.session import TransportError

    try:
        TeleClient(client_cfg, source, session=session).run(stop, cfg.duration_s)
    except KeyboardInterrupt:
        stop.set()
    except TransportError as e:  # nothing listening, or a router that refused our credentials: one clear line
        source.close()
        raise SystemExit(f"teleclient: {e}") from None
    finally:
        if session is not None:
            session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
