"""Training losses of the two networks (paper section 3.2 / the reference's sections 5 and 6).

NOC network, per positive ROI: symmetry-aware NOC L1 (minimum over the rotations about the
canonical up axis that the object's symmetry allows), Procrustes rotation L1 and translation Huber
(NOC * true scale fitted to the depth points), scale L1, symmetry cross-entropy.
Identification network: triplet margin loss.

Target dict per image (built by ``training.py``): boxes [N x 4], labels [N] (1..9), masks
[N x H x W] uint8, noc [3 x H x W], instance_map [H x W] (target index + 1, 0 = none),
scales [N x 3], symmetry [N], and for the Procrustes terms points [3 x H x W] (camera frame, 0 =
no depth) and poses [N x 4 x 4] (object -> camera).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from .preprocess import pixel_grid

MIN_PROCRUSTES_POINTS = 10


def rotation_y(theta: float, device=None, dtype=torch.float32) -> Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], device=device, dtype=dtype)


def symmetry_angles(sym: int, bins_infinite: int) -> list[float]:
    """Rotations about up that map a symmetric object onto itself (besides the identity)."""
    if sym == 1:
        return [math.pi]
    if sym == 2:
        return [math.pi / 2, math.pi, 3 * math.pi / 2]
    if sym == 3:
        return [k * 2 * math.pi / bins_infinite for k in range(1, bins_infinite)]
    return []


def _gather_grid(boxes: Tensor, image: Tensor, size: int) -> Tensor:
    """Nearest-pixel values of ``image`` [C x H x W] at the lattice centres of each box -> [K x C x size x size]."""

    g = pixel_grid(boxes, size)
    u = g[:, 0].floor().long().clamp(0, image.shape[-1] - 1)
    v = g[:, 1].floor().long().clamp(0, image.shape[-2] - 1)
    return image[:, v, u].permute(1, 0, 2, 3)


def roi_targets(roi_boxes: list[Tensor], roi_matched: list[Tensor], targets: list[dict], size: int) -> dict:
    """NOC, validity and (when present) depth points of every positive ROI, plus its matched target's
    class, scale, symmetry and pose."""
    out: dict[str, list] = {k: [] for k in ("noc", "valid", "points", "classes", "scales", "symmetry", "poses")}
    for boxes, matched, t in zip(roi_boxes, roi_matched, targets):
        inst = _gather_grid(boxes, t["instance_map"][None].float(), size)[:, 0].long()
        noc = _gather_grid(boxes, t["noc"], size)
        out["noc"].append(noc)
        out["valid"].append((inst == (matched + 1)[:, None, None]) & (noc.abs().sum(1) > 0))
        if "points" in t:
            out["points"].append(_gather_grid(boxes, t["points"], size))
            out["poses"].append(t["poses"][matched])
        out["classes"].append(t["labels"][matched] - 1)
        out["scales"].append(t["scales"][matched])
        out["symmetry"].append(t["symmetry"][matched])
    return {k: torch.cat(v) if v else None for k, v in out.items()}


def symmetric_noc_l1(pred: Tensor, gt: Tensor, valid: Tensor, symmetry: Tensor) -> Tensor:
    """Sum over valid cells of |R pred - gt|, minimized per ROI over its symmetry rotations, divided by
    the number of valid cells. pred, gt [K x 3 x S x S]; valid [K x S x S]; symmetry [K]."""
    m = valid[:, None].float()
    base = ((pred - gt).abs() * m).sum((1, 2, 3))
    per_roi = []
    for k in range(base.shape[0]):
        best = base[k]
        for theta in symmetry_angles(int(symmetry[k]), 6):
            r = rotation_y(theta, pred.device, pred.dtype)
            rotated = torch.einsum("ij,jhw->ihw", r, pred[k])
            best = torch.minimum(best, ((rotated - gt[k]).abs() * m[k]).sum())
        per_roi.append(best)
    return torch.stack(per_roi).sum() / valid.sum().clamp(min=1)


def weighted_kabsch(src: Tensor, dst: Tensor) -> tuple[Tensor, Tensor]:
    """Differentiable rigid fit dst ~ R src + t of [N x 3] point sets."""
    cs, cd = src.mean(0), dst.mean(0)
    h = (src - cs).T @ (dst - cd)
    u, _, vt = torch.linalg.svd(h)
    d = torch.sign(torch.det(vt.T @ u.T))
    fix = torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d]))
    r = vt.T @ fix @ u.T
    return r, cd - r @ cs


def procrustes_losses(pred_noc: Tensor, t: dict) -> tuple[Tensor, Tensor]:
    """Rotation L1 (symmetry-aware) and translation Huber of the pose fitted from predicted NOCs
    (times the true scale) to the depth points."""
    rot, trans = [], []
    for k in range(pred_noc.shape[0]):
        ok = t["valid"][k] & (t["points"][k].abs().sum(0) > 0)
        if int(ok.sum()) < MIN_PROCRUSTES_POINTS or not torch.isfinite(t["poses"][k]).all():
            continue
        src = pred_noc[k][:, ok].T * t["scales"][k].abs()
        r, tr = weighted_kabsch(src, t["points"][k][:, ok].T)
        gt_r = t["poses"][k][:3, :3]
        loss = (r - gt_r).abs().mean()
        for theta in symmetry_angles(int(t["symmetry"][k]), 36):
            loss = torch.minimum(loss, (r @ rotation_y(theta, r.device, r.dtype) - gt_r).abs().mean())
        rot.append(loss)
        trans.append(F.huber_loss(tr, t["poses"][k][:3, 3]))
    zero = pred_noc.sum() * 0
    return (torch.stack(rot).mean() if rot else zero), (torch.stack(trans).mean() if trans else zero)


def noc_losses(
    conf,
    sym_ce,
    noc: Tensor,
    scales: Tensor,
    syms: Tensor,
    roi_boxes: list[Tensor],
    roi_matched: list[Tensor],
    targets: list[dict],
) -> dict[str, Tensor]:
    zero = noc.sum() * 0 + scales.sum() * 0 + syms.sum() * 0
    if noc.shape[0] == 0:
        return {k: zero for k in ("loss_noc", "loss_scale", "loss_sym", "loss_proc_rot", "loss_proc_trans")}
    t = roi_targets(roi_boxes, roi_matched, targets, noc.shape[-1])
    rows = torch.arange(noc.shape[0], device=noc.device)
    out = {
        "loss_noc": conf.loss_noc * symmetric_noc_l1(noc, t["noc"], t["valid"], t["symmetry"]),
        "loss_scale": conf.loss_scale * (scales[rows, t["classes"]] - t["scales"]).abs().mean(),
        "loss_sym": conf.loss_sym * sym_ce(syms[rows, t["classes"]], t["symmetry"]),
    }
    if conf.procrustes_loss and t["points"] is not None:
        r, tr = procrustes_losses(noc, t)
        out["loss_proc_rot"], out["loss_proc_trans"] = conf.loss_proc_rot * r, conf.loss_proc_trans * tr
    return out


def triplet_loss(anchor: Tensor, positive: Tensor, negative: Tensor, margin: float = 1.0) -> Tensor:
    """Triplet margin loss on Euclidean distances of [B x D] embeddings."""
    return F.triplet_margin_loss(anchor, positive, negative, margin=margin, p=2)
