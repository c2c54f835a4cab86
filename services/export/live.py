"""``sarbot foxglove``: the key space, live, to Foxglove over its WebSocket protocol.

A zenoh subscription on ``--keys`` (default ``sar/**``) hands samples to one worker thread
(never work in a zenoh callback); the worker converts each sarbot message to Foxglove's
well-known schemas (:func:`services.export.foxglove_out.convert`, the same as the export) and
logs it on a ``foxglove-sdk`` channel per topic; the SDK's server sends it to every
connected Foxglove app. It listens on 127.0.0.1 unless ``--host`` says otherwise: the server
has no authentication. Samples that are not sarbot messages are counted and dropped; when
the worker falls behind, the oldest samples of the queue are dropped and counted.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import Counter, deque
from typing import Any

import foxglove
import zenoh

from common.codec import DecodeError, decode
from common.config import NodeSettings
from common.connect import SETUP_ERRORS, add_wait_argument, setup_failure, wait_for_router
from common.node import Node
from services.export.foxglove_out import convert
from services.export.scene import SensorFrames

#: Samples waiting for the worker before the oldest are dropped (2 s of every stream at 10 Hz).
MAX_QUEUE = 200


class Bridge:
    """zenoh samples → Foxglove channels (created as topics appear)."""

    def __init__(self, context: foxglove.Context, frames: SensorFrames) -> None:
        self.context = context
        self.frames = frames
        self.channels: dict[str, foxglove.Channel] = {}
        self.sent: Counter[str] = Counter()
        self.not_sarbot = 0
        self.dropped = 0
        self._queue: deque[tuple[str, bytes, int]] = deque()
        self._cond = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._loop, name="foxglove-bridge", daemon=True)
        self._thread.start()

    def on_sample(self, sample: zenoh.Sample) -> None:  # zenoh thread: hand over only
        if sample.kind != zenoh.SampleKind.PUT:
            return
        with self._cond:
            if len(self._queue) >= MAX_QUEUE:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait(0.2)
                if self._closing:
                    return
                key, payload, log_time = self._queue.popleft()
            self.forward(key, payload, log_time)

    def forward(self, key: str, payload: bytes, log_time: int) -> None:
        try:
            msg = decode(payload)
        except DecodeError:
            self.not_sarbot += 1
            return
        for topic, out in convert(key, msg, self.frames):
            channel = self.channels.get(topic)
            if channel is None:
                schema = type(out).get_schema()
                channel = self.channels[topic] = foxglove.Channel(
                    topic, schema=schema, message_encoding="protobuf", context=self.context)
            channel.log(out.encode(), log_time=log_time)
            self.sent[topic] += 1

    def close(self) -> None:
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(2.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sarbot foxglove", description=__doc__.split("\n")[0])
    p.add_argument("--keys", default="sar/**", help="key expression to serve (default sar/**)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1 only)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765, Foxglove's)")
    p.add_argument("--connect", action="append", help="router endpoint(s), default tcp/127.0.0.1:7447")
    p.add_argument("--config", help="settings file")
    add_wait_argument(p)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    overrides: dict[str, Any] = {"log_level": "INFO"}
    if args.connect:
        overrides["connect"] = [e for item in args.connect for e in item.split(",")]
    try:
        settings = NodeSettings.build(overrides, args.config)
        wait_for_router(settings, args.wait, "sarbot foxglove")
    except SETUP_ERRORS as exc:
        return setup_failure(exc)
    context = foxglove.Context()
    try:
        server = foxglove.start_server(name="sarbot", host=args.host, port=args.port, context=context)
    except Exception as exc:  # the SDK raises its own error types for a taken port
        print(f"error: sarbot foxglove: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    bridge = Bridge(context, SensorFrames())
    with Node("foxglove", settings) as node:
        sub = node.session.declare_subscriber(args.keys, bridge.on_sample)
        node.log.info("serving", keys=args.keys, url=f"ws://{args.host}:{server.port}")
        node.run()
        sub.undeclare()
    bridge.close()
    server.stop()
    print(f"sent {sum(bridge.sent.values())} messages on {len(bridge.sent)} topics; "
          f"dropped {bridge.dropped} (queue full), {bridge.not_sarbot} not sarbot", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
