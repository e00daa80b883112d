"""Evaluate a policy worker through the live server: the deployed path, not the lockstep rollouts of `policy eval`.

Per episode (seed s): `scene reset` (control held, robot at HOME, the block drawn from s), hand control to the
policy worker (`set_source policy`, acting as `client_id`: the operator's id, or nobody's while nobody holds
control), let it drive for the task's duration (8 s of wall time = simulated time in the realtime simulation),
score the episode with the server's task monitor (the same check as `policy eval`), and hold. The fingertip forces
of the robot states published meanwhile (30 Hz) are kept per episode, resampled to the task's 50 Hz, so that
`policy eval --live results.json ...` compares live runs with each other and with lockstep rollouts (the same
grasp-phase statistics, t-tests and plots). What differs from
`policy eval` is everything a deployment adds: Zenoh, JPEG camera frames at 30 Hz, the policy's inference latency
against a clock that does not wait, chunk interpolation at 120 Hz, the handover blend and the safety filter.

Needs a running `teleserver serve` on the simulated robot and a `policy serve` (or any policy worker) beside it.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from teleserver.control.client import request_control
from teleproto.keys import Keys
from teleproto.messages import ProtocolError, RobotStateMsg, SceneReply
from teleserver.sim.client import describe, request_scene
from teleserver.sim.task import TaskConfig, check_variant


class LiveEvalError(RuntimeError):
    """The server did not answer, or refused a reset or the handover (the message says which and why)."""


@dataclass(frozen=True)
class LiveEvalConfig:
    name: str = "live"  # the group's name in reports (e.g. the checkpoint the worker serves)
    seeds: tuple[int, ...] = tuple(range(1000, 1010))
    duration_s: float = TaskConfig().duration_s  # how long the policy drives each episode [s]
    client_id: str = "operator-1"  # acts as this client (the holder, if an operator holds control)
    robot: str = "xarm7"
    settle_s: float = 0.5  # after the reset, before handing over: the cameras' first frames of the new scene
    timeout_s: float = 10.0  # per request
    task: str = "pick_place"  # the task variant every reset asks for (teleserver.sim.task)
    # Record every episode with the server's recorder (rollouts as data): started after the reset, stopped after
    # the score and labelled with it (success / failure), the task variant as its task, the policy's name as its
    # operator; a source switch during the episode (an operator taking over) is in the file as an intervention.
    record: bool = False

    def __post_init__(self) -> None:
        check_variant(self.task)
        if not self.seeds or any(s < 0 for s in self.seeds):
            raise ValueError(f"seeds must be a non-empty list of integers >= 0, got {self.seeds}")
        if not 0.5 <= self.duration_s <= 600:
            raise ValueError(f"duration_s must be in [0.5, 600], got {self.duration_s}")
        if not 0 <= self.settle_s <= 30:
            raise ValueError(f"settle_s must be in [0, 30], got {self.settle_s}")


@dataclass
class LiveEpisode:
    seed: int
    success: bool
    result: str  # why not, or "block in the basket, released, at rest"
    events: dict[str, int]  # task event -> 50 Hz step since the reset
    block: list[float]  # x, y [m], yaw [rad], half edge [m]
    elapsed_s: float  # simulated time from the reset to the score
    control: str  # what the server said when control was handed to the policy
    task: str = "pick_place"
    task_forces_n: dict[str, float] = field(default_factory=dict)  # the drawn threshold, the peak force [N]
    forces_n: list[list[float]] = field(default_factory=list)  # (T, 5) fingertip forces at 50 Hz from the reset
    recording: str = ""  # the episode's file on the server's machine (record=True), else ""


@dataclass
class LiveEvalResult:
    config: LiveEvalConfig
    episodes: list[LiveEpisode] = field(default_factory=list)

    @property
    def successes(self) -> int:
        return sum(e.success for e in self.episodes)

    def summary(self) -> str:
        n = len(self.episodes)
        return f"{self.successes}/{n} episodes succeeded ({100.0 * self.successes / max(n, 1):.0f} %)"

    def to_dict(self) -> dict:
        return {"name": self.config.name, "config": asdict(self.config), "successes": self.successes,
                "episodes": len(self.episodes), "force_rate_hz": TaskConfig().fps,
                "results": [asdict(e) for e in self.episodes]}


class _ForceLog:
    """The fingertip forces of the server's robot states, with their timestamps (Zenoh's thread appends)."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self._lock = threading.Lock()
        self._t_ns: list[int] = []
        self._f: list[np.ndarray] = []
        self._sub = session.declare_subscriber(keys.robot_state, self._on_state)

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            st = RobotStateMsg.decode(sample.payload.to_bytes())
        except ProtocolError:
            return
        with self._lock:
            self._t_ns.append(st.state_t_ns)
            self._f.append(st.fingertip_forces)

    def since(self, t0_ns: int, rate_hz: float) -> np.ndarray:
        """(T, 5) forces from t0_ns on, linearly resampled at rate_hz (empty without states); clears the log."""
        with self._lock:
            t, f = np.array(self._t_ns, dtype=np.int64), np.array(self._f).reshape(-1, 5)
            self._t_ns, self._f = [], []
        keep = t >= t0_ns
        t, f = (t[keep] - t0_ns) / 1e9, f[keep]
        if len(t) < 2:
            return np.zeros((0, 5))
        order = np.argsort(t)
        t, f = t[order], f[order]
        grid = np.arange(0.0, t[-1], 1.0 / rate_hz)
        return np.stack([np.interp(grid, t, f[:, i]) for i in range(f.shape[1])], axis=1)

    def close(self) -> None:
        self._sub.undeclare()


def _scene(session: zenoh.Session, cfg: LiveEvalConfig, action: str, seed: int | None = None) -> SceneReply:
    reply = request_scene(session, Keys(cfg.robot), cfg.client_id, action, seed, cfg.timeout_s,
                          task=cfg.task if action == "reset" else None)
    if reply is None:
        raise LiveEvalError("no server answered the scene request (is `teleserver serve` running, on the "
                            "simulated robot, on this port / router?)")
    if not reply.ok:
        raise LiveEvalError(f"scene {action} refused: {reply.reason}")
    return reply


def _record(session: zenoh.Session, cfg: LiveEvalConfig, action: str, **kw):
    from teleserver.recording.client import request_record

    reply = request_record(session, Keys(cfg.robot), cfg.client_id, action, task=cfg.task,
                           operator_id=f"policy:{cfg.name}", timeout_s=cfg.timeout_s, **kw)
    if reply is None or not reply.ok:
        raise LiveEvalError(f"the server did not {action} recording the episode: "
                            + (reply.reason if reply is not None else "no answer"))
    return reply


def live_evaluate(session: zenoh.Session, cfg: LiveEvalConfig, log: Callable[[str], None] = print) -> LiveEvalResult:
    """Run every seed's episode; holds control at the end, whatever happens."""
    keys = Keys(cfg.robot)
    out = LiveEvalResult(cfg)
    forces = _ForceLog(session, keys)
    rate = TaskConfig().fps
    try:
        for seed in cfg.seeds:
            reset = _scene(session, cfg, "reset", seed)
            t_reset_ns = reset.t_ns - int(reset.elapsed_s * 1e9)  # the server's clock, like the states'
            time.sleep(cfg.settle_s)
            if cfg.record:
                _record(session, cfg, "start", notes=f"live-eval {cfg.name} seed {seed}")
            ctl = request_control(session, keys, cfg.client_id, "set_source", "policy", timeout_s=cfg.timeout_s)
            if ctl is None or not ctl.ok:
                raise LiveEvalError("the server did not hand control to the policy: "
                                    + (ctl.reason if ctl is not None else "no answer")
                                    + " (is `policy serve` running? does --client-id hold control?)")
            time.sleep(cfg.duration_s)
            score = _scene(session, cfg, "status")
            request_control(session, keys, cfg.client_id, "hold", timeout_s=cfg.timeout_s)
            path = ""
            if cfg.record:
                path = _record(session, cfg, "stop", label="success" if score.success else "failure",
                               notes=f"live-eval {cfg.name} seed {seed}: {score.result}").path
            f = forces.since(t_reset_ns, rate)
            ep = LiveEpisode(seed, score.success, score.result, dict(score.events), [float(v) for v in score.block],
                             score.elapsed_s, ctl.reason, score.task,
                             {k: round(v, 4) for k, v in score.forces_n.items()}, np.round(f, 4).tolist(), path)
            out.episodes.append(ep)
            log(f"episode seed {seed}: {describe(score)}")
    finally:
        forces.close()
        request_control(session, keys, cfg.client_id, "hold", timeout_s=cfg.timeout_s)
    return out


def write_report(result: LiveEvalResult, out_dir: Path, command: list[str]) -> Path:
    """results.json and report.md in `out_dir`; returns the Markdown path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    from teleserver.analysis.report import rounded_floats
    from teleserver.provenance import describe, provenance

    data = rounded_floats(result.to_dict() | {"command": " ".join(command), "provenance": provenance()})
    (out_dir / "results.json").write_text(json.dumps(data, separators=(",", ":")) + "\n")  # forces: compact
    lines = ["# Live evaluation through the teleoperation server", "", f"Command: `{' '.join(command)}`", "",
             f"Code: {describe(provenance())}.", "",
             f"**{result.summary()}**, {result.config.duration_s:g} s each.", "",
             "| seed | success | result | grasp | lift | release | drop |", "|---|---|---|---|---|---|---|"]
    for e in result.episodes:
        ev = [str(e.events.get(k, "-")) for k in ("grasp", "lift", "release", "drop")]
        lines.append(f"| {e.seed} | {'yes' if e.success else 'no'} | {e.result} | " + " | ".join(ev) + " |")
    lines += ["", "Events: the 50 Hz control step (since the reset) at which each first happened. The fingertip forces "
              "of each episode are in results.json; `policy eval --live results.json ...` gives their grasp-phase "
              "statistics and t-tests against other groups."]
    md = out_dir / "report.md"
    md.write_text("\n".join(lines) + "\n")
    return md


__all__ = ["LiveEpisode", "LiveEvalConfig", "LiveEvalError", "LiveEvalResult", "live_evaluate", "write_report"]
