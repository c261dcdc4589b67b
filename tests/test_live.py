"""`run --live`: a live distributed run served over Foxglove's WebSocket protocol.

A real run (agents in a process of their own, real-time mode) with `--live PORT`; a real
WebSocket client (the `websockets` package, subprotocol foxglove.sdk.v1) connects, reads the
advertised channels, subscribes to the scene and to one vehicle's shield topic, and receives
ticks as the run goes: a SceneUpdate (protobuf) and a JSON shield document of a tick.
"""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import struct
import subprocess
import sys
import time

import pytest
import websockets

pytestmark = pytest.mark.slow     # real processes or long runs: the full tier only

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _watch(port: int, deadline: float) -> dict:
    """Connect, subscribe to /scene and /vehicle/0/shield, collect one message of each. A topic
    whose data has not come 2 s after its subscription is subscribed again: the Foxglove
    server can advertise a new channel a moment before it accepts subscriptions to it
    ("attempted to subscribe to unknown channel", about one try in three on a loaded machine)."""
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    wanted = ("/scene", "/vehicle/0/shield")
    got: dict = {"channels": {}}
    subscribed: dict[int, str] = {}           # subscription id -> topic
    asked: dict[str, float] = {}              # topic -> when it was last subscribed to

    async def subscribe(topic: str) -> None:
        sub = len(subscribed) + 1
        subscribed[sub] = topic
        asked[topic] = time.monotonic()
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sub, "channelId": got["channels"][topic]["id"]}]}))

    async with ws:
        while time.monotonic() < deadline and not set(wanted) <= set(got):
            for topic in wanted:
                if topic in asked and topic not in got and time.monotonic() - asked[topic] > 2.0:
                    await subscribe(topic)
            try:
                raw = await asyncio.wait_for(ws.recv(), max(0.1, min(1.0, deadline - time.monotonic())))
            except asyncio.TimeoutError:
                continue
            if isinstance(raw, str):
                op = json.loads(raw)
                if op["op"] == "advertise":
                    for ch in op["channels"]:
                        got["channels"][ch["topic"]] = ch
                        if ch["topic"] in wanted and ch["topic"] not in asked:
                            await subscribe(ch["topic"])
                continue
            assert raw[0] == 0x01                                 # message data
            sub, log_ns = struct.unpack_from("<IQ", raw, 1)
            topic = subscribed[sub]
            got.setdefault("topics", []).append(topic)
            got.setdefault(topic, (log_ns, raw[13:]))
    return got


def test_a_live_run_streams_ticks_to_a_websocket_client():
    port = _free_port()
    # episodes enough to be still running when the client has seen it all, even on a loaded
    # machine: the Ctrl-C below must interrupt a live run
    run = subprocess.Popen(CLI + ["run", "--live", str(port), "--mode", "realtime", "--processes",
                                  "1", "--policy", "rule", "--seed", "3", "--episodes", "6",
                                  "--json"],
                           # Ctrl-C as a terminal delivers it (a test run started in the
                           # background inherits SIGINT ignored, and so would the child)
                           preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        got = asyncio.run(_watch(port, time.monotonic() + 60.0))
    finally:
        run.send_signal(signal.SIGINT)
        out, err = run.communicate(timeout=60)
    assert "/scene" in got and "/vehicle/0/shield" in got, (got.get("topics"), err[-2000:])
    scene = got["channels"]["/scene"]
    assert scene["encoding"] == "protobuf" and scene["schemaName"] == "foxglove.SceneUpdate"
    ns, payload = got["/scene"]
    assert ns > 0 and len(payload) > 100                     # boxes, labels, arrows of a tick
    ns, payload = got["/vehicle/0/shield"]
    doc = json.loads(payload)
    assert doc["tick"] >= 1 and doc["tick"] * 1e9 / 15 == pytest.approx(ns, abs=1e3)
    assert "accel_mps2" in doc and doc["fallback"] is None
    # the run's own messages are advertised on their keys with the export's JSON schemas
    states = [c for t, c in got["channels"].items() if t.endswith("/state")]
    assert states and states[0]["encoding"] == "json" and states[0]["schemaEncoding"] == "jsonschema"
    # world/control carries three kinds: one channel (the SDK's rule), the union's schema
    control = [c for t, c in got["channels"].items() if t.endswith("/world/control")]
    assert control and control[0]["schemaName"] == "control", list(got["channels"])
    assert run.returncode == 130 and "interrupted" in err
