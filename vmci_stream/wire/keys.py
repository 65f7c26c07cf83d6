"""The key layout: ``vmci/<rig>/<channel>``, the same for Zenoh keys and MCAP topics."""

from __future__ import annotations

KEY_PREFIX = "vmci"
CHANNELS = ("frames", "labels", "segments", "metrics", "report")
"""Per-rig key layout: ``vmci/<rig>/<channel>`` (Zenoh keys and MCAP topics alike)."""


def key_for(rig: str, channel: str, prefix: str = KEY_PREFIX) -> str:
    return f"{prefix}/{rig}/{channel}"


def rig_of_key(key: str, channel: str, prefix: str = KEY_PREFIX) -> str | None:
    """The rig in ``<prefix>/<rig>/<channel>``, or None for a key of another layout."""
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


def metrics_key(rig: str) -> str:
    return key_for(rig, "metrics")
