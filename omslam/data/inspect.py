"""What a reader made of a capture, with the figures and warnings ``omslam info`` prints."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .frame import Sequence

# A median depth outside this range (metres) is almost always a wrong depth scale: indoor RGB-D
# sensors read 0.3-10 m, so millimetres read as metres give kilometres and the reverse millimetres.
PLAUSIBLE_MEDIAN_DEPTH = (0.2, 20.0)
DEPTH_PERCENTILES = (5, 25, 50, 75, 95)


@dataclass
class SequenceInfo:
    """Figures of a sequence; depth figures come from ``depth_frames`` evenly spaced frames."""

    path: str
    layout: str
    frames: int
    duration_s: float
    frame_rate_hz: float | None
    stamps_from: str
    color_size: tuple[int, int] | None
    depth_size: tuple[int, int] | None
    intrinsics: dict
    intrinsics_from: str
    depth_units_per_metre: float
    depth_scale_from: str
    depth_frames: int
    depth_percentiles_m: dict[str, float]
    valid_depth_share: float
    groundtruth_frames: int
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def stamp_warnings(stamps: np.ndarray) -> list[str]:
    steps = np.diff(stamps)
    out = []
    if np.any(steps < 0):
        out.append(f"timestamps go backwards {int(np.sum(steps < 0))} times (frames are used in file order)")
    if np.any(steps == 0):
        out.append(f"{int(np.sum(steps == 0))} duplicate timestamps")
    return out


def depth_warnings(median: float | None, valid_share: float) -> list[str]:
    low, high = PLAUSIBLE_MEDIAN_DEPTH
    if median is None:
        return ["no valid depth in the sampled frames (all zero): wrong files or depth unit"]
    out = []
    if median < low or median > high:
        out.append(
            f"median depth {median:.3g} m is outside {low:g}-{high:g} m: the depth scale is probably wrong "
            "(set the depth unit, e.g. --depth-scale 0.001 for millimetres)"
        )
    if valid_share < 0.2:
        out.append(f"only {100 * valid_share:.0f} % of depth pixels hold a reading")
    return out


def empty_depth_warnings(names: list[str], shares: list[float]) -> list[str]:
    """The sampled frames whose depth holds (almost) no reading: a dropped depth frame registers to
    nothing, and the share over all sampled frames hides it (one of six empty is still 83 %)."""
    empty = [name for name, share in zip(names, shares) if share < 0.01]
    if not empty or len(empty) == len(names):  # all empty: depth_warnings says so
        return []
    listed = ", ".join(empty[:5]) + (", ..." if len(empty) > 5 else "")
    return [f"{len(empty)} of {len(names)} sampled frames have (almost) no depth reading: {listed}"]


def source_warnings(seq: Sequence) -> list[str]:
    src, out = seq.source, []
    if src.color_size and src.depth_size and src.color_size != src.depth_size and not src.separate_intrinsics:
        (cw, ch), (dw, dh) = src.color_size, src.depth_size
        out.append(
            f"colour is {cw}x{ch} but depth is {dw}x{dh} and there are no separate colour intrinsics: colour is "
            "resized to the depth size and both use the depth intrinsics; check they are registered"
        )
    if src.color_only:
        out.append(f"{src.color_only} colour images have no depth partner (left out)")
    if src.depth_only:
        out.append(f"{src.depth_only} depth images have no colour partner (left out)")
    if src.stamps_from.startswith("assumed"):
        out.append(f"frame rate {src.stamps_from}")
    return out


def describe(seq: Sequence, depth_frames: int = 8) -> SequenceInfo:
    """Figures and warnings for ``seq``, decoding at most ``depth_frames`` frames."""
    stamps = seq.timestamps
    n = len(seq)
    duration = float(stamps[-1] - stamps[0]) if n > 1 else 0.0
    picked = np.unique(np.linspace(0, n - 1, min(depth_frames, n)).round().astype(int))
    depths = [seq[int(k)].depth for k in picked]
    values = np.concatenate([d[d > 0].ravel() for d in depths])
    share = float(sum(int((d > 0).sum()) for d in depths) / sum(d.size for d in depths))
    pct = (
        {f"p{p}": round(float(v), 4) for p, v in zip(DEPTH_PERCENTILES, np.percentile(values, DEPTH_PERCENTILES))}
        if values.size
        else {}
    )
    K = seq.K
    shares = [float((d > 0).mean()) for d in depths]
    names = [seq.records[int(k)].name for k in picked]
    warnings = (
        source_warnings(seq)
        + stamp_warnings(stamps)
        + depth_warnings(pct.get("p50"), share)
        + empty_depth_warnings(names, shares)
    )
    return SequenceInfo(
        path=seq.root,
        layout=seq.source.layout or seq.dataset,
        frames=n,
        duration_s=round(duration, 6),
        frame_rate_hz=(n - 1) / duration if duration > 0 else None,
        stamps_from=seq.source.stamps_from,
        color_size=seq.source.color_size,
        depth_size=seq.source.depth_size,
        intrinsics={"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])},
        intrinsics_from=seq.source.intrinsics_from,
        depth_units_per_metre=float(seq.depth_scale),
        depth_scale_from=seq.source.depth_scale_from,
        depth_frames=len(picked),
        depth_percentiles_m=pct,
        valid_depth_share=round(share, 4),
        groundtruth_frames=sum(r.pose is not None for r in seq.records),
        warnings=warnings,
    )
