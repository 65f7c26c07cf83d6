"""The network default every command shares, so that services meet without configuration."""

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where ``vmci serve`` (or ``vmci router``) listens and the other commands connect by default: loopback."""
