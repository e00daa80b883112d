"""Evaluate a policy worker through the live server: the deployed path, not the lockstep rollouts of `policy eval`.

Per episode (seed s): `scene reset` (control held, robot at HOME, the block drawn from s), hand control to the
policy worker (`set_source policy`, acting as `client_id`: the operator's id, or nobody's while nobody holds
control), let it drive for the task's duration (8 s of wall time = simulated time in the realtime simulation),
score the episode with the server's task monitor (the same check as `policy eval`), and hold. What differs from
`policy eval` is everything a deployment adds: Zenoh, JPEG camera frames at 30 Hz, the policy's inference latency
against a clock that does not wait, chunk interpolation at 120 Hz, the handover blend and the safety filter.

Needs a running `teleserver serve` on the simulated robot and a `policy serve` (or any policy worker) beside it.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import zenoh

from teleserver.control.client import request_control
from teleserver.protocol.keys import Keys
from teleserver.protocol.messages import SceneReply
from teleserver.sim.client import describe, request_scene
from teleserver.sim.task import TaskConfig


class LiveEvalError(RuntimeError):
    """The server did not answer, or refused a reset or the handover (the message says which and why)."""


@dataclass(frozen=True)
class LiveEvalConfig:
    seeds: tuple[int, ...] = tuple(range(1000, 1010))
    duration_s: float = TaskConfig().duration_s  # how long the policy drives each episode [s]
    client_id: str = "operator-1"  # acts as this client (the holder, if an operator holds control)
    robot: str = "xarm7"
    settle_s: float = 0.5  # after the reset, before handing over: the cameras' first frames of the new scene
    timeout_s: float = 10.0  # per request

    def __post_init__(self) -> None:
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
        return {"config": asdict(self.config), "successes": self.successes, "episodes": len(self.episodes),
                "results": [asdict(e) for e in self.episodes]}


def _scene(session: zenoh.Session, cfg: LiveEvalConfig, action: str, seed: int | None = None) -> SceneReply:
    reply = request_scene(session, Keys(cfg.robot), cfg.client_id, action, seed, cfg.timeout_s)
    if reply is None:
        raise LiveEvalError("no server answered the scene request (is `teleserver serve` running, on the "
                            "simulated robot, on this port / router?)")
    if not reply.ok:
        raise LiveEvalError(f"scene {action} refused: {reply.reason}")
    return reply


def live_evaluate(session: zenoh.Session, cfg: LiveEvalConfig, log: Callable[[str], None] = print,
                  on_reset: Callable[[SceneReply], None] | None = None) -> LiveEvalResult:
    """Run every seed's episode; `on_reset` is called with each reset's reply (for a worker that needs the
    episode's start, such as the tests' scripted demonstrator). Holds control at the end, whatever happens."""
    keys = Keys(cfg.robot)
    out = LiveEvalResult(cfg)
    try:
        for seed in cfg.seeds:
            reset = _scene(session, cfg, "reset", seed)
            if on_reset is not None:
                on_reset(reset)
            time.sleep(cfg.settle_s)
            ctl = request_control(session, keys, cfg.client_id, "set_source", "policy", timeout_s=cfg.timeout_s)
            if ctl is None or not ctl.ok:
                raise LiveEvalError("the server did not hand control to the policy: "
                                    + (ctl.reason if ctl is not None else "no answer")
                                    + " (is `policy serve` running? does --client-id hold control?)")
            time.sleep(cfg.duration_s)
            score = _scene(session, cfg, "status")
            request_control(session, keys, cfg.client_id, "hold", timeout_s=cfg.timeout_s)
            ep = LiveEpisode(seed, score.success, score.result, dict(score.events), [float(v) for v in score.block],
                             score.elapsed_s, ctl.reason)
            out.episodes.append(ep)
            log(f"episode seed {seed}: {describe(score)}")
    finally:
        request_control(session, keys, cfg.client_id, "hold", timeout_s=cfg.timeout_s)
    return out


def write_report(result: LiveEvalResult, out_dir: Path, command: list[str]) -> Path:
    """results.json and report.md in `out_dir`; returns the Markdown path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    data = result.to_dict() | {"command": " ".join(command)}
    (out_dir / "results.json").write_text(json.dumps(data, indent=2) + "\n")
    lines = ["# Live evaluation through the teleoperation server", "", f"Command: `{' '.join(command)}`", "",
             f"**{result.summary()}**, {result.config.duration_s:g} s each.", "",
             "| seed | success | result | grasp | lift | release | drop |", "|---|---|---|---|---|---|---|"]
    for e in result.episodes:
        ev = [str(e.events.get(k, "-")) for k in ("grasp", "lift", "release", "drop")]
        lines.append(f"| {e.seed} | {'yes' if e.success else 'no'} | {e.result} | " + " | ".join(ev) + " |")
    lines += ["", "Events: the 50 Hz control step (since the reset) at which each first happened."]
    md = out_dir / "report.md"
    md.write_text("\n".join(lines) + "\n")
    return md


__all__ = ["LiveEpisode", "LiveEvalConfig", "LiveEvalError", "LiveEvalResult", "live_evaluate", "write_report"]
