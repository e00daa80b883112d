"""Requests to a running server: switch its source (`control`), record episodes (`record`), reset or
score the simulated scene (`scene`)."""

from __future__ import annotations

import argparse
import sys

from teleproto.messages import TASK_VARIANTS
from teleserver.commands.args import add_transport_args
from teleserver.settings.types import nonneg_int


def _cmd_record(args: argparse.Namespace) -> int:
    from teleproto.keys import Keys
    from teleserver.recording.client import request_record
    from teleproto.session import open_session, transport_from_args

    from teleserver.security.zconfig import check_client_id, own_client_id

    client_id = args.client_id or own_client_id(args.zenoh_config, "recorder-cli")
    check_client_id(args.zenoh_config, client_id)  # ValueError (one line from main): the router would refuse it
    with open_session(transport_from_args(args, "client")) as session:
        reply = request_record(session, Keys(args.robot), client_id, args.action, label=args.label,
                               operator_id=args.operator_id, notes=args.notes or "", task=args.task,
                               operator_group=args.operator_group, haptics=args.haptics)
    if reply is None:
        print("record: no server answered (is `teleserver serve` running on this port / router?)", file=sys.stderr)
        return 2
    state = f"recording {reply.episode_id}" if reply.recording else "not recording"
    print(f"record {args.action}: {'ok' if reply.ok else 'refused'}: {reply.reason} [{state}] {reply.path}")
    return 0 if reply.ok else 1


def _cmd_control(args: argparse.Namespace) -> int:
    from teleserver.control.client import VERBS, read_status, request_control
    from teleproto.keys import Keys
    from teleproto.session import open_session, transport_from_args

    from teleserver.security.zconfig import check_client_id

    check_client_id(args.zenoh_config, args.client_id)  # ValueError (one line from main): the router would refuse it
    keys = Keys(args.robot)
    with open_session(transport_from_args(args, "client")) as session:
        if args.action == "status":
            st = read_status(session, keys, timeout_s=args.timeout)
            if st is None:
                print("control: no status from a server (is `teleserver serve` running on this port / router?)",
                      file=sys.stderr)
                return 2
            print(f"source {st.source}, holder {st.holder or '-'}: {st.message}")
            return 0
        action, source = VERBS[args.action]
        reply = request_control(session, keys, args.client_id, action, source, operator_id=args.operator_id,
                                timeout_s=args.timeout)
    if reply is None:
        print("control: no server answered (is `teleserver serve` running on this port / router?)", file=sys.stderr)
        return 2
    print(f"control {args.action}: {'ok' if reply.ok else 'refused'}: {reply.reason} "
          f"[source {reply.source}, holder {reply.holder or '-'}]")
    return 0 if reply.ok else 1


def _cmd_scene(args: argparse.Namespace) -> int:
    from teleproto.keys import Keys
    from teleserver.sim.client import describe, request_scene
    from teleproto.session import open_session, transport_from_args

    from teleserver.security.zconfig import check_client_id

    check_client_id(args.zenoh_config, args.client_id)  # ValueError (one line from main): the router would refuse it
    with open_session(transport_from_args(args, "client")) as session:
        reply = request_scene(session, Keys(args.robot), args.client_id, args.action,
                              seed=args.seed if args.action == "reset" else None, timeout_s=args.timeout,
                              task=args.task if args.action == "reset" else None)
    if reply is None:
        print("scene: no server answered (is `teleserver serve` running on this port / router?)", file=sys.stderr)
        return 2
    print(f"scene {args.action}: {'ok' if reply.ok else 'refused'}: "
          + (f"{reply.reason}; " if reply.ok and args.action == "reset" else "") + describe(reply))
    return 0 if reply.ok else 1


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's sub-commands to the `teleserver` parser."""
    record = sub.add_parser("record", help="ask a running server to start / stop / label a recorded episode")
    record.add_argument("action", choices=("start", "stop", "label", "status"))
    record.add_argument("--label", choices=("success", "failure", "unknown"), default=None)
    record.add_argument("--notes", default=None, help="free text stored with the episode")
    record.add_argument("--operator-id", default="", help="who demonstrates (start)")
    record.add_argument("--task", default="pick_place", help="task name (start)")
    record.add_argument("--operator-group", default=None,
                        help="the operator's skill group, e.g. beginner | intermediate | expert (start)")
    record.add_argument("--haptics", choices=("on", "off"), default=None,
                        help="switch the server's glove feedback first (recorded with the episode on start)")
    record.add_argument("--robot", default="xarm7")
    record.add_argument("--client-id", default=None,
                        help="who asks (default recorder-cli; under a deployment identity N: N-recorder-cli)")
    add_transport_args(record)
    record.set_defaults(func=_cmd_record)

    ctl = sub.add_parser("control", help="switch a running server's source: hand control to the policy worker and "
                                         "take it back, hold, release the hold; or show who drives",
                         description="Acts as --client-id (the operator's own id by default, so that a terminal "
                                     "beside the operator's teleclient can hand its control to the policy and take "
                                     "it back). policy: the policy worker drives (needs `policy serve`); operator: "
                                     "the operator drives again (re-anchored); hold / release: stop and resume; "
                                     "disengage: give control up (a policy driving drives on; a running "
                                     "teleclient whose source gives hands asks for control again).")
    ctl.add_argument("action", choices=("policy", "operator", "hold", "release", "disengage", "status"))
    ctl.add_argument("--client-id", default="operator-1", help="whose control to switch (default operator-1, "
                                                               "teleclient's default)")
    ctl.add_argument("--operator-id", default="")
    ctl.add_argument("--robot", default="xarm7")
    ctl.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the server [s]")
    add_transport_args(ctl)
    ctl.set_defaults(func=_cmd_control)

    scn = sub.add_parser("scene", help="simulation: reset the scene to a new episode of the task (robot at HOME, a "
                                       "block drawn from a seed) or score the episode so far",
                         description="reset: holds control, puts the robot at HOME and the block at the pose and size "
                                     "drawn from --seed (default: the next seed), and starts scoring a new episode "
                                     "of the pick-and-place task exactly as `policy eval` does (then `teleserver "
                                     "control policy` or `release`). status: the episode's score so far (success: "
                                     "the block rests in the basket, released, after a lift).")
    scn.add_argument("action", choices=("reset", "status"))
    scn.add_argument("--seed", type=nonneg_int, default=None, help="the episode's seed (reset; default: next)")
    scn.add_argument("--task", choices=TASK_VARIANTS, default=None,
                     help="reset: the task variant (pick_place, fragile: breaks above a drawn force, heavy: slips "
                          "below one; default: the current one)")
    scn.add_argument("--client-id", default="operator-1", help="who asks (recorded with the reset)")
    scn.add_argument("--robot", default="xarm7")
    scn.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the server [s]")
    add_transport_args(scn)
    scn.set_defaults(func=_cmd_scene)
