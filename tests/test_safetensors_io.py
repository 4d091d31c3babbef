import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from toolchain import safetensors_io
from toolchain.errors import InputError

safetensors_numpy = pytest.importorskip("safetensors.numpy")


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


@settings(max_examples=40, deadline=None)
@given(hnp.arrays(dtype=st.sampled_from([np.float32, np.float64, np.int64, np.int8, np.uint8, np.bool_]),
                  shape=hnp.array_shapes(min_dims=0, max_dims=3, max_side=5)))
def test_property_round_trip(tmp_path_factory, arr):
    path = tmp_path_factory.mktemp("p") / "a.safetensors"
    safetensors_io.save(path, {"x": arr})
    got, _ = safetensors_io.load(path, mmap=False)
    np.testing.assert_array_equal(got["x"], arr)
    assert got["x"].shape == arr.shape
