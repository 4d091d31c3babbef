"""Make damaged or foreign drive logs from a good one (for the bad-input tests)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from mcap.reader import make_reader
from mcap.writer import Writer

# transform(topic, schema_name, message_bytes) -> None to drop, or (topic, schema_name, bytes)
Transform = Callable[[str, str, bytes], "tuple[str, str, bytes] | None"]


def rewrite(src: Path, dst: Path, transform: Transform, metadata: bool = True) -> Path:
    with open(src, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        schemas_text = {s.name: s.data for s in summary.schemas.values()}
        meta = list(reader.iter_metadata())
        msgs = [(summary.schemas[c.schema_id].name, c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages()]
    with open(dst, "wb") as out:
        w = Writer(out)
        w.start()
        schema_ids: dict[str, int] = {}
        channels: dict[tuple[str, str], int] = {}
        if metadata:
            for m in meta:
                w.add_metadata(m.name, m.metadata)
        for schema_name, topic, t, data in msgs:
            r = transform(topic, schema_name, data)
            if r is None:
                continue
            topic, schema_name, data = r
            if schema_name not in schema_ids:
                schema_ids[schema_name] = w.register_schema(schema_name, "jsonschema", schemas_text.get(schema_name, b"{}"))
            key = (topic, schema_name)
            if key not in channels:
                channels[key] = w.register_channel(topic, "json", schema_ids[schema_name])
            w.add_message(channels[key], log_time=t, publish_time=t, data=data)
        w.finish()
    return dst


def edit_json(topic_match: str, edit: Callable[[dict], None], every: int = 1) -> Transform:
    """Apply `edit` to the decoded message of one topic (every n-th message)."""
    count = {"n": 0}

    def tr(topic, schema, data):
        if topic == topic_match:
            count["n"] += 1
            if (count["n"] - 1) % every == 0:
                msg = json.loads(data)
                edit(msg)
                return topic, schema, json.dumps(msg).encode()
        return topic, schema, data

    return tr


def replace_bytes(topic_match: str, old: bytes, new: bytes, nth: int = 5) -> Transform:
    count = {"n": 0}

    def tr(topic, schema, data):
        if topic == topic_match:
            count["n"] += 1
            if count["n"] == nth:
                assert old in data, (old, data[:200])
                data = data.replace(old, new, 1)
        return topic, schema, data

    return tr
