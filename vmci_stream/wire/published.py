"""Any message that travels on the vmci keys, and the messages of one published payload.

A recorder, a viewer or a test receives ``(key, payload)`` from Zenoh; :func:`decode_published` turns it into
the messages it holds, whatever their kind.
"""

from __future__ import annotations

import msgspec

from vmci_stream.wire.frames import MocapFrame, decode_frames
from vmci_stream.wire.messages import (
    JSON_MESSAGES,
    BridgeStatus,
    EndOfStream,
    EvaluationReport,
    Labels,
    Metrics,
    SegmentEvent,
    SegmentForecast,
    StreamStarted,
    decode_message,
)

RecordedMessage = (MocapFrame | Labels | EndOfStream | StreamStarted | SegmentEvent | SegmentForecast | Metrics
                   | EvaluationReport | BridgeStatus)

KIND_OF_MODEL: dict[type[msgspec.Struct], str] = {**{model: kind for kind, model in JSON_MESSAGES.items()},
                                                  MocapFrame: "frame"}
"""The ``kind`` of each message type (a frame's is ``frame``: it has no JSON ``kind`` field on the wire)."""
USUAL_CHANNEL = {"frame": "frames", "end_of_stream": "frames", "labels": "labels", "stream_started": "segments",
                 "segment_event": "segments", "segment_forecast": "forecasts", "metrics": "metrics",
                 "evaluation_report": "report", "bridge_status": "status"}
"""The channel of ``vmci/<rig>/<channel>`` each kind is published on."""


def decode_published(key: str, payload: bytes) -> list[RecordedMessage]:
    """The messages of a payload published on ``key``: every frame of a frames payload, or one JSON message;
    :class:`~vmci_stream.wire.rejections.PayloadError` names what is wrong with a bad one."""
    if key.endswith("/frames") and payload[:1] != b"{":
        return list(decode_frames(payload))
    return [decode_message(payload)]
