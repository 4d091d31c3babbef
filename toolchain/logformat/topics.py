"""The drive-log format: topics, their schemas, and the log-level metadata record.

A drive log is one MCAP file of JSON messages at 10 Hz. Every channel carries a `jsonschema`
schema shipped in this package (`schemas/*.json`, documented in docs/drive-log-format.md).
Foxglove topics use the Foxglove well-known schema names and shapes so a log opens in Foxglove.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from importlib import resources

from toolchain.jsonschema_lite import Validator

FORMAT_VERSION = "1"
FRAME_PERIOD_NS = 100_000_000  # 10 Hz
STYLES = ("aggressive", "normal", "conservative")  # index = style label everywhere
OBJECT_CLASSES = ("vehicle", "pedestrian", "cyclist", "static_obstacle")
LIGHT_STATES = ("red", "yellow", "green", "unknown")
MAX_OBJECTS = 100  # the paper's N <= 100 (Table: encoder symbols); the schema enforces it

# The metadata record every log carries (MCAP Metadata, string values).
LOG_METADATA = "sddt.log"
LOG_METADATA_KEYS = ("format_version", "ego_length", "ego_width", "ego_wheelbase")


@dataclass(frozen=True)
class Topic:
    name: str
    schema: str
    required: bool  # a log without it is refused
    rate: str       # "10Hz", "latched" (once at the start) or "on change"


TOPICS: tuple[Topic, ...] = (
    Topic("/ego/state", "sddt.EgoState", True, "10Hz"),
    Topic("/perception/objects", "sddt.TrackedObjects", True, "10Hz"),
    Topic("/traffic_lights", "sddt.TrafficLights", True, "10Hz"),
    Topic("/map", "sddt.Map", True, "latched"),
    Topic("/route", "sddt.Route", True, "on change"),
    Topic("/driver/style", "sddt.DriverStyle", True, "on change"),
    # Visualisation in Foxglove's well-known schemas; derived from the topics above.
    Topic("/tf", "foxglove.FrameTransform", False, "10Hz"),
    Topic("/ego/pose", "foxglove.PoseInFrame", False, "10Hz"),
    Topic("/viz/scene", "foxglove.SceneUpdate", False, "10Hz"),
    Topic("/viz/map", "foxglove.SceneUpdate", False, "latched"),
)
TOPIC_BY_NAME = {t.name: t for t in TOPICS}

# Plan files written by `sddt plan` (a separate MCAP beside the drive log; open both in Foxglove).
PLAN_TOPICS: tuple[Topic, ...] = (
    Topic("/plan/selected", "sddt.Plan", True, "per planning call"),
    Topic("/plan/candidates", "sddt.PlanCandidates", True, "per planning call"),
    Topic("/plan/guidance", "sddt.GuidanceTrace", True, "per planning call"),
    Topic("/viz/plan", "foxglove.SceneUpdate", False, "per planning call"),
    # the scene each plan was made in, so a plan file opens in Foxglove on its own
    Topic("/viz/scene", "foxglove.SceneUpdate", False, "per planning call"),
    Topic("/viz/map", "foxglove.SceneUpdate", False, "latched"),
    Topic("/tf", "foxglove.FrameTransform", False, "per planning call"),
)
PLAN_METADATA = "sddt.plan"

# Closed-loop recordings written by `sddt evaluate --record` (one MCAP per planner and scenario;
# the map is in the source log the metadata names: open both in Foxglove).
ROLLOUT_TOPICS: tuple[Topic, ...] = (
    Topic("/ego/state", "sddt.EgoState", True, "10Hz"),
    Topic("/perception/objects", "sddt.TrackedObjects", True, "10Hz"),
    Topic("/sim/plan", "sddt.SimPlan", True, "per planning call"),
    Topic("/tf", "foxglove.FrameTransform", False, "10Hz"),
    Topic("/viz/scene", "foxglove.SceneUpdate", False, "10Hz"),
    Topic("/viz/plan", "foxglove.SceneUpdate", False, "per planning call"),
)
ROLLOUT_METADATA = "sddt.rollout"
REQUIRED_TOPICS = tuple(t.name for t in TOPICS if t.required)


@functools.lru_cache(maxsize=None)
def schema_text(name: str) -> bytes:
    """The schema file's bytes, as written into the MCAP schema record."""
    return resources.files("toolchain.logformat").joinpath(f"schemas/{name}.json").read_bytes()


@functools.lru_cache(maxsize=None)
def schema(name: str) -> dict:
    return json.loads(schema_text(name))


@functools.lru_cache(maxsize=None)
def validator(name: str) -> Validator:
    return Validator(schema(name))


def schema_names() -> list[str]:
    return sorted({t.schema for t in TOPICS + PLAN_TOPICS + ROLLOUT_TOPICS})
