"""The live evaluator's bounds (issue 23, item 2): rigs taken on as ``vmci serve`` takes them (a cap and an
admission rate, junk costing no rig's place), forgotten when silent, a budget of memory for all rigs with the
fullest giving up first, a cap of events per stream, a figure of at most 100 points a second of stream time
whatever the frames claim, and every drop counted in the reports. ``vmci drill --attack evaluator-*``
(tests/test_drill_evaluator.py) floods the real program."""

from __future__ import annotations

import asyncio
import time
import tracemalloc
from collections.abc import Callable

import pytest

from service_helpers import LoopbackSessions, until
from vmci_services.programs.evaluator import ABANDON_AFTER_S, FORGET_AFTER_S, LiveEvaluator
from vmci_services.transport.queues import MAX_DROPPED_KEYS, OTHER_KEYS, Inbox
from vmci_stream.evaluation.live import (
    MAX_EVENTS_PER_STREAM,
    MAX_OPEN_STREAMS,
    MIN_THINNED_POINTS,
    PLOT_RATE_HZ,
    RigEvaluation,
    Trajectory,
)
from vmci_stream.events import ChangePoint
from vmci_stream.wire.frames import encode_frame_values
from vmci_stream.wire.messages import EndOfStream, LabelSegmentModel, Labels, SegmentEvent, encode_message

HAND = "Hand top"


def frame(rig: str, number: int, time_ns: int, rate_hz: float = 500.0) -> bytes:
    return encode_frame_values(rig, number, time_ns, rate_hz, (HAND,), [float(number), 0.0, 0.0])


def event(rig: str = "r", *, sequence: int = 0, epoch: int = 0, run_id: int = 7, status: str = "final") -> bytes:
    point = ChangePoint(status=status, sample_index=3 + sequence, time_s=0.15, segment_start_index=0,  # type: ignore[arg-type]
                        segment_start_s=0.0, centre=2, posterior=0.9, emitted_at_s=0.4)
    return encode_message(SegmentEvent.from_change_point(point, rig=rig, sequence=sequence, epoch=epoch, run_id=run_id,
                                                         sample_rate_hz=20.0, trigger_frame_number=1,
                                                         processing_latency_ms=0.1))


def segmenter_end(rig: str = "r", *, epoch: int = 0, run_id: int = 7) -> bytes:
    return encode_message(EndOfStream(rig=rig, frames=1, epoch=epoch, run_id=run_id))


@pytest.mark.parametrize("rate_hz", [0.0, 20.0, 500.0, 1e300])
def test_a_figure_keeps_at_most_100_points_a_second_of_stream_time_whatever_rate_the_frames_claim(
        rate_hz: float) -> None:
    """Before, a point was kept every ``rate_hz / 100`` frames: frames claiming no rate, or a rate lower than
    they come at, were all kept (6.2M frames of ``rate_hz=0`` took 1.6 GB)."""
    trajectory = Trajectory()
    seconds, period_ns = 10, 1_000_000  # 1 kHz of stream time, whatever the frames say
    for k in range(seconds * 1000):
        trajectory.add(k * period_ns, (float(k), 0.0, 0.0), rate_hz or None)
    assert len(trajectory.time_s) <= seconds * PLOT_RATE_HZ + 1
    assert len(trajectory.time_s) >= seconds * PLOT_RATE_HZ  # and the figure still has its 100 a second
    assert trajectory.points_decimated == trajectory.frames - len(trajectory.time_s) > 0
    assert list(trajectory.position_mm[:6]) == [0.0, 0.0, 0.0, 10.0, 0.0, 0.0]


def test_frames_that_repeat_one_time_or_go_back_add_no_point() -> None:
    trajectory = Trajectory()
    for k in range(100_000):
        trajectory.add(5_000_000_000 - (k % 7) * 1_000_000, (0.0, 0.0, 0.0), 0.0)
    assert len(trajectory.time_s) == 1 and trajectory.frames == 100_000


def test_thinning_keeps_every_other_point_and_a_floor() -> None:
    trajectory = Trajectory()
    for k in range(4 * MIN_THINNED_POINTS):
        trajectory.add(k * 10_000_000, (float(k), 1.0, 2.0), 100.0)
    assert trajectory.thin() and len(trajectory.time_s) == 2 * MIN_THINNED_POINTS
    assert list(trajectory.position_mm[3:6]) == [2.0, 1.0, 2.0]
    while trajectory.thin():
        pass
    assert len(trajectory.time_s) == MIN_THINNED_POINTS and len(trajectory.position_mm) == 3 * MIN_THINNED_POINTS


def test_a_frame_whose_rate_the_naming_filter_cannot_take_costs_a_name_not_the_evaluator() -> None:
    """With a gallery, a frame claiming a rate above 100 kHz raised the filter's InputError out of the evaluator's
    loop."""
    trajectory = Trajectory(segmentation_rate_hz=20.0)
    trajectory.add(0, (0.0, 0.0, 0.0), 1e300)
    trajectory.add(30_000_000, (0.0, 0.0, 0.0), None)
    assert trajectory.unnamed_frames == 2 and len(trajectory.time_s) == 2 and not trajectory.samples_mm


def test_events_beyond_the_cap_of_a_stream_are_dropped_and_its_report_says_how_many() -> None:
    """600k forged events on one stream were all kept (541 MB); tentative events, which are never scored, too."""
    evaluation = RigEvaluation("r", hand_marker=HAND, sample_rate_hz=20.0)
    extra = 25
    for sequence in range(MAX_EVENTS_PER_STREAM + extra):
        evaluation.on_segments(event(sequence=sequence))
        evaluation.on_segments(event(sequence=sequence, status="tentative"))
    before = evaluation.held_bytes
    result = evaluation.on_segments(segmenter_end())
    assert result is not None
    assert result.report.events == MAX_EVENTS_PER_STREAM and result.report.dropped.events == extra
    assert evaluation.held_bytes < before and not evaluation.pending


def test_forged_streams_cost_a_bounded_amount_and_each_later_report_counts_them() -> None:
    """A new (run_id, epoch) for every event: at most MAX_OPEN_STREAMS kept; a given-up stream's end, when it
    comes, says its events were dropped."""
    evaluation = RigEvaluation("r", hand_marker=HAND, sample_rate_hz=20.0)
    forged = 2000
    for number in range(forged):
        evaluation.on_segments(event(sequence=number, epoch=number, run_id=number + 1))
    assert evaluation.streams_dropped == forged - MAX_OPEN_STREAMS
    assert evaluation.held_bytes < RigEvaluation("s", hand_marker=HAND, sample_rate_hz=20.0).held_bytes + (
        MAX_OPEN_STREAMS * 1000)
    given_up = evaluation.on_segments(segmenter_end(epoch=forged - MAX_OPEN_STREAMS - 1, run_id=forged - MAX_OPEN_STREAMS))
    kept = evaluation.on_segments(segmenter_end(epoch=forged - 1, run_id=forged))
    assert given_up is not None and kept is not None
    assert given_up.report.events == 0 and given_up.report.dropped.events == 1
    assert kept.report.events == 1 and kept.report.dropped.events == 0
    assert kept.report.dropped.streams == forged - MAX_OPEN_STREAMS


def test_what_a_rig_holds_is_about_what_it_costs() -> None:
    """``held_bytes``, which the budget counts, within a factor of two of what the memory tracer sees."""
    labels = encode_message(Labels(rig="r", demo="d", rate_hz=500.0, first_frame=1, segments=[
        LabelSegmentModel(start_frame=k, end_frame=k + 10, label="reach") for k in range(2000)]))
    payloads = [event(sequence=k) for k in range(3000)]
    frames = [frame("r", k, k * 10_000_000) for k in range(20_000)]
    tracemalloc.start()
    try:
        empty = tracemalloc.get_traced_memory()[0]
        evaluation = RigEvaluation("r", hand_marker=HAND, sample_rate_hz=20.0)
        evaluation.on_labels(labels)
        for payload in payloads:
            evaluation.on_segments(payload)
        for payload in frames:
            evaluation.on_frame(payload)
        traced = tracemalloc.get_traced_memory()[0] - empty
    finally:
        tracemalloc.stop()
    assert traced / 2 < evaluation.held_bytes < 2 * traced, (evaluation.held_bytes, traced)


def test_shedding_thins_the_figures_first_then_empties_ended_ones_then_gives_up_streams_then_labels() -> None:
    evaluation = RigEvaluation("r", hand_marker=HAND, sample_rate_hz=20.0)
    evaluation.on_labels(encode_message(Labels(rig="r", demo="d", rate_hz=500.0, first_frame=1, segments=[])))
    evaluation.on_segments(event())
    for k in range(2 * MIN_THINNED_POINTS):
        evaluation.on_frame(frame("r", k, k * 10_000_000))
    evaluation.on_frame(encode_message(EndOfStream(rig="r", demo="ended", frames=2 * MIN_THINNED_POINTS)))
    for k in range(4 * MIN_THINNED_POINTS):
        evaluation.on_frame(frame("r", k, k * 10_000_000))
    sizes = []
    while evaluation.shed():
        sizes.append((len(evaluation._trajectory.time_s), len(evaluation._ended[0].time_s), len(evaluation._events),
                      len(evaluation.labels)))
    low = MIN_THINNED_POINTS
    assert sizes == [(2 * low, 2 * low, 1, 1), (low, 2 * low, 1, 1), (low, low, 1, 1), (low, 0, 1, 1),
                     (low, 0, 0, 1), (low, 0, 0, 0)]
    assert (evaluation.trajectories_dropped, evaluation.streams_dropped, evaluation.labels_dropped) == (1, 1, 1)
    assert evaluation._ended[0].demo == "ended", "an emptied trajectory keeps its place for its stream's end"


@pytest.fixture
def evaluator(sessions: LoopbackSessions) -> Callable[..., LiveEvaluator]:
    def make(**options: object) -> LiveEvaluator:
        return LiveEvaluator(sessions(), **options)  # type: ignore[arg-type]
    return make


async def test_junk_on_fresh_rig_names_takes_no_rig_and_valid_ones_are_capped_and_counted(
        evaluator: Callable[..., LiveEvaluator]) -> None:
    """Before, every payload of a fresh name made a rig (the silent longest evicted for it: a running rig lost its
    labels to a flood), and junk cost 1.2 GB that was never freed."""
    live = evaluator(max_rigs=8, new_rigs_per_s=1000.0)
    await live._handle("vmci/good/labels", encode_message(Labels(rig="good", demo="d", rate_hz=500.0, first_frame=1,
                                                                   segments=[])))
    for number in range(1000):
        await live._handle(f"vmci/junk{number}/frames", b"\x00")
        await live._handle(f"vmci/flood{number}/frames", frame(f"flood{number}", 1, 2_000_000))
    assert list(live._rigs) == ["good", *(f"flood{k}" for k in range(7))]
    assert live.refused == {"undecodable_new_rigs": 1000, "too_many_rigs": 993}
    assert live._rigs["good"].labels, "the running rig kept its labels"
    await live._handle("vmci/good/segments", encode_message(EndOfStream(rig="good", demo="d", frames=0, run_id=7)))
    (report,) = live.result.reports
    assert report.dropped.too_many_rigs == 993 and report.dropped.undecodable_new_rigs == 1000
    assert report.score is not None, "scored against the labels it kept"


async def test_new_rigs_are_taken_on_at_a_bounded_rate(evaluator: Callable[..., LiveEvaluator]) -> None:
    live = evaluator(max_rigs=1000, new_rigs_per_s=5.0)
    started = time.monotonic()
    for number in range(100):
        await live._handle(f"vmci/r{number}/frames", frame(f"r{number}", 1, 2_000_000))
    allowed = 5 + 5 * (time.monotonic() - started)  # a burst of as many, then the rate
    assert 5 <= len(live._rigs) <= allowed
    assert live.refused["admission_limited"] == 100 - len(live._rigs)


async def test_silent_rigs_are_forgotten_and_those_with_a_stream_open_later_counted(
        evaluator: Callable[..., LiveEvaluator]) -> None:
    live = evaluator()
    await live._handle("vmci/done/segments", segmenter_end("done"))
    await live._handle("vmci/open/frames", frame("open", 1, 2_000_000))
    now = time.monotonic()
    live.forget_silent_rigs(now + FORGET_AFTER_S + 1)
    assert list(live._rigs) == ["open"] and live.abandoned == 0
    live.forget_silent_rigs(now + ABANDON_AFTER_S + 1)
    assert not live._rigs and live.abandoned == 1 and live.held_bytes == 0


async def test_a_budget_for_all_rigs_the_fullest_gives_up_first_never_a_rig_within_its_share(
        evaluator: Callable[..., LiveEvaluator]) -> None:
    budget = 1 << 20
    live = evaluator(held_bytes=budget)
    for k in range(300):  # 3 s of the good rig at 100 points a second
        await live._handle("vmci/good/frames", frame("good", k, k * 10_000_000))
    for k in range(30):
        await live._handle("vmci/good/segments", event("good", sequence=k))
    good = live._rigs["good"].held_bytes
    for k in range(100_000):  # 50 minutes of stream time, 100 points a second
        await live._handle("vmci/flood/frames", frame("flood", k, k * 30_000_000))
    assert live.held_bytes <= budget
    assert live.held_bytes == sum(e.held_bytes for e in live._rigs.values())
    assert live._rigs["good"].held_bytes == good, "the rig within its share lost nothing"
    assert live._rigs["flood"]._trajectory.thinned > 0


async def test_a_payload_that_fails_is_counted_and_the_evaluator_goes_on(
        evaluator: Callable[..., LiveEvaluator]) -> None:
    """Labels at a rate the protocol cannot map to the events' (above 100 kHz) raised out of the scoring and ended
    the evaluator."""
    live = evaluator()
    await live._handle("vmci/r/labels", encode_message(Labels(rig="r", demo="d", rate_hz=1e300, first_frame=1,
                                                                segments=[])))
    await live._handle("vmci/r/segments", event())
    await live._handle("vmci/r/segments", encode_message(EndOfStream(rig="r", demo="d", frames=1, run_id=7)))
    assert live.failed == 1
    await live._handle("vmci/r/segments", segmenter_end(epoch=1))
    (report,) = live.result.reports
    assert report.dropped.failed == 1


async def test_an_inbox_counts_its_drops_under_a_bounded_number_of_keys(sessions: LoopbackSessions) -> None:
    """Keys come from the network: a flood of fresh names grew the inbox's drop counts by one key each."""
    inbox = Inbox(asyncio.get_running_loop(), capacity=1)
    session = sessions(listen=[])
    subscriber = session.declare_subscriber("vmci/*/frames", inbox.handler())
    for number in range(MAX_DROPPED_KEYS + 500):
        session.put(f"vmci/r{number}/frames", b"x")
    await until(lambda: sum(inbox.dropped.values()) == MAX_DROPPED_KEYS + 499, what="every put but the last dropped")
    subscriber.undeclare()
    assert len(inbox.dropped) == MAX_DROPPED_KEYS + 1 and inbox.dropped[OTHER_KEYS] == 499
