"""vmci-stream: online velocity-based Multiple Change-point Inference (vMCI).

The library is synchronous and has no network code: algorithm, signal
processing, file formats, message models and scoring. The asyncio/Zenoh
programs live in the top-level ``services`` package.
"""

__version__ = "0.1.0"
