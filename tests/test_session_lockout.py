"""Idle TCP connections to a listening session must not lock new sessions out (issue 23, item 4).

Anyone who reaches the port can open plain TCP connections that never start Zenoh's handshake. With Zenoh's
defaults (100 pending for 10 s) a few hundred of them, reopened as they are dropped, let almost no new session
join; ``session_config``'s accept limits must keep the door open.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import zenoh

from service_helpers import LoopbackSessions, until
from vmci_services.harness.idle_connections import IdleConnections, raise_open_file_limit
from vmci_services.transport.zenoh_config import is_matched

IDLE_CONNECTIONS = 300
"""Three times Zenoh's default of pending connections, well under ours."""
NEW_SESSIONS = 5
JOIN_TIMEOUT_S = 10.0
"""For each step of a new session's join; with the accept limits they all took under a second."""


async def test_new_sessions_join_while_hundreds_of_idle_connections_are_open(
    sessions: LoopbackSessions, endpoint: str,
) -> None:
    raise_open_file_limit(4 * IDLE_CONNECTIONS)  # the listener's ends of them are in this process too
    listener = sessions([endpoint])
    received: set[str] = set()
    listener.declare_subscriber("lockout/**", lambda sample: received.add(str(sample.key_expr)))

    async def join(key: str) -> None:
        publisher = sessions(connect=[endpoint]).declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        await until(lambda: is_matched(publisher), JOIN_TIMEOUT_S, what=f"the listener's subscriber to reach {key}")
        publisher.put(b"joined")
        await until(lambda: key in received, JOIN_TIMEOUT_S, what=f"the put on {key} to reach the listener")

    keys = [f"lockout/{i}" for i in range(NEW_SESSIONS)]
    # Closed before the sessions are: on Zenoh's defaults, the reopened connections starve the listener.
    with IdleConnections(endpoint, IDLE_CONNECTIONS) as idle:
        # All at once: the test waits one timeout, not one per session, when they cannot join.
        outcomes = await asyncio.gather(*(join(key) for key in keys), return_exceptions=True)
    assert idle.error is None, f"the idle connections could not all be held: {idle.error}"
    failures = [str(outcome) for outcome in outcomes if isinstance(outcome, BaseException)]
    assert not failures, (f"{NEW_SESSIONS - len(failures)} of {NEW_SESSIONS} new sessions delivered a put with "
                          f"{IDLE_CONNECTIONS} idle connections open: {'; '.join(failures)}")


def test_the_drill_counts_the_sessions_that_join_vmci_serve_with_and_without_idle_connections() -> None:
    """``vmci drill --idle-connections``: the real service, its default limits, the figure docs/reliability.md gives."""
    done = subprocess.run([sys.executable, "-m", "vmci_services.cli", "drill", "--idle-connections",
                           str(IDLE_CONNECTIONS), "--sessions", "3", "--json"], capture_output=True, text=True, timeout=120)
    assert done.returncode in (0, 1), done.stderr[-2000:]  # 1: a session could not join, and the report says so
    report = json.loads(done.stdout)
    assert (report["joined_without_attack"], report["joined_under_attack"]) == (3, 3), report
    assert report["passed"] and done.returncode == 0
