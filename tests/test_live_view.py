"""The live view (grapple/records/live_view.py): Foxglove's WebSocket protocol for clients with the
token only, subscriptions served, nothing taken from viewers, a slow viewer never holding up the writer."""

from __future__ import annotations

import asyncio
import json
import struct

import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from grapple.records.live_view import CLIENT_QUEUE, MAX_CLIENT_MESSAGE, LiveView, token_of

STRING = "string data\n"


@pytest.fixture
def live():
    view = LiveView("test")
    view.advertise("a", "/a", "std_msgs/msg/String", STRING)
    yield view
    view.close()


async def _json(ws) -> dict:
    return json.loads(await asyncio.wait_for(ws.recv(), 5))


async def _subscribed(ws, subscriptions: list[tuple[int, int]]) -> None:
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": s, "channelId": c} for s, c in subscriptions]}))
    await asyncio.sleep(0.1)


def test_only_a_client_with_the_token_and_the_protocol_gets_in(live):
    async def attempts():
        port = live.port
        for url in (f"ws://127.0.0.1:{port}/", f"ws://127.0.0.1:{port}/?token=", f"ws://127.0.0.1:{port}/?token=x" + live.token,
                    f"ws://127.0.0.1:{port}/?token={live.token[:-1]}"):
            with pytest.raises(InvalidStatus, match="401"):
                async with connect(url, subprotocols=["foxglove.sdk.v1"]):
                    pass
        with pytest.raises(InvalidStatus, match="400"):  # the token, but not a Foxglove client
            async with connect(live.url):
                pass
        async with connect(live.url, subprotocols=["foxglove.sdk.v1"]) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            assert (await _json(ws))["op"] == "serverInfo"

    asyncio.run(attempts())
    assert live.counters["clients_refused"] == 4 and live.counters["clients"] == 1
    assert live.url.startswith("ws://127.0.0.1:")
    assert token_of(b"k" * 32) == token_of(b"k" * 32) != token_of(b"j" * 32) and len(token_of(b"k" * 32)) == 32


def test_channels_are_advertised_with_their_schemas_and_subscriptions_served(live):
    async def session():
        async with connect(live.url, subprotocols=["foxglove.websocket.v1"]) as ws:
            info = await _json(ws)
            assert info["op"] == "serverInfo" and info["capabilities"] == []  # no publishing, parameters, services
            advertised = await _json(ws)
            assert advertised == {"op": "advertise", "channels": [{
                "id": 1, "topic": "/a", "encoding": "cdr", "schemaName": "std_msgs/msg/String", "schema": STRING,
                "schemaEncoding": "ros2msg"}]}
            live.advertise("b", "/b", "std_msgs/msg/String", STRING)  # a channel opened after the client joined
            assert (await _json(ws))["channels"][0]["topic"] == "/b"
            await _subscribed(ws, [(7, 1), (9, 2)])
            live.log("a", [11, 12], [b"one", b"two"])
            live.log("b", [13], [b"three"])
            got = [await asyncio.wait_for(ws.recv(), 5) for _ in range(3)]
            assert [struct.unpack_from("<BIQ", m) + (m[13:],) for m in got] == [
                (1, 7, 11, b"one"), (1, 7, 12, b"two"), (1, 9, 13, b"three")]
            await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [7]}))
            await asyncio.sleep(0.1)
            live.log("a", [14], [b"four"])
            live.log("b", [15], [b"five"])
            assert struct.unpack_from("<BIQ", await asyncio.wait_for(ws.recv(), 5)) == (1, 9, 15)

    asyncio.run(session())
    assert live.counters["messages_sent"] == 4 and live.summary()["latency_samples"] == 4


def test_a_viewer_cannot_publish_or_break_the_server(live):
    async def session():
        async with connect(live.url, subprotocols=["foxglove.sdk.v1"]) as ws:
            await _json(ws), await _json(ws)
            refusals = [
                {"op": "advertise", "channels": [{"id": 1, "topic": "/hand_eye/marker_pose", "encoding": "cdr",
                                                  "schemaName": "geometry_msgs/msg/PoseStamped"}]},
                {"op": "setParameters", "parameters": []},
                {"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 99}]},
                {"op": "subscribe", "subscriptions": [{"id": -1, "channelId": 1}]},
                {"no": "op"}]
            for request in refusals:
                await ws.send(json.dumps(request))
                status = await _json(ws)
                assert status["op"] == "status" and status["level"] == 2 and status["message"].startswith("refused")
            for request in ("not json", b"\x01\x00\x00\x00\x00publish"):  # text that is no JSON; binary publishing
                await ws.send(request)
                assert (await _json(ws))["level"] == 2
            await ws.send("x" * (MAX_CLIENT_MESSAGE + 1))  # absurd: the connection closes, the server stays
            with pytest.raises(ConnectionClosed):
                await asyncio.wait_for(ws.recv(), 5)
        async with connect(live.url, subprotocols=["foxglove.sdk.v1"]) as ws:
            assert (await _json(ws))["op"] == "serverInfo"

    asyncio.run(session())
    assert live.counters["requests_refused"] == 7


def test_a_viewer_that_does_not_read_loses_messages_counted_and_the_writer_goes_on(live):
    async def session():
        async with connect(live.url, subprotocols=["foxglove.sdk.v1"], max_queue=1, close_timeout=0.2) as ws:
            await _json(ws), await _json(ws)
            await _subscribed(ws, [(1, 1)])
            for k in range(2 * CLIENT_QUEUE):  # the viewer reads none of it meanwhile
                live.log("a", [k], [b"m" * 4096])
            await asyncio.sleep(1.0)
            assert live.counters["messages_dropped"] > 0
            first = struct.unpack_from("<BIQ", await asyncio.wait_for(ws.recv(), 5))
            assert first[:2] == (1, 1)

    asyncio.run(session())


def test_without_a_viewer_nothing_is_handed_over():
    view = LiveView("test")
    try:
        view.advertise("a", "/a", "std_msgs/msg/String", STRING)
        view.log("a", [1], [b"x"])
        assert view.summary()["latency_samples"] == 0 and view.counters["messages_sent"] == 0
    finally:
        view.close()


def test_a_taken_port_is_said():
    view = LiveView("test")
    try:
        with pytest.raises(OSError, match=f"127.0.0.1:{view.port}"):
            LiveView("second", port=view.port)
    finally:
        view.close()
