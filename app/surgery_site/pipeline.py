"""Per-frame processing at the surgery site: frame in, telemetry out (paper Fig. 2, surgery side).

2D tracking on the ``"front"`` image (section II.A), optional stereo shape reconstruction on ``"left"`` and
``"right"`` (section II.B), then one :class:`~app.protocol.telemetry.Telemetry` with the VELOCITY, FORCE,
MANIP and STAGES sections (TIP3D and SHAPE when the stereo step found the catheter; STAGES' ``t_3d_done_ns``
equals ``t_processed_ns`` on frames without a stereo step). With ``stereo_every=N`` the stereo step runs on
every Nth frame only (frame ids divisible by N), for machines that cannot reconstruct at the full frame rate.
A tip the tracker places outside the tracked image (``[0, w) x [0, h)``, the hello's ``image_size``) is sent as
lost, as docs/protocol.md promises clients, and counted in ``out_of_frame``.
Pure given its parts and a clock: the caller passes ``clock_ns`` (the adapter
passes ``time.monotonic_ns``; tests pass a fake), so stage timestamps are testable.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from app.errors import TrackingError
from app.interfaces import Frame, ManipulatorState, ShapeReconstructor, Tracker
from app.protocol.telemetry import Manip, Stages, Telemetry, quantise_shape

__all__ = ["CommandRecord", "Pipeline"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class CommandRecord:
    """The last command the manipulator applied: its sequence number, when it arrived (the time the watchdog's
    window runs from) and when it was applied (surgery clock, ns)."""

    seq: int = 0
    t_applied_ns: int = 0
    t_arrived_ns: int = 0


class Pipeline:
    """Turns frames into telemetry. Call :meth:`process` once per frame, in capture order, from one thread."""

    def __init__(
        self,
        tracker: Tracker,
        reconstructor: ShapeReconstructor | None = None,
        *,
        clock_ns: Callable[[], int],
        camera: str = "front",
        mm_per_px: float | None = None,
        shape_quantum_mm: float = 0.05,
        stereo_every: int = 1,
    ) -> None:
        self.tracker = tracker
        self.reconstructor = reconstructor
        self.clock_ns = clock_ns
        self.camera = camera
        self.mm_per_px = mm_per_px
        self.shape_quantum_mm = shape_quantum_mm
        self.stereo_every = max(1, int(stereo_every))
        self.errors = 0
        self.out_of_frame = 0  # tips the tracker placed outside the image, sent as lost

    def process(self, frame: Frame, manip: ManipulatorState | None, last: CommandRecord) -> Telemetry:
        """Track (and reconstruct) one frame. ``t_sent_ns`` is left 0: the sender stamps it per socket."""
        image = frame.images.get(self.camera)
        if image is None:
            raise TrackingError(f"frame {frame.frame_id} has no {self.camera!r} image (has {sorted(frame.images)})")
        obs = self.tracker.track(image, frame.t_capture_ns)
        t_processed = self.clock_ns()
        tip_px = obs.tip_px
        if tip_px is not None and not (0 <= tip_px[0] < image.shape[1] and 0 <= tip_px[1] < image.shape[0]):
            self.out_of_frame += 1
            tip_px = None
        tip_mm = shape = None
        t_3d = t_processed
        stereo_due = frame.frame_id % self.stereo_every == 0
        if self.reconstructor is not None and stereo_due and "left" in frame.images and "right" in frame.images:
            try:
                s3 = self.reconstructor.reconstruct(frame.images["left"], frame.images["right"])
            except TrackingError as exc:  # a bad stereo frame costs the 3D part of this frame only
                self.errors += 1
                log.debug("3D reconstruction failed on frame %d: %s", frame.frame_id, exc)
                s3 = None
            t_3d = self.clock_ns()
            if s3 is not None:
                tip_mm = tuple(float(v) for v in s3.tip_mm)
                if len(s3.points_mm):
                    shape = quantise_shape(s3.points_mm, self.shape_quantum_mm)
        speed_mm_s = obs.speed_mm_s
        if speed_mm_s is None and self.mm_per_px is not None:
            speed_mm_s = obs.speed_px_s * self.mm_per_px
        return Telemetry(
            frame_id=frame.frame_id & 0xFFFFFFFF,
            t_capture_ns=frame.t_capture_ns,
            t_processed_ns=t_processed,
            t_sent_ns=0,
            tip_px=tip_px,
            speed_px_s=obs.speed_px_s,
            moving=obs.moving and tip_px is not None,
            velocity_px_s=obs.velocity_px_s,
            speed_mm_s=speed_mm_s,
            force_n=manip.force_n if manip is not None else None,
            tip_mm=tip_mm,  # type: ignore[arg-type]
            shape=shape,
            stages=Stages(t_3d_done_ns=t_3d),
            manip=(
                Manip(
                    depth_mm=manip.depth_mm,
                    rotation_deg=manip.rotation_deg,
                    last_command_seq=last.seq,
                    t_last_command_applied_ns=last.t_applied_ns,
                )
                if manip is not None
                else None
            ),
        )
