"""The JSON wire messages (msgspec structs): one object with a ``kind`` discriminator each.

Everything but frames is JSON: low-rate, readable by Foxglove and by hand
(frames are binary, :mod:`vmci_stream.wire.frames`). ``schemas/README.md``
documents the messages; ``schemas/*.schema.json`` is generated from these structs.

A message is checked where it enters, by :func:`decode_message`; the service
builds its outgoing ones from values it has checked, so constructing one
validates nothing (an event costs no validation on the hot path).
"""

from __future__ import annotations

import operator
from collections.abc import Mapping
from typing import TYPE_CHECKING, Annotated, Any, Literal, SupportsIndex, TypeAlias, cast

import msgspec
from msgspec import Meta

from vmci_stream.events import ChangePoint, EndForecast
from vmci_stream.wire.rejections import PAYLOAD_ERROR_KINDS, SERVICE_REFUSAL_KINDS, PayloadError

JSON_ENCODING = "application/json"
"""The media type every JSON message is published with (Zenoh's predefined ``APPLICATION_JSON`` encoding)."""


class Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What every JSON message and its parts are: frozen, and refused with a field they do not have (each
    subclass says ``kw_only=True``: msgspec applies it to the fields a class defines, not to inherited ones; and
    ``frozen=True``, which msgspec inherits but a type checker does not)."""


NonNegative = Annotated[int, Meta(ge=0)]
RigName = Annotated[str, Meta(min_length=1)]


class LabelSegmentModel(Message, frozen=True, kw_only=True):
    start_frame: Annotated[int, Meta(description=(
        "first source frame number of the segment (QTM Frame column), inclusive"))]
    end_frame: Annotated[int, Meta(description="last source frame number, inclusive")]
    label: str


class Labels(Message, frozen=True, kw_only=True):
    """Manual segment labels of one demonstration, published before its frames."""

    kind: Literal["labels"] = "labels"
    rig: RigName
    demo: Annotated[str, Meta(description="demonstration name, e.g. the TSV's stem")]
    rate_hz: Annotated[float, Meta(gt=0, description="source frame rate of the demonstration")]
    first_frame: Annotated[int, Meta(description="frame number of the demonstration's first frame")]
    segments: list[LabelSegmentModel]


class EndOfStream(Message, frozen=True, kw_only=True):
    """Sent after a demonstration's last frame on the frames key, and by the segmenter on the segments key
    once every change point of that stream is published."""

    kind: Literal["end_of_stream"] = "end_of_stream"
    rig: RigName
    demo: str | None = None
    frames: Annotated[int, Meta(ge=0, description="frames the sender published (replayer) or accepted (segmenter)")]
    epoch: Annotated[int, Meta(ge=0, description="segmenter restart counter of the stream that ended")] = 0
    run_id: Annotated[int, Meta(ge=0, description="segmenter run of the stream that ended (0 from a replayer)")] = 0
    sequence: Annotated[int, Meta(ge=0, description=(
        "segmenter: the sequence number after the stream's last event, so a receiver can tell that it missed the last"
        " ones"))] = 0
    timed_out: Annotated[bool, Meta(description=(
        "segmenter: ended because the rig's frames stopped (no end of stream from the sender)"))] = False


StartReason = Literal["service_started", "end_of_stream", "idle_timeout", "segmenter_failed", "clock_changed"]


class StreamStarted(Message, frozen=True, kw_only=True):
    """Published by the segmenter on the segments key before a stream's first event: from
    ``first_frame_number`` on, the rig is segmented with fresh state (sample indices count from that frame).

    ``reason`` says why the state is fresh: the service (re)started (``run_id`` is new, sequence numbers
    start again at 0), the previous stream ended, its frames stopped for longer than the idle limit, its
    segmenter failed, or a run of consistent frames disagreed with the stream's clock (the source's clock
    was reset or jumped, ``clock_changed``). ``docs/reliability.md`` has the restart semantics.
    """

    kind: Literal["stream_started"] = "stream_started"
    rig: RigName
    run_id: Annotated[int, Meta(ge=0, description=(
        "segmenter run: wall-clock ns when this service process took the rig on"))]
    epoch: Annotated[int, Meta(ge=0, description="segmenter restart counter within the run")]
    sequence: Annotated[int, Meta(ge=0, description="sequence number the stream's first event will carry")]
    reason: StartReason
    first_frame_number: Annotated[int, Meta(ge=0, lt=2**32)]
    first_time_ns: Annotated[int, Meta(description="source timestamp of the stream's first frame")]


class SegmentEvent(Message, frozen=True, kw_only=True):
    """One change point as the segmenter publishes it (docs/design.md §5, events, metrics and scoring).

    With a gallery the closed building block is named (final events; tentative ones provisionally):
    ``label``, ``label_distance``, ``runner_up``, ``runner_up_distance``; without one these are omitted.
    """

    kind: Literal["segment_event"] = "segment_event"
    rig: RigName
    sequence: Annotated[int, Meta(ge=0, description="per rig and run, +1 for every event the service publishes")]
    epoch: Annotated[int, Meta(ge=0, description="segmenter restart counter: +1 after every end of stream")]
    run_id: Annotated[int, Meta(ge=0, description=(
        "segmenter run (see stream_started): a new value means the service restarted and sequence numbers began again"
        " at 0"))] = 0
    status: Literal["final", "tentative", "retracted"]
    sample_index: Annotated[int, Meta(ge=0, description="segmentation-rate sample index of the change point")]
    time_s: Annotated[float, Meta(description="stream time of the change point")]
    segment_start_index: NonNegative
    segment_start_s: float
    segment_end_index: Annotated[int, Meta(ge=0, description="exclusive end of the closed segment (= sample_index)")]
    segment_end_s: float
    centre: Annotated[int, Meta(ge=0, le=3, description=(
        "winning speed-model centre (1, 2, 3 = 1/4, 1/2, 3/4; 0 for MCI)"))]
    posterior: Annotated[float, Meta(ge=0, le=1)]
    forced: Annotated[bool, Meta(description="nothing settled within the maximum segment length")]
    emitted_at_s: Annotated[float, Meta(description="stream time of the sample whose arrival decided the event")]
    detection_delay_s: Annotated[float, Meta(description="emitted_at_s - time_s")]
    sample_rate_hz: Annotated[float, Meta(gt=0, description="segmentation rate the indices count")]
    trigger_frame_number: Annotated[int, Meta(ge=0, description="source frame whose arrival decided the event")]
    processing_latency_ms: Annotated[float, Meta(ge=0, description=(
        "wall clock from the triggering frame's arrival to just before publication"))]
    label: Annotated[str, Meta(min_length=1, description=(
        "name of the closed building block: the nearest gallery class, or 'unknown' when farther from every example "
        "than the gallery's threshold; omitted without a gallery"))] | None = None
    label_distance: Annotated[float, Meta(ge=0, description=(
        "distance (mm) from the segment to the nearest example of the nearest class"))] | None = None
    runner_up: Annotated[str, Meta(min_length=1, description=(
        "the next class (for 'unknown': the nearest class)"))] | None = None
    runner_up_distance: Annotated[float, Meta(ge=0, description=(
        "distance (mm) to the runner-up class's nearest example"))] | None = None
    wall_time_ns: Annotated[int, Meta(ge=0, description=(
        "wall clock (ns since the epoch) just before publication, to align events with a receiver's own "
        "clock"))] | None = None

    @classmethod
    def from_change_point(
        cls, point: ChangePoint, *, rig: str, sequence: int, epoch: int, sample_rate_hz: float,
        trigger_frame_number: int, processing_latency_ms: float, run_id: int = 0,
        name: tuple[str, float, str, float] | None = None,
    ) -> SegmentEvent:
        """``name``: the closed segment's ``(label, label_distance, runner_up, runner_up_distance)``."""
        # The naming fields come together with a gallery (``vmci serve --gallery``), else stay None (omitted).
        label, label_distance, runner_up, runner_up_distance = (None, None, None, None) if name is None else name
        return cls(
            rig=rig, sequence=sequence, epoch=epoch, run_id=run_id, status=point.status,
            sample_index=point.sample_index, time_s=point.time_s, segment_start_index=point.segment_start_index,
            segment_start_s=point.segment_start_s, segment_end_index=point.sample_index,
            segment_end_s=point.time_s, centre=point.centre, posterior=min(max(point.posterior, 0.0), 1.0),
            forced=point.forced, emitted_at_s=point.emitted_at_s, detection_delay_s=point.detection_delay_s,
            sample_rate_hz=sample_rate_hz, trigger_frame_number=trigger_frame_number,
            processing_latency_ms=max(processing_latency_ms, 0.0), label=label, label_distance=label_distance,
            runner_up=runner_up, runner_up_distance=runner_up_distance,
        )


class SegmentForecast(Message, frozen=True, kw_only=True):
    """When the open building block will end, published on ``vmci/<rig>/forecasts`` at every segmentation step
    after its speed peak (docs/design.md §5.1). It used no sample after ``sample_index``; a later forecast of the
    same segment (same ``segment_start_index``) supersedes it."""

    kind: Literal["segment_forecast"] = "segment_forecast"
    rig: RigName
    epoch: Annotated[int, Meta(ge=0, description="segmenter restart counter (see segment_event)")]
    run_id: Annotated[int, Meta(ge=0, description="segmenter run (see stream_started)")] = 0
    sample_index: Annotated[int, Meta(ge=0, description=(
        "segmentation-rate sample the forecast was issued at: the newest it used"))]
    issued_at_s: Annotated[float, Meta(description="stream time of that sample")]
    segment_start_index: Annotated[int, Meta(ge=0, description="first sample of the open building block")]
    segment_start_s: Annotated[float, Meta(description="stream time of the open building block's start")]
    peak_s: Annotated[float, Meta(description="stream time of its speed peak, which has passed")]
    end_s: Annotated[float, Meta(description="forecast stream time of its end")]
    lower_s: Annotated[float, Meta(description="the interval's lower end (not before issued_at_s)")]
    upper_s: Annotated[float, Meta(description="the interval's upper end")]
    probability: Annotated[float, Meta(gt=0, lt=1, description=(
        "how often the interval should hold the end (calibrated on labelled demonstrations)"))]
    sample_rate_hz: Annotated[float, Meta(gt=0, description="segmentation rate the indices count")]
    trigger_frame_number: Annotated[int, Meta(ge=0, description="source frame whose arrival completed the sample")]
    wall_time_ns: Annotated[int, Meta(ge=0, description=(
        "wall clock (ns since the epoch) just before publication"))] | None = None

    @classmethod
    def from_forecast(cls, forecast: EndForecast, *, rig: str, epoch: int, run_id: int, sample_rate_hz: float,
                      trigger_frame_number: int) -> SegmentForecast:
        return cls(rig=rig, epoch=epoch, run_id=run_id, sample_index=forecast.sample_index,
                   issued_at_s=forecast.issued_at_s, segment_start_index=forecast.segment_start_index,
                   segment_start_s=forecast.segment_start_s, peak_s=forecast.peak_s, end_s=forecast.end_s,
                   lower_s=forecast.lower_s, upper_s=forecast.upper_s, probability=forecast.probability,
                   sample_rate_hz=sample_rate_hz, trigger_frame_number=trigger_frame_number)


class Percentiles(Message, frozen=True, kw_only=True):
    count: NonNegative
    p50: float | None = None
    p99: float | None = None
    max: float | None = None


class _RejectionCounts(Message, frozen=True, kw_only=True):
    """Counters by rejection kind that compare, and test true, like the ``{kind: count}`` dict of the kinds that
    occurred (what the service counts in), so a receiver can treat them as one."""

    def counts(self) -> dict[str, int]:
        """The kinds that occurred, with their counts."""
        return {kind: count for kind in self.__struct_fields__ if (count := getattr(self, kind))}

    def __eq__(self, other: object) -> bool:
        # Equal to the {kind: count} dict of the kinds that occurred, as the counters it is built from.
        if isinstance(other, Mapping):
            return self.counts() == dict(other)
        if type(other) is type(self):
            return self.counts() == other.counts()
        return NotImplemented

    def __hash__(self) -> int:
        return hash(tuple(self.counts().items()))

    def __bool__(self) -> bool:
        return any(getattr(self, kind) for kind in self.__struct_fields__)


def _counters(name: str, kinds: Mapping[str, str], doc: str) -> type[_RejectionCounts]:
    # One counter field per kind (a map of kinds would be a JSON object without ``properties``, which Foxglove
    # cannot read); converts from a {kind: count} dict too.
    fields = [(kind, Annotated[int, Meta(ge=0, description=meaning)], 0) for kind, meaning in kinds.items()]
    counters = msgspec.defstruct(name, fields,
                                 bases=(_RejectionCounts,), module=__name__, namespace={"__doc__": doc})
    # defstruct's stub returns type[Struct]; the class it builds subclasses the bases given.
    return cast("type[_RejectionCounts]", counters)


if TYPE_CHECKING:
    # The generated classes' fields are not known before they are built: to a type checker they are the base.
    RejectionCounts: TypeAlias = _RejectionCounts
    ServiceRefusalCounts: TypeAlias = _RejectionCounts
else:
    RejectionCounts = _counters("RejectionCounts", PAYLOAD_ERROR_KINDS,
                                "Rejected payloads by kind (see schemas/README.md).")
    """One counter field per rejection kind, generated from ``PAYLOAD_ERROR_KINDS``."""

    ServiceRefusalCounts = _counters("ServiceRefusalCounts", SERVICE_REFUSAL_KINDS,
                                     "Payloads the service refused before any rig, by kind (see schemas/README.md).")
    """One counter field per service refusal kind (``SERVICE_REFUSAL_KINDS``)."""


class Metrics(Message, frozen=True, kw_only=True):
    """Periodic health of one rig's stream in the segmenter; counters are totals since the service started."""

    kind: Literal["metrics"] = "metrics"
    rig: RigName
    sequence: NonNegative
    wall_time_ns: int
    interval_s: Annotated[float, Meta(ge=0, description="wall time the percentiles cover")]
    epoch: NonNegative
    run_id: Annotated[int, Meta(ge=0, description="segmenter run (see stream_started)")] = 0
    frames_in: Annotated[int, Meta(ge=0, description="payloads received on the rig's frames key")]
    frames_accepted: NonNegative
    dropped: Annotated[int, Meta(ge=0, description=(
        "frames missing from the rig's frame-number sequence: dropped from a full queue in the service (oldest first), "
        "or lost before it"))]
    occluded_frames: Annotated[int, Meta(ge=0, description="accepted frames whose hand marker was occluded (NaN)")]
    gaps: Annotated[int, Meta(ge=0, description="occlusion gaps: bridged, or long enough to restart the segmenter")]
    rejected: Annotated[RejectionCounts, Meta(
        description="rejected payloads by kind (see schemas/README.md)")]
    queue_depth: Annotated[int, Meta(ge=0, description=(
        "payloads of this rig waiting in its own queue in the service now"))]
    queue_capacity: Annotated[int, Meta(ge=1, description=(
        "bytes the service's queues hold at most, all rigs together (its queue_bytes)"))]
    queue_bytes: Annotated[int, Meta(ge=0, description=(
        "bytes the service's queues hold now, all rigs together, each payload with its overhead"))] = 0
    queue_dropped: Annotated[int, Meta(ge=0, description=(
        "payloads of this rig dropped (oldest first) from the service's full queues; their frames count in dropped "
        "too"))] = 0
    events_published: NonNegative
    processing_us: Annotated[Percentiles, Meta(description="per-frame decode + segmenter time over the interval")]
    frame_latency_ms: Annotated[Percentiles, Meta(description=(
        "frame arrival to the end of its processing (queueing included)"))]
    latency_ms: Annotated[Percentiles, Meta(description=(
        "triggering frame's arrival to event publication over the interval"))]
    alive_particles: Annotated[int, Meta(ge=0, description="hypotheses the rig's segmenter keeps now")]
    state_bytes: Annotated[int, Meta(ge=0, description="segmenter state memory of the rig")]
    service_refused: Annotated[ServiceRefusalCounts, Meta(description=(
        "service-wide payloads refused before reaching any rig, by kind (non-literal rig keys, rigs beyond the "
        "live-rig cap; schemas/README.md)"))] = msgspec.field(default_factory=ServiceRefusalCounts)
    live_rigs: Annotated[int, Meta(ge=0, description="rigs the service holds state for now")] = 0


class DemoScore(Message, frozen=True, kw_only=True):
    """The paper protocol's counts and ratios of one demonstration (its scoring's ``Score`` without the matches)."""

    tp: Annotated[int, Meta(ge=0, description="true positives")]
    fp: Annotated[int, Meta(ge=0, description="false positives")]
    fn: Annotated[int, Meta(ge=0, description="false negatives")]
    precision: float
    recall: float
    f1: float


class DeadlineScore(Message, frozen=True, kw_only=True):
    """F1 of a demonstration when only the final events decided within a deadline count."""

    deadline_s: Annotated[float, Meta(gt=0, description=(
        "stream seconds to a decision: from its change point (f1_at_delay), or from the labelled boundary it "
        "matches (f1_at_deadline)"))]
    f1: float


class ConfusionCount(Message, frozen=True, kw_only=True):
    """One cell of a confusion matrix: how many segments of a labelled class were given a name."""

    labelled: Annotated[str, Meta(description="the class of the labelled span the segment overlaps most")]
    named: Annotated[str, Meta(description="the name the segment got (a class or unknown)")]
    count: NonNegative


class NameScores(Message, frozen=True, kw_only=True):
    """How the building blocks of a demonstration were named: each final segment against the class of the
    labelled span it overlaps most (segments overlapping none, or mostly ``idle``, are not scored)."""

    segments_scored: NonNegative
    accuracy_detected_segments: Annotated[float, Meta(ge=0, le=1, description=(
        "share named right (0 when none scored)"))]
    macro_f1: Annotated[float, Meta(ge=0, le=1, description="mean F1 over the true classes")]
    confusion: Annotated[list[ConfusionCount], Meta(description=(
        "every cell of the confusion matrix, row by row (a list, not a map, so that Foxglove reads the schema)"))]
    true_segments: Annotated[int, Meta(ge=0, description=(
        "labelled building blocks named by the evaluator's own gallery (0 without one)"))] = 0
    true_segments_named_right: NonNegative = 0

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


class EvaluatorDrops(Message, frozen=True, kw_only=True):
    """What the live evaluator gave up or refused, so that a report says what its score could not see: the
    evaluator's memory is bounded (docs/reliability.md, "A bounded evaluator"), and what did not fit is counted
    here rather than lost silently."""

    events: Annotated[int, Meta(ge=0, description=(
        "final events of this stream not scored: beyond MAX_EVENTS_PER_STREAM, or its stream given up (the "
        "limits are vmci_stream.evaluation.live's)"))] = 0
    points_decimated: Annotated[int, Meta(ge=0, description=(
        "frames of this stream that are no point of its figure: at most PLOT_RATE_HZ points a second of stream "
        "time, whatever rate the frames claim, and every other one dropped beyond MAX_TRAJECTORY_POINTS or for the "
        "memory budget"))] = 0
    streams: Annotated[int, Meta(ge=0, description=(
        "this rig's streams given up since the evaluator took the rig on: beyond MAX_OPEN_STREAMS waiting for "
        "their end, or for the memory budget"))] = 0
    trajectories: Annotated[int, Meta(ge=0, description=(
        "this rig's source-ended trajectories given up before their stream was scored (beyond MAX_OPEN_STREAMS)"))] = 0
    labels: Annotated[int, Meta(ge=0, description=(
        "this rig's labels given up before their stream came (beyond MAX_OPEN_STREAMS, or for the memory "
        "budget)"))] = 0
    undecodable: Annotated[int, Meta(ge=0, description="this rig's payloads that were no vmci message")] = 0
    inbox: Annotated[int, Meta(ge=0, description=(
        "payloads of all rigs dropped, oldest first, from the evaluator's inbox since it started (it fell behind)"))
    ] = 0
    too_many_rigs: Annotated[int, Meta(ge=0, description=(
        "payloads of new rigs refused since the evaluator started, beyond the rigs it holds at most"))] = 0
    admission_limited: Annotated[int, Meta(ge=0, description=(
        "payloads of new rigs refused since the evaluator started, beyond the new rigs a second it takes on"))] = 0
    rigs_abandoned: Annotated[int, Meta(ge=0, description=(
        "rigs forgotten since the evaluator started with something still waiting to be scored (silent too long)"))
    ] = 0
    undecodable_new_rigs: Annotated[int, Meta(ge=0, description=(
        "payloads of rigs not taken on that were no vmci message, since the evaluator started: they take no rig's "
        "place"))] = 0
    failed: Annotated[int, Meta(ge=0, description=(
        "payloads of any rig whose handling failed (a defect, logged once), since the evaluator started"))] = 0


class EvaluationReport(Message, frozen=True, kw_only=True):
    """Scores of one demonstration with the paper protocol, published and written by the evaluator."""

    kind: Literal["evaluation_report"] = "evaluation_report"
    rig: str
    demo: str | None = None
    epoch: int
    tolerance_samples: int
    sample_rate_hz: float
    truth: Annotated[list[int], Meta(description=(
        "scored true change points (segmentation-rate samples); [] unlabelled"))]
    detected: Annotated[list[int], Meta(description="scored detected change points (final events)")]
    # The description outside the union: msgspec drops one on a struct inside it.
    score: Annotated[DemoScore | None, Meta(description=(
        "left out when no labels were published for the demonstration"))] = None
    events: Annotated[int, Meta(ge=0, description="final events received")]
    missing_sequences: Annotated[int, Meta(ge=0, description="gaps in the event sequence numbers (lost events)")]
    processing_latency_ms: Percentiles
    detection_delay_s: Percentiles
    f1_at_delay: Annotated[list[DeadlineScore], Meta(description=(
        "F1 at each decision deadline counted from the reported boundaries ([] unlabelled); at any delay it is "
        "score.f1"))] = msgspec.field(default_factory=list)
    f1_at_deadline: Annotated[list[DeadlineScore], Meta(description=(
        "F1 at each deadline counted from the labelled boundary an event matches (from its own reported one, "
        "matching none; [] unlabelled); at any delay it is score.f1"))] = msgspec.field(default_factory=list)
    label_delays_s: Annotated[list[float], Meta(description=(
        "per final event that matches a label: its emission less the label's time"))] = msgspec.field(
        default_factory=list)
    plot: Annotated[str, Meta(description="path of the PNG the evaluator wrote")] | None = None
    labels: Annotated[NameScores | None, Meta(description=(
        "the names the events carried, scored; omitted when they carried none or no labels came"))] = None
    confusion_plot: Annotated[str, Meta(description=(
        "path of the confusion-matrix PNG the evaluator wrote"))] | None = None
    dropped: Annotated[EvaluatorDrops, Meta(description=(
        "what the evaluator gave up or refused: of this stream, of its rig, and of all rigs since it started"))] = (
        msgspec.field(default_factory=EvaluatorDrops))


BridgeEvent = Literal[
    "connected", "disconnected", "stream_started", "end_of_stream", "gap", "frame_numbers_restarted", "error", "stats"
]


class BridgeCounters(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The Qualisys bridge's cumulative counters. Not frozen, unlike the messages: the bridge counts into one
    and publishes it inside each :class:`BridgeStatus`."""

    frames: NonNegative = 0
    """Frames published."""
    lost: NonNegative = 0
    """Frames missing from the frame-number sequence (QTM's drops, and the frames of connection outages)."""
    gaps: NonNegative = 0
    dropped: NonNegative = 0
    """Frames received but discarded because the publishing queue was full."""
    connections: NonNegative = 0
    disconnections: NonNegative = 0
    protocol_errors: NonNegative = 0


class BridgeStatus(Message, frozen=True, kw_only=True):
    """What ``vmci qualisys`` reports on ``vmci/<rig>/status``: its session with QTM, QTM's measurement, lost
    frames, errors, and its counters every status interval."""

    kind: Literal["bridge_status"] = "bridge_status"
    rig: RigName
    event: Annotated[BridgeEvent, Meta(description=(
        "connected / disconnected (the TCP session with QTM), stream_started / end_of_stream (QTM's measurement), "
        "gap (frame numbers skipped), frame_numbers_restarted, error, stats (periodic)"))]
    time_ns: Annotated[int, Meta(description="wall-clock time of the bridge when it published this")]
    frame_number: Annotated[int, Meta(description=(
        "the last frame number seen (for a gap: the first one after it); omitted before the first frame"))] | None = None
    lost: Annotated[NonNegative, Meta(description="frames lost in this gap")] = 0
    detail: Annotated[str, Meta(description="for an error, a gap or an end of stream: what happened")] = ""
    counters: BridgeCounters


JSON_MESSAGES: dict[str, type[Message]] = {
    "labels": Labels,
    "end_of_stream": EndOfStream,
    "stream_started": StreamStarted,
    "segment_event": SegmentEvent,
    "segment_forecast": SegmentForecast,
    "metrics": Metrics,
    "evaluation_report": EvaluationReport,
    "bridge_status": BridgeStatus,
}


def _present(value: Any) -> Any:
    # Absent (None) values left out at every level, as the schemas promise.
    if isinstance(value, dict):
        return {name: _present(item) for name, item in value.items() if item is not None}
    if isinstance(value, list):
        return [_present(item) for item in value]
    return value


def _json_number(value: object) -> object:
    # A numpy scalar where a caller computed a value with numpy (np.float64 is a float, np.int64 is no int):
    # written as the number it is, as pydantic's coercion on construction did.
    if isinstance(value, float):
        return float(value)
    if isinstance(value, SupportsIndex):
        return operator.index(value)
    raise TypeError(f"{type(value).__name__} is not a JSON value")


def to_json_object(message: msgspec.Struct) -> dict[str, Any]:
    """``message`` as plain JSON values without its absent (None) fields, e.g. to write it beside others."""
    return _present(msgspec.to_builtins(message, enc_hook=_json_number))


def encode_message(message: msgspec.Struct) -> bytes:
    """The JSON payload of ``message``; absent (None) fields are left out, never null (Foxglove reads no null)."""
    return msgspec.json.encode(to_json_object(message))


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
) -> Labels | EndOfStream | StreamStarted | SegmentEvent | SegmentForecast | Metrics | EvaluationReport | BridgeStatus:
    """Any JSON message, chosen by its ``kind``; :class:`PayloadError` says why a payload is not one
    (``malformed`` for one too large or nested too deep, refused before parsing)."""
    raw = check_json_bounds(data)
    try:
        payload = msgspec.json.decode(raw)
    except msgspec.DecodeError as error:
        raise PayloadError("wrong_type", f"not JSON: {error}") from None
    kind = payload.get("kind") if isinstance(payload, dict) else None
    model = JSON_MESSAGES.get(kind) if isinstance(kind, str) else None
    if model is None:
        raise PayloadError("wrong_type", f"JSON without a known 'kind' (got {kind!r})")
    try:
        return msgspec.convert(payload, model)  # type: ignore[return-value]
    except msgspec.ValidationError as error:
        raise PayloadError("malformed", str(error)) from None
