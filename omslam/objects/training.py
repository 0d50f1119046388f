"""Training the two networks on frames with object ground truth.

Supervision comes from any object source that gives per-frame ``ObjectObservation`` with true
masks, NOCs, scales and symmetries: ``omslam synth`` folders (instance/, noc/, objects.json) or
ScanNet with Scan2CAD annotations. The Procrustes targets are the pose the true NOCs imply (true NOC
x true scale fitted to the depth points), which needs no source-specific pose convention.

Output folder: ``last.pth`` (omslam checkpoint with optimizer, for ``--resume``), ``model.pth`` (the
same without optimizer, what inference loads), ``train.json`` (loss and validation history),
``loss.png``, ``train_config.yaml``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

from ..errors import ConfigError, InputError, OmslamError, UntrustedCheckpoint
from ..geometry import backproject
from ..io import ensure_writable_dir, write_json, write_text
from . import checkpoints
from .classes import SYMMETRIES
from .dataset import Dataset, frame_truth
from .observation import ObjectObservation, mask_box, sample
from .preprocess import noc_inputs, resize_frame


@dataclass
class TrainConfig:
    network: str = "noc"  # noc | objectid
    preset: str = "cpu_small"  # network preset (nocnet.NOC_PRESETS / idnet.ID_PRESETS)
    iterations: int = 2000
    batch: int = 2
    optimizer: str = "adam"  # adam | sgd (the paper: SGD, lr 0.005 NOC / 1e-4 identification, momentum 0.9)
    lr: float = 2e-4
    momentum: float = 0.9
    weight_decay: float = 1e-4
    warmup: int = 100
    save_every: int = 100
    val_every: int = 500
    val_frames: int = 16
    min_gap: int = 10  # identification: positives at least this many frames apart (the paper: 100 on ScanNet)
    seed: int = 0
    threads: int = 0  # torch threads (0 = torch's default)
    network_overrides: dict = field(default_factory=dict)  # fields of the preset's network config to change

    def to_dict(self) -> dict:
        return asdict(self)

    def check(self) -> None:
        """Every number in range (a learning rate of 0 trained nothing and said nothing; a negative
        one, a negative seed or thread count stopped with a traceback)."""
        if self.optimizer not in ("adam", "sgd"):
            raise ConfigError("optimizer", f"unknown optimizer {self.optimizer!r}; choose adam or sgd")
        if not (np.isfinite(self.lr) and self.lr > 0):
            raise ConfigError("lr", f"must be a positive number, got {self.lr}")
        for name in ("momentum", "weight_decay"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ConfigError(name, f"must be a number >= 0, got {getattr(self, name)}")
        for name, low in (("iterations", 1), ("batch", 1), ("save_every", 1), ("val_every", 1), ("val_frames", 1)):
            if getattr(self, name) < low:
                raise ConfigError(name, f"must be at least {low}, got {getattr(self, name)}")
        for name in ("warmup", "min_gap", "seed", "threads"):
            if getattr(self, name) < 0:
                raise ConfigError(name, f"must be at least 0, got {getattr(self, name)}")


TRAIN_PRESETS = {
    "noc-cpu": TrainConfig(),
    "noc-paper": TrainConfig(
        preset="release",
        iterations=120_000,
        batch=4,
        optimizer="sgd",
        lr=0.005,
        warmup=1000,
        save_every=5000,
        val_every=5000,
    ),
    # AdamW 1e-3 let the unnormalized embeddings blow up (BENCHMARKS.md); 1e-4 trains.
    "objectid-cpu": TrainConfig(network="objectid", lr=1e-4, batch=8),
    "objectid-paper": TrainConfig(
        network="objectid",
        preset="release",
        iterations=50_000,
        batch=8,
        optimizer="sgd",
        lr=1e-4,
        warmup=0,
        min_gap=100,
        save_every=5000,
        val_every=5000,
    ),
}


# ----------------------------------------------------------------------------------------- NOC targets

MIN_MASK_PIXELS = 16


def noc_example(frame, obs: list[ObjectObservation], scale: float) -> tuple[dict, dict]:
    """Network inputs and targets (see ``losses``) of one frame at ``scale``."""
    color, depth = resize_frame(frame.color, frame.depth, scale)
    h, w = depth.shape
    K = frame.K.copy()
    K[:2] *= scale
    size = (w, h)
    noc_img = np.zeros((h, w, 3), np.float32)
    inst = np.zeros((h, w), np.int64)
    boxes: list[np.ndarray] = []
    labels, masks, scales, syms, poses = [], [], [], [], []
    for o in obs:
        m = cv2.resize(o.mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
        if m.sum() < MIN_MASK_PIXELS:
            continue
        noc = cv2.resize(np.ascontiguousarray(o.noc, dtype=np.float32), size, interpolation=cv2.INTER_NEAREST)
        truth = ObjectObservation(o.cls, o.class_id, m, noc, o.scale, o.symmetry)
        pose = truth.pose if sample(truth, depth, K) else None
        n = len(boxes)
        noc_img[m] = noc[m]
        inst[m] = n + 1
        boxes.append(mask_box(m))
        labels.append(o.class_id + 1)
        masks.append(m)
        scales.append(np.abs(o.scale))
        syms.append(SYMMETRIES.index(o.symmetry))
        poses.append(pose if pose is not None else np.full((4, 4), np.nan))
    pts = camera_points(depth, K)
    t = {
        "boxes": torch.tensor(np.array(boxes, np.float32).reshape(-1, 4)),
        "labels": torch.tensor(labels, dtype=torch.int64),
        "masks": torch.from_numpy(np.array(masks, np.uint8).reshape(-1, h, w)),
        "noc": torch.from_numpy(noc_img).permute(2, 0, 1).contiguous(),
        "instance_map": torch.from_numpy(inst),
        "scales": torch.tensor(np.array(scales, np.float32).reshape(-1, 3)),
        "symmetry": torch.tensor(syms, dtype=torch.int64),
        "points": torch.from_numpy(pts.astype(np.float32)).permute(2, 0, 1).contiguous(),
        "poses": torch.tensor(np.array(poses, np.float32).reshape(-1, 4, 4)),
    }
    return noc_inputs(color, depth), t


def camera_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Back-projected depth per pixel [H x W x 3] (zeros where depth is invalid), integer pixels."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    return backproject(u.ravel().astype(float), v.ravel().astype(float), depth.ravel().astype(float), K).reshape(
        h, w, 3
    )


# ------------------------------------------------------------------------------------------- training


def _optimizer(conf: TrainConfig, params):
    """All parameters updated in one call per operation (``foreach``), which torch picks by itself
    only on a GPU: on the CPU the cpu_small NOC network's AdamW step took 0.123 s looping over its
    121 parameters and 0.056 s at once, with bitwise the same parameters after 3 steps."""
    params = [p for p in params if p.requires_grad]
    if conf.optimizer == "sgd":
        return torch.optim.SGD(params, lr=conf.lr, momentum=conf.momentum, weight_decay=conf.weight_decay, foreach=True)
    # "adam": check() refused the others
    return torch.optim.AdamW(params, lr=conf.lr, weight_decay=conf.weight_decay, foreach=True)


def _lr_at(conf: TrainConfig, step: int) -> float:
    warm = min(1.0, (step + 1) / conf.warmup) if conf.warmup else 1.0
    return conf.lr * warm


def _override(net_conf, changes: dict):
    from dataclasses import fields

    names = {f.name for f in fields(net_conf)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise OmslamError("network option", f"unknown field(s) {', '.join(unknown)}")
    try:
        return type(net_conf).from_dict({**net_conf.to_dict(), **changes})
    except (TypeError, ValueError) as e:
        raise OmslamError("network option", str(e)) from None


def _construct(cls, net_conf):
    try:
        return cls(net_conf)
    except ValueError as e:
        raise OmslamError("network option", str(e)) from None


def build_network(conf: TrainConfig):
    if conf.network == "noc":
        from .nocnet import NOC_PRESETS, NOCNet

        if conf.preset not in NOC_PRESETS:
            raise ConfigError("network_preset", f"unknown NOC preset {conf.preset!r}; choose {', '.join(NOC_PRESETS)}")
        return _construct(NOCNet, _override(NOC_PRESETS[conf.preset], conf.network_overrides))
    if conf.network == "objectid":
        from .idnet import ID_PRESETS, IDNet

        if conf.preset not in ID_PRESETS:
            raise ConfigError(
                "network_preset", f"unknown identification preset {conf.preset!r}; choose {', '.join(ID_PRESETS)}"
            )
        return _construct(IDNet, _override(ID_PRESETS[conf.preset], conf.network_overrides))
    raise OmslamError("network", f"unknown network {conf.network!r}; choose noc or objectid")


def noc_step_losses(model, ds: Dataset, batch: list[tuple[int, int]]) -> dict[str, torch.Tensor]:
    inputs, targets = [], []
    for item in batch:
        frame, obs = frame_truth(ds, item)
        x, t = noc_example(frame, obs, model.conf.input_scale)
        inputs.append(x)
        targets.append(t)
    return model(inputs, targets)


def id_step_losses(model, ds: Dataset, index: InstanceIndex, rng: np.random.Generator, batch: int):
    from .losses import triplet_loss

    triplets = [index.triplet(rng) for _ in range(batch)]
    rgb, dep, msk = [], [], []
    for role in range(3):
        for tri in triplets:
            r, d, m = index.crop(ds, tri[role], model.conf)
            rgb.append(r)
            dep.append(d)
            msk.append(m)
    emb = model(torch.cat(rgb), torch.cat(dep), torch.cat(msk))
    a, p, n = emb.split(batch)
    return {"loss_triplet": triplet_loss(a, p, n, model.conf.margin)}


class InstanceIndex:
    """Every (sequence, frame, observation) of the dataset with its instance id, for triplets."""

    def __init__(self, ds: Dataset, min_gap: int, min_pixels: int = 200):
        self.entries = []  # (seq, frame, obs index, instance, class)
        for s, k in ds.items:
            _, obs = frame_truth(ds, (s, k))
            for i, o in enumerate(obs):
                if o.mask.sum() >= min_pixels and o.instance is not None:
                    self.entries.append((s, k, i, o.instance, o.class_id))
        if len(self.entries) < 2:
            raise OmslamError("training data", "fewer than two object observations: nothing to learn identities from")
        self.min_gap = min_gap
        self.by_instance: dict[tuple[int, int], list[int]] = {}
        for e, (s, _, _, inst, _) in enumerate(self.entries):
            self.by_instance.setdefault((s, inst), []).append(e)

    def triplet(self, rng: np.random.Generator) -> tuple[int, int, int]:
        """(anchor, positive, negative) entry indices: positive = same instance, preferably at least
        min_gap frames away (else the farthest); negative = same sequence and class if possible."""
        a = int(rng.integers(len(self.entries)))
        s, k, _, inst, cls = self.entries[a]
        same = [e for e in self.by_instance[(s, inst)] if e != a]
        if not same:
            same = [a]
        far = [e for e in same if abs(self.entries[e][1] - k) >= self.min_gap]
        p = int(rng.choice(far)) if far else max(same, key=lambda e: abs(self.entries[e][1] - k))
        pools = (
            [e for e, x in enumerate(self.entries) if x[0] == s and x[4] == cls and x[3] != inst],
            [e for e, x in enumerate(self.entries) if x[0] == s and x[3] != inst],
            [e for e, x in enumerate(self.entries) if (x[0], x[3]) != (s, inst)],
        )
        pool = next((q for q in pools if q), [a])
        return a, p, int(rng.choice(pool))

    def crop(self, ds: Dataset, entry: int, conf):
        """The identification network's inputs for one entry (see ``idnet.crops``)."""
        from .idnet import crops

        s, k, i, _, _ = self.entries[entry]
        frame, obs = frame_truth(ds, (s, k))
        o = obs[i]
        return crops(conf, frame.color, frame.depth, mask_box(o.mask)[None], o.mask[None])


def train(
    conf: TrainConfig, data: Dataset, out: Path, val: Dataset | None = None, resume: bool = False, progress=None
) -> dict:
    # Long by design: the step loop with its seeding, checkpoints and validation kept together, so
    # that an interrupted and resumed run visibly repeats the uninterrupted one.
    """Train, checkpointing every ``save_every`` steps; ``resume`` continues from ``out/last.pth``."""
    conf.check()
    if conf.threads:
        torch.set_num_threads(conf.threads)
    torch.manual_seed(conf.seed)
    model = build_network(conf)  # before the folder: a bad network option leaves nothing behind
    _claim(out, resume)
    opt = _optimizer(conf, model.parameters())
    step, history = 0, []
    last = out / "last.pth"
    saved_at = None  # the step last.pth holds, where this training knows it
    if resume and last.is_file():
        model, opt, step, history = _resumed(conf, model, last)
        saved_at = step
    write_text(
        out / "train_config.yaml",
        yaml.safe_dump({"train": conf.to_dict(), "network": model.conf.to_dict()}, sort_keys=False),
    )
    index = InstanceIndex(data, conf.min_gap) if conf.network == "objectid" else None
    model.train()
    task = progress.add_task(f"train {conf.network}", total=conf.iterations, completed=step) if progress else None
    while step < conf.iterations:
        # Every step draws from generators seeded by (seed, step), so a resumed run repeats exactly.
        rng = np.random.default_rng([conf.seed, step])
        torch.manual_seed(conf.seed * 1_000_003 + step)
        for g in opt.param_groups:
            g["lr"] = _lr_at(conf, step)
        if conf.network == "noc":
            batch = [data.items[int(i)] for i in rng.integers(len(data.items), size=conf.batch)]
            losses = noc_step_losses(model, data, batch)
        else:
            assert index is not None
            losses = id_step_losses(model, data, index, rng, conf.batch)
        total = sum(losses.values(), torch.zeros(()))
        if not torch.isfinite(total):
            raise OmslamError(out, f"loss became {float(total)} at step {step}; lower --lr")
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        step += 1
        history.append(
            {"step": step, "loss": float(total.detach()), **{k: float(v.detach()) for k, v in losses.items()}}
        )
        if val is not None and (step % conf.val_every == 0 or step == conf.iterations):
            from .evaluate import evaluate_id, evaluate_noc

            model.eval()
            if conf.network == "noc":
                metrics = evaluate_noc(model, val, conf.val_frames)
            else:
                metrics = evaluate_id(model, val, conf.val_frames, conf.min_gap)
            model.train()
            history.append({"step": step, "validation": metrics})
        if step % conf.save_every == 0 or step == conf.iterations:
            _save(out, conf, model, opt, step, history)
            saved_at = step
        if progress:
            progress.update(task, completed=step, description=f"train {conf.network} loss {float(total.detach()):.3f}")
    if saved_at != step:  # not read back to see: a release-sized last.pth is 600 MB
        _save(out, conf, model, opt, step, history)
    return {"step": step, "history": history, "out": str(out)}


def _resumed(conf: TrainConfig, built, last: Path):
    """(model, optimizer, step, history) as the training that wrote ``last`` left them; ``built``
    is this training's own network, whose class and config class the file's are read as."""
    try:
        ck = checkpoints.read(last)
    except UntrustedCheckpoint:
        # omslam train writes only tensors and plain values, so this file came from elsewhere.
        raise InputError(
            last,
            "was not written by omslam train (it needs code to unpickle); remove it or train into a new folder",
        ) from None
    if ck.get("kind") != conf.network:
        raise OmslamError(last, f"holds a {ck.get('kind')} network, not {conf.network}")
    cls, resumed = type(built), type(built.conf).from_dict(ck["config"])
    model, _ = checkpoints.built_and_loaded(lambda: cls(resumed), ck["model"], source=last)
    opt = _optimizer(conf, model.parameters())
    if "optimizer" in ck:
        opt.load_state_dict(ck["optimizer"])
    return model, opt, int(ck["step"]), list(ck.get("history", []))


# Written first (train_config.yaml) and at each checkpoint (train.json): a folder with either is
# an earlier training's, which this one may overwrite.
TRAIN_MARKERS = ("train_config.yaml", "train.json")


def _claim(out: Path, resume: bool) -> None:
    """Refuse a folder that holds files and is not an earlier training's: its model.pth, last.pth
    or loss.png would be overwritten (a user's own model.pth was). One that ``resume`` is to
    continue from (its last.pth) is named a training's by the user; last.pth is checked then."""
    markers = (*TRAIN_MARKERS, "last.pth") if resume else TRAIN_MARKERS
    if out.is_dir() and not any((out / name).is_file() for name in markers):
        held = sorted(p.name for p in out.iterdir())
        if held:
            raise InputError(
                out, f"is not empty and not an omslam train folder (it holds {held[0]!r}); train into a new folder"
            )
    ensure_writable_dir(out)


def _save(out: Path, conf: TrainConfig, model, opt, step: int, history: list) -> None:
    cfg = model.conf.to_dict()
    checkpoints.save(out / "last.pth", conf.network, cfg, model, step, opt, history)
    checkpoints.save(out / "model.pth", conf.network, cfg, model, step, None, history)
    write_json(out / "train.json", {"config": conf.to_dict(), "network": cfg, "history": history})
    plot_losses(history, out / "loss.png")


def plot_losses(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io import atomic_path

    steps = [h for h in history if "loss" in h]
    if not steps:
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    keys = sorted({k for h in steps for k in h if k.startswith("loss")})
    window = max(1, len(steps) // 50)
    for k in keys:
        y = np.array([h.get(k, np.nan) for h in steps])
        if window > 1:
            y = np.convolve(np.nan_to_num(y), np.ones(window) / window, mode="valid")
        ax.plot(np.arange(len(y)) + window, y, label=k, lw=1.5 if k == "loss" else 0.8)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("symlog", linthresh=1e-2)  # triplet losses reach 0
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
