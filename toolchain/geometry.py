"""Planar geometry, one copy of each fact: angle wrapping, oriented boxes (corners, separating-axis
overlap), point in polygon, polylines (arclength, projection). NumPy for the simulator, the
dataset and the metrics; the torch twins (`*_t`) for the planner's batched tensors, side by side so
the two cannot drift (tests/test_geometry.py checks each pair against the other)."""

from __future__ import annotations

import numpy as np
import torch


def wrap_angle(a):
    """Angles (rad, scalar or array) -> the same angles in [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def wrap_angle_t(a: torch.Tensor) -> torch.Tensor:
    """wrap_angle for tensors (any dtype and device)."""
    return torch.remainder(a + torch.pi, 2 * torch.pi) - torch.pi


def box_corners(x, y, h, length, width) -> np.ndarray:
    """(...,) arrays -> (..., 4, 2) corners (front-left, front-right, rear-right, rear-left)."""
    x, y, h, length, width = (np.asarray(a, dtype=np.float64) for a in (x, y, h, length, width))
    c, s = np.cos(h), np.sin(h)
    dx = np.stack([length, length, -length, -length], -1) / 2
    dy = np.stack([width, -width, -width, width], -1) / 2
    return np.stack([x[..., None] + c[..., None] * dx - s[..., None] * dy,
                     y[..., None] + s[..., None] * dx + c[..., None] * dy], -1)


def box_corners_t(pose: torch.Tensor, length: float, width: float) -> torch.Tensor:
    """box_corners for tensors: (..., 3) poses x, y, heading -> (..., 4, 2) corners, same order."""
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    out = []
    for fl, fw in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        dx, dy = fl * length / 2, fw * width / 2
        out.append(torch.stack([pose[..., 0] + c * dx - s * dy, pose[..., 1] + s * dx + c * dy], -1))
    return torch.stack(out, -2)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test. a (..., 4, 2), b (..., 4, 2) broadcastable -> (...) bool."""
    a, b = np.broadcast_arrays(a, b)
    overlap = np.ones(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        for k in range(2):
            edge = poly[..., k + 1, :] - poly[..., k, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], -1)
            axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
            pa = np.einsum("...kd,...d->...k", a, axis)
            pb = np.einsum("...kd,...d->...k", b, axis)
            overlap &= ~((pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1)))
    return overlap


def points_in_polygons(points: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """(M, 2) points -> (M,) bool: inside at least one polygon (even-odd ray casting)."""
    inside = np.zeros(len(points), dtype=bool)
    if not len(points):
        return inside
    lo, hi = points.min(0) - 1.0, points.max(0) + 1.0
    px, py = points[:, 0][:, None], points[:, 1][:, None]
    for poly in polygons:
        if poly.shape[0] < 3 or (poly.max(0) < lo).any() or (poly.min(0) > hi).any():
            continue
        x1, y1 = poly[:, 0], poly[:, 1]
        x2, y2 = np.roll(x1, -1), np.roll(y1, -1)
        cond = (y1 > py) != (y2 > py)
        xin = x1 + (py - y1) * (x2 - x1) / np.where(y2 == y1, 1e-12, y2 - y1)
        crossings = np.sum(cond & (px < xin), axis=1)
        inside |= (crossings % 2) == 1
    return inside


def polyline_arclength(poly: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])


def project_to_polyline(points: np.ndarray, poly: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) points -> (arc length of the nearest point on poly, signed lateral offset)."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    L = np.maximum((ab * ab).sum(-1), 1e-12)
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / L[None], 0, 1)          # (M, S)
    proj = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(points[:, None] - proj, axis=-1)
    k = d.argmin(1)
    cum = polyline_arclength(poly)
    s = cum[k] + t[np.arange(len(points)), k] * np.sqrt(L[k])
    cross = ab[k, 0] * (points[:, 1] - a[k, 1]) - ab[k, 1] * (points[:, 0] - a[k, 0])
    return s, np.sign(cross) * d[np.arange(len(points)), k]
