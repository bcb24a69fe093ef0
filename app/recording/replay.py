"""A recorded session played back in the 3D view (issue 9, "Recording and replay": the chart AND the 3D view at
0.25x-4x with a timeline).

:class:`SceneReplay` loads one session of a recording (``app/recording/recorder.py``: the ``hello`` event with
the camera models and the phantom name, and every relayed telemetry frame with its operation-site time), starts
its OWN :class:`~app.viewer.scene.SceneServer` (own viser port on 127.0.0.1, no Wiimote, no prediction: the ghost
extrapolates by a frame's age, meaningless for old frames) fed through a minimal site context, and a worker
thread hands it the recorded frames at the recorded pace times the chosen speed (:mod:`app.scene.replay_clock`).
The viser page gets a "Replay" panel: play/pause, speed, a time slider (seek) and the current time.

A replay stops itself (closing its viser server) when :meth:`SceneReplay.stop` is called or after
``idle_timeout_s`` with no viewer connected, so replays opened from the web page never leak.
:class:`ReplayRegistry` keeps at most ``max_alive`` of them (newest wins; the oldest is stopped).

Seeking rebuilds the drawn tip path from the recording up to the new position (own mapper, same 0.5 mm
thinning as the live scene), so a backward seek does not leave the future path on screen.
"""

from __future__ import annotations

import asyncio
import logging
import math
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from app.errors import CalibrationError, ConfigError, InputFileError, PhantomError, ProtocolError, SafetyError
from app.protocol.messages import CommandMsg, HelloMsg, StopMsg
from app.protocol.telemetry import Telemetry, decode_telemetry
from app.scene.mapping import TelemetryMapper, camera_infos
from app.scene.replay_clock import SPEEDS, ReplayClock, frames_due
from app.scene.text import markdown_literal
from app.viewer.scene import SceneServer, SceneSettings

__all__ = ["NoSceneData", "RecordedSession", "ReplayRegistry", "ReplaySettings", "SceneReplay", "load_recording"]

log = logging.getLogger("telecath.scene.replay")
_SPEED_LABELS = tuple(f"{s:g}x" for s in SPEEDS)


class NoSceneData(InputFileError):
    """The session was recorded without a hello (no camera models, no phantom): nothing to rebuild in 3D."""


@dataclass(frozen=True, slots=True, eq=False)
class RecordedSession:
    """One session's 3D material: its hello and its decodable frames, ``times_ns`` from the first frame."""

    session_id: str
    name: str
    hello: HelloMsg
    times_ns: tuple[int, ...]
    frames: tuple[Telemetry, ...]
    delays_ms: tuple[float | None, ...]  # the capture-to-browser delay recorded with each frame
    skipped: int  # recorded frames that did not decode (logged and left out)

    @property
    def duration_ns(self) -> int:
        return self.times_ns[-1] if self.times_ns else 0


def load_recording(path: str | Path, session_id: str) -> RecordedSession:
    """Read a session for replay. Raises :class:`InputFileError` (no recording / no such session) or
    :class:`NoSceneData` (no usable hello)."""
    from app.recording.recorder import open_recording

    db = open_recording(path)
    try:
        row = db.execute("SELECT name FROM sessions WHERE session_id = ?", (session_id,)).fetchone()
        if row is None:
            known = ", ".join(r[0] for r in db.execute("SELECT session_id FROM sessions")) or "none"
            raise InputFileError(f"no session {session_id!r} in this recording (sessions: {known})")
        name = str(row[0])
        hrow = db.execute(
            "SELECT detail FROM events WHERE session_id = ? AND kind = 'hello' ORDER BY t_ns DESC, id DESC LIMIT 1",
            (session_id,),
        ).fetchone()
        if hrow is None:
            raise NoSceneData(
                f"recording has no 3D data: session {session_id!r} was recorded without the surgery site's hello"
                " (camera models, phantom); replay it on the chart instead"
            )
        try:
            hello = HelloMsg.model_validate_json(hrow[0])  # JSON mode: arrays are tuples here
        except (ValueError, ValidationError) as exc:
            raise NoSceneData(
                f"recording has no 3D data: the recorded hello of {session_id!r} is unreadable ({exc})"
            ) from exc
        times: list[int] = []
        frames: list[Telemetry] = []
        delays: list[float | None] = []
        skipped = 0
        t0: int | None = None
        for t_ns, raw, delay_ms in db.execute(
            "SELECT t_ns, raw, delay_ms FROM telemetry WHERE session_id = ? ORDER BY t_ns, id", (session_id,)
        ):
            try:
                frame = decode_telemetry(raw)
            except ProtocolError as exc:
                skipped += 1
                log.warning("replay %s: recorded frame at t_ns=%s skipped: %s", session_id, t_ns, exc)
                continue
            t0 = int(t_ns) if t0 is None else t0
            times.append(int(t_ns) - t0)
            frames.append(frame)
            delays.append(None if delay_ms is None else float(delay_ms))
    finally:
        db.close()
    return RecordedSession(session_id, name, hello, tuple(times), tuple(frames), tuple(delays), skipped)


class _ReplayContext:
    """What the replay's scene sees of an operation site: the recorded hello, no live stream, no commands."""

    def __init__(self, hello: HelloMsg) -> None:
        self._hello = hello

    def subscribe(self, subscriber: Any) -> None:
        pass  # frames come from the replay worker, not from a link

    def unsubscribe(self, subscriber: Any) -> None:
        pass

    async def send_command(self, msg: CommandMsg | StopMsg, *, origin: str) -> None:
        raise SafetyError("a replay cannot move the catheter; join the live session to drive")

    def latest_hello(self) -> HelloMsg:
        return self._hello

    def latest_chart(self) -> None:
        return None


@dataclass(frozen=True, slots=True)
class ReplaySettings:
    host: str = "127.0.0.1"
    port: int = 0  # 0: any free port; read SceneReplay.port
    idle_timeout_s: float = 600.0  # stop after this long without a viewer
    mesh_voxel_mm: float = 1.5
    gui_hz: float = 5.0  # the time readout and slider follow the position this often


class SceneReplay:
    """One recorded session in its own 3D view. ``start()`` / ``stop()`` are blocking (call from a thread, not
    from an event loop); the controls are thread-safe. ``fed`` logs ``(frame_id, position_ns, wall_ns)`` of every
    frame handed to the scene."""

    def __init__(
        self,
        recording: RecordedSession,
        settings: ReplaySettings | None = None,
        *,
        phantom: object | None = None,
        mesh: Any = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.recording = recording
        self.replay_id = secrets.token_urlsafe(9)  # its path on the operation site: /3d/replay/<id>/
        self.settings = settings or ReplaySettings()
        self._now = clock_ns
        self.clock = ReplayClock(recording.duration_ns)
        if phantom is None:
            from app.sim.phantom import phantom_by_name

            try:
                phantom = phantom_by_name(recording.hello.phantom)
            except (PhantomError, InputFileError) as exc:
                raise NoSceneData(
                    f"recording has no 3D data here: its phantom {recording.hello.phantom!r} cannot be loaded"
                    f" on this machine ({exc})"
                ) from exc
        s = self.settings
        self.scene = SceneServer(
            SceneSettings(
                host=s.host,
                port=s.port,
                mesh_voxel_mm=s.mesh_voxel_mm,
                predict=False,
                # The live "Link and delays" panel would compute ages of old frames against today's clock:
                # it is never refreshed here; the replay writes that panel from the recording instead.
                gui_hz=1e-9,
                label=f"telecath 3D replay: {recording.name}",
            ),
            phantom=phantom,
            mesh=mesh,
            clock_ns=clock_ns,
        )
        self.fed: deque[tuple[int, int, int]] = deque(maxlen=100_000)
        self.gui: dict[str, Any] = {}
        self.stopped = threading.Event()
        self.stop_reason = ""
        self._lock = threading.Lock()
        self._shutdown_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._next = 0  # index of the next frame to hand over
        self._seek_to: int | None = None  # a pending seek (position ns), handled by the worker
        self._last_active_ns = 0
        self._last_gui_ns = 0
        self._shown_playing = False
        self.seeks_done = 0  # seeks the worker has applied (tests wait on it)

    # ------------------------------------------------------------------ lifecycle

    @property
    def port(self) -> int:
        return self.scene.port

    @property
    def url(self) -> str:
        return self.scene.url

    def start(self) -> None:
        try:
            asyncio.run(self.scene.start(_ReplayContext(self.recording.hello)))
            self._build_gui()
        except BaseException:
            self._shutdown("failed to start")  # never leave a half-started viser server behind
            raise
        self._last_active_ns = self._now()
        self._worker = threading.Thread(target=self._run, name="telecath-replay3d", daemon=True)
        self._worker.start()
        log.info("replay %s: 3D view on %s", self.recording.session_id, self.url)

    def stop(self, reason: str = "stopped") -> None:
        """Stop the worker and close the viser server (idempotent)."""
        self._stop.set()
        self._wake.set()
        w = self._worker
        if w is not None and w is not threading.current_thread():
            w.join(5.0)
        self._shutdown(reason)

    def _shutdown(self, reason: str) -> None:
        with self._shutdown_lock:
            if self.stopped.is_set():
                return
            self.stop_reason = reason
            try:
                asyncio.run(self.scene.stop())
            except Exception:
                log.exception("replay %s: scene stop failed", self.recording.session_id)
            self.stopped.set()
            log.info("replay %s: %s", self.recording.session_id, reason)

    # ------------------------------------------------------------------ controls (any thread)

    def play(self) -> None:
        self._control(lambda now: self.clock.play(now))

    def pause(self) -> None:
        self._control(lambda now: self.clock.pause(now))

    def set_speed(self, speed: float) -> None:
        """Raises ConfigError unless ``speed`` is one of :data:`~app.scene.replay_clock.SPEEDS`."""
        self._control(lambda now: self.clock.set_speed(speed, now))

    def seek(self, position_s: float) -> None:
        """Jump to ``position_s`` seconds from the first frame (clamped). Raises ConfigError if not finite."""
        if not math.isfinite(position_s):
            raise ConfigError(f"seek position must be a finite number of seconds, got {position_s!r}")
        pos = round(position_s * 1e9)

        def do(now: int) -> None:
            self.clock.seek(pos, now)
            self._seek_to = self.clock.position(now)

        self._control(do)

    def position_s(self) -> float:
        with self._lock:
            return self.clock.position(self._now()) / 1e9

    def _control(self, change: Callable[[int], None]) -> None:
        now = self._now()
        with self._lock:
            was_ended = self.clock.ended(now)
            change(now)
            if was_ended and self.clock.playing and self.clock.position(now) == 0:
                self._seek_to = 0  # play at the end restarts: the path starts afresh
            self._last_active_ns = now
        self._wake.set()

    # ------------------------------------------------------------------ GUI (viser panel)

    def _build_gui(self) -> None:
        server = self.scene.server
        rec = self.recording
        duration_s = rec.duration_ns / 1e9
        with server.gui.add_folder("Replay", order=-100):
            # The name is the instructor's text: escaped, since viser's Markdown renders raw HTML (item 6).
            server.gui.add_markdown(f"**{markdown_literal(rec.name)}** · {len(rec.frames)} frames · {duration_s:.1f} s")
            play = server.gui.add_button("Play")
            speed = server.gui.add_dropdown("Speed", options=_SPEED_LABELS, initial_value="1x")
            slider = server.gui.add_slider("Time (s)", min=0.0, max=max(duration_s, 0.01), step=0.05, initial_value=0.0)
            readout = server.gui.add_text("Position", initial_value=self._readout(0), disabled=True)
        self.gui = {"play": play, "speed": speed, "slider": slider, "readout": readout}
        self.scene.gui["status"].content = "**Replay** of a recorded session: delay and force as recorded"

        def toggle(_event: Any) -> None:
            if self.clock.playing:
                self.pause()
            else:
                self.play()

        def pick_speed(event: Any) -> None:
            if event.client is None:  # assignments from the server (our readback) carry no client
                return
            try:
                self.set_speed(float(str(speed.value).rstrip("x")))
            except (ValueError, ConfigError) as exc:  # a client can send any string: refuse, keep playing
                log.warning("replay %s: speed %r refused: %s", rec.session_id, speed.value, exc)
                speed.value = f"{self.clock.speed:g}x"

        def move(event: Any) -> None:
            if event.client is None:
                return
            try:
                self.seek(float(slider.value))
            except (ValueError, ConfigError) as exc:
                log.warning("replay %s: seek to %r refused: %s", rec.session_id, slider.value, exc)

        play.on_click(toggle)
        speed.on_update(pick_speed)
        slider.on_update(move)

    def _readout(self, pos_ns: int) -> str:
        return f"{pos_ns / 1e9:.1f} / {self.recording.duration_ns / 1e9:.1f} s"

    def _update_gui(self, pos_ns: int, playing: bool) -> None:
        g = self.gui
        g["readout"].value = self._readout(pos_ns)
        g["slider"].value = round(pos_ns / 1e9, 2)
        g["play"].label = "Pause" if playing else "Play"
        g["speed"].value = f"{self.clock.speed:g}x"  # speeds set through the API show too
        i = frames_due(self.recording.times_ns, pos_ns) - 1
        if i >= 0:
            frame, delay = self.recording.frames[i], self.recording.delays_ms[i]
            sg = self.scene.gui
            text = (
                f"**Replay** frame {frame.frame_id} · delay as recorded "
                f"{'–' if delay is None else f'{delay:.1f} ms'} · force "
                f"{'–' if frame.force_n is None else f'{frame.force_n:.2f} N'}"
            )
            # The bar first: once the status line names a frame, the bar already shows that frame's force.
            force = frame.force_n or 0.0
            sg["force"].value = float(np.clip(force / max(self.scene.limits.max_force_n, 1e-6) * 100, 0, 100))
            if sg["status"].content != text:
                sg["status"].content = text

    # ------------------------------------------------------------------ worker thread

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._wake.clear()
                wait_s = self._step()
                if wait_s is None:
                    self._shutdown(f"idle: no viewer for {self.settings.idle_timeout_s:.0f} s")
                    return
                self._wake.wait(wait_s)
        except Exception:
            log.exception("replay %s: worker failed", self.recording.session_id)
            self._shutdown("worker failed")

    def _step(self) -> float | None:
        """Hand over the frames now due; returns how long to wait, or None when idle for too long."""
        rec, sc = self.recording, self.scene
        now = self._now()
        with self._lock:
            pos = self.clock.position(now)
            due = frames_due(rec.times_ns, pos)
            seek, self._seek_to = self._seek_to, None
            self.clock.settle(now)
            playing = self.clock.playing
            until = self.clock.wall_ns_until(rec.times_ns[due], now) if due < len(rec.times_ns) else None
            if sc.server is not None and sc.server.get_clients():
                self._last_active_ns = now
            idle = now - self._last_active_ns > self.settings.idle_timeout_s * 1e9
        if idle:
            return None
        if seek is not None:
            self._rebuild_path(due)
            self._next = max(0, due - 1)  # show the frame at the new position
        for i in range(self._next, due):
            sc.on_telemetry(rec.frames[i], b"")
            self.fed.append((rec.frames[i].frame_id, rec.times_ns[i], now))
        self._next = max(self._next, due)
        if seek is not None:
            self.seeks_done += 1
        changed = seek is not None or playing != self._shown_playing
        if sc.server is not None and (changed or now - self._last_gui_ns >= 1e9 / self.settings.gui_hz):
            self._last_gui_ns, self._shown_playing = now, playing
            self._update_gui(pos, playing)
        wait = 0.25 if until is None else min(0.25, until / 1e9)
        return min(wait, 1.0 / self.settings.gui_hz) if playing else wait

    def _rebuild_path(self, upto: int) -> None:
        """The live scene's tip path as it was at frame ``upto`` (mapped again from the recording)."""
        sc = self.scene
        try:
            cams = camera_infos(self.recording.hello.camera_models)
        except CalibrationError:
            cams = {}
        mapper = TelemetryMapper(cams, sc.tree)
        stride = max(1, upto // 3000)  # bounded work per seek on long sessions
        path: list[np.ndarray] = []
        for i in range(0, upto, stride):
            tip = mapper.map(self.recording.frames[i]).tip
            if tip is not None and (not path or float(np.linalg.norm(path[-1] - tip)) >= 0.5):
                path.append(np.array(tip, dtype=np.float64))
        # SceneServer keeps its path in _path (its worker appends to whichever list is bound): rebinding is
        # atomic, and _view=None stops it holding a pre-seek stereo catheter.
        sc._path = path[-sc.settings.path_max_points :]
        sc._path_dirty = True
        sc._view = None
        sc._last_path_ns = 0  # type: ignore[attr-defined]
        if len(path) < 2:  # the scene draws a path from 2 points on: hide the pre-seek one meanwhile
            sc.nodes["/catheter/path"].visible = False


class ReplayRegistry:
    """The 3D replays an operation site keeps alive: at most ``max_alive`` (newest wins); ``stop_all()`` at
    shutdown."""

    def __init__(self, max_alive: int = 3, settings: ReplaySettings | None = None) -> None:
        self.max_alive = max(1, max_alive)
        self.settings = settings or ReplaySettings()
        self._lock = threading.Lock()
        self._alive: list[SceneReplay] = []

    @property
    def alive(self) -> tuple[SceneReplay, ...]:
        with self._lock:
            self._alive = [r for r in self._alive if not r.stopped.is_set()]
            return tuple(self._alive)

    def get(self, replay_id: str) -> SceneReplay | None:
        """The live replay with this id, or None (unknown or stopped)."""
        return next((r for r in self.alive if r.replay_id == replay_id), None)

    def open(self, path: str | Path, session_id: str) -> SceneReplay:
        """Load and start a replay (blocking, ~1 s for the phantom mesh). Raises like :func:`load_recording`."""
        replay = SceneReplay(load_recording(path, session_id), self.settings)
        replay.start()
        with self._lock:
            self._alive = [r for r in self._alive if not r.stopped.is_set()] + [replay]
            evict = self._alive[: -self.max_alive]
            self._alive = self._alive[-self.max_alive :]
        for r in evict:
            r.stop("replaced by a newer replay")
        return replay

    def stop_all(self) -> None:
        with self._lock:
            alive, self._alive = self._alive, []
        for r in alive:
            r.stop("the operation site stopped")
