"""The drive-log format: every file reads back with the stock mcap reader (CRCs on), every
channel carries its shipped jsonschema schema, and messages validate against it."""

import json
from importlib import resources

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from toolchain.jsonschema_lite import SchemaError, Validator
from toolchain.logformat.reader import read_log, summarize
from toolchain.logformat.topics import REQUIRED_TOPICS, TOPICS, schema, schema_names, schema_text


def test_shipped_schemas_are_valid_and_named():
    files = {p.name for p in resources.files("toolchain.logformat").joinpath("schemas").iterdir()}
    for name in schema_names():
        assert f"{name}.json" in files
        s = schema(name)
        assert s["title"] == name
        jsonschema.Draft202012Validator.check_schema(s)
        Validator(s)  # our validator compiles it


def test_stock_reader_crc_round_trip(one_log):
    seen = {}
    with open(one_log, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        validators = {}
        for sch, ch, msg in reader.iter_messages():
            assert ch.message_encoding == "json"
            assert sch.encoding == "jsonschema"
            assert sch.data == schema_text(sch.name)  # the shipped schema is what the file carries
            validators.setdefault(sch.name, jsonschema.Draft202012Validator(json.loads(sch.data)))
            validators[sch.name].validate(json.loads(msg.data))  # the reference validator agrees
            seen[ch.topic] = sch.name
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert {t.name: t.schema for t in TOPICS} == seen
    assert "sddt.log" in meta and float(meta["sddt.log"]["ego_length"]) > 0


def test_reader_arrays_match_messages(one_log):
    log = read_log(one_log)
    with open(one_log, "rb") as f:
        ego = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages(topics=["/ego/state"])]
    assert log.num_frames == len(ego)
    np.testing.assert_allclose(log.ego[:, 0], [m["pose"]["x"] for m in ego])
    np.testing.assert_allclose(log.ego[:, 3], [m["velocity"]["longitudinal"] for m in ego])
    assert np.all(np.diff(log.t_ns) == 100_000_000)
    assert log.objects_present.all() and log.lights_present.all()
    assert set(REQUIRED_TOPICS) <= set(t.name for t in TOPICS)
    s = summarize(log)
    assert s["frames"] == log.num_frames and abs(sum(s["style_mix"].values()) - 1) < 1e-6


def test_validator_agrees_with_reference_on_mutations(one_log):
    with open(one_log, "rb") as f:
        msgs = {}
        for sch, ch, m in make_reader(f).iter_messages():
            obj = json.loads(m.data)
            if sch.name == "sddt.TrackedObjects" and not obj["objects"]:
                continue  # mutate a frame that has objects
            msgs.setdefault(sch.name, obj)
    muts = [
        lambda m: m.pop(next(iter(m))),                       # drop a (required) key
        lambda m: m.__setitem__("timestamp_ns", "soon"),       # wrong type
        lambda m: m.__setitem__("unexpected", 1),              # extra property
        lambda m: m.__setitem__("timestamp_ns", -5),           # below minimum
    ]
    for name, msg in msgs.items():
        s = schema(name)
        ours, ref = Validator(s), jsonschema.Draft202012Validator(s)
        assert ours.errors(msg) == [] and ref.is_valid(msg), name
        for mut in muts:
            m2 = json.loads(json.dumps(msg))
            mut(m2)
            assert (not ours.errors(m2)) == ref.is_valid(m2), (name, m2 if len(str(m2)) < 300 else "")
    objs = msgs["sddt.TrackedObjects"]
    for field, value in (("confidence", 1.5), ("class", "tree"), ("track_id", 1.5)):
        m2 = json.loads(json.dumps(objs))
        m2["objects"][0][field] = value
        assert Validator(schema("sddt.TrackedObjects")).errors(m2)
        assert not jsonschema.Draft202012Validator(schema("sddt.TrackedObjects")).is_valid(m2)


def test_validator_refuses_unknown_keywords():
    with pytest.raises(SchemaError):
        Validator({"type": "string", "pattern": "^a"})
    assert Validator({"type": "number"}).errors(float("inf"))


def test_format_doc_lists_every_topic_and_schema():
    from pathlib import Path

    doc = (Path(__file__).parent.parent / "docs" / "drive-log-format.md").read_text()
    for t in TOPICS:
        assert f"`{t.name}`" in doc and f"`{t.schema}`" in doc
