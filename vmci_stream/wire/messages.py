"""The JSON wire messages (pydantic models): one object with a ``kind`` discriminator each.

Everything but frames is JSON: low-rate, readable by Foxglove and by hand
(frames are binary, :mod:`vmci_stream.wire.frames`). ``schemas/README.md``
documents the messages; ``schemas/*.schema.json`` is generated from these models.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, create_model

from vmci_stream.events import ChangePoint
from vmci_stream.wire.rejections import PAYLOAD_ERROR_KINDS, PayloadError


JSON_ENCODING = "application/json"
"""The media type every JSON message is published with (Zenoh's predefined ``APPLICATION_JSON`` encoding)."""


class _Message(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class LabelSegmentModel(_Message):
    start_frame: int = Field(description="first source frame number of the segment (QTM Frame column), inclusive")
    end_frame: int = Field(description="last source frame number, inclusive")
    label: str


class Labels(_Message):
    """Manual segment labels of one demonstration, published before its frames."""

    kind: Literal["labels"] = "labels"
    rig: str = Field(min_length=1)
    demo: str = Field(description="demonstration name, e.g. the TSV's stem")
    rate_hz: float = Field(gt=0, description="source frame rate of the demonstration")
    first_frame: int = Field(description="frame number of the demonstration's first frame")
    segments: list[LabelSegmentModel]


class EndOfStream(_Message):
    """Sent after a demonstration's last frame on the frames key, and by the segmenter on the segments key
    once every change point of that stream is published."""

    kind: Literal["end_of_stream"] = "end_of_stream"
    rig: str = Field(min_length=1)
    demo: str | None = None
    frames: int = Field(ge=0, description="frames the sender published (replayer) or accepted (segmenter)")
    epoch: int = Field(default=0, ge=0, description="segmenter restart counter of the stream that ended")
    run_id: int = Field(default=0, ge=0, description="segmenter run of the stream that ended (0 from a replayer)")
    sequence: int = Field(default=0, ge=0, description="segmenter: the sequence number after the stream's last event, "
                                                       "so a receiver can tell that it missed the last ones")
    timed_out: bool = Field(default=False, description="segmenter: ended because the rig's frames stopped "
                                                       "(no end of stream from the sender)")


StartReason = Literal["service_started", "end_of_stream", "idle_timeout", "segmenter_failed"]


class StreamStarted(_Message):
    """Published by the segmenter on the segments key before a stream's first event: from
    ``first_frame_number`` on, the rig is segmented with fresh state (sample indices count from that frame).

    ``reason`` says why the state is fresh: the service (re)started (``run_id`` is new, sequence numbers
    start again at 0), the previous stream ended, its frames stopped for longer than the idle limit, or
    its segmenter failed. ``docs/reliability.md`` has the restart semantics.
    """

    kind: Literal["stream_started"] = "stream_started"
    rig: str = Field(min_length=1)
    run_id: int = Field(ge=0, description="segmenter run: wall-clock ns when this service process took the rig on")
    epoch: int = Field(ge=0, description="segmenter restart counter within the run")
    sequence: int = Field(ge=0, description="sequence number the stream's first event will carry")
    reason: StartReason
    first_frame_number: int = Field(ge=0, lt=2**32)
    first_time_ns: int = Field(description="source timestamp of the stream's first frame")


class SegmentEvent(_Message):
    """One change point as the segmenter publishes it (design §5)."""

    kind: Literal["segment_event"] = "segment_event"
    rig: str = Field(min_length=1)
    sequence: int = Field(ge=0, description="per rig and run, +1 for every event the service publishes")
    epoch: int = Field(ge=0, description="segmenter restart counter: +1 after every end of stream")
    run_id: int = Field(default=0, ge=0, description="segmenter run (see stream_started): a new value means the "
                                                     "service restarted and sequence numbers began again at 0")
    status: Literal["final", "tentative", "retracted"]
    sample_index: int = Field(ge=0, description="segmentation-rate sample index of the change point")
    time_s: float = Field(description="stream time of the change point")
    segment_start_index: int = Field(ge=0)
    segment_start_s: float
    segment_end_index: int = Field(ge=0, description="exclusive end of the closed segment (= sample_index)")
    segment_end_s: float
    centre: int = Field(ge=0, le=3, description="winning speed-model centre (1, 2, 3 = 1/4, 1/2, 3/4; 0 for MCI)")
    posterior: float = Field(ge=0, le=1)
    forced: bool = Field(description="nothing settled within the maximum segment length")
    emitted_at_s: float = Field(description="stream time of the sample whose arrival decided the event")
    detection_delay_s: float = Field(description="emitted_at_s - time_s")
    sample_rate_hz: float = Field(gt=0, description="segmentation rate the indices count")
    trigger_frame_number: int = Field(ge=0, description="source frame whose arrival decided the event")
    processing_latency_ms: float = Field(
        ge=0, description="wall clock from the triggering frame's arrival to just before publication"
    )
    wall_time_ns: int | None = Field(default=None, ge=0, description="wall clock (ns since the epoch) just before "
                                     "publication, to align events with a receiver's own clock")

    @classmethod
    def from_change_point(
        cls, point: ChangePoint, *, rig: str, sequence: int, epoch: int, sample_rate_hz: float,
        trigger_frame_number: int, processing_latency_ms: float, run_id: int = 0,
    ) -> SegmentEvent:
        return cls(
            rig=rig, sequence=sequence, epoch=epoch, run_id=run_id, status=point.status,
            sample_index=point.sample_index, time_s=point.time_s, segment_start_index=point.segment_start_index,
            segment_start_s=point.segment_start_s, segment_end_index=point.sample_index,
            segment_end_s=point.time_s, centre=point.centre, posterior=min(max(point.posterior, 0.0), 1.0),
            forced=point.forced, emitted_at_s=point.emitted_at_s, detection_delay_s=point.detection_delay_s,
            sample_rate_hz=sample_rate_hz, trigger_frame_number=trigger_frame_number,
            processing_latency_ms=max(processing_latency_ms, 0.0),
        )


class Percentiles(_Message):
    count: int = Field(ge=0)
    p50: float | None = None
    p99: float | None = None
    max: float | None = None


class _RejectionCounts(_Message):
    """Counters by rejection kind that compare, and test true, like the ``{kind: count}`` dict of the kinds that
    occurred (what the service counts in), so a receiver can treat them as one."""

    def counts(self) -> dict[str, int]:
        """The kinds that occurred, with their counts."""
        return {kind: count for kind, count in self if count}

    def __eq__(self, other: object) -> bool:
        # Equal to the {kind: count} dict of the kinds that occurred, as the counters it is built from.
        if isinstance(other, Mapping):
            return self.counts() == dict(other)
        return super().__eq__(other)

    def __hash__(self) -> int:
        return hash(tuple(self.counts().items()))

    def __bool__(self) -> bool:
        return any(count for _, count in self)


RejectionCounts = create_model(
    "RejectionCounts", __base__=_RejectionCounts, __doc__="Rejected payloads by kind (see schemas/README.md).",
    **{kind: (int, Field(default=0, ge=0, description=meaning)) for kind, meaning in PAYLOAD_ERROR_KINDS.items()},
)
"""One counter field per rejection kind, generated from ``PAYLOAD_ERROR_KINDS`` (a map of kinds would be a JSON
object without ``properties``, which Foxglove cannot read); validates from a ``{kind: count}`` dict too."""


class Metrics(_Message):
    """Periodic health of one rig's stream in the segmenter; counters are totals since the service started."""

    kind: Literal["metrics"] = "metrics"
    rig: str = Field(min_length=1)
    sequence: int = Field(ge=0)
    wall_time_ns: int
    interval_s: float = Field(ge=0, description="wall time the percentiles cover")
    epoch: int = Field(ge=0)
    run_id: int = Field(default=0, ge=0, description="segmenter run (see stream_started)")
    frames_in: int = Field(ge=0, description="payloads received on the rig's frames key")
    frames_accepted: int = Field(ge=0)
    dropped: int = Field(ge=0, description="frames missing from the rig's frame-number sequence: dropped from the "
                                           "service's full queue (oldest first), or lost before it")
    occluded_frames: int = Field(ge=0, description="accepted frames whose hand marker was occluded (NaN)")
    gaps: int = Field(ge=0, description="occlusion gaps: bridged, or long enough to restart the segmenter")
    rejected: RejectionCounts = Field(description="rejected payloads by kind (see schemas/README.md)")  # type: ignore[valid-type]
    queue_depth: int = Field(ge=0, description="service-wide frames the segmenter found queued at its latest turn "
                                               "(at most 256, what one turn takes)")
    queue_capacity: int = Field(ge=1)
    events_published: int = Field(ge=0)
    processing_us: Percentiles = Field(description="per-frame decode + segmenter time over the interval")
    frame_latency_ms: Percentiles = Field(description="frame arrival to the end of its processing (queueing included)")
    latency_ms: Percentiles = Field(description="triggering frame's arrival to event publication over the interval")
    alive_particles: int = Field(ge=0, description="hypotheses the rig's segmenter keeps now")
    state_bytes: int = Field(ge=0, description="segmenter state memory of the rig")


class DemoScore(_Message):
    """The paper protocol's counts and ratios of one demonstration (its scoring's ``Score`` without the matches)."""

    tp: int = Field(ge=0, description="true positives")
    fp: int = Field(ge=0, description="false positives")
    fn: int = Field(ge=0, description="false negatives")
    precision: float
    recall: float
    f1: float


class DeadlineScore(_Message):
    """F1 of a demonstration when only the final events decided within a deadline count."""

    deadline_s: float = Field(gt=0, description="stream seconds from a change point to its decision")
    f1: float


class EvaluationReport(_Message):
    """Scores of one demonstration with the paper protocol, published and written by the evaluator."""

    kind: Literal["evaluation_report"] = "evaluation_report"
    rig: str
    demo: str | None = None
    epoch: int
    tolerance_samples: int
    sample_rate_hz: float
    truth: list[int] = Field(description="scored true change points (segmentation-rate samples); [] unlabelled")
    detected: list[int] = Field(description="scored detected change points (final events)")
    score: DemoScore | None = Field(default=None, description="left out when no labels were published for the "
                                                                "demonstration")
    events: int = Field(ge=0, description="final events received")
    missing_sequences: int = Field(ge=0, description="gaps in the event sequence numbers (lost events)")
    processing_latency_ms: Percentiles
    detection_delay_s: Percentiles
    f1_at_delay: list[DeadlineScore] = Field(
        default_factory=list, description="F1 at each decision deadline ([] unlabelled); at any delay it is score.f1"
    )
    plot: str | None = Field(default=None, description="path of the PNG the evaluator wrote")


JSON_MESSAGES: dict[str, type[BaseModel]] = {
    "labels": Labels,
    "end_of_stream": EndOfStream,
    "stream_started": StreamStarted,
    "segment_event": SegmentEvent,
    "metrics": Metrics,
    "evaluation_report": EvaluationReport,
}


def encode_message(message: BaseModel) -> bytes:
    """The JSON payload of ``message``; absent (None) fields are left out, never null (Foxglove reads no null)."""
    return message.model_dump_json(exclude_none=True).encode()


def decode_message(
    data: bytes | str,
) -> Labels | EndOfStream | StreamStarted | SegmentEvent | Metrics | EvaluationReport:
    """Any JSON message, chosen by its ``kind``; :class:`PayloadError` says why a payload is not one."""
    try:
        payload = json.loads(data)
    except (ValueError, UnicodeDecodeError) as error:
        raise PayloadError("wrong_type", f"not JSON: {error}") from None
    kind = payload.get("kind") if isinstance(payload, dict) else None
    model = JSON_MESSAGES.get(kind) if isinstance(kind, str) else None
    if model is None:
        raise PayloadError("wrong_type", f"JSON without a known 'kind' (got {kind!r})")
    try:
        return model.model_validate(payload)  # type: ignore[return-value]
    except ValueError as error:
        raise PayloadError("malformed", str(error)) from None
