"""Messages in Foxglove's well-known schemas, derived from the domain messages of a frame.

They make a drive log (and, later, a plan file) open meaningfully in Foxglove: the map as lines,
the ego and the tracked objects as boxes, the ego frame on /tf.
"""

from __future__ import annotations

import math

# RGBA per object class, and for the ego.
CLASS_COLORS = {
    "vehicle": (0.20, 0.55, 0.95, 0.85),
    "pedestrian": (0.95, 0.60, 0.10, 0.90),
    "cyclist": (0.60, 0.30, 0.90, 0.90),
    "static_obstacle": (0.55, 0.55, 0.55, 0.90),
}
EGO_COLOR = (0.10, 0.80, 0.30, 0.95)
HEIGHTS = {"vehicle": 1.6, "pedestrian": 1.8, "cyclist": 1.7, "static_obstacle": 1.0}


def stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def color(rgba) -> dict:
    r, g, b, a = rgba
    return {"r": r, "g": g, "b": b, "a": a}


def yaw_quat(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}


def pose(x: float, y: float, yaw: float, z: float = 0.0) -> dict:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": yaw_quat(yaw)}


def frame_transform(t_ns: int, x: float, y: float, yaw: float) -> dict:
    return {
        "timestamp": stamp(t_ns),
        "parent_frame_id": "map",
        "child_frame_id": "base_link",
        "translation": {"x": x, "y": y, "z": 0.0},
        "rotation": yaw_quat(yaw),
    }


def pose_in_frame(t_ns: int, x: float, y: float, yaw: float) -> dict:
    return {"timestamp": stamp(t_ns), "frame_id": "map", "pose": pose(x, y, yaw)}


def _cube(x, y, yaw, length, width, height, rgba) -> dict:
    return {"pose": pose(x, y, yaw, height / 2.0), "size": {"x": length, "y": width, "z": height}, "color": color(rgba)}


def _entity(t_ns: int, eid: str, *, cubes=(), lines=(), texts=(), metadata=None, lifetime_ns: int = 0) -> dict:
    return {
        "timestamp": stamp(t_ns),
        "frame_id": "map",
        "id": eid,
        "lifetime": {"sec": lifetime_ns // 1_000_000_000, "nsec": lifetime_ns % 1_000_000_000},
        "frame_locked": False,
        "metadata": [{"key": k, "value": str(v)} for k, v in (metadata or {}).items()],
        "arrows": [], "cubes": list(cubes), "spheres": [], "cylinders": [],
        "lines": list(lines), "triangles": [], "texts": list(texts), "models": [],
    }


def line_strip(points, rgba, thickness: float = 0.15, loop: bool = False) -> dict:
    return {
        "type": 1 if loop else 0,
        "pose": pose(0.0, 0.0, 0.0),
        "thickness": thickness,
        "scale_invariant": False,
        "points": [{"x": float(p[0]), "y": float(p[1]), "z": 0.0} for p in points],
        "color": color(rgba),
        "colors": [],
        "indices": [],
    }


def scene_update(t_ns: int, ego: dict, ego_size: tuple[float, float], objects: list[dict]) -> dict:
    """Ego and tracked objects as boxes; each entity lives 0.2 s so stale boxes vanish."""
    p = ego["pose"]
    ents = [_entity(t_ns, "ego", cubes=[_cube(p["x"], p["y"], p["heading"], ego_size[0], ego_size[1], 1.6, EGO_COLOR)],
                    metadata={"speed": round(ego["velocity"]["longitudinal"], 2)}, lifetime_ns=200_000_000)]
    for o in objects:
        op, s, cls = o["pose"], o["size"], o["class"]
        ents.append(_entity(
            t_ns, f"track/{o['track_id']}",
            cubes=[_cube(op["x"], op["y"], op["heading"], s["length"], s["width"], HEIGHTS[cls], CLASS_COLORS[cls])],
            metadata={"class": cls, "confidence": o["confidence"], "track_id": o["track_id"]},
            lifetime_ns=200_000_000,
        ))
    return {"deletions": [], "entities": ents}


def map_scene(t_ns: int, map_msg: dict) -> dict:
    """Lane boundaries (white), centerlines (faint), drivable area outlines, crosswalks."""
    ents = []
    for lane in map_msg["lanes"]:
        lines = [
            line_strip(lane["left_boundary"], (0.9, 0.9, 0.9, 0.9), 0.12),
            line_strip(lane["right_boundary"], (0.9, 0.9, 0.9, 0.9), 0.12),
            line_strip(lane["centerline"], (0.9, 0.8, 0.2, 0.35), 0.06),
        ]
        ents.append(_entity(t_ns, f"lane/{lane['id']}", lines=lines,
                            metadata={"speed_limit": lane["speed_limit"], "traffic_light_controlled": lane["traffic_light_controlled"]}))
    for cw in map_msg.get("crosswalks", []):
        ents.append(_entity(t_ns, f"crosswalk/{cw['id']}", lines=[line_strip(cw["polygon"], (1.0, 1.0, 1.0, 0.6), 0.3, loop=True)]))
    return {"deletions": [], "entities": ents}


def map_scene_from_data(t_ns: int, m) -> dict:
    """`map_scene` of a parsed map (reader.MapData): what a plan file carries so it opens alone."""
    msg = {"lanes": [{"id": ln.id, "left_boundary": ln.left_boundary, "right_boundary": ln.right_boundary,
                      "centerline": ln.centerline, "speed_limit": ln.speed_limit,
                      "traffic_light_controlled": ln.traffic_light_controlled} for ln in m.lanes.values()],
           "crosswalks": [{"id": i, "polygon": p} for i, p in enumerate(m.crosswalks)]}
    return map_scene(t_ns, msg)


def scene_update_from_log(t_ns: int, log, frame: int) -> dict:
    """`scene_update` of a parsed drive log's ego and tracked objects at `frame` (reader.DriveLog)."""
    from toolchain.logformat.topics import OBJECT_CLASSES

    e = log.ego[frame]
    ego = {"pose": {"x": float(e[0]), "y": float(e[1]), "heading": float(e[2])}, "velocity": {"longitudinal": float(e[3])}}
    sl = log.objects_at(frame)
    objs = [{"pose": {"x": float(s[0]), "y": float(s[1]), "heading": float(s[2])},
             "size": {"length": float(s[5]), "width": float(s[6])}, "class": OBJECT_CLASSES[int(c)],
             "confidence": round(float(conf), 3), "track_id": int(tid)}
            for s, c, conf, tid in zip(log.obj_state[sl], log.obj_class[sl], log.obj_conf[sl], log.obj_track[sl])]
    return scene_update(t_ns, ego, (float(log.ego_size[0]), float(log.ego_size[1])), objs)
