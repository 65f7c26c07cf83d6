"""Wire messages of vmci-stream (pydantic models) and the frame encoding.

Owned by the streaming-service work (issue 3): this first version fixes the
Python API the other parts rely on. ``encode_frame``/``decode_frame`` are the
only way frames are put on or taken off the wire.
"""

from __future__ import annotations

import json
import math

from pydantic import BaseModel, ConfigDict, Field


class PayloadError(ValueError):
    """A payload on a vmci key that cannot be decoded into its message; ``kind`` names the problem."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


class MocapFrame(BaseModel):
    """One motion-capture frame: marker positions in millimetres, NaN where occluded."""

    model_config = ConfigDict(frozen=True)

    rig: str = Field(min_length=1)
    frame_number: int = Field(ge=0)
    time_ns: int = Field(description="source timestamp of the frame, integer nanoseconds")
    markers: dict[str, tuple[float, float, float]]


def encode_frame(frame: MocapFrame) -> bytes:
    payload = frame.model_dump()
    payload["markers"] = {
        name: [None if math.isnan(c) else c for c in xyz] for name, xyz in frame.markers.items()
    }
    return json.dumps(payload, separators=(",", ":")).encode()


def decode_frame(data: bytes) -> MocapFrame:
    try:
        payload = json.loads(data)
        payload["markers"] = {
            name: tuple(math.nan if c is None else c for c in xyz) for name, xyz in payload["markers"].items()
        }
        return MocapFrame.model_validate(payload)
    except (ValueError, TypeError, KeyError, AttributeError) as error:
        raise PayloadError("malformed_frame", str(error)) from error
