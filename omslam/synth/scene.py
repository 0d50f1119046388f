"""Rooms and furniture built from primitives, each object with a canonical frame and 9-DoF pose.

World: z up, floor at z = 0, metres. Object canonical frame: y up (as ShapeNet / Scan2CAD), the
object's bounding box centred at the origin, so NOC = p_object / extent lies in [-0.5, 0.5]^3.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import open3d as o3d

from ..objects.classes import CLASSES

# object (y up) -> world (z up)
Y_UP_TO_Z_UP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


@dataclass
class Part:
    """A primitive in the object's canonical frame: a box (size 3, centre 3) or a y-axis cylinder."""

    kind: str
    size: np.ndarray  # box: (x, y, z) full sizes; cylinder: (radius, height, 0)
    centre: np.ndarray

    def mesh(self) -> o3d.geometry.TriangleMesh:
        if self.kind == "box":
            m = o3d.geometry.TriangleMesh.create_box(*self.size)
            m.translate(self.centre - self.size / 2)
        else:
            m = o3d.geometry.TriangleMesh.create_cylinder(radius=self.size[0], height=self.size[1], resolution=48)
            # Open3D's cylinder runs along z; the canonical up is y.
            m.rotate(np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]), center=(0, 0, 0))
            m.translate(self.centre)
        return m


@dataclass
class SceneObject:
    id: int
    cls: str
    symmetry: str
    parts: list[Part]
    extent: np.ndarray  # (3) full bounding-box size in the canonical frame
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))  # object -> world
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def class_id(self) -> int:
        return CLASSES.index(self.cls)

    def to_world(self, p: np.ndarray) -> np.ndarray:
        return p @ self.rotation.T + self.translation

    def to_object(self, p: np.ndarray) -> np.ndarray:
        return (p - self.translation) @ self.rotation

    def footprint_radius(self) -> float:
        return 0.5 * float(np.hypot(self.extent[0], self.extent[2]))

    def as_json(self) -> dict:
        return {
            "id": self.id,
            "class": self.cls,
            "class_id": self.class_id,
            "symmetry": self.symmetry,
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "extent": self.extent.tolist(),
        }


def _box(sx, sy, sz, cx=0.0, cy=0.0, cz=0.0) -> Part:
    return Part("box", np.array([sx, sy, sz], float), np.array([cx, cy, cz], float))


def _centred(parts: list[Part]) -> tuple[list[Part], np.ndarray]:
    """Shift parts so the bounding box is centred at the origin; return parts and the extent."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for p in parts:
        if p.kind == "box":
            a, b = p.centre - p.size / 2, p.centre + p.size / 2
        else:
            r, h = p.size[0], p.size[1]
            a, b = p.centre + [-r, -h / 2, -r], p.centre + [r, h / 2, r]
        lo, hi = np.minimum(lo, a), np.maximum(hi, b)
    c = (lo + hi) / 2
    for p in parts:
        p.centre = p.centre - c
    return parts, hi - lo


# Over 60 lines because it is a table: one branch per object class, its parts' sizes in metres;
# split, the classes' proportions would no longer be read side by side.
def build_object(cls: str, rng: np.random.Generator) -> tuple[list[Part], str]:
    """Primitive parts (canonical frame, y up, front towards +z) and the symmetry they have.

    Long by design: a catalogue of the nine classes' shapes, one branch each, read side by side."""
    u = rng.uniform
    if cls == "table":
        h, top = u(0.7, 0.8), 0.04
        shape = rng.choice(["round", "square", "rect"])
        if shape == "round":
            r = u(0.4, 0.6)
            return [
                Part("cyl", np.array([r, top, 0]), np.array([0, h - top / 2, 0])),
                Part("cyl", np.array([0.05, h - top, 0]), np.array([0, (h - top) / 2, 0])),
                Part("cyl", np.array([0.3, 0.03, 0]), np.array([0, 0.015, 0])),
            ], "infinite"
        w = u(0.8, 1.2)
        d = w if shape == "square" else w * u(0.5, 0.75)
        legs = [
            _box(0.06, h - top, 0.06, sx * (w / 2 - 0.05), (h - top) / 2, sz * (d / 2 - 0.05))
            for sx in (-1, 1)
            for sz in (-1, 1)
        ]
        return [_box(w, top, d, 0, h - top / 2, 0), *legs], ("4-fold" if shape == "square" else "2-fold")
    if cls == "chair":
        s, h = u(0.4, 0.5), u(0.42, 0.48)
        legs = [
            _box(0.04, h, 0.04, sx * (s / 2 - 0.03), h / 2, sz * (s / 2 - 0.03)) for sx in (-1, 1) for sz in (-1, 1)
        ]
        back = _box(s, u(0.4, 0.5), 0.04, 0, h + 0.22, -s / 2 + 0.02)
        return [_box(s, 0.05, s, 0, h, 0), *legs, back], "none"
    if cls == "sofa":
        w, d, h = u(1.6, 2.2), u(0.8, 0.95), u(0.4, 0.45)
        return [
            _box(w, h, d, 0, h / 2, 0),
            _box(w, 0.45, 0.2, 0, h + 0.225, -d / 2 + 0.1),
            _box(0.2, 0.25, d, -w / 2 + 0.1, h + 0.125, 0),
            _box(0.2, 0.25, d, w / 2 - 0.1, h + 0.125, 0),
        ], "none"
    if cls == "bed":
        w, l, h = u(1.4, 1.8), u(1.9, 2.1), u(0.45, 0.55)
        return [
            _box(w, h, l, 0, h / 2, 0),
            _box(w, u(0.9, 1.1), 0.08, 0, 0.5, -l / 2 - 0.04),
            _box(w * 0.35, 0.12, 0.4, -w * 0.22, h + 0.06, -l / 2 + 0.3),
        ], "none"
    if cls == "bookcase":
        w, h, d, t = u(0.8, 1.2), u(1.6, 2.0), u(0.3, 0.4), 0.03
        n = int(rng.integers(3, 6))
        shelves = [_box(w - 2 * t, t, d, 0, k * (h - t) / n + t / 2, 0) for k in range(n + 1)]
        return [
            _box(t, h, d, -w / 2 + t / 2, h / 2, 0),
            _box(t, h, d, w / 2 - t / 2, h / 2, 0),
            _box(w, h, t, 0, h / 2, -d / 2 + t / 2),
            *shelves,
        ], "none"
    if cls == "cabinet":
        w, h, d = u(0.6, 1.0), u(0.8, 1.1), u(0.45, 0.6)
        return [
            _box(w, h, d, 0, h / 2, 0),
            _box(0.15, 0.03, 0.03, 0, h * 0.8, d / 2 + 0.015),
            _box(w, 0.06, d + 0.02, 0, h + 0.03, 0.01),
        ], "none"
    if cls == "display":
        w, hh = u(0.5, 0.7), u(0.3, 0.45)
        base = u(0.75, 0.8)  # on a desk height
        return [
            _box(w, hh, 0.04, 0, base + 0.1 + hh / 2, 0),
            _box(0.06, 0.1 + 0.02, 0.04, 0, base + 0.06, 0),
            _box(0.25, 0.02, 0.2, 0, base + 0.01, 0),
            _box(0.3, base, 0.3, 0, base / 2, 0),
        ], "none"
    if cls == "bin":
        r, h = u(0.12, 0.2), u(0.3, 0.45)
        return [Part("cyl", np.array([r, h, 0]), np.array([0, h / 2, 0]))], "infinite"
    if cls == "bathtub":
        w, l, h, t = u(0.7, 0.8), u(1.5, 1.7), u(0.5, 0.6), 0.06
        return [
            _box(w, t, l, 0, t / 2, 0),
            _box(t, h, l, -w / 2 + t / 2, h / 2, 0),
            _box(t, h, l, w / 2 - t / 2, h / 2, 0),
            _box(w, h, t, 0, h / 2, -l / 2 + t / 2),
            _box(w, h, t, 0, h / 2, l / 2 - t / 2),
        ], "2-fold"
    raise ValueError(cls)


@dataclass
class Room:
    size: np.ndarray  # (x, y, height)
    objects: list[SceneObject]
    door: tuple | None = None


def room_meshes(room: Room) -> list[tuple[str, o3d.geometry.TriangleMesh]]:
    """Floor, ceiling and walls as thin boxes (names are surface kinds for texturing)."""
    X, Y, H = room.size
    t = 0.05
    parts = [
        ("floor", [X, Y, t], [0, 0, -t / 2]),
        ("ceiling", [X, Y, t], [0, 0, H + t / 2]),
        ("wall", [t, Y, H], [-X / 2 - t / 2, 0, H / 2]),
        ("wall", [t, Y, H], [X / 2 + t / 2, 0, H / 2]),
        ("wall", [X, t, H], [0, -Y / 2 - t / 2, H / 2]),
        ("wall", [X, t, H], [0, Y / 2 + t / 2, H / 2]),
    ]
    out = []
    for name, size, c in parts:
        m = o3d.geometry.TriangleMesh.create_box(*size)
        m.translate(np.array(c) - np.array(size) / 2)
        out.append((name, m))
    if room.door is not None:
        # A door panel slightly proud of a wall, and a window frame on another.
        (wx, wy), (vx, vy) = room.door
        for name, (cx, cy), size in (("door", (wx, wy), [0.9, 0.02, 2.0]), ("window", (vx, vy), [1.2, 0.02, 0.9])):
            m = o3d.geometry.TriangleMesh.create_box(*size)
            z0 = 0.0 if name == "door" else 1.0
            m.translate(np.array([cx - size[0] / 2, cy - 0.01, z0]))
            out.append((name, m))
    return out


FURNITURE = ("scattered", "furnished")
# The walk path is an ellipse at 0.22 of the room's size (synth.camera); furnished rooms keep this
# much floor free inside it, so that the camera never passes through furniture.
PATH_CLEARANCE_M = 0.3
# What stands along the walls of a furnished room, by weight (ScanNet's living rooms, bedrooms and
# offices: storage along the walls, a sofa or bed, a table with chairs round it).
WALL_ITEMS = {"cabinet": 3, "bookcase": 2, "sofa": 1, "bed": 1, "display": 1, "bin": 1, "dining": 2}


def make_room(seed: int, n_objects: tuple[int, int] = (6, 10), furniture: str = "scattered") -> Room:
    """A random room. ``scattered``: ``n_objects`` pieces placed anywhere on the floor without
    overlap (random yaw). ``furnished``: as dense as ScanNet rooms, every wall lined with furniture
    backed against it and facing the room, tables with chairs round them (``n_objects`` unused)."""
    if furniture not in FURNITURE:
        raise ValueError(f"furniture must be one of {FURNITURE}, got {furniture!r}")
    if furniture == "furnished":
        return furnished_room(seed)
    rng = np.random.default_rng(seed)
    size = np.array([rng.uniform(4.0, 6.5), rng.uniform(4.0, 6.5), rng.uniform(2.6, 3.0)])
    count = int(rng.integers(n_objects[0], n_objects[1] + 1))
    classes = list(CLASSES) + list(rng.choice(CLASSES, max(0, count - len(CLASSES))))
    rng.shuffle(classes)
    classes = classes[:count]
    placed: list[SceneObject] = []
    for cls in classes:
        parts, sym = build_object(cls, rng)
        parts, extent = _centred(parts)
        obj = SceneObject(len(placed) + 1, cls, sym, parts, extent)
        r = obj.footprint_radius()
        for _ in range(200):
            xy = rng.uniform(-size[:2] / 2 + r + 0.1, size[:2] / 2 - r - 0.1)
            if (
                all(np.linalg.norm(xy - o.translation[:2]) > r + o.footprint_radius() + 0.15 for o in placed)
                and np.linalg.norm(xy) > r + 0.6
            ):  # keep the middle free for the camera
                yaw = rng.uniform(-np.pi, np.pi)
                c, s = np.cos(yaw), np.sin(yaw)
                obj.rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ Y_UP_TO_Z_UP
                obj.translation = np.array([xy[0], xy[1], extent[1] / 2])
                placed.append(obj)
                break
    door = _doors(rng, *size[:2])
    return _numbered(Room(size, placed, door))


def _numbered(room: Room) -> Room:
    """Object ids 1..N in placement order (the instance masks' values)."""
    for k, o in enumerate(room.objects, start=1):
        o.id = k
    return room


def _doors(rng: np.random.Generator, X: float, Y: float) -> tuple:
    return (
        (rng.uniform(-X / 2 + 0.6, X / 2 - 0.6), Y / 2 - 0.011),
        (rng.uniform(-X / 2 + 0.8, X / 2 - 0.8), -Y / 2 + 0.011),
    )


def _facing(obj: SceneObject, front: np.ndarray, centre_xy: np.ndarray) -> None:
    """Stand ``obj`` on the floor at ``centre_xy`` with its front (canonical +z) along ``front``."""
    yaw = np.arctan2(front[0], -front[1])  # canonical +z maps to world -y at yaw 0
    c, s = np.cos(yaw), np.sin(yaw)
    obj.rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ Y_UP_TO_Z_UP
    obj.translation = np.array([centre_xy[0], centre_xy[1], obj.extent[1] / 2])


def _footprint(obj: SceneObject) -> np.ndarray:
    """Axis-aligned floor rectangle (xmin, xmax, ymin, ymax) of an object turned by a multiple of 90 deg."""
    corners = np.array([[sx * obj.extent[0] / 2, 0, sz * obj.extent[2] / 2] for sx in (-1, 1) for sz in (-1, 1)])
    xy = obj.to_world(corners)[:, :2]
    return np.array([xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max()])


def _overlaps(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    return bool(a[0] < b[1] + margin and b[0] < a[1] + margin and a[2] < b[3] + margin and b[2] < a[3] + margin)


@dataclass
class WallPiece:
    """One piece of a wall item: ``offset`` along the wall from the item's middle, ``out`` its
    distance from the wall, and which way its front faces: the room, the wall, or along the wall
    towards the item's middle (a chair at the end of a table)."""

    obj: SceneObject
    offset: float = 0.0
    out: float = 0.0
    faces: Literal["room", "wall", "middle"] = "room"

    @property
    def depth(self) -> float:
        """How far it reaches out from the wall, from ``out`` on."""
        return float(self.obj.extent[0] if self.faces == "middle" else self.obj.extent[2])


def _wall_group(cls: str, rng: np.random.Generator) -> list[WallPiece]:
    """The pieces of one wall item; a dining group is a table against the wall with a chair at each
    end and one or two facing it from the room."""

    def piece(c: str) -> SceneObject:
        parts, sym = build_object(c, rng)
        parts, extent = _centred(parts)
        return SceneObject(0, c, sym, parts, extent)

    if cls != "dining":
        return [WallPiece(piece(cls))]
    table = piece("table")
    while table.symmetry == "infinite":  # a round table cannot stand flush against a wall
        table = piece("table")
    w, d = table.extent[0], table.extent[2]
    group = [WallPiece(table)]
    for side in (-1, 1):
        group.append(WallPiece(piece("chair"), side * (w / 2 + 0.3), d / 2 - 0.25, "middle"))
    for offset in (-w / 4, w / 4) if w > 0.9 else (0.0,):
        group.append(WallPiece(piece("chair"), offset, d + 0.1, "wall"))
    return group


def furnished_room(seed: int) -> Room:
    """A room as densely furnished as ScanNet's (see ``make_room``); deterministic in ``seed``."""
    rng = np.random.default_rng([seed, 1])
    size = np.array([rng.uniform(5.0, 7.0), rng.uniform(5.0, 7.0), rng.uniform(2.6, 3.0)])
    X, Y = size[:2]
    door = _doors(rng, X, Y)
    names, weights = list(WALL_ITEMS), np.array(list(WALL_ITEMS.values()), float)
    placed: list[SceneObject] = []
    rects: list[np.ndarray] = []
    # (inward normal, along-wall direction, wall centre, length, depth free before the walk path)
    walls = [
        (np.array([-1.0, 0]), np.array([0, 1.0]), np.array([X / 2, 0]), Y, 0.28 * X - PATH_CLEARANCE_M),
        (np.array([1.0, 0]), np.array([0, -1.0]), np.array([-X / 2, 0]), Y, 0.28 * X - PATH_CLEARANCE_M),
        (np.array([0, -1.0]), np.array([-1.0, 0]), np.array([0, Y / 2]), X, 0.28 * Y - PATH_CLEARANCE_M),
        (np.array([0, 1.0]), np.array([1.0, 0]), np.array([0, -Y / 2]), X, 0.28 * Y - PATH_CLEARANCE_M),
    ]
    door_xy = np.array(door[0])
    for inward, along, centre, length, depth in walls:
        cursor = -length / 2 + 0.05
        while cursor < length / 2 - 0.3:
            group = _wall_group(str(rng.choice(names, p=weights / weights.sum())), rng)
            first = group[0].obj
            sideways = first.cls == "bed" and first.extent[2] > depth  # too long head-on: its side to the wall
            if sideways:
                width, reach = first.extent[2], first.extent[0]
            else:
                width = 2 * max(p.obj.extent[0] / 2 + abs(p.offset) for p in group)
                reach = max(p.out + p.depth for p in group)
            mid = cursor + width / 2
            fits = reach <= depth and mid + width / 2 <= length / 2 - 0.05
            if fits and np.linalg.norm(centre + mid * along - door_xy) < width / 2 + 0.6:  # keep the door free
                fits = False
            if fits:
                for p in group:
                    if sideways:
                        front, reach_p = along, p.obj.extent[0]
                    else:
                        front = {"room": inward, "wall": -inward, "middle": -np.sign(p.offset) * along}[p.faces]
                        reach_p = p.depth
                    _facing(p.obj, front, centre + (mid + p.offset) * along + (p.out + reach_p / 2 + 0.02) * inward)
                boxes = [_footprint(p.obj) for p in group]
                if not any(_overlaps(b, r, 0.05) for b in boxes for r in rects):
                    placed += [p.obj for p in group]
                    rects += boxes
                    cursor += width + rng.uniform(0.05, 0.4)
                    continue
            cursor += 0.3
    return _numbered(Room(size, placed, door))
