"""Trainee metrics on hand-made sessions with known answers."""

from __future__ import annotations

import pytest

from app.sessions.trainee_metrics import MetricSettings, compute_metrics

MS = 1_000_000


def test_known_session() -> None:
    n = 100
    t = [i * 33 * MS for i in range(n)]
    tip = [(float(i), 0.0) for i in range(n)]  # 1 px per frame along x
    speed = [30.0] * n
    force = [0.1] * n
    force[40:45] = [0.9] * 5  # one force event, peak 0.9
    force[70:72] = [1.4, 0.2]  # a second, peak 1.4
    depth = [float(i) for i in range(50)] + [49.0 - 0.5 * i for i in range(1, 11)] + [44.0 + i for i in range(40)]
    delay = [20.0] * n
    delay[10:20] = [150.0] * 10
    m = compute_metrics(
        t, tip, speed, force, depth, delay, targets_px={"left": [(60.0, 30.0), (60.0, 5.0)], "never": [(0.0, 400.0)]}
    )
    assert m.frames == n
    assert m.path_length_px == pytest.approx(99.0)
    assert m.time_to_branch_s["left"] == pytest.approx(50 * 0.033)  # first within 12 px of (60, 5): x = 50
    assert m.time_to_branch_s["never"] is None
    assert m.force_events == 2 and m.peak_force_n == pytest.approx(1.4)
    assert m.retractions == 1
    assert m.time_under_delay_s == pytest.approx(10 * 0.033)
    assert m.insertion_travel_mm == pytest.approx(49 + 5 + 39)


def test_jumps_and_lost_frames_are_not_path() -> None:
    t = [0, 1, 2, 3]
    m = compute_metrics(t, [(0.0, 0.0), None, (3.0, 4.0), (300.0, 4.0)], [0] * 4, [None] * 4, [None] * 4, [None] * 4)
    assert m.path_length_px == pytest.approx(5.0)
    assert m.peak_force_n is None and m.insertion_travel_mm is None and m.time_to_branch_s == {}


def test_retractions_from_speed_when_no_depth() -> None:
    speed = [10, 10, -8, -8, 10, -9, 10]
    m = compute_metrics(
        list(range(7)), [None] * 7, speed, [None] * 7, [None] * 7, [None] * 7, settings=MetricSettings()
    )
    assert m.retractions == 2


def test_lengths_must_match() -> None:
    with pytest.raises(ValueError):
        compute_metrics([0, 1], [None], [0], [None], [None], [None])
