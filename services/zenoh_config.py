"""Zenoh session configuration: loopback-only by default, never the scouting default config."""

from __future__ import annotations

import json

import zenoh


def frames_key(rig: str) -> str:
    return f"vmci/{rig}/frames"


def segments_key(rig: str) -> str:
    return f"vmci/{rig}/segments"


def metrics_key(rig: str) -> str:
    return f"vmci/{rig}/metrics"


def labels_key(rig: str) -> str:
    return f"vmci/{rig}/labels"


def session_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str = "peer",
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and multicast scouting off.

    The default ``zenoh.Config()`` listens on every interface and scouts the
    real network; everything in vmci-stream goes through this function instead.
    """
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    config.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config
