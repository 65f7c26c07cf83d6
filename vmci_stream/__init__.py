"""vmci-stream: online velocity-based Multiple Change-point Inference (vMCI).

The library is synchronous and has no network code: algorithm, signal
processing, file formats, message models and scoring. The ``vmci`` command
and the asyncio/Zenoh programs are a separate package above it; nothing here
imports them.
"""

__version__ = "0.1.0"
