"""Typed configuration with the paper's presets; saved next to every run's output as YAML."""

from __future__ import annotations

import dataclasses
import math
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from .errors import ConfigError, InputError
from .io import read_yaml

Extractor = Literal["aliked", "disk", "sift"]
Robust = Literal["gnc", "cauchy", "huber", "dcs", "none"]
Backend = Literal["gtsam", "open3d"]
DenseNoise = Literal["constant", "depth"]
RefineKernel = Literal["tukey", "huber"]
EdgeWeighting = Literal["inliers", "fixed"]
Rotation = Literal["euler", "lie"]
ObjectInit = Literal["procrustes", "zero"]
KabschRemoval = Literal["worst_first", "all_at_once"]
ObjectSource = Literal["none", "gt", "network"]
Device = Literal["auto", "cpu", "cuda"]
PresetName = Literal["tum", "scannet"]


@dataclass
class FeatureConfig:
    extractor: Extractor = "aliked"  # ALIKED or DISK (+ LightGlue), or SIFT (+ ratio test)
    max_keypoints: int = 1024  # per frame
    # LightGlue (aliked, disk): match confidence, and the adaptive depth/width pruning that halves CPU time.
    lightglue_filter_threshold: float = 0.1
    lightglue_depth_confidence: float = 0.95
    lightglue_width_confidence: float = 0.99
    # SIFT: Lowe's ratio and a mutual nearest-neighbour check.
    sift_ratio: float = 0.8
    sift_mutual: bool = True


@dataclass
class RegistrationConfig:
    use_keypoints: bool = True  # False: objects only (ablation)
    kabsch_pair: float = 0.20  # m, Kabsch threshold for isolated pairs (omslam pairs)
    kabsch_odometry: float = 0.30  # m, consecutive frames of a sequence
    kabsch_loop: float = 0.15  # m, loop-closure candidates
    min_inliers: int = 5
    # worst_first: a tenth of the violators go per refit (BundleFusion); all_at_once: every violator
    # (the ObjectMatch release). Measured on the same pairs in BENCHMARKS.md (2026-12-17, deviations).
    kabsch_removal: KabschRemoval = "worst_first"
    degenerate_ratio: float = 100.0  # covariance eigenvalue ratio above which matches are collinear
    min_spread: float = 0.05  # m, matches must span at least this
    gn_iterations: int = 30
    gn_rotation: Rotation = "euler"  # euler (the paper's) | lie
    gn_reject: tuple = (0.15, 0.10, 0.05)  # m, residuals above each are removed in turn while optimizing
    # m, then keypoint residuals only (object NOC residuals stay at gn_reject's last): matches a few
    # centimetres off bias the pose (BENCHMARKS.md, 2026-12-14: fr3_cabinet58 3.25 -> 2.48 cm).
    gn_reject_keypoints: tuple = (0.03, 0.02)
    # ... each applied only where it leaves this many matches: with fewer, dropping one moves the
    # pose more than the bias it removes (a 7-match pair went 3.8 -> 33 cm off at 6).
    gn_reject_keypoints_min: int = 15
    # m: object NOC residuals are never cut below this (0: every gn_reject step applies to them too).
    object_reject_floor: float = 0.0
    icp: bool = True
    icp_voxel: float = 0.03
    icp_normal_radius: float = 0.06
    icp_normal_nn: int = 30
    icp_max_correspondence: float = 0.05
    icp_min_fitness: float = 0.3  # below this the ICP result is not trusted over Gauss-Newton
    icp_min_correspondences: int = 50  # fewer: the edge's information comes from the keypoint inliers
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
    # procrustes: camera from Kabsch (or an object match), objects from their per-frame fit;
    # zero: everything at zero as the release (camera and objects at the identity, scales 1)
    object_init: ObjectInit = "procrustes"
    # With keypoints and objects both matched, the objects are also solved alone; their pose replaces
    # the joint one where the free-space check contradicts it by object_alone_margin (a fraction) less.
    object_alone_alternative: bool = True
    object_alone_margin: float = 0.05
    # Embedding thresholds tried in turn when keypoints give nothing (those above the context's own).
    object_threshold_widening: tuple = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0)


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
    backend: Backend = "gtsam"  # gtsam (robust as below) | open3d (global_optimization with line process, the paper's)
    robust: Robust = "gnc"  # gnc (TLS, certain edges known inliers) | cauchy | huber | dcs | none
    # backend open3d, the paper's settings (TUM; its ScanNet runs prefer loop closures at 1.0):
    open3d_max_correspondence_distance: float = 0.1
    open3d_edge_prune_threshold: float = 0.45  # a loop closure whose line-process weight ends below this is pruned
    open3d_loop_preference: float = 0.35
    cauchy_k: float = 1.0  # robust kernel widths, in whitened residual units
    huber_k: float = 1.345
    dcs_phi: float = 1.0
    gnc_min_weight: float = 0.5  # an uncertain edge GNC weighs below this is reported as rejected
    # An uncertain edge that the optimized poses miss by more than the chain base (widened for weak
    # edges, filters.edge_spread) is rejected and the back end runs again without it: a weak
    # edge's small information lets GNC keep it however far off it is. Off: on the 100-keyframe
    # walk 3.56 -> 1.97 cm and no wrong edge kept, but fr3_cabinet58 stride 1 2.56 -> 2.62 cm and
    # the 200-keyframe walk 4.44 -> 5.01 (BENCHMARKS.md, 2026-12-18, session 13). Measured again on
    # the wide-gap rows (session 23): on, the 100-keyframe walk keeps no wrong edge (a 5-inlier
    # bridge 34 cm / 19 deg off) but goes 0.55 -> 0.71 cm, the 200-keyframe walk 2.21 -> 2.50 cm
    # (3 -> 2 wrong edges); fr3_cabinet58 strides 1-3 gain 0.01-0.03 cm; the right edges it
    # rejects are 22-28 cm / 8-15 deg off.
    solution_check: bool = False
    edge_sigma_t: float = 0.05  # m, translation tolerance of an edge (of one with edge_inliers_ref inliers)
    # inliers: an edge's information grows with its inlier count, edge_sigma_t at edge_inliers_ref
    # (400 inliers weigh 4 times as much, 25 a quarter; the scale itself hardly matters, measured
    # at 50, 100 and 200); fixed: every edge edge_sigma_t, however many matches carry it.
    edge_weighting: EdgeWeighting = "inliers"
    edge_inliers_ref: int = 100
    edge_object_inliers: int = 20  # keypoint inliers one matched object counts as
    max_all_pairs: int = 300  # register every pair while the count stays below this
    candidates_per_frame: int = 6  # beyond that budget: loop candidates per frame
    # A keyframe stops trying loop candidates (most mutual nearest neighbours first) once this many
    # passed their own checks; 0 tries them all.
    loop_enough: int = 0
    # ICP fitness (points with a partner) is at most the overlap the pose predicts: a loop closure
    # needs fitness >= this fraction of that overlap (0 disables).
    min_fitness_ratio: float = 0.35
    # An edge whose pose puts more than this share of a frame's points in space the other frame saw
    # empty is not an edge (the registration passes poses up to registration.
    # max_free_space_violation, 0.15, so that a pair can still say what it found); it still counts
    # against a join it misses. The bound widens for edges under agreement_inliers_ref inliers as
    # the agreement does (a right weak pose a few degrees off puts points in free space too: the
    # forced-failure walk's odometry 7-8, 5 inliers, 10 deg off, 12 %; at 5 inliers the bound is
    # 0.18, over the pair's own 0.15). Of the registered edges of 15 sequences above 0.10, 83 of
    # 91 were wrong (15 of 21 between 0.08 and 0.10; right odometry up to 0.097). A synthetic walk
    # with ALIKED (keyframes 23 and 50 see one stretch of a repeating wall, 24, 51 and 78 the
    # next): odometry 50-51 (82 inliers, 41 cm off, 12 % in free space) and two loop closures that
    # agreed with it put all three 42 cm off (BENCHMARKS.md, 2026-12-17, late). 1 disables.
    edge_max_free_space: float = 0.10
    # A loop closure inside a verified chain (frames joined by registered edges, never by guesses)
    # may disagree with the chain only by what its drift explains: base + drift x (path length,
    # accumulated turn) between the two frames. Edges that join two chains must agree with each
    # other within the same base, plus drift over each frame's path to its chain's first frame.
    chain_check: bool = True
    chain_base_m: float = 0.15
    chain_base_deg: float = 10.0
    chain_drift: float = 0.15
    # Edges with fewer inliers (an object counting as edge_object_inliers) widen the base of the
    # comparisons they take part in by sqrt(this / inliers) (graph.filters.edge_spread; 0: never):
    # two right SIFT edges of 8-11 inliers on an oscillating 1 Hz sweep differ by 16 cm / 8 deg.
    # At 20 or 25 two wrong edges of 5 and 7 inliers (75 and 55 cm off) agreed on a held-out sweep
    # and joined (BENCHMARKS.md, 2026-12-17, night).
    agreement_inliers_ref: int = 16
    information_scale: float = 1.0
    bridge_gap: int = 2  # a failed odometry pair is bridged by trying frames up to this far ahead
    relocalization_pairs: int = 20  # a keyframe no verified edge reaches is tried against this many more
    # A relocalization must carry at least this much evidence (keypoint inliers, an object as
    # edge_object_inliers) to be an edge at all: it is the best of up to relocalization_pairs tries,
    # and among that many a symmetric room or object gives a wrong pose on a handful of matches, a
    # few more than the 5 a pose needs. fr3_cabinet58 at stride 1 with SIFT: all 11
    # relocalizations (5-6 inliers) saw the cabinet from its other side, and two of them joined the
    # sequence's halves so (125 cm over 39 keyframes; refused, 1.29 cm over 33 and a segment of
    # 17). At 20 the synthetic 0.5 Hz walk also lost two right ones that had joined, of 13 and 18
    # inliers (2 -> 4 of 62 right edges rejected), where the joins' rules refuse its wrong ones of
    # 7-25 inliers (BENCHMARKS.md, session 22). 0: a relocalization is an edge as a loop closure is.
    relocalization_min_inliers: int = 10
    # Chains that no verified edge links to the registered keyframes (the largest chain), of two
    # keyframes or more, are each optimized as a segment of their own (segments/segment-K.txt, in
    # its first keyframe's frame): a capture paused and resumed elsewhere, or a room walked at
    # 0.5 Hz whose two halves never share a view. Off: their keyframes are only unregistered.
    segments: bool = True
    # A loop closure or bridge that alone joins two chains, and a bridge that links its frames into
    # a chain unchecked, must carry at least this many keypoint inliers (wrong low-overlap poses
    # come from a handful of matches; 0 trusts every edge).
    join_single_min_inliers: int = 20
    # Odometry with fewer keypoint inliers (and no objects) is checked as a loop closure is instead
    # of linking its frames into a chain unchecked (0: all odometry links); bridges_link false
    # checks every bridge so. fr3_cabinet58 at stride 4: odometry of 10 inliers, 74 cm off, linked
    # two keyframes to the rest; a synthetic walk at 0.5 Hz: a bridge of 30 inliers, 179 deg off
    # (BENCHMARKS.md, 2026-12-17, night).
    odometry_link_min_inliers: int = 20
    bridges_link: bool = False
    # The edges that join two chains must carry at least this share of the evidence (keypoint
    # inliers, an object as edge_object_inliers) of all the edges between them: where most of it
    # disagrees, on one placement or several, the registrations between the two are not to be
    # trusted. At 0.67 (2026-12-17) it refused fr3_cabinet58 stride 4's keyframes 1-2 put behind the
    # cabinet (6 of 13 edges, 62 % of the inliers, no edge right), and also stride 3's right join
    # of keyframe 0 (4 of 8 edges, 62 %); nothing in the edge counts told the two apart. The step
    # check (join_step_factor) refuses the first now, so a majority is enough: stride 3 registers
    # keyframe 0 (5 -> 1 of 43 right edges rejected), and no row of the wide-gap benchmark accepts
    # a wrong edge more (BENCHMARKS.md, 2026-12-18, session 18). 0 disables.
    join_min_share: float = 0.5
    # Edges that miss the join's placement by under this many times the allowance are left out of
    # that share, for and against: near misses are imprecise, not evidence of another placement
    # (a held-out sweep: two right keyframes refused, each reached by four right SIFT edges of
    # which two were 12-22 cm off). At 2.5 and 3, edges near fr3_cabinet58 stride 4's wrong
    # placement were left out too and it joined (BENCHMARKS.md, 2026-12-17, night). 1 or less: none.
    join_near_factor: float = 1.5
    # One edge that no other edge between its two chains agrees with does not join them while
    # other edges are there: one vote against others, however many inliers it has. A synthetic
    # walk at 0.5 Hz: odometry of 7 inliers, 127 deg off, outvoted two weaker edges.
    join_lone_uncontested: bool = True
    # Where a join puts one chain in the other is checked against free space: up to
    # join_check_frames frames of the smaller chain, each against as many frames of the other,
    # nearest where the join puts it. A frame pair the placement predicts to overlap by
    # join_min_overlap contradicts it when more than join_max_violation of its points land in
    # space the other frame saw empty; a placement that at least 2 pairs and
    # join_contradicted_share of the overlapping ones contradict is refused (0 disables). The
    # bound is looser than a pair's own (0.15): chain poses before the back end carry the drift of
    # weak edges, and a right placement 9 cm / 5 deg off reached 0.20 on a synthetic walk, where a
    # wrong one (180 degrees off) had 20 of 51 overlapping pairs over 0.25 (BENCHMARKS.md). It
    # widens for weak joins as the agreement does (filters.edge_spread over the join's edges):
    # unwidened it refused the right odometry 7-8 (5 inliers, 10 deg off) of a walk with forced
    # odometry failures. The default since a noise-level change of the features let two wrong
    # edges (179 deg off, the symmetric room) join on the 0.5 Hz walk (BENCHMARKS.md, 2026-12-18).
    # A join that puts two consecutive keyframes (one in each chain) further apart than a step can
    # be is refused (Rule.JOIN_STEP): this many times the longest step of the verified odometry
    # links (at least chain_base_m), plus chain_drift times the travel from the join's edge to the
    # two keyframes (the chains' poses drift away from the edge that placed them), where there are
    # at least join_step_min_links verified steps (0 disables). The camera moves continuously, and
    # a symmetric object's flip (fr3_cabinet58's cabinet seen from its other side, 180 deg) puts
    # the next keyframe metres away: at stride 5, 2.29 m where the verified steps reach 0.85 m and
    # the travel allows 1.79 m. Without the travel's share (session 13, factor 2) it refused a
    # right join of the 100-keyframe walk, 1.38 m apart after 6.9 m of travel (allowed now 1.64 m),
    # and was off by default (BENCHMARKS.md, 2026-12-18, session 18). The same check decides between
    # two placements that each have comparable support: the one it refuses goes, the other joins
    # (fr3_cabinet58 at stride 3 from frame 2: 17 edges agree on the cabinet seen from its other
    # side, 9 on the right placement; 19 of 19 keyframes instead of 11 and a segment; BENCHMARKS.md,
    # 2026-12-23, session 29). Across a keyframe of neither chain (k in one, k + 2 in the other) the
    # check places it by its odometry that is too weak to link (odometry_link_min_inliers), if that
    # odometry is no longer than a step itself: fr3_cabinet58 at stride 4 from frame 3 (57.0 ->
    # 2.0 cm; BENCHMARKS.md, 2026-12-24, session 30). A join that, with another join sharing one
    # of its chains, puts the third chain where edges between them were refused by this check
    # before is refused, and so is the other join (Rule.JOIN_CLASH; either may be the wrong one):
    # fr3_cabinet58 at stride 4 from frame 1 (103.7 -> 1.7 cm; BENCHMARKS.md, 2026-12-24, session
    # 31).
    join_step_factor: float = 1.5
    join_step_min_links: int = 3
    join_check_frames: int = 8
    join_min_overlap: float = 0.3
    join_max_violation: float = 0.25
    join_contradicted_share: float = 0.25
    # Global refinement after the pose graph (graph.refine): every pose and a landmark per keypoint
    # track over the matches behind the accepted edges, each observation robust: pixel noise on u, v;
    # depth noise refine_depth_sigma at 1 m, growing with depth^2. The first solve is Huber (from
    # these sigmas), then the weight rounds (Huber), then the refine_noise_rounds with refine_kernel
    # (width refine_kernel_k), each at the noise the residuals show (graph.refine._solve). Tukey
    # (redescending: an observation far off weighs nothing) there beat Huber on fr3_cabinet58
    # (BENCHMARKS.md, 2026-12-17).
    refine: bool = True
    refine_pixel_sigma: float = 1.0  # px
    refine_depth_sigma: float = 0.02  # m at 1 m depth
    refine_kernel: RefineKernel = "tukey"
    refine_kernel_k: float = 4.685  # Tukey's usual width (95 % efficiency); Huber's is 1.345
    refine_iterations: int = 50
    # A solve stops where an iteration lowers the error by less than this share of it (GTSAM's
    # relative error tolerance, its default). Past the first few iterations each lowers it by 1e-4
    # of it or less, and those iterations still move the poses: at 1e-4 the refinement needed 1.7-2.5 times
    # fewer iterations and was up to 1.7 times as fast on 14 sequences, but cost up to 0.026 cm; the
    # 1 Hz walk with ground-truth objects then lost to the pose graph (0.403 cm against 0.383;
    # 0.377 at 1e-5). A fresh run of fr3_cabinet58 at stride 3 spends 1.5 of its 103 s in the
    # refinement (BENCHMARKS.md, session 20).
    refine_tolerance: float = 1e-5
    refine_min_observations: int = 20  # a keyframe with fewer keeps its pose-graph edges
    # Solves with refine_kernel at the pixel and depth noise re-estimated from the last solve's
    # residuals (robustly), so the sigmas above are only where the first solve starts. One: more drift on
    # fr3_cabinet58 (the group weighted more fits closer, so its noise looks smaller each round;
    # BENCHMARKS.md, 2026-12-17).
    refine_noise_rounds: int = 1
    # The accepted edges' own between factors kept beside their keypoints, information times this
    # (0: only where no keypoints hold a frame; BENCHMARKS.md, session 14: 0, 10, 30 and 100 measured).
    refine_edge_weight: float = 30.0
    # Huber solves after the first that re-estimate that weight from the last solution (a variance
    # component: the kept edges' chi-square per degree of freedom made 1), until it changes by under
    # 5 %; the Tukey solution's weight is checked once more (graph.refine._solve). Where ICP's edges
    # are nearly exact the weight grows, where they are a few pixels off it shrinks (BENCHMARKS.md,
    # sessions 16 and 17). 0: the weight stays as set.
    refine_weight_rounds: int = 4
    # At most this many observations, spread over the keyframes where there are more (the longest
    # tracks first): about 3 KB each, so 0.75 GB. A synthetic 200-keyframe walk has 160 thousand,
    # fr3_cabinet58 21 thousand; a cap of 400 a keyframe cost 0.05-0.4 cm (BENCHMARKS.md, session 14).
    refine_max_observations: int = 250_000
    # The dense term (graph.dense): up to refine_dense_points of each keyframe's ICP cloud, paired
    # point-to-plane with the other keyframe of each accepted edge (within refine_dense_max_distance
    # and refine_dense_max_angle_deg), again at each solve; an edge's pairs are one between factor.
    # Its noise starts at refine_dense_sigma and is then what the residuals show; with
    # refine_dense_noise "depth" (constant | depth) it is the noise at 1 m, growing with the square
    # of the depth as the keypoints' does. Its information times refine_dense_weight. It beat the
    # pose graph and the keypoints alone on every sequence measured but fr3_cabinet58 at stride 5,
    # whose trajectory holds a wrong edge; a constant noise lost on fr1_desk9 (BENCHMARKS.md,
    # session 19). 0 points: off.
    refine_dense_points: int = 1000
    refine_dense_weight: float = 1.0
    refine_dense_sigma: float = 0.01  # m
    refine_dense_max_distance: float = 0.05  # m
    refine_dense_max_angle_deg: float = 30.0
    refine_dense_noise: DenseNoise = "depth"


@dataclass
class ObjectSourceConfig:
    source: ObjectSource = "none"  # none | gt (omslam synth truth, or Scan2CAD with scan2cad set) | network
    scan2cad: str | None = None  # full_annotations.json
    noc_noise: float = 0.0  # perturbation knobs, to emulate an imperfect network
    scale_error: float = 0.0
    wrong_id_rate: float = 0.0
    seed: int = 0
    noc_weights: str | None = None  # --objects network: model_sym.pth or an omslam NOC checkpoint
    id_weights: str | None = None  # the all_5/ folder or an omslam identification checkpoint
    device: Device = "auto"  # auto | cpu | cuda
    trust_checkpoint: bool = False  # allow checkpoints that need arbitrary code to unpickle
    partial_load: bool = False  # accept checkpoints with missing / unexpected / mis-shaped tensors

    def perturbation(self) -> dict:
        return {
            "noc_noise": self.noc_noise,
            "scale_error": self.scale_error,
            "wrong_id_rate": self.wrong_id_rate,
            "seed": self.seed,
        }


@dataclass
class RunConfig:
    preset: PresetName = "tum"
    stride: int = 30
    start: int = 0
    end: int | None = None
    max_frames: int | None = None
    features: FeatureConfig = field(default_factory=FeatureConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    objects: ObjectSourceConfig = field(default_factory=ObjectSourceConfig)
    mesh: bool = True
    mesh_depth_max: float = 3.0  # m, depth fused into mesh.ply (ScanNet preset: 4)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def preset(name: str) -> RunConfig:
    """The paper's settings: TUM at 1 Hz (every 30th frame), ScanNet at 1.5 Hz (every 20th)."""
    if name == "tum":
        return RunConfig(preset="tum", stride=30)
    if name == "scannet":
        return RunConfig(
            preset="scannet",
            stride=20,
            mesh_depth_max=4.0,
            graph=GraphConfig(odometry_uncertain_above=0.50, loop_filters=True, open3d_loop_preference=1.0),
        )
    raise ConfigError("preset", f"unknown preset {name!r}; choose tum or scannet")


# --------------------------------------------------------------------------------------- validation


def _describe(tp) -> str:
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(str(a) for a in get_args(tp))
    if _optional(tp) is not None:
        return _describe(_optional(tp)) + " or null"
    return {int: "a whole number", float: "a number", bool: "true or false", str: "text", tuple: "a list"}.get(
        tp, str(tp)
    )


def _optional(tp):
    """T for ``T | None``, else None."""
    if get_origin(tp) in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and type(None) in get_args(tp):
            return args[0]
    return None


def coerce(value: Any, tp, field_name: str) -> Any:
    """``value`` as type ``tp`` (a field's annotation), or a ConfigError naming the field."""
    inner = _optional(tp)
    if inner is not None:
        return None if value is None else coerce(value, inner, field_name)
    bad = ConfigError(field_name, f"expected {_describe(tp)}, got {value!r}")
    if get_origin(tp) is Literal:
        if value not in get_args(tp):
            raise bad
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise bad
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad
        return value
    if tp is tuple:
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
        ):
            raise bad
        return tuple(float(v) for v in value)
    if tp is dict:
        if not isinstance(value, dict):
            raise bad
        return value
    return value


# Settings with a lower bound above 0.
MINIMUMS = {
    "stride": 1,
    "max_frames": 2,
    "features.max_keypoints": 1,
    "registration.min_inliers": 3,
    "registration.gn_iterations": 1,
    "registration.gn_reject_keypoints_min": 3,
    "registration.icp_voxel": 1e-4,
    "graph.bridge_gap": 1,
    "graph.candidates_per_frame": 1,
    "graph.join_check_frames": 1,
    "graph.edge_inliers_ref": 1,
    "graph.refine_dense_weight": 1e-6,  # 0: dense factors without information (off is refine_dense_points 0)
    "graph.refine_dense_sigma": 1e-5,
    "mesh_depth_max": 0.1,
}


# Every other number is at least 0 (none means anything below), except these.
SIGNED = frozenset({"end"})  # a slice's end: -2 leaves out the last two frames
# Shares, ratios and probabilities: at most 1 (above it a setting silently refuses or allows all).
MAXIMUMS = dict.fromkeys(
    (
        "features.lightglue_filter_threshold",
        "features.lightglue_depth_confidence",
        "features.lightglue_width_confidence",
        "features.sift_ratio",
        "registration.icp_min_fitness",
        "registration.max_free_space_violation",
        "registration.object_alone_margin",
        "graph.gnc_min_weight",
        "graph.edge_max_free_space",
        "graph.join_min_share",
        "graph.join_min_overlap",
        "graph.join_max_violation",
        "graph.join_contradicted_share",
        "objects.wrong_id_rate",
    ),
    1.0,
)


def _check_number(name: str, value) -> None:
    """``value`` within its bounds (coerce has refused nan and infinity)."""
    low = MINIMUMS.get(name, None if name in SIGNED else 0)
    if low is not None and value < low:
        raise ConfigError(name, f"must be at least {low}, got {value!r}")
    high = MAXIMUMS.get(name)
    if high is not None and value > high:
        raise ConfigError(name, f"must be at most {high}, got {value!r}")


def validate(obj, prefix: str = ""):
    """Check (and coerce: ints to floats, lists to tuples) every field of a config dataclass
    against its annotation; a ConfigError names the dotted field and the expected type."""
    hints = get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = prefix + f.name
        if dataclasses.is_dataclass(value):
            validate(value, name + ".")
        else:
            value = coerce(value, hints[f.name], name)
            numbers = value if isinstance(value, tuple) else (value,)
            for v in numbers:
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    _check_number(name, v)
            setattr(obj, f.name, value)
    return obj


def _merge(obj, updates: dict, prefix: str):
    for key, value in updates.items():
        name = prefix + str(key)
        if not isinstance(key, str) or key.startswith("_") or not hasattr(obj, key):
            raise ConfigError(name, "unknown setting")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(name, "must be a mapping of settings")
            _merge(current, value, name + ".")
        else:
            setattr(obj, key, value)
    return obj


def apply_overrides(conf: RunConfig, updates: dict[str, Any]) -> RunConfig:
    """Set nested settings from a mapping (``{"graph": {"robust": "huber"}}``) or dotted keys
    (``{"graph.robust": "huber"}``), then validate the whole configuration."""
    nested: dict[str, Any] = {}
    for key, value in updates.items():
        parts = str(key).split(".")
        d = nested
        for part in parts[:-1]:
            d = d.setdefault(part, {})
        d[parts[-1]] = value
    return validate(_merge(conf, nested, ""))


def load_config_file(path: str | Path, base: RunConfig | None = None) -> RunConfig:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "config file is missing")
    try:
        data = read_yaml(path.read_text()) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid YAML ({exc.__class__.__name__})") from None
    if not isinstance(data, dict):
        raise InputError(path, "config must be a mapping")
    try:
        conf = base or preset(data.get("preset", "tum"))
        return apply_overrides(conf, data)
    except ConfigError as exc:
        raise InputError(path, f"{exc.field}: {exc.problem}") from None


def dump_config(conf: RunConfig) -> str:
    return yaml.safe_dump(conf.to_dict(), sort_keys=False)
