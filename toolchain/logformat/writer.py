"""Write drive logs: one MCAP file, JSON messages, a jsonschema schema on every channel.

The file is written under a temporary name and renamed into place when `close()` succeeds, so a
crash never leaves a log that looks complete. Chunks are small (256 KiB) and zstd-compressed with
CRCs on, so damage costs little and is detected; `read_log(recover=True)` salvages the rest.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

from mcap.writer import CompressionType, Writer

from toolchain.atomic import current_umask
from toolchain.logformat import foxglove
from toolchain.logformat.topics import FORMAT_VERSION, LOG_METADATA, TOPICS, schema_text


def dumps(msg: dict) -> bytes:
    """Compact JSON; NaN/inf refused (they are not JSON and our schemas forbid them)."""
    return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()


class DriveLogWriter:
    """`with DriveLogWriter(path, ego_size=(4.8, 1.9), wheelbase=2.9) as w: w.map(...); w.frame(...)`."""

    def __init__(
        self,
        path: str | Path,
        *,
        ego_size: tuple[float, float],
        wheelbase: float,
        info: dict[str, str] | None = None,
        foxglove_topics: bool = True,
        chunk_size: int = 256 * 1024,
    ):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".partial", dir=self.path.parent)
        os.chmod(self._tmp, 0o666 & ~current_umask())
        self._file = os.fdopen(fd, "wb")
        self._w = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._w.start(profile="", library="sddt")
        self.ego_size = ego_size
        self.foxglove_topics = foxglove_topics
        self._channels: dict[str, int] = {}
        schema_ids: dict[str, int] = {}
        for topic in TOPICS:
            if not topic.required and not foxglove_topics:
                continue
            if topic.schema not in schema_ids:
                schema_ids[topic.schema] = self._w.register_schema(topic.schema, "jsonschema", schema_text(topic.schema))
            self._channels[topic.name] = self._w.register_channel(topic.name, "json", schema_ids[topic.schema])
        meta = {
            "format_version": FORMAT_VERSION,
            "ego_length": repr(float(ego_size[0])),
            "ego_width": repr(float(ego_size[1])),
            "ego_wheelbase": repr(float(wheelbase)),
        }
        meta.update(info or {})
        self._w.add_metadata(LOG_METADATA, meta)
        self._seq: dict[str, int] = {}
        self._closed = False

    def write(self, topic: str, t_ns: int, msg: dict) -> None:
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        self._w.add_message(self._channels[topic], log_time=t_ns, publish_time=t_ns, data=dumps(msg), sequence=seq)

    def map(self, msg: dict) -> None:
        t = msg["timestamp_ns"]
        self.write("/map", t, msg)
        if self.foxglove_topics:
            self.write("/viz/map", t, foxglove.map_scene(t, msg))

    def route(self, t_ns: int, lane_ids: list[int]) -> None:
        self.write("/route", t_ns, {"timestamp_ns": t_ns, "lane_ids": [int(i) for i in lane_ids]})

    def style(self, t_ns: int, style: str) -> None:
        self.write("/driver/style", t_ns, {"timestamp_ns": t_ns, "style": style})

    def frame(self, ego: dict, objects: dict, lights: dict) -> None:
        t = ego["timestamp_ns"]
        self.write("/ego/state", t, ego)
        self.write("/perception/objects", t, objects)
        self.write("/traffic_lights", t, lights)
        if self.foxglove_topics:
            p = ego["pose"]
            self.write("/tf", t, foxglove.frame_transform(t, p["x"], p["y"], p["heading"]))
            self.write("/ego/pose", t, foxglove.pose_in_frame(t, p["x"], p["y"], p["heading"]))
            self.write("/viz/scene", t, foxglove.scene_update(t, ego, self.ego_size, objects["objects"]))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._w.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        if not self._closed:
            self._closed = True
            self._file.close()
            try:
                os.unlink(self._tmp)
            except FileNotFoundError:
                pass

    def __enter__(self) -> "DriveLogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
