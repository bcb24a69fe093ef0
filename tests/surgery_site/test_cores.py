"""Pure parts of the surgery site: watchdog, simple world (limits, kinematics), detector vs ground truth,
pipeline with a fake clock, settings, the capture thread's single hand-over."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import ConfigError, DeviceError, SafetyError, TrackingError
from app.interfaces import Frame, FrameSource, Manipulator, ManipulatorLimits, Shape3D, TipObservation, Tracker
from app.safety.watchdog import Watchdog
from app.speed_ramp import ramp
from app.surgery_site.capture_loop import CaptureLoop
from app.surgery_site.pipeline import CommandRecord, Pipeline
from app.surgery_site.settings import SurgerySettings
from app.surgery_site.simple_world import SimpleWorld
from app.surgery_site.world import make_world
from app.vision.dark_tip import DarkTipDetector

MS = 1_000_000
S = 1_000_000_000
TOKEN = "test-link-token-0123456789"


def test_watchdog_fires_once_only_while_moving() -> None:
    w = Watchdog(100)
    assert w.check(0, moving=False) is None
    w.feed(0)
    assert w.check(99 * MS, moving=True) is None
    reason = w.check(100 * MS, moving=True)
    assert reason is not None and "no command for 100 ms" in reason
    assert w.check(500 * MS, moving=True) is None  # once per quiet spell
    w.feed(600 * MS)
    assert w.check(800 * MS, moving=False) is None  # idle: never fires
    assert w.check(800 * MS, moving=True) is not None
    assert w.fired_count == 2
    assert Watchdog(50).check(0, moving=True) is not None  # moving with no command ever: stop


def test_watchdog_window_shrinks_with_speed_to_keep_the_coasting_budget() -> None:
    w = Watchdog(100, coast_budget_mm=0.8)
    assert [w.window_ns(v) for v in (0.0, 3.0, 8.0, -10.0, 20.0)] == [100 * MS, 100 * MS, 100 * MS, 80 * MS, 40 * MS]
    assert Watchdog(100).window_ns(20.0) == 100 * MS  # no budget: the fixed window
    assert w.deadline_ns(10.0) is None  # never fed
    w.feed(1000 * MS)
    assert w.deadline_ns(10.0) == 1080 * MS and w.deadline_ns(3.0) == 1100 * MS
    assert w.check(1079 * MS, moving=True, speed_mm_s=10.0) is None
    reason = w.check(1080 * MS, moving=True, speed_mm_s=10.0)
    assert reason is not None and "no command for 80 ms" in reason and "limit 80 ms" in reason
    w.feed(2000 * MS)
    assert w.check(2090 * MS, moving=True, speed_mm_s=3.0) is None  # training speed: still the 100 ms window
    with pytest.raises(ValueError, match="coast_budget_mm"):
        Watchdog(100, coast_budget_mm=0.0)


speeds = st.floats(-20.0, 20.0)
steps = st.floats(0.0, 0.3)


@settings(max_examples=300, deadline=None)
@given(speeds, speeds, steps, steps)
def test_ramp_speeds_up_at_the_acceleration_limit_and_brakes_at_the_stop_deceleration(
    v: float, target: float, dt1: float, dt2: float
) -> None:
    a, d = 100.0, 1000.0
    v1, x1 = ramp(v, target, a, d, dt1)
    assert abs(v1) - abs(v) <= a * dt1 + 1e-9  # speeding up: never faster than the acceleration limit
    assert abs(v1 - v) <= d * dt1 + 1e-9  # any change: never harder than the stop deceleration
    assert min(v, target) - 1e-9 <= v1 <= max(v, target) + 1e-9  # no overshoot
    assert abs(x1) <= max(abs(v), abs(target)) * dt1 + 1e-9
    # exact: two steps cover what one step of the sum covers (so the distance does not depend on the tick)
    v2, x2 = ramp(v1, target, a, d, dt2)
    v12, x12 = ramp(v, target, a, d, dt1 + dt2)
    assert v2 == pytest.approx(v12, abs=1e-6) and x1 + x2 == pytest.approx(x12, abs=1e-6)


def test_ramp_stops_from_10_mm_s_in_10_ms_over_0_05_mm() -> None:
    assert ramp(10.0, 0.0, 100.0, 1000.0, 0.005) == pytest.approx((5.0, 0.0375))
    assert ramp(10.0, 0.0, 100.0, 1000.0, 0.5) == pytest.approx((0.0, 0.05))  # v²/2d, then at rest
    assert ramp(-10.0, 0.0, 100.0, 1000.0, 0.5) == pytest.approx((0.0, -0.05))
    assert ramp(0.0, 10.0, 100.0, 1000.0, 0.1) == pytest.approx((10.0, 0.5))  # speeding up: 100 mm/s²
    assert ramp(10.0, 5.0, 100.0, 1000.0, 0.1) == pytest.approx((5.0, 0.5125))  # slower: brakes in 5 ms


def test_world_implements_both_interfaces() -> None:
    world = SimpleWorld(now_ns=0)
    assert isinstance(world, FrameSource) and isinstance(world, Manipulator)
    f = world.grab(0)
    assert f.images["front"].shape == (480, 640) and f.images["front"].dtype == np.uint8
    assert world.reference_image("front").shape == (480, 640)
    assert world.truth()["frame_id"] == 1
    with pytest.raises(DeviceError):
        world.reference_image("left")


def test_world_refuses_out_of_range_commands() -> None:
    world = SimpleWorld(limits=ManipulatorLimits(max_insert_mm_s=10, max_rotate_deg_s=90), now_ns=0)
    for ins, rot in ((10.5, 0), (-11, 0), (0, 91), (float("nan"), 0), (0, float("inf"))):
        with pytest.raises(SafetyError):
            world.command(ins, rot, 0)
    world.command(10, -90, 0)  # at the limit is fine


def test_world_respects_acceleration_and_only_moves_under_command() -> None:
    lim = ManipulatorLimits(max_insert_mm_s=20, max_insert_accel_mm_s2=100)
    world = SimpleWorld(limits=lim, now_ns=0, start_depth_mm=20)
    assert world.update(10 * S).depth_mm == 20  # no command: no motion
    world.command(20, 0, 10 * S)
    st = world.update(10 * S + 100 * MS)
    assert st.insert_mm_s == pytest.approx(10.0)  # 100 mm/s² for 0.1 s
    st = world.update(11 * S)
    assert st.insert_mm_s == pytest.approx(20.0)
    # depth = 20 + ramp (0.2 s, 2 mm) + 0.8 s at 20 mm/s = 38 mm
    assert st.depth_mm == pytest.approx(38.0, abs=1e-6)
    world.stop("test", 11 * S)
    # stopping brakes at max_stop_decel_mm_s2 (1000 mm/s²): 20 mm/s in 20 ms over 0.2 mm
    assert world.update(11 * S + 19 * MS).insert_mm_s > 0
    st = world.update(11 * S + 20 * MS)
    assert st.insert_mm_s == 0 and st.stopped_reason == "test" and st.depth_mm == pytest.approx(38.2, abs=1e-6)


def test_world_clamps_at_the_end_of_the_vessel() -> None:
    world = SimpleWorld(now_ns=0)
    world.command(20, 0, 0)
    st = world.update(60 * S)
    assert st.depth_mm == world.limits.max_depth_mm and st.insert_mm_s == 0
    assert st.force_n is not None and st.force_n > 0.4  # pushing against the end


@pytest.fixture
def moving_frames() -> Iterator[tuple[SimpleWorld, list]]:
    world = SimpleWorld(now_ns=0)
    world.command(15, 0, 0)
    yield world, [world.grab(i * S // 30) for i in range(1, 200)]


def test_detector_tracks_tip_within_a_pixel_of_truth(moving_frames: tuple[SimpleWorld, list]) -> None:
    world, frames = moving_frames
    det = DarkTipDetector(mm_per_px=world.mm_per_px)
    assert isinstance(det, Tracker)
    errs, speeds = [], []
    for f in frames:
        obs = det.track(f.images["front"], f.t_capture_ns)
        assert obs.tip_px is not None
        errs.append(np.hypot(obs.tip_px[0] - f.truth["tip_px"][0], obs.tip_px[1] - f.truth["tip_px"][1]))
        speeds.append(obs.speed_mm_s)
    assert max(errs) < 1.0, f"worst tip error {max(errs):.2f} px"
    assert np.median(speeds[-100:]) == pytest.approx(15.0, rel=0.1)  # true speed 15 mm/s, along the axis
    assert all(obs > 0 for obs in speeds[-100:])


def test_detector_reports_lost_tip_and_bad_input() -> None:
    det = DarkTipDetector()
    blank = np.full((480, 640), 150, np.uint8)
    assert det.track(blank, 0).tip_px is None
    assert det.track(blank, 1).lost_frames == 2
    with pytest.raises(TrackingError):
        det.track(np.zeros((4, 4), np.float32), 0)  # type: ignore[arg-type]


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000

    def __call__(self) -> int:
        self.t += 7
        return self.t


class LineShape:
    def reconstruct(self, left: np.ndarray, right: np.ndarray) -> Shape3D:
        pts = np.column_stack([np.arange(10.0), np.zeros(10), np.full(10, 300.0)])
        return Shape3D(points_mm=pts, tip_mm=(9.0, 0.0, 300.0))


def test_pipeline_builds_every_section_with_stage_times() -> None:
    world = SimpleWorld(now_ns=0)
    clock = FakeClock()
    p = Pipeline(DarkTipDetector(), LineShape(), clock_ns=clock, mm_per_px=world.mm_per_px)
    f = world.grab(500)
    st = world.update(500)
    t = p.process(f, st, CommandRecord(seq=5, t_applied_ns=400))
    # No stereo images: no 3D, and the 3D stage "ends" when the 2D one does.
    assert t.shape is None and t.tip_mm is None and t.stages.t_3d_done_ns == t.t_processed_ns
    tiny = np.zeros((2, 2), np.uint8)
    f3 = Frame(f.frame_id, f.t_capture_ns, {**f.images, "left": tiny, "right": tiny}, f.truth)
    t3 = p.process(f3, st, CommandRecord(seq=5, t_applied_ns=400))
    assert t3.t_capture_ns == 500 and t3.t_processed_ns < t3.stages.t_3d_done_ns
    assert t3.tip_mm == (9.0, 0.0, 300.0) and t3.shape is not None and len(t3.shape.q) == 10
    assert t3.manip.last_command_seq == 5 and t3.manip.t_last_command_applied_ns == 400
    assert t3.force_n == st.force_n and t3.velocity_px_s is not None and t3.speed_mm_s is not None


class FixedTip:
    """A tracker that reports the tips it is given, in turn (to put one outside the image)."""

    def __init__(self, tips: list[tuple[float, float]]) -> None:
        self.tips = tips

    def track(self, image: np.ndarray, t_capture_ns: int) -> TipObservation:
        return TipObservation(self.tips.pop(0), 1.0, True, (1.0, 0.0))


def test_pipeline_sends_a_tip_outside_the_image_as_lost() -> None:
    """docs/protocol.md: a valid tip lies in [0, w) x [0, h) of the hello's image_size."""
    world = SimpleWorld(now_ns=0)
    f = world.grab(500)
    h, w = f.images["front"].shape[:2]
    tips = [(0.0, 0.0), (w - 0.5, h - 0.5), (float(w), 10.0), (10.0, -0.25), (-1.0, 5.0)]
    p = Pipeline(FixedTip(list(tips)), clock_ns=FakeClock())
    got = [p.process(f, None, CommandRecord()) for _ in tips]
    assert [t.tip_px for t in got] == [tips[0], tips[1], None, None, None]
    assert [t.moving for t in got] == [True, True, False, False, False] and p.out_of_frame == 3


def test_settings_validate_and_read_the_environment() -> None:
    s = SurgerySettings.from_env(
        {"TELECATH_LINK_TOKEN": TOKEN, "TELECATH_WATCHDOG_MS": "250", "TELECATH_SOURCE": "simple"}, port=None, fps=60.0
    )
    assert s.watchdog_ms == 250 and s.fps == 60.0 and s.port == 8700
    for env, kw in (
        ({}, {}),
        ({"TELECATH_LINK_TOKEN": "short"}, {}),
        ({"TELECATH_LINK_TOKEN": TOKEN}, {"source": "webcam"}),
        ({"TELECATH_LINK_TOKEN": TOKEN, "TELECATH_FPS": "fast"}, {}),
        ({"TELECATH_LINK_TOKEN": TOKEN}, {"watchdog_ms": 5}),
    ):
        with pytest.raises(ConfigError):
            SurgerySettings.from_env(env, **kw)
    assert isinstance(make_world(s), SimpleWorld)


def test_capture_loop_hands_each_frame_over_once_on_the_loop() -> None:
    world = SimpleWorld(fps=100, now_ns=0)
    got: list[tuple[int, bool]] = []

    async def main() -> None:
        loop = asyncio.get_running_loop()
        done = asyncio.Event()
        loop_thread = threading.get_ident()

        def deliver(frame_id: int) -> None:
            got.append((frame_id, threading.get_ident() == loop_thread))
            if len(got) == 10:
                done.set()

        cap = CaptureLoop(world, loop, lambda f: (f.frame_id,), deliver)
        cap.start()
        await asyncio.wait_for(done.wait(), 5)
        await asyncio.to_thread(cap.stop)
        assert not cap.alive

    asyncio.run(main())
    assert [g[0] for g in got[:10]] == list(range(1, 11))
    assert all(on_loop for _, on_loop in got)


def test_chart_finds_the_walls_of_a_low_contrast_reference() -> None:
    """An X-ray-like reference (grey levels 166..224) still gives a chart with the vessel's walls."""
    import cv2

    from app.vision.chart import reference_chart_png

    ref = SimpleWorld(now_ns=0).reference_image("front")
    low = (166 + (ref.astype(np.float32) - ref.min()) * (58 / max(1, int(ref.max()) - int(ref.min())))).astype(np.uint8)
    low = cv2.GaussianBlur(low, (7, 7), 2.0)
    edges = cv2.imdecode(np.frombuffer(reference_chart_png(low), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert edges.shape == (480, 640)
    assert (edges > 0).mean() > 0.005, "the chart has (almost) no edges"


def test_default_world_gives_a_chart_with_edges() -> None:
    """Whatever the default source (the simulator), the chart the browsers draw is not empty."""
    import cv2

    from app.surgery_site.server import chart_message

    settings = SurgerySettings(link_token=TOKEN)
    world = make_world(settings)
    try:
        chart = chart_message(np.asarray(world.reference_image("front")))
    finally:
        world.close()
    import base64

    edges = cv2.imdecode(np.frombuffer(base64.b64decode(chart.png_b64), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert (edges > 0).mean() > 0.003, f"the {settings.source} world's chart is (almost) empty"


@pytest.mark.parametrize(
    ("mode", "order"),
    [("coordinates", ["telemetry"]), ("images", ["images", "telemetry"]), ("both", ["telemetry", "images"])],
)
def test_capture_results_in_each_feedback_mode(mode: str, order: list[str]) -> None:
    """Images only (the paper's baseline) are encoded and handed over before the tracking, so they never wait
    for it; with both, the coordinates go first; with coordinates, no JPEG is encoded at all."""
    from app.protocol.image_frame import decode_image_frame
    from app.surgery_site.server import SurgerySite
    from app.surgery_site.world import make_tracker

    clock = iter(range(10**9, 10**10, MS))  # every reading 1 ms after the last one
    settings = SurgerySettings(link_token=TOKEN, source="simple", tracker="paper")
    world = SimpleWorld(limits=settings.limits, fps=30.0, now_ns=0)
    site = SurgerySite(settings, world, make_tracker(settings, world), None, lambda: next(clock))
    site.feedback_mode = mode  # type: ignore[assignment]
    site.telemetry_clients = 1
    items = list(site._process(world.grab(10**9)))
    assert ["telemetry" if i.telemetry is not None else "images" for i in items] == order
    tel = next(i.telemetry for i in items if i.telemetry is not None)
    images = [decode_image_frame(b) for i in items for b in i.images]
    assert len(images) == (0 if mode == "coordinates" else 1)
    for img in images:
        assert img.frame_id == tel.frame_id
        if mode == "images":
            assert img.t_encoded_ns < tel.t_processed_ns  # encoded before the tracker ran
        else:
            assert img.t_encoded_ns > tel.t_processed_ns
