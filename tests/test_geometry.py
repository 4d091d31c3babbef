"""toolchain/geometry.py: each NumPy function and its torch twin give the same numbers, and the
facts they encode hold (wrapped angles lie in [-pi, pi) and differ from the input by whole turns;
a box's corners are its centre +- the half extents along its own axes)."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from toolchain.geometry import box_corners, box_corners_t, boxes_overlap, wrap_angle, wrap_angle_t

angles = st.floats(min_value=-50.0, max_value=50.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(a=angles)
def test_wrap_angle_lies_in_one_turn_and_differs_by_whole_turns(a):
    w = float(wrap_angle(a))
    assert -np.pi <= w < np.pi
    turns = (a - w) / (2 * np.pi)
    assert abs(turns - round(turns)) < 1e-9
    assert abs(float(wrap_angle_t(torch.tensor(a, dtype=torch.float64))) - w) < 1e-12


def test_wrap_angle_keeps_the_dtype_it_is_given():
    assert wrap_angle(np.zeros(3, np.float32)).dtype == np.float32
    assert wrap_angle_t(torch.zeros(3)).dtype == torch.float32


@settings(max_examples=100, deadline=None)
@given(x=st.floats(-100, 100), y=st.floats(-100, 100), h=angles, length=st.floats(0.5, 20), width=st.floats(0.5, 5))
def test_box_corners_numpy_and_torch_agree_and_span_the_box(x, y, h, length, width):
    c = box_corners(x, y, h, length, width)
    t = box_corners_t(torch.tensor([x, y, h], dtype=torch.float64), length, width).numpy()
    assert np.allclose(c, t, atol=1e-9)
    assert np.allclose(c.mean(0), [x, y], atol=1e-9)
    assert np.isclose(np.linalg.norm(c[0] - c[3]), length) and np.isclose(np.linalg.norm(c[0] - c[1]), width)


def test_a_box_overlaps_itself_shifted_by_less_than_its_length_and_not_by_more():
    a = box_corners(0.0, 0.0, 0.3, 4.0, 2.0)
    near = box_corners(3.9 * np.cos(0.3), 3.9 * np.sin(0.3), 0.3, 4.0, 2.0)
    far = box_corners(4.1 * np.cos(0.3), 4.1 * np.sin(0.3), 0.3, 4.0, 2.0)
    assert bool(boxes_overlap(a, near)) and not bool(boxes_overlap(a, far))
