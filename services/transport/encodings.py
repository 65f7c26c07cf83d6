"""The Zenoh encodings every vmci publication carries: receivers tell a ``VMF1`` frame from JSON without sniffing."""

from __future__ import annotations

import zenoh

from vmci_stream.wire.frames import FRAME_ENCODING
from vmci_stream.wire.messages import JSON_ENCODING

FRAME = zenoh.Encoding(FRAME_ENCODING)
JSON = zenoh.Encoding(JSON_ENCODING)
