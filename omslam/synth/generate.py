"""Writing a synthetic sequence to disk in the TUM or ScanNet layout (formats in data/README.md)."""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError, OmslamError
from ..io import atomic_path, contents_replaced, write_json, write_text
from ..trajectory import Trajectory, format_tum
from .camera import PATHS, trajectory
from .overlap import sample_pairs
from .render import Renderer
from .scene import FURNITURE, make_room
from .sensor import SensorModel, apply_color, apply_depth, exposure_gains

LAYOUTS = ("tum", "scannet", "open3d", "7scenes", "folder")
# Depth units per metre each layout is written in (depth_units overrides).
LAYOUT_DEPTH_UNITS = {"tum": 5000.0, "scannet": 1000.0, "open3d": 1000.0, "7scenes": 1000.0, "folder": 1000.0}
MAX_SIDE = 4096  # pixels per image side
MAX_FRAMES = 100_000


@dataclass
class SynthConfig:
    scene_seed: int = 0
    frames: int = 60
    fps: float = 30.0
    speed: float = 0.3  # m/s (walk, orbit) or rad/s (look)
    path: str = "walk"
    layout: str = "tum"
    width: int = 640
    height: int = 480
    fx: float = 525.0
    fy: float = 525.0
    pairs: int = 0  # pairs per overlap bin (pair mode)
    clean: bool = False
    depth_units: float = 0.0  # depth units per metre in the files; 0: the layout's own (LAYOUT_DEPTH_UNITS)
    exposure_memory: float = SensorModel.exposure_memory  # auto-exposure's pull on the gain; 1: a random walk
    furniture: str = "scattered"  # scattered (anywhere, random yaw) | furnished (walls lined, tables with chairs)

    def check(self) -> None:
        if self.frames < 1:
            raise ConfigError("frames", "must be at least 1")
        if self.frames > MAX_FRAMES:
            raise ConfigError("frames", f"at most {MAX_FRAMES} frames per sequence, got {self.frames}")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ConfigError("fps", f"must be a positive finite number, got {self.fps}")
        if not (math.isfinite(self.speed) and self.speed >= 0):
            raise ConfigError("speed", f"must be a finite number >= 0, got {self.speed}")
        for name in ("fx", "fy"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(name, f"must be a positive finite focal length in pixels, got {getattr(self, name)}")
        if self.layout not in LAYOUTS:
            raise ConfigError("layout", f"unknown layout {self.layout!r}; choose {', '.join(LAYOUTS)}")
        if not (math.isfinite(self.depth_units) and self.depth_units >= 0):
            raise ConfigError("depth_units", f"must be a finite number >= 0, got {self.depth_units}")
        if not (0.0 <= self.exposure_memory <= 1.0):
            raise ConfigError("exposure_memory", f"must be between 0 and 1, got {self.exposure_memory}")
        if self.furniture not in FURNITURE:
            raise ConfigError("furniture", f"unknown furniture {self.furniture!r}; choose {', '.join(FURNITURE)}")
        if self.path not in PATHS:
            raise ConfigError("path", f"unknown path {self.path!r}; choose {', '.join(PATHS)}")
        if self.width < 16 or self.height < 16:
            raise ConfigError("size", "images must be at least 16x16")
        if self.width > MAX_SIDE or self.height > MAX_SIDE:
            # The renderer holds several float images of this size; past this it is a MemoryError.
            raise ConfigError("size", f"images must be at most {MAX_SIDE}x{MAX_SIDE}, got {self.width}x{self.height}")
        if self.pairs < 0:
            raise ConfigError("pairs", "must be >= 0")
        if self.scene_seed < 0:  # numpy's generators take none: it was a traceback
            raise ConfigError("scene_seed", f"must be at least 0, got {self.scene_seed}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, (self.width - 1) / 2], [0, self.fy, (self.height - 1) / 2], [0, 0, 1.0]])


def _write_png(path: Path, img: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp.with_suffix(".png")) if tmp.suffix != ".png" else str(tmp), img):
            raise OmslamError(path, "cannot write image")


def frame_paths(out: Path, layout: str, k: int, stamp: float) -> dict[str, Path]:
    """Where frame k's files go; instance/ and noc/ use the stem the reader names the frame by."""
    if layout == "7scenes":
        stem = f"frame-{k:06d}"
        color, depth = out / f"{stem}.color.png", out / f"{stem}.depth.png"
    else:
        stem = {"tum": f"{stamp:.6f}", "scannet": str(k)}.get(layout, f"{k:06d}")
        color_dir = {"tum": "rgb", "folder": "rgb"}.get(layout, "color")
        color, depth = out / color_dir / f"{stem}.png", out / "depth" / f"{stem}.png"
    return {
        "color": color,
        "depth": depth,
        "instance": out / "instance" / f"{stem}.png",
        "noc": out / "noc" / f"{stem}.png",
    }


def _matrix_text(M: np.ndarray, digits: int) -> str:
    return "\n".join(" ".join(f"{v:.{digits}f}" for v in row) for row in M) + "\n"


def write_index(out: Path, conf: SynthConfig, stamps: np.ndarray, poses: np.ndarray, units: float) -> None:
    """The files beside the images that each layout's reader needs (data/README.md)."""
    K = conf.K
    if conf.layout == "tum":
        names = [frame_paths(out, "tum", k, s) for k, s in enumerate(stamps)]
        for kind, folder in (("color", "rgb"), ("depth", "depth")):
            lines = "".join(f"{s:.6f} {folder}/{p[kind].name}\n" for s, p in zip(stamps, names))
            write_text(out / f"{folder}.txt", "# timestamp filename\n" + lines)
        write_text(out / "groundtruth.txt", format_tum(Trajectory.from_poses(stamps, poses)))
        write_text(out / "intrinsics.txt", f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    elif conf.layout == "scannet":
        M = np.eye(4)
        M[:3, :3] = K
        for k in range(conf.frames):
            write_text(out / "pose" / f"{k}.txt", _matrix_text(poses[k], 9))
        for name in ("intrinsic_depth.txt", "intrinsic_color.txt"):
            write_text(out / "intrinsic" / name, _matrix_text(M, 6))
        for name in ("extrinsic_depth.txt", "extrinsic_color.txt"):
            write_text(out / "intrinsic" / name, _matrix_text(np.eye(4), 6))
    elif conf.layout == "open3d":
        # Open3D's PinholeCameraIntrinsic JSON stores the matrix column-major.
        intrinsic = {"width": conf.width, "height": conf.height, "intrinsic_matrix": K.T.reshape(-1).tolist()}
        write_json(out / "camera_intrinsic.json", intrinsic)
        write_json(out / "config.json", {"depth_scale": units, "fps": conf.fps})
        write_text(out / "groundtruth.txt", format_tum(Trajectory.from_poses(stamps, poses)))
    elif conf.layout == "7scenes":
        for k in range(conf.frames):
            write_text(out / f"frame-{k:06d}.pose.txt", _matrix_text(poses[k], 9))
    else:  # folder: the reader needs --depth-scale 1/units and --fps
        write_text(out / "intrinsics.txt", f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
        for k in range(conf.frames):
            write_text(out / "pose" / f"{k:06d}.txt", _matrix_text(poses[k], 9))


def encode_noc(noc: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """16-bit, value round((noc + 0.5) * 65535); channels R, G, B = x, y, z (returned BGR for OpenCV)."""
    v = np.round((np.clip(noc, -0.5, 0.5) + 0.5) * 65535).astype(np.uint16)
    v[instance == 0] = 0
    return v[..., ::-1].copy()


def decode_noc(bgr16: np.ndarray) -> np.ndarray:
    return bgr16[..., ::-1].astype(np.float64) / 65535.0 - 0.5


# What omslam synth writes at the top of its folder in any layout (frame_paths, write_index, generate).
SYNTH_ENTRIES = frozenset(
    "rgb depth color instance noc pose intrinsic rgb.txt depth.txt groundtruth.txt intrinsics.txt "
    "camera_intrinsic.json config.json objects.json pairs.txt synth.json".split()
)
SEVEN_SCENES_FRAME = re.compile(r"frame-\d{6}\.(color\.png|depth\.png|pose\.txt)")


def check_replaceable(out: Path) -> None:
    """Raise unless ``out`` is missing, empty, or a whole earlier rendering with nothing else in
    it: a new one replaces it, and must not mix its frames with those of a longer one (they were
    read as one sequence) nor overwrite a capture's rgb.txt and groundtruth.txt (they were)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise OmslamError(out, "is a file: give a folder to render into")
    names = sorted(p.name for p in out.iterdir())
    others = [n for n in names if n not in SYNTH_ENTRIES and not SEVEN_SCENES_FRAME.fullmatch(n)]
    if names and "synth.json" not in names:
        what, others = "holds files that are not an omslam synth rendering", names
    elif others:
        what = "is an omslam synth rendering with other files in it, which a new one would delete"
    else:
        return
    listed = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
    raise OmslamError(out, f"{what} ({listed}); render into a new or empty folder")


def generate(conf: SynthConfig, out: Path, progress=None) -> dict:
    """Render the room into ``out``: a new folder, an empty one, or an earlier rendering that it
    replaces whole once this one is complete (``check_replaceable``)."""
    conf.check()
    out = Path(out)
    check_replaceable(out)
    with contents_replaced(out, marker="synth.json") as tmp:
        return _render(conf, tmp, progress)


def _render(conf: SynthConfig, out: Path, progress) -> dict:
    # Long by design: one pass over the frames writing every file of the layout in order; the
    # per-file steps are already functions (render, sensor model, frame_paths, _write_png).
    rng = np.random.default_rng(conf.scene_seed)
    room = make_room(conf.scene_seed, furniture=conf.furniture)
    poses = trajectory(room, conf.path, conf.frames, conf.fps, conf.speed, np.random.default_rng(conf.scene_seed + 1))
    sensor = SensorModel.clean() if conf.clean else SensorModel(exposure_memory=conf.exposure_memory)
    gains = (
        exposure_gains(rng.normal(scale=sensor.exposure, size=conf.frames), sensor.exposure_memory)
        if sensor.exposure
        else np.ones(conf.frames)
    )
    renderer = Renderer(room, conf.K, conf.width, conf.height, conf.scene_seed)
    units = conf.depth_units or LAYOUT_DEPTH_UNITS[conf.layout]
    # 7-Scenes marks a missing reading 65535, the others 0.
    missing = 65535 if conf.layout == "7scenes" else 0
    stamps = np.arange(conf.frames) / conf.fps
    clean_depths: list[np.ndarray] = []
    task = progress.add_task("rendering", total=conf.frames) if progress is not None else None
    for k in range(conf.frames):
        r = renderer.render(poses[k])
        if conf.pairs:
            clean_depths.append(r.depth[::2, ::2].copy())
        frng = np.random.default_rng([conf.scene_seed, k])
        depth = apply_depth(r.depth, r.normal_dot, sensor, frng)
        color = apply_color(r.color, gains[k], sensor, frng)
        paths = frame_paths(out, conf.layout, k, stamps[k])
        for p in paths.values():
            p.parent.mkdir(parents=True, exist_ok=True)
        _write_png(paths["color"], cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
        raw = np.clip(np.round(depth * units), 0, 65535).astype(np.uint16)
        raw[depth <= 0] = missing
        _write_png(paths["depth"], raw)
        _write_png(paths["instance"], r.instance)
        _write_png(paths["noc"], encode_noc(r.noc, r.instance))
        if progress is not None:
            progress.advance(task)
    write_index(out, conf, stamps, poses, units)
    K = conf.K
    write_json(
        out / "objects.json", {"objects": [o.as_json() for o in room.objects], "room": {"size": room.size.tolist()}}
    )
    info = {"config": asdict(conf), "intrinsics": K.tolist(), "objects": len(room.objects)}
    if conf.pairs:
        K2 = K.copy()
        K2[:2] /= 2.0
        pairs = sample_pairs(clean_depths, poses, K2, conf.pairs, np.random.default_rng(conf.scene_seed + 2))
        write_text(
            out / "pairs.txt",
            "# frame_i frame_j overlap (indices in the order of the frame list)\n"
            + "".join(f"{i} {j} {o:.4f}\n" for i, j, o in pairs),
        )
        info["pairs"] = len(pairs)
    write_json(out / "synth.json", info)
    return info
