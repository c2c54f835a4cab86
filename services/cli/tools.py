"""Operator tools in the spirit of ``ros2 topic``: echo, hz, get, services, schema."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections import defaultdict
from typing import Any

import zenoh

from common import keys
from common.codec import DecodeError, decode, kind_from_encoding
from common.config import ConfigError, NodeSettings
from common.connect import NoRouter, add_wait_argument, router_session
from common.messages import KINDS, Message, ServiceStats, kind_schema
from common.node import GetReply, iter_samples
from common.node import get as zget


def _parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"sarbot {prog}", description=description)
    p.add_argument("--connect", action="append", help="router endpoint(s), default tcp/127.0.0.1:7447")
    p.add_argument("--config", help="settings file")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    add_wait_argument(p)
    p.set_defaults(prog=prog)
    return p


def _session(args: argparse.Namespace) -> zenoh.Session:
    overrides: dict[str, Any] = {"log_level": "WARNING"}
    if args.connect:
        overrides["connect"] = [e for item in args.connect for e in item.split(",")]
    try:
        settings = NodeSettings.build(overrides, args.config)
    except ConfigError as exc:
        raise SystemExit(f"error: {exc}") from None
    try:
        return router_session(settings, args.wait, f"sarbot {args.prog}")
    except NoRouter as exc:
        raise SystemExit(f"error: {exc}") from None


def _stop_on_signal() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def summarize(msg: Message, full: bool = False) -> dict[str, Any]:
    """JSON-ready view of a message; arrays and blobs are summarized unless ``full``."""
    data = msg.model_dump(mode="json")
    if full:
        return data

    def shrink(v: Any) -> Any:
        if isinstance(v, dict):
            if set(v) == {"dtype", "shape", "data"}:
                return {"dtype": v["dtype"], "shape": v["shape"]}
            return {k: shrink(x) for k, x in v.items()}
        if isinstance(v, list):
            return [shrink(x) for x in v]
        if isinstance(v, str) and len(v) > 120:
            return f"<{len(v)} chars>"
        return v

    return {"kind": msg.KIND, **shrink(data)}


def _describe(key: str, payload: bytes, encoding: str, full: bool) -> dict[str, Any]:
    if kind_from_encoding(encoding) or payload[:1] == b"\x94":
        try:
            return {"key": key, **summarize(decode(payload), full)}
        except DecodeError as exc:
            return {"key": key, "error": exc.reason, "bytes": len(payload)}
    if "json" in encoding:
        try:
            return {"key": key, "json": json.loads(payload)}
        except ValueError:
            pass
    try:
        return {"key": key, "text": payload.decode("utf-8")}
    except UnicodeDecodeError:
        return {"key": key, "bytes": len(payload), "encoding": encoding}


def _print(item: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(item), flush=True)
        return
    print(f"--- {item.pop('key')}")
    for k, v in item.items():
        print(f"  {k}: {json.dumps(v) if isinstance(v, dict | list) else v}")
    sys.stdout.flush()


def echo(argv: list[str]) -> int:
    p = _parser("echo", "Print decoded samples published on a key expression.")
    p.add_argument("keyexpr")
    p.add_argument("-n", "--count", type=int, default=0, help="stop after N samples")
    p.add_argument("--timeout", type=float, default=0, help="stop after S seconds")
    p.add_argument("--full", action="store_true", help="include array data")
    args = p.parse_args(argv)
    stop = _stop_on_signal()
    if args.timeout:
        threading.Timer(args.timeout, stop.set).start()
    n = 0
    with _session(args) as session:
        for s in iter_samples(session, args.keyexpr, stop):
            _print(_describe(s.key, s.payload, s.encoding, args.full), args.json)
            n += 1
            if args.count and n >= args.count:
                stop.set()
    return 0 if n or not args.count else 1


def hz(argv: list[str]) -> int:
    p = _parser("hz", "Rate and bandwidth of each key matching a key expression.")
    p.add_argument("keyexpr")
    p.add_argument("--window", type=float, default=1.0, help="report period (s)")
    p.add_argument("--duration", type=float, default=0, help="stop after S seconds")
    args = p.parse_args(argv)
    stop = _stop_on_signal()
    counts: dict[str, list[float]] = defaultdict(lambda: [0, 0])
    totals: dict[str, list[float]] = defaultdict(lambda: [0, 0])
    start = last = time.monotonic()
    lock = threading.Lock()

    def on_sample(s: zenoh.Sample) -> None:
        n = len(s.payload)
        with lock:
            for d in (counts, totals):
                d[str(s.key_expr)][0] += 1
                d[str(s.key_expr)][1] += n

    with _session(args) as session:
        sub = session.declare_subscriber(args.keyexpr, on_sample)
        while not stop.wait(0.05):
            now = time.monotonic()
            if args.duration and now - start >= args.duration:
                break
            if now - last >= args.window:
                with lock:
                    snap = {k: v[:] for k, v in counts.items()}
                    counts.clear()
                dt, last = now - last, now
                if not args.json:
                    for k, (n, b) in sorted(snap.items()):
                        print(f"{k}: {n / dt:8.1f} msg/s {b / dt / 1e6:9.3f} MB/s")
                    sys.stdout.flush()
        sub.undeclare()
    elapsed = time.monotonic() - start
    summary = {k: {"messages": int(n), "msg_per_s": n / elapsed, "mb_per_s": b / elapsed / 1e6}
               for k, (n, b) in totals.items()}
    if args.json:
        print(json.dumps({"duration_s": elapsed, "keys": summary}))
    return 0


def get(argv: list[str]) -> int:
    p = _parser("get", "Send a query (selector with ?a=1;b=2 parameters) and print every reply.")
    p.add_argument("selector")
    p.add_argument("--timeout", type=float, default=5.0)
    p.add_argument("--payload", help="text payload to send with the query")
    p.add_argument("--full", action="store_true", help="include array data")
    args = p.parse_args(argv)
    with _session(args) as session:
        payload = args.payload.encode() if args.payload else None
        replies = zget(session, args.selector, payload=payload, timeout=args.timeout)
    for r in replies:
        if r.key is None:
            item = {"key": "(error)", "error": r.error}
        else:
            item = _describe(r.key, r.payload, r.encoding, args.full)
        _print(item, args.json)
    if not replies:
        print(f"no replies for {args.selector}", file=sys.stderr)
        return 1
    return 0 if any(r.key is not None for r in replies) else 1


def _stats_of(replies: list[GetReply]) -> ServiceStats | None:
    for r in replies:
        if isinstance(r.value, ServiceStats):
            return r.value
    return None


def services(argv: list[str]) -> int:
    p = _parser("services", "Services alive now (liveliness tokens) with their stats.")
    p.add_argument("--timeout", type=float, default=2.0)
    args = p.parse_args(argv)
    rows: list[dict[str, Any]] = []
    with _session(args) as session:
        tokens = sorted(
            {str(r.ok.key_expr) for expr in (keys.all_alive(), keys.center_alive("*"))
             for r in session.liveliness().get(expr, timeout=args.timeout) if r.ok is not None}
        )
        for token in tokens:
            parts = token.split("/")
            robot, service = parts[1], parts[3]
            stats_key = keys.center_stats(service) if robot == keys.CENTER else keys.stats(robot, service)
            found = _stats_of(zget(session, stats_key, ServiceStats, timeout=args.timeout))
            rows.append({"robot": robot, "service": service, "token": token,
                         "stats": found.model_dump(mode="json") if found else None})
    if args.json:
        print(json.dumps({"services": rows}))
        return 0
    if not rows:
        print("no services alive")
        return 0
    head = f"{'ROBOT':<10} {'SERVICE':<12} {'PID':>7} {'UPTIME':>8} {'RECV':>8} {'DROP':>6} " \
           f"{'BAD':>5} {'P50ms':>7} {'P99ms':>7}  LAST ERROR"
    print(head)
    for row in rows:
        st: dict[str, Any] | None = row["stats"]
        if st is None:
            print(f"{row['robot']:<10} {row['service']:<12} {'(no stats reply)':>7}")
            continue
        subs = st["subscriptions"]
        recv = sum(s["received"] for s in subs)
        drop = sum(s["dropped"] for s in subs)
        bad = sum(s["decode_errors"] for s in subs)
        p50 = max((s["handler_p50_ms"] for s in subs), default=0.0)
        p99 = max((s["handler_p99_ms"] for s in subs), default=0.0)
        err = (st["last_error"] or "")[:60]
        print(f"{row['robot']:<10} {row['service']:<12} {st['pid']:>7} {st['uptime_s']:>7.0f}s "
              f"{recv:>8} {drop:>6} {bad:>5} {p50:>7.2f} {p99:>7.2f}  {err}")
    return 0


def schema(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="sarbot schema", description="JSON Schema of message kinds.")
    p.add_argument("kind", nargs="?", help=f"one of: {', '.join(sorted(KINDS))}")
    args = p.parse_args(argv)
    if args.kind is None:
        out: dict[str, Any] = {k: kind_schema(cls) for k, cls in sorted(KINDS.items())}
    elif args.kind in KINDS:
        out = kind_schema(KINDS[args.kind])
    else:
        print(f"sarbot schema: unknown kind {args.kind!r}; one of: {', '.join(sorted(KINDS))}",
              file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2))
    return 0
