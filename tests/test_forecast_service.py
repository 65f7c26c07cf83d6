"""``vmci serve`` publishes the segment-end forecasts on ``vmci/<rig>/forecasts`` over real loopback Zenoh, and
``vmci record`` records them like every other channel."""

from __future__ import annotations

import asyncio
from collections import Counter
from pathlib import Path

import zenoh

from vmci_services.cli import main as vmci
from vmci_services.programs.record import Recorder
from vmci_services.programs.replay import replay
from vmci_services.programs.serve import SegmenterService
from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.io.recording.reader import read_recording
from vmci_stream.io.recording.replay import replay_plan
from vmci_stream.io.recording.writer import RecordingWriter
from vmci_stream.model.forecast import ForecastParams
from vmci_stream.service.config import ServiceConfig
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter
from vmci_stream.wire.messages import EndOfStream, SegmentForecast, decode_message
from vmci_stream.wire.published import RecordedMessage

from foxglove_reading import assert_foxglove_reads
from service_helpers import UNPACED, LoopbackSessions, running, subscribed, until


class CountingWriter(RecordingWriter):
    """A recording writer that counts what it wrote on each topic: when the recorder has written what."""

    def __init__(self, path: Path) -> None:
        super().__init__(path, chunk_bytes=16 * 1024)
        self.topics: Counter[str] = Counter()

    def write(self, message: RecordedMessage, log_time_ns: int, topic: str | None = None) -> None:
        super().write(message, log_time_ns, topic=topic)
        self.topics[topic or ""] += 1


def _content(forecast: SegmentForecast) -> tuple:
    """What the library forecast: the message less who sent it when."""
    return (forecast.epoch, forecast.sample_index, forecast.issued_at_s, forecast.segment_start_index,
            forecast.segment_start_s, forecast.peak_s, forecast.end_s, forecast.lower_s, forecast.upper_s,
            forecast.probability, forecast.sample_rate_hz, forecast.trigger_frame_number)


async def test_a_forecast_arrives_on_the_forecasts_key_as_the_library_made_it_and_is_recorded(
    dataset_dir: Path, endpoint: str, sessions: LoopbackSessions, tmp_path: Path
) -> None:
    imported = tmp_path / "demo.mcap"
    assert vmci(["import", str(dataset_dir / "subject2_run1.tsv"), "-o", str(imported)]) == 0
    source = read_recording(imported)
    # What the service computes from these frames: each forecast of the push of the frame that completed its sample.
    frames = source.frames()
    segmenter = StreamSegmenter(SegmenterParams(), source_rate_hz=frames[0].rate_hz or 60.0, forecast=ForecastParams())
    expected = []
    for frame in frames:
        segmenter.push(frame.time_ns / 1e9, frame.markers[HAND_MARKER])
        expected += [SegmentForecast.from_forecast(f, rig="rig1", epoch=0, run_id=0, sample_rate_hz=20.0,
                                                   trigger_frame_number=frame.frame_number)
                     for f in segmenter.forecasts]
    assert len(expected) > 50

    service = SegmenterService(sessions([endpoint]), ServiceConfig(unpaced_rigs=UNPACED, rigs=["rig1"]))
    client = sessions(connect=[endpoint])
    loop = asyncio.get_running_loop()
    forecasts: list[SegmentForecast] = []
    encodings: set[str] = set()
    ends: list[EndOfStream] = []

    def on_forecast(sample: zenoh.Sample) -> None:
        message = decode_message(sample.payload.to_bytes())
        loop.call_soon_threadsafe(forecasts.append, message)
        loop.call_soon_threadsafe(encodings.add, str(sample.encoding))

    def on_segments(sample: zenoh.Sample) -> None:
        message = decode_message(sample.payload.to_bytes())
        if isinstance(message, EndOfStream):
            loop.call_soon_threadsafe(ends.append, message)

    client.declare_subscriber("vmci/rig1/forecasts", on_forecast)
    client.declare_subscriber("vmci/rig1/segments", on_segments)
    output = tmp_path / "live.mcap"
    writer = CountingWriter(output)
    recorder = Recorder(sessions(connect=[endpoint]), writer, ["*"], flush_interval_s=0.2)
    async with running(service), running(recorder):
        await subscribed(client, "vmci/rig1/frames")
        # The client's subscriptions, and (a rig only the recorder's "*" covers) the recorder's, reach the service.
        for key in ("vmci/rig1/forecasts", "vmci/rig1/segments", "vmci/probe/forecasts"):
            await subscribed(service.session, key)
        await subscribed(client, "vmci/probe/frames")
        await replay(client, replay_plan(source, rig="rig1"), speed=4.0, wait_for=("frames", "labels"))
        await until(lambda: len(ends) == 1, 60, what="the end of stream on vmci/rig1/segments")
        # A service behind the rig (more of its payloads waiting) skips their forecasts: as many as it made.
        made = service.streams["rig1"].forecasts_made
        await until(lambda: len(forecasts) == made, 60, what=f"the {made} forecasts made, on vmci/rig1/forecasts")
        await until(lambda: writer.topics["vmci/rig1/forecasts"] == made, 60,
                    what="the recorder to have written every forecast")
    writer.close()
    run_id = service.streams["rig1"].run_id
    assert encodings == {str(zenoh.Encoding.APPLICATION_JSON)}
    assert all(f.rig == "rig1" and f.run_id == run_id and f.wall_time_ns for f in forecasts)
    # Each is the library's forecast of its sample, in order (on a quiet machine, every one of them: a loaded one
    # may leave the service behind the rig for a moment, and it skips what a waiting payload supersedes).
    by_sample = {f.sample_index: _content(f) for f in expected}
    assert forecasts and [f.sample_index for f in forecasts] == sorted({f.sample_index for f in forecasts})
    assert [_content(f) for f in forecasts] == [by_sample[f.sample_index] for f in forecasts]
    recorded = read_recording(output)
    assert [item.message for item in recorded.of_type(SegmentForecast)] == forecasts
    assert {item.topic for item in recorded.of_type(SegmentForecast)} == {"vmci/rig1/forecasts"}
    assert_foxglove_reads(output, {"vmci/rig1/forecasts"})
