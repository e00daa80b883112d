"""Asking a running server on the simulated robot to reset its scene (a new episode of the task) or to score the
episode so far, over the scene queryable (`teleserver scene`, `policy live-eval`)."""

from __future__ import annotations

import zenoh

from teleproto.keys import Keys
from teleproto.messages import SceneReply, SceneRequest
from teleproto.query import first_reply


def request_scene(session: zenoh.Session, keys: Keys, client_id: str, action: str, seed: int | None = None,
                  timeout_s: float = 10.0, task: str | None = None) -> SceneReply | None:
    """The server's reply, or None when no server answered within `timeout_s` (a reset takes ~0.1-1 s). Resets go
    to the reset key (operators only, in a deployment), status requests to the status key (anyone). `task`: a
    reset's task variant (None: the server's current one)."""
    req = SceneRequest(client_id=client_id, action=action, seed=seed, task=task)
    key = keys.scene_reset(client_id) if action == "reset" else keys.scene_status(client_id)
    return first_reply(session, key, req, SceneReply, timeout_s)


def describe(reply: SceneReply) -> str:
    """One line: the episode's seed, block, time and score."""
    if not reply.ok:
        return reply.reason
    x, y, yaw, half = reply.block
    events = ", ".join(f"{k} at step {v}" for k, v in sorted(reply.events.items(), key=lambda kv: kv[1])) or "none"
    verdict = "SUCCESS" if reply.success else "not done"
    f = reply.forces_n
    task = reply.task + (f" (breaks above {f['break_force_n']:.2f} N)" if "break_force_n" in f else
                         f" (slips under {f['slip_force_n']:.2f} N)" if "slip_force_n" in f else "")
    peak = f" peak force {f['peak_force_n']:.2f} N;" if "peak_force_n" in f else ""
    return (f"task {task}; seed {reply.seed}, block at ({x:.3f}, {y:.3f}) m, yaw {yaw:.2f} rad, half edge {half * 1e3:.0f} mm; "
            f"{reply.elapsed_s:.1f} s since the reset; {verdict}: {reply.result};{peak} events: {events}")
