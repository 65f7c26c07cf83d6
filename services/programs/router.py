"""``vmci router``: a Zenoh router, for set-ups where rigs, segmenters and evaluators run on several hosts.

The eclipse-zenoh wheel routes by itself when opened in ``mode: "router"``;
no ``zenohd`` is needed. Every other vmci command reaches it with
``--mode client --connect tcp/ROUTER_HOST:7447`` (see docs/multi-host.md).
Multicast scouting stays off: clients name the router explicitly.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from vmci_services.transport.zenoh_config import (
    add_zenoh_arguments,
    given_options,
    open_session,
    session_config,
    zenoh_config_path,
)
from vmci_stream.wire.endpoints import DEFAULT_ENDPOINT

log = logging.getLogger("vmci.router")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(parser, "router")


def main(args: argparse.Namespace) -> int:
    listen = args.listen or [DEFAULT_ENDPOINT]
    connect = args.connect or []
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    session = open_session(session_config(listen, connect, mode="router",
                                          zenoh_config=zenoh_config_path(args.zenoh_config),
                                          explicit=given_options(args) | {"mode"}))
    try:
        log.info("routing; listening on %s%s", ", ".join(listen),
                 f", connected to {', '.join(connect)}" if connect else "")
        print(f"router {session.zid()} listening on {', '.join(listen)}", flush=True)
        stop.wait()
    finally:
        session.close()
    return 0
