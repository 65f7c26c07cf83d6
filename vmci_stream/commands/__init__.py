"""Command-line entry points of the library side (no network)."""
