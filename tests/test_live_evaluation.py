"""The live evaluator scores a stream whichever end of stream arrives first (they travel different paths)."""

from __future__ import annotations

import pytest

from vmci_stream.evaluation.live import RigEvaluation
from vmci_stream.wire.frames import MocapFrame, encode_frame
from vmci_stream.wire.messages import EndOfStream, LabelSegmentModel, Labels, encode_message


def _inputs() -> tuple[bytes, list[bytes], bytes, bytes]:
    labels = encode_message(Labels(rig="r", demo="d", rate_hz=500.0, first_frame=1,
                                   segments=[LabelSegmentModel(start_frame=1, end_frame=50, label="reach")]))
    frames = [encode_frame(MocapFrame(rig="r", frame_number=1 + i, time_ns=2_000_000 * i, rate_hz=500.0,
                                      markers={"Hand top": (float(i), 0.0, 0.0)})) for i in range(50)]
    source_end = encode_message(EndOfStream(rig="r", demo="d", frames=50))
    segmenter_end = encode_message(EndOfStream(rig="r", demo="d", frames=50, run_id=7))
    return labels, frames, source_end, segmenter_end


@pytest.mark.parametrize("segmenter_first", [False, True])
def test_report_has_the_trajectory_in_either_order(segmenter_first: bool) -> None:
    labels, frames, source_end, segmenter_end = _inputs()
    evaluation = RigEvaluation("r", hand_marker="Hand top", sample_rate_hz=20.0)
    evaluation.on_labels(labels)
    for frame in frames:
        assert evaluation.on_frame(frame) is None
    if segmenter_first:
        assert evaluation.on_segments(segmenter_end) is None  # waits for the source's end
        result = evaluation.on_frame(source_end)
    else:
        assert evaluation.on_frame(source_end) is None
        result = evaluation.on_segments(segmenter_end)
    assert result is not None
    assert result.trajectory.frames == 50 and result.trajectory.time_s and result.report.demo == "d"
    assert result.report.score is not None and result.report.score.fn == 0  # no inner true boundary
    assert [d.deadline_s for d in result.report.f1_at_delay] == [0.25, 0.5, 1.0, 2.0]


def test_without_frames_the_segmenter_end_is_scored_at_once() -> None:
    labels, _, _, segmenter_end = _inputs()
    evaluation = RigEvaluation("r", hand_marker="Hand top", sample_rate_hz=20.0)
    evaluation.on_labels(labels)
    result = evaluation.on_segments(segmenter_end)
    assert result is not None and not result.trajectory.time_s


def test_a_lost_source_end_delays_the_score_by_the_grace_only_and_is_named_meanwhile() -> None:
    """The race behind the demo test's rare hang (issue 15): the source's end of stream travels its own link
    (replayer to evaluator), which Zenoh closes when a blocked put waits 5 s; the segmenter's end then
    waited for it for ever."""
    labels, frames, _, segmenter_end = _inputs()
    evaluation = RigEvaluation("r", hand_marker="Hand top", sample_rate_hz=20.0)
    evaluation.on_labels(labels)
    for frame in frames:
        evaluation.on_frame(frame)
    assert evaluation.on_segments(segmenter_end) is None
    assert evaluation.overdue(grace_s=60.0) is None
    assert "rig r: the source's end of stream on its frames key" in (evaluation.awaiting() or "")
    result = evaluation.overdue(grace_s=0.0)
    assert result is not None and result.report.demo == "d" and result.trajectory.frames == 50
    assert evaluation.awaiting() is None and evaluation.overdue(grace_s=0.0) is None
