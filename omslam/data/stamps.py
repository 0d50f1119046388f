"""Caches whose entries are named by frame, and data rewritten in place.

A capture exported again into its folder keeps its frame names, so an entry's name cannot tell
the new images from the old. Each such cache folder keeps ``frames.json``: the stamps
(``Sequence.file_stamps``: size and modification time of each frame's files) of every frame it
holds entries for, merged over the runs that filled it.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

from ..errors import CacheWarning
from ..io import write_json
from .frame import Sequence

STAMPS_FILE = "frames.json"
# How the warning ends that a cache emptied so ends with (benchmarks/wide_gaps.py looks for it).
REWRITTEN = "changed on disk since it was cached; emptied"


def empty_if_rewritten(folder: Path, seq: Sequence) -> None:
    """Empty ``folder`` (with a warning) where a frame of ``seq`` changed on disk since the folder
    recorded it, then record ``seq``'s frames."""
    now = seq.file_stamps()
    if not now:
        return
    record = Path(folder) / STAMPS_FILE
    try:
        earlier = json.loads(record.read_text()) if record.is_file() else {}
    except (ValueError, UnicodeDecodeError):  # unreadable: nothing is known to be stale, but nothing to merge
        earlier = {}
    earlier = earlier if isinstance(earlier, dict) else {}
    rewritten = [name for name, stamp in now.items() if earlier.get(name, stamp) != stamp]
    if rewritten:
        more = f" and {len(rewritten) - 1} more" if len(rewritten) > 1 else ""
        message = f"{folder}: frame {rewritten[0]}{more} of {seq.root} {REWRITTEN}"
        warnings.warn(message, CacheWarning, stacklevel=3)
        shutil.rmtree(folder)
        earlier = {}
    write_json(record, {**earlier, **now})
