"""Recorded episodes: re-publish one (`replay`), repair a truncated one (`recover`), the force study
over many (`analyze`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from teleserver.commands.args import add_transport_args


def _cmd_analyze(args: argparse.Namespace) -> int:
    from teleserver.analysis.study import AnalysisConfig, StudyError, analyze_main

    try:
        cfg = AnalysisConfig(contact_threshold_n=args.contact_threshold, min_duration_s=args.min_contact,
                             labels=None if args.all_labels else tuple(args.labels), per=args.per)
        argv = ["teleserver", "analyze", *map(str, args.recordings), "-o", str(args.output),
                "--contact-threshold", f"{args.contact_threshold:g}", "--min-contact", f"{args.min_contact:g}",
                *(["--all-labels"] if args.all_labels else ["--labels", *args.labels]), "--per", args.per]
        return analyze_main(args.recordings, args.output, cfg, argv)
    except (StudyError, ValueError, OSError) as e:
        print(f"teleserver analyze: {e}", file=sys.stderr)
        return 2


def _cmd_recover(args: argparse.Namespace) -> int:
    from teleserver.recording.reader import recover

    report = recover(args.file, args.output)
    state = "was complete" if report.was_complete else f"was truncated ({report.truncated_error})"
    print(f"recover: {report.source} {state}; wrote {report.messages} messages to {report.output}")
    for topic, n in sorted(report.topics.items()):
        print(f"  {topic}: {n}")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    if args.viewer:  # the file in the browser viewer (play / pause / seek), nothing published on Zenoh
        from teleserver.viewer.main import replay_viewer_main

        return replay_viewer_main(args)
    import signal

    from teleserver.stop_signals import stop_on
    import threading

    from teleproto.keys import Keys
    from teleserver.recording.replay import ReplayConfig, replay
    from teleproto.session import open_session, transport_from_args

    config = ReplayConfig(speed=args.speed, loop=args.loop, start_s=args.start, end_s=args.end,
                          cameras=not args.no_cameras)
    stop = threading.Event()
    stop_on(stop, signal.SIGINT)
    print(f"replay: {args.file} on tele/{args.robot}/ at {args.speed}x{' (loop)' if args.loop else ''}; Ctrl-C stops",
          flush=True)
    with open_session(transport_from_args(args, "server")) as session:
        stats = replay(session, Keys(args.robot), args.file, config, stop)
    print(f"replay: published {stats.published} messages ({stats.rejected} rejected, {stats.loops} loops)")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's sub-commands to the `teleserver` parser."""
    from teleserver.viewer.main import add_viewer_args  # argparse only, no viser import

    an = sub.add_parser("analyze", help="fingertip force in the grasp phase by haptic condition and operator "
                                        "group: statistics, t-tests, plots, a Markdown + JSON report")
    an.add_argument("recordings", type=Path, nargs="+", help=".mcap episodes or folders of them")
    an.add_argument("-o", "--output", type=Path, required=True, help="the report folder to write")
    an.add_argument("--contact-threshold", type=float, default=0.05,
                    help="total fingertip force [N] above which the hand is in contact (default 0.05)")
    an.add_argument("--min-contact", type=float, default=0.2,
                    help="the grasp starts at the first contact lasting this long [s] (default 0.2)")
    an.add_argument("--labels", nargs="+", default=["success", "failure", "unknown"],
                    help="episode labels to include (default: all)")
    an.add_argument("--all-labels", action="store_true", help="include every episode whatever its label")
    an.add_argument("--per", choices=("episode", "sample"), default="episode",
                    help="unit of the tests: per-episode means (default, independent) or every sample")
    an.set_defaults(func=_cmd_analyze)

    recover = sub.add_parser("recover", help="rewrite a truncated recording (e.g. after a crash) into a valid file")
    recover.add_argument("file", type=Path)
    recover.add_argument("-o", "--output", type=Path, default=None, help="default: FILE.recovered.mcap")
    recover.set_defaults(func=_cmd_recover)

    rp = sub.add_parser("replay", help="re-publish a recording on Zenoh at its original timing")
    rp.add_argument("file", type=Path)
    rp.add_argument("--robot", default="replay",
                    help="key prefix tele/<robot>/ to publish under (default 'replay', apart from a live server)")
    rp.add_argument("--speed", type=float, default=1.0)
    rp.add_argument("--loop", action="store_true")
    rp.add_argument("--start", type=float, default=0.0, help="seconds from the start of the recording")
    rp.add_argument("--end", type=float, default=None)
    rp.add_argument("--no-cameras", action="store_true")
    add_viewer_args(rp, "replay")
    add_transport_args(rp)
    rp.set_defaults(func=_cmd_replay)
