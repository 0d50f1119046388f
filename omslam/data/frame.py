"""Frames and lazily loaded sequences."""

from __future__ import annotations

import os
from collections.abc import Callable
from collections.abc import Sequence as Seq
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..trajectory import Trajectory, read_tum


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame.

    color: [H x W x 3] uint8 RGB; depth: [H x W] float32 metres (0 = invalid);
    K: [3 x 3] intrinsics shared by colour and depth; pose: [4 x 4] camera-to-world or None.
    ``index`` is the frame's position in the full sequence, before any subsampling.
    """

    index: int
    timestamp: float
    color: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    pose: np.ndarray | None = None


@dataclass(frozen=True)
class FrameRecord:
    """What is known about a frame without decoding its images."""

    index: int
    timestamp: float
    name: str
    pose: np.ndarray | None = None


@dataclass(frozen=True)
class Source:
    """How a reader made sense of a capture: what ``omslam info`` reports and checks."""

    layout: str = ""  # tum, scannet, sens, open3d, 7scenes, folder
    intrinsics_from: str = ""  # the file, flag or default the intrinsics came from
    depth_scale_from: str = ""
    stamps_from: str = ""  # "timestamps" where the layout has them, else the frame rate's source
    color_only: int = 0  # colour images without a depth partner (left out)
    depth_only: int = 0  # depth images without a colour partner (left out)
    color_size: tuple[int, int] | None = None  # (w, h) of the colour images as stored
    depth_size: tuple[int, int] | None = None  # (w, h) of the depth images; colour is resized to it
    separate_intrinsics: bool = False  # colour has its own intrinsics (so a size mismatch is expected)
    fps: float | None = None  # the frame rate stamps were made from (layouts without timestamps)
    poses_file: str | None = None  # the TUM ground-truth file matched by stamp (layouts without poses)


@dataclass
class Sequence:
    """An RGB-D sequence whose images are decoded only when a frame is asked for.

    ``load(record)`` returns (color, depth) for a record; readers provide it. ``depth_scale`` is in
    depth units per metre (5000 for TUM, 1000 for millimetres).
    """

    name: str
    root: str
    K: np.ndarray
    records: list[FrameRecord]
    load: Callable[[FrameRecord], tuple[np.ndarray, np.ndarray]] = field(repr=False)
    dataset: str = "tum"
    depth_scale: float = 5000.0
    groundtruth_path: str | None = None
    source: Source = field(default_factory=Source)
    # The files a record's images are read from (a container's one file for .sens and .bag).
    files: Callable[[FrameRecord], tuple] | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> Frame:
        rec = self.records[i]
        color, depth = self.load(rec)
        return Frame(rec.index, rec.timestamp, color, depth, self.K, rec.pose)

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    def file_stamps(self) -> dict[str, str]:
        """Each record's name -> the size and modification time of the files it is read from
        (``files``; none known: empty). A capture exported again into its folder keeps its frame
        names; these tell a cache made from the earlier files that they changed."""
        if self.files is None:
            return {}

        def stamp(path) -> str:
            try:
                st = os.stat(path)
            except OSError:
                return "missing"
            return f"{st.st_size}:{st.st_mtime_ns}"

        return {r.name: " ".join(stamp(f) for f in self.files(r)) for r in self.records}

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([r.timestamp for r in self.records])

    @property
    def has_groundtruth(self) -> bool:
        return any(r.pose is not None for r in self.records)

    def subsample(
        self, stride: int = 1, start: int = 0, end: int | None = None, max_frames: int | None = None
    ) -> Sequence:
        """Frames start, start+stride, ... before ``end`` (exclusive), at most ``max_frames``."""
        picked: Seq[FrameRecord] = self.records[start:end:stride]
        if max_frames is not None:
            picked = picked[:max_frames]
        return replace(self, records=list(picked))


def groundtruth(seq: Sequence) -> Trajectory | None:
    """The full ground truth: TUM's groundtruth.txt, else the frames' own valid poses."""
    if seq.dataset == "tum" and seq.groundtruth_path and Path(seq.groundtruth_path).is_file():
        return read_tum(seq.groundtruth_path)
    recs = [r for r in seq.records if r.pose is not None]
    if len(recs) < 3:
        return None
    return Trajectory.from_poses([r.timestamp for r in recs], [r.pose for r in recs])
