"""The key layout: ``vmci/<rig>/<channel>``, the same for Zenoh keys and MCAP topics."""

from __future__ import annotations

import re

KEY_PREFIX = "vmci"
CHANNELS = ("frames", "labels", "segments", "forecasts", "metrics", "report", "status")
"""Per-rig key layout: ``vmci/<rig>/<channel>`` (Zenoh keys and MCAP topics alike)."""


NOT_LITERAL = frozenset("*$?#@/")
"""Characters a rig name never holds: Zenoh's wildcards (``*``, ``**``, ``$*``), the reserved ``?``, ``#``
and ``@``, and the chunk separator. A sample's key may hold them (Zenoh accepts a put on ``vmci/*/frames``),
and a rig named ``*`` would publish on ``vmci/*/segments``, which every rig's subscriber receives."""


def is_literal_rig(rig: str) -> bool:
    """Whether ``rig`` is one literal key chunk, safe to publish under (no wildcard, no reserved character)."""
    return bool(rig) and NOT_LITERAL.isdisjoint(rig)


def chunk_matches(pattern: str, rig: str) -> bool:
    """Whether the key-expression chunk ``pattern`` (``*``, a name, ``$*`` for any run of characters, as in
    ``lab-$*``) matches the literal rig name ``rig``, as Zenoh would match the chunk.

    >>> chunk_matches("*", "lab-a"), chunk_matches("lab-$*", "lab-a"), chunk_matches("lab-$*", "bench")
    (True, True, False)
    """
    if pattern == "*":
        return bool(rig)
    return re.fullmatch(".*".join(map(re.escape, pattern.split("$*"))), rig) is not None


def key_for(rig: str, channel: str, prefix: str = KEY_PREFIX) -> str:
    return f"{prefix}/{rig}/{channel}"


def rig_of_key(key: str, channel: str, prefix: str = KEY_PREFIX) -> str | None:
    """The rig in ``<prefix>/<rig>/<channel>``, or None for a key of another layout.

    The rig may still be a wildcard chunk (a sample's key can be one): check :func:`is_literal_rig`
    before creating anything for it.
    """
    head, tail = f"{prefix}/", f"/{channel}"
    if key.startswith(head) and key.endswith(tail):
        rig = key[len(head) : len(key) - len(tail)]
        if rig and "/" not in rig:
            return rig
    return None


def frames_key(rig: str) -> str:
    return key_for(rig, "frames")


def labels_key(rig: str) -> str:
    return key_for(rig, "labels")


def segments_key(rig: str) -> str:
    return key_for(rig, "segments")


def forecasts_key(rig: str) -> str:
    """Where the segmenter forecasts the open building block's end
    (:class:`~vmci_stream.wire.messages.SegmentForecast`)."""
    return key_for(rig, "forecasts")


def metrics_key(rig: str) -> str:
    return key_for(rig, "metrics")


def status_key(rig: str) -> str:
    """Where the Qualisys bridge reports (:class:`~vmci_stream.wire.messages.BridgeStatus`)."""
    return key_for(rig, "status")


RECORDERS = f"{KEY_PREFIX}/@recorder/*"
"""The liveliness tokens of the running recorders, one per ``vmci record`` (:func:`recorder_token`). ``@recorder``
is a verbatim chunk: no wildcard of the data keys (``vmci/*/frames``, ``vmci/**``) matches it."""


def recorder_token(zid: str) -> str:
    """The liveliness token a recorder with Zenoh id ``zid`` declares once its subscriptions are declared."""
    return f"{KEY_PREFIX}/@recorder/{zid}"
