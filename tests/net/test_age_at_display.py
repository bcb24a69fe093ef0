"""Age at display counts every captured frame: a frame replaced newest-wins (or lost on the way) counts as shown
when the next frame is drawn, so the figure cannot pass by dropping the late frames (issue 21, item 1)."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from app.net.delay_stats import DelayTracker, ages_at_display, capture_window_ids

MS = 1_000_000


@st.composite
def streams(draw: st.DrawFn) -> tuple[dict[int, int], list[tuple[int, int]], int, int]:
    """Frames captured every ~33 ms; some never observed (dropped before the observer); an increasing subset
    drawn, each after its capture, in time order."""
    n = draw(st.integers(2, 60))
    gaps = draw(st.lists(st.integers(20 * MS, 50 * MS), min_size=n, max_size=n))
    t_cap = [sum(gaps[: i + 1]) for i in range(n)]
    observed = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    observed[0] = observed[-1] = True
    captures = {i: t for i, (t, o) in enumerate(zip(t_cap, observed, strict=True)) if o}
    drawn_ids = sorted(draw(st.sets(st.sampled_from(sorted(captures)), min_size=1)))
    draws, t = [], 0
    for k in drawn_ids:
        t = max(t, t_cap[k]) + draw(st.integers(0, 300 * MS))
        draws.append((k, t))
    return captures, draws, 0, n - 1


@settings(max_examples=300, deadline=None)
@given(streams())
def test_every_captured_frame_is_counted_once(s: tuple[dict[int, int], list[tuple[int, int]], int, int]) -> None:
    captures, draws, lo, hi = s
    rep = ages_at_display(captures, draws, first_id=lo, last_id=hi)
    ids = [a.frame_id for a in rep.ages]
    assert ids == sorted(set(ids))
    assert len(ids) + rep.not_shown + rep.unbracketed == hi - lo + 1
    assert rep.unbracketed == 0  # the first and last frames are observed: every gap is bracketed
    last_drawn = max(k for k, _ in draws)
    assert rep.not_shown == hi - last_drawn
    assert set(ids) == set(range(lo, last_drawn + 1))


@settings(max_examples=300, deadline=None)
@given(streams())
def test_a_replaced_frame_is_at_least_as_old_as_the_one_that_hid_it(
    s: tuple[dict[int, int], list[tuple[int, int]], int, int],
) -> None:
    captures, draws, lo, hi = s
    rep = ages_at_display(captures, draws, first_id=lo, last_id=hi)
    by_id = {a.frame_id: a for a in rep.ages}
    t_drawn = dict(draws)
    for a in rep.ages:
        assert a.age_ms >= 0
        assert a.drawn == (a.frame_id in t_drawn)
        assert a.estimated == (a.frame_id not in captures)
        if a.drawn:
            assert a.t_shown_ns == t_drawn[a.frame_id] and a.t_capture_ns == captures[a.frame_id]
        else:  # shown by the first draw of a newer frame
            k = min(k for k in t_drawn if k > a.frame_id)
            assert a.t_shown_ns == t_drawn[k]
            assert a.age_ms >= by_id[k].age_ms
    ages = rep.ages_ms()
    drawn_only = [a.age_ms for a in rep.ages if a.drawn]
    assert max(ages) >= max(drawn_only)  # the worst frame the trainee saw is never hidden
    summary = rep.summary()
    assert summary["drawn"] == len(draws) and summary["replaced"] == len(ages) - len(draws)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(20 * MS, 50 * MS), min_size=1, max_size=50), st.integers(0, 20 * MS))
def test_with_nothing_replaced_it_is_the_drawn_frames_delay(gaps: list[int], lag: int) -> None:
    t_cap = [sum(gaps[: i + 1]) for i in range(len(gaps))]
    captures = dict(enumerate(t_cap))
    draws = [(i, t + lag) for i, t in enumerate(t_cap)]
    rep = ages_at_display(captures, draws)
    assert [a.age_ms for a in rep.ages] == [lag / 1e6] * len(gaps)
    assert rep.not_shown == 0 and all(a.drawn for a in rep.ages)


def test_a_stall_shows_up_in_every_frame_figure_but_not_in_the_survivors() -> None:
    """The issue's case: a 200 ms stall; the frames it held are replaced and the survivor is drawn at once."""
    captures = {i: i * 33 * MS for i in range(100)}
    draws = [(i, i * 33 * MS + 80 * MS) for i in range(100) if not 40 <= i < 46]  # 40..45 replaced by 46
    draws = [(k, t if k != 46 else 46 * 33 * MS + 80 * MS) for k, t in draws]
    rep = ages_at_display(captures, draws)
    s = rep.summary()
    assert s["replaced"] == 6 and s["drawn"] == 94
    assert max(a.age_ms for a in rep.ages if a.drawn) == 80.0
    assert s["max"] == 80.0 + 6 * 33.0  # frame 40, seen only when frame 46 was drawn


def test_start_up_frames_and_the_tail_are_left_out() -> None:
    captures = {i: i * 10 * MS for i in range(20)}
    draws = [(3, 35 * MS), (12, 125 * MS), (19, 200 * MS)]
    window = capture_window_ids(captures, 50 * MS, 150 * MS)
    assert window == (5, 15)
    rep = ages_at_display(captures, draws, first_id=window[0], last_id=window[1])
    assert [a.frame_id for a in rep.ages] == list(range(5, 16))
    assert rep.ages[0].t_shown_ns == 125 * MS  # frame 5: hidden until frame 12 was drawn
    assert rep.not_shown == 0 and rep.ages[-1].t_shown_ns == 200 * MS


def test_an_unobserved_frame_without_a_neighbour_on_both_sides_is_counted_not_guessed() -> None:
    rep = ages_at_display({5: 50 * MS, 6: 60 * MS}, [(6, 70 * MS)], first_id=3, last_id=6)
    assert rep.unbracketed == 2 and [a.frame_id for a in rep.ages] == [5, 6]
    rep = ages_at_display({5: 50 * MS, 8: 80 * MS}, [(8, 90 * MS)])
    assert [(a.frame_id, a.t_capture_ns, a.estimated) for a in rep.ages] == [
        (5, 50 * MS, False),
        (6, 60 * MS, True),
        (7, 70 * MS, True),
        (8, 80 * MS, False),
    ]


def test_the_tracker_counts_the_frames_a_trainees_draw_hid() -> None:
    """Frames relayed to a trainee but never drawn (replaced at the operation site, or skipped by the page)
    enter the trainee's ``age`` with the time the next frame was drawn."""
    tr = DelayTracker(window_ns=60_000 * MS)
    for i in range(10):
        cap = 1_000 * MS + i * 33 * MS
        tr.on_frame(
            mode="coordinates",
            frame_id=i,
            nbytes=100,
            t_capture_ns=cap,
            t_sent_ns=cap + MS,
            t_received_ns=cap + 2 * MS,
            t_relayed_ns=cap + 3 * MS,
            offset_ns=0,
            now_ns=cap + 3 * MS,
        )
    for i in (0, 1, 2, 6, 9):  # 3..5 and 7..8 never drawn
        cap = 1_000 * MS + i * 33 * MS
        t = cap + 10 * MS
        tr.on_drawn("t1", frame_id=i, t_received_ns=t, t_drawn_ns=t, offset_ns=0, now_ns=t)
    snap = tr.snapshot(2_000 * MS)["trainees"]["t1"]
    age, fb = snap["metrics"]["age"], snap["metrics"]["feedback"]
    assert age["count"] == 10 and fb["count"] == 5
    assert snap["counts"]["replaced_coordinates"] == 5
    assert fb["max"] == 10.0 and age["max"] == 10.0 + 3 * 33.0  # frame 3, hidden until frame 6 was drawn


def test_frames_nothing_showed_count_as_at_least_the_end_of_the_run() -> None:
    captures = {i: i * 10 * MS for i in range(10)}
    draws = [(4, 60 * MS)]
    left_out = ages_at_display(captures, draws)
    assert left_out.not_shown == 5 and len(left_out.ages) == 5
    censored = ages_at_display(captures, draws, censor_at_ns=500 * MS)
    assert censored.not_shown == 5 and len(censored.ages) == 10
    assert [a.shown_by for a in censored.ages[5:]] == [None] * 5
    assert censored.ages[5].age_ms == 450.0 and censored.summary()["replaced"] == 4


def test_an_extra_per_draw_bound_is_added_to_the_frames_that_draw_showed() -> None:
    captures = {i: i * 10 * MS for i in range(4)}
    rep = ages_at_display(captures, [(1, 15 * MS), (3, 35 * MS)])
    plain, bound = rep.summary(), rep.summary({1: 0.5, 3: 2.0})
    assert plain["max"] == 15.0 and bound["max"] == 17.0  # frame 2 (20 ms) shown by 3's draw, + its 2 ms bound
