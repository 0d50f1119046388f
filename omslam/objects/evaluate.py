"""Held-out evaluation of the networks against object ground truth.

- NOC network: detection AP at box IoU 0.5 (per class, all-point interpolated, mean over the classes
  present in the ground truth), and on the true positives the NOC error (mean Euclidean distance in
  NOC units over the lattice cells where both prediction and truth are on the object, minimized over
  the object's symmetry rotations) and the relative scale error.
- Identification network: top-1 over frame pairs at least ``min_gap`` apart: for each object seen in
  both frames, is the nearest embedding (mean squared difference) among the other frame's objects
  (of the same class, or of any class) the same instance? Chance levels are reported beside it.
"""

from __future__ import annotations

import numpy as np
import torch

from .dataset import frame_truth
from .losses import rotation_y, symmetry_angles
from .observation import mask_box


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N x 4], [M x 4] -> [N x M]."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = lambda x: (x[:, 2] - x[:, 0]) * (x[:, 3] - x[:, 1])  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter + 1e-12)


def average_precision(scores: np.ndarray, tp: np.ndarray, n_gt: int) -> float:
    """All-point interpolated AP of detections (scores, true-positive flags) against n_gt objects."""
    if n_gt == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    tp = tp[order].astype(float)
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    recall = ctp / n_gt
    precision = ctp / np.maximum(ctp + cfp, 1e-12)
    r = np.concatenate([[0.0], recall, [1.0]])
    p = np.concatenate([[0.0], precision, [0.0]])
    for i in range(len(p) - 2, -1, -1):
        p[i] = max(p[i], p[i + 1])
    idx = np.nonzero(r[1:] != r[:-1])[0]
    return float(np.sum((r[idx + 1] - r[idx]) * p[idx + 1]))


def noc_error(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, symmetry: int) -> float:
    """Mean Euclidean NOC distance over valid cells, best over the symmetry rotations.
    pred, gt [M x 3]; valid [M] bool."""
    if not valid.any():
        return float("nan")
    p, g = pred[valid], gt[valid]
    best = np.linalg.norm(p - g, axis=1).mean()
    for theta in symmetry_angles(symmetry, 36):
        r = rotation_y(theta, dtype=torch.float64).numpy()
        best = min(best, np.linalg.norm(p @ r.T - g, axis=1).mean())
    return float(best)


def _pick(ds, frames: int) -> list[tuple[int, int]]:
    idx = np.linspace(0, len(ds.items) - 1, min(frames, len(ds.items))).round().astype(int)
    return [ds.items[i] for i in np.unique(idx)]


@torch.no_grad()
def evaluate_noc(model, ds, frames: int = 16) -> dict:
    from .classes import SYMMETRIES
    from .preprocess import noc_inputs, resize_frame

    was_training = model.training
    model.eval()
    per_class: dict[int, list] = {}
    n_gt: dict[int, int] = {}
    noc_errs, scale_errs, sym_ok = [], [], []
    for item in _pick(ds, frames):
        frame, obs = frame_truth(ds, item)
        obs = [o for o in obs if o.mask.sum() >= 16]
        x = noc_inputs(*resize_frame(frame.color, frame.depth, model.conf.input_scale))
        d = model([x], full_sizes=[frame.depth.shape])[0]
        boxes = d["boxes"].numpy()
        gt_boxes = np.array([mask_box(o.mask) for o in obs]).reshape(-1, 4)
        gt_cls = np.array([o.class_id for o in obs], int)
        for c in gt_cls:
            n_gt[int(c)] = n_gt.get(int(c), 0) + 1
        iou = box_iou(boxes, gt_boxes)
        taken = np.zeros(len(obs), bool)
        for k in np.argsort(-d["scores"].numpy(), kind="stable"):
            c = int(d["classes"][k])
            cand = [g for g in range(len(obs)) if gt_cls[g] == c and not taken[g] and iou[k, g] >= 0.5]
            hit = max(cand, key=lambda g: iou[k, g]) if cand else None
            per_class.setdefault(c, []).append((float(d["scores"][k]), hit is not None))
            if hit is None:
                continue
            taken[hit] = True
            o = obs[hit]
            uv = d["pixel_grid"][k].permute(1, 2, 0).reshape(-1, 2).numpy()
            h, w = o.mask.shape
            u = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 1)
            v = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 1)
            pred = d["noc"][k].permute(1, 2, 0).reshape(-1, 3).numpy()
            valid = o.mask[v, u] & np.any(pred != 0, axis=1)
            noc_errs.append(noc_error(pred, o.noc[v, u], valid, SYMMETRIES.index(o.symmetry)))
            scale_errs.append(float(np.mean(np.abs(d["scales"][k].numpy() - np.abs(o.scale)) / np.abs(o.scale))))
            sym_ok.append(int(d["symmetry"][k]) == SYMMETRIES.index(o.symmetry))
    aps = {}
    for c, n in n_gt.items():
        dets = per_class.get(c, [])
        aps[c] = average_precision(np.array([s for s, _ in dets]), np.array([t for _, t in dets], bool), n)
    if was_training:
        model.train()
    finite = [e for e in noc_errs if np.isfinite(e)]
    return {
        "frames": len(_pick(ds, frames)),
        "objects": int(sum(n_gt.values())),
        "ap50": float(np.mean(list(aps.values()))) if aps else float("nan"),
        "ap50_per_class": {str(k): v for k, v in sorted(aps.items())},
        "true_positives": len(noc_errs),
        "noc_error": float(np.mean(finite)) if finite else float("nan"),
        "scale_error": float(np.mean(scale_errs)) if scale_errs else float("nan"),
        "symmetry_accuracy": float(np.mean(sym_ok)) if sym_ok else float("nan"),
    }


@torch.no_grad()
def embed_truth(model, frame, obs) -> np.ndarray:
    from .idnet import crops

    if not obs:
        return np.zeros((0, model.conf.embedding_dim))
    boxes = np.array([mask_box(o.mask) for o in obs])
    rgb, dep, msk = crops(model.conf, frame.color, frame.depth, boxes, np.stack([o.mask for o in obs]))
    return model(rgb, dep, msk).numpy()


@torch.no_grad()
def evaluate_id(model, ds, pairs: int = 16, min_gap: int = 10, min_pixels: int = 200) -> dict:
    """Top-1 identification over frame pairs: ``top1_same_class`` searches the other frame's objects
    of the same class (what matching does), ``top1_all`` all of its objects; each with its chance
    level (mean 1 / candidates). Also the median mean-squared embedding distance of true and false
    pairs, which is what the matching thresholds (0.03-0.05) are compared with."""

    was_training = model.training
    model.eval()
    rng = np.random.default_rng(0)
    by_seq: dict[int, list[int]] = {}
    for s, k in ds.items:
        by_seq.setdefault(s, []).append(k)
    candidates = [(s, a, b) for s, ks in by_seq.items() for a in ks for b in ks if b - a >= min_gap]
    hits = {"same_class": 0, "all": 0}
    queries = {"same_class": 0, "all": 0}
    chances: dict[str, list[float]] = {"same_class": [], "all": []}
    true_d: list[float] = []
    false_d: list[float] = []
    chosen = (
        [candidates[i] for i in rng.choice(len(candidates), size=min(pairs, len(candidates)), replace=False)]
        if candidates
        else []
    )
    for s, a, b in chosen:
        fa, oa = frame_truth(ds, (s, a))
        fb, ob = frame_truth(ds, (s, b))
        oa = [o for o in oa if o.mask.sum() >= min_pixels]
        ob = [o for o in ob if o.mask.sum() >= min_pixels]
        ea, eb = embed_truth(model, fa, oa), embed_truth(model, fb, ob)
        for i, o in enumerate(oa):
            for j, p in enumerate(ob):
                (true_d if p.instance == o.instance else false_d).append(float(np.mean((ea[i] - eb[j]) ** 2)))
            for name, pool in (
                ("same_class", [j for j, p in enumerate(ob) if p.class_id == o.class_id]),
                ("all", list(range(len(ob)))),
            ):
                if not any(ob[j].instance == o.instance for j in pool):
                    continue
                d = [float(np.mean((ea[i] - eb[j]) ** 2)) for j in pool]
                hits[name] += int(ob[pool[int(np.argmin(d))]].instance == o.instance)
                queries[name] += 1
                chances[name].append(1.0 / len(pool))
    if was_training:
        model.train()
    out: dict[str, float] = {"pairs": len(chosen)}
    for name, n in queries.items():
        out[f"queries_{name}"] = n
        out[f"top1_{name}"] = hits[name] / n if n else float("nan")
        out[f"chance_{name}"] = float(np.mean(chances[name])) if chances[name] else float("nan")
    out["median_distance_true"] = float(np.median(true_d)) if true_d else float("nan")
    out["median_distance_false"] = float(np.median(false_d)) if false_d else float("nan")
    return out
