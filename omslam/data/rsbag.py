"""RealSense ``.bag`` recordings: librealsense's ROS 1 bag layout, as the RealSense Viewer,
``rs-record``, pyrealsense2's recorder (up to 2.56) and Open3D's RealSense recorder write it.

The bag is read message by message with ``rosbags`` (a ROS-free bag reader), so every recorded
frame comes back, in order, the same on every read; librealsense's own playback runs in real time
on a thread and drops or re-pairs frames (data/README.md). Layout used:

- ``/device_0/sensor_S/Depth_0/image/data`` and ``.../Color_0/image/data``: sensor_msgs/Image;
  ``header.seq`` is the frame number, ``header.stamp`` the frame's timestamp;
- ``.../info/camera_info``: each stream's intrinsics and lens distortion;
- ``.../tf/N``: each stream's extrinsics from a shared reference stream (p_stream = R p_ref + t);
- ``/device_0/sensor_S/option/Depth_Units/value``: metres per depth unit.

Colour is registered into the depth camera: each depth pixel's 3D point is projected into the colour
image and colour is sampled there, so the frame uses the depth camera's intrinsics and its depth is
exactly what the sensor measured.
"""

from __future__ import annotations

import re
import struct
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from ..errors import OmslamError
from .folders import stamped_poses
from .frame import FrameRecord, Sequence, Source
from .intrinsics import check_intrinsics

if TYPE_CHECKING:  # imported where a bag is opened: most runs never read one
    from rosbags.rosbag1 import Reader

STREAM_TOPIC = re.compile(r"^/device_\d+/sensor_(\d+)/(Depth|Color)_(\d+)/(.+)$")
DEPTH_UNITS_TOPIC = re.compile(r"^/device_\d+/sensor_(\d+)/option/Depth[ _]Units/value$")
LIBREALSENSE_DEPTH_UNIT = 0.001  # metres per unit when a bag does not record the option (D400 default)
COLOR_ENCODINGS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}  # channels
DEPTH_ENCODINGS = ("mono16", "16uc1", "z16")
# librealsense's distortion models, as its camera_info writes them (lower case, spaces as _).
NO_DISTORTION = ("none", "")
DISTORTION_MODELS = ("brown_conrady", "plumb_bob", "modified_brown_conrady", "inverse_brown_conrady")


@dataclass(frozen=True)
class StreamCamera:
    """One stream's camera: K [3 x 3], (w, h), distortion model and its 5 coefficients, and the
    extrinsics from the bag's reference stream to this one (R [3 x 3], t [3], metres)."""

    K: np.ndarray
    size: tuple[int, int]
    model: str
    coeffs: np.ndarray
    R: np.ndarray
    t: np.ndarray

    @property
    def distorted(self) -> bool:
        return self.model not in NO_DISTORTION and bool(np.any(self.coeffs != 0))


@dataclass(frozen=True)
class ImageMessage:
    """Where an image is in the bag (its connection and record time, ns) and what its header says."""

    connection: int
    bag_time: int
    seq: int
    stamp: float


def parse_image(raw: bytes, where: str) -> tuple[int, int, str, int, memoryview]:
    """The fields of a ROS 1 sensor_msgs/Image: (height, width, encoding, step, data).
    librealsense appends bytes after the data, so the length is checked from below only."""
    try:
        n_frame = struct.unpack_from("<I", raw, 12)[0]  # after the header's seq and stamp
        o = 16 + n_frame
        height, width, n_enc = struct.unpack_from("<III", raw, o)
        o += 12
        encoding = bytes(raw[o : o + n_enc]).decode("ascii").lower()
        o += n_enc + 1  # is_bigendian: librealsense writes little-endian
        step, n_data = struct.unpack_from("<II", raw, o)
        o += 8
    except (struct.error, UnicodeDecodeError):
        raise OmslamError(where, "image message is truncated or not a sensor_msgs/Image") from None
    if n_data < height * step or len(raw) < o + n_data:
        raise OmslamError(where, f"image message holds {len(raw) - o} bytes, its header says {height} x {step}")
    return height, width, encoding, step, memoryview(raw)[o : o + height * step]


def image_stamp(raw: bytes) -> tuple[int, float]:
    """(header.seq, header.stamp in seconds) of a ROS 1 message that starts with a Header."""
    seq, sec, nsec = struct.unpack_from("<III", raw, 0)
    return seq, sec + nsec * 1e-9


def decode_depth(raw: bytes, units_per_metre: float, where: str) -> np.ndarray:
    h, w, encoding, step, data = parse_image(raw, where)
    if encoding not in DEPTH_ENCODINGS:
        raise OmslamError(where, f"depth encoding {encoding!r} is not 16-bit depth ({', '.join(DEPTH_ENCODINGS)})")
    img = np.frombuffer(data, np.uint8).reshape(h, step)[:, : 2 * w].copy().view("<u2")
    return (img.astype(np.float32) / np.float32(units_per_metre)).astype(np.float32)


def decode_color(raw: bytes, where: str) -> np.ndarray:
    """[H x W x 3] uint8 RGB."""
    h, w, encoding, step, data = parse_image(raw, where)
    if encoding == "mono8":
        img = np.frombuffer(data, np.uint8).reshape(h, step)[:, :w]
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_GRAY2RGB)
    if encoding not in COLOR_ENCODINGS:
        known = ", ".join(COLOR_ENCODINGS)
        raise OmslamError(where, f"colour encoding {encoding!r} is not one omslam reads ({known}, mono8)")
    channels = COLOR_ENCODINGS[encoding]
    img = np.frombuffer(data, np.uint8).reshape(h, step)[:, : channels * w].reshape(h, w, channels)
    if encoding.startswith("rgb"):
        return np.ascontiguousarray(img[..., :3])
    return np.ascontiguousarray(img[..., 2::-1])


def brown_conrady(x: np.ndarray, y: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Brown-Conrady on normalized coordinates, coefficients k1 k2 p1 p2 k3: OpenCV's forward lens
    model, and librealsense's deprojection for inverse Brown-Conrady coefficients."""
    r2 = x * x + y * y
    f = 1 + k[0] * r2 + k[1] * r2 * r2 + k[4] * r2**3
    return x * f + 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x), y * f + 2 * k[3] * x * y + k[2] * (r2 + 2 * y * y)


def distort(x: np.ndarray, y: np.ndarray, model: str, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalized image coordinates of undistorted rays (x, y) moved where the lens images them,
    for librealsense's models (its doc/projection.md)."""
    if model in NO_DISTORTION or not np.any(k):
        return x, y
    if model in ("brown_conrady", "plumb_bob"):
        return brown_conrady(x, y, k)
    if model == "modified_brown_conrady":  # tangential terms on the radially scaled coordinates
        r2 = x * x + y * y
        f = 1 + k[0] * r2 + k[1] * r2 * r2 + k[4] * r2**3
        xs, ys = x * f, y * f
        return xs + 2 * k[2] * xs * ys + k[3] * (r2 + 2 * xs * xs), ys + 2 * k[3] * xs * ys + k[2] * (r2 + 2 * ys * ys)
    if model == "inverse_brown_conrady":  # the coefficients undistort: invert them by fixed-point steps
        xd, yd = x.copy(), y.copy()
        for _ in range(20):
            bx, by = brown_conrady(xd, yd, k)
            xd, yd = xd + (x - bx), yd + (y - by)
        return xd, yd
    raise ValueError(f"unknown distortion model {model!r}")


def depth_to_color(depth_cam: StreamCamera, color_cam: StreamCamera) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) taking depth-camera points into the colour camera: p_c = R p_d + t."""
    R = color_cam.R @ depth_cam.R.T
    return R, color_cam.t - R @ depth_cam.t


def color_in_depth_frame(
    color: np.ndarray, depth: np.ndarray, depth_cam: StreamCamera, color_cam: StreamCamera
) -> tuple[np.ndarray, np.ndarray]:
    """Colour resampled at each depth pixel: the pixel's 3D point projected into the colour image;
    and [H x W] bool, the pixels the colour camera sees (elsewhere colour is black). A pixel without
    a depth reading has no 3D point; it takes the colour seen at the frame's median depth, so that it
    looks right (the baseline is a few centimetres) though nothing uses it in 3D."""
    h, w = depth.shape
    valid = depth > 0
    fill = float(np.median(depth[valid])) if valid.any() else 1.0
    z = np.where(valid, depth, fill).astype(np.float64)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    Kd = depth_cam.K
    P = np.stack([(u - Kd[0, 2]) / Kd[0, 0] * z, (v - Kd[1, 2]) / Kd[1, 1] * z, z], -1)
    R, t = depth_to_color(depth_cam, color_cam)
    Q = P @ R.T + t
    zc = np.maximum(Q[..., 2], 1e-6)
    x, y = distort(Q[..., 0] / zc, Q[..., 1] / zc, color_cam.model, color_cam.coeffs)
    Kc = color_cam.K
    map_x = (x * Kc[0, 0] + Kc[0, 2]).astype(np.float32)
    map_y = (y * Kc[1, 1] + Kc[1, 2]).astype(np.float32)
    ch, cw = color.shape[:2]
    seen = (Q[..., 2] > 1e-6) & (map_x >= 0) & (map_x <= cw - 1) & (map_y >= 0) & (map_y <= ch - 1)
    out = cv2.remap(color, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    out[~seen] = 0
    return out, seen


def _same_camera(a: StreamCamera, b: StreamCamera) -> bool:
    R, t = depth_to_color(a, b)
    return (
        a.size == b.size
        and np.allclose(a.K, b.K)
        and not a.distorted
        and not b.distorted
        and np.allclose(R, np.eye(3), atol=1e-9)
        and np.allclose(t, 0, atol=1e-9)
    )


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class BagFrames:
    """Reads single image messages from a bag on demand; one open reader, shared under a lock."""

    def __init__(self, path: Path):
        self.path = path
        self._reader: Reader | None = None
        self._lock = threading.Lock()

    def raw(self, msg: ImageMessage) -> bytes:
        with self._lock:
            if self._reader is None:
                self._reader = _open_reader(self.path)
            conns = [c for c in self._reader.connections if c.id == msg.connection]
            for _, _, raw in self._reader.messages(conns, start=msg.bag_time, stop=msg.bag_time + 1):
                if image_stamp(raw)[0] == msg.seq:
                    return raw
        raise OmslamError(self.path, f"frame {msg.seq} is gone from the bag (was it rewritten while open?)")


def _open_reader(path: Path) -> Reader:
    from rosbags.rosbag1 import Reader, ReaderError

    reader = Reader(path)
    try:
        reader.open()
    except (ReaderError, OSError, ValueError) as e:
        hint = "; a recording cut off before it was closed has no index" if "index" in str(e).lower() else ""
        raise OmslamError(path, f"not a readable ROS 1 bag ({e}){hint}") from None
    return reader


@dataclass(frozen=True)
class BagContents:
    depth: StreamCamera
    color: StreamCamera
    depth_images: list[ImageMessage]
    color_images: list[ImageMessage]
    depth_unit: float | None  # metres per unit, None where the bag does not say
    fps: float | None  # the depth stream's nominal rate


def read_bag_index(path: Path) -> BagContents:
    """Cameras, options and the header of every image message (one pass over the bag)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    reader = _open_reader(path)
    try:
        streams: dict[str, dict] = {"Depth": {}, "Color": {}}
        images: dict[str, list[ImageMessage]] = {"Depth": [], "Color": []}
        depth_units: dict[str, float] = {}
        wanted = []
        for c in reader.connections:
            m = STREAM_TOPIC.match(c.topic)
            if m and m.group(3) == "0":
                wanted.append(c)
            elif DEPTH_UNITS_TOPIC.match(c.topic):
                wanted.append(c)
        for c, bag_time, raw in reader.messages(wanted):
            u = DEPTH_UNITS_TOPIC.match(c.topic)
            if u:
                # stored as float32: its shortest decimal is the unit the recording was set to
                option: Any = store.deserialize_ros1(raw, c.msgtype)
                depth_units[u.group(1)] = float(str(np.float32(option.data)))
                continue
            m = STREAM_TOPIC.match(c.topic)
            assert m is not None
            sensor, kind, rest = m.group(1), m.group(2), m.group(4)
            info = streams[kind]
            info.setdefault("sensor", sensor)
            if rest == "image/data":
                images[kind].append(ImageMessage(c.id, bag_time, *image_stamp(raw)))
            elif rest == "info/camera_info":
                info["camera_info"] = store.deserialize_ros1(raw, c.msgtype)
            elif rest.startswith("tf/"):
                info["tf"] = store.deserialize_ros1(raw, c.msgtype)
            elif rest == "info" and c.msgtype == "realsense_msgs/msg/StreamInfo":
                info["fps"] = struct.unpack_from("<I", raw, 0)[0]
    except OmslamError:
        raise
    except Exception as e:  # rosbags raises several types for damaged chunks and records
        raise OmslamError(path, f"cannot read the bag ({type(e).__name__}: {e})") from None
    finally:
        reader.close()
    for kind, what in (("Depth", "depth"), ("Color", "colour")):
        if not images[kind]:
            raise OmslamError(path, f"no {what} stream in the bag (no /device_0/sensor_N/{kind}_0/image/data messages)")
        if "camera_info" not in streams[kind]:
            raise OmslamError(path, f"the {what} stream has no camera_info (intrinsics) in the bag")
    return BagContents(
        _camera(streams["Depth"], path, "depth"),
        _camera(streams["Color"], path, "colour"),
        images["Depth"],
        images["Color"],
        depth_units.get(streams["Depth"]["sensor"]),
        float(streams["Depth"]["fps"]) if streams["Depth"].get("fps") else None,
    )


def _camera(info: dict, path: Path, what: str) -> StreamCamera:
    ci = info["camera_info"]
    K = check_intrinsics(np.asarray(ci.K, float).reshape(3, 3), f"{path} ({what} camera_info)")
    model = str(ci.distortion_model).strip().lower().replace(" ", "_")
    coeffs = np.zeros(5)
    coeffs[: min(5, len(ci.D))] = np.asarray(ci.D, float)[:5]
    if model not in NO_DISTORTION + DISTORTION_MODELS and np.any(coeffs):
        raise OmslamError(path, f"the {what} stream's lens model {ci.distortion_model!r} is not one omslam reads")
    if "tf" in info:
        tf = info["tf"]
        q = tf.rotation
        R, t = quaternion_matrix(q.x, q.y, q.z, q.w), np.array([tf.translation.x, tf.translation.y, tf.translation.z])
    else:
        R, t = np.eye(3), np.zeros(3)
    return StreamCamera(K, (int(ci.width), int(ci.height)), model, coeffs, R, t)


def pair_by_stamp(
    depth: list[ImageMessage], color: list[ImageMessage], tolerance: float
) -> list[tuple[ImageMessage, ImageMessage]]:
    """Each depth image with the colour image nearest in time, if within ``tolerance`` seconds."""
    stamps = np.array([m.stamp for m in color])
    order = np.argsort(stamps, kind="stable")
    sorted_stamps = stamps[order]
    pairs = []
    for d in depth:
        i = int(np.searchsorted(sorted_stamps, d.stamp))
        near = [j for j in (i - 1, i) if 0 <= j < len(order)]
        j = min(near, key=lambda j: abs(sorted_stamps[j] - d.stamp))
        if abs(sorted_stamps[j] - d.stamp) <= tolerance:
            pairs.append((d, color[int(order[j])]))
    return pairs


def open_realsense_bag(
    path: Path, K: np.ndarray | None = None, depth_scale: float | None = None, poses_file: Path | None = None
) -> Sequence:
    """A RealSense ``.bag``: frames are the depth images paired with the colour image nearest in
    time (within half a frame); ``K`` overrides the depth camera's intrinsics, ``depth_scale`` (units
    per metre) the recorded depth unit, ``poses_file`` (TUM, matched by stamp) gives ground truth."""
    bag = read_bag_index(path)
    if bag.depth.distorted:
        raise OmslamError(path, f"the depth stream has lens distortion ({bag.depth.model}): omslam needs it rectified")
    if depth_scale is not None:
        scale, s_from = depth_scale, "--depth-scale"
    elif bag.depth_unit:
        scale, s_from = 1.0 / bag.depth_unit, f"{path} (Depth Units option)"
    else:
        scale = 1.0 / LIBREALSENSE_DEPTH_UNIT
        s_from = f"librealsense's default {LIBREALSENSE_DEPTH_UNIT:g} m (the bag does not record Depth Units)"
    rate = bag.fps or 30.0
    pairs = pair_by_stamp(bag.depth_images, bag.color_images, 0.5 / rate)
    if not pairs:
        raise OmslamError(path, "no depth image has a colour image within half a frame of it")
    depth_cam = bag.depth if K is None else replace(bag.depth, K=K)
    register = not _same_camera(depth_cam, bag.color)
    frames = BagFrames(path)

    def load(rec: FrameRecord):
        d_msg, c_msg = pairs[rec.index]
        depth = decode_depth(frames.raw(d_msg), scale, f"{path} (depth frame {d_msg.seq})")
        color = decode_color(frames.raw(c_msg), f"{path} (colour frame {c_msg.seq})")
        if register:
            color, seen = color_in_depth_frame(color, depth, depth_cam, bag.color)
            # A point without colour would leave the same black border in every frame, and keypoints
            # along it would match at the same pixels whatever the motion: such points are dropped.
            depth[~seen] = 0.0
        elif color.shape[:2] != depth.shape:
            color = cv2.resize(color, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        return color, depth

    stamps = [d.stamp for d, _ in pairs]
    poses = stamped_poses(poses_file, stamps) if poses_file is not None else [None] * len(pairs)
    records = [FrameRecord(k, d.stamp, str(d.seq), poses[k]) for k, (d, _) in enumerate(pairs)]
    paired_colour = {c.seq for _, c in pairs}
    source = Source(
        "realsense",
        "--intrinsics" if K is not None else f"{path} (depth stream's camera_info)",
        s_from,
        f"{path} (frame timestamps)",
        color_only=sum(c.seq not in paired_colour for c in bag.color_images),
        depth_only=len(bag.depth_images) - len(pairs),
        color_size=bag.color.size,
        depth_size=bag.depth.size,
        separate_intrinsics=True,
        poses_file=None if poses_file is None else str(poses_file),
    )
    gt = None if poses_file is None else str(poses_file)
    return Sequence(
        path.stem, str(path), depth_cam.K, records, load, "realsense", scale, gt, source, lambda rec: (path,)
    )
