"""toolchain.safetensors_io wraps the reference `safetensors` package: the files it writes are
checked against the reference reader and writer here, damaged files become InputError naming the file."""

import json
import struct
from pathlib import Path

import numpy as np
import pytest
import safetensors.numpy as safetensors_numpy
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from toolchain import safetensors_io
from toolchain.errors import InputError



def test_round_trip_and_reference_reader(tmp_path):
    tensors = {"a": np.arange(12, dtype=np.float32).reshape(3, 4), "b": np.array([True, False]), "c": np.int8([-1, 2, 3]),
               "d": np.zeros((0, 5), np.float64), "e": np.arange(7, dtype=np.int64)}
    path = tmp_path / "x.safetensors"
    safetensors_io.save(path, tensors, {"k": "v"})
    got, meta = safetensors_io.load(path)
    assert meta == {"k": "v"}
    ref = safetensors_numpy.load_file(str(path))  # the reference implementation reads our file
    for k, v in tensors.items():
        np.testing.assert_array_equal(got[k], v)
        np.testing.assert_array_equal(ref[k], v)
        assert got[k].dtype == v.dtype


def test_reads_reference_writer(tmp_path):
    path = tmp_path / "ref.safetensors"
    x = {"w": np.random.default_rng(0).normal(size=(5, 3)).astype(np.float16), "i": np.arange(4, dtype=np.int32)}
    safetensors_numpy.save_file(x, str(path), metadata={"m": "1"})
    got, meta = safetensors_io.load(path)
    assert meta == {"m": "1"}
    for k in x:
        np.testing.assert_array_equal(got[k], x[k])


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "json-garbage"])
def test_damaged_files_are_refused(tmp_path, damage):
    path = tmp_path / "x.safetensors"
    safetensors_io.save(path, {"a": np.arange(100, dtype=np.float32)})
    raw = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(raw[:-7])
    elif damage == "garbage":
        path.write_bytes(b"\x00" * 3 + raw[3:])
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        path.write_bytes(raw[:8] + b"{" * (len(raw) - 8))
    with pytest.raises(InputError) as e:
        safetensors_io.load(path)
    assert str(path) in str(e.value)


def test_bool_int8_f16_0d_and_strided_tensors_round_trip(tmp_path):
    base = np.arange(24, dtype=np.float32).reshape(4, 6)
    tensors = {"mask": np.array([[True, False], [False, True]]), "q": np.int8([-128, -1, 0, 127]),
               "h": np.float16([0.5, -2.0, 65504.0]), "s": np.float32(3.5), "strided": base[:, ::2], "t": base.T,
               "be": np.arange(3, dtype=">i4")}
    path = tmp_path / "x.safetensors"
    safetensors_io.save(path, tensors)
    for mmap in (True, False):
        got, meta = safetensors_io.load(path, mmap=mmap)
        assert meta == {} and set(got) == set(tensors)
        for k, v in tensors.items():
            np.testing.assert_array_equal(got[k], v)
            assert got[k].shape == v.shape and got[k].dtype == v.dtype.newbyteorder("=")
    ref = safetensors_numpy.load_file(str(path))
    np.testing.assert_array_equal(ref["strided"], base[:, ::2])


def test_metadata_must_be_strings(tmp_path):
    with pytest.raises(TypeError):
        safetensors_io.save(tmp_path / "x.safetensors", {"a": np.zeros(2)}, {"n": 1})
    assert not (tmp_path / "x.safetensors").exists()


def _rewrite_header(path, edit):
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    edit(header)
    blob = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(blob)) + blob + raw[8 + n:])


@pytest.mark.parametrize("edit", [
    lambda h: h["a"].update(dtype="Q99"),                       # unknown dtype
    lambda h: h["a"].update(shape=[1000]),                      # shape larger than its bytes
    lambda h: h["a"].update(data_offsets=[0, 8]),               # bytes left uncovered
    lambda h: h.update(__metadata__={"k": 1}),                  # metadata value not a string
    lambda h: h["a"].update(dtype="BF16", shape=[200]),         # valid format, no numpy dtype
])
def test_damaged_headers_are_refused(tmp_path, edit):
    path = tmp_path / "x.safetensors"
    safetensors_io.save(path, {"a": np.arange(100, dtype=np.float32)})
    _rewrite_header(path, edit)
    with pytest.raises(InputError) as e:
        safetensors_io.load(path)
    assert str(path) in str(e.value)


def test_missing_file_is_input_error(tmp_path):
    with pytest.raises(InputError) as e:
        safetensors_io.load(tmp_path / "nope.safetensors")
    assert "nope.safetensors" in str(e.value)


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(dtype=st.sampled_from([np.float32, np.float64, np.float16, np.int64, np.int32, np.int8, np.uint8, np.bool_]),
                  shape=hnp.array_shapes(min_dims=0, max_dims=3, max_side=5)))
def test_property_round_trip(tmp_path_factory, arr):
    path = tmp_path_factory.mktemp("p") / "a.safetensors"
    safetensors_io.save(path, {"x": arr})
    got, _ = safetensors_io.load(path, mmap=False)
    np.testing.assert_array_equal(got["x"], arr)
    assert got["x"].shape == arr.shape


def test_files_are_byte_identical_across_processes(tmp_path):
    """The reference writer keeps metadata in a hash map: with two or more keys its order, and so the
    file's hash, changed from process to process (a dataset shard's SHA-256 was not a function of
    its content). Our writer sorts it."""
    import hashlib
    import subprocess
    import sys

    code = ("import sys, numpy as np; from toolchain import safetensors_io; safetensors_io.save(sys.argv[1], "
            "{'b': np.arange(5), 'a': np.ones((2, 3), np.float32)}, {'split': 'val', 'dataset_version': '1', 'x': 'y'})")
    digests = set()
    for i in range(6):
        p = tmp_path / f"{i}.safetensors"
        subprocess.run([sys.executable, "-c", code, str(p)], check=True, cwd=Path(__file__).resolve().parents[1])
        digests.add(hashlib.sha256(p.read_bytes()).hexdigest())
    assert len(digests) == 1
    arrays, meta = safetensors_io.load(p)
    assert meta == {"split": "val", "dataset_version": "1", "x": "y"} and arrays["b"].tolist() == [0, 1, 2, 3, 4]
