"""Why a program could not start its Zenoh session: one line for the user and an exit code, never a traceback.

Apart from :mod:`vmci_services.transport.zenoh_config` so that the ``vmci`` command catches them without importing
Zenoh for commands that do not use it.
"""

from __future__ import annotations


class SessionStartError(Exception):
    """A program's session cannot start; ``exit_code`` is 2 for bad input (a configuration), 1 at run time."""

    exit_code = 1


class ZenohConfigError(SessionStartError):
    """A Zenoh configuration file that cannot be used (unreadable, not JSON5, an unknown setting)."""

    exit_code = 2


class SessionOpenError(SessionStartError):
    """Zenoh could not open the session: an endpoint that does not resolve, a port in use, TLS without
    certificates, a router that cannot be reached."""
