"""Readers for RGB-D sequences: TUM RGB-D folders, ScanNet exports and raw ScanNet ``.sens`` files."""

from .frame import Frame, FrameRecord, Sequence
from .open import open_sequence

__all__ = ["Frame", "FrameRecord", "Sequence", "open_sequence"]
