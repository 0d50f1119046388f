"""On-disk caches that make a rerun skip finished work (and a killed run resume).

Features: ``<cache>/features/<feature key>/<frame name>.npz``.
Pairs: ``<cache>/pairs/<registration key>/<frame i>-<frame j>-<context>.json``.
Refinements: ``<cache>/refined/<digest of everything the refinement read>.npz``.
Keys hash the configuration that determines the content, so a changed setting never reuses
stale results. Files are written atomically: an interrupted write leaves no entry.
"""

from __future__ import annotations

import hashlib
import json
import warnings
import zipfile
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, fields, is_dataclass
from pathlib import Path

import numpy as np

from ..config import FeatureConfig, RegistrationConfig
from ..data.frame import Sequence
from ..data.stamps import empty_if_rewritten
from ..errors import CacheWarning
from ..features import Features, extract, feature_key, matcher_settings
from ..graph.dense import DenseCloud, sampled
from ..io import atomic_path, write_json
from ..registration.icp import frame_cloud
from ..registration.pairwise import FrameData, PairResult, prepare_frame, register_pair

# Bumped whenever what a cached PairResult holds changes (2: the overlap the pose predicts; 3: the
# keypoint matches behind the pose), so a cache written by an older omslam is never read as if it
# held the new fields.
PAIR_FORMAT = 3
# The same for a cached refinement (poses, keyframes and the Refinement's fields).
REFINED_FORMAT = 1


def data_cache(cache: Path, seq: Sequence) -> Path:
    """The folder under a cache shared by many sequences (``omslam pairs --cache``) for ``seq``'s
    entries: its folder's name and a digest of its full path, since entries are named by frame and
    frames of other data can have the same names; emptied where its frames changed on disk
    (``data.stamps``)."""
    root = Path(seq.root).resolve()
    folder = Path(cache) / f"{root.name}-{hashlib.sha1(str(root).encode()).hexdigest()[:8]}"
    empty_if_rewritten(folder, seq)
    return folder


def calibration_key(seq: Sequence) -> str:
    """What a pair result depends on in the data beyond its images: the intrinsics and depth unit
    (both can be set by the user: --intrinsics, --depth-scale)."""
    return json.dumps({"K": np.round(np.asarray(seq.K, float), 9).tolist(), "depth_units": float(seq.depth_scale)})


def registration_key(feat: FeatureConfig, reg: RegistrationConfig, extra: str = "", calibration: str = "") -> str:
    """What a pair result depends on: the features, the matcher's settings, every registration
    setting, the object source (``extra``), the data's calibration and the pair format."""
    key = {"f": feature_key(feat), "m": matcher_settings(feat), "r": asdict(reg), "x": extra, "v": PAIR_FORMAT}
    if calibration:
        key["c"] = calibration
    blob = json.dumps(key, sort_keys=True, default=str).encode()
    return hashlib.sha1(blob).hexdigest()[:12]


def object_source_key(conf, objects) -> str:
    """What the object observations of a run depend on: the source settings and, for networks, the
    weights' digest (paths alone could be overwritten with other weights)."""
    d = asdict(conf.objects)
    d.pop("device", None)
    if getattr(objects, "key", None):
        d["network_key"] = objects.key
    return json.dumps(d, sort_keys=True)


def predict_objects(objects, seq, progress=None, batch: int | None = None) -> None:
    """Run a network object source over every frame of ``seq`` in batches, filling its cache."""
    batch = batch or objects.batch
    task = progress.add_task("objects", total=len(seq)) if progress is not None else None
    todo = [k for k in range(len(seq)) if not objects.has(seq.records[k].name)]
    if progress is not None:
        progress.advance(task, len(seq) - len(todo))
    for start in range(0, len(todo), batch):
        ks = todo[start : start + batch]
        objects.records([seq[k] for k in ks], [seq.records[k].name for k in ks])
        if progress is not None:
            progress.advance(task, len(ks))


class FeatureStore:
    def __init__(self, root: Path | None, conf: FeatureConfig):
        self.conf = conf
        self.dir = None if root is None else Path(root) / "features" / feature_key(conf)

    def path(self, name: str) -> Path | None:
        return None if self.dir is None else self.dir / f"{name}.npz"

    def has(self, name: str) -> bool:
        p = self.path(name)
        return p is not None and p.is_file()

    def get(self, name: str, color: Callable[[], np.ndarray]) -> Features:
        """Cached features of frame ``name``; ``color()`` decodes the image only when needed."""
        p = self.path(name)
        if p is not None and p.is_file():
            try:
                with np.load(p) as d:
                    return Features.from_npz(d)
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
                warnings.warn(f"{p}: cache entry does not load; recomputed", CacheWarning, stacklevel=2)
        f = extract(color(), self.conf)
        if p is not None:
            with atomic_path(p, durable=False) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, **f.to_npz())
        return f


class PairStore:
    def __init__(self, root: Path | None, key: str):
        self.dir = None if root is None else Path(root) / "pairs" / key

    def path(self, a: str, b: str, context: str) -> Path | None:
        return None if self.dir is None else self.dir / f"{a}-{b}-{context}.json"

    def get(self, a: str, b: str, context: str) -> PairResult | None:
        p = self.path(a, b, context)
        if p is None or not p.is_file():
            return None
        try:
            return PairResult.from_dict(json.loads(p.read_text()))
        except (ValueError, TypeError, KeyError, AttributeError, UnicodeDecodeError):  # a truncated or foreign file
            warnings.warn(f"{p}: cache entry does not load; registered again", CacheWarning, stacklevel=2)
            return None

    def put(self, a: str, b: str, context: str, r: PairResult) -> None:
        p = self.path(a, b, context)
        if p is not None:
            write_json(p, r.to_dict(), durable=False)


def inputs_digest(*parts) -> str:
    """A digest of ``parts``: arrays (dtype, shape and bytes), numbers, strings, and the lists,
    tuples, dicts and dataclasses (their init fields) of them. Equal for equal values only: a float
    that differs in its last bit gives another digest."""
    h = hashlib.sha1()

    def feed(x) -> None:
        if isinstance(x, np.ndarray):
            h.update(f"array {x.dtype.str} {x.shape}:".encode())
            h.update(np.ascontiguousarray(x).tobytes())
        elif is_dataclass(x) and not isinstance(x, type):
            h.update(f"{type(x).__name__}(".encode())
            for f in fields(x):
                if f.init:
                    h.update(f"{f.name}=".encode())
                    feed(getattr(x, f.name))
            h.update(b")")
        elif isinstance(x, dict):
            h.update(f"dict {len(x)}:".encode())
            for k in sorted(x, key=repr):
                feed(k)
                feed(x[k])
        elif isinstance(x, (list, tuple)):
            h.update(f"{type(x).__name__} {len(x)}:".encode())
            for v in x:
                feed(v)
        elif x is None or isinstance(x, (bool, int, float, str, np.generic)):
            h.update(f"{type(x).__name__} {x!r};".encode())
        else:
            raise TypeError(f"inputs_digest: cannot digest a {type(x).__name__}")

    for part in parts:
        feed(part)
    return h.hexdigest()[:16]


class RefinementStore:
    """Refined poses by the digest of everything the refinement read (``inputs_digest``): a rerun
    whose pose graph, keypoint tracks, depths, dense samples and graph settings are the same reads
    the poses back instead of solving again (on 200 keyframes, a minute and more)."""

    def __init__(self, root: Path | None):
        self.dir = None if root is None else Path(root) / "refined"

    def path(self, key: str) -> Path | None:
        return None if self.dir is None else self.dir / f"{key}.npz"

    def get(self, key: str) -> tuple[np.ndarray, list[int], dict] | None:
        """(poses [M x 4 x 4], keyframes [M], the Refinement's fields) stored under ``key``, or None."""
        p = self.path(key)
        if p is None or not p.is_file():
            return None
        try:
            with np.load(p) as d:
                if int(d["format"]) != REFINED_FORMAT:
                    return None
                found = d["poses"].astype(float), [int(k) for k in d["frames"]], json.loads(str(d["stats"]))
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            warnings.warn(f"{p}: cache entry does not load; refined again", CacheWarning, stacklevel=2)
            return None
        return found

    def put(self, key: str, poses: np.ndarray, frames: list[int], stats: dict) -> None:
        p = self.path(key)
        if p is None:
            return
        with atomic_path(p, durable=False) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(
                    fh,
                    format=REFINED_FORMAT,
                    poses=np.asarray(poses, float),
                    frames=np.asarray(frames, int),
                    stats=json.dumps(stats),
                )


def _sample(cloud, count: int) -> DenseCloud:
    return sampled(np.asarray(cloud.points), np.asarray(cloud.normals), count)


class FrameProvider:
    """Frames of a sequence with their features and ICP clouds, decoded on demand and kept in a
    bounded LRU so memory stays flat over long sequences. With ``dense_points``, each frame's
    sample of that many points of its ICP cloud (``graph.dense.sampled``, for the refinement's
    dense term) outlives the frame: 0.07 MB a keyframe (with its k-d tree), where building the
    cloud again (the depth decoded, Open3D's normals) took 0.01-0.02 s a keyframe on TUM frames and
    0.13 s on synthetic ones (BENCHMARKS.md, sessions 19 and 20)."""

    def __init__(
        self,
        seq: Sequence,
        features: FeatureStore,
        reg: RegistrationConfig,
        capacity: int = 48,
        objects=None,
        dense_points: int = 0,
    ):
        self.seq, self.features, self.reg, self.capacity = seq, features, reg, capacity
        self.objects = objects  # an object source (omslam.objects.sources) or None
        self.dense_points = dense_points
        self._lru: OrderedDict[int, FrameData] = OrderedDict()
        self._samples: dict[int, DenseCloud] = {}

    def name(self, k: int) -> str:
        return self.seq.records[k].name

    def features_of(self, k: int) -> Features:
        rec = self.seq.records[k]
        if k in self._lru:
            return self._lru[k].features
        if self.features.has(rec.name):
            return self.features.get(rec.name, lambda: self.seq[k].color)
        return self[k].features

    def depth_of(self, k: int) -> np.ndarray:
        """Keyframe k's depth image, from the frame cache when it holds the frame (else decoded)."""
        return self._lru[k].frame.depth if k in self._lru else self.seq[k].depth

    def cloud_of(self, k: int, depth: np.ndarray | None = None):
        """Keyframe k's ICP cloud (open3d.geometry.PointCloud, with normals), from the frame cache
        when it holds the frame, else built as ``prepare_frame`` builds it, from ``depth`` where the
        caller has decoded it already (else decoded here)."""
        if k in self._lru:
            return self._lru[k].cloud
        r = self.reg
        depth = self.depth_of(k) if depth is None else depth
        return frame_cloud(depth, self.seq.K, r.icp_voxel, r.icp_normal_radius, r.icp_normal_nn, r.max_depth)

    def dense_sample(self, k: int, count: int, depth: np.ndarray | None = None) -> DenseCloud:
        """Keyframe k's sample of ``count`` points of its ICP cloud: the one kept when the frame was
        prepared (where ``count`` is ``dense_points``), else taken from ``cloud_of(k, depth)``."""
        if count == self.dense_points and k in self._samples:
            return self._samples[k]
        return _sample(self.cloud_of(k, depth), count)

    def __getitem__(self, k: int) -> FrameData:
        if k in self._lru:
            self._lru.move_to_end(k)
            return self._lru[k]
        frame = self.seq[k]
        name = self.seq.records[k].name
        obs = None if self.objects is None else self.objects(frame, name)
        fd = prepare_frame(frame, self.features.get(name, lambda: frame.color), self.reg, obs)
        self._lru[k] = fd
        if self.dense_points > 0 and k not in self._samples:
            self._samples[k] = _sample(fd.cloud, self.dense_points)
        if len(self._lru) > self.capacity:
            self._lru.popitem(last=False)
        return fd


def registered(
    frames: FrameProvider, pairs: PairStore, i: int, j: int, context: str, feat: FeatureConfig, reg: RegistrationConfig
) -> tuple[PairResult, bool]:
    """The pair result for keyframes (i, j), from the cache when present. Returns (result, was_cached)."""
    a, b = frames.name(i), frames.name(j)
    cached = pairs.get(a, b, context)
    if cached is not None:
        cached.i, cached.j = i, j
        return cached, True
    r = register_pair(frames[i], frames[j], feat, reg, context, i=i, j=j)
    pairs.put(a, b, context, r)
    return r, False
