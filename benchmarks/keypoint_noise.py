"""Does a depth-noise model for the keypoint term make pairs more accurate? (#17, #18)

fr3_cabinet58's pairwise poses are 3-4 cm off ground truth (BENCHMARKS.md, registration choices),
ten times fr1_desk9's, and the trajectory inherits it. Kinect depth noise grows with the square of
the distance (axial sigma 1.2 mm + 1.9 mm (z - 0.4 m)^2, Nguyen et al. 2012) while the keypoint
term weighs every 3D residual alike, so this script tries, on the same pairs and keypoints:

- ``isotropic``: the default (ObjectMatch's E_c, every residual alike);
- ``axial weight``: each residual scaled by 1 / sigma(z_i, z_j), normalized to mean 1;
- ``anisotropic``: each residual whitened by its covariance (axial noise along each point's ray,
  one pixel across it, both frames, at the Kabsch pose);
- ``subpixel``: keypoints lifted at their subpixel position instead of the pixel they fall in;
- ``no depth edges``: matches dropped where the 5 x 5 depth range exceeds 3 % of the depth.

    python3 benchmarks/keypoint_noise.py ../shared/data/tum/fr3_cabinet58
    python3 benchmarks/keypoint_noise.py --variant anisotropic -- run DATA --stride 1 --no-mesh --out COPY

The second form runs ``omslam run`` (any of its arguments after ``--``) with a variant installed,
for a whole sequence (delete ``COPY/cache/pairs`` first, or the cached pairs are reused).

Only the keypoint term changes (ICP off); the variants are installed by replacing functions of
``registration.pairwise`` inside this process. Results: benchmarks/results/keypoint_noise.json.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from datetime import date
from pathlib import Path

import numpy as np
from registration_ablations import errors, frames
from scipy.ndimage import maximum_filter, minimum_filter

from omslam.config import RegistrationConfig
from omslam.data import open_sequence
from omslam.geometry import backproject
from omslam.registration import lifting, pairwise
from omslam.registration.energy import DTYPE, KeypointBlock

REPO = Path(__file__).resolve().parents[1]
PIXEL_SIGMA = 1.0  # keypoint localization, pixels


def axial_sigma(z: np.ndarray) -> np.ndarray:
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def point_covariance(p: np.ndarray, f: float) -> np.ndarray:
    """[N x 3 x 3]: axial noise along each point's ray, one pixel across it."""
    z = p[:, 2]
    lateral = z / f * PIXEL_SIGMA
    u = p / np.linalg.norm(p, axis=1, keepdims=True)
    return lateral[:, None, None] ** 2 * np.eye(3) + (axial_sigma(z) ** 2 - lateral**2)[:, None, None] * (
        u[:, :, None] * u[:, None, :]
    )


class WhitenedKeypoints(KeypointBlock):
    """The keypoint term with a fixed [3 x 3] whitening per correspondence (mean scale 1)."""

    def __init__(self, block: KeypointBlock, R: np.ndarray, f: float, anisotropic: bool):
        super().__init__(block.p_i, block.p_j, block.weight, block.camera)
        p_i, p_j = block.p_i, block.p_j
        if anisotropic:
            S = point_covariance(p_i, f) + R @ point_covariance(p_j, f) @ R.T
            W = np.transpose(np.linalg.cholesky(np.linalg.inv(S)), (0, 2, 1))
            W /= np.mean(np.sqrt(np.einsum("kab,kab->k", W, W) / 3))
        else:
            w = 1 / np.sqrt(axial_sigma(p_i[:, 2]) ** 2 + axial_sigma(p_j[:, 2]) ** 2)
            W = (w / w.mean())[:, None, None] * np.eye(3)
        self.W = np.asarray(W, dtype=DTYPE)

    def residuals(self, values: dict) -> np.ndarray:
        n = max(int(self.active.sum()), 1)
        whitened = np.einsum("kab,kb->ka", self.W, self._diff(values))[self.active]
        return (self.weight / n) * whitened.reshape(-1)


def lift_variant(subpixel: bool, drop_depth_edges: bool):
    def lift(kp_i, kp_j, matches, depth_i, depth_j, K):
        a, b = kp_i[matches[:, 0]], kp_j[matches[:, 1]]
        za, zb = lifting.depth_at(depth_i, a), lifting.depth_at(depth_j, b)
        ok = (za > 0) & (zb > 0)
        if drop_depth_edges:
            for d, xy, z in ((depth_i, a, za), (depth_j, b, zb)):
                hi = maximum_filter(np.where(d > 0, d, 0), 5)
                lo = minimum_filter(np.where(d > 0, d, 99.0), 5)
                u = np.clip(np.floor(xy[:, 0]).astype(int), 0, d.shape[1] - 1)
                v = np.clip(np.floor(xy[:, 1]).astype(int), 0, d.shape[0] - 1)
                ok &= (hi[v, u] - lo[v, u]) < 0.03 * np.maximum(z, 0.1)
        pa, pb = (a[ok], b[ok]) if subpixel else (np.floor(a[ok]), np.floor(b[ok]))
        return (
            backproject(pa[:, 0], pa[:, 1], za[ok], K),
            backproject(pb[:, 0], pb[:, 1], zb[ok], K),
            np.flatnonzero(ok),
        )

    return lift


def whitened_problem(anisotropic: bool):
    """``registration.pairwise._joint_problem`` with the keypoint term whitened."""
    real = pairwise._joint_problem

    def joint_problem(a, b, p_i, p_j, kab, obj, c):
        problem, kp, blocks = real(a, b, p_i, p_j, kab, obj, c)
        if kp is not None:
            w = WhitenedKeypoints(kp, kab.T[:3, :3], float(a.frame.K[0, 0]), anisotropic)
            problem.blocks[problem.blocks.index(kp)] = w
            kp = w
        return problem, kp, blocks

    return joint_problem


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("fr3", type=Path, nargs="?")
    ap.add_argument("--variant", choices=["axial", "anisotropic"], help="with omslam arguments after --")
    ap.add_argument("omslam", nargs=argparse.REMAINDER)
    args = ap.parse_args()
    if args.variant:
        from omslam.cli import app

        pairwise._joint_problem = whitened_problem(args.variant == "anisotropic")
        head = [str(args.fr3)] if args.fr3 else []  # argparse gives the first word after -- to fr3
        app(head + [a for a in args.omslam if a != "--"])
        return
    conf = replace(RegistrationConfig(max_free_space_violation=1.0), icp=False)
    fr3 = open_sequence(args.fr3)
    sets = {
        "fr3_cabinet58 keyframes 0-11 (30 pairs, 1-3 apart)": (
            fr3,
            [(a, b) for a in range(12) for b in range(a + 1, min(a + 4, 12))],
        ),
        "fr3_cabinet58 keyframes 30-41 (30 pairs, 1-3 apart)": (
            fr3,
            [(a, b) for a in range(30, 42) for b in range(a + 1, min(a + 4, 42))],
        ),
        "fr1_desk9 (10 pairs, 2-8 frames apart)": (
            open_sequence(REPO / "data" / "tum" / "fr1_desk9"),
            [(a, b) for a in range(0, 9, 2) for b in range(a + 2, 9, 2)],
        ),
    }
    real_problem, real_lift = pairwise._joint_problem, pairwise.lift_matches
    variants = {
        "isotropic (default)": (real_problem, real_lift),
        "axial weight": (whitened_problem(False), real_lift),
        "anisotropic": (whitened_problem(True), real_lift),
        "subpixel": (real_problem, lift_variant(True, False)),
        "no depth edges": (real_problem, lift_variant(False, True)),
    }
    out = {"date": str(date.today()), "rows": {}}
    for sname, (seq, pairs) in sets.items():
        fds = frames(seq, sorted({k for p in pairs for k in p}), conf)
        for vname, (problem, lift) in variants.items():
            pairwise._joint_problem, pairwise.lift_matches = problem, lift
            res = errors(fds, pairs, conf)
            out["rows"][f"{sname} | {vname}"] = res
            print(sname, "|", vname, json.dumps(res), flush=True)
    pairwise._joint_problem, pairwise.lift_matches = real_problem, real_lift
    (Path(__file__).parent / "results" / "keypoint_noise.json").write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
