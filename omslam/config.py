"""Typed configuration with the paper's presets; saved next to every run's output as YAML."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .errors import OmslamError


@dataclass
class FeatureConfig:
    extractor: str = "aliked"  # aliked | disk | sift
    max_keypoints: int = 1024

    def extractor_conf(self) -> dict:
        from .features.extract import EXTRACTORS

        if self.extractor not in EXTRACTORS:
            raise OmslamError("--matcher", f"unknown matcher {self.extractor!r}; choose aliked, disk or sift")
        return dict(EXTRACTORS[self.extractor], max_keypoints=self.max_keypoints)

    def key(self) -> str:
        """Short hash of what determines a frame's features (the cache key)."""
        blob = json.dumps(self.extractor_conf(), sort_keys=True).encode()
        return f"{self.extractor}-{hashlib.sha1(blob).hexdigest()[:8]}"


@dataclass
class RegistrationConfig:
    use_keypoints: bool = True  # False: objects only (ablation)
    kabsch_pair: float = 0.20  # m, Kabsch threshold for isolated pairs (omslam pairs)
    kabsch_odometry: float = 0.30  # m, consecutive frames of a sequence
    kabsch_loop: float = 0.15  # m, loop-closure candidates
    min_inliers: int = 5
    degenerate_ratio: float = 100.0  # covariance eigenvalue ratio above which matches are collinear
    min_spread: float = 0.05  # m, matches must span at least this
    gn_iterations: int = 30
    gn_rotation: str = "euler"  # euler (the paper's) | lie
    gn_reject: tuple = (0.15, 0.10, 0.05)  # m, residuals above each are removed in turn while optimizing
    icp: bool = True
    icp_voxel: float = 0.03
    icp_normal_radius: float = 0.06
    icp_normal_nn: int = 30
    icp_max_correspondence: float = 0.05
    icp_min_fitness: float = 0.3  # below this the ICP result is not trusted over Gauss-Newton
    icp_max_shift_m: float = 0.10  # ICP may move the keypoint pose by at most this ...
    icp_max_shift_deg: float = 5.0  # ... and this, else it slid to a wrong minimum
    icp_keypoint_noise: float = 0.005  # m, floor of the keypoint noise in ICP's agreement test
    max_depth: float = 4.0  # m, depth beyond this is ignored for ICP and keypoints
    max_free_space_violation: float = 0.15  # a pose putting more of a frame in the other's free space fails
    # The object term (ObjectMatch section 3-4).
    object_weight: float = 0.01  # residual weight (keypoints: 1)
    object_threshold_pair: float = 0.05  # embedding distance for a match, isolated pairs
    object_threshold_loop: float = 0.04  # ... loop closures in sequences
    object_max_scale_ratio: float = 1.5
    object_procrustes: float = 0.20  # m, intra-frame Procrustes filter
    object_min_points: int = 15
    object_use_symmetric: bool = False  # symmetric objects are ambiguous: excluded by default
    object_top_k: int = 1
    object_init: str = "procrustes"  # procrustes (from the per-frame fit) | zero (the release)


@dataclass
class GraphConfig:
    odometry_uncertain_above: float = 0.40  # m: longer consecutive edges are treated as loop closures
    loop_certain_below: float = 0.045  # m: shorter loop closures are treated as certain
    loop_filters: bool = False  # the paper's translation and object filters (on for ScanNet)
    object_max_depth: float = 2.15  # m: an object loop closure needs its object nearer in one frame
    object_min_extent: float = 0.05  # m: optimized object scales below this reject the edge
    loop_near_frames: int = 20
    loop_near_max_translation: float = 0.6
    loop_far_max_translation: float = 1.5
    robust: str = "gnc"  # gnc (TLS, odometry known inliers) | cauchy | huber | none
    max_all_pairs: int = 300  # register every pair while the count stays below this
    candidates_per_frame: int = 6  # beyond that budget: loop candidates per frame
    min_loop_fitness: float = 0.3  # ICP fitness a loop closure needs (0 disables)
    # A loop closure may disagree with the odometry chain only by what the chain's drift explains:
    # base + drift x (path length, accumulated turn) between the two frames.
    chain_check: bool = True
    chain_base_m: float = 0.15
    chain_base_deg: float = 10.0
    chain_drift: float = 0.15
    information_scale: float = 1.0
    bridge_gap: int = 2  # a failed odometry pair is bridged by trying frames up to this far ahead


@dataclass
class ObjectSourceConfig:
    source: str = "none"  # none | gt (omslam synth truth, or Scan2CAD with scan2cad set) | network
    scan2cad: str | None = None  # full_annotations.json
    noc_noise: float = 0.0  # perturbation knobs, to emulate an imperfect network
    scale_error: float = 0.0
    wrong_id_rate: float = 0.0
    seed: int = 0
    noc_weights: str | None = None  # --objects network: model_sym.pth or an omslam NOC checkpoint
    id_weights: str | None = None  # the all_5/ folder or an omslam identification checkpoint
    device: str = "auto"  # auto | cpu | cuda
    trust_checkpoint: bool = False  # allow checkpoints that need arbitrary code to unpickle
    partial_load: bool = False  # accept checkpoints with missing / unexpected / mis-shaped tensors

    def perturbation(self) -> dict:
        return {"noc_noise": self.noc_noise, "scale_error": self.scale_error, "wrong_id_rate": self.wrong_id_rate,
                "seed": self.seed}


@dataclass
class RunConfig:
    preset: str = "tum"
    stride: int = 30
    start: int = 0
    end: int | None = None
    max_frames: int | None = None
    features: FeatureConfig = field(default_factory=FeatureConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    objects: ObjectSourceConfig = field(default_factory=ObjectSourceConfig)
    mesh: bool = True

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def preset(name: str) -> RunConfig:
    """The paper's settings: TUM at 1 Hz (every 30th frame), ScanNet at 1.5 Hz (every 20th)."""
    if name == "tum":
        return RunConfig(preset="tum", stride=30)
    if name == "scannet":
        return RunConfig(preset="scannet", stride=20,
                         graph=GraphConfig(odometry_uncertain_above=0.50, loop_filters=True))
    raise OmslamError("--preset", f"unknown preset {name!r}; choose tum or scannet")


PRESETS = ("tum", "scannet")


def _merge(obj, updates: dict, where: str):
    for key, value in updates.items():
        if not hasattr(obj, key):
            raise OmslamError(where, f"unknown setting {key!r}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise OmslamError(where, f"setting {key!r} must be a mapping")
            _merge(current, value, where)
        else:
            setattr(obj, key, value)
    return obj


def apply_overrides(conf: RunConfig, updates: dict[str, Any], where: str = "config") -> RunConfig:
    return _merge(conf, updates, where)


def load_config_file(path: str | Path, base: RunConfig | None = None) -> RunConfig:
    path = Path(path)
    if not path.is_file():
        raise OmslamError(path, "config file is missing")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise OmslamError(path, f"not valid YAML ({exc.__class__.__name__})") from None
    if not isinstance(data, dict):
        raise OmslamError(path, "config must be a mapping")
    conf = base or preset(data.get("preset", "tum"))
    return apply_overrides(conf, data, str(path))


def dump_config(conf: RunConfig) -> str:
    return yaml.safe_dump(conf.to_dict(), sort_keys=False)
