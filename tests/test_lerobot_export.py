"""The LeRobot v3.0 export: layout, info.json, the frame table against the episodes, episode / task metadata, stats,
the videos (decoded back), file roll-over, refusal to overwrite, and loading with LeRobot when it is installed."""

from __future__ import annotations

import json
import os
from fractions import Fraction

import numpy as np
import pytest

av = pytest.importorskip("av")  # the export's own dependencies (optional extra); skip the module without them
pq = pytest.importorskip("pyarrow.parquet")

from policy.dataset import DatasetConfig, load_episodes  # noqa: E402
from policy.lerobot_export import (  # noqa: E402
    CODEBASE_VERSION,
    DEFAULT_FEATURES,
    ExportError,
    export_folder,
    export_lerobot,
)
from teleserver.robot.robot import FINGERS, JOINT_NAMES  # noqa: E402
from test_dataset import record_known  # noqa: E402

FPS = 30
CONFIG = DatasetConfig(rate_hz=FPS, cameras=("front",), labels=None)
TASKS = {"pick_place": "Pick up the block and place it in the bin"}
CAM = "observation.images.front"


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    record_known(d, "success", "pick_place", seconds=1.0)
    record_known(d, "success", "stack", seconds=0.6)
    record_known(d, "failure", "pick_place", seconds=0.8)
    return d


@pytest.fixture(scope="module")
def episodes(recordings):
    return load_episodes(recordings, CONFIG)


@pytest.fixture(scope="module")
def exported(recordings, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "ds"
    report = export_folder(recordings, out, CONFIG, task_names=TASKS)
    return out, report


def read_info(root):
    return json.loads((root / "meta/info.json").read_text())


def opens(encoder, height, width):
    """Whether this build's `encoder` opens at this size (on this thread: SVT-AV1 sets its scheduling, undone)."""
    from teleserver.realtime import keep_thread_scheduling

    with keep_thread_scheduling():
        try:
            ctx = av.CodecContext.create(encoder, "w")
            ctx.width, ctx.height, ctx.pix_fmt, ctx.time_base = width, height, "yuv420p", Fraction(1, FPS)
            ctx.open()
            return True
        except Exception:
            return False


def decode(path):
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return [(float(f.pts * f.time_base), f.to_ndarray(format="rgb24")) for f in c.decode(s)]


def test_files_at_the_v3_paths(exported):
    out, report = exported
    for rel in ("meta/info.json", "meta/stats.json", "meta/tasks.parquet", "meta/episodes/chunk-000/file-000.parquet",
                "data/chunk-000/file-000.parquet", f"videos/{CAM}/chunk-000/file-000.mp4"):
        assert (out / rel).is_file(), rel
    assert report.data_files == [out / "data/chunk-000/file-000.parquet"]
    assert report.video_files == [out / f"videos/{CAM}/chunk-000/file-000.mp4"]
    assert not list(out.parent.glob(".ds.partial-*"))  # the build folder was moved into place


def test_info_json(exported, episodes):
    out, report = exported
    info = read_info(out)
    n = sum(len(e) for e in episodes)
    assert info["codebase_version"] == CODEBASE_VERSION == "v3.0"
    assert info["robot_type"] == "xarm7_inspire"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, n, 2)
    assert (report.episodes, report.frames) == (3, n)
    assert info["fps"] == FPS and isinstance(info["fps"], int)
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (1000, 100, 200)
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    f = info["features"]
    assert list(f) == ["observation.state", "observation.force", "action", CAM, *DEFAULT_FEATURES]
    assert f["observation.state"] == {"dtype": "float32", "shape": [13], "names": list(JOINT_NAMES)}
    assert f["observation.force"] == {"dtype": "float32", "shape": [5], "names": list(FINGERS)}
    assert f["action"] == {"dtype": "float32", "shape": [13], "names": list(JOINT_NAMES)}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        assert f[k] == {"dtype": "int64", "shape": [1], "names": None}
    assert f["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}
    video = f[CAM]
    assert (video["dtype"], video["shape"], video["names"]) == ("video", [24, 32, 3], ["height", "width", "channels"])
    vi = video["info"]
    assert (vi["video.height"], vi["video.width"], vi["video.fps"], vi["video.channels"]) == (24, 32, FPS, 3)
    assert vi["video.pix_fmt"] == "yuv420p" and vi["video.is_depth_map"] is False and vi["has_audio"] is False
    assert vi["video.codec"] == report.video_codec
    # AV1 when this build's SVT-AV1 takes 32x24 frames (SVT-AV1 before 2.x wants 64x64), else H.264, else MPEG-4
    expected = "av1" if opens("libsvtav1", 24, 32) else "h264" if opens("libx264", 24, 32) else "mpeg4"
    assert vi["video.codec"] == expected


def test_frame_table_equals_the_episodes(exported, episodes):
    out, _ = exported
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    n = sum(len(e) for e in episodes)
    assert table.num_rows == n
    assert table.column_names == ["observation.state", "observation.force", "action", "timestamp", "frame_index",
                                  "episode_index", "index", "task_index"]
    assert str(table.schema.field("observation.state").type.value_type) == "float"
    assert table.schema.field("observation.state").type.list_size == 13
    assert table.schema.field("observation.force").type.list_size == 5
    assert str(table.schema.field("timestamp").type) == "float"
    assert all(str(table.schema.field(k).type) == "int64" for k in ("frame_index", "episode_index", "index",
                                                                    "task_index"))
    assert pq.ParquetFile(out / "data/chunk-000/file-000.parquet").num_row_groups == 3  # one per episode

    col = {k: table.column(k).to_numpy() for k in ("timestamp", "frame_index", "episode_index", "index", "task_index")}
    vec = {k: np.stack(table.column(k).to_numpy(zero_copy_only=False)) for k in ("observation.state",
                                                                                "observation.force", "action")}
    np.testing.assert_array_equal(col["index"], np.arange(n))
    np.testing.assert_array_equal(col["episode_index"], np.repeat(np.arange(3), [len(e) for e in episodes]))
    start = 0
    for i, ep in enumerate(episodes):
        sl = slice(start, start + len(ep))
        np.testing.assert_array_equal(col["frame_index"][sl], np.arange(len(ep)))
        np.testing.assert_array_equal(col["timestamp"][sl], (np.arange(len(ep)) / FPS).astype(np.float32))
        np.testing.assert_allclose(col["timestamp"][sl], ep.t, atol=1e-6)  # the episode's own grid
        np.testing.assert_array_equal(vec["observation.state"][sl], ep.q.astype(np.float32))
        np.testing.assert_array_equal(vec["observation.force"][sl], ep.forces.astype(np.float32))
        np.testing.assert_array_equal(vec["action"][sl], ep.actions.astype(np.float32))
        assert vec["action"].dtype == np.float32
        start += len(ep)
    # task_index: in order of first appearance
    order = list(dict.fromkeys(e.task for e in episodes))
    for i, ep in enumerate(episodes):
        assert set(col["task_index"][col["episode_index"] == i]) == {order.index(ep.task)}


def test_tasks_and_episodes_metadata(exported, episodes):
    out, report = exported
    described = [TASKS.get(e.task, e.task) for e in episodes]
    order = list(dict.fromkeys(described))
    assert sorted(order) == sorted([TASKS["pick_place"], "stack"])
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.column("__index_level_0__").to_pylist() == order
    assert tasks.column("task_index").to_pylist() == [0, 1]
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["__index_level_0__"]
    assert report.tasks == order

    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [r["episode_index"] for r in rows] == [0, 1, 2]
    assert [r["tasks"] for r in rows] == [[t] for t in described]
    lengths = [len(e) for e in episodes]
    assert [r["length"] for r in rows] == lengths
    bounds = np.cumsum([0, *lengths])
    for i, r in enumerate(rows):
        assert (r["dataset_from_index"], r["dataset_to_index"]) == (bounds[i], bounds[i + 1])
        assert (r["data/chunk_index"], r["data/file_index"]) == (0, 0)
        assert (r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) == (0, 0)
        assert (r[f"videos/{CAM}/chunk_index"], r[f"videos/{CAM}/file_index"]) == (0, 0)
        assert r[f"videos/{CAM}/from_timestamp"] == pytest.approx(bounds[i] / FPS)
        assert r[f"videos/{CAM}/to_timestamp"] == pytest.approx(bounds[i + 1] / FPS)
        ep = episodes[i]
        assert r["stats/observation.state/min"] == pytest.approx(ep.q.astype(np.float32).min(axis=0))
        assert r["stats/action/mean"] == pytest.approx(ep.actions.astype(np.float32).mean(axis=0))
        assert r["stats/observation.force/count"] == [len(ep)]
        assert np.shape(r[f"stats/{CAM}/mean"]) == (3, 1, 1)
        assert r["stats/frame_index/max"] == [len(ep) - 1]
    sources = json.loads((out / "meta/teleop_sources.json").read_text())
    assert [s["episode_id"] for s in sources] == [e.episode_id for e in episodes]
    assert [s["label"] for s in sources] == [e.label for e in episodes]
    assert sorted(s["label"] for s in sources) == ["failure", "success", "success"]


def test_stats_json_equals_numpy(exported, episodes):
    out, _ = exported
    stats = json.loads((out / "meta/stats.json").read_text())
    for key, arrays in (("observation.state", [e.q for e in episodes]),
                        ("observation.force", [e.forces for e in episodes]),
                        ("action", [e.actions for e in episodes])):
        x = np.concatenate(arrays).astype(np.float32).astype(np.float64)
        s = stats[key]
        np.testing.assert_allclose(s["min"], x.min(axis=0), rtol=1e-6)
        np.testing.assert_allclose(s["max"], x.max(axis=0), rtol=1e-6)
        np.testing.assert_allclose(s["mean"], x.mean(axis=0), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(s["std"], x.std(axis=0), rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(s["q50"], np.quantile(x, 0.5, axis=0), rtol=1e-6, atol=1e-9)
        assert s["count"] == [len(x)]
    n = sum(len(e) for e in episodes)
    assert stats["index"]["min"] == [0] and stats["index"]["max"] == [n - 1] and stats["index"]["count"] == [n]
    assert stats["episode_index"]["max"] == [2]
    # images: per channel in [0, 1], shape (3, 1, 1); every frame is sampled in episodes this short
    px = np.concatenate([e.images["front"] for e in episodes]).reshape(-1, 3) / 255.0
    s = stats[CAM]
    assert np.shape(s["mean"]) == (3, 1, 1) and np.shape(s["q99"]) == (3, 1, 1)
    np.testing.assert_allclose(np.ravel(s["mean"]), px.mean(axis=0), atol=1e-9)
    np.testing.assert_allclose(np.ravel(s["std"]), px.std(axis=0), atol=1e-9)
    np.testing.assert_allclose(np.ravel(s["min"]), px.min(axis=0))
    np.testing.assert_allclose(np.ravel(s["max"]), px.max(axis=0))
    assert s["count"] == [n]


def test_video_decodes_to_the_frames(exported, episodes):
    out, _ = exported
    frames = decode(out / f"videos/{CAM}/chunk-000/file-000.mp4")
    source = np.concatenate([e.images["front"] for e in episodes])
    assert len(frames) == len(source)
    assert frames[0][1].shape == (24, 32, 3)
    # frame k at k / fps: LeRobot looks frames up at from_timestamp + timestamp within 1e-4 s
    np.testing.assert_allclose([t for t, _ in frames], np.arange(len(source)) / FPS, atol=1e-6)
    for k in (0, len(episodes[0]), len(source) - 1):  # the first frame of episodes 0 and 1, and the last
        diff = np.abs(frames[k][1].astype(int) - source[k].astype(int))
        assert diff.mean() < 6 and diff[4:-4, 4:-4].max() < 24, (k, diff.mean(), diff.max())


@pytest.mark.parametrize("vcodec,encoder,canonical", [("libsvtav1", "libsvtav1", "av1"), ("h264", "libx264", "h264"),
                                                       ("mpeg4", "mpeg4", "mpeg4")])
def test_each_codec(episodes, tmp_path, vcodec, encoder, canonical):
    if not opens(encoder, 64, 80):
        pytest.skip(f"no {encoder} encoder in this PyAV build")
    ep = load_episodes(episodes[0].path, DatasetConfig(rate_hz=FPS, image_size=(64, 80), labels=None))
    report = export_lerobot(ep, tmp_path / "ds", FPS, vcodec=vcodec)
    assert (report.video_codec, report.encoder) == (canonical, encoder)
    info = read_info(tmp_path / "ds")["features"][CAM]
    assert info["shape"] == [64, 80, 3] and info["info"]["video.codec"] == canonical
    frames = decode(report.video_files[0])
    assert len(frames) == len(ep[0]) and frames[0][1].shape == (64, 80, 3)
    assert np.abs(frames[0][1].astype(int) - ep[0].images["front"][0].astype(int)).mean() < 6


def test_files_roll_over_by_size_and_chunk(episodes, tmp_path):
    if "mpeg4" not in av.codecs_available:
        pytest.skip("no mpeg4 encoder in this PyAV build")
    out = tmp_path / "ds"
    # limits so small that every episode starts a new data and video file; 2 files per chunk. MPEG-4 because it
    # has no look-ahead: the size rule counts the bytes muxed so far, and AV1 / H.264 still hold a first short
    # episode inside the encoder.
    report = export_lerobot(episodes, out, FPS, chunks_size=2, data_files_size_in_mb=1e-6,
                            video_files_size_in_mb=1e-6, vcodec="mpeg4")
    rows = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    locs = [(0, 0), (0, 1), (1, 0)]
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == locs
    assert [(r[f"videos/{CAM}/chunk_index"], r[f"videos/{CAM}/file_index"]) for r in rows] == locs
    info = read_info(out)
    for r, ep in zip(rows, episodes):
        data = pq.read_table(out / info["data_path"].format(chunk_index=r["data/chunk_index"],
                                                            file_index=r["data/file_index"]))
        assert data.column("episode_index").to_pylist() == [r["episode_index"]] * len(ep)
        assert data.column("index").to_pylist() == list(range(r["dataset_from_index"], r["dataset_to_index"]))
        assert r[f"videos/{CAM}/from_timestamp"] == 0.0
        assert r[f"videos/{CAM}/to_timestamp"] == pytest.approx(len(ep) / FPS)
        video = out / info["video_path"].format(video_key=CAM, chunk_index=r[f"videos/{CAM}/chunk_index"],
                                                file_index=r[f"videos/{CAM}/file_index"])
        assert len(decode(video)) == len(ep)
    assert len(report.data_files) == len(report.video_files) == 3


def test_force_in_state(episodes, tmp_path):
    export_lerobot(episodes[:1], tmp_path / "ds", FPS, force_in_state=True)
    f = read_info(tmp_path / "ds")["features"]
    assert "observation.force" not in f
    assert f["observation.state"]["shape"] == [18]
    assert f["observation.state"]["names"] == [*JOINT_NAMES, *(f"{x}_force" for x in FINGERS)]
    state = np.stack(pq.read_table(tmp_path / "ds/data/chunk-000/file-000.parquet").column("observation.state")
                     .to_numpy(zero_copy_only=False))
    np.testing.assert_array_equal(state, np.hstack([episodes[0].q, episodes[0].forces]).astype(np.float32))


def test_without_cameras(recordings, tmp_path):
    report = export_folder(recordings, tmp_path / "ds", DatasetConfig(rate_hz=FPS, cameras=(), labels=None))
    info = read_info(tmp_path / "ds")
    assert report.video_codec is None and info["video_path"] is None and not (tmp_path / "ds/videos").exists()
    assert not any(ft["dtype"] == "video" for ft in info["features"].values())
    assert info["total_episodes"] == 3


def test_refuses_to_overwrite(episodes, tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        export_lerobot(episodes[:1], out, FPS)
    with pytest.raises(FileExistsError, match="not a LeRobot dataset"):  # overwrite only replaces a dataset
        export_lerobot(episodes[:1], out, FPS, overwrite=True)
    assert (out / "notes.txt").read_text() == "mine"

    other = tmp_path / "ds2"
    export_lerobot(episodes[:1], other, FPS)
    with pytest.raises(FileExistsError):
        export_lerobot(episodes, other, FPS)
    export_lerobot(episodes, other, FPS, overwrite=True)
    assert read_info(other)["total_episodes"] == 3
    with pytest.raises(ExportError):  # a failed export leaves the previous one as it was
        export_lerobot([episodes[0], episodes[0]], other, 25, overwrite=True)
    assert read_info(other)["total_episodes"] == 3 and not list(tmp_path.glob(".ds2.partial-*"))
    empty = tmp_path / "empty"
    empty.mkdir()
    assert export_lerobot(episodes[:1], empty, FPS).episodes == 1  # an empty folder is fine


def test_bad_input_is_refused_and_leaves_nothing(episodes, tmp_path):
    out = tmp_path / "ds"
    with pytest.raises(ExportError, match="integer fps"):
        export_lerobot(episodes, out, 29.97)
    with pytest.raises(ExportError, match="not a 25 Hz grid"):
        export_lerobot(episodes, out, 25)
    with pytest.raises(ExportError, match="no episodes"):
        export_lerobot([], out, FPS)
    odd = load_episodes(episodes[0].path, DatasetConfig(rate_hz=FPS, image_size=(15, 20), labels=None))
    with pytest.raises(ExportError, match="even"):
        export_lerobot(odd, out, FPS)
    resized = load_episodes(episodes[1].path, DatasetConfig(rate_hz=FPS, image_size=(12, 16), labels=None))
    assert len(odd) == len(resized) == 1
    with pytest.raises(ExportError, match="24x32"):
        export_lerobot([episodes[0], *resized], out, FPS)
    with pytest.raises(ExportError, match="integer fps"):
        export_folder(tmp_path, out, DatasetConfig(rate_hz=12.5))
    assert not out.exists() and not list(tmp_path.glob(".ds.partial-*"))


def test_readable_by_pandas_and_datasets_when_installed(exported):
    """pandas / HF datasets are not dependencies; when present, read the files the way LeRobot does."""
    pd = pytest.importorskip("pandas")
    out, report = exported
    tasks = pd.read_parquet(out / "meta/tasks.parquet")
    assert list(tasks.index) == report.tasks and int(tasks.loc[report.tasks[1]].task_index) == 1
    datasets = pytest.importorskip("datasets")
    info = read_info(out)
    feats = {k: datasets.Value(ft["dtype"]) if ft["shape"] == [1] else
             datasets.Sequence(length=ft["shape"][0], feature=datasets.Value(ft["dtype"]))
             for k, ft in info["features"].items() if ft["dtype"] != "video"}
    ds = datasets.Dataset.from_parquet(str(out / "data/chunk-000/file-000.parquet"),
                                       features=datasets.Features(feats))
    assert len(ds) == info["total_frames"]


def _torchcodec_missing() -> str:
    """Why LeRobot's default video backend cannot run here ("" if it can)."""
    try:
        import torchcodec.decoders  # noqa: F401  (loads libtorchcodec, which links FFmpeg's shared libraries)
    except ImportError:
        return "torchcodec is not installed (pip install torchcodec, or LeRobot's own dependencies)"
    except (OSError, RuntimeError) as e:
        return (f"torchcodec cannot load FFmpeg's shared libraries (libavutil.so.56..60, FFmpeg 4..8): install them "
                f"(Debian / Ubuntu: apt-get install ffmpeg) or use video_backend='pyav' ({type(e).__name__})")
    return ""


@pytest.mark.parametrize("backend", ["torchcodec", "pyav"])
def test_loads_with_lerobot_when_installed(exported, backend):
    """LeRobot 0.4 (pip install lerobot) reads the export and decodes its video with either backend: torchcodec,
    LeRobot's default, needs FFmpeg's shared libraries on the system; pyav brings its own FFmpeg."""
    pytest.importorskip("lerobot", reason="LeRobot is not installed (pip install 'lerobot>=0.4'; it pins its torch)")
    if backend == "torchcodec" and (why := _torchcodec_missing()):
        pytest.skip(why)
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError:  # older layout
        from lerobot.common.datasets.lerobot_dataset import LeRobotDataset
    out, report = exported
    ds = LeRobotDataset("local/xarm7_inspire_test", root=out, video_backend=backend)
    info = read_info(out)
    assert len(ds) == info["total_frames"] and ds.num_episodes == 3 and ds.fps == FPS
    item = ds[len(ds) - 1]  # the last frame of the last episode: a seek into the concatenated video
    assert tuple(item["observation.state"].shape) == (13,)
    assert tuple(item["observation.force"].shape) == (5,)
    assert tuple(item[CAM].shape) == (3, 24, 32)
    _, last_frame = decode(out / f"videos/{CAM}/chunk-000/file-000.mp4")[-1]  # the file's last frame, by PyAV
    got = np.round(item[CAM].numpy().transpose(1, 2, 0) * 255)
    assert np.abs(got - last_frame).max() <= 1  # the frame asked for (identical with LeRobot 0.4.4's backends)
    last_task = report.sources[-1]["task"]
    assert item["task"] == TASKS.get(last_task, last_task)


def test_the_export_leaves_the_caller_s_thread_scheduling_as_it_was(episodes, tmp_path):
    """SVT-AV1 (the default encoder) makes the thread that opens it SCHED_FIFO 99 where it may (root): the export
    restores it, so that no later work of the caller runs above the control loop."""
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    export_lerobot(episodes[:1], tmp_path / "ds", fps=FPS)
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
