"""Every bad input gets one clear line naming the file and the problem, exit code 2, no
traceback; nothing already written is lost; `--recover` salvages damaged logs."""

import json
import shutil
import subprocess
import sys

import pytest

from logcraft import edit_json, replace_bytes, rewrite
from toolchain.cli import main


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _truncate(src, dst):
    raw = src.read_bytes()
    dst.write_bytes(raw[: int(len(raw) * 0.6)])


def _flip(src, dst):
    raw = bytearray(src.read_bytes())
    mid = len(raw) // 2
    for k in range(16):
        raw[mid + k] ^= 0xFF
    dst.write_bytes(bytes(raw))


def _text(src, dst):
    dst.write_text("x,y,heading\n1,2,3\n")


def _empty(src, dst):
    dst.write_bytes(b"")


def _more_agents(msg):
    base = msg["objects"][0] if msg["objects"] else {"track_id": 1, "class": "vehicle", "pose": {"x": 0, "y": 0, "heading": 0},
                                                     "velocity": {"x": 0, "y": 0}, "size": {"length": 4, "width": 2}, "confidence": 0.9}
    msg["objects"] = [dict(base, track_id=i) for i in range(101)]


CASES = {
    "truncated": (lambda s, d: _truncate(s, d), "truncated"),
    "corrupted": (lambda s, d: _flip(s, d), "MCAP"),
    "not-mcap": (lambda s, d: _text(s, d), "not an MCAP file"),
    "empty": (lambda s, d: _empty(s, d), "empty file"),
    "missing-topic": (lambda s, d: rewrite(s, d, lambda t, sc, b: None if t == "/map" else (t, sc, b)), "missing required topics"),
    "foreign-topics": (lambda s, d: rewrite(s, d, lambda t, sc, b: ("/camera" + t, "other.Thing", b)), "not an sddt drive log"),
    "foreign-schema": (lambda s, d: rewrite(s, d, lambda t, sc, b: (t, "nav_msgs/Odometry" if t == "/ego/state" else sc, b)), "foreign schema"),
    "schema-violation": (lambda s, d: rewrite(s, d, edit_json("/ego/state", lambda m: m["pose"].pop("heading"), every=7)), "breaks schema"),
    "nan": (lambda s, d: rewrite(s, d, replace_bytes("/ego/state", b'"yaw_rate":', b'"yaw_rate":NaN,"x":')), "not valid JSON"),
    "inf": (lambda s, d: rewrite(s, d, _inf), "not a finite number"),
    "infinity-token": (lambda s, d: rewrite(s, d, replace_bytes("/ego/state", b'"yaw_rate":', b'"yaw_rate":-Infinity,"x":')), "not valid JSON"),
    "too-many-agents": (lambda s, d: rewrite(s, d, edit_json("/perception/objects", _more_agents, every=40)), "more than the maximum 100"),
    "unknown-style": (lambda s, d: rewrite(s, d, edit_json("/driver/style", lambda m: m.__setitem__("style", "sporty"))), "sporty"),
    "not-10hz": (lambda s, d: _every_other(s, d), "not 10 Hz"),
    "duplicate-track": (lambda s, d: rewrite(s, d, edit_json("/perception/objects", _dup_track, every=30)), "appears twice"),
    "route-unknown-lane": (lambda s, d: rewrite(s, d, edit_json("/route", lambda m: m["lane_ids"].append(987654))), "not in the map"),
    "no-metadata": (lambda s, d: rewrite(s, d, lambda t, sc, b: (t, sc, b), metadata=False), "metadata"),
}


def _every_other(src, dst):
    count = {"n": 0}

    def tr(t, sc, b):
        if t in ("/ego/state", "/perception/objects", "/traffic_lights", "/tf", "/ego/pose", "/viz/scene"):
            count[t] = count.get(t, 0) + 1
            if count[t] % 2 == 0:
                return None
        return t, sc, b
    rewrite(src, dst, tr)


def _inf(topic, schema, data):
    """A number that parses to infinity (1e999) in one ego state."""
    if topic == "/ego/state" and b'"yaw_rate":' in data and not _inf.done:
        _inf.done = True
        msg = json.loads(data)
        msg["pose"]["x"] = 123456.789
        data = json.dumps(msg).encode().replace(b"123456.789", b"1e999")
    return topic, schema, data


def _dup_track(msg):
    if msg["objects"]:
        msg["objects"].append(dict(msg["objects"][0]))


@pytest.fixture(scope="module")
def bad_logs(one_log, tmp_path_factory):
    _inf.done = False
    d = tmp_path_factory.mktemp("bad")
    out = {}
    for name, (make, expect) in CASES.items():
        p = d / f"{name}.mcap"
        make(one_log, p)
        out[name] = (p, expect)
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_validate_names_file_and_problem(capsys, bad_logs, case):
    path, expect = bad_logs[case]
    code, out, err = run(capsys, "data", "validate", path)
    assert code == 2
    assert str(path) in out and expect in out, out
    assert "Traceback" not in out + err


@pytest.mark.parametrize("case", list(CASES))
def test_build_refuses_with_one_line(capsys, bad_logs, one_log, tmp_path, case):
    path, expect = bad_logs[case]
    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(one_log, logs / "good.mcap")
    shutil.copy(path, logs / path.name)
    code, out, err = run(capsys, "data", "build", logs, "--out", tmp_path / "ds", "--quiet", "--workers", "1")
    assert code == 2
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and lines[0].startswith("sddt: error: ") and path.name in lines[0] and expect in lines[0], err
    assert not (tmp_path / "ds").exists()                        # nothing half-written
    assert sorted(p.name for p in logs.iterdir()) == sorted(["good.mcap", path.name])  # inputs untouched


def test_inspect_bad_input_exits_2(capsys, bad_logs):
    code, out, err = run(capsys, "data", "inspect", bad_logs["truncated"][0])
    assert code == 2 and "truncated" in err and "Traceback" not in err


def test_no_traceback_through_the_real_cli(bad_logs):
    path, _ = bad_logs["corrupted"]
    r = subprocess.run([sys.executable, "-m", "toolchain.cli", "data", "validate", str(path)], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stdout + r.stderr


@pytest.mark.parametrize("case", ["truncated", "corrupted"])
def test_recover_salvages_and_reports(capsys, bad_logs, one_log, tmp_path, case):
    path, _ = bad_logs[case]
    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(path, logs / path.name)
    shutil.copy(one_log, logs / "good.mcap")
    code, out, err = run(capsys, "data", "build", logs, "--out", tmp_path / "ds", "--recover", "--json", "--quiet", "--workers", "1")
    assert code == 0, err
    m = json.loads(out)
    src = {s["file"]: s for s in m["sources"]}
    rec = src[path.name]["recovery"]
    assert rec["frames_recovered"] > 0
    assert rec["truncated"] if case == "truncated" else rec["chunks_lost"] >= 1
    assert any(r["file"] == path.name for r in m["recovered"])
    full = src["good.mcap"]
    assert "recovery" not in full or full["recovery"]["chunks_lost"] == 0


def test_failed_build_keeps_previous_output(capsys, one_log, bad_logs, tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(one_log, logs / "a.mcap")
    ds = tmp_path / "ds"
    assert run(capsys, "data", "build", logs, "--out", ds, "--quiet", "--workers", "1", "--val-fraction", "0", "--test-fraction", "0")[0] == 0
    before = (ds / "manifest.json").read_bytes()
    shutil.copy(bad_logs["truncated"][0], logs / "b.mcap")
    assert run(capsys, "data", "build", logs, "--out", ds, "--quiet", "--workers", "1")[0] == 2
    assert (ds / "manifest.json").read_bytes() == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ds.")]   # no temporary left behind


def test_output_inside_input_is_refused(capsys, one_log, tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(one_log, logs / "a.mcap")
    code, _, err = run(capsys, "data", "build", logs, "--out", logs / "ds", "--quiet")
    assert code == 2 and "inputs are never overwritten" in err


def test_usage_errors_exit_2(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["data", "synth", "--out", str(tmp_path / "x"), "--minutes", "-1"])
    assert e.value.code == 2
    code, _, err = run(capsys, "data", "build", tmp_path / "missing", "--out", tmp_path / "o")
    assert code == 2 and "not a directory" in err
    code, _, err = run(capsys, "data", "synth", "--out", tmp_path / "s", "--log-seconds", "5")
    assert code == 2 and "log_seconds" in err and not (tmp_path / "s").exists()
    code, _, err = run(capsys, "data", "build", tmp_path, "--out", tmp_path.parent / "o2", "--max-agents", "101")
    assert code == 2 and "max_agents" in err
