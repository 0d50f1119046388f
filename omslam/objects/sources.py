"""Where object observations come from.

- ``SynthTruth``: ``omslam synth`` output (instance/, noc/, objects.json).
- ``Scan2CADTruth``: ScanNet frames with Scan2CAD alignments (full_annotations.json).
- ``Perturbed``: wraps a source and degrades it (NOC noise, scale error, wrong identities) to
  emulate an imperfect network.
- ``network.NetworkObjects``: the two networks (``source_for`` builds it for ``--objects network``).
All return, per frame, a list of ``ObjectObservation`` (not yet sampled).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from ..data.frame import Frame, Sequence
from ..errors import ConfigError, OmslamError
from ..geometry import depth_to_points, invert
from .classes import CLASSES
from .observation import ObjectObservation

SYMMETRY_FROM_SCAN2CAD = {
    "__SYM_NONE": "none",
    "__SYM_ROTATE_UP_2": "2-fold",
    "__SYM_ROTATE_UP_4": "4-fold",
    "__SYM_ROTATE_UP_INF": "infinite",
}
# ShapeNet synsets of ObjectMatch's 9 classes.
SHAPENET_CLASSES = {
    "02808440": "bathtub",
    "02818832": "bed",
    "02747177": "bin",
    "02871439": "bookcase",
    "02933112": "cabinet",
    "03001627": "chair",
    "03211117": "display",
    "04256520": "sofa",
    "04379243": "table",
}


class SynthTruth:
    def __init__(self, root: str | Path):
        self.root = Path(root)
        meta = self.root / "objects.json"
        if not meta.is_file() or not (self.root / "instance").is_dir():
            raise OmslamError(
                self.root, "no object ground truth here (objects.json, instance/, noc/ from omslam synth)"
            )
        self.objects = {o["id"]: o for o in json.loads(meta.read_text())["objects"]}

    def __call__(self, frame: Frame, name: str) -> list[ObjectObservation]:
        inst_path, noc_path = self.root / "instance" / f"{name}.png", self.root / "noc" / f"{name}.png"
        inst = cv2.imread(str(inst_path), cv2.IMREAD_UNCHANGED)
        noc16 = cv2.imread(str(noc_path), cv2.IMREAD_UNCHANGED)
        if inst is None or noc16 is None:
            raise OmslamError(inst_path if inst is None else noc_path, "missing or unreadable object annotation")
        noc = noc16[..., ::-1].astype(np.float64) / 65535.0 - 0.5
        out = []
        for oid in np.unique(inst):
            if oid == 0 or int(oid) not in self.objects:
                continue
            o = self.objects[int(oid)]
            out.append(
                ObjectObservation(
                    o["class"],
                    int(o["class_id"]),
                    inst == oid,
                    noc,
                    np.array(o["extent"]),
                    o["symmetry"],
                    instance=int(oid),
                )
            )
        return out


def _trs(trs: dict) -> np.ndarray:
    """T * R * S from a Scan2CAD ``trs`` entry (rotation quaternion w x y z)."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = trs["rotation"]
    M = np.eye(4)
    M[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix() @ np.diag(trs["scale"])
    M[:3, 3] = trs["translation"]
    return M


class Scan2CADTruth:
    """Objects of one ScanNet scan from Scan2CAD: a pixel belongs to a model when its back-projected
    point (camera -> scan by the frame pose -> CAD frame) lies inside the model's box; NOC is the CAD
    point relative to the box centre divided by the full box extent. The object scale is the full
    extent times the ``trs`` scale (Scan2CAD's
    annotation stores the CAD model's unit box and the scale separately; data/README.md)."""

    def __init__(self, annotations: str | Path, scan_id: str, margin: float = 0.0):
        path = Path(annotations)
        if not path.is_file():
            raise OmslamError(path, "Scan2CAD annotation file is missing")
        try:
            scans = json.loads(path.read_text())
        except json.JSONDecodeError:
            raise OmslamError(path, "not valid JSON") from None
        scan = next((s for s in scans if s.get("id_scan") == scan_id), None)
        if scan is None:
            raise OmslamError(path, f"no annotation for scan {scan_id}")
        Mscan = _trs(scan["trs"])
        self.models = []
        for k, m in enumerate(scan.get("aligned_models", []), start=1):
            cls = SHAPENET_CLASSES.get(str(m["catid_cad"]))
            if cls is None:
                continue
            cad_to_scan = invert(Mscan) @ _trs(m["trs"])
            half = np.array(m["bbox"], float)
            centre = np.array(m.get("center", [0, 0, 0]), float)
            extent = 2 * half * np.abs(np.array(m["trs"]["scale"], float))
            self.models.append(
                {
                    "id": k,
                    "class": cls,
                    "cad_to_scan": cad_to_scan,
                    "half": half * (1 + margin),
                    "centre": centre,
                    "box": 2 * half,
                    "extent": extent,
                    "symmetry": SYMMETRY_FROM_SCAN2CAD.get(m.get("sym", "__SYM_NONE"), "none"),
                }
            )

    def __call__(self, frame: Frame, name: str) -> list[ObjectObservation]:
        if frame.pose is None:
            return []
        h, w = frame.depth.shape
        v, u = np.mgrid[0:h, 0:w]
        z = frame.depth
        ok = z > 0
        p_cam = depth_to_points(frame.depth, frame.K)
        p_scan = p_cam @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        out, taken = [], np.zeros(ok.sum(), bool)
        for m in self.models:
            scan_to_cad = invert(m["cad_to_scan"])
            p_cad = p_scan @ scan_to_cad[:3, :3].T + scan_to_cad[:3, 3]
            inside = np.all(np.abs(p_cad - m["centre"]) <= m["half"], axis=1) & ~taken
            if inside.sum() < 15:
                continue
            taken |= inside
            mask = np.zeros((h, w), bool)
            mask[v[ok][inside], u[ok][inside]] = True
            noc = np.zeros((h, w, 3))
            noc[v[ok][inside], u[ok][inside]] = (p_cad[inside] - m["centre"]) / m["box"]
            out.append(
                ObjectObservation(
                    m["class"], CLASSES.index(m["class"]), mask, noc, m["extent"], m["symmetry"], instance=m["id"]
                )
            )
        return out


class Perturbed:
    """Degrades another source: Gaussian NOC noise (in NOC units), multiplicative scale error, and
    a rate of wrong identities (the instance id is swapped for another id of the same class or a
    fresh one), deterministic per frame name and seed."""

    def __init__(
        self, base, noc_noise: float = 0.0, scale_error: float = 0.0, wrong_id_rate: float = 0.0, seed: int = 0
    ):
        self.base, self.noc_noise, self.scale_error, self.wrong_id_rate, self.seed = (
            base,
            noc_noise,
            scale_error,
            wrong_id_rate,
            seed,
        )

    def __call__(self, frame: Frame, name: str) -> list[ObjectObservation]:
        import zlib

        rng = np.random.default_rng([self.seed, zlib.crc32(name.encode())])
        out = self.base(frame, name)
        for o in out:
            if self.noc_noise:
                o.noc = np.where(o.mask[..., None], o.noc + rng.normal(scale=self.noc_noise, size=o.noc.shape), o.noc)
            if self.scale_error:
                o.scale = o.scale * (1 + rng.normal(scale=self.scale_error, size=3))
            if self.wrong_id_rate and rng.random() < self.wrong_id_rate:
                o.instance = -int(rng.integers(1, 1_000_000))
        return out


OBJECT_SOURCES = ("none", "gt", "network")


def source_for(conf, seq: Sequence, cache: Path | None = None):
    """The object source an ``ObjectSourceConfig`` asks for: ``gt`` = synth truth, or Scan2CAD when
    ``scan2cad`` is given (optionally perturbed); ``network`` = the two networks, caching their
    predictions under ``cache``."""
    if conf.source == "none":
        return None
    if conf.source == "network":
        from .network import NetworkObjects

        return NetworkObjects(
            conf.noc_weights,
            conf.id_weights,
            cache,
            conf.device,
            conf.trust_checkpoint,
            conf.partial_load,
            data=seq,
        )
    if conf.source != "gt":
        raise ConfigError(
            "objects.source", f"object source {conf.source!r} is not available; choose {', '.join(OBJECT_SOURCES)}"
        )
    src: Scan2CADTruth | SynthTruth | Perturbed
    if conf.scan2cad is not None:
        src = Scan2CADTruth(conf.scan2cad, Path(seq.root).stem)
    else:
        src = SynthTruth(seq.root)
    perturb = conf.perturbation()
    if any(v for k, v in perturb.items() if k != "seed"):
        src = Perturbed(src, **perturb)
    return src
