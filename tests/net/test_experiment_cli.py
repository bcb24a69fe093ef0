"""``telecath experiment transmission`` runs with small counts and writes its table, JSON and chart."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import cv2
import pytest

from app.cli import main


def _main_in_thread(argv: list[str]) -> int:
    # run_experiment uses asyncio.run: keep it off a thread where Playwright may have a loop running
    out: list[int] = []
    t = threading.Thread(target=lambda: out.append(main(argv)))
    t.start()
    t.join()
    return out[0]


@pytest.mark.parametrize("source", ["sim", "synthetic"])
def test_small_experiment_writes_table_json_and_chart(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], source: str
) -> None:
    argv = ["experiment", "transmission", "--frames", "4", "--runs", "2", "--preset", "same-building"]
    rc = _main_in_thread([*argv, "--source", source, "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "images total s" in out and "bytes/frame" in out
    result = json.loads((tmp_path / "transmission.json").read_text())
    assert result["source"] == source and result["runs_count"] == 2 and len(result["runs"]) == 2
    for mode in ("images", "coordinates"):
        assert result[mode]["bytes_per_frame"] > 0
        assert len(result[mode]["total_ms_per_run"]) == 2
        assert all(len(r[mode]["per_frame_ms"]) == 4 for r in result["runs"])
    assert result["images"]["bytes_per_frame"] > 20 * result["coordinates"]["bytes_per_frame"]
    assert result["runs"][0]["coordinates"]["extract_ms_total"] > 0  # extraction is counted
    for r in result["runs"]:  # each side counts its own compute: the images' encoding too
        im = r["images"]
        assert im["encode_ms_total"] > 0
        assert abs(im["total_ms"] - im["encode_ms_total"] - im["transmit_ms_total"]) < 1e-6
    if source == "sim":  # the 3D shape goes in its own mode, with the stereo step counted, and its own ratio
        c3 = result["coordinates_3d"]
        assert len(c3["ratio_time_per_run"]) == 2 and c3["frames_without_shape"] >= 0
        for r in result["runs"]:
            d = r["coordinates_3d"]
            assert d["stereo_ms_total"] > 0 and len(d["per_frame_ms"]) == 4 - d["frames_without_shape"]
            assert r["ratio_time_3d"] == pytest.approx(d["images_total_ms_same_frames"] / d["total_ms"])
        assert c3["bytes_per_frame"] > result["coordinates"]["bytes_per_frame"] + 100  # the shape is in it
    else:  # synthetic frames have no stereo pair: no 3D figures at all, not 2D ones under a 3D label
        assert "coordinates_3d" not in result and "bytes_ratio_3d" not in result
    png = cv2.imread(str(tmp_path / "transmission.png"))
    assert png is not None and png.shape[0] > 100 and (png < 250).any()


def test_bad_arguments_exit_with_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert _main_in_thread(["experiment", "transmission", "--frames", "0"]) == 2
    assert "--frames must be in" in capsys.readouterr().err
    assert _main_in_thread(["experiment", "transmission", "--preset", "moon"]) == 2
    assert "unknown link preset" in capsys.readouterr().err
