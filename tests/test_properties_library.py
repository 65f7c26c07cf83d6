"""Property-based tests (hypothesis) of the library's entry points: bad input gets a clear error or a
documented correction, never a silent wrong result or an exception from deep inside numpy."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vmci_stream.errors import FileFormatError, InputError
from vmci_stream.io.labels import parse_labels
from vmci_stream.io.qtm_tsv import read_tsv
from vmci_stream.stream.pipeline import SegmenterParams, StreamSegmenter

# An overflow or invalid value inside numpy is a defect here, not a warning to live with.
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

coordinate = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.floats(min_value=-2000, max_value=2000),
    st.sampled_from([1e300, -1e300, 1e-300, 5e-324, 1e12, 1.0000001e12]),
)
frame = st.tuples(st.floats(allow_nan=True, allow_infinity=True), st.lists(coordinate, min_size=0, max_size=4))


def _check_events(events) -> None:
    for cp in events:
        assert math.isfinite(cp.time_s) and math.isfinite(cp.posterior)
        assert cp.segment_start_index < cp.sample_index


@FAST
@given(st.lists(frame, max_size=120))
def test_arbitrary_frames_give_input_errors_or_sane_events(frames):
    segmenter = StreamSegmenter(SegmenterParams(max_segment_s=2.0), source_rate_hz=20)
    events = []
    for time_s, position in frames:
        try:
            events += segmenter.push(time_s, position)
        except InputError:
            pass
    events += segmenter.finish()
    _check_events(events)
    finals = [cp.sample_index for cp in events if cp.status == "final"]
    assert finals == sorted(set(finals))


@FAST
@given(
    st.lists(st.floats(min_value=0.001, max_value=0.2), min_size=5, max_size=150),
    st.floats(min_value=1e-6, max_value=1e9),
    st.integers(min_value=0, max_value=2**16),
)
def test_irregular_timing_and_scales(steps, scale, seed):
    """Jittered, duplicated-looking or gappy time axes at any coordinate scale: no NaN, no crash."""
    rng = np.random.default_rng(seed)
    times = np.cumsum(steps)
    hand = np.cumsum(rng.normal(0, 1, (len(steps), 3)), axis=0) * scale
    segmenter = StreamSegmenter(SegmenterParams(max_segment_s=2.0), source_rate_hz=20)
    events = [cp for t, p in zip(times, hand) for cp in segmenter.push(float(t), p)] + segmenter.finish()
    _check_events(events)


@FAST
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, min_value=0, max_value=100), min_size=2, max_size=60))
def test_time_going_backwards_is_refused_and_state_survives(times):
    segmenter = StreamSegmenter(source_rate_hz=20)
    last = -math.inf
    for t in times:
        try:
            segmenter.push(t, (1.0, 2.0, 3.0))
            assert t > last
            last = t
        except InputError as error:
            assert t <= last and "must increase" in str(error)


@FAST
@given(st.binary(max_size=600))
def test_tsv_reader_on_arbitrary_bytes(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("tsv") / "random.tsv"
    path.write_bytes(data)
    try:
        read_tsv(path)
    except FileFormatError as error:
        assert "random.tsv" in str(error)


@FAST
@given(st.integers(min_value=0, max_value=4000), st.integers(min_value=0, max_value=3))
def test_truncated_real_tsv(dataset_dir, tmp_path_factory, cut, damage):
    text = (dataset_dir / "subject2_run1.tsv").read_text()[:4000]
    text = text[:cut] + ["", "\t", "x", "null\tnull"][damage]
    path = tmp_path_factory.mktemp("tsv") / "truncated.tsv"
    path.write_text(text)
    try:
        recording = read_tsv(path)
    except FileFormatError:
        return
    assert len(recording.time_s) == len(recording.frame_numbers)
    assert all(v.shape == (len(recording.time_s), 3) for v in recording.markers.values())


json_value = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=12), children, max_size=4),
    max_leaves=12,
)


@FAST
@given(json_value)
def test_labels_parser_on_arbitrary_json(payload):
    try:
        segments = parse_labels(payload, "labels.json")
    except FileFormatError as error:
        assert "labels.json" in str(error)
        return
    assert all(s.end_frame >= s.start_frame for s in segments)
