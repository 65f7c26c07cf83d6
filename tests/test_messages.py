from __future__ import annotations

import json
import math
import struct

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vmci_stream.events import ChangePoint
from vmci_stream.wire.frames import (
    MocapFrame, decode_frame, decode_marker, encode_frame, frame_from_json, frame_to_json,
)
from vmci_stream.wire.messages import (
    EndOfStream, LabelSegmentModel, Labels, SegmentEvent, decode_message, encode_message,
)
from vmci_stream.wire.rejections import PAYLOAD_ERROR_KINDS, PayloadError
from vmci_stream.wire.foxglove_rules import schema_problems, value_problems
from vmci_stream.wire.schemas import SCHEMA_DIR, MODELS, SchemaFormError, schema_files, schema_of

coordinate = st.one_of(st.floats(-1e6, 1e6, allow_nan=False), st.just(math.nan))
marker = st.one_of(st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)),
                   st.just((math.nan, math.nan, math.nan)))
names = st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), min_size=1, max_size=20)
frames = st.builds(
    MocapFrame,
    rig=names,
    frame_number=st.integers(0, 2**32 - 1),
    time_ns=st.integers(-(2**63), 2**63 - 1),
    markers=st.dictionaries(names, marker, max_size=20),
    rate_hz=st.one_of(st.none(), st.sampled_from([60.0, 500.0, 59.94, 100.5])),
)


def same_frame(a: MocapFrame, b: MocapFrame) -> bool:
    # NaN != NaN, so compare with NaN made comparable.
    def key(frame: MocapFrame) -> tuple[object, ...]:
        markers = {n: tuple("nan" if math.isnan(c) else c for c in xyz) for n, xyz in frame.markers.items()}
        return frame.rig, frame.frame_number, frame.time_ns, frame.rate_hz, list(markers.items())

    return key(a) == key(b)


@settings(max_examples=200, deadline=None)
@given(frames)
def test_binary_and_json_round_trip_exactly(frame: MocapFrame) -> None:
    assert same_frame(decode_frame(encode_frame(frame)), frame)
    assert same_frame(frame_from_json(frame_to_json(frame)), frame)


def qtm_frame(**changes: object) -> MocapFrame:
    fields: dict[str, object] = dict(rig="lab", frame_number=690, time_ns=11_483_330_000, rate_hz=60.0,
                                     markers={"Shoulder": (1.0, 2.0, 3.0), "Hand top": (373.477, 249.861, -421.439)})
    fields.update(changes)
    return MocapFrame(**fields)  # type: ignore[arg-type]


def test_decode_marker_reads_one_marker() -> None:
    sample = decode_marker(encode_frame(qtm_frame()), "Hand top")
    assert sample == ("lab", 690, 11_483_330_000, 60.0, (373.477, 249.861, -421.439))
    occluded = decode_marker(encode_frame(qtm_frame(markers={"Hand top": (math.nan,) * 3})), "Hand top")
    assert all(math.isnan(c) for c in occluded.position_mm)


def corrupt(payload: bytes, offset: int, value: bytes) -> bytes:
    return payload[:offset] + value + payload[offset + len(value):]


@pytest.mark.parametrize(
    ("payload", "kind"),
    [
        (b"", "wrong_type"),
        (b'{"rig": "lab"}', "wrong_type"),
        (b"VMF2" + encode_frame(qtm_frame())[4:], "wrong_type"),
        (encode_frame(qtm_frame())[:20], "wrong_size"),
        (encode_frame(qtm_frame())[:-1], "wrong_size"),
        (encode_frame(qtm_frame()) + b"\0", "wrong_size"),
        (corrupt(encode_frame(qtm_frame()), 25, b"\x09"), "wrong_size"),
        (corrupt(encode_frame(qtm_frame()), 26, b"\xff"), "malformed"),
        (corrupt(encode_frame(qtm_frame()), 16, struct.pack("<d", math.nan)), "malformed"),
        (encode_frame(qtm_frame(markers={"Hand top": (math.inf, 0.0, 0.0)})), "non_finite"),
        (encode_frame(qtm_frame(markers={"Hand top": (math.nan, 0.0, 0.0)})), "non_finite"),
        (encode_frame(qtm_frame(markers={"Hand left": (1.0, 0.0, 0.0)})), "missing_marker"),
    ],
)
def test_bad_payloads_name_their_kind(payload: bytes, kind: str) -> None:
    assert kind in PAYLOAD_ERROR_KINDS
    with pytest.raises(PayloadError) as error:
        decode_marker(payload, "Hand top")
    assert error.value.kind == kind
    if kind != "missing_marker":
        with pytest.raises(PayloadError) as error:
            decode_frame(payload)
        assert error.value.kind == kind


def test_json_messages_round_trip_and_reject_strangers() -> None:
    labels = Labels(rig="lab", demo="subject1_run1", rate_hz=60.0, first_frame=690,
                    segments=[LabelSegmentModel(start_frame=690, end_frame=734, label="approach")])
    point = ChangePoint("final", 12, 3.2, 4, 2.8, 2, 0.9, 3.6)
    event = SegmentEvent.from_change_point(point, rig="lab", sequence=7, epoch=1, sample_rate_hz=20.0,
                                           trigger_frame_number=1000, processing_latency_ms=0.4)
    assert event.segment_end_index == 12 and event.detection_delay_s == pytest.approx(0.4)
    for message in (labels, event, EndOfStream(rig="lab", demo="d", frames=10)):
        assert decode_message(encode_message(message)) == message
    with pytest.raises(AttributeError):
        event.sequence = 8  # type: ignore[misc]  # messages are frozen
    for payload, kind in [(b"\xff", "wrong_type"), (b"[1]", "wrong_type"), (b'{"kind": "nope"}', "wrong_type"),
                          (json.dumps({"kind": "end_of_stream", "rig": "", "frames": 1}).encode(), "malformed")]:
        with pytest.raises(PayloadError) as error:
            decode_message(payload)
        assert error.value.kind == kind


def test_schema_files_are_up_to_date() -> None:
    expected = schema_files()
    stale = [name for name, text in expected.items()
             if not (SCHEMA_DIR / name).is_file() or (SCHEMA_DIR / name).read_text(encoding="utf-8") != text]
    extra = sorted(p.name for p in SCHEMA_DIR.glob("*.schema.json") if p.name not in expected)
    assert not stale and not extra, (
        f"schemas/ is stale ({stale}, unexpected {extra}): run `python -m vmci_stream.wire.schemas`"
    )


def test_every_schema_file_parses_in_foxglove() -> None:
    files = sorted(SCHEMA_DIR.glob("*.schema.json"))
    assert len(files) == len(MODELS) == 9
    for path in files:
        assert schema_problems(json.loads(path.read_text(encoding="utf-8"))) == [], path.name


@pytest.mark.parametrize(
    ("field", "problem"),
    [
        ({"type": ["number", "null"]}, "exactly one type string"),
        ({"anyOf": [{"type": "number"}, {"type": "null"}]}, "anyOf refused"),
        ({"$ref": "#/$defs/Score"}, "$ref refused"),
        ({"type": "array", "prefixItems": [{"type": "number"}] * 3}, "prefixItems refused"),
        ({"type": "object", "additionalProperties": {"type": "integer"}}, "needs \"properties\""),
        ({"type": "null"}, "exactly one type string"),
        ({"type": "array"}, "needs \"items\""),
        ({"type": "array", "items": {"type": "array", "items": {"type": "number"}}}, "array items need one type"),
        ({"oneOf": [{"const": "a", "title": "A"}]}, "numeric constants"),
        ({"type": "string", "contentEncoding": "hex"}, "contentEncoding"),
    ],
)
def test_the_rules_refuse_what_foxglove_refuses(field: dict[str, object], problem: str) -> None:
    assert any(problem in p for p in schema_problems({"type": "object", "properties": {"f": field}}))
    accepted = {"type": "object", "properties": {
        "a": {"type": "number"}, "b": {"type": "array", "items": {"type": "object", "properties": {}}},
        "c": {"oneOf": [{"const": 1, "title": "ONE"}, {"const": 2, "title": "TWO"}]},
        "d": {"type": "string", "contentEncoding": "base64"}}}
    assert schema_problems(accepted) == []


def test_messages_leave_absent_values_out_instead_of_null() -> None:
    end = EndOfStream(rig="lab", frames=3)
    frame = qtm_frame(rate_hz=None, markers={"Hand top": (math.nan,) * 3, "Elbow": (1.0, 2.0, 3.0)})
    for kind, payload in (("end_of_stream", encode_message(end)), ("frame", frame_to_json(frame))):
        assert b"null" not in payload
        assert value_problems(schema_of(MODELS[kind]), json.loads(payload)) == []
    assert json.loads(frame_to_json(frame))["markers"] == [{"name": "Hand top"}, {"name": "Elbow", "x": 1.0,
                                                                                   "y": 2.0, "z": 3.0}]
    assert value_problems({"type": "object", "properties": {"x": {"type": "number"}}}, {"x": None, "y": 1}) == [
        "$.y: not in the schema", "$.x: null (an absent value must be left out)"]


def test_a_model_foxglove_cannot_read_is_refused_at_generation() -> None:
    class WithAMap(msgspec.Struct):
        counts: dict[str, int]

    class WithATuple(msgspec.Struct):
        xyz: tuple[float, float, float]

    for model in (WithAMap, WithATuple):
        with pytest.raises(SchemaFormError):
            schema_of(model)


def test_frames_recorded_with_the_older_marker_map_still_read() -> None:
    old = b'{"rig": "lab", "frame_number": 3, "time_ns": 5, "markers": {"Hand top": [1, 2, 3], "Elbow": [null, null, null]}}'
    frame = frame_from_json(old)
    assert frame.markers["Hand top"] == (1.0, 2.0, 3.0) and all(math.isnan(c) for c in frame.markers["Elbow"])
    for bad in (b'{"rig": "lab", "frame_number": 3, "time_ns": 5, "markers": [{"name": "h", "x": 1}]}',
                b'{"rig": "lab", "frame_number": 3, "time_ns": 5, "markers": [{"name": "h"}, {"name": "h"}]}',
                b'{"rig": "lab", "frame_number": 3, "time_ns": 5, "markers": [{"name": "h", "x": NaN, "y": 1, "z": 1}]}'):
        with pytest.raises(PayloadError):
            frame_from_json(bad)


def test_rejection_counts_are_one_field_per_kind_and_read_like_the_dict_they_come_from() -> None:
    from vmci_stream.wire.messages import RejectionCounts

    assert list(RejectionCounts.__struct_fields__) == list(PAYLOAD_ERROR_KINDS)
    counts = msgspec.convert({"malformed": 2}, RejectionCounts)
    assert counts == {"malformed": 2} and counts != {} and counts.counts() == {"malformed": 2} and counts
    assert not RejectionCounts() and RejectionCounts() == {}
    assert msgspec.json.decode(encode_message(counts), type=RejectionCounts) == counts
    with pytest.raises(ValueError):
        msgspec.convert({"invented_kind": 1}, RejectionCounts)
