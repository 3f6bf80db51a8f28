"""A run's record, live: Foxglove's WebSocket protocol (subprotocols foxglove.sdk.v1 and
foxglove.websocket.v1), serving run.mcap's channels, topics and ROS 2 schemas while the run writes them.

Why not the foxglove-sdk's own server (which run.mcap's writer comes from): it lets in every client
that reaches its port, and offers no hook to refuse one. This server lets in only a client that
proves it belongs. The URL carries a token (`ws://127.0.0.1:PORT/?token=...`; Foxglove opens it as
given), checked in constant time before the WebSocket upgrade; any other request gets HTTP 401 and
is counted. The HIL bridge derives the token from the rig key (`token_of`): the same URL every run,
known to whoever holds the key, said on the bridge's console. The server binds loopback unless told
otherwise and serves nothing but the protocol's subscriptions. No client publishing, no parameters,
no services: a viewer can watch the rig, never steer it.

The run's writer hands each message over as it writes it (`log`, from the record thread, costing it
a hand-off per block). The server's own thread fans the messages out, with a bounded queue per
client: a slow viewer loses messages, counted, and never holds up the record or the control loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import json
import secrets
import struct
import threading
import time
from dataclasses import dataclass, field
from http import HTTPStatus
from urllib.parse import parse_qs, urlsplit

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from grapple.spec.realtime import below_the_loop

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")  # the SDK's name, and the protocol's first
MESSAGE_DATA = 0x01  # the binary opcode of a message on a subscription
_MESSAGE_HEADER = struct.Struct("<BIQ")  # opcode, subscription id, log time (ns)
MAX_CLIENTS = 4
CLIENT_QUEUE = 4096  # messages waiting for one client (40 s of the step topics at 100 Hz)
MAX_CLIENT_MESSAGE = 64 * 1024  # a subscription request is small; a bigger one closes the connection
LATENCIES = 1 << 16  # the hand-off's latencies kept for the summary (the newest overwrite the oldest)
STARTUP_TIMEOUT_S = 5.0
CLOSE_TIMEOUT_S = 1.0  # a viewer that does not answer the closing handshake holds the bridge's end no longer


def token_of(rig_key: bytes) -> str:
    """The live view's token under a rig key (a key of its own, as the Zenoh passwords are)."""
    return hmac.new(rig_key, b"grapple live view", hashlib.sha256).hexdigest()[:32]


class LiveViewError(OSError):
    """The live view could not start (its port taken, its host not local)."""


@dataclass
class _Client:
    connection: ServerConnection
    queue: asyncio.Queue
    subscriptions: dict = field(default_factory=dict)  # subscription id -> channel id


class LiveView:
    """A Foxglove WebSocket server in a thread of its own. `advertise` a channel once, `log` its
    messages (both from any thread, neither blocks); `close` ends every connection."""

    def __init__(self, name: str, host: str = "127.0.0.1", port: int = 0, token: str | None = None):
        self.name, self.host, self.token = name, host, token or secrets.token_urlsafe(24)
        self._channels: dict[str, dict] = {}  # by the writer's key: the advertisement
        self._clients: list[_Client] = []
        self.counters = {"clients": 0, "clients_refused": 0, "messages_sent": 0, "messages_dropped": 0,
                         "requests_refused": 0}
        self._latencies, self._latency_count = np.zeros(LATENCIES), 0
        self.block_began: float | None = None  # the cycle start (time.monotonic) of the block being written
        self._loop = asyncio.new_event_loop()
        self._started = threading.Event()
        self._stop: asyncio.Future | None = None
        self._failure: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(port,), name="live-view", daemon=True)
        self._thread.start()
        if not self._started.wait(STARTUP_TIMEOUT_S) or self._failure is not None:
            self._thread.join(1.0)
            raise LiveViewError(f"the live view could not listen on {host}:{port} ({self._failure})")

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}/?token={self.token}"

    def _run(self, port: int) -> None:
        below_the_loop()  # started by a real-time loop: serving viewers must not compete with it
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._serve_until_closed(port))
        except OSError as exc:
            self._failure = exc
            self._started.set()
        finally:
            self._loop.close()

    async def _serve_until_closed(self, port: int) -> None:
        self._stop = self._loop.create_future()
        async with serve(self._session, self.host, port, subprotocols=list(SUBPROTOCOLS),
                         process_request=self._admit, max_size=MAX_CLIENT_MESSAGE, compression=None,
                         server_header=None, close_timeout=CLOSE_TIMEOUT_S) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._started.set()
            await self._stop

    def _admit(self, connection: ServerConnection, request):
        """Before the upgrade: the token, and room for one more viewer."""
        offered = parse_qs(urlsplit(request.path).query).get("token", [""])[0]
        if not hmac.compare_digest(offered.encode(), self.token.encode()):
            self.counters["clients_refused"] += 1
            return connection.respond(HTTPStatus.UNAUTHORIZED, "the live view's URL, token included, is needed\n")
        if len(self._clients) >= MAX_CLIENTS:
            self.counters["clients_refused"] += 1
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, f"at most {MAX_CLIENTS} viewers\n")
        return None

    async def _session(self, connection: ServerConnection) -> None:
        client = _Client(connection, asyncio.Queue(CLIENT_QUEUE))
        self.counters["clients"] += 1
        await connection.send(json.dumps({"op": "serverInfo", "name": self.name, "capabilities": [],
                                          "metadata": {}, "sessionId": str(id(self))}))
        await connection.send(json.dumps({"op": "advertise", "channels": list(self._channels.values())}))
        self._clients.append(client)
        sender = asyncio.create_task(self._send_queued(client))
        try:
            async for request in connection:
                self._requested(client, request)
        except ConnectionClosed:
            pass
        finally:
            self._clients.remove(client)
            sender.cancel()

    def _requested(self, client: _Client, request: str | bytes) -> None:
        """A client's request: subscribe and unsubscribe are served; anything else is refused, counted
        and told (this server takes no data from viewers)."""
        try:
            if isinstance(request, bytes):
                raise ValueError("binary requests (client publishing, services) are not served")
            message = json.loads(request)
            op = message["op"]
            if op == "subscribe":
                known = {channel["id"] for channel in self._channels.values()}
                for subscription in message["subscriptions"]:
                    sub_id, channel_id = int(subscription["id"]), int(subscription["channelId"])
                    if channel_id not in known or not 0 <= sub_id < 1 << 32:
                        raise ValueError(f"no channel {channel_id}, or a subscription id out of range")
                    client.subscriptions[sub_id] = channel_id
            elif op == "unsubscribe":
                for sub_id in message["subscriptionIds"]:
                    client.subscriptions.pop(int(sub_id), None)
            else:
                raise ValueError(f"op {op!r} is not served (subscribe and unsubscribe only)")
        except (ValueError, KeyError, TypeError) as exc:
            self.counters["requests_refused"] += 1
            self._queue(client, (json.dumps({"op": "status", "level": 2, "message": f"refused: {exc}"}), None))

    def _queue(self, client: _Client, item: tuple) -> None:
        try:
            client.queue.put_nowait(item)
        except asyncio.QueueFull:
            self.counters["messages_dropped"] += 1

    async def _send_queued(self, client: _Client) -> None:
        with contextlib.suppress(ConnectionClosed):
            while True:
                frame, since = await client.queue.get()
                await client.connection.send(frame)
                if since is not None:
                    self.counters["messages_sent"] += 1
                    self._latencies[self._latency_count % LATENCIES] = time.monotonic() - since
                    self._latency_count += 1

    def advertise(self, key: str, topic: str, typename: str, schema: str) -> None:
        """A channel of ROS 2 messages (CDR, its ros2msg definition), told to viewers from now on."""
        def add() -> None:
            channel = {"id": len(self._channels) + 1, "topic": topic, "encoding": "cdr", "schemaName": typename,
                       "schema": schema, "schemaEncoding": "ros2msg"}
            self._channels[key] = channel
            for client in self._clients:
                self._queue(client, (json.dumps({"op": "advertise", "channels": [channel]}), None))
        self._loop.call_soon_threadsafe(add)

    def log(self, key: str, times_ns: list[int], rows: list[bytes]) -> None:
        """Messages of a channel (serialised), stamped, for every viewer subscribed to it."""
        if not self._clients:  # nobody watching: not even the hand-off
            return
        since = self.block_began if self.block_began is not None else time.monotonic()
        self._loop.call_soon_threadsafe(self._fan_out, key, times_ns, rows, since)

    def _fan_out(self, key: str, times_ns: list[int], rows: list[bytes], since: float) -> None:
        channel = self._channels.get(key)
        if channel is None:
            return
        for client in self._clients:
            for sub_id, channel_id in client.subscriptions.items():
                if channel_id == channel["id"]:
                    for t, row in zip(times_ns, rows, strict=True):
                        self._queue(client, (_MESSAGE_HEADER.pack(MESSAGE_DATA, sub_id, t) + row, since))

    def summary(self) -> dict:
        """Counters, and the latency from the cycle that made a message to its send, p50 / p99 (ms)."""
        n = min(self._latency_count, LATENCIES)
        latencies = self._latencies[:n] * 1e3
        pick = (lambda q: round(float(np.percentile(latencies, q)), 3)) if n else (lambda q: None)
        return self.counters | {"latency_p50_ms": pick(50), "latency_p99_ms": pick(99), "latency_samples": n}

    def close(self) -> None:
        """Every connection closed, the port released."""
        if self._thread.is_alive() and self._stop is not None:
            self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
            self._thread.join(STARTUP_TIMEOUT_S)
