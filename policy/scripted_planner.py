"""The scripted demonstrator as a policy worker's planner (`policy serve --scripted`, simulation only).

It checks a deployment end to end without a trained model: the same worker process, chunks, server-side
interpolation, blend and safety filter as a learned policy, driving a demonstrator that succeeds on every seed it
was tried on in lockstep. It is privileged like the demonstrations: it reads the episode (seed, block, time since
the reset) from the server's scene (`scene status`), polled every `poll_s` and at once when the robot's joints jump
(a scene reset teleports them to HOME); a new episode number starts a new plan. Its episode clock is the server's:
t0 = the reply's timestamp minus the episode's elapsed time, both from the server's clock like the states'
`state_t_ns`, so no clock synchronisation is needed.

Per robot state it extends the demonstrator's plan to that state's time plus `lookahead` steps, with the measured
joints and fingertip forces (its grasp closes on force, as in its lockstep rollouts), and answers with the plan's
next `horizon` steps, padded with the last one (a stalled worker then holds the arm where it was going rather than
tripping the server's horizon check at once). Past the end of the task's episode, or without a scene (the real
robot), it answers nothing: the server holds on its first-chunk or horizon check.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import zenoh

from policy.scripted import ScriptedConfig, ScriptedPickPlace
from teleproto.keys import Keys
from teleproto.messages import RobotStateMsg
from teleserver.sim.client import request_scene
from teleserver.sim.scene import BlockSpec
from teleserver.sim.task import TaskConfig

log = logging.getLogger(__name__)

JUMP_RAD = 0.25  # a joint moving this much between two 30 Hz states (7.5 rad/s) was teleported: a scene reset


class ScriptedPlanner:
    cameras: tuple[str, ...] = ()

    def __init__(self, config: ScriptedConfig = ScriptedConfig(), task: TaskConfig = TaskConfig(),
                 lookahead: int = 2, horizon: int = 10, poll_s: float = 1.0, client_id: str = "policy-1") -> None:
        if not 1 <= lookahead <= horizon:
            raise ValueError(f"need 1 <= lookahead <= horizon, got {lookahead}, {horizon}")
        self.config, self.task = config, task
        self.lookahead, self.chunk, self.poll_s, self.client_id = lookahead, horizon, poll_s, client_id
        self.dt_s = task.dt
        self.description = f"the scripted demonstrator (chunk {horizon} at {task.fps:g} Hz, privileged: the scene)"
        self._session: zenoh.Session | None = None
        self._keys = Keys()
        self._ctrl: ScriptedPickPlace | None = None
        self._plan: list[np.ndarray] = []
        self._episode: tuple[int, int] | None = None  # (episode number, t0_ns on the server's clock)
        self._polled = -float("inf")
        self._last_q: np.ndarray | None = None
        self._no_scene_said = False
        self.episodes = 0  # episodes started

    def attach(self, session: zenoh.Session, keys: Keys) -> None:
        self._session, self._keys = session, keys

    def _poll(self) -> None:
        self._polled = time.monotonic()
        assert self._session is not None, "attach() first"
        reply = request_scene(self._session, self._keys, self.client_id, "status", timeout_s=2.0)
        if reply is None or not reply.ok:
            if not self._no_scene_said:
                log.warning("scripted planner: no scene to read (%s); answering nothing",
                            "no answer" if reply is None else reply.reason)
                self._no_scene_said = True
            self._ctrl, self._episode = None, None
            return
        if self._episode is not None and self._episode[0] == reply.episode and self._ctrl is not None:
            return  # the same episode
        ctrl = ScriptedPickPlace(self.config, self.task)
        ctrl.reset(BlockSpec(*(float(v) for v in reply.block)))
        self._ctrl, self._plan = ctrl, []
        self._episode = (reply.episode, reply.t_ns - int(reply.elapsed_s * 1e9))
        self.episodes += 1
        log.info("scripted planner: episode seed %d, %.1f s in", reply.seed, reply.elapsed_s)

    def answer(self, state: RobotStateMsg, images: dict[str, np.ndarray]) -> np.ndarray | None:
        """The chunk (horizon, 13) [rad] answering `state`, or None (no scene, or the episode is over)."""
        jumped = self._last_q is not None and float(np.abs(state.q - self._last_q).max()) > JUMP_RAD
        self._last_q = state.q
        if self._ctrl is None or jumped or time.monotonic() - self._polled >= self.poll_s:
            self._poll()
        if self._ctrl is None or self._episode is None:
            return None
        # plan[j] is the set-point for t0 + (j + 1) dt
        k = max(0, int(round((state.state_t_ns - self._episode[1]) / 1e9 / self.dt_s)) - 1)
        if k >= self.task.steps:
            return None  # the episode is over: reset the scene for another
        while len(self._plan) < min(k + self.lookahead, self.task.steps):
            self._plan.append(self._ctrl.act(len(self._plan), state.q, state.fingertip_forces))
        chunk = self._plan[k:k + self.chunk]
        return np.array(chunk + [chunk[-1]] * (self.chunk - len(chunk)))


__all__ = ["JUMP_RAD", "ScriptedPlanner"]
