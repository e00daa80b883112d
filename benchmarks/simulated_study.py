"""The demonstration study's dry run: simulated operators record episodes with and without glove feedback through
the real server (real-time MuJoCo, Zenoh on loopback, MCAP recording), then `teleserver analyze` reads them.

Each episode gets a fresh server (the scene is reset: the block at the pose drawn from the episode's scene seed),
the condition is switched with the recorder request (`haptics on|off`, recorded in the episode's metadata with the
operator and skill group), and the operator grasps by feel with feedback on and by sight with feedback off.

    .venv/bin/python benchmarks/simulated_study.py --episodes 6 -o study_out
    .venv/bin/python benchmarks/simulated_study.py --episodes 2 --skills expert --no-place   # a quick look
    .venv/bin/python benchmarks/simulated_study.py --lockstep --episodes 4 -o study_lockstep   # deterministic
    .venv/bin/python benchmarks/simulated_study.py --task fragile --care 0.5 --episodes 4 -o study_fragile
    .venv/bin/python benchmarks/simulated_study.py --task fragile --grasp servo --care 0.75 -o study_servo
    .venv/bin/python benchmarks/simulated_study.py --task fragile --grasp fingers --grip-fraction 0.6 -o study_fingers

`--task fragile|heavy` runs the force-critical variants (teleserver.sim.task; the threshold drawn from the scene
seed): the block breaks above its force limit, or slips out below its slip force, and the episode's label is the
server's task check (a broken block fails even in the basket).

`--lockstep` runs each episode without the server's threads and Zenoh: its control core, the lockstep simulation
and the operator on simulated time, the messages encoded as on the wire with a fixed delay (run_episode_lockstep).
Its results do not depend on the machine's load; through the real server, a loaded machine delays the glove's
command and the operator's hands, and a grasp by feel closes further before it stops.

Prints the analysis' summary line (means, relative difference, p-values) and where the report is.
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Scene seeds whose block the simulated operators' side pinch reaches (block right of the robot's centreline);
# blocks at y > 0 are often out of the model's reach (a finding of the model, not of the server).
SCENE_SEEDS = (100, 101, 102, 103, 104, 106, 108, 109, 110, 112, 113, 114, 115, 116, 117, 118)


@dataclass(frozen=True)
class EpisodeResult:
    path: str
    skill: str
    feedback: str
    scene_seed: int
    label: str
    reason: str  # the label's why (the task check's reason, or the lift-and-hold check's)
    wall_s: float
    stopped_closure: float | None
    max_duty: float


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _operator(task, skill: str, feedback: str, scene_seed: int, operator_seed: int, place: bool, care: float,
              feel: str, grip_fraction: float | None):
    """The episode's simulated operator (clients.sources.operators.OperatorSource) on TaskConfig `task`: by `feel`
    with feedback on, by sight with it off; `grip_fraction` x the drawn threshold as its grip (feedback on)."""
    from clients.sources.operators import OperatorConfig, OperatorSource

    grip_n = None
    if grip_fraction is not None and feedback == "on":
        drawn = task.episode(scene_seed)
        threshold = drawn.break_force_n if drawn.break_force_n is not None else drawn.slip_force_n
        if threshold is None:
            raise ValueError(f"grip_fraction needs a force-critical task (fragile, heavy), not {task.variant}")
        grip_n = grip_fraction * threshold
    # the fingers grasp pinches nearer the fingertips; by sight the same operator pinches there too, so that the
    # conditions differ in the feedback only
    return OperatorSource(OperatorConfig(skill=skill, grasp=feel if feedback == "on" else "sight", seed=operator_seed,
                                         place=place, care=care, grip_n=grip_n,
                                         pinch="precision" if feel == "fingers" else None))


def run_episode(out_dir: Path, skill: str, feedback: str, scene_seed: int, operator_seed: int,
                place: bool = True, timeout_s: float = 40.0, operator_id: str | None = None,
                task: str = "pick_place", care: float = 1.0, feel: str = "feel",
                grip_fraction: float | None = None, cameras: tuple[str, ...] = (),
                camera_size: tuple[int, int] = (240, 320)) -> EpisodeResult:
    """One recorded episode: a fresh server on its own loopback port, one simulated operator, on task variant
    `task`; with feedback on it grasps by `feel` (feel: stop at a duty; servo: regulate on it; fingers: regulate
    each finger on its own). `grip_fraction` (fragile / heavy, feedback on): the operator means to press this
    multiple of the drawn threshold (break / slip force) in all, as it judges it from the block's colour
    (OperatorConfig.grip_n). `cameras` (e.g. ("front",)) are rendered at `camera_size` (HxW) and recorded, so that
    the episodes train a policy (`policy train` on the recordings folder; the scripted demonstrations render
    240x320 too)."""
    from clients.client import ClientConfig, TeleClient
    from teleserver.control.arbitration import ArbiterConfig
    from teleserver.drivers.sim import SimDriver, SimDriverConfig
    from teleserver.recording.client import request_record
    from teleserver.recording.recorder import RecorderConfig
    from teleserver.server.app import TeleServer
    from teleserver.server.config import ServerConfig
    from teleserver.server.runner import ServerThread
    from teleserver.sim.scene import SceneConfig
    from teleserver.sim.task import TaskConfig, check_variant
    from teleproto.session import client_default, open_session, server_default

    t0 = time.monotonic()
    port = _free_port()
    # A 1 s silence timeout: this shared VM stalls processes for ~300 ms at times (not a study condition).
    cfg = ServerConfig(transport=server_default(port), publish_cameras=bool(cameras),
                       arbiter=ArbiterConfig(silence_timeout_s=1.0),
                       sim=SimDriverConfig(mode="realtime", seed=scene_seed, cameras=tuple(cameras),
                                           scene=SceneConfig(camera_height=camera_size[0],
                                                             camera_width=camera_size[1]) if cameras else SceneConfig(),
                                           task=TaskConfig(variant=check_variant(task))),
                       recorder=RecorderConfig(directory=out_dir))
    server = TeleServer(cfg, SimDriver(cfg.sim))
    source = _operator(cfg.sim.task, skill, feedback, scene_seed, operator_seed, place, care, feel, grip_fraction)
    grasp = source.config.grasp
    who = operator_id or f"sim-{skill}"
    with ServerThread(server):
        session = open_session(client_default(port))
        try:
            r = request_record(session, server.keys, "study", "start", operator_id=who, operator_group=skill, task=task,
                               haptics=feedback, notes=f"simulated {skill}, grasp by {grasp}, scene {scene_seed}")
            if r is None or not r.ok:
                raise RuntimeError(f"record start refused: {r.reason if r else 'no answer'}")
            client = TeleClient(ClientConfig(client_id="operator-1", operator_id=who, print_hz=0,
                                             transport=client_default(port)), source)
            stop = threading.Event()
            th = threading.Thread(target=client.run, args=(stop,), daemon=True)
            th.start()
            end = time.monotonic() + timeout_s
            while not source.done and time.monotonic() < end and th.is_alive():
                time.sleep(0.05)
            label, reason = _label(source, place, server.driver.scene().scene_status().result)
            done = request_record(session, server.keys, "study", "stop", label=label, notes=reason)
            stop.set()
            th.join(5)
        finally:
            session.close()
    if done is None or not done.ok:
        raise RuntimeError(f"record stop failed: {done.reason if done else 'no answer'}")
    return EpisodeResult(done.path, skill, feedback, scene_seed, label, reason, time.monotonic() - t0,
                         source.log.stopped_closure, source.log.max_duty)


def run_episode_lockstep(out_dir: Path, skill: str, feedback: str, scene_seed: int, operator_seed: int,
                         place: bool = True, timeout_s: float = 40.0, operator_id: str | None = None,
                         task: str = "pick_place", care: float = 1.0, feel: str = "feel",
                         grip_fraction: float | None = None, link_delay_s: float = 0.005) -> EpisodeResult:
    """run_episode's episode with no thread, no Zenoh and no wall clock: deterministic, on any machine load.

    The server's parts as the server wires them, driven in one loop on simulated time: its control core
    (teleserver.control.core: arbiter, clutch, twin IK, safety filter) at its tick rate, the simulation stepped to
    each tick (lockstep), the robot state and the glove's command at the state rate (the server's own
    `state_messages`: zeros on the glove key with feedback off), the server's recorder and its file metadata. The
    operator and its client: the hands at the client's rate, heartbeats, the liveliness token, the engage request
    after the first hand (retried). Hands, heartbeats, the engage request, set-points, states and glove commands go
    encoded and decoded as on the wire and arrive `link_delay_s` [s] after they were sent; the engage reply is
    taken at once. The operator's perception is served before each of its samples. The recording has the realtime
    episode's topics (not the 1 Hz /server/status), metadata and label, every record stamped in simulated time from
    the wall clock at its start (which names the file). Simplified: the client never loses control here (no other
    operator, no status). What it leaves out: the scheduling of a real machine, which is what makes run_episode's
    forces vary from run to run under load. The recorder writes on its own thread, as in the server; nothing
    else runs beside the loop."""
    import dataclasses

    from clients.client import ClientConfig, hand_message
    from teleproto.keys import Keys
    from teleproto.messages import ControlRequest, HapticCommand, Heartbeat, RobotStateMsg, Sequencer, TwinSetpoint
    from teleserver.control.arbitration import ArbiterConfig
    from teleserver.control.core import ControlCore
    from teleserver.drivers.sim import SimDriver, SimDriverConfig
    from teleserver.recording import topics
    from teleserver.recording.recorder import Recorder, RecorderConfig
    from teleserver.robot.robot import HOME, ROBOT
    from teleserver.robot.urdf import to_urdf
    from teleserver.server.app import core_config, state_messages, static_metadata
    from teleserver.server.config import ServerConfig
    from teleserver.sim.task import TaskConfig, check_variant

    if link_delay_s < 0:
        raise ValueError(f"link_delay_s must be >= 0, got {link_delay_s}")
    t_wall = time.monotonic()
    # a large recorder queue: the loop produces faster than real time, and nothing may be dropped
    scfg = ServerConfig(arbiter=ArbiterConfig(silence_timeout_s=1.0),
                        sim=SimDriverConfig(mode="lockstep", seed=scene_seed,
                                            task=TaskConfig(variant=check_variant(task))),
                        recorder=RecorderConfig(directory=out_dir, queue_size=65536))
    ccfg = ClientConfig(client_id="operator-1", operator_id=operator_id or f"sim-{skill}", print_hz=0)
    keys, cid = Keys(scfg.robot), ccfg.client_id
    source = _operator(scfg.sim.task, skill, feedback, scene_seed, operator_seed, place, care, feel, grip_fraction)
    grasp = source.config.grasp
    core = ControlCore(core_config(scfg), HOME)
    tick_ns, hand_ns = 1e9 / scfg.rate_hz, 1e9 / ccfg.rate_hz
    every_state = max(1, round(scfg.rate_hz / scfg.state_rate_hz))  # ticks per robot state
    delay_ns = round(link_delay_s * 1e9)
    base_ns = time.time_ns()
    to_core: list[tuple[int, str, bytes]] = []  # (arrival [ns from base], stream, payload), in sending order
    to_operator: list[tuple[int, object]] = []  # (arrival, message decoded from its bytes)
    seq = {k: Sequencer() for k in ("state", "haptics", "hand", "heartbeat")}
    with SimDriver(scfg.sim) as drv, contextlib.ExitStack() as cleanup:
        recorder = Recorder(scfg.recorder, lambda: static_metadata(scfg, drv), to_urdf(ROBOT))
        cleanup.callback(recorder.close)
        sim_steps_done = 0
        core.reset(drv.read_state().q, base_ns)  # the set-point starts where the robot is (the server's run())
        core.liveliness(keys.liveliness("operator", cid), True, base_ns)
        notes = f"simulated {skill}, grasp by {grasp}, scene {scene_seed} (lockstep)"
        r = recorder.start(task, ccfg.operator_id, notes, skill, {"haptic_feedback": feedback}, t_ns=base_ns)
        if not r.ok:
            raise RuntimeError(f"record start refused: {r.reason}")
        engaged, next_engage_ns, next_hand, next_hb, tick = False, 0, 0, 0, 0
        while not source.done and tick * tick_ns < timeout_s * 1e9:
            now = round(tick * tick_ns)
            for arrival, stream, payload in [m for m in to_core if m[0] <= now]:  # arrived since the last tick
                if stream == "control":  # a query: answered at once (its reply is not delayed here)
                    engaged = core.control_request(keys.control(cid), payload, base_ns + arrival).ok
                else:
                    core.receive(stream, keys.operator_hand(cid) if stream == "operator_hand" else keys.heartbeat(cid),
                                 payload, base_ns + arrival)
            to_core = [m for m in to_core if m[0] > now]
            out = core.step(base_ns + now)
            drv.send_target(out.q)
            for rec in core.drain():  # every record on the simulated clock (None would be the wall clock)
                recorder.record(rec.topic, rec.item, base_ns + now if rec.log_time_ns is None else rec.log_time_ns)
            recorder.record(topics.SETPOINT, out.setpoint, base_ns + now)
            to_operator.append((now + delay_ns, TwinSetpoint.decode(out.setpoint.encode())))
            if tick % every_state == 0:  # the server's state thread (its messages, stamped with this tick)
                st = dataclasses.replace(drv.read_state(), timestamp_ns=base_ns + now)
                msg, hap = state_messages(st, feedback == "on", seq["state"].next(), seq["haptics"].next(),
                                          t_ns=base_ns + now)
                recorder.record(topics.ROBOT_STATE, msg, base_ns + now)
                recorder.record(topics.HAPTICS, hap, base_ns + now)
                to_operator += [(now + delay_ns, RobotStateMsg.decode(msg.encode())),
                                (now + delay_ns, HapticCommand.decode(hap.encode()))]
            # The client's samples before the next tick, each after what reached the operator by then.
            end = (tick + 1) * tick_ns
            while next_hand * hand_ns < end:
                t = round(next_hand * hand_ns)
                for arrival, m in [m for m in to_operator if m[0] <= t]:
                    {TwinSetpoint: source.on_setpoint, RobotStateMsg: source.on_robot_state,
                     HapticCommand: source.on_haptics}[type(m)](m)
                to_operator = [m for m in to_operator if m[0] > t]
                sample = source.sample(t / 1e9)
                if sample is not None:
                    hand = hand_message(dataclasses.replace(sample, t_ns=base_ns + t), cid, ccfg.operator_id,
                                        seq["hand"].next())
                    to_core.append((t + delay_ns, "operator_hand", hand.encode()))
                    if not engaged and t >= next_engage_ns:  # the client asks once it has a hand, then retries
                        to_core.append((t + delay_ns, "control", ControlRequest(
                            client_id=cid, operator_id=ccfg.operator_id, action="engage", t_ns=base_ns + t).encode()))
                        next_engage_ns = t + round(ccfg.retry_s * 1e9)
                if t >= next_hb * 1e9 / ccfg.heartbeat_hz:
                    to_core.append((t + delay_ns, "heartbeat", Heartbeat(client_id=cid, role="operator",
                                                                          seq=seq["heartbeat"].next(),
                                                                          t_ns=base_ns + t).encode()))
                    next_hb += 1
                next_hand += 1
            # the physics to the next tick, in whole steps (a tick is 4.17 steps of 2 ms: 4 or 5 of them)
            n = int(end * 1e-9 / drv.sim.timestep + 1e-9) - sim_steps_done
            drv.step(steps=n)
            sim_steps_done += n
            tick += 1
        label, reason = _label(source, place, drv.scene_status().result)
        done = recorder.stop(label, reason, t_ns=base_ns + round(tick * tick_ns))
    if not done.ok:
        raise RuntimeError(f"record stop failed: {done.reason}")
    if done.counters.get("dropped", 0):
        raise RuntimeError(f"the recording dropped {done.counters['dropped']} messages")
    return EpisodeResult(done.path, skill, feedback, scene_seed, label, reason, time.monotonic() - t_wall,
                         source.log.stopped_closure, source.log.max_duty)


def _label(source, place: bool, result) -> tuple[str, str]:
    """(label, why). place: the server's task check (teleserver.sim.task: in the basket, released, at rest, and
    on fragile not broken). Lift and hold (no place): the block held up and, on fragile, not broken."""
    if not source.done:
        return "failure", "the operator did not finish in time"
    if place:
        return ("success" if result.success else "failure"), result.reason
    if result.events.broke is not None:
        return "failure", "the block broke"
    blk = source._block  # the newest block pose the operator saw
    held = blk is not None and blk[2] > 0.05
    return ("success", "held up") if held else ("failure", "not held up")


def run_study(out_dir: Path, skills: tuple[str, ...] = ("expert", "beginner"), episodes: int = 3,
              place: bool = True, seed: int = 0, log=print, task: str = "pick_place", care: float = 1.0,
              feel: str = "feel", grip_fraction: float | None = None, cameras: tuple[str, ...] = (),
              lockstep: bool = False) -> list[EpisodeResult]:
    """`episodes` per skill and condition, conditions alternated (off, on, off, ...) like a counterbalanced study.
    lockstep: each episode by run_episode_lockstep (deterministic; no cameras), else through the real server."""
    if lockstep and cameras:
        raise ValueError("lockstep episodes render no cameras (run them through the server: lockstep=False)")
    out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for skill in skills:
        for k in range(episodes):
            for feedback in (("off", "on") if k % 2 == 0 else ("on", "off")):
                scene = SCENE_SEEDS[k % len(SCENE_SEEDS)]
                kw = dict(operator_seed=seed * 1000 + k, place=place, task=task, care=care, feel=feel,
                          grip_fraction=grip_fraction)
                r = (run_episode_lockstep(out_dir, skill, feedback, scene, **kw) if lockstep else
                     run_episode(out_dir, skill, feedback, scene, cameras=cameras, **kw))
                log(f"study: {skill:12s} feedback {feedback:3s} scene {scene}: {r.label:7s} ({r.reason}) "
                    f"closure {r.stopped_closure or 0:.2f} max duty {r.max_duty:.2f} ({r.wall_s:.1f} s) {r.path}")
                results.append(r)
    return results


def main(argv: list[str] | None = None) -> int:
    from clients.sources.operators import GRASPS

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("-o", "--output", type=Path, default=Path("study_out"))
    p.add_argument("--episodes", type=int, default=4, help="per skill and condition")
    p.add_argument("--skills", nargs="+", default=["expert", "beginner"])
    p.add_argument("--no-place", action="store_true", help="lift and hold instead of the full pick-and-place")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--task", default="pick_place", choices=("pick_place", "fragile", "heavy"),
                   help="task variant (the force-critical ones: fragile, heavy)")
    p.add_argument("--care", type=float, default=1.0,
                   help="the operators' duty threshold x this when grasping by feel (< 1: gentler; 1: as always)")
    p.add_argument("--grasp", default="feel", choices=[g for g in GRASPS if g != "sight"],
                   help="how the operators grasp with feedback on: feel (stop at a duty), servo (regulate the "
                        "closure on the felt duty) or fingers (each finger regulated on its own felt duty; "
                        "clients/sources/operators.py); by sight with it off")
    p.add_argument("--grip-fraction", type=float, default=None, metavar="F",
                   help="fragile / heavy, feedback on: the operators mean to press F x the drawn threshold (break / "
                        "slip force) in all, judged from the block's colour (with --grasp fingers; default: their "
                        "duty threshold x --care)")
    p.add_argument("--cameras", type=lambda s: tuple(c for c in s.split(",") if c), default=(),
                   help="cameras to render (240x320) and record, e.g. front: episodes a policy can train on")
    p.add_argument("--lockstep", action="store_true",
                   help="each episode in lockstep on simulated time (the server's control core, no thread, no Zenoh): "
                        "deterministic on any machine load, ~3x faster than real time; no cameras")
    args = p.parse_args(argv)
    import teleserver  # noqa: F401  (MUJOCO_GL before mujoco)
    from teleserver.analysis.study import AnalysisConfig, analyze_main

    t0 = time.monotonic()
    rec_dir = args.output / "recordings"
    results = run_study(rec_dir, tuple(args.skills), args.episodes, not args.no_place, args.seed, task=args.task,
                        care=args.care, feel=args.grasp, grip_fraction=args.grip_fraction, cameras=args.cameras,
                        lockstep=args.lockstep)
    walls = [r.wall_s for r in results]
    print(f"study: {len(results)} episodes of {args.task} in {time.monotonic() - t0:.0f} s (median "
          f"{np.median(walls):.1f} s each), {sum(r.label == 'success' for r in results)} successes")
    for skill in args.skills:
        for fb in ("off", "on"):
            rs = [r for r in results if r.skill == skill and r.feedback == fb]
            print(f"  {skill} feedback {fb}: {sum(r.label == 'success' for r in rs)}/{len(rs)} successes; failures: "
                  + (", ".join(sorted({r.reason for r in rs if r.label != 'success'})) or "none"))
    return analyze_main([rec_dir], args.output / "report", AnalysisConfig(),
                        ["teleserver", "analyze", str(rec_dir), "-o", str(args.output / "report")])


if __name__ == "__main__":
    raise SystemExit(main())
