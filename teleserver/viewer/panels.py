"""The GUI: control and recording buttons, replay transport, hand forces, status, and the camera panel.

Threads: the widgets are built on the constructing thread; `show_*` run on the viewer's render thread (inside
`server.atomic()`), except `show_control_reply` / `show_record_reply`, which run on viser's callback pool, where the
button callbacks run (viser calls a plain `def` callback on its thread pool with a `GuiEvent`). A callback asks the
`PanelActions` (the Viewer) to act; the request blocks that pool thread for at most the request timeout.
"""

from __future__ import annotations

import html
import threading
from collections import deque
from typing import Callable, Mapping, Protocol

import numpy as np
import viser

from teleproto.messages import CameraFrameMsg, ControlReply, RecordReply, ServerStatus
from teleserver.robot.robot import FINGERS
from teleserver.viewer.config import ViewerConfig
from teleserver.viewer.playback import SPEEDS
from teleserver.viewer.sources import Playback
from teleserver.viewer.tracking import Tracking

FINGER_COLORS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4")
# No "operator" choice: `set_source operator` would make the viewer itself the holder (it sends no hand, so the
# twin would freeze and the real operator be refused). Operators engage from their own client.
SOURCE_CHOICES = ("policy", "hold")
EPISODE_CHOICES = ("start", "stop")
LABEL_CHOICES = ("success", "failure", "unknown")
_PLOT_HZ = 10.0  # the force plot is re-sent at most this often (its data is ~10 s x 30 Hz x 6 floats)


class PanelActions(Protocol):
    """What the buttons ask for (the Viewer implements it). Called on viser's callback threads."""

    def control(self, action: str, source: str | None = None) -> ControlReply | None: ...

    def record(self, action: str, label: str | None = None) -> RecordReply | None: ...

    def play(self) -> None: ...

    def pause(self) -> None: ...

    def seek(self, position_s: float) -> None: ...

    def set_speed(self, speed: float) -> None: ...


def format_control_reply(action: str, reply: ControlReply | None, timeout_s: float) -> str:
    if reply is None:
        return f"**{action}: no reply** (no server answered within {timeout_s:g} s)"
    verdict = "OK" if reply.ok else "REFUSED"
    return (f"**{action}: {verdict}** - {reply.reason}  \nsource `{reply.source}`, "
            f"holder `{reply.holder or '-'}`")


def format_record_reply(action: str, reply: RecordReply | None, timeout_s: float) -> str:
    if reply is None:
        return f"**{action}: no reply** (no server answered within {timeout_s:g} s)"
    verdict = "OK" if reply.ok else "REFUSED"
    state = f"recording `{reply.episode_id}`" if reply.recording else "not recording"
    written = reply.counters.get("written")
    extra = f", {written} messages" if written is not None else ""
    return f"**{action}: {verdict}** - {reply.reason}  \n{state}{extra}  \n`{reply.path or '-'}`"


def _fmt(value: float | None, unit: str = "", digits: int = 1) -> str:
    if value is None or not np.isfinite(value):
        return "-"
    return f"{value:.{digits}f}{unit}"


def _bar_rows(values: np.ndarray | None, full: float, unit: str, digits: int) -> str:
    rows = []
    for i, finger in enumerate(FINGERS):
        v = None if values is None else float(values[i])
        pct = 0.0 if v is None else float(np.clip(v / full, 0.0, 1.0)) * 100
        rows.append(
            f'<tr><td style="width:4.5em">{finger}</td><td><div style="background:#e3e3e3;height:9px;'
            f'border-radius:3px"><div style="background:{FINGER_COLORS[i]};width:{pct:.0f}%;height:9px;'
            f'border-radius:3px"></div></div></td><td style="width:4.5em;text-align:right">'
            f'{_fmt(v, unit, digits)}</td></tr>')
    return "".join(rows)


def hand_html(forces: np.ndarray | None, duty: np.ndarray | None, full_scale_n: float) -> str:
    """Per-finger bars: fingertip force (N, full at `full_scale_n`) and glove brake duty (0..1)."""
    head = '<div style="font-size:0.8em;font-family:sans-serif"><b>fingertip force</b>'
    table = '<table style="width:100%;border-spacing:2px 1px">'
    return (f"{head}{table}{_bar_rows(forces, full_scale_n, ' N', 2)}</table>"
            f"<b>glove duty</b>{table}{_bar_rows(duty, 1.0, '', 2)}</table></div>")


def status_markdown(status: ServerStatus | None, tracking: Tracking | None, viewer: Mapping[str, float]) -> str:
    """The status block: server rates and latencies (ServerStatus), set-point -> feedback, the viewer's own rates."""
    lines = []
    if status is None:
        lines.append("*no server status yet*")
    else:
        r, lat, c = status.rates_hz, status.latencies_ms, status.counters
        lines += [
            "| server | |", "|---|---|",
            f"| tick / state | {_fmt(r.get('tick'), ' Hz', 0)} / {_fmt(r.get('state'), ' Hz', 0)} |",
            f"| hand / cameras | {_fmt(r.get('operator_hand'), ' Hz', 0)} / {_fmt(r.get('camera'), ' Hz', 0)} |",
            f"| tick lateness p50 / p99 | {_fmt(lat.get('tick_lateness_p50'), ' ms', 2)} / "
            f"{_fmt(lat.get('tick_lateness_p99'), ' ms', 2)} |",
            f"| operator -> server p50 / p99 | {_fmt(lat.get('operator_one_way_p50'), ' ms', 2)} / "
            f"{_fmt(lat.get('operator_one_way_p99'), ' ms', 2)} |",
            f"| operator -> command p50 / p99 | {_fmt(lat.get('operator_to_command_p50'), ' ms', 2)} / "
            f"{_fmt(lat.get('operator_to_command_p99'), ' ms', 2)} |",
            f"| rejected / recorder dropped | {c.get('rejected', 0)} / {c.get('recorder.dropped', 0)} |",
            f"| tick scheduling | {_realtime(c)} |",
        ]
        if c.get("backend.fault"):
            lines.append("| robot backend | **faulted** (see the message above) |")
    lines += ["", "| set-point -> feedback (arm) | |", "|---|---|"]
    if tracking is None:
        lines.append("| error | - |")
    else:
        lines += [f"| error now | {tracking.error_rad * 1e3:.2f} mrad{' (settled)' if tracking.settled else ''} |",
                  f"| lag / residual | {tracking.lag_ms:.0f} ms / {tracking.residual_rad * 1e3:.2f} mrad |"]
    lines += ["", "| viewer | |", "|---|---|",
              f"| updates | {_fmt(viewer.get('update_hz'), ' Hz', 0)} "
              f"(p50 {_fmt(viewer.get('update_ms_p50'), ' ms', 2)}) |",
              f"| set-points / states in | {_fmt(viewer.get('setpoint_hz'), ' Hz', 0)} / "
              f"{_fmt(viewer.get('state_hz'), ' Hz', 0)} |",
              f"| browsers | {int(viewer.get('clients', 0))} |"]
    return "\n".join(lines)


def _realtime(c: Mapping[str, int]) -> str:
    """What the control loop runs at (the status counters realtime.*; absent from servers before them)."""
    if "realtime.fifo" not in c:
        return "-"
    parts = ["SCHED_FIFO" if c["realtime.fifo"] else "normal priority"]
    if c.get("realtime.memory_locked"):
        parts.append("memory locked")
    if c.get("realtime.gc_controlled"):
        parts.append("gc between ticks")
    return ", ".join(parts)


def _header(status: ServerStatus | None, recording: bool | None, driver: str | None = None) -> str:
    """Who holds the drive, and what moves the set-point now (TwinSetpoint.driver: an operator holding control
    with the clutch released shows `still`)."""
    if status is None:
        return "**source** - | **holder** - | *waiting for the server*"
    rec = "" if recording is None else (" | **REC**" if recording else "")
    moving = "" if driver is None else f" | **moving** `{driver}`"
    return (f"**source** `{status.source}` | **holder** `{status.holder or '-'}`{moving}{rec}  \n"
            f"{html.escape(status.message[:300])}")


def set_jpeg(handle: viser.GuiImageHandle, jpeg: bytes) -> None:
    """Show a JPEG in an image element without decoding it: viser sends images as encoded bytes (`_data` with
    `_format`), so the camera's own JPEG goes through as is. Falls back to decoding if the field is absent."""
    if "_data" in getattr(handle, "_prop_hints", {}):
        handle._format = "jpeg"  # type: ignore[attr-defined]
        handle._data = jpeg  # type: ignore[attr-defined]
        return
    import io

    from PIL import Image

    handle.image = np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB"))


class ViewerPanels:
    """All GUI elements. `controls`: show the control / recording folders (live); `playback`: the replay folder."""

    def __init__(self, server: viser.ViserServer, config: ViewerConfig, actions: PanelActions, *,
                 controls: bool, playback: Playback | None) -> None:
        self._server, self._config, self._actions = server, config, actions
        self._local = threading.local()  # set while the render thread moves the timeline (not a user's seek)
        gui = server.gui
        gui.configure_theme(control_width="medium", show_share_button=False, dark_mode=False)
        gui.set_panel_label(f"teleserver viewer: {config.robot}{' (read-only)' if config.read_only else ''}")
        self.read_only_note: viser.GuiMarkdownHandle | None = None
        self.header = gui.add_markdown(_header(None, None))
        self.hold: viser.GuiButtonHandle | None = None
        self.source: viser.GuiButtonGroupHandle | None = None
        self.release: viser.GuiButtonHandle | None = None
        self.disengage: viser.GuiButtonHandle | None = None
        self.episode: viser.GuiButtonGroupHandle | None = None
        self.label: viser.GuiButtonGroupHandle | None = None
        self.control_reply: viser.GuiMarkdownHandle | None = None
        self.record_reply: viser.GuiMarkdownHandle | None = None
        self.play_button: viser.GuiButtonHandle | None = None
        self.timeline: viser.GuiSliderHandle | None = None
        self.speed: viser.GuiDropdownHandle | None = None
        self.position: viser.GuiMarkdownHandle | None = None
        if controls:
            self._build_controls(gui)
        if playback is not None:
            self._build_playback(gui, playback)
        with gui.add_folder("Hand"):
            self.hand = gui.add_html(hand_html(None, None, config.force_full_scale_n))
            n = 2
            self.force_plot = gui.add_uplot(
                (np.zeros(n),) + tuple(np.zeros(n) for _ in FINGERS),
                (viser.uplot.Series(label="t [s]"),) + tuple(viser.uplot.Series(label=f, stroke=c, width=1.5)
                                                             for f, c in zip(FINGERS, FINGER_COLORS)),
                title="fingertip force [N]", scales={"x": {"time": False}}, aspect=2.0)
        with gui.add_folder("Status"):
            self.status = gui.add_markdown(status_markdown(None, None, {}))
        # Cameras: a panel of their own (docked left), one image per camera, made when its first frame arrives.
        self.camera_panel = gui.add_panel()
        self._camera_tab = self.camera_panel.add_tab("Cameras", viser.Icon.CAMERA)
        with self._camera_tab:
            self._no_camera = gui.add_markdown("*no camera frames yet*")
        self.camera_panel.dock_left()
        self.camera_panel.set_width(420)
        self.cameras: dict[str, viser.GuiImageHandle] = {}
        self.camera_frames: dict[str, int] = {}  # frames shown per camera
        self._forces: deque[tuple[float, np.ndarray]] = deque()
        self._plot_next = 0.0

    # -- construction --------------------------------------------------------------------------------------------
    def _build_controls(self, gui: viser.GuiApi) -> None:
        if self._config.read_only:  # a secured deployment's non-operator identity: said, and the buttons disabled
            self.read_only_note = gui.add_markdown(f"**{self._config.read_only_reason()}**")
        with gui.add_folder("Control"):
            self.hold = gui.add_button("HOLD", color="red", icon=viser.Icon.HAND_STOP,
                                       hint="freeze the robot at its current set-point, at once (anyone may)")
            self.source = gui.add_button_group("Source", SOURCE_CHOICES,
                                               hint="set_source (operators engage from their own client)")
            self.release = gui.add_button("Release hold", hint="resume the source that was active before hold")
            self.disengage = gui.add_button("Disengage", hint="give up control held by this viewer")
            self.control_reply = gui.add_markdown("")
        self.hold.on_click(lambda _: self._control("hold"))
        self.source.on_click(lambda e: self._control("set_source", e.target.value))
        self.release.on_click(lambda _: self._control("release_hold"))
        self.disengage.on_click(lambda _: self._control("disengage"))
        with gui.add_folder("Recording"):
            self.operator_id = gui.add_text("Operator id", self._config.operator_id)
            self.task = gui.add_text("Task", "pick_place")
            self.notes = gui.add_text("Notes", "", multiline=True)
            self.episode = gui.add_button_group("Episode", EPISODE_CHOICES)
            self.label = gui.add_button_group("Label", LABEL_CHOICES)
            self.record_reply = gui.add_markdown("")
        self.episode.on_click(lambda e: self._record(e.target.value))
        self.label.on_click(lambda e: self._record("label", e.target.value))
        if self._config.read_only:  # buttons disabled; button groups (viser cannot disable those) hidden
            for button in (self.hold, self.release, self.disengage):
                button.disabled = True
            for group in (self.source, self.episode, self.label):
                group.visible = False

    def _build_playback(self, gui: viser.GuiApi, playback: Playback) -> None:
        with gui.add_folder("Replay"):
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            end = max(round(playback.duration_s, 2), 0.01)
            self.timeline = gui.add_slider("Time [s]", 0.0, end, 0.01, 0.0)
            self.speed = gui.add_dropdown("Speed", tuple(f"{s:g}x" for s in SPEEDS), initial_value="1x")
            self.position = gui.add_markdown("")
        self.play_button.on_click(lambda _: self._toggle_play(playback))
        self.timeline.on_update(self._on_timeline)
        self.speed.on_update(lambda e: self._actions.set_speed(float(e.target.value.rstrip("x"))))

    # -- callbacks (viser's pool threads) -------------------------------------------------------------------------
    def _control(self, action: str, source: str | None = None) -> None:
        label = action if source is None else f"{action} {source}"
        if self.control_reply is not None:
            self.control_reply.content = f"*{label}: sending...*"
        self._actions.control(action, source)

    def _record(self, action: str, label: str | None = None) -> None:
        if self.record_reply is not None:
            self.record_reply.content = f"*{action}: sending...*"
        self._actions.record(action, label)

    def _toggle_play(self, playback: Playback) -> None:
        if playback.playing:
            self._actions.pause()
        else:
            self._actions.play()

    def _on_timeline(self, event: viser.GuiEvent) -> None:
        if getattr(self._local, "moving", False):
            return  # the render thread advancing the slider, not a user dragging it
        self._actions.seek(float(event.target.value))

    def show_control_reply(self, text: str) -> None:
        if self.control_reply is not None:
            self.control_reply.content = text

    def show_record_reply(self, text: str) -> None:
        if self.record_reply is not None:
            self.record_reply.content = text

    # -- render thread --------------------------------------------------------------------------------------------
    def recording_fields(self) -> tuple[str, str, str]:
        """(operator id, task, notes) as typed in the recording folder."""
        return self.operator_id.value.strip(), self.task.value.strip() or "pick_place", self.notes.value

    def show_header(self, status: ServerStatus | None, driver: str | None = None) -> None:
        recording = None if status is None else bool(status.counters.get("recorder.recording", 0))
        self.header.content = _header(status, recording, driver)

    def show_status(self, status: ServerStatus | None, tracking: Tracking | None,
                    viewer: Mapping[str, float]) -> None:
        self.status.content = status_markdown(status, tracking, viewer)

    def show_hand(self, forces: np.ndarray | None, duty: np.ndarray | None) -> None:
        self.hand.content = hand_html(forces, duty, self._config.force_full_scale_n)

    def add_forces(self, t_s: float, forces: np.ndarray, now_s: float) -> None:
        """Append one state's fingertip forces at time t_s (source clock, s); re-send the plot at <= 10 Hz."""
        if self._forces and t_s < self._forces[-1][0]:
            self._forces.clear()  # time went back (a seek): start the plot over
        self._forces.append((t_s, np.asarray(forces, dtype=float)))
        while self._forces and self._forces[0][0] < t_s - self._config.force_window_s:
            self._forces.popleft()
        if now_s < self._plot_next or len(self._forces) < 2:
            return
        self._plot_next = now_s + 1.0 / _PLOT_HZ
        t = np.array([x for x, _ in self._forces]) - t_s
        f = np.array([v for _, v in self._forces])
        self.force_plot.data = (t,) + tuple(f[:, i] for i in range(f.shape[1]))

    def show_camera(self, frame: CameraFrameMsg, order: Callable[[str], int]) -> None:
        handle = self.cameras.get(frame.camera)
        if handle is None:
            with self._camera_tab:
                handle = self.cameras[frame.camera] = self._server.gui.add_image(
                    np.zeros((frame.height, frame.width, 3), dtype=np.uint8), label=frame.camera,
                    format="jpeg", order=order(frame.camera))
            self._no_camera.visible = False
        set_jpeg(handle, frame.jpeg)
        self.camera_frames[frame.camera] = self.camera_frames.get(frame.camera, 0) + 1

    def show_playback(self, playback: Playback) -> None:
        if self.timeline is None or self.position is None or self.play_button is None:
            return
        pos, playing = playback.position_s, playback.playing
        self._local.moving = True
        try:
            self.timeline.value = min(round(pos, 2), self.timeline.max)  # type: ignore[misc]
        finally:
            self._local.moving = False
        if self.play_button.label != ("Pause" if playing else "Play"):
            self.play_button.label = "Pause" if playing else "Play"
            self.play_button.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY
        self.position.content = (f"{pos:.2f} / {playback.duration_s:.2f} s at {playback.speed:g}x"
                                 f"{' (playing)' if playing else ' (paused)'}")
