"""Object observations predicted by the two networks, cached per frame.

``NetworkObjects`` is an object source (like ``sources.SynthTruth``): called with a frame it
returns ``ObjectObservation`` with the predicted class, score, mask, 32 x 32 NOC grid, scale,
symmetry and embedding. Predictions are cached as one ``.npz`` per frame under
``<cache>/<key>/`` where the key hashes both checkpoints, the inference settings and the data's
folder and depth unit, so a rerun with the same weights on the same data reads them back, and
other weights or other data (whose frames may have the same names) never see them.

Cache file (arrays over the N detections): classes [N], scores [N], boxes [N x 4], masks
[N x H x W] (bit-packed), noc [N x 32 x 32 x 3], uv [N x 32 x 32 x 2], scales [N x 3],
symmetry [N], embeddings [N x D].
"""

from __future__ import annotations

import hashlib
import json
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch

from ..data.frame import Frame, Sequence
from ..data.stamps import empty_if_rewritten
from ..errors import CacheWarning, ConfigError, OmslamError
from ..io import atomic_path
from .checkpoints import GET_WEIGHTS, load_id, load_noc
from .classes import CLASSES, SYMMETRIES
from .idnet import crops
from .observation import ObjectObservation
from .preprocess import noc_inputs, resize_frame


def pick_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("objects.device", "CUDA was asked for but torch sees no GPU")
    return torch.device(name)


# Digests already computed in this process, by the files' identity and stamps: a file written
# again, in place or by a rename onto it, has another modification or change time or inode. It is
# stricter than ``Sequence.file_stamps`` (size and modification time), whose record stays on disk
# beside a cache that may be copied elsewhere, where inodes and change times are new; this one
# lives only as long as the process.
_DIGESTS: dict[tuple, str] = {}


def file_digest(path: Path) -> str:
    """The SHA-1 (16 hex digits) of a file, or of a folder's files in name order. The same files
    unchanged in one process are read once (the tests' networks were hashed 26 times, 3.5 s)."""
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    stamp = tuple(
        (str(f.resolve()), s.st_dev, s.st_ino, s.st_size, s.st_mtime_ns, s.st_ctime_ns)
        for f, s in ((f, f.stat()) for f in files)
    )
    if stamp in _DIGESTS:
        return _DIGESTS[stamp]
    h = hashlib.sha1()
    for f in files:
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 22), b""):
                h.update(chunk)
    _DIGESTS[stamp] = digest = h.hexdigest()[:16]
    return digest


class NetworkObjects:
    is_network = True  # the pipeline predicts every keyframe in batches before registration

    def __init__(
        self,
        noc_weights: str | Path | None,
        id_weights: str | Path | None,
        cache: str | Path | None = None,
        device: str = "auto",
        trust: bool = False,
        partial: bool = False,
        batch: int = 4,
        data: Sequence | None = None,
    ):
        if not noc_weights or not id_weights:
            missing = "objects.noc_weights" if not noc_weights else "objects.id_weights"
            raise ConfigError(missing, f"the network object source needs both networks' weights; {GET_WEIGHTS}")
        self.noc_path, self.id_path = Path(noc_weights), Path(id_weights)
        for p in (self.noc_path, self.id_path):
            if not p.exists():
                raise OmslamError(p, f"weights not found; {GET_WEIGHTS}")
        self.device = pick_device(device)
        self.noc_net, self.noc_report = load_noc(self.noc_path, trust, partial)
        self.id_net, self.id_report = load_id(self.id_path, trust, partial)
        self.noc_net.to(self.device)
        self.id_net.to(self.device)
        self.batch = batch
        key = json.dumps(
            {
                "noc": file_digest(self.noc_path),
                "id": file_digest(self.id_path),
                "noc_conf": self.noc_net.conf.to_dict(),
                "id_conf": self.id_net.conf.to_dict(),
                # the frames' folder (other data can have the same frame names) and depth unit
                # (the networks read depth in metres)
                "data": None if data is None else [str(Path(data.root).resolve()), float(data.depth_scale)],
            },
            sort_keys=True,
        )
        self.key = hashlib.sha1(key.encode()).hexdigest()[:12]
        self.cache = None if cache is None else Path(cache) / self.key
        if self.cache is not None and data is not None:  # predictions are named by frame too
            empty_if_rewritten(self.cache, data)

    # ------------------------------------------------------------------------------ prediction
    @torch.no_grad()
    def predict(self, frames: list[Frame]) -> list[dict]:
        """Raw predictions (numpy arrays, see the module docstring) of a batch of frames."""
        scale = self.noc_net.conf.input_scale
        inputs = [
            {m: t.to(self.device) for m, t in noc_inputs(*resize_frame(f.color, f.depth, scale)).items()}
            for f in frames
        ]
        dets = self.noc_net(inputs, full_sizes=[f.depth.shape for f in frames])
        out = []
        for f, d in zip(frames, dets):
            n = len(d["boxes"])
            rec = {
                "classes": d["classes"].cpu().numpy().astype(np.int64),
                "scores": d["scores"].cpu().numpy(),
                "boxes": d["boxes"].cpu().numpy(),
                "masks": d["masks"].cpu().numpy(),
                "noc": d["noc"].permute(0, 2, 3, 1).cpu().numpy(),
                "uv": d["pixel_grid"].permute(0, 2, 3, 1).cpu().numpy(),
                "scales": d["scales"].cpu().numpy(),
                "symmetry": d["symmetry"].cpu().numpy().astype(np.int64),
            }
            if n:
                rgb, dep, msk = crops(self.id_net.conf, f.color, f.depth, rec["boxes"], rec["masks"])
                rec["embeddings"] = (
                    self.id_net(rgb.to(self.device), dep.to(self.device), msk.to(self.device)).cpu().numpy()
                )
            else:
                rec["embeddings"] = np.zeros((0, self.id_net.conf.embedding_dim), np.float32)
            out.append(rec)
        return out

    def _path(self, name: str) -> Path | None:
        return None if self.cache is None else self.cache / f"{name}.npz"

    def has(self, name: str) -> bool:
        p = self._path(name)
        return p is not None and p.is_file()

    def cached(self, name: str) -> dict | None:
        """The frame's cached predictions, or None where there are none or the entry does not load
        (then with a warning, and the entry is removed: ``records`` predicts the frame again)."""
        p = self._path(name)
        if p is None or not p.is_file():
            return None
        try:
            with np.load(p) as z:
                rec = {k: z[k] for k in z.files}
            shape = tuple(rec.pop("mask_shape"))
            rec["masks"] = (
                np.unpackbits(rec["masks"], count=int(np.prod(shape)) if shape[0] else 0).reshape(shape).astype(bool)
            )
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            warnings.warn(f"{p}: cache entry does not load; predicted again", CacheWarning, stacklevel=2)
            p.unlink(missing_ok=True)
            return None
        return rec

    def store(self, name: str, rec: dict) -> None:
        p = self._path(name)
        if p is None:
            return
        p.parent.mkdir(parents=True, exist_ok=True)
        packed = dict(rec, masks=np.packbits(rec["masks"].ravel()), mask_shape=np.array(rec["masks"].shape))
        with atomic_path(p, durable=False) as tmp:  # checked when read (``cached``)
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **packed)

    def records(self, frames: list[Frame], names: list[str]) -> list[dict]:
        """Predictions of the frames, from the cache where present, the rest run in one batch."""
        recs = [self.cached(n) for n in names]
        todo = [i for i, r in enumerate(recs) if r is None]
        for start in range(0, len(todo), self.batch):
            chunk = todo[start : start + self.batch]
            for i, rec in zip(chunk, self.predict([frames[i] for i in chunk])):
                self.store(names[i], rec)
                recs[i] = rec
        return [r for r in recs if r is not None]  # every frame has a record now

    def __call__(self, frame: Frame, name: str) -> list[ObjectObservation]:
        return observations(self.records([frame], [name])[0])


def observations(rec: dict) -> list[ObjectObservation]:
    out = []
    for k in range(len(rec["classes"])):
        c = int(rec["classes"][k])
        out.append(
            ObjectObservation(
                CLASSES[c],
                c,
                rec["masks"][k],
                None,
                np.abs(rec["scales"][k].astype(np.float64)),
                SYMMETRIES[int(rec["symmetry"][k])],
                embedding=rec["embeddings"][k].astype(np.float64),
                score=float(rec["scores"][k]),
                grid_uv=rec["uv"][k].reshape(-1, 2).astype(np.float64),
                grid_noc=rec["noc"][k].reshape(-1, 3).astype(np.float64),
            )
        )
    return out


def visualize(color: np.ndarray, rec: dict) -> np.ndarray:
    """RGB uint8 image: masks tinted per detection, boxes, class names and the NOC colours on the grid."""
    import cv2

    img = color.astype(np.float32).copy()
    palette = np.array(
        [
            [230, 25, 75],
            [60, 180, 75],
            [255, 225, 25],
            [0, 130, 200],
            [245, 130, 48],
            [145, 30, 180],
            [70, 240, 240],
            [240, 50, 230],
            [210, 245, 60],
        ],
        np.float32,
    )
    for k in range(len(rec["classes"])):
        m = rec["masks"][k]
        img[m] = 0.5 * img[m] + 0.5 * palette[int(rec["classes"][k]) % len(palette)]
    img = img.astype(np.uint8)
    h, w = img.shape[:2]
    for k in range(len(rec["classes"])):
        noc, uv = rec["noc"][k].reshape(-1, 3), rec["uv"][k].reshape(-1, 2)
        on = np.any(noc != 0, axis=1)
        u = np.clip(uv[on, 0].astype(int), 0, w - 1)
        v = np.clip(uv[on, 1].astype(int), 0, h - 1)
        img[v, u] = np.clip((noc[on] + 0.5) * 255, 0, 255).astype(np.uint8)
        x0, y0, x1, y1 = (int(round(x)) for x in rec["boxes"][k])
        colour = tuple(int(c) for c in palette[int(rec["classes"][k]) % len(palette)])
        cv2.rectangle(img, (x0, y0), (x1, y1), colour, 1)
        label = f"{CLASSES[int(rec['classes'][k])]} {rec['scores'][k]:.2f} {SYMMETRIES[int(rec['symmetry'][k])]}"
        cv2.putText(img, label, (x0 + 2, max(y0 + 12, 12)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return img
