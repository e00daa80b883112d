"""Export recorded episodes to the LeRobot dataset format v3.0, so a policy can be trained with LeRobot.

Layout written (paths and `info.json` keys as in LeRobot's `src/lerobot/datasets/utils.py`, v3.0):

    meta/info.json                                    schema, fps, counts, path templates, feature shapes / names
    meta/stats.json                                   per-feature min / max / mean / std / count / q01..q99
    meta/tasks.parquet                                task string (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet          one row per episode: length, tasks, data and video locations,
                                                      per-episode stats (`stats/<feature>/<stat>`)
    data/chunk-000/file-000.parquet                   one row per frame, episodes concatenated (one row group each)
    videos/observation.images.<cam>/chunk-000/file-000.mp4   one video per camera, episodes concatenated

Features: `observation.state` (13 joint positions [rad], `JOINT_NAMES`), `observation.force` (5 fingertip forces [N],
`FINGERS`), `action` (the 13-joint set-point [rad]), `observation.images.<camera>` (video, H x W x 3) and LeRobot's
default `timestamp`, `frame_index`, `episode_index`, `index`, `task_index`.

Videos are encoded with PyAV like LeRobot's `encode_video_frames` (yuv420p, GOP 2, CRF 30), AV1 (libsvtav1) when
the local build has it, else H.264, else MPEG-4 Part 2; the codec used is recorded in each video feature's `info`.
Frame k of a file has pts k / fps, so LeRobot's lookup `from_timestamp + timestamp` lands on a frame exactly.

Nothing here imports LeRobot (nor pandas / torch / datasets): only numpy, pyarrow and PyAV.
"""

from __future__ import annotations

import functools
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import numpy as np

from policy.dataset import DatasetConfig, EpisodeData, episode_paths, load_episode
from teleserver.realtime import keep_thread_scheduling
from teleserver.robot.robot import FINGERS, JOINT_NAMES

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000  # max files per chunk directory
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE_PATTERN + ".parquet"
DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"
SOURCES_PATH = "meta/teleop_sources.json"  # ours, not LeRobot's: which recording each episode_index came from

STATE_KEY = "observation.state"
FORCE_KEY = "observation.force"
ACTION_KEY = "action"
IMAGE_PREFIX = "observation.images."

DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES, keys q01 q10 q50 q90 q99
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)

# Encoder preference for vcodec="auto": LeRobot's default (AV1 via SVT-AV1), then H.264, then MPEG-4 Part 2.
CODEC_PREFERENCE = ("libsvtav1", "libx264", "h264", "mpeg4")
_CODEC_ALIASES = {"av1": "libsvtav1", "h264": "libx264", "hevc": "libx265"}


@dataclass
class ExportReport:
    out_dir: Path
    episodes: int
    frames: int
    fps: int
    tasks: list[str]
    features: list[str]
    video_codec: str | None  # canonical codec name as written in info.json ("av1", "h264", "mpeg4"), None: no video
    encoder: str | None  # the encoder used ("libsvtav1", "libx264", ...)
    data_files: list[Path] = field(default_factory=list)
    video_files: list[Path] = field(default_factory=list)
    sources: list[dict] = field(default_factory=list)  # per episode_index: episode_id, file, label, task, operator

    def summary(self) -> str:
        codec = f", video {self.video_codec} ({self.encoder})" if self.video_codec else ", no video"
        return (f"{self.out_dir}: {self.episodes} episodes, {self.frames} frames at {self.fps} fps, "
                f"{len(self.tasks)} task(s){codec}")


class ExportError(ValueError):
    pass


# ---------------------------------------------------------------------------------------------------------- stats

def _vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Stats over frames, like LeRobot's compute_episode_stats for non-image features: (N, D) -> (D,), (N,) -> (1,)."""
    x = np.asarray(x)
    flat = x.reshape(len(x), -1) if x.ndim > 1 else x.reshape(-1, 1)
    out = {"min": flat.min(axis=0), "max": flat.max(axis=0), "mean": flat.mean(axis=0, dtype=np.float64),
           "std": flat.std(axis=0, dtype=np.float64), "count": np.array([len(x)])}
    qs = np.quantile(flat.astype(np.float64), QUANTILES, axis=0)
    out.update({k: qs[i] for i, k in enumerate(QUANTILE_KEYS)})
    return out


def _sample_indices(n: int) -> np.ndarray:
    """LeRobot's compute_stats.sample_indices: every frame up to 100, then ~n**0.75 evenly spaced (max 10000)."""
    lo = min(100, n)
    k = max(lo, min(int(n ** 0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(int)


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats in [0, 1] shaped (3, 1, 1) over sampled frames, like LeRobot (which also downsamples
    images larger than 300 px by an integer stride before computing them)."""
    s = frames[_sample_indices(len(frames))]
    h, w = s.shape[1:3]
    if max(h, w) >= 300:
        step = int(w / 150) if w > h else int(h / 150)
        s = s[:, ::step, ::step]
    px = s.reshape(-1, 3).astype(np.float64) / 255.0
    out = {"min": px.min(axis=0), "max": px.max(axis=0), "mean": px.mean(axis=0), "std": px.std(axis=0)}
    qs = np.quantile(px, QUANTILES, axis=0)
    out.update({k: qs[i] for i, k in enumerate(QUANTILE_KEYS)})
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([len(s)])
    return out


def _aggregate(stats: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """LeRobot's aggregate_feature_stats: count-weighted mean, parallel-algorithm variance, min of min, max of max,
    count-weighted mean of the quantiles."""
    counts = np.stack([s["count"] for s in stats]).astype(np.float64)
    means = np.stack([s["mean"] for s in stats])
    c = counts.reshape(counts.shape[0], *([1] * (means.ndim - 1)))
    total = counts.sum()
    mean = (means * c).sum(axis=0) / total
    var = ((np.stack([s["std"] for s in stats]) ** 2 + (means - mean) ** 2) * c).sum(axis=0) / total
    out = {"min": np.min(np.stack([s["min"] for s in stats]), axis=0),
           "max": np.max(np.stack([s["max"] for s in stats]), axis=0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(total)])}
    for k in QUANTILE_KEYS:
        out[k] = (np.stack([s[k] for s in stats]) * c).sum(axis=0) / total
    return out


def _jsonable(stats: dict[str, np.ndarray]) -> dict[str, list]:
    return {k: np.asarray(v).tolist() for k, v in stats.items()}


# ---------------------------------------------------------------------------------------------------------- video

def _resolve_encoder(vcodec: str, height: int, width: int, fps: int) -> str:
    """The first encoder that opens at this size: `vcodec` itself, or the preference list for "auto"."""
    import av

    names = CODEC_PREFERENCE if vcodec == "auto" else tuple(dict.fromkeys((_CODEC_ALIASES.get(vcodec, vcodec), vcodec)))
    errors = []
    for name in names:
        try:
            ctx = av.CodecContext.create(name, "w")
            ctx.width, ctx.height, ctx.pix_fmt = width, height, "yuv420p"
            ctx.time_base, ctx.framerate = Fraction(1, fps), Fraction(fps)
            ctx.open()
            return name
        except Exception as e:  # unknown encoder or one that refuses the size: try the next
            errors.append(f"{name}: {e}")
    known = sorted(c for c in av.codecs_available if "av1" in c or "264" in c or c == "mpeg4")
    raise ExportError(f"no usable video encoder for {width}x{height} ({'; '.join(errors)}); "
                      f"PyAV {av.__version__} knows {known}")


def _encoder_options(encoder: str, gop: int, crf: int) -> dict[str, str]:
    if encoder == "mpeg4":  # no CRF: quality through the quantiser range
        return {"g": str(gop), "qmin": "2", "qmax": "6"}
    return {"g": str(gop), "crf": str(crf)}


class _VideoFile:
    """One mp4 being written: frames of consecutive episodes with pts = frame count / fps."""

    def __init__(self, path: Path, encoder: str, fps: int, height: int, width: int, options: dict[str, str]):
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.fps = fps
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(encoder, rate=fps, options=options)
        self.stream.pix_fmt = "yuv420p"
        self.stream.width, self.stream.height = width, height
        self.stream.codec_context.time_base = Fraction(1, fps)
        self.frames = 0
        self.bytes = 0

    def _mux(self, packets) -> None:
        for p in packets:
            self.bytes += p.size
            self.container.mux(p)

    def add(self, images: np.ndarray) -> None:
        import av

        for img in images:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = self.frames
            frame.time_base = Fraction(1, self.fps)
            self._mux(self.stream.encode(frame))
            self.frames += 1

    def close(self) -> None:
        self._mux(self.stream.encode(None))
        self.container.close()


def video_info(path: str | Path) -> dict:
    """The `info` of a video feature, read from the file like LeRobot's video_utils.get_video_info."""
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return {
            "video.height": s.height, "video.width": s.width, "video.codec": s.codec_context.codec.canonical_name,
            "video.pix_fmt": s.codec_context.pix_fmt, "video.is_depth_map": False, "video.fps": int(s.base_rate),
            "video.channels": 3, "has_audio": len(c.streams.audio) > 0,
        }


# ---------------------------------------------------------------------------------------------------------- parquet

def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """LeRobot's update_chunk_file_indices."""
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


def _vector_column(x: np.ndarray):
    import pyarrow as pa

    x = np.ascontiguousarray(x, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """`meta/tasks.parquet` as pandas writes `DataFrame({"task_index": ...}, index=tasks)` (what LeRobot's
    write_tasks does): column `task_index` and the task strings as the index column `__index_level_0__`,
    with the pandas metadata so `pd.read_parquet` restores them as the index."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    table = table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})
    pq.write_table(table, path)


# ---------------------------------------------------------------------------------------------------------- export

def _check_out_dir(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise FileExistsError(f"{out_dir} exists and is not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{out_dir} is not empty (pass overwrite=True to replace a previous export)")
        if not (out_dir / INFO_PATH).is_file():
            raise FileExistsError(f"{out_dir} is not empty and holds no {INFO_PATH}: not replacing something that "
                                  "is not a LeRobot dataset")


def _validate(ep: EpisodeData, fps: int, cameras: dict[str, tuple[int, int]] | None) -> None:
    n = len(ep)
    if n == 0:
        raise ExportError(f"episode {ep.episode_id}: no frames")
    for name, arr, width in (("q", ep.q, len(JOINT_NAMES)), ("forces", ep.forces, len(FINGERS)),
                             ("actions", ep.actions, len(JOINT_NAMES))):
        if np.shape(arr) != (n, width):
            raise ExportError(f"episode {ep.episode_id}: {name} has shape {np.shape(arr)}, expected {(n, width)}")
    drift = np.abs(np.asarray(ep.t, dtype=np.float64) - np.arange(n) / fps).max()
    if drift > 1e-3:
        raise ExportError(f"episode {ep.episode_id}: timestamps are not a {fps} Hz grid (off by up to {drift:.4f} s); "
                          "export at the rate the episodes were loaded with")
    if cameras is not None and set(ep.images) != set(cameras):
        raise ExportError(f"episode {ep.episode_id}: cameras {sorted(ep.images)} differ from the first episode's "
                          f"{sorted(cameras)}")
    for cam, frames in ep.images.items():
        if "/" in cam:
            raise ExportError(f"camera name {cam!r} contains '/' (LeRobot feature names cannot)")
        if frames.ndim != 4 or frames.shape[0] != n or frames.shape[3] != 3 or frames.dtype != np.uint8:
            raise ExportError(f"episode {ep.episode_id}: camera {cam} frames {frames.shape} {frames.dtype}, "
                              f"expected ({n}, H, W, 3) uint8")
        h, w = frames.shape[1:3]
        if cameras is not None and (h, w) != cameras[cam]:
            raise ExportError(f"episode {ep.episode_id}: camera {cam} is {h}x{w}, the first episode's is "
                              f"{cameras[cam][0]}x{cameras[cam][1]} (load with a fixed DatasetConfig.image_size)")
        if h % 2 or w % 2:
            raise ExportError(f"camera {cam}: {h}x{w} is odd; yuv420p video needs an even height and width "
                              "(choose an even DatasetConfig.image_size)")


def _keeps_thread_scheduling(fn):
    """The caller's thread leaves as it came: SVT-AV1 sets the thread that opens it to SCHED_FIFO 99 where it may."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with keep_thread_scheduling():
            return fn(*args, **kwargs)

    return wrapper


@_keeps_thread_scheduling
def export_lerobot(
    episodes: Iterable[EpisodeData],
    out_dir: str | Path,
    fps: float,
    robot_type: str = "xarm7_inspire",
    task_names: Mapping[str, str] | None = None,
    *,
    overwrite: bool = False,
    vcodec: str = "auto",
    crf: int = 30,
    gop: int = 2,
    force_in_state: bool = False,
    chunks_size: int = DEFAULT_CHUNK_SIZE,
    data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
    video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
) -> ExportReport:
    """Write `episodes` (any iterable: they are consumed one at a time) as a LeRobot v3.0 dataset in `out_dir`.

    fps: the rate the episodes were sampled at (DatasetConfig.rate_hz); LeRobot needs an integer.
    task_names: our task id (EpisodeData.task, e.g. "pick_place") -> the language instruction LeRobot stores
        (e.g. "Pick up the block and place it in the bin"); ids not in it are stored as they are.
    vcodec: "auto" (AV1 via libsvtav1, else H.264, else MPEG-4), or an encoder / codec name ("libsvtav1", "h264",
        "libx264", "hevc", "mpeg4").
    force_in_state: append the 5 fingertip forces to `observation.state` (18 values) instead of a separate
        `observation.force` feature: LeRobot's policies read only `observation.state` as the robot state.
    The dataset is built next to `out_dir` and moved into place at the end; a non-empty `out_dir` is replaced only
    with overwrite=True and only if it is a LeRobot dataset (holds meta/info.json).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not float(fps).is_integer() or fps <= 0:
        raise ExportError(f"LeRobot needs an integer fps, got {fps}")
    fps = int(fps)
    if min(chunks_size, data_files_size_in_mb, video_files_size_in_mb) <= 0:
        raise ExportError("chunks_size and the file sizes must be positive")
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, overwrite)
    task_names = dict(task_names or {})
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.partial-", dir=out_dir.parent))
    writers: dict[str, _VideoFile] = {}
    data_writer = None
    try:
        tasks: dict[str, int] = {}
        rows: list[dict] = []  # episodes parquet rows
        sources: list[dict] = []
        numeric: dict[str, list[np.ndarray]] = {}
        image_stats: dict[str, list[dict]] = {}
        cameras: dict[str, tuple[int, int]] | None = None
        encoder = None
        data_files: list[Path] = []
        video_files: list[Path] = []
        total = 0
        data_loc, data_bytes = (0, 0), 0
        video_loc: dict[str, tuple[int, int]] = {}  # (chunk, file) of each camera's current video

        for ep_index, ep in enumerate(episodes):
            _validate(ep, fps, cameras)
            if cameras is None:
                cameras = {c: tuple(f.shape[1:3]) for c, f in ep.images.items()}
                if cameras:  # one encoder for every camera: probe it at the smallest height and width
                    encoder = _resolve_encoder(vcodec, min(h for h, _ in cameras.values()),
                                               min(w for _, w in cameras.values()), fps)
            n = len(ep)
            task = task_names.get(ep.task, ep.task) or "unspecified"
            task_index = tasks.setdefault(task, len(tasks))
            state = np.asarray(ep.q, dtype=np.float32)
            forces = np.asarray(ep.forces, dtype=np.float32)
            if force_in_state:
                state = np.concatenate([state, forces], axis=1)
            columns = {STATE_KEY: state}
            if not force_in_state:
                columns[FORCE_KEY] = forces
            columns[ACTION_KEY] = np.asarray(ep.actions, dtype=np.float32)
            frame_index = np.arange(n, dtype=np.int64)
            defaults = {
                "timestamp": (frame_index / fps).astype(np.float32),  # what LeRobot's add_frame stores
                "frame_index": frame_index,
                "episode_index": np.full(n, ep_index, dtype=np.int64),
                "index": np.arange(total, total + n, dtype=np.int64),
                "task_index": np.full(n, task_index, dtype=np.int64),
            }
            table = pa.table({**{k: _vector_column(v) for k, v in columns.items()},
                              **{k: pa.array(v) for k, v in defaults.items()}})

            # data file: roll over before this episode when it would pass the size limit (LeRobot's rule)
            if data_writer is not None and (data_bytes + table.nbytes) / 2**20 >= data_files_size_in_mb:
                data_writer.close()
                data_writer, data_bytes = None, 0
                data_loc = _next_file(*data_loc, chunks_size)
            if data_writer is None:
                path = tmp / DATA_PATH.format(chunk_index=data_loc[0], file_index=data_loc[1])
                path.parent.mkdir(parents=True, exist_ok=True)
                data_writer = pq.ParquetWriter(path, table.schema, compression="snappy")
                data_files.append(path)
            data_writer.write_table(table)  # one row group per episode, as LeRobot writes them
            data_bytes += table.nbytes

            row = {"episode_index": ep_index, "tasks": [task], "length": n,
                   "data/chunk_index": data_loc[0], "data/file_index": data_loc[1],
                   "dataset_from_index": total, "dataset_to_index": total + n}
            ep_stats = {k: _vector_stats(v) for k, v in columns.items()}

            for cam, frames in ep.images.items():
                key = IMAGE_PREFIX + cam
                v = writers.get(key)
                if v is not None and v.bytes / 2**20 >= video_files_size_in_mb:
                    v.close()
                    v = None
                    video_loc[key] = _next_file(*video_loc[key], chunks_size)
                if v is None:
                    loc = video_loc.setdefault(key, (0, 0))
                    path = tmp / VIDEO_PATH.format(video_key=key, chunk_index=loc[0], file_index=loc[1])
                    v = writers[key] = _VideoFile(path, encoder, fps, frames.shape[1], frames.shape[2],
                                                  _encoder_options(encoder, gop, crf))
                    video_files.append(path)
                start = v.frames
                v.add(frames)
                row.update({f"videos/{key}/chunk_index": video_loc[key][0],
                            f"videos/{key}/file_index": video_loc[key][1],
                            f"videos/{key}/from_timestamp": start / fps,
                            f"videos/{key}/to_timestamp": (start + n) / fps})
                ep_stats[key] = _image_stats(frames)
                image_stats.setdefault(key, []).append(ep_stats[key])
            ep_stats.update({k: _vector_stats(v) for k, v in defaults.items()})
            for k in (*columns, *defaults):
                numeric.setdefault(k, []).append(columns[k] if k in columns else defaults[k])
            for feat, st in ep_stats.items():
                for stat, value in st.items():
                    row[f"stats/{feat}/{stat}"] = np.asarray(value).tolist()
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            rows.append(row)
            sources.append({"episode_index": ep_index, "episode_id": ep.episode_id, "file": Path(ep.path).name,
                            "label": ep.label, "task": ep.task, "operator_id": ep.operator_id})
            total += n

        if not rows:
            raise ExportError("no episodes to export")
        if data_writer is not None:
            data_writer.close()
            data_writer = None
        for v in writers.values():
            v.close()
        writers.clear()

        # meta/episodes: one file (LeRobot rolls it over only past data_files_size_in_mb of metadata)
        path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), path, compression="snappy")
        task_list = sorted(tasks, key=tasks.get)
        _write_tasks(tmp / TASKS_PATH, task_list)

        stats = {k: _vector_stats(np.concatenate(v)) for k, v in numeric.items()}
        stats.update({k: _aggregate(v) for k, v in image_stats.items()})
        (tmp / STATS_PATH).write_text(json.dumps({k: _jsonable(v) for k, v in stats.items()}, indent=4))

        state_names = list(JOINT_NAMES) + ([f"{f}_force" for f in FINGERS] if force_in_state else [])
        features = {STATE_KEY: {"dtype": "float32", "shape": [len(state_names)], "names": state_names}}
        if not force_in_state:
            features[FORCE_KEY] = {"dtype": "float32", "shape": [len(FINGERS)], "names": list(FINGERS)}
        features[ACTION_KEY] = {"dtype": "float32", "shape": [len(JOINT_NAMES)], "names": list(JOINT_NAMES)}
        codec = None
        for cam, (h, w) in (cameras or {}).items():
            key = IMAGE_PREFIX + cam
            vinfo = video_info(tmp / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0))
            codec = vinfo["video.codec"]
            features[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                             "info": vinfo}
        features.update(json.loads(json.dumps(DEFAULT_FEATURES)))
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_type,
            "total_episodes": len(rows),
            "total_frames": total,
            "total_tasks": len(task_list),
            "chunks_size": chunks_size,
            "data_files_size_in_mb": data_files_size_in_mb,
            "video_files_size_in_mb": video_files_size_in_mb,
            "fps": fps,
            "splits": {"train": f"0:{len(rows)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if cameras else None,
            "features": features,
        }
        (tmp / INFO_PATH).write_text(json.dumps(info, indent=4, ensure_ascii=False))
        (tmp / SOURCES_PATH).write_text(json.dumps(sources, indent=2, ensure_ascii=False))

        if out_dir.is_dir():  # empty, or a previous export (checked above and again here)
            _check_out_dir(out_dir, overwrite)
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        for closer in ([data_writer.close] if data_writer is not None else []) + [v.close for v in writers.values()]:
            try:
                closer()
            except Exception:
                pass
        shutil.rmtree(tmp, ignore_errors=True)
        raise

    def moved(paths: list[Path]) -> list[Path]:
        return [out_dir / p.relative_to(tmp) for p in paths]

    return ExportReport(out_dir=out_dir, episodes=len(rows), frames=total, fps=fps, tasks=task_list,
                        features=list(features), video_codec=codec, encoder=encoder if cameras else None,
                        data_files=moved(data_files), video_files=moved(video_files), sources=sources)


def iter_episodes(recordings: str | Path | Iterable[str | Path], config: DatasetConfig) -> Iterator[EpisodeData]:
    """The episodes `load_episodes` would return, loaded one at a time (same label / task filters)."""
    for p in episode_paths(recordings):
        ep = load_episode(p, config)
        if config.labels is not None and ep.label not in config.labels:
            continue
        if config.tasks is not None and ep.task not in config.tasks:
            continue
        yield ep


def export_folder(recordings_dir: str | Path, out_dir: str | Path, config: DatasetConfig = DatasetConfig(),
                  **kwargs) -> ExportReport:
    """Export every recording in `recordings_dir` that passes `config`'s filters, sampled at `config.rate_hz`
    (which must be an integer for LeRobot). Keyword arguments go to `export_lerobot`."""
    if not math.isclose(config.rate_hz, round(config.rate_hz)):
        raise ExportError(f"LeRobot needs an integer fps; DatasetConfig.rate_hz is {config.rate_hz}")
    return export_lerobot(iter_episodes(recordings_dir, config), out_dir, fps=round(config.rate_hz), **kwargs)
