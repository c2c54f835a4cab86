"""Requirement: the MCAP's schemas say exactly how to decode a message. This decoder knows
only msgpack, numpy and the rule in docs/formats/mcap.md; it reads each channel's schema
from the file and must rebuild every message the codec decodes, field for field."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from mcap.reader import make_reader

from common.codec import decode
from tests.recordings import write_sim_recording


def _resolve(node: dict[str, Any], root: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in node:
        node = root["$defs"][node["$ref"].removeprefix("#/$defs/")]
    return node


def _walk(value: Any, node: dict[str, Any], root: dict[str, Any], bins: list[bytes]) -> Any:
    """The rule: an ``x-sarbot-array`` object is bin ``buf`` as ``dtype``/``shape``; ``x-msgpack: bin``
    is bytes; objects and arrays recurse by their schema; anything else is as msgpack gave it."""
    node = _resolve(node, root)
    for alt in node.get("anyOf", []):  # optional fields: the branch that fits the value
        alt = _resolve(alt, root)
        if (value is None) == (alt.get("type") == "null"):
            node = alt
            break
    if node.get("x-sarbot-array"):
        assert set(value) == {"dtype", "shape", "buf"}
        dtype = np.dtype(value["dtype"]).newbyteorder("<")
        return np.frombuffer(bins[value["buf"]], dtype=dtype).reshape(value["shape"])
    if node.get("x-msgpack") == "bin":
        assert isinstance(value, bytes)
        return value
    if isinstance(value, dict) and "properties" in node:
        assert set(value) <= set(node["properties"]), f"{set(value) - set(node['properties'])} not in schema"
        return {k: _walk(v, node["properties"][k], root, bins) for k, v in value.items()}
    if isinstance(value, list) and isinstance(node.get("items"), dict):
        return [_walk(v, node["items"], root, bins) for v in value]
    return value


def schema_decode(schema: dict[str, Any], payload: bytes) -> dict[str, Any]:
    items = msgpack.unpackb(payload, raw=False)
    prefix = schema["prefixItems"]
    assert schema["type"] == "array" and len(items) >= schema["minItems"]
    assert [items[0], items[1], items[2]] == [p["const"] for p in prefix[:3]]
    bins = items[4:]
    assert all(isinstance(b, bytes) for b in bins)
    out: dict[str, Any] = _walk(items[3], prefix[3], schema, bins)
    return out


def _same(mine: Any, theirs: Any) -> None:
    if isinstance(mine, np.ndarray):
        np.testing.assert_array_equal(mine, theirs)
    elif isinstance(mine, dict):
        assert set(mine) == set(theirs)
        for k in mine:
            _same(mine[k], theirs[k])
    elif isinstance(mine, list | tuple):
        assert len(mine) == len(theirs)
        for a, b in zip(mine, theirs, strict=True):
            _same(a, b)
    else:
        assert mine == theirs


def test_every_message_decodes_from_its_schema_and_the_rule(tmp_path: Path) -> None:
    path = tmp_path / "site.mcap"
    counts = write_sim_recording(path, frames=2)
    decoded: dict[str, int] = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "msgpack"
            spec = json.loads(schema.data)
            assert spec["x-sarbot-wire"] == "sarbot-msgpack/1" and spec["title"] == schema.name
            mine = schema_decode(spec, message.data)
            theirs = decode(message.data).model_dump(mode="python", exclude_unset=True)
            _same(mine, {k: v for k, v in theirs.items() if k in mine})
            assert set(theirs) - set(mine) <= {k for k, v in theirs.items() if v is None}
            decoded[channel.topic] = decoded.get(channel.topic, 0) + 1
    assert decoded == dict(counts)
    kinds = {json.loads(s.data)["title"] for s in make_reader(path.open("rb")).get_summary().schemas.values()}
    assert {"PointCloud", "CompressedImage", "LaserScan", "Odometry", "Calibration", "Clusters",
            "Report", "Openings"} <= kinds
