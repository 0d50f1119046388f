"""``omslam objects``: run both networks over a sequence, cache the observations, draw them."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2

from ..config import ObjectSourceConfig
from ..data.frame import Sequence
from ..io import atomic_path, ensure_writable_dir, write_json
from ..objects.classes import CLASSES
from .cache import predict_objects


@dataclass
class ObjectsRun:
    out: Path
    frames: int = 0
    detections: int = 0
    per_class: dict[str, int] = field(default_factory=dict)
    cache: str = ""
    reports: dict[str, list[str]] = field(default_factory=dict)


def main(
    conf: ObjectSourceConfig, seq: Sequence, out: Path, vis: bool = False, batch: int = 4, progress=None
) -> ObjectsRun:
    """Predict every frame of ``seq`` (cached under ``out/objects/<key>/``); ``vis`` writes
    ``out/objects/vis/<frame>.png``; ``out/objects/summary.json`` lists the detections per frame."""
    from ..objects.network import NetworkObjects, visualize

    out = ensure_writable_dir(out)
    net = NetworkObjects(
        conf.noc_weights,
        conf.id_weights,
        out / "objects",
        conf.device,
        conf.trust_checkpoint,
        conf.partial_load,
        batch,
        data=seq,
    )
    predict_objects(net, seq, progress)
    res = ObjectsRun(
        out, len(seq), cache=str(net.cache), reports={"noc": net.noc_report.lines(), "id": net.id_report.lines()}
    )
    frames = {}
    task = progress.add_task("summary" + (" + vis" if vis else ""), total=len(seq)) if progress else None
    for k in range(len(seq)):
        name = seq.records[k].name
        rec = net.cached(name)
        if rec is None:  # its entry did not load (a warning said so)
            rec = net.records([seq[k]], [name])[0]
        classes = [CLASSES[int(c)] for c in rec["classes"]]
        frames[name] = [
            {"class": c, "score": round(float(s), 4), "box": [round(float(x), 1) for x in b], "symmetry": int(y)}
            for c, s, b, y in zip(classes, rec["scores"], rec["boxes"], rec["symmetry"])
        ]
        res.detections += len(classes)
        for c in classes:
            res.per_class[c] = res.per_class.get(c, 0) + 1
        if vis:
            img = visualize(seq[k].color, rec)
            path = out / "objects" / "vis" / f"{name}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp:
                cv2.imwrite(str(tmp), img[..., ::-1])
        if progress:
            progress.advance(task)
    write_json(
        out / "objects" / "summary.json",
        {
            "cache": res.cache,
            "frames": frames,
            "reports": res.reports,
            "detections": res.detections,
            "per_class": res.per_class,
        },
    )
    return res
