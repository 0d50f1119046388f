"""Frames with object truth, for training and evaluating the networks."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..data.frame import Sequence
from ..data.open import open_sequence
from ..errors import OmslamError
from .sources import Scan2CADTruth, SynthTruth


@dataclass
class Dataset:
    """Frames with object truth: (sequence, truth source) pairs and the frame indices to use."""

    sequences: list[tuple[Sequence, Callable]]  # (sequence, truth source: (frame, name) -> observations)
    items: list[tuple[int, int]] = field(default_factory=list)  # (sequence index, frame index)

    def __len__(self) -> int:
        return len(self.items)


def open_dataset(roots: list[Path], scan2cad: Path | None = None) -> Dataset:
    seqs: list[tuple[Sequence, Callable]] = []
    for root in roots:
        seq = open_sequence(root)
        src = Scan2CADTruth(scan2cad, Path(seq.root).stem) if scan2cad else SynthTruth(seq.root)
        seqs.append((seq, src))
    items = [(s, k) for s, (seq, _) in enumerate(seqs) for k in range(len(seq))]
    if not items:
        raise OmslamError(roots[0], "no frames to train on")
    return Dataset(seqs, items)


def frame_truth(ds: Dataset, item: tuple[int, int]):
    seq, src = ds.sequences[item[0]]
    frame = seq[item[1]]
    return frame, src(frame, seq.records[item[1]].name)
