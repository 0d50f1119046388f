"""ScanNet scenes: the SensReader export folder and the raw ``.sens`` file.

Colour is resized to the depth resolution and shares the depth intrinsics, as ObjectMatch does.
Frames whose pose has non-finite entries get ``pose = None``. Timestamps come from the ``.sens``
file (microseconds) when present, else ``index / 30`` seconds.
"""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import OmslamError
from .frame import FrameRecord, Sequence, Source
from .images import image_size, read_color, read_depth
from .intrinsics import check_intrinsics, read_intrinsics_file

DEPTH_SCALE = 1000.0
FPS = 30.0
SENS_VERSION = 4
FRAME_HEADER = struct.Struct("<16f4Q")  # camera_to_world, stamp colour, stamp depth, sizes
COLOR_CODECS = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_CODECS = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}


def _valid_pose(P: np.ndarray) -> np.ndarray | None:
    return P if np.all(np.isfinite(P)) else None


def _frame_number(path: Path) -> int:
    m = re.search(r"(\d+)$", path.stem)
    return int(m.group(1)) if m else -1


def open_scannet_export(root: str | Path, K: np.ndarray | None = None) -> Sequence:
    root = Path(root)
    color_dir, depth_dir, pose_dir = root / "color", root / "depth", root / "pose"
    for d in (color_dir, depth_dir):
        if not d.is_dir():
            raise OmslamError(d, "folder is missing (not a ScanNet export?)")
    k_from = "--intrinsics" if K is not None else str(root / "intrinsic" / "intrinsic_depth.txt")
    if K is None:
        K = read_intrinsics_file(root / "intrinsic" / "intrinsic_depth.txt")
    depth_files = {_frame_number(p): p for p in depth_dir.glob("*.png")}
    color_files = {_frame_number(p): p for p in list(color_dir.glob("*.jpg")) + list(color_dir.glob("*.png"))}
    numbers = sorted(set(depth_files) & set(color_files) - {-1})
    if not numbers:
        raise OmslamError(root, "no frame has both color/N.jpg and depth/N.png")
    records = []
    for n in numbers:
        pose = None
        pose_file = pose_dir / f"{n}.txt"
        if pose_file.is_file():
            try:
                pose = _valid_pose(np.loadtxt(pose_file).reshape(4, 4))
            except ValueError:
                raise OmslamError(pose_file, "pose must be a 4x4 matrix of numbers") from None
        records.append(FrameRecord(n, n / FPS, str(n), pose))

    def load(rec: FrameRecord):
        depth = read_depth(depth_files[rec.index], DEPTH_SCALE)
        color = read_color(color_files[rec.index], size=(depth.shape[1], depth.shape[0]))
        return color, depth

    source = Source(
        "scannet",
        k_from,
        "ScanNet's millimetres",
        f"frame numbers at {FPS:g} Hz",
        len(set(color_files) - set(numbers)),
        len(set(depth_files) - set(numbers)),
        image_size(color_files[numbers[0]]),
        image_size(depth_files[numbers[0]]),
        separate_intrinsics=(root / "intrinsic" / "intrinsic_color.txt").is_file(),
    )
    return Sequence(
        root.resolve().name,
        str(root),
        K,
        records,
        load,
        "scannet",
        DEPTH_SCALE,
        str(pose_dir) if any(r.pose is not None for r in records) else None,
        source,
        lambda rec: (color_files[rec.index], depth_files[rec.index]),
    )


@dataclass(frozen=True)
class SensHeader:
    sensor_name: str
    intrinsic_color: np.ndarray
    extrinsic_color: np.ndarray
    intrinsic_depth: np.ndarray
    extrinsic_depth: np.ndarray
    color_compression: int
    depth_compression: int
    color_width: int
    color_height: int
    depth_width: int
    depth_height: int
    depth_shift: float
    num_frames: int


@dataclass(frozen=True)
class SensFrameIndex:
    pose: np.ndarray
    stamp_color: int
    stamp_depth: int
    color_offset: int
    color_size: int
    depth_offset: int
    depth_size: int


def read_sens_index(path: str | Path) -> tuple[SensHeader, list[SensFrameIndex]]:
    """Parse the header and locate every frame, checking each size against the file first."""
    path = Path(path)
    if not path.is_file():
        raise OmslamError(path, ".sens file is missing")
    file_size = path.stat().st_size

    def need(pos: int, n: int, what: str):
        if n < 0 or pos + n > file_size:
            raise OmslamError(
                path, f"truncated or corrupt .sens: {what} needs {n} bytes at offset {pos}, file has {file_size}"
            )

    with open(path, "rb") as f:
        need(0, 12, "header")
        version, strlen = struct.unpack("<IQ", f.read(12))
        if version != SENS_VERSION:
            raise OmslamError(path, f"not a ScanNet .sens file of version {SENS_VERSION} (version field is {version})")
        if strlen > 4096:
            raise OmslamError(path, f"corrupt .sens: sensor name length {strlen}")
        need(12, strlen + 64 * 4 + 4 * 2 + 4 * 4 + 4 + 8, "header")
        sensor = f.read(strlen).decode("utf-8", errors="replace")
        mats = np.frombuffer(f.read(64 * 4), dtype="<f4").astype(np.float64).reshape(4, 4, 4)
        cc, dc = struct.unpack("<ii", f.read(8))
        cw, ch, dw, dh = struct.unpack("<4I", f.read(16))
        (shift,) = struct.unpack("<f", f.read(4))
        (num_frames,) = struct.unpack("<Q", f.read(8))
        if cc not in COLOR_CODECS or dc not in DEPTH_CODECS:
            raise OmslamError(path, f"corrupt .sens: unknown compression codes colour {cc}, depth {dc}")
        if not (0 < dw <= 8192 and 0 < dh <= 8192 and 0 <= cw <= 8192 and 0 <= ch <= 8192):
            raise OmslamError(path, f"corrupt .sens: image sizes {cw}x{ch} colour, {dw}x{dh} depth")
        if not (np.isfinite(shift) and shift > 0):
            raise OmslamError(path, f"corrupt .sens: depth shift {shift}")
        pos = f.tell()
        if num_frames * FRAME_HEADER.size > file_size - pos:
            raise OmslamError(
                path, f"truncated or corrupt .sens: header says {num_frames} frames, the file cannot hold them"
            )
        header = SensHeader(
            sensor, mats[0], mats[1], mats[2], mats[3], cc, dc, cw, ch, dw, dh, float(shift), int(num_frames)
        )
        frames = []
        for k in range(num_frames):
            need(pos, FRAME_HEADER.size, f"frame {k} header")
            f.seek(pos)
            vals = FRAME_HEADER.unpack(f.read(FRAME_HEADER.size))
            pose = np.array(vals[:16], dtype=np.float64).reshape(4, 4)
            sc, sd, csize, dsize = vals[16:]
            pos += FRAME_HEADER.size
            need(pos, csize + dsize, f"frame {k} images")
            frames.append(SensFrameIndex(pose, sc, sd, pos, csize, pos + csize, dsize))
            pos += csize + dsize
    return header, frames


def decode_sens_frame(path: Path, h: SensHeader, fr: SensFrameIndex, k: int) -> tuple[np.ndarray, np.ndarray]:
    with open(path, "rb") as f:
        f.seek(fr.color_offset)
        cbytes = f.read(fr.color_size)
        dbytes = f.read(fr.depth_size)
    if h.color_compression in (1, 2):
        bgr = cv2.imdecode(np.frombuffer(cbytes, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise OmslamError(path, f"frame {k}: colour image cannot be decoded")
        color = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    elif h.color_compression == 0 and len(cbytes) == h.color_width * h.color_height * 3:
        color = np.frombuffer(cbytes, np.uint8).reshape(h.color_height, h.color_width, 3).copy()
    else:
        raise OmslamError(
            path,
            f"frame {k}: unsupported or inconsistent colour data "
            f"({COLOR_CODECS[h.color_compression]}, {len(cbytes)} bytes)",
        )
    if h.depth_compression == 1:
        try:
            raw = zlib.decompress(dbytes)
        except zlib.error:
            raise OmslamError(path, f"frame {k}: depth data is not valid zlib") from None
    elif h.depth_compression == 0:
        raw = dbytes
    else:
        raise OmslamError(path, f"frame {k}: unsupported depth compression {DEPTH_CODECS[h.depth_compression]}")
    if len(raw) != h.depth_width * h.depth_height * 2:
        raise OmslamError(path, f"frame {k}: depth has {len(raw)} bytes, expected {h.depth_width}x{h.depth_height}x2")
    depth = np.frombuffer(raw, "<u2").reshape(h.depth_height, h.depth_width).astype(np.float32) / np.float32(
        h.depth_shift
    )
    if color.shape[:2] != depth.shape:
        color = cv2.resize(color, (h.depth_width, h.depth_height), interpolation=cv2.INTER_AREA)
    return color, depth


def open_sens(path: str | Path, K: np.ndarray | None = None) -> Sequence:
    path = Path(path)
    header, index = read_sens_index(path)
    k_from = "--intrinsics" if K is not None else f"{path} (header's depth intrinsics)"
    if K is None:
        K = check_intrinsics(header.intrinsic_depth[:3, :3].copy(), k_from)
    use_stamps = any(fr.stamp_color for fr in index)
    source = Source(
        "sens",
        k_from,
        f"{path} (header's depth shift)",
        "the .sens file" if use_stamps else f"frame numbers at {FPS:g} Hz",
        color_size=(header.color_width, header.color_height),
        depth_size=(header.depth_width, header.depth_height),
        separate_intrinsics=True,
    )
    records = [
        FrameRecord(k, (fr.stamp_color / 1e6) if use_stamps else k / FPS, str(k), _valid_pose(fr.pose))
        for k, fr in enumerate(index)
    ]
    return Sequence(
        path.stem,
        str(path),
        K,
        records,
        lambda rec: decode_sens_frame(path, header, index[rec.index], rec.index),
        "scannet",
        header.depth_shift,
        str(path),
        source,
        lambda rec: (path,),
    )


def write_sens(
    path: str | Path,
    colors,
    depths,
    poses,
    K_depth: np.ndarray,
    K_color: np.ndarray | None = None,
    stamps_us=None,
    depth_shift: float = 1000.0,
    sensor: str = "omslam",
) -> None:
    """Write a version-4 ``.sens`` file (JPEG colour, zlib depth); colors [H x W x 3] RGB, depths uint16."""
    from ..io import atomic_path

    colors, depths = list(colors), list(depths)
    n = len(colors)
    stamps_us = list(stamps_us) if stamps_us is not None else [int(k * 1e6 / FPS) for k in range(n)]
    K_color = K_depth if K_color is None else K_color

    def m4(K):
        M = np.eye(4)
        M[:3, :3] = K[:3, :3]
        return M

    ch, cw = colors[0].shape[:2]
    dh, dw = depths[0].shape[:2]
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        name = sensor.encode()
        f.write(struct.pack("<IQ", SENS_VERSION, len(name)) + name)
        for M in (m4(K_color), np.eye(4), m4(K_depth), np.eye(4)):
            f.write(np.asarray(M, "<f4").tobytes())
        f.write(struct.pack("<ii4IfQ", 2, 1, cw, ch, dw, dh, depth_shift, n))
        for c, d, P, s in zip(colors, depths, poses, stamps_us):
            ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(c, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
            zd = zlib.compress(np.asarray(d, "<u2").tobytes())
            f.write(FRAME_HEADER.pack(*np.asarray(P, float).ravel().tolist(), s, s, len(jpg), len(zd)))
            f.write(jpg.tobytes())
            f.write(zd)
