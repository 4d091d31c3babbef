"""Bird's-eye-view renders with OpenCV: a scene in the ego frame (x forward is up in the image,
y left is left), plans and candidates as coloured polylines, a legend and a scale bar. Lines are
drawn without anti-aliasing so every plan pixel has exactly its layer's colour (the tests look
for it); the image is BGR uint8, written as PNG atomically.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from toolchain.atomic import atomic_file
from toolchain.geometry import box_corners
from toolchain.viz.scene import BevScene

# BGR
BACKGROUND = (28, 28, 28)
DRIVABLE = (62, 62, 62)
ROAD = (70, 70, 70)
BOUNDARY = (190, 190, 190)
CENTERLINE = (95, 110, 110)
CROSSWALK = (150, 150, 150)
ROUTE = (80, 120, 80)
EXPERT = (170, 170, 170)
EGO = (70, 190, 40)
AGENT_COLORS = {0: (200, 110, 40), 1: (40, 110, 210), 2: (170, 70, 150), 3: (125, 125, 125)}   # OBJECT_CLASSES order
STYLE_COLORS = {"aggressive": (50, 50, 240), "normal": (40, 210, 250), "conservative": (230, 220, 40)}
MODEL_COLORS = {"teacher": (230, 60, 230), "student": (0, 150, 255), "deployable": (230, 220, 40)}
TEXT = (235, 235, 235)


def rgb(bgr) -> tuple[int, int, int]:
    """The same colour for rerun, which takes RGB."""
    return tuple(bgr[::-1])


@dataclass
class Layer:
    label: str
    color: tuple[int, int, int]
    plan: np.ndarray | None = None           # (F, >=2) ego frame, metres
    candidates: np.ndarray | None = None     # (K, F, >=2)
    valid: np.ndarray | None = None          # (K,) bool
    thickness: int = 3
    boxes: list = field(default_factory=list)   # (x, y, heading) ego-sized outlines along the path (rollouts)


@dataclass(frozen=True)
class Canvas:
    """Ego frame -> pixels: rows grow backwards (x), columns grow to the right (-y)."""
    x_top: float
    y_left: float
    px_per_m: float
    width: int
    height: int

    def px(self, pts: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts, np.float64)
        col = (self.y_left - pts[..., 1]) * self.px_per_m
        row = (self.x_top - pts[..., 0]) * self.px_per_m
        return np.rint(np.stack([col, row], -1)).astype(np.int32)


def fit_canvas(scene: BevScene, layers: list[Layer], size: tuple[int, int] = (800, 800), min_extent: float = 60.0,
               margin: float = 8.0) -> Canvas:
    """The smallest view (at least `min_extent` metres) holding the ego, its history and every
    plan (candidates included) with a margin; the aspect of `size` (width, height) is kept."""
    pts = [np.zeros((1, 2)), scene.ego_hist[:, :2] if len(scene.ego_hist) else np.zeros((0, 2))]
    for ly in layers:
        if ly.plan is not None:
            pts.append(np.asarray(ly.plan)[:, :2])
        if ly.candidates is not None:   # feasible ones: an infeasible candidate may leave the view
            c = np.asarray(ly.candidates)[..., :2]
            ok = np.ones(len(c), bool) if ly.valid is None else np.asarray(ly.valid, bool)
            pts.append(c[ok].reshape(-1, 2))
    p = np.vstack(pts)
    p = p[np.isfinite(p).all(1)]
    lo, hi = p.min(0) - margin, p.max(0) + margin
    w, h = size
    ext_x = max(hi[0] - lo[0], min_extent)         # forward extent -> image height
    ext_y = max(hi[1] - lo[1], min_extent * w / h)
    ppm = min(h / ext_x, w / ext_y)
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    return Canvas(x_top=cx + h / ppm / 2, y_left=cy + w / ppm / 2, px_per_m=ppm, width=w, height=h)


def _poly(img, cv, pts, color, thickness=1, closed=False):
    pts = np.asarray(pts)
    if len(pts) < 2 or not np.isfinite(pts).all():
        return
    cv2.polylines(img, [cv.px(pts[:, :2])], closed, color, thickness, lineType=cv2.LINE_8)


def _box(img, cv, x, y, h, length, width, color, fill=True):
    c = cv.px(box_corners(x, y, h, length, width))
    if fill:
        cv2.fillConvexPoly(img, c, color, lineType=cv2.LINE_8)
    cv2.polylines(img, [c], True, tuple(min(255, int(v * 1.25) + 20) for v in color), 1, lineType=cv2.LINE_8)
    nose = cv.px(np.array([x + np.cos(h) * length / 2, y + np.sin(h) * length / 2]))
    mid = cv.px(np.array([x, y]))
    cv2.line(img, tuple(int(v) for v in mid), tuple(int(v) for v in nose), (20, 20, 20), 1, lineType=cv2.LINE_8)


def _dim(color, f=0.55):
    return tuple(int(round(BACKGROUND[i] + (c - BACKGROUND[i]) * f)) for i, c in enumerate(color))


def draw_scene(img: np.ndarray, cv: Canvas, scene: BevScene) -> None:
    for poly in scene.drivable:
        if len(poly) >= 3:
            cv2.fillPoly(img, [cv.px(poly)], DRIVABLE, lineType=cv2.LINE_8)
    if not scene.drivable:   # lanes only (dataset samples): the road between each lane's boundaries
        for i in range(0, len(scene.boundaries) - 1, 2):
            left, right = scene.boundaries[i], scene.boundaries[i + 1]
            cv2.fillPoly(img, [cv.px(np.vstack([left, right[::-1]]))], ROAD, lineType=cv2.LINE_8)
    for cw in scene.crosswalks:
        _poly(img, cv, cw, CROSSWALK, 1, closed=True)
    for c in scene.centerlines:
        _poly(img, cv, c, CENTERLINE, 1)
    for b in scene.boundaries:
        _poly(img, cv, b, BOUNDARY, 1)
    if len(scene.route) >= 2:
        _poly(img, cv, scene.route, ROUTE, 2)
    for t in scene.trails:
        _poly(img, cv, t, _dim(AGENT_COLORS[0], 0.45), 1)
    for a, k in zip(scene.agents, scene.agents_cls):
        _box(img, cv, *a, AGENT_COLORS.get(int(k), AGENT_COLORS[3]))
    if len(scene.expert) >= 2:
        for p in cv.px(scene.expert[::3]):
            cv2.circle(img, (int(p[0]), int(p[1])), 1, EXPERT, -1, lineType=cv2.LINE_8)
    if len(scene.ego_hist) >= 2:
        _poly(img, cv, scene.ego_hist, _dim(EGO, 0.7), 2)
    _box(img, cv, 0.0, 0.0, 0.0, scene.ego_size[0], scene.ego_size[1], EGO)


def draw_layers(img: np.ndarray, cv: Canvas, scene: BevScene, layers: list[Layer]) -> None:
    for ly in layers:                      # candidates under every plan
        if ly.candidates is not None:
            valid = np.ones(len(ly.candidates), bool) if ly.valid is None else np.asarray(ly.valid, bool)
            for c, ok in zip(ly.candidates, valid):
                _poly(img, cv, c, _dim(ly.color, 0.5 if ok else 0.25), 1)
    for ly in layers:
        for (x, y, h) in ly.boxes:
            c = cv.px(box_corners(x, y, h, scene.ego_size[0], scene.ego_size[1]))
            cv2.polylines(img, [c], True, _dim(ly.color, 0.8), 1, lineType=cv2.LINE_8)
    for ly in layers:
        if ly.plan is not None:
            plan = np.asarray(ly.plan)
            _poly(img, cv, np.vstack([[0.0, 0.0], plan[:, :2]]), ly.color, ly.thickness)   # from the ego at t0
            end = cv.px(plan[-1, :2])
            cv2.circle(img, (int(end[0]), int(end[1])), ly.thickness + 2, ly.color, -1, lineType=cv2.LINE_8)


def _legend(img, layers, title, footer, cv: Canvas):
    font = cv2.FONT_HERSHEY_SIMPLEX
    if title:
        cv2.putText(img, title, (12, 24), font, 0.55, TEXT, 1, cv2.LINE_AA)
    y = 48
    for ly in layers:
        cv2.rectangle(img, (12, y - 10), (32, y - 4), ly.color, -1)
        cv2.putText(img, ly.label, (40, y), font, 0.45, TEXT, 1, cv2.LINE_AA)
        y += 20
    # 10 m scale bar, bottom left
    n = int(round(10 * cv.px_per_m))
    y0 = cv.height - 16
    cv2.line(img, (12, y0), (12 + n, y0), TEXT, 2)
    cv2.putText(img, "10 m", (16 + n, y0 + 4), font, 0.4, TEXT, 1, cv2.LINE_AA)
    if footer:
        cv2.putText(img, footer, (12, cv.height - 32), font, 0.4, TEXT, 1, cv2.LINE_AA)


@dataclass
class Render:
    image: np.ndarray        # (H, W, 3) uint8 BGR
    canvas: Canvas


def render_bev(scene: BevScene, layers: list[Layer], title: str = "", footer: str = "",
               size: tuple[int, int] = (800, 800), canvas: Canvas | None = None) -> Render:
    cv = canvas or fit_canvas(scene, layers, size)
    img = np.empty((cv.height, cv.width, 3), np.uint8)
    img[:] = BACKGROUND
    draw_scene(img, cv, scene)
    draw_layers(img, cv, scene, layers)
    _legend(img, layers, title, footer, cv)
    return Render(img, cv)


def side_by_side(renders: list[Render], gap: int = 6) -> np.ndarray:
    h = max(r.image.shape[0] for r in renders)
    parts = []
    for i, r in enumerate(renders):
        im = r.image
        if im.shape[0] < h:
            im = np.vstack([im, np.full((h - im.shape[0], im.shape[1], 3), BACKGROUND, np.uint8)])
        parts.append(im)
        if i < len(renders) - 1:
            parts.append(np.full((h, gap, 3), 90, np.uint8))
    return np.hstack(parts)


def write_png(path: str | Path, image: np.ndarray) -> Path:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode {path}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path, "wb") as f:
        f.write(buf.tobytes())
    return path
