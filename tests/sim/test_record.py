"""``telecath sim record`` makes a usable data set, and the real-camera source replays its videos."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main
from app.errors import DeviceError, InputFileError
from app.interfaces import FrameSource
from app.sim.phantom import load_phantom
from app.sim.record import Command, read_script, record, tour_script
from app.surgery_site.capture import VideoCaptureSource, parse_capture_spec


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec")
    script = out / "cmds.jsonl"
    script.write_text(
        '{"t": 0, "insert_mm_s": 15, "rotate_deg_s": 0}\n'
        "# comments and blank lines are fine\n\n"
        '{"t": 0.5, "insert_mm_s": 50, "rotate_deg_s": 0}\n'  # beyond the limit: refused, run goes on
        '{"t": 0.6, "insert_mm_s": 5, "rotate_deg_s": 90}\n'
    )
    code = main(
        [
            "sim",
            "record",
            "--seconds",
            "1",
            "--out",
            str(out / "d"),
            "--script",
            str(script),
            "--cameras",
            "front,left",
            "--seed",
            "3",
            "--bubbles",
            "1",
            "--png",
        ]
    )
    assert code == 0
    return out / "d"


def test_record_writes_frames_videos_truth_calibration_and_phantom(dataset: Path) -> None:
    meta = json.loads((dataset / "meta.json").read_text())
    assert meta["frames"] == 30 and meta["cameras"] == ["front", "left"] and meta["refused_commands"] == 1
    lines = (dataset / "truth.jsonl").read_text().splitlines()
    assert len(lines) == 30
    first, last = json.loads(lines[0]), json.loads(lines[-1])
    assert last["tip_depth_mm"] > first["tip_depth_mm"] + 5
    assert set(last["cameras"]) == {"front", "left"} and len(last["cameras"]["left"]["tip_px"]) == 2
    assert len(last["shape_world_mm"]) == len(last["cameras"]["front"]["shape_px"])
    for name in ("front", "left"):
        assert len(list((dataset / name).glob("*.png"))) == 30
        cap = cv2.VideoCapture(str(dataset / f"{name}.avi"))
        n = 0
        while True:
            ok, img = cap.read()
            if not ok:
                break
            assert img.shape == (480, 640, 3)
            n += 1
        cap.release()
        assert n == 30
        fs = cv2.FileStorage(str(dataset / "calib" / f"{name}.yaml"), cv2.FILE_STORAGE_READ)
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        assert int(fs.getNode("image_width").real()) == 640
        fs.release()
        assert np.allclose(K.reshape(-1), meta["camera_models"][name]["K"])
        assert dist.size == 5
    assert load_phantom(dataset / "phantom.json").branch_names[0] == "descending_aorta"
    assert load_phantom(dataset / "phantom.stl").mesh is not None  # watertight, else PhantomError


def test_same_seed_same_data(tmp_path: Path) -> None:
    script = [Command(0.0, 10.0, 45.0)]
    a = record(tmp_path / "a", 0.2, script, seed=5, cameras=("front",), video=False, png=True)
    b = record(tmp_path / "b", 0.2, script, seed=5, cameras=("front",), video=False, png=True)
    assert a["frames"] == b["frames"] == 6
    assert (tmp_path / "a" / "truth.jsonl").read_bytes() == (tmp_path / "b" / "truth.jsonl").read_bytes()
    for k in range(1, 7):
        assert (tmp_path / "a/front" / f"{k:06d}.png").read_bytes() == (
            tmp_path / "b/front" / f"{k:06d}.png"
        ).read_bytes()


def test_default_record_shows_progress_and_writes_no_pngs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """By default: videos and truth, no PNG folders (they cost ~3x the rest); a progress bar (forced here, as
    stderr is not a terminal) counts every frame; the summary says how fast it went against real time."""
    out = tmp_path / "d"
    assert main(["sim", "record", "--seconds", "0.5", "--out", str(out), "--cameras", "front", "--progress"]) == 0
    captured = capsys.readouterr()
    assert (out / "front.avi").is_file() and not (out / "front").exists()
    assert len((out / "truth.jsonl").read_text().splitlines()) == 15
    assert "sim record" in captured.err and "15/15" in captured.err
    assert re.search(r"wrote 15 frames x 1 cameras \(front\) to \S+ in [\d.]+ s \([\d.]+x real time\)", captured.out)


def test_video_source_replays_the_recording(dataset: Path) -> None:
    src = VideoCaptureSource({"front": str(dataset / "front.avi"), "left": str(dataset / "left.avi")}, realtime=False)
    assert isinstance(src, FrameSource)
    assert src.camera_names == ("front", "left") and src.fps == pytest.approx(30.0)
    stamps = []
    for k in range(1, 31):
        frame = src.grab(0)
        stamps.append(frame.t_capture_ns)
        png = cv2.imread(str(dataset / "front" / f"{k:06d}.png"))
        assert np.abs(frame.images["front"].astype(int) - png.astype(int)).mean() < 3.0  # MJPG is lossy
        assert frame.truth is None
    assert stamps == sorted(stamps)
    with pytest.raises(DeviceError, match="ended"):
        src.grab(0)
    src.close()
    looping = VideoCaptureSource(str(dataset / "front.avi"), realtime=False, loop=True)
    for _ in range(40):
        assert looping.grab(0).images["front"].shape == (480, 640, 3)
    looping.close()


def test_capture_bad_inputs_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="device index 97"):
        VideoCaptureSource(97)
    with pytest.raises(DeviceError, match="does not exist"):
        VideoCaptureSource(str(tmp_path / "nope.avi"))
    junk = tmp_path / "junk.avi"
    junk.write_bytes(np.random.default_rng(0).integers(0, 255, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(DeviceError, match="cannot read video"):
        VideoCaptureSource(str(junk))
    assert parse_capture_spec("0") == {"front": 0}
    assert parse_capture_spec("left=0,right=rec/right.avi") == {"left": 0, "right": "rec/right.avi"}


def test_bad_script_and_bad_flags_exit_with_a_clear_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"t": 0, "insert_mm_s": 1}\n{"insert_mm_s": 2}\n')
    with pytest.raises(InputFileError, match=r"bad.jsonl:2"):
        read_script(bad)
    assert main(["sim", "record", "--seconds", "1", "--out", str(tmp_path / "o"), "--script", str(bad)]) == 2
    assert "bad.jsonl:2" in capsys.readouterr().err
    assert main(["sim", "record", "--seconds", "1", "--out", str(tmp_path / "o"), "--cameras", "top"]) == 2
    assert "unknown camera" in capsys.readouterr().err


@pytest.mark.parametrize("branch", ["left_subclavian", "left_common_carotid", "brachiocephalic", "aortic_arch"])
def test_tour_script_drives_into_each_branch(branch: str) -> None:
    """Insert + rotate commands only, as in the demo, reach every branch."""
    from app.sim.catheter import Catheter, SimManipulator
    from app.sim.phantom import default_phantom

    tree = default_phantom()
    cmds = tour_script(tree, branch)
    m = SimManipulator(Catheter(tree, depth_mm=40.0))
    pending, t = list(cmds), 0
    while t < (cmds[-1].t_s + 1.0) * 1e9:
        while pending and pending[0].t_s * 1e9 <= t:
            c = pending.pop(0)
            m.command(c.insert_mm_s, c.rotate_deg_s, t)
        t += 20_000_000
        s = m.update(t)
    assert s.extra["branch"] == branch and s.extra["dead_end"]
    assert s.stopped_reason is None  # stopped by the script before the force limit
