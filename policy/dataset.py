"""Recorded episodes as time-aligned arrays for training (teleoperated and scripted recordings alike).

Each stream is sampled on a regular grid at `rate_hz` by its source timestamp (zero-order hold: the newest sample
at or before each grid time): robot state by `state_t_ns`, cameras by their capture time, the twin set-point (the
action target) by its creation time. The grid starts once every stream has produced a sample and ends at the last
robot state, so no array entry is extrapolated.

Rollouts as data (DAgger): every step also keeps who held the drive (`sources`: operator, policy, hold) and what
moved the set-point (`drivers`: operator, policy, handover, still; recorded by servers since TwinSetpoint.driver).
With `DatasetConfig.corrections`, a recorded policy rollout in which an operator took over is kept whatever its
label, and only the steps the operator's hand moved are marked expert (`EpisodeData.expert`): training imitates the
corrections, never the policy's own actions, the handover blend or the ticks the operator held still (HG-DAgger,
Kelly et al. 2019). A set-point recorded without a driver (older servers) falls back to its source: there, every
step the operator held the drive is expert.
"""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable

import numpy as np
from PIL import Image

from teleserver.recording import topics as T
from teleserver.recording.reader import RecordedMessage, read_recording


@dataclass(frozen=True)
class DatasetConfig:
    rate_hz: float = 50.0  # the policy's rate (the paper: 50 FPS in simulation, 15 Hz on the real robot)
    cameras: tuple[str, ...] = ("front",)
    image_size: tuple[int, int] | None = None  # (height, width) to resize to; None keeps the recorded size
    labels: tuple[str, ...] | None = ("success",)  # keep episodes with these labels; None keeps all
    tasks: tuple[str, ...] | None = None  # keep these tasks; None keeps all
    # Also keep policy rollouts with an intervention (an operator's steps) whatever their label, and mark only
    # those steps expert; a rollout the operator never corrected is dropped, demonstrations are as without it.
    corrections: bool = False

    def __post_init__(self) -> None:
        if not 0 < self.rate_hz <= 1000:
            raise ValueError(f"rate_hz must be in (0, 1000], got {self.rate_hz}")
        if self.image_size is not None and min(self.image_size) < 8:
            raise ValueError("image_size must be at least 8x8")


@dataclass
class EpisodeData:
    episode_id: str
    path: Path
    label: str
    task: str
    operator_id: str
    t: np.ndarray  # (N,) s since the first grid time
    q: np.ndarray  # (N, 13) rad, measured joint positions
    forces: np.ndarray  # (N, 5) N, fingertip forces (FINGERS order)
    # (N, 13) rad, the twin's set-point: what the robot was told to do; in a noise-injected demonstration what the
    # demonstrator meant (/demo/expert_action), without the noise it was sent with
    actions: np.ndarray
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (N, H, W, 3) uint8
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    sources: np.ndarray | None = None  # (N,) str: who held the drive at each step (operator, policy, hold)
    # (N,) str: what moved the set-point at each step (teleproto.DRIVERS; "" where the set-point has no driver,
    # from an older server); None: no set-point of the episode has one
    drivers: np.ndarray | None = None
    # (N,) bool: the steps whose set-point is an expert's, from which training draws its chunks (the rest of a
    # chunk is masked); None: every step (demonstrations)
    expert: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t)

    @property
    def variant(self) -> str | None:
        """The simulated task variant the episode is of (pick_place, fragile, heavy): the drawn task's record of a
        `policy collect` file, else the episode's task name when it is a variant's (live-eval recordings); None for
        recordings that name no variant (the real robot, free-text tasks)."""
        from teleproto.messages import TASK_VARIANTS

        drawn = self.metadata.get("task", {}).get("variant")
        if drawn:
            return drawn
        return self.task if self.task in TASK_VARIANTS else None


class EpisodeError(ValueError):
    pass


def _stamped(msgs: list[RecordedMessage], stamp) -> tuple[np.ndarray, list[RecordedMessage]]:
    pairs = sorted(((stamp(m), m) for m in msgs), key=lambda p: p[0])
    return np.array([p[0] for p in pairs], dtype=np.int64), [p[1] for p in pairs]


def _hold(times: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Index of the newest sample at or before each grid time (grid starts after the first sample)."""
    return np.searchsorted(times, grid, side="right") - 1


def _decode_image(m: RecordedMessage, size: tuple[int, int] | None) -> np.ndarray:
    img = Image.open(io.BytesIO(base64.b64decode(m.data["data"]))).convert("RGB")
    if size is not None and img.size != (size[1], size[0]):
        img = img.resize((size[1], size[0]), Image.BILINEAR)
    return np.asarray(img)


def episode_label(metadata: dict[str, dict[str, str]], events: list[RecordedMessage]) -> str:
    """The final label: the episode_end metadata, else the last label event (a recovered file has no end)."""
    if "episode_end" in metadata:
        return metadata["episode_end"].get("label", "unknown")
    labels = [e.data.get("label") for e in events if e.data.get("label")]
    return labels[-1] if labels else "unknown"


def load_episode(path: str | Path, config: DatasetConfig = DatasetConfig()) -> EpisodeData:
    path = Path(path)
    wanted = {T.ROBOT_STATE.name, T.SETPOINT.name, T.EXPERT_ACTION.name, T.EPISODE.name,
              *(T.camera_topic(c).name for c in config.cameras)}
    rec = read_recording(path, topics=wanted)
    meta = rec.metadata
    ep = meta.get("episode", {})
    states = rec.topic(T.ROBOT_STATE.name)
    setpoints = rec.topic(T.SETPOINT.name)
    if not states or not setpoints:
        raise EpisodeError(f"{path}: no robot state or set-point messages")
    ts, states = _stamped(states, lambda m: m.data["state_t_ns"])
    ta, setpoints = _stamped(setpoints, lambda m: m.data["t_ns"])
    experts, end = rec.topic(T.EXPERT_ACTION.name), ts[-1]
    if experts:  # a noise-injected demonstration: one per set-point, on its stamp (policy.rollout)
        te, experts = _stamped(experts, lambda m: m.data["t_ns"])
        if not (len(te) <= len(ta) and np.array_equal(te, ta[:len(te)]) and len(ta) - len(te) <= 1):
            raise EpisodeError(f"{path}: the expert actions ({len(te)}) are not stamped as the set-points "
                               f"({len(ta)})")
        # a file cut short (a killed recorder, then `teleserver record recover`) may lack the last one: the
        # episode ends at the last step that has one
        ta, setpoints, end = te, setpoints[:len(te)], min(end, te[-1])
    cams = {}
    for c in config.cameras:
        frames = rec.topic(T.camera_topic(c).name)
        if not frames:
            raise EpisodeError(f"{path}: no frames of camera {c!r}; recorded topics: {rec.topics}")
        cams[c] = _stamped(frames, lambda m: m.publish_time_ns)
    start = max([ts[0], ta[0], *(t[0] for t, _ in cams.values())])
    step = int(round(1e9 / config.rate_hz))
    grid = np.arange(start, end + 1, step, dtype=np.int64)
    if len(grid) == 0:
        raise EpisodeError(f"{path}: streams do not overlap in time")
    si, ai = _hold(ts, grid), _hold(ta, grid)
    q = np.array([states[i].data["q"] for i in si])
    forces = np.array([states[i].data["fingertip_forces"] for i in si])
    # what training learns: a noise-injected demonstrator's intended set-point, else the set-point sent
    actions = np.array([(experts or setpoints)[i].data["q"] for i in ai])
    sources = np.array([setpoints[i].data.get("source", "operator") for i in ai])
    recorded = [setpoints[i].data.get("driver") or "" for i in ai]
    drivers = np.array(recorded) if any(recorded) else None
    images = {}
    for c, (tc, frames) in cams.items():
        idx = _hold(tc, grid)
        cache: dict[int, np.ndarray] = {}
        images[c] = np.stack([cache.setdefault(int(i), _decode_image(frames[i], config.image_size)) for i in idx])
    return EpisodeData(
        episode_id=ep.get("episode_id", path.stem), path=path, label=episode_label(meta, rec.topic(T.EPISODE.name)),
        task=ep.get("task", ""), operator_id=ep.get("operator_id", ""), t=(grid - grid[0]) / 1e9, q=q,
        forces=forces, actions=actions, images=images, metadata=meta, sources=sources,
        drivers=drivers,
    )


def is_rollout(ep: EpisodeData) -> bool:
    """A recorded policy rollout: the policy drove at least one step (a demonstration has none)."""
    return ep.sources is not None and bool((ep.sources == "policy").any())


def corrections_of(ep: EpisodeData) -> EpisodeData | None:
    """A rollout with its operator's steps marked expert (those the operator's hand moved; where a step has no
    recorded driver, those the operator held the drive), or None when there is none."""
    by_source = ep.sources == "operator"
    operator = by_source if ep.drivers is None else np.where(ep.drivers == "", by_source, ep.drivers == "operator")
    return replace(ep, expert=operator) if operator.any() else None


def episode_paths(sources: str | Path | Iterable[str | Path]) -> list[Path]:
    """MCAP files from a folder (sorted, recovered files preferred over their truncated originals), a file, or a
    list of either (demonstrations and recorded rollouts together), in that order."""
    out: list[Path] = []
    for source in [sources] if isinstance(sources, (str, Path)) else sources:
        path = Path(source)
        if path.is_dir():
            files = sorted(path.glob("*.mcap"))
            recovered = {f.name.replace(".recovered.mcap", ".mcap") for f in files
                         if f.name.endswith(".recovered.mcap")}
            out += [f for f in files if f.name not in recovered]
        else:
            out.append(path)
    return out


def load_episodes(sources: str | Path | Iterable[str | Path], config: DatasetConfig = DatasetConfig(),
                  ) -> list[EpisodeData]:
    """Every episode that passes the label and task filters (unreadable files raise EpisodeError); with
    `config.corrections`, the corrected rollouts too (their operator's steps, whatever their label)."""
    out = []
    for p in episode_paths(sources):
        ep = load_episode(p, config)
        if config.tasks is not None and ep.task not in config.tasks:
            continue
        if config.corrections and is_rollout(ep):
            corrected = corrections_of(ep)
            if corrected is not None:
                out.append(corrected)
            continue
        if config.labels is not None and ep.label not in config.labels:
            continue
        out.append(ep)
    return out
