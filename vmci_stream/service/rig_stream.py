"""One rig's stream inside the segmenter service: payloads in, segment events, forecasts and metrics out.

Everything ``vmci serve`` computes lives here, free of Zenoh and asyncio, so
that the service only moves bytes: it hands each payload of
``vmci/<rig>/frames`` with its arrival time to :meth:`RigStream.handle` and
publishes what comes back.
"""

from __future__ import annotations

import time
from array import array
from collections import Counter
from dataclasses import dataclass, replace

from vmci_stream.errors import InputError
from vmci_stream.events import ChangePoint, EndForecast
from vmci_stream.labelling.classifier import NearestNeighbour, StreamLabeller, history_samples
from vmci_stream.params import SegmenterParams
from vmci_stream.service.pace import WallClockPace
from vmci_stream.service.percentiles import percentiles
from vmci_stream.stream.pipeline import DEFAULT_FORECAST, MAX_TABLE_BYTES, ForecastParams, StreamSegmenter
from vmci_stream.wire.frames import FRAME_MAGIC, MarkerDecoder, MarkerSample, held_ns
from vmci_stream.wire.messages import (
    EndOfStream,
    Metrics,
    Percentiles,
    RejectionCounts,
    SegmentEvent,
    SegmentForecast,
    ServiceRefusalCounts,
    StartReason,
    StreamStarted,
    decode_message,
)
from vmci_stream.wire.rejections import PayloadError


class Samples:
    """Per-frame measurements: those of the current metrics interval, and a bounded record of the run.

    Adding is one append (it happens for every frame) to a typed array: unlike
    a list of ints, it is one object for the garbage collector, whose full
    passes would otherwise walk millions of entries and stall every rig for
    tens of milliseconds. The run record takes the interval's values when the
    interval ends and beyond ``limit`` keeps every other value, so the
    percentiles of a long run stay representative in bounded memory.
    """

    def __init__(self, scale: float = 1.0, limit: int = 1 << 14) -> None:
        self.scale = scale
        self.interval = array("q")
        self._run = array("q")
        self._stride = 1
        self._limit = limit

    def add(self, value: int) -> None:
        if len(self.interval) < self._limit:
            self.interval.append(value)

    def take(self) -> Percentiles:
        """Percentiles of the interval (scaled); starts the next one."""
        summary = percentiles(self.interval, self.scale)
        self._run.extend(self.interval[:: self._stride])
        while len(self._run) > self._limit:
            self._run = self._run[::2]
            self._stride *= 2
        self.interval = array("q")
        return summary

    def run_values(self) -> list[float]:
        """Scaled values of the whole run so far, the current interval included."""
        return [v * self.scale for v in (*self._run, *self.interval[:: self._stride])]


@dataclass(frozen=True)
class Outcome:
    """What one payload produced, to publish in this order: the announcement of a fresh stream, events,
    the stream's end marker; and the forecasts of the open segment's end (on their own key)."""

    started: StreamStarted | None = None
    events: tuple[SegmentEvent, ...] = ()
    forecasts: tuple[SegmentForecast, ...] = ()
    end: EndOfStream | None = None
    rejected: PayloadError | None = None
    first_of_kind: bool = False
    previous: Outcome | None = None
    """Published before this one: the end of the stream that this payload's stream replaces, or what the
    earlier frames of the same payload produced."""
    arrival_ns: int = 0
    """The triggering frame's arrival (``perf_counter_ns``): for a frame sent with later ones, the payload's
    arrival less the source time between it and the payload's last frame (see :meth:`RigStream.handle`)."""

    def in_order(self) -> list[Outcome]:
        """This outcome and those to be published before it (:attr:`previous`), in publication order."""
        chain: list[Outcome] = []
        link: Outcome | None = self
        while link is not None:
            chain.append(link)
            link = link.previous
        return chain[::-1]


def _after(earlier: Outcome | None, later: Outcome) -> Outcome:
    """``later`` to be published after ``earlier`` (and after what ``later`` itself publishes first)."""
    if earlier is None:
        return later
    return replace(later, previous=earlier if later.previous is None else _after(earlier, later.previous))


NOTHING = Outcome()
"""The outcome of most frames; shared, so that the per-frame path allocates nothing for it."""


class RigStream:
    """The state of one rig: its segmenter, its counters, its sequence numbers.

    ``run_id`` tells this service run apart from earlier ones (default: the wall clock now), so that a
    receiver seeing sequence numbers start again at 0 knows the segmenter restarted rather than lost events.
    With a ``classifier`` (a gallery's), each event names the building block it closes.

    The stream's clock is the latest accepted frame's time. A frame is refused when its time is not after
    it (``time_backwards``) or runs ahead of it by more than ``max_time_jump_s`` beyond what the wall time
    since that frame's arrival, or the frames between their numbers, account for (``time_jump``): one forged
    frame far in the future would otherwise make every later real frame look old. When
    ``clock_change_frames`` refused frames in a row agree with each other (each after the previous, none
    jumping), the source's clock did change: the stream ends and a new one starts from the latest of them
    (reason ``clock_changed``). So a forged frame whose number agrees with its time costs the rig at most
    ``clock_change_frames - 1`` refused frames and a new stream; only authentication stops it.

    With ``max_lead_s``, frames whose stream time runs further ahead of the wall clock are refused
    (``ahead_of_wall_clock``, :class:`~vmci_stream.service.pace.WallClockPace`); None lets the stream run at any
    pace (a recording replayed faster than real time).

    With ``forecast`` (by default the defaults; None: none), each segmentation step after the open segment's speed
    peak also forecasts the segment's end (:class:`~vmci_stream.wire.messages.SegmentForecast`, in
    :attr:`Outcome.forecasts`); not with MCI, nor at a rate where the forecast's table would exceed its limit
    (:meth:`~vmci_stream.model.forecast.ForecastParams.table_bytes`).
    """

    def __init__(self, rig: str, params: SegmenterParams, hand_marker: str, default_rate_hz: float | None,
                 run_id: int | None = None, *, max_time_jump_s: float = 1.0, clock_change_frames: int = 10,
                 max_lead_s: float | None = None, classifier: NearestNeighbour | None = None,
                 forecast: ForecastParams | None = DEFAULT_FORECAST) -> None:
        self.rig = rig
        # MCI has no speed model to forecast with, and at a high segmentation rate the bell table is too large.
        self.forecast = forecast if (forecast is not None and params.method == "vmci"
                                     and forecast.table_bytes(params.rate_hz) <= MAX_TABLE_BYTES) else None
        self.classifier = classifier
        self._labeller: StreamLabeller | None = None
        self.run_id = time.time_ns() if run_id is None else run_id
        self.params = params
        self.hand_marker = hand_marker
        self.default_rate_hz = default_rate_hz
        self.epoch = 0
        self.frames_in = 0
        self.frames_accepted = 0
        self.occluded_frames = 0
        self.events_published = 0
        self.forecasts_made = 0
        """Forecasts in the outcomes so far (none for the payloads handled without ``forecast``)."""
        self.dropped = 0
        """Frames missing from the rig's frame-number sequence: dropped by the service's full queue, or lost
        before it (a source's own holes, such as QTM's, count too)."""
        self.rejected: Counter[str] = Counter()
        # perf_counter_ns differences, scaled when summarised.
        self.processing_us = Samples(1e-3)
        """Per frame: decoding and segmenting it."""
        self.frame_latency_ms = Samples(1e-6)
        """Per frame: from its arrival (Zenoh's reception stamp; for a frame held by the source to be sent with
        later ones, from when it would have arrived alone) to the end of its processing, queueing included."""
        self.latency_ms = Samples(1e-6)
        """Per event: from the triggering frame's arrival to the event's publication."""
        self.last_payload_ns = time.perf_counter_ns()
        """Arrival of the latest payload of any kind (``perf_counter_ns``)."""
        self._decoder = MarkerDecoder(hand_marker)
        self._segmenter: StreamSegmenter | None = None
        self._start_reason: StartReason = "service_started"
        self._announced = False
        self._epoch_frames = 0
        self._last_time_ns: int | None = None
        self._last_arrival_ns = 0
        self._last_taken_ns = 0
        self._last_frame_number = 0
        self._rejected_since_accepted = 0
        self._max_jump_ns = round(max_time_jump_s * 1e9)
        self._clock_change_frames = clock_change_frames
        self._pace = None if max_lead_s is None else WallClockPace(max_lead_s)
        self._disagreeing = 0
        """Frames in a row refused by the clock that agree with each other."""
        self._disagreeing_time_ns = 0
        self._disagreeing_arrival_ns = 0
        self._disagreeing_frame = 0
        self._sequence = 0
        self._metrics_sequence = 0
        self._at_metrics = (-1, -1)
        """``frames_in`` and ``epoch`` when the last metrics were taken."""
        self._gaps_before = 0
        self._forecasting = True

    # ------------------------------------------------------------ payloads
    def handle(self, payload: bytes, arrival_ns: int, *, forecast: bool = True) -> Outcome:
        """One payload of the rig's frames key, ``arrival_ns`` its ``perf_counter_ns`` arrival stamp; without
        ``forecast``, its steps forecast nothing (the service is behind: a later payload's forecasts supersede them).

        A payload of several frames is taken frame by frame, as if each had come alone: the outcomes of its
        frames are chained in order (:attr:`Outcome.previous`). The frames were held by their source, so
        each one's latency counts from when it would have arrived alone: the payload's arrival less the
        source time from it to the payload's last frame (:func:`~vmci_stream.wire.frames.held_ns`, bounded
        so that forged times cannot skew the figures further). The clock checks use the payload's own arrival.
        """
        started = time.perf_counter_ns()
        self.last_payload_ns = arrival_ns
        self._forecasting = forecast
        samples: list[MarkerSample] = []
        try:
            if payload[:1] == b"{":
                outcome = self._end_of_stream(payload, arrival_ns)
            elif payload[:4] != FRAME_MAGIC:
                raise PayloadError("wrong_type", f"not a VMF1 frame nor JSON (starts with {bytes(payload[:8])!r})")
            else:
                samples = self._decoder.decode_all(payload)
        except PayloadError as error:
            outcome = self._rejection(error)
        if not samples:  # one message: an end of stream, or a payload refused whole
            self.frames_in += 1
            self._measure(started, arrival_ns)
            return outcome
        last_time_ns = samples[-1].time_ns
        combined: Outcome | None = None
        for sample in samples:
            self.frames_in += 1
            held = held_ns(sample.time_ns, last_time_ns)
            try:
                outcome = self._frame(sample, arrival_ns, arrival_ns - held)
            except PayloadError as error:
                outcome = self._rejection(error)
            if outcome is not NOTHING:
                combined = _after(combined, outcome)
            started = self._measure(started, arrival_ns - held)
        return NOTHING if combined is None else combined

    def _measure(self, started: int, arrival_ns: int) -> int:
        """Record one frame's processing (since ``started``) and latency; returns now."""
        done = time.perf_counter_ns()
        self.processing_us.add(done - started)
        self.frame_latency_ms.add(done - arrival_ns)
        return done

    def _rejection(self, error: PayloadError) -> Outcome:
        first = error.kind not in self.rejected
        self.rejected[error.kind] += 1
        self._rejected_since_accepted += 1
        return Outcome(rejected=error, first_of_kind=first)

    def _frame(self, sample: MarkerSample, arrival_ns: int, latency_from_ns: int) -> Outcome:
        if sample.rig != self.rig:
            raise PayloadError("rig_mismatch", f"frame of rig {sample.rig!r} on the key of rig {self.rig!r}")
        last_time_ns = self._last_time_ns
        if last_time_ns is not None:
            if sample.time_ns <= last_time_ns:
                return self._against_clock(sample, arrival_ns, latency_from_ns, PayloadError(
                    "time_backwards", f"frame {sample.frame_number} at {sample.time_ns} ns, not after the "
                                      f"previous frame's {last_time_ns} ns"))
            if self._jumps(sample, arrival_ns, last_time_ns, self._last_arrival_ns, self._last_frame_number):
                return self._against_clock(sample, arrival_ns, latency_from_ns, PayloadError(
                    "time_jump", f"frame {sample.frame_number} at {sample.time_ns} ns, "
                                 f"{(sample.time_ns - last_time_ns) / 1e9:.3g} s after the previous frame, which "
                                 f"arrived {(arrival_ns - self._last_arrival_ns) / 1e9:.3g} s before it and is "
                                 f"{sample.frame_number - self._last_frame_number} frame(s) earlier"))
        segmenter = self._segmenter_for(sample.rate_hz or self.default_rate_hz)
        pace = self._pace
        if pace is not None and not pace.admits(sample.time_ns, arrival_ns=arrival_ns, now_ns=time.perf_counter_ns(),
                                                period_ns=round(1e9 / segmenter.source_rate_hz)):
            raise PayloadError("ahead_of_wall_clock", f"frame {sample.frame_number}: the stream's time would run more "
                                                      f"than {pace.max_lead_ns / 1e9:g} s ahead of the wall clock (max_lead_s; "
                                                      f"a recording replayed faster than real time needs its rig "
                                                      f"in unpaced_rigs: vmci serve --unpaced-rig)")
        position = sample.position_mm
        segmenter.forecasting = self._forecasting
        try:
            points = segmenter.push(sample.time_ns / 1e9, position)
        except InputError as error:
            raise PayloadError("rejected_by_engine", str(error)) from None
        self._last_time_ns = sample.time_ns
        self._last_arrival_ns = arrival_ns
        self._last_taken_ns = time.perf_counter_ns()
        self._disagreeing = 0
        if self._epoch_frames and sample.frame_number > self._last_frame_number and last_time_ns is not None:
            # A payload rejected since the last accepted frame took one of the numbers in between.
            missing = sample.frame_number - self._last_frame_number - 1 - self._rejected_since_accepted
            # More missing frames than the time between the two could hold is a new numbering, not drops:
            # one frame numbered 2**32 - 1 would otherwise count four billion of them.
            if missing <= 1.5 * (sample.time_ns - last_time_ns) * segmenter.source_rate_hz / 1e9 + 2:
                self.dropped += max(0, missing)
        self._rejected_since_accepted = 0
        self._last_frame_number = sample.frame_number
        self.frames_accepted += 1
        self._epoch_frames += 1
        if position[0] != position[0]:  # NaN: occluded (the decoder admits all three NaN or none)
            self.occluded_frames += 1
        forecasts = self._forecasts(segmenter.forecasts) if segmenter.forecasts else ()
        if not self._announced:
            self._announced = True
            started = StreamStarted(rig=self.rig, run_id=self.run_id, epoch=self.epoch, sequence=self._sequence,
                                    reason=self._start_reason, first_frame_number=sample.frame_number,
                                    first_time_ns=sample.time_ns)
            return Outcome(started=started, events=self._events(points, latency_from_ns), forecasts=forecasts,
                           arrival_ns=latency_from_ns)
        if not points and not forecasts:
            return NOTHING
        return Outcome(events=self._events(points, latency_from_ns), forecasts=forecasts, arrival_ns=latency_from_ns)

    def _jumps(self, sample: MarkerSample, arrival_ns: int, since_time_ns: int, since_arrival_ns: int,
               since_frame_number: int) -> bool:
        """Whether a frame's time runs ahead of an earlier frame's by more than ``max_time_jump_s`` beyond what
        either the wall time between their arrivals or the frames between their numbers account for: a
        live source stays within the first, a recording replayed faster than real time within the second."""
        rate_hz = self._segmenter.source_rate_hz if self._segmenter is not None else (
            sample.rate_hz or self.default_rate_hz)
        numbered_ns = (sample.frame_number - since_frame_number) * 1e9 / rate_hz if rate_hz else 0.0
        explained_ns = max(arrival_ns - since_arrival_ns, numbered_ns, 0)
        return sample.time_ns - since_time_ns - explained_ns > self._max_jump_ns

    def _against_clock(self, sample: MarkerSample, arrival_ns: int, latency_from_ns: int,
                       refusal: PayloadError) -> Outcome:
        """A frame the stream's clock refuses: refused, unless it completes a run of ``clock_change_frames``
        that agree with each other, which restarts the stream on the new clock with this frame."""
        agrees = self._disagreeing and sample.time_ns > self._disagreeing_time_ns and not self._jumps(
            sample, arrival_ns, self._disagreeing_time_ns, self._disagreeing_arrival_ns, self._disagreeing_frame)
        self._disagreeing = self._disagreeing + 1 if agrees else 1
        self._disagreeing_time_ns, self._disagreeing_arrival_ns = sample.time_ns, arrival_ns
        self._disagreeing_frame = sample.frame_number
        if self._disagreeing < self._clock_change_frames:
            raise refusal
        ended = self._end(None, latency_from_ns, reason="clock_changed")
        return replace(self._frame(sample, arrival_ns, latency_from_ns), previous=ended)

    def _segmenter_for(self, rate_hz: float | None) -> StreamSegmenter:
        if rate_hz is None:
            raise PayloadError("malformed", "the frame carries no rate_hz and the configuration no source_rate_hz")
        if self._segmenter is None:
            keep = history_samples(self.params.max_segment_samples) if self.classifier is not None else 0
            try:
                self._segmenter = StreamSegmenter(self.params, source_rate_hz=rate_hz, keep_samples=keep,
                                                  forecast=self.forecast)
            except InputError as error:
                raise PayloadError("rejected_by_engine", str(error)) from None
            if self.classifier is not None and self._segmenter.history is not None:
                self._labeller = StreamLabeller(self.classifier, self._segmenter.history,
                                                self.params.max_segment_samples)
        elif rate_hz != self._segmenter.source_rate_hz:
            raise PayloadError("malformed", f"source rate changed from {self._segmenter.source_rate_hz:g} to "
                                            f"{rate_hz:g} Hz mid-stream: send an end of stream first")
        return self._segmenter

    def _end_of_stream(self, payload: bytes, arrival_ns: int) -> Outcome:
        message = decode_message(payload)
        if not isinstance(message, EndOfStream):
            raise PayloadError("wrong_type", f"a {message.kind} message on the frames key")
        if message.rig != self.rig:
            raise PayloadError("rig_mismatch", f"end of stream of rig {message.rig!r} on the key of rig {self.rig!r}")
        return self._end(message.demo, arrival_ns, reason="end_of_stream")

    def expire(self, now_ns: int, idle_ns: int) -> Outcome | None:
        """End the stream when its last frame arrived, and was taken in, more than ``idle_ns`` before
        ``now_ns`` (``perf_counter_ns``): the sender is gone without an end of stream, so its last change
        points are flushed now, and whatever it sends next starts a new stream (its times may start again).

        Both times count: a service that lags (a flood, a loaded machine) takes in frames that arrived
        long ago, and a live stream must not end while its frames wait in the queue."""
        if not self._epoch_frames or now_ns - max(self._last_arrival_ns, self._last_taken_ns) <= idle_ns:
            return None
        return self._end(None, now_ns, reason="idle_timeout")

    def _end(self, demo: str | None, arrival_ns: int, *, reason: StartReason) -> Outcome:
        """End the stream (its last change points, then its end marker); the next frame starts one for ``reason``."""
        points: list[ChangePoint] = []
        forecasts: tuple[SegmentForecast, ...] = ()
        if self._segmenter is not None:
            points = self._segmenter.finish()
            forecasts = self._forecasts(self._segmenter.forecasts)
            self._gaps_before += self._segmenter_gaps()
        events = self._events(points, arrival_ns)
        end = EndOfStream(rig=self.rig, demo=demo, frames=self._epoch_frames, epoch=self.epoch, run_id=self.run_id,
                          sequence=self._sequence, timed_out=reason == "idle_timeout")
        self._new_epoch(reason)
        return Outcome(events=events, forecasts=forecasts, end=end, arrival_ns=arrival_ns)

    def _new_epoch(self, reason: StartReason) -> None:
        self._segmenter, self._labeller, self._last_time_ns, self._epoch_frames = None, None, None, 0
        self._disagreeing = 0
        if self._pace is not None:
            self._pace.new_stream()
        self._start_reason, self._announced = reason, False
        self.epoch += 1

    def _events(self, points: list[ChangePoint], arrival_ns: int) -> tuple[SegmentEvent, ...]:
        events = []
        for point in points:
            name = self._labeller.label(point) if self._labeller is not None else None
            events.append(SegmentEvent.from_change_point(
                point, rig=self.rig, sequence=self._sequence, epoch=self.epoch, run_id=self.run_id,
                sample_rate_hz=self.params.rate_hz, trigger_frame_number=self._last_frame_number,
                processing_latency_ms=(time.perf_counter_ns() - arrival_ns) / 1e6,
                name=None if name is None else (name.label, name.label_distance, name.runner_up,
                                                name.runner_up_distance),
            ))
            self._sequence += 1
        return tuple(events)

    def _forecasts(self, forecasts: list[EndForecast]) -> tuple[SegmentForecast, ...]:
        self.forecasts_made += len(forecasts)
        return tuple(SegmentForecast.from_forecast(
            forecast, rig=self.rig, epoch=self.epoch, run_id=self.run_id, sample_rate_hz=self.params.rate_hz,
            trigger_frame_number=self._last_frame_number) for forecast in forecasts)

    # ------------------------------------------------------------ after publication, metrics
    def published(self, arrival_ns: int, events: int) -> None:
        """``events`` events triggered by the payload that arrived at ``arrival_ns`` are out now."""
        latency = time.perf_counter_ns() - arrival_ns
        for _ in range(events):
            self.latency_ms.add(latency)
        self.events_published += events

    def abandon(self) -> None:
        """Drop the segmenter after it failed unexpectedly on the last payload (counted as ``segmenter_failed``):
        the next frame starts a new stream."""
        self.rejected["segmenter_failed"] += 1
        self._gaps_before += self._segmenter_gaps()
        self._new_epoch("segmenter_failed")

    def _segmenter_gaps(self) -> int:
        segmenter = self._segmenter
        return 0 if segmenter is None else segmenter.gaps_bridged + segmenter.restarts

    @property
    def quiet(self) -> bool:
        """Whether nothing arrived and no stream ended since the last metrics (they would repeat the last ones)."""
        return (self.frames_in, self.epoch) == self._at_metrics

    @property
    def open(self) -> bool:
        """Whether a stream is in progress (a frame accepted since the last end)."""
        return self._epoch_frames > 0

    def metrics(self, *, interval_s: float, queue_depth: int, queue_capacity: int, queue_bytes: int = 0,
                queue_dropped: int = 0,
                service_refused: dict[str, int] | None = None, live_rigs: int = 1) -> Metrics:
        """The rig's metrics now; starts the next percentile interval. ``service_refused`` and ``live_rigs``
        are the service's, repeated in every rig's metrics."""
        segmenter = self._segmenter
        message = Metrics(
            rig=self.rig, sequence=self._metrics_sequence, wall_time_ns=time.time_ns(), interval_s=interval_s,
            epoch=self.epoch, frames_in=self.frames_in, frames_accepted=self.frames_accepted, dropped=self.dropped,
            run_id=self.run_id, occluded_frames=self.occluded_frames, gaps=self._gaps_before + self._segmenter_gaps(),
            rejected=RejectionCounts(**self.rejected), queue_depth=queue_depth, queue_capacity=queue_capacity,
            queue_bytes=queue_bytes, queue_dropped=queue_dropped,            events_published=self.events_published, processing_us=self.processing_us.take(),
            frame_latency_ms=self.frame_latency_ms.take(), latency_ms=self.latency_ms.take(),
            alive_particles=0 if segmenter is None else segmenter.alive_particles,
            state_bytes=0 if segmenter is None else segmenter.state_bytes,
            service_refused=ServiceRefusalCounts(**(service_refused or {})), live_rigs=live_rigs,
        )
        self._metrics_sequence += 1
        self._at_metrics = (self.frames_in, self.epoch)
        return message
