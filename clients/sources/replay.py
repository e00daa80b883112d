"""A recorded operator as a hand source: the recording's hands at their original timing (`--source replay`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clients.sources import HandSample
from teleproto.messages import OperatorHand
from teleserver.recording.replay import ReplayConfig, schedule
from teleserver.recording import topics as T


class ReplaySource:
    """The operator half: the recorded hand, at its original timing, for `teleclient --source replay`."""

    def __init__(self, path: str | Path, config: ReplayConfig = ReplayConfig()) -> None:
        self.config = config
        plan = schedule(path, {T.OPERATOR_HAND.name}, config)
        if not plan:
            raise ValueError(f"{path} has no {T.OPERATOR_HAND.name} messages to replay")
        self._times = np.array([t for t, _ in plan])
        self._hands = [OperatorHand.from_wire(m.data) for _, m in plan]
        self.duration = float(self._times[-1])

    def sample(self, t: float):
        if self.config.loop and self.duration > 0:
            t = t % self.duration
        elif t > self.duration:
            return None  # done: the client goes silent and the server holds
        h = self._hands[max(0, int(np.searchsorted(self._times, t, side="right")) - 1)]
        return HandSample(h.wrist_position, h.wrist_quaternion, h.flexion, h.thumb_abduction, h.engaged, h.frame)

    def close(self) -> None:
        pass
