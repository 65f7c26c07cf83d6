"""A Foxglove WebSocket client written from the protocol's specification (not the SDK's code), in a thread.

It does what Foxglove and Lichtblick do when they open a connection: offer the subprotocols, read
``serverInfo``, subscribe to every channel the server advertises as soon as it is advertised, and count
each ``messageData`` by topic. ``vmci soak --takes`` watches ``vmci view`` through it; it can also stop
reading for a while, as a client on a stalled laptop does, to show what that costs the others.

The wire (ws-protocol, ``foxglove.sdk.v1`` and ``foxglove.websocket.v1`` alike for what is used here):
text frames are JSON with an ``op`` (``serverInfo``, ``advertise`` with ``channels`` of ``id``, ``topic``,
``encoding``, ``schemaName``, ``schema``; ``unadvertise`` with ``channelIds``; ``status``); the client
sends ``{"op": "subscribe", "subscriptions": [{"id", "channelId"}]}``; a binary frame with opcode 1 is a
message: u32 subscription id, u64 log time in ns, then the payload (little-endian).
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading
from collections import Counter
from collections.abc import Sequence

import websockets

SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
"""Both names, as Lichtblick's ``FoxgloveWebSocketPlayer`` offers them (the server picks the newest it speaks)."""
MESSAGE_DATA = 0x01
_MESSAGE_HEADER = struct.Struct("<BIQ")


Where = tuple[str, str | None]
"""A topic and, for a JSON channel, the ``rig`` of its messages (the view's channels are one for every rig)."""


class FoxgloveWatcher:
    """A client of a Foxglove WebSocket server in its own thread: :meth:`counts` of messages so far by topic
    and, on JSON channels, by rig."""

    def __init__(self, url: str, subprotocols: Sequence[str] = SUBPROTOCOLS) -> None:
        self.url = url
        self._subprotocols = [websockets.Subprotocol(name) for name in subprotocols]
        self._lock = threading.Lock()
        self._counts: Counter[Where] = Counter()
        self._last_time_ns: dict[Where, int] = {}
        self._topics: dict[int, str] = {}
        self._subscribed: dict[int, tuple[str, bool]] = {}
        """Subscription id -> (topic, whether its messages are JSON)."""
        self._subscription_of: dict[int, int] = {}
        self.advertisements = 0
        """``advertise`` messages received."""
        self.advertisement_bytes = 0
        """Their size in all: what the server's channels cost this client, however many rigs it shows."""
        self.advertised_channels = 0
        """Channels advertised, counting a channel advertised again each time."""
        self.refused: list[str] = []
        """``status`` messages of level error (e.g. a refused subscription), as the server worded them."""
        self.subprotocol: str | None = None
        self.error: BaseException | None = None
        self._connected = threading.Event()
        self._reading = threading.Event()
        self._reading.set()
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="foxglove-watcher", daemon=True)

    def start(self, timeout_s: float) -> None:
        """Connect; TimeoutError when the server has not answered within ``timeout_s``."""
        self._thread.start()
        if not self._connected.wait(timeout_s):
            raise TimeoutError(f"{self.url}: no serverInfo within {timeout_s:g} s ({self.error or 'no answer'})")
        if self.error is not None:
            raise ConnectionError(f"{self.url}: {self.error}")

    def counts(self) -> Counter[Where]:
        """Messages by (topic, None) and, on JSON channels, also by (topic, rig)."""
        with self._lock:
            return Counter(self._counts)

    def last_time_ns(self, where: Where) -> int | None:
        """The log time of the latest message received on a topic (and of a rig)."""
        with self._lock:
            return self._last_time_ns.get(where)

    def rigs(self, topic: str) -> set[str]:
        """The rigs whose messages came on the JSON channel ``topic``."""
        with self._lock:
            return {rig for where, rig in self._counts if where == topic and rig is not None}

    def topics(self) -> set[str]:
        """Every topic advertised so far (and not withdrawn)."""
        with self._lock:
            return set(self._topics.values())

    def pause(self) -> None:
        """Stop reading the socket (the server's messages pile up in the kernel, then in the server)."""
        self._reading.clear()

    def resume(self) -> None:
        self._reading.set()

    def close(self) -> None:
        if self._stop is not None and not self._loop.is_closed():  # closed: the server hung up first
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # it closed in between
                pass
        self._reading.set()
        self._thread.join(timeout=10)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._watch())
        except Exception as error:  # reported through start() or self.error: the thread must not die silently
            self.error = error
            self._connected.set()
        finally:
            self._loop.close()

    async def _watch(self) -> None:
        self._stop = asyncio.Event()
        # No size limit on a message: a scene of many markers is large, and losing it would read as the view's loss.
        # No keepalive pings: a client that stops reading would otherwise miss the pong in its unread backlog and
        # hang up itself after 20 s, which is not what a frozen tab does.
        async with websockets.connect(self.url, subprotocols=self._subprotocols, max_size=None,
                                      open_timeout=30, ping_interval=None) as socket:
            self.subprotocol = socket.subprotocol
            reader = asyncio.ensure_future(self._read(socket))
            stop = asyncio.ensure_future(self._stop.wait())
            await asyncio.wait({reader, stop}, return_when=asyncio.FIRST_COMPLETED)
            reader.cancel()
            stop.cancel()

    async def _read(self, socket: websockets.ClientConnection) -> None:
        next_subscription = 1
        async for frame in socket:
            while not self._reading.is_set():
                await asyncio.to_thread(self._reading.wait, 0.5)
            if isinstance(frame, bytes):
                if frame[0] == MESSAGE_DATA and len(frame) >= _MESSAGE_HEADER.size:
                    _, subscription, log_time_ns = _MESSAGE_HEADER.unpack_from(frame)
                    subscribed = self._subscribed.get(subscription)
                    if subscribed is not None:
                        topic, is_json = subscribed
                        places: list[Where] = [(topic, None)]
                        if is_json:
                            rig = json.loads(frame[_MESSAGE_HEADER.size:]).get("rig")
                            places.append((topic, rig if isinstance(rig, str) else None))
                        with self._lock:
                            for place in places:
                                self._counts[place] += 1
                                self._last_time_ns[place] = log_time_ns
                continue
            message = json.loads(frame)
            op = message.get("op")
            if op == "serverInfo":
                self._connected.set()
            elif op == "advertise":
                self.advertisements += 1
                self.advertisement_bytes += len(frame.encode())
                self.advertised_channels += len(message["channels"])
                subscriptions = []
                for channel in message["channels"]:
                    with self._lock:
                        self._topics[channel["id"]] = channel["topic"]
                    self._subscribed[next_subscription] = (channel["topic"], channel.get("encoding") == "json")
                    self._subscription_of[channel["id"]] = next_subscription
                    subscriptions.append({"id": next_subscription, "channelId": channel["id"]})
                    next_subscription += 1
                await socket.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
            elif op == "unadvertise":
                with self._lock:
                    for channel_id in message["channelIds"]:
                        self._topics.pop(channel_id, None)
                        self._subscribed.pop(self._subscription_of.pop(channel_id, -1), None)
            elif op == "status" and message.get("level") == 2:
                self.refused.append(str(message.get("message")))
