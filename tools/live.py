"""`run --live` / `world --live`: a running run served to Foxglove over its WebSocket protocol.

The world process starts a Foxglove server (`foxglove-sdk`) and publishes, as the run goes:
* `/scene` (foxglove.SceneUpdate, every tick): every vehicle a box at its true pose (x along the
  road, y flipped so that the ramp is on the right, as in the video), coloured by role (main-lane
  CAV, ramp CAV, HDV, obstacle, crashed), labelled with id and speed; the interaction topology
  as arrows from each CAV to its parents (Algorithm 1 on the world's state and the lanes the
  CAVs announce in their States);
* `/vehicle/<id>/shield` (JSON, every tick): what its command said: acceleration, announced
  next speed, fallback, slack;
* `/vehicle/<id>/messages` (JSON, every tick): V2V messages seen from it so far, per kind;
* every message of the run on its own key, JSON-encoded with the kind's JSON schema: the
  topics and schemas of `v2x-mass export`, so a layout made for a recording works live. One
  key carries three kinds (`world/control`: EpisodeStart, EpisodeEnd, Shutdown); the export has
  a channel per kind on it, as MCAP allows, but the SDK wants one channel per topic, so live it
  is one channel with the union's schema (`control`).
Agents never import this module; the world imports it only with `--live`.
"""

from __future__ import annotations

import logging
import math
import threading

import msgspec

from typing import Union

from v2x_mass import keyspace, messages as m, roadmap, topology
from v2x_mass.dynamics import DT_S
from v2x_mass.errors import UserError

DEFAULT_PORT = 8765
SUBPROTOCOL = "foxglove.sdk.v1"     # the WebSocket subprotocol the SDK's server speaks


class _RefusedClients(logging.Filter):
    """The SDK logs one line per refused WebSocket handshake (a client without the
    subprotocol, a browser, a port scanner): the first becomes a line that says what a
    client must do, the rest are counted (`LiveView.refused`)."""

    def __init__(self, port: int):
        super().__init__()
        self.port, self.count = port, 0

    def filter(self, record: logging.LogRecord) -> bool:
        if "handshake failed" not in record.getMessage():
            return True
        self.count += 1
        if self.count > 1:
            return False
        record.msg = (f"live view on port {self.port}: refused a client (WebSocket handshake "
                      f"failed): connect with Foxglove's Open connection, which speaks the "
                      f"subprotocol {SUBPROTOCOL}; further refusals are counted, not shown")
        record.args = ()
        return True
CONTROL = Union[m.EpisodeStart, m.EpisodeEnd, m.Shutdown]    # what world/control carries
COLOURS = {"main": (0.16, 0.47, 0.85), "ramp": (0.95, 0.55, 0.1), "hdv": (0.6, 0.6, 0.6),
           "obstacle": (0.1, 0.1, 0.1), "crashed": (0.85, 0.1, 0.1),
           "arrow": (0.1, 0.7, 0.3)}


class LiveError(UserError, RuntimeError):
    """The live view could not be served (a busy port, a bad host)."""


class LiveView:
    """A Foxglove WebSocket server fed with the run's samples and the world's ticks."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT):
        import foxglove
        from foxglove.channels import SceneUpdateChannel

        self._fg = foxglove
        try:
            self.server = foxglove.start_server(name="v2x-mass", host=host, port=port)
        except Exception as e:      # noqa: BLE001 - the SDK's FoxgloveError: say it in a line
            raise LiveError(f"live view on {host}:{port}: {e}") from None
        self.port = self.server.port
        self._refused = _RefusedClients(self.port)
        logging.getLogger("foxglove.websocket.server").addFilter(self._refused)
        self.scene = SceneUpdateChannel("/scene")
        self._lock = threading.Lock()
        self._channels: dict[str, object] = {}
        self._schemas: dict[str, object] = {}
        self.intent: dict[int, int] = {}        # last announced lane per CAV
        self.counts: dict[int, dict[str, int]] = {}
        self.commands: dict[int, m.Command] = {}

    # -- samples (Zenoh threads) -------------------------------------------------------------
    def on_sample(self, key: str, payload: bytes) -> None:
        """Every message of the run: its export topic, and what the scene needs."""
        from v2x_mass.tools.record import KINDS, inner_payload
        data = inner_payload(payload)
        try:
            msg = m.decode(data)
        except m.MessageError:
            try:
                msg = m.decode_world(data)
            except m.MessageError:
                return
        kind = type(msg).__struct_config__.tag
        if kind not in KINDS:
            return
        with self._lock:
            if isinstance(msg, m.State):
                self.intent[msg.sender] = msg.target_lane
            if kind in m.KEY_KINDS:
                c = self.counts.setdefault(msg.sender, {})
                c[kind] = c.get(kind, 0) + 1
            elif isinstance(msg, m.CommandBatch):
                for cmd in msg.commands:
                    self.commands[cmd.sender] = cmd
            ch = self._channels.get(key)
            if ch is None:
                name, cls = ((keyspace.CONTROL, CONTROL) if keyspace.is_control(key)
                             else (kind, KINDS[kind]))
                ch = self._channels[key] = self._fg.Channel(
                    key, message_encoding="json", schema=self._schema(name, cls),
                    metadata={"kind": name})
        ch.log(msgspec.json.encode(msg))

    def _schema(self, kind: str, cls):
        s = self._schemas.get(kind)
        if s is None:
            s = self._schemas[kind] = self._fg.Schema(
                name=kind, encoding="jsonschema", data=msgspec.json.encode(msgspec.json.schema(cls)))
        return s

    # -- ticks (the world's loop) --------------------------------------------------------------
    def on_tick(self, episode) -> None:
        """After the world integrated a tick: the scene and the per-vehicle topics."""
        from foxglove.messages import SceneUpdate

        w = episode.world
        ns = int(round(w.tick * DT_S * 1e9))
        with self._lock:
            intent = dict(self.intent)
            commands = dict(self.commands)
            counts = {k: dict(v) for k, v in self.counts.items()}
        entities = [self._vehicle(w, i, ns) for i in range(w.n)]
        entities.append(self._obstacle(w, ns))
        entities.append(self._topology(w, intent, ns))
        self.scene.log(SceneUpdate(entities=entities), log_time=ns)
        for i in w.cav_ids:
            cmd = commands.get(i)
            shield = {"tick": int(w.tick), "speed_mps": float(w.speed[i])}
            if cmd is not None:
                shield.update(accel_mps2=cmd.accel, next_speed_mps=cmd.next_speed,
                              fallback=cmd.fallback, slack=cmd.slack, command_tick=cmd.tick)
            self._json(f"/vehicle/{i}/shield", shield, ns)
            self._json(f"/vehicle/{i}/messages", {"tick": int(w.tick), **counts.get(i, {})}, ns)

    def _json(self, topic: str, doc: dict, ns: int) -> None:
        with self._lock:
            ch = self._channels.get(topic)
            if ch is None:
                ch = self._channels[topic] = self._fg.Channel(topic, message_encoding="json")
        ch.log(msgspec.json.encode(doc), log_time=ns)

    def _entity(self, ident: str, ns: int, **kw):
        from foxglove.messages import Duration, SceneEntity, Timestamp
        return SceneEntity(timestamp=Timestamp(ns // 1_000_000_000, ns % 1_000_000_000),
                           frame_id="road", id=ident, lifetime=Duration(1, 0), **kw)

    def _vehicle(self, w, i: int, ns: int):
        from foxglove.messages import CubePrimitive, TextPrimitive, Vector3
        if w.crashed[i]:
            role = "crashed"
        elif not w.is_cav[i]:
            role = "hdv"
        else:
            role = "ramp" if roadmap.is_ramp(int(w.lane[i])) else "main"
        pose = _pose(float(w.x[i]), float(w.y[i]), float(w.heading[i]), 0.75)
        label = _pose(float(w.x[i]), float(w.y[i]), 0.0, 2.5)
        return self._entity(
            f"vehicle/{i}", ns,
            cubes=[CubePrimitive(pose=pose, size=Vector3(x=5.0, y=2.0, z=1.5),
                                 color=_colour(role))],
            texts=[TextPrimitive(pose=label, billboard=True, font_size=14.0, scale_invariant=True,
                                 color=_colour("obstacle"),
                                 text=f"{i} {float(w.speed[i]):.1f} m/s")])

    def _obstacle(self, w, ns: int):
        from foxglove.messages import CubePrimitive, Vector3
        ob = w.obstacle
        return self._entity("obstacle", ns, cubes=[CubePrimitive(
            pose=_pose(ob.x, ob.y, 0.0, 0.75), size=Vector3(x=ob.length, y=ob.width, z=1.5),
            color=_colour("obstacle"))])

    def _topology(self, w, intent: dict[int, int], ns: int):
        from foxglove.messages import ArrowPrimitive
        nodes = [topology.Node(i, float(w.x[i]), int(w.lane[i]), intent.get(i))
                 for i in range(w.n) if not w.crashed[i]]
        arrows = []
        for me in nodes:
            if not w.is_cav[me.id]:
                continue
            for p in topology.parents_of(me, nodes).parents:
                dx, dy = float(w.x[p] - w.x[me.id]), float(w.y[p] - w.y[me.id])
                dist = math.hypot(dx, dy)
                if dist < 1e-6:
                    continue
                arrows.append(ArrowPrimitive(
                    pose=_pose(float(w.x[me.id]), float(w.y[me.id]), math.atan2(dy, dx), 2.0),
                    shaft_length=max(dist - 1.5, 0.1), shaft_diameter=0.25, head_length=1.5,
                    head_diameter=0.8, color=_colour("arrow")))
        return self._entity("topology", ns, arrows=arrows)

    @property
    def refused(self) -> int:
        """WebSocket clients refused so far (a failed handshake)."""
        return self._refused.count

    def close(self) -> None:
        self.server.stop()
        logging.getLogger("foxglove.websocket.server").removeFilter(self._refused)


def _pose(x: float, y: float, heading: float, z: float):
    """A pose on the road with y flipped (the road map's y grows towards the ramp)."""
    from foxglove.messages import Pose, Quaternion, Vector3
    yaw = -heading
    return Pose(position=Vector3(x=x, y=-y, z=z),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


def _colour(role: str):
    from foxglove.messages import Color
    r, g, b = COLOURS[role]
    return Color(r=r, g=g, b=b, a=1.0)


def parse_live(text: str) -> tuple[str, int]:
    """"[HOST:]PORT" -> (host, port); the host defaults to 127.0.0.1 (loopback only)."""
    host, sep, port = text.rpartition(":")
    if not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"--live takes [HOST:]PORT, got {text!r}")
    return (host if sep and host else "127.0.0.1"), int(port)

