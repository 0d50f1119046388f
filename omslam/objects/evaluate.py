"""Held-out evaluation of the networks against object ground truth.

- NOC network: detection AP at box IoU 0.5 (per class, all-point interpolated, mean over the classes
  present in the ground truth), and on the true positives the NOC error (mean Euclidean distance in
  NOC units over the lattice cells where both prediction and truth are on the object, minimized over
  the object's symmetry rotations) and the relative scale error.
- Identification network: top-1 over frame pairs at least ``min_gap`` apart: for each object seen in
  both frames, is the nearest embedding (mean squared difference) among the other frame's objects of
  the same class the same instance? Chance level is reported beside it.
"""

from __future__ import annotations

import numpy as np
import torch

from .losses import rotation_y, symmetry_angles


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
    from ..synth.scene import SYMMETRIES
    from .preprocess import noc_inputs, resize_frame
    from .training import frame_truth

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
        gt_boxes = np.array([[*(lambda v, u: (u.min(), v.min(), u.max() + 1, v.max() + 1))(*np.nonzero(o.mask))]
                             for o in obs], float).reshape(-1, 4)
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
    return {"frames": len(_pick(ds, frames)), "objects": int(sum(n_gt.values())),
            "ap50": float(np.mean(list(aps.values()))) if aps else float("nan"),
            "ap50_per_class": {str(k): v for k, v in sorted(aps.items())},
            "true_positives": len(noc_errs), "noc_error": float(np.mean(finite)) if finite else float("nan"),
            "scale_error": float(np.mean(scale_errs)) if scale_errs else float("nan"),
            "symmetry_accuracy": float(np.mean(sym_ok)) if sym_ok else float("nan")}


@torch.no_grad()
def embed_truth(model, frame, obs) -> np.ndarray:
    from .idnet import crops

    if not obs:
        return np.zeros((0, model.conf.embedding_dim))
    boxes = np.array([[*(lambda v, u: (u.min(), v.min(), u.max() + 1, v.max() + 1))(*np.nonzero(o.mask))]
                      for o in obs], float)
    rgb, dep, msk = crops(model.conf, frame.color, frame.depth, boxes, np.stack([o.mask for o in obs]))
    return model(rgb, dep, msk).numpy()


@torch.no_grad()
def evaluate_id(model, ds, pairs: int = 16, min_gap: int = 10, min_pixels: int = 200) -> dict:
    from .training import frame_truth

    was_training = model.training
    model.eval()
    rng = np.random.default_rng(0)
    correct, total, chance = 0, 0, []
    by_seq: dict[int, list[int]] = {}
    for s, k in ds.items:
        by_seq.setdefault(s, []).append(k)
    candidates = [(s, a, b) for s, ks in by_seq.items() for a in ks for b in ks if b - a >= min_gap]
    if not candidates:
        return {"pairs": 0, "queries": 0, "top1": float("nan"), "chance": float("nan")}
    chosen = [candidates[i] for i in rng.choice(len(candidates), size=min(pairs, len(candidates)), replace=False)]
    for s, a, b in chosen:
        fa, oa = frame_truth(ds, (s, a))
        fb, ob = frame_truth(ds, (s, b))
        oa = [o for o in oa if o.mask.sum() >= min_pixels]
        ob = [o for o in ob if o.mask.sum() >= min_pixels]
        ea, eb = embed_truth(model, fa, oa), embed_truth(model, fb, ob)
        for i, o in enumerate(oa):
            same_class = [j for j, p in enumerate(ob) if p.class_id == o.class_id]
            if not any(ob[j].instance == o.instance for j in same_class):
                continue
            d = [float(np.mean((ea[i] - eb[j]) ** 2)) for j in same_class]
            best = same_class[int(np.argmin(d))]
            correct += int(ob[best].instance == o.instance)
            total += 1
            chance.append(1.0 / len(same_class))
    if was_training:
        model.train()
    return {"pairs": len(chosen), "queries": total, "top1": correct / total if total else float("nan"),
            "chance": float(np.mean(chance)) if chance else float("nan")}
