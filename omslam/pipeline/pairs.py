"""``omslam pairs``: register a list of frame pairs and score them against ground truth.

A pairs file line is ``i j [overlap]`` (frame indices in the order of the sequence's frame list)
or ``scene id0 id1 [overlap]`` (ScanNet-style root holding scene folders; ids are frame numbers),
the layout of the ObjectMatch authors' eval_pairs.txt. ``#`` starts a comment.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.table import Table

from ..config import RunConfig
from ..data import open_sequence
from ..data.frame import Sequence
from ..errors import OmslamError
from ..geometry import pose_error, relative
from ..registration.pairwise import Context
from ..synth.overlap import BINS as OVERLAP_BINS
from ..synth.overlap import bin_of
from .cache import FeatureStore, FrameProvider, PairStore, calibration_key, registered, registration_key

THRESHOLDS = ((5.0, 10.0), (10.0, 20.0), (15.0, 30.0))  # (deg, cm)


@dataclass
class PairSpec:
    scene: str | None
    a: int
    b: int
    overlap: float | None = None


def parse_pairs(text: str, path: str | Path) -> list[PairSpec]:
    out = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        try:
            if parts[0].lstrip("-").isdigit():
                if len(parts) not in (2, 3):
                    raise ValueError
                out.append(PairSpec(None, int(parts[0]), int(parts[1]), float(parts[2]) if len(parts) == 3 else None))
            else:
                if len(parts) not in (3, 4):
                    raise ValueError
                out.append(
                    PairSpec(parts[0], int(parts[1]), int(parts[2]), float(parts[3]) if len(parts) == 4 else None)
                )
        except ValueError:
            raise OmslamError(path, f"line {lineno}: expected 'i j [overlap]' or 'scene id0 id1 [overlap]'") from None
        if out[-1].a == out[-1].b:  # it registers to the identity, a free hit in the recall
            raise OmslamError(path, f"line {lineno}: frame {out[-1].a} is paired with itself")
    if not out:
        raise OmslamError(path, "lists no pairs")
    return out


def overlap_bin(overlap: float | None) -> str | None:
    return None if overlap is None else bin_of(overlap)


def recall(records: list[dict]) -> dict:
    """Fraction of pairs (failures count as misses) under each (deg, cm) threshold, overall and by bin."""

    def table(rs):
        res = {"pairs": len(rs)}
        for deg, cm in THRESHOLDS:
            ok = [r["success"] and r["rot_err_deg"] <= deg and r["trans_err_cm"] <= cm for r in rs]
            res[f"{deg:g}deg_{cm:g}cm"] = float(np.mean(ok)) if rs else None
        return res

    out = {"all": table(records)}
    for name, _, _ in OVERLAP_BINS:
        rs = [r for r in records if r.get("overlap_bin") == name]
        if rs:
            out[name] = table(rs)
    return out


@dataclass
class PairsRun:
    records: list[dict] = field(default_factory=list)
    recall: dict = field(default_factory=dict)
    seconds: float = 0.0


def _index_of(seq: Sequence, frame_id: int, by_number: bool, where: str) -> int:
    if by_number:
        for k, r in enumerate(seq.records):
            if r.index == frame_id:
                return k
        raise OmslamError(where, f"frame {frame_id} is not in {seq.root}")
    if not 0 <= frame_id < len(seq):
        raise OmslamError(where, f"frame index {frame_id} is outside 0..{len(seq) - 1}")
    return frame_id


def pair_record(spec: PairSpec, r, Pa: np.ndarray | None, Pb: np.ndarray | None) -> dict:
    """One line of the pairs JSON: the registration and its error against the true relative pose."""
    rec = {
        "scene": spec.scene,
        "i": spec.a,
        "j": spec.b,
        "overlap": spec.overlap,
        "overlap_bin": overlap_bin(spec.overlap),
        "success": bool(r.success),
        "reason": r.reason,
        "inliers": r.inliers,
        "matches": r.n_matches,
        "icp_fitness": r.icp_fitness,
        "used_objects": r.used_objects,
        "objects": r.objects,
        "timings": r.timings,
        "T_ij": r.T_ij.tolist(),
    }
    if Pa is None or Pb is None:
        rec.update(trans_err_cm=None, rot_err_deg=None, success=False, reason=r.reason or "no ground truth")
    else:
        dt, dr = pose_error(r.T_ij, relative(Pa, Pb))
        rec.update(trans_err_cm=dt, rot_err_deg=dr)
    if rec["trans_err_cm"] is None:
        rec["trans_err_cm"], rec["rot_err_deg"] = float("inf"), float("inf")
    return rec


def run_pairs(
    conf: RunConfig,
    data: Path,
    specs: list[PairSpec],
    cache: Path | None,
    K=None,
    progress=None,
    pairs_path: str = "--pairs",
    context: Context = "pair",
) -> PairsRun:
    """Register every pair of ``specs`` as ``context`` (an isolated pair by default; "loop" applies a
    sequence's loop-closure thresholds) and score it against the ground truth."""
    t0 = time.perf_counter()
    seqs: dict[str | None, tuple[Sequence, FrameProvider, PairStore]] = {}

    def scene(name):
        if name not in seqs:
            from ..objects.sources import source_for
            from .cache import data_cache, object_source_key

            seq = open_sequence(data if name is None else Path(data) / name, K)
            root = None if cache is None else data_cache(cache, seq)
            feats = FeatureStore(root, conf.features)
            objects = source_for(conf.objects, seq, None if root is None else root / "objects")
            seqs[name] = (
                seq,
                FrameProvider(seq, feats, conf.registration, capacity=16, objects=objects),
                PairStore(
                    root,
                    registration_key(
                        conf.features, conf.registration, object_source_key(conf, objects), calibration_key(seq)
                    ),
                ),
            )
        return seqs[name]

    out = PairsRun()
    task = progress.add_task("pairs", total=len(specs)) if progress is not None else None
    for spec in specs:
        seq, frames, store = scene(spec.scene)
        ia = _index_of(seq, spec.a, spec.scene is not None, pairs_path)
        ib = _index_of(seq, spec.b, spec.scene is not None, pairs_path)
        r, _ = registered(frames, store, ia, ib, context, conf.features, conf.registration)
        rec = pair_record(spec, r, seq.records[ia].pose, seq.records[ib].pose)
        out.records.append(rec)
        if progress is not None:
            progress.advance(task)
    out.recall = recall(out.records)
    out.seconds = time.perf_counter() - t0
    return out


def recall_table(res: PairsRun, title: str) -> Table:
    t = Table(title=title, title_justify="left")
    t.add_column("pairs")
    t.add_column("n", justify="right")
    for deg, cm in THRESHOLDS:
        t.add_column(f"{deg:g} deg / {cm:g} cm", justify="right")
    for name, row in res.recall.items():
        t.add_row(name, str(row["pairs"]), *[f"{100 * row[f'{d:g}deg_{c:g}cm']:.1f} %" for d, c in THRESHOLDS])
    return t


def json_ready(res: PairsRun) -> dict:
    def clean(v):
        return None if isinstance(v, float) and not np.isfinite(v) else v

    return {
        "pairs": [{k: clean(v) for k, v in r.items()} for r in res.records],
        "recall": res.recall,
        "seconds": res.seconds,
    }
