"""MCAP recordings: frames, labels, end-of-stream markers, segment events, metrics and reports.

Topics are the Zenoh keys the messages flow on (``vmci/<rig>/frames`` ...);
every channel is JSON with a ``jsonschema`` schema generated from the message
model in the form Foxglove's parser reads. A key carrying two kinds
(frames and their end-of-stream marker) gets one channel per kind.

Three modules, as mcap's own: :mod:`.writer` (chunk by chunk, so a crashed writer loses at most the chunk it
was filling), :mod:`.reader` (front to back, so a truncated file reads up to the damage) and :mod:`.replay`
(what a replayer publishes, pre-encoded).
"""

SCHEMA_PREFIX = "vmci."
"""The schema name of a vmci channel is this prefix and the message kind: how a reader tells ours apart."""
