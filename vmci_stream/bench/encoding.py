"""Measurement behind the frame wire encoding: JSON against the ``VMF1`` binary layout.

``python -m vmci_stream.bench.encoding`` prints the figures quoted in
``schemas/README.md``: payload size and per-frame encode/decode time for a
QTM-like frame (13 markers, like the pick-and-place recordings).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable

import msgspec
import numpy as np

from vmci_stream.io.qtm_tsv import HAND_MARKER
from vmci_stream.wire.frames import (
    MocapFrame,
    decode_frame,
    decode_marker,
    encode_frame,
    frame_from_json,
    frame_to_json,
)

QTM_MARKERS = [HAND_MARKER, "Shoulder", "Elbow", "Hand right", "Hand left", "Thumb", "Index", "Middle",
               "Back top", "Back right", "Back left", "Box back", "Box left"]


def sample_frame(marker_count: int = len(QTM_MARKERS)) -> MocapFrame:
    rng = np.random.default_rng(0)
    names = (QTM_MARKERS * (marker_count // len(QTM_MARKERS) + 1))[:marker_count]
    names = [name if i < len(QTM_MARKERS) else f"{name} {i}" for i, name in enumerate(names)]
    return MocapFrame(rig="rig1", frame_number=123456, time_ns=1_234_567_890_123, rate_hz=500.0,
                      markers={name: tuple(rng.normal(0.0, 500.0, 3).round(3).tolist()) for name in names})


def _plain_json_encode(frame: MocapFrame) -> bytes:
    payload = msgspec.structs.asdict(frame)
    payload["markers"] = {n: [None if math.isnan(c) else c for c in xyz] for n, xyz in frame.markers.items()}
    return json.dumps(payload, separators=(",", ":")).encode()


def _plain_json_hand(data: bytes) -> tuple[float, ...]:
    return tuple(json.loads(data)["markers"][HAND_MARKER])


def _per_call_us(function: Callable[[], object], repeats: int) -> float:
    best = math.inf
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(repeats):
            function()
        best = min(best, (time.perf_counter() - start) / repeats)
    return best * 1e6


def measure_frame_encodings(marker_count: int = len(QTM_MARKERS), repeats: int = 5000) -> dict[str, dict[str, float]]:
    """Size (bytes) and best-of-3 microseconds per call of each candidate encoding."""
    frame = sample_frame(marker_count)
    binary, validated_json, plain_json = encode_frame(frame), frame_to_json(frame), _plain_json_encode(frame)
    return {
        "binary VMF1": {
            "bytes": len(binary),
            "encode_us": _per_call_us(lambda: encode_frame(frame), repeats),
            "decode_frame_us": _per_call_us(lambda: decode_frame(binary), repeats),
            "decode_hand_us": _per_call_us(lambda: decode_marker(binary, HAND_MARKER), repeats),
        },
        "JSON, msgspec validated": {
            "bytes": len(validated_json),
            "encode_us": _per_call_us(lambda: frame_to_json(frame), repeats),
            "decode_frame_us": _per_call_us(lambda: frame_from_json(validated_json), repeats),
            "decode_hand_us": _per_call_us(lambda: frame_from_json(validated_json).markers[HAND_MARKER], repeats),
        },
        "JSON, plain json module": {
            "bytes": len(plain_json),
            "encode_us": _per_call_us(lambda: _plain_json_encode(frame), repeats),
            "decode_frame_us": _per_call_us(lambda: json.loads(plain_json), repeats),
            "decode_hand_us": _per_call_us(lambda: _plain_json_hand(plain_json), repeats),
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--markers", type=int, default=len(QTM_MARKERS))
    parser.add_argument("--repeats", type=int, default=5000)
    args = parser.parse_args()
    results = measure_frame_encodings(args.markers, args.repeats)
    print(f"{'encoding':28s} {'bytes':>6s} {'encode us':>10s} {'decode us':>10s} {'hand only us':>13s}")
    for name, row in results.items():
        print(f"{name:28s} {row['bytes']:6.0f} {row['encode_us']:10.2f} {row['decode_frame_us']:10.2f} "
              f"{row['decode_hand_us']:13.2f}")


if __name__ == "__main__":
    main()
