"""Zenoh session configuration: loopback-only by default, never the scouting default config."""

from __future__ import annotations

import json
import socket

import zenoh

from vmci_stream.messages import key_for


def frames_key(rig: str) -> str:
    return key_for(rig, "frames")


def segments_key(rig: str) -> str:
    return key_for(rig, "segments")


def metrics_key(rig: str) -> str:
    return key_for(rig, "metrics")


def labels_key(rig: str) -> str:
    return key_for(rig, "labels")


def report_key(rig: str) -> str:
    return key_for(rig, "report")


def session_config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str = "peer",
    connect_timeout_ms: int | None = None,
) -> zenoh.Config:
    """A Zenoh config with explicit endpoints and multicast scouting off.

    The default ``zenoh.Config()`` listens on every interface and scouts the
    real network; everything in vmci-stream goes through this function instead.
    ``connect_timeout_ms`` lets a client wait for a router that starts later
    (without it a client fails at once when none is up).
    """
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    config.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    config.insert_json5("scouting/multicast/enabled", "false")
    if connect_timeout_ms is not None:
        config.insert_json5("connect/timeout_ms", json.dumps(connect_timeout_ms))
    return config


def free_loopback_endpoint() -> str:
    """``tcp/127.0.0.1:PORT`` with a port the OS just reported free (for tests and the demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{probe.getsockname()[1]}"
