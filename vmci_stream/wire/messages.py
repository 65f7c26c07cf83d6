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
from vmci_stream.wire.rejections import PAYLOAD_ERROR_KINDS, SERVICE_REFUSAL_KINDS, PayloadError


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


StartReason = Literal["service_started", "end_of_stream", "idle_timeout", "segmenter_failed", "clock_changed"]


class StreamStarted(_Message):
    """Published by the segmenter on the segments key before a stream's first event: from
    ``first_frame_number`` on, the rig is segmented with fresh state (sample indices count from that frame).

    ``reason`` says why the state is fresh: the service (re)started (``run_id`` is new, sequence numbers
    start again at 0), the previous stream ended, its frames stopped for longer than the idle limit, its
    segmenter failed, or a run of consistent frames disagreed with the stream's clock (the source's clock
    was reset or jumped, ``clock_changed``). ``docs/reliability.md`` has the restart semantics.
    """

    kind: Literal["stream_started"] = "stream_started"
    rig: str = Field(min_length=1)
    run_id: int = Field(ge=0, description="segmenter run: wall-clock ns when this service process took the rig on")
    epoch: int = Field(ge=0, description="segmenter restart counter within the run")
    sequence: int = Field(ge=0, description="sequence number the stream's first event will carry")
    reason: StartReason
    first_frame_number: int = Field(ge=0, lt=2**32)
    first_time_ns: int = Field(description="source timestamp of the stream's first frame")


NAME_FIELDS = ("label", "label_distance", "runner_up", "runner_up_distance")
"""The segment event's naming fields: present together with a gallery (``vmci serve --gallery``), else omitted."""


class SegmentEvent(_Message):
    """One change point as the segmenter publishes it (design §5).

    With a gallery the closed building block is named (final events; tentative ones provisionally):
    ``label``, ``label_distance``, ``runner_up``, ``runner_up_distance``; without one these are omitted.
    """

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
    label: str | None = Field(None, min_length=1, description=(
        "name of the closed building block: the nearest gallery class, or 'unknown' when farther from every "
        "example than the gallery's threshold; omitted without a gallery"))
    label_distance: float | None = Field(None, ge=0, description=(
        "distance (mm) from the segment to the nearest example of the nearest class"))
    runner_up: str | None = Field(None, min_length=1, description=(
        "the next class (for 'unknown': the nearest class)"))
    runner_up_distance: float | None = Field(None, ge=0, description=(
        "distance (mm) to the runner-up class's nearest example"))
    wall_time_ns: int | None = Field(default=None, ge=0, description="wall clock (ns since the epoch) just before "
                                     "publication, to align events with a receiver's own clock")

    @classmethod
    def from_change_point(
        cls, point: ChangePoint, *, rig: str, sequence: int, epoch: int, sample_rate_hz: float,
        trigger_frame_number: int, processing_latency_ms: float, run_id: int = 0,
        name: tuple[str, float, str, float] | None = None,
    ) -> SegmentEvent:
        """``name``: the closed segment's ``(label, label_distance, runner_up, runner_up_distance)``."""
        return cls(
            rig=rig, sequence=sequence, epoch=epoch, run_id=run_id, status=point.status,
            sample_index=point.sample_index, time_s=point.time_s, segment_start_index=point.segment_start_index,
            segment_start_s=point.segment_start_s, segment_end_index=point.sample_index,
            segment_end_s=point.time_s, centre=point.centre, posterior=min(max(point.posterior, 0.0), 1.0),
            forced=point.forced, emitted_at_s=point.emitted_at_s, detection_delay_s=point.detection_delay_s,
            sample_rate_hz=sample_rate_hz, trigger_frame_number=trigger_frame_number,
            processing_latency_ms=max(processing_latency_ms, 0.0),
            **({} if name is None else dict(zip(NAME_FIELDS, name))),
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

ServiceRefusalCounts = create_model(
    "ServiceRefusalCounts", __base__=_RejectionCounts,
    __doc__="Payloads the service refused before any rig, by kind (see schemas/README.md).",
    **{kind: (int, Field(default=0, ge=0, description=meaning)) for kind, meaning in SERVICE_REFUSAL_KINDS.items()},
)
"""One counter field per service refusal kind (``SERVICE_REFUSAL_KINDS``), for the same reason."""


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
    service_refused: ServiceRefusalCounts = Field(  # type: ignore[valid-type]
        default_factory=ServiceRefusalCounts, description="service-wide payloads refused before reaching any rig, by kind "
                                          "(non-literal rig keys, rigs beyond the live-rig cap; schemas/README.md)")
    live_rigs: int = Field(default=0, ge=0, description="rigs the service holds state for now")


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


class ConfusionCount(_Message):
    """One cell of a confusion matrix: how many segments of a labelled class were given a name."""

    labelled: str = Field(description="the class of the labelled span the segment overlaps most")
    named: str = Field(description="the name the segment got (a class or unknown)")
    count: int = Field(ge=0)


class NameScores(_Message):
    """How the building blocks of a demonstration were named: each final segment against the class of the
    labelled span it overlaps most (segments overlapping none, or mostly ``idle``, are not scored)."""

    segments_scored: int = Field(ge=0)
    accuracy_detected_segments: float = Field(ge=0, le=1, description="share named right (0 when none scored)")
    macro_f1: float = Field(ge=0, le=1, description="mean F1 over the true classes")
    confusion: list[ConfusionCount] = Field(description="every cell of the confusion matrix, row by row (a list, "
                                                        "not a map, so that Foxglove reads the schema)")
    true_segments: int = Field(0, ge=0, description="labelled building blocks named by the evaluator's own gallery "
                                                    "(0 without one)")
    true_segments_named_right: int = Field(0, ge=0)

    @staticmethod
    def cells(table: dict[str, dict[str, int]]) -> list[ConfusionCount]:
        """A confusion table (labelled class -> name -> count) as the message's list of cells."""
        return [ConfusionCount(labelled=labelled, named=named, count=count)
                for labelled, row in table.items() for named, count in row.items()]

    def confusion_table(self) -> dict[str, dict[str, int]]:
        """The cells back as a table (labelled class -> name -> count), rows and columns in their order."""
        table: dict[str, dict[str, int]] = {}
        for cell in self.confusion:
            table.setdefault(cell.labelled, {})[cell.named] = cell.count
        return table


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
    labels: NameScores | None = Field(
        None, description="the names the events carried, scored; omitted when they carried none or no labels came")
    confusion_plot: str | None = Field(None, description="path of the confusion-matrix PNG the evaluator wrote")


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


MAX_MESSAGE_BYTES = 1 << 20
"""The largest JSON message decoded: a labels message of a thousand segments is about 60 kB."""
MAX_JSON_DEPTH = 16
"""The deepest nesting of objects and arrays decoded: the messages nest at most four levels."""
_OPENERS = {ord("{"), ord("[")}
_CLOSERS = {ord("}"), ord("]")}


def nested_deeper_than(data: bytes, max_depth: int) -> bool:
    """Whether the objects and arrays of JSON ``data`` nest more than ``max_depth`` deep (brackets inside
    strings ignored), found without parsing: the parser recurses once per level, and a hostile payload
    nests 100 000 deep. Stops at the first level too deep."""
    depth = 0
    in_string = escaped = False
    for byte in data:
        if in_string:
            if escaped:
                escaped = False
            elif byte == 0x5C:  # backslash
                escaped = True
            elif byte == 0x22:
                in_string = False
        elif byte == 0x22:
            in_string = True
        elif byte in _OPENERS:
            depth += 1
            if depth > max_depth:
                return True
        elif byte in _CLOSERS:
            depth -= 1
    return False


def check_json_bounds(data: bytes | str, max_bytes: int = MAX_MESSAGE_BYTES, max_depth: int = MAX_JSON_DEPTH) -> bytes:
    """``data`` as bytes once it is at most ``max_bytes`` long and nests at most ``max_depth`` deep;
    :class:`PayloadError` (``malformed``) otherwise, before any parser sees it."""
    raw = data.encode() if isinstance(data, str) else bytes(data)
    if len(raw) > max_bytes:
        raise PayloadError("malformed", f"{len(raw)} bytes of JSON, more than the {max_bytes} a message may have")
    # Counting brackets first keeps the byte scan off the common, shallow message.
    if raw.count(b"{") + raw.count(b"[") > max_depth and nested_deeper_than(raw, max_depth):
        raise PayloadError("malformed", f"JSON nested more than {max_depth} levels deep")
    return raw


def decode_message(
    data: bytes | str,
) -> Labels | EndOfStream | StreamStarted | SegmentEvent | Metrics | EvaluationReport:
    """Any JSON message, chosen by its ``kind``; :class:`PayloadError` says why a payload is not one
    (``malformed`` for one too large or nested too deep, refused before parsing)."""
    raw = check_json_bounds(data)
    try:
        payload = json.loads(raw)
    except (ValueError, UnicodeDecodeError, RecursionError) as error:
        raise PayloadError("wrong_type", f"not JSON: {error}") from None
    kind = payload.get("kind") if isinstance(payload, dict) else None
    model = JSON_MESSAGES.get(kind) if isinstance(kind, str) else None
    if model is None:
        raise PayloadError("wrong_type", f"JSON without a known 'kind' (got {kind!r})")
    try:
        return model.model_validate(payload)  # type: ignore[return-value]
    except ValueError as error:
        raise PayloadError("malformed", str(error)) from None
