"""Checkpoints of the two networks: the authors' released files and omslam's own.

Released files:
- ``model_sym.pth``: a torch file whose ``model`` entry is a Detectron2 state dict of the NOC network;
  ``detectron2_to_omslam`` maps its names onto ``NOCNet`` (class rows reordered so background comes
  first, background rows added to the box regression and mask predictor).
- ``all_5/``: ``config.yaml`` + ``last_model.pth`` of the identification network; its names already
  match ``IDNet``; the folder's config decides the background/depth branches and the crop context.

omslam's own format (what ``omslam train`` writes), a dict:
``{"format": "omslam-checkpoint", "version": 1, "kind": "noc" | "objectid", "config": {...},
"model": state_dict, "step": int, "optimizer": state_dict (optional), "history": [...]}``.

Every file is read with ``torch.load(weights_only=True)``; a file that needs arbitrary code to
unpickle is refused unless the caller trusts it. A load reports every missing, unexpected and
mis-shaped tensor and fails on any of them unless a partial load is asked for.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import torch
import yaml
from torch import Tensor, nn

from ..errors import OmslamError, UntrustedCheckpoint
from ..io import atomic_path

FORMAT = "omslam-checkpoint"
VERSION = 1
GET_WEIGHTS = (
    "get the authors' release (ObjectMatch on GitHub: model_sym.pth and the all_5/ folder) or train "
    "your own with `omslam train noc` / `omslam train objectid`"
)


@dataclass
class LoadReport:
    missing: list[str] = field(default_factory=list)  # parameters the file does not provide
    unexpected: list[str] = field(default_factory=list)  # file tensors no parameter takes
    mismatched: list[tuple[str, tuple, tuple]] = field(default_factory=list)  # (key, expected, file)
    filled: list[str] = field(default_factory=list)  # rows added by the key map (background rows)
    loaded: int = 0

    @property
    def complete(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def lines(self) -> list[str]:
        out = [f"loaded {self.loaded} tensors"]
        out += [f"missing: {k}" for k in self.missing]
        out += [f"unexpected: {k}" for k in self.unexpected]
        out += [f"mis-shaped: {k} (model {list(a)}, file {list(b)})" for k, a, b in self.mismatched]
        out += [f"filled by the key map: {k}" for k in self.filled]
        return out

    def summary(self) -> str:
        return f"{len(self.missing)} missing, {len(self.unexpected)} unexpected, {len(self.mismatched)} mis-shaped" + (
            f" (first: {(self.missing + self.unexpected + [m[0] for m in self.mismatched])[0]})"
            if not self.complete
            else ""
        )


# ---------------------------------------------------------------------------------------------- reading


def _load_failure(e: Exception) -> str:
    """The informative part of torch.load's failure: the unpickler's own complaint, not its advice."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    detail = next((line for line in lines if line.startswith("Unsupported")), None)
    if detail is None and lines and not lines[0].startswith("Weights only load failed"):
        detail = lines[0]
    return (detail or type(e).__name__)[:100]


def read(path: str | Path, trust: bool = False) -> dict:
    """The checkpoint's top-level dict, loaded without running code unless ``trust``."""
    path = Path(path)
    if path.is_dir():
        raise OmslamError(path, "is a folder; expected a checkpoint file here")
    if not path.is_file():
        raise OmslamError(path, f"checkpoint not found; {GET_WEIGHTS}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=not trust)
    except Exception as e:  # noqa: BLE001 - torch raises several types for bad pickles
        text = str(e)
        # Only a pickle that names a class or function needs code; random bytes, text, a truncated
        # or empty file fail on an opcode or the archive and are simply not checkpoints.
        needs = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        if not trust and needs:
            raise UntrustedCheckpoint(
                path, f"needs arbitrary code to unpickle (it holds a {needs.group(1)}, not only tensors); refused"
            ) from None
        raise OmslamError(
            path, f"not a readable torch checkpoint (corrupt, truncated or another format: {_load_failure(e)})"
        ) from None
    if isinstance(obj, dict) and all(isinstance(v, Tensor) for v in obj.values()) and obj:
        obj = {"model": obj}
    if not isinstance(obj, dict) or not isinstance(obj.get("model"), dict):
        raise OmslamError(path, "no state dict found (expected a dict with a 'model' entry)")
    return obj


def resolve(path: str | Path) -> Path:
    """What a path names: a file as is; the release's identification folder (it holds
    last_model.pth, and its config.yaml matters) as is; any other folder by the checkpoint inside
    (model_sym.pth, or the model.pth that ``omslam train`` writes)."""
    path = Path(path)
    if not path.is_dir() or (path / "last_model.pth").is_file():
        return path
    for name in ("model_sym.pth", "model.pth"):
        if (path / name).is_file():
            return path / name
    raise OmslamError(path, "no checkpoint in this folder (last_model.pth, model_sym.pth or model.pth)")


def kind_of(ckpt: dict) -> str:
    """noc-detectron2 | objectid-release | noc | objectid (omslam's own)."""
    if ckpt.get("format") == FORMAT:
        return str(ckpt.get("kind"))
    keys = ckpt["model"].keys()
    if any(k.startswith("backbone.bottom_up.") for k in keys):
        return "noc-detectron2"
    if any(k.startswith("fg_net.") for k in keys):
        return "objectid-release"
    return "unknown"


# ------------------------------------------------------------------------------------- Detectron2 key map

_RES = re.compile(r"^(\w*backbone)\.bottom_up\.res(\d)\.(\d+)\.(conv\d|shortcut)(\.norm)?\.(\w+)$")
_STEM = re.compile(r"^(\w*backbone)\.bottom_up\.stem\.conv1(\.norm)?\.(\w+)$")
_FPN = re.compile(r"^(\w*backbone)\.fpn_(lateral|output)(\d)\.(\w+)$")
_MASK_FCN = re.compile(r"^roi_heads\.mask_head\.mask_fcn(\d)\.(\w+)$")
_DIRECT = {
    "proposal_generator.rpn_head.conv.": "rpn.head.conv.0.0.",
    "proposal_generator.rpn_head.objectness_logits.": "rpn.head.cls_logits.",
    "proposal_generator.rpn_head.anchor_deltas.": "rpn.head.bbox_pred.",
    "roi_heads.box_head.fc1.": "roi_heads.box_head.fc6.",
    "roi_heads.box_head.fc2.": "roi_heads.box_head.fc7.",
    "roi_heads.mask_head.deconv.": "roi_heads.mask_predictor.conv5_mask.",
    "roi_heads.noc_head.": "roi_heads.noc_head.",
}


def detectron2_name(key: str) -> str | None:
    """omslam's name for a Detectron2 key whose tensor needs no reordering; None if unknown."""
    if m := _STEM.match(key):
        bb, norm, leaf = m.groups()
        return f"{bb}.body.{'bn1' if norm else 'conv1'}.{leaf}"
    if m := _RES.match(key):
        bb, stage, block, part, norm, leaf = m.groups()
        base = f"{bb}.body.layer{int(stage) - 1}.{block}."
        if part == "shortcut":
            return base + ("downsample.1." if norm else "downsample.0.") + leaf
        return base + (f"bn{part[-1]}." if norm else f"{part}.") + leaf
    if m := _FPN.match(key):
        bb, kind, level, leaf = m.groups()
        blocks = "inner_blocks" if kind == "lateral" else "layer_blocks"
        return f"{bb}.fpn.{blocks}.{int(level) - 2}.0.{leaf}"
    if m := _MASK_FCN.match(key):
        k, leaf = m.groups()
        return f"roi_heads.mask_head.{int(k) - 1}.0.{leaf}"
    for old, new in _DIRECT.items():
        if key.startswith(old):
            return new + key[len(old) :]
    return None


def _background_first(t: Tensor) -> Tensor:
    """Detectron2 classifier rows [c0..c8, bg] -> torchvision's [bg, c0..c8]."""
    return torch.cat([t[-1:], t[:-1]], dim=0)


def _with_background_rows(t: Tensor, rows: int) -> Tensor:
    """Class-specific rows without background -> zero background rows first (never used at inference:
    torchvision drops the background class before it reads these)."""
    return torch.cat([t.new_zeros((rows,) + tuple(t.shape[1:])), t], dim=0)


def detectron2_to_omslam(state: dict[str, Tensor]) -> tuple[dict[str, Tensor], list[str], list[str]]:
    """Returns (mapped state dict, Detectron2 keys with no rule, omslam keys filled with added rows)."""
    out: dict[str, Tensor] = {}
    unknown: list[str] = []
    filled: list[str] = []
    for key, t in state.items():
        if key.startswith("roi_heads.box_predictor.cls_score."):
            out["roi_heads.box_predictor.cls_score." + key.rsplit(".", 1)[1]] = _background_first(t)
        elif key.startswith("roi_heads.box_predictor.bbox_pred."):
            name = "roi_heads.box_predictor.bbox_pred." + key.rsplit(".", 1)[1]
            out[name] = _with_background_rows(t, 4)
            filled.append(name)
        elif key.startswith("roi_heads.mask_head.predictor."):
            name = "roi_heads.mask_predictor.mask_fcn_logits." + key.rsplit(".", 1)[1]
            out[name] = _with_background_rows(t, 1)
            filled.append(name)
        elif (mapped := detectron2_name(key)) is not None:
            out[mapped] = t
        else:
            unknown.append(key)
    return out, unknown, filled


# ---------------------------------------------------------------------------------------------- loading


def load_state(
    model: nn.Module,
    state: dict[str, Tensor],
    unknown: list[str] | None = None,
    filled: list[str] | None = None,
    partial: bool = False,
    source: str | Path = "checkpoint",
) -> LoadReport:
    """Load ``state`` into ``model``, reporting every difference; raises unless complete or ``partial``."""
    own = model.state_dict()
    rep = LoadReport(unexpected=sorted(unknown or []), filled=sorted(filled or []))
    take = {}
    for k, t in state.items():
        if k not in own:
            rep.unexpected.append(k)
        elif tuple(own[k].shape) != tuple(t.shape):
            rep.mismatched.append((k, tuple(own[k].shape), tuple(t.shape)))
        else:
            take[k] = t
    rep.missing = sorted(k for k in own if k not in state)
    rep.unexpected.sort()
    if not rep.complete and not partial:
        raise OmslamError(
            source,
            f"does not fit the network: {rep.summary()}; "
            "run `omslam checkpoints check` for the full list, or pass --partial-load",
        )
    model.load_state_dict(take, strict=False)
    rep.loaded = len(take)
    return rep


# The initializers torch's and torchvision's layers call while they are built.
_INITIALIZERS = (
    "uniform_",
    "normal_",
    "trunc_normal_",
    "constant_",
    "ones_",
    "zeros_",
    "kaiming_uniform_",
    "kaiming_normal_",
    "xavier_uniform_",
    "xavier_normal_",
)


@contextmanager
def _initialization_skipped() -> Iterator[None]:
    """Layers built inside keep the uninitialized memory of their parameters (not thread-safe: it
    swaps torch.nn.init's functions, which layers look up when they are built)."""
    saved = {name: getattr(nn.init, name) for name in _INITIALIZERS}
    try:
        for name in saved:
            setattr(nn.init, name, lambda tensor, *_, **__: tensor)
        yield
    finally:
        for name, fn in saved.items():
            setattr(nn.init, name, fn)


def built_and_loaded(
    build: Callable[[], nn.Module],
    state: dict[str, Tensor],
    unknown: list[str] | None = None,
    filled: list[str] | None = None,
    partial: bool = False,
    source: str | Path = "checkpoint",
    report_only: bool = False,
) -> tuple[nn.Module, LoadReport]:
    """``build()`` with ``state`` loaded (``load_state``). The network is built without its random
    initialization, which the load overwrites anyway (the release's NOC network: 1.4 s -> 0.03 s).
    Only a ``partial`` load of a state that lacks some of the network is built again, with it, for
    what the state lacks; a load that is not partial raises then, with nothing built again.
    ``report_only``: the report is wanted, not the network, which is never built again (what the
    state lacks holds whatever memory it got)."""
    with _initialization_skipped():
        model = build()
    own = model.state_dict()
    lacking = any(k not in state or tuple(state[k].shape) != tuple(t.shape) for k, t in own.items())
    if lacking and partial and not report_only:
        model = build()
    return model, load_state(model, state, unknown, filled, partial, source)


def noc_config_for(state: dict[str, Tensor]):
    """The release configuration with the modalities whose backbones the file holds."""
    from dataclasses import replace

    from .nocnet import NOC_PRESETS

    mods = ["color"] + [m for m in ("depth", "normal") if any(k.startswith(f"{m}_backbone.") for k in state)]
    return replace(NOC_PRESETS["release"], modalities=tuple(mods))


def load_noc(
    path: str | Path, trust: bool = False, partial: bool = False, ckpt: dict | None = None, report_only: bool = False
):
    """(NOCNet in eval mode, LoadReport) from a released Detectron2 file or an omslam checkpoint;
    ``ckpt``: the file's contents when already read; ``report_only``: see ``built_and_loaded``."""
    from .nocnet import NOCNet, NOCNetConfig

    path = resolve(path)
    ckpt = ckpt if ckpt is not None else read(path, trust)
    kind = kind_of(ckpt)
    if kind == "noc-detectron2":
        state, unknown, filled = detectron2_to_omslam(ckpt["model"])
        conf = noc_config_for(ckpt["model"])
    elif kind == "noc":
        state, unknown, filled = ckpt["model"], [], []
        conf = NOCNetConfig.from_dict(ckpt["config"])
    else:
        raise OmslamError(path, f"not a NOC network checkpoint (looks like: {kind})")
    model, rep = built_and_loaded(lambda: NOCNet(conf), state, unknown, filled, partial, path, report_only)
    return model.eval(), rep


# Options of the release's objectid config.yaml this implementation cannot honour.
_UNSUPPORTED = {
    ("INPUT", "NORMAL"): True,
    ("MODEL", "LARGE_FC"): True,
    ("DATA", "KEEP_RATIO"): True,
    ("MODEL", "NORMALIZE_EMBED"): True,
}


def id_config_from_release(cfg: dict, source: Path):
    """IDNetConfig from the release folder's config.yaml (INPUT.BG_INPUT / DEPTH, DATA.BOX_SCALE /
    NORMALIZED_DEPTH, MODEL.DEPTH / EMBED_DIM / GLOBAL_POOL_TYPE / FREEZE_BN)."""
    from .idnet import IDNetConfig

    for (sec, key), bad in _UNSUPPORTED.items():
        if (cfg.get(sec) or {}).get(key) == bad:
            raise OmslamError(source, f"{sec}.{key}: {bad} is not supported by omslam's identification network")
    inp, data, mdl = cfg.get("INPUT") or {}, cfg.get("DATA") or {}, cfg.get("MODEL") or {}
    return IDNetConfig(
        trunk=f"resnet{int(mdl.get('DEPTH', 18))}",
        norm="frozen" if mdl.get("FREEZE_BN", True) else "batch",
        background=bool(inp.get("BG_INPUT", True)),
        depth=bool(inp.get("DEPTH", True)),
        embedding_dim=int(mdl.get("EMBED_DIM", 1024)),
        box_scale=float(data.get("BOX_SCALE", 5.0)),
        normalized_depth=bool(data.get("NORMALIZED_DEPTH", True)),
        global_pool=str(mdl.get("GLOBAL_POOL_TYPE", "max")).lower(),
    )


def id_config_for(state: dict[str, Tensor]):
    from .idnet import IDNetConfig

    return IDNetConfig(
        background=any(k.startswith("bg_net.") for k in state), depth=any(k.startswith("fg_net_depth.") for k in state)
    )


def load_id(
    path: str | Path, trust: bool = False, partial: bool = False, ckpt: dict | None = None, report_only: bool = False
):
    """(IDNet in eval mode, LoadReport) from the release folder (config.yaml + last_model.pth), a bare
    release .pth (branches inferred from its keys) or an omslam checkpoint; ``ckpt``: the weight
    file's contents when already read; ``report_only``: see ``built_and_loaded``."""
    from .idnet import IDNet, IDNetConfig

    path = resolve(path)
    if path.is_dir():
        cfg_path, file = path / "config.yaml", path / "last_model.pth"
        if not cfg_path.is_file() or not file.is_file():
            raise OmslamError(path, "expected config.yaml and last_model.pth in this folder")
        try:
            cfg = yaml.safe_load(cfg_path.read_text()) or {}
        except yaml.YAMLError as e:
            raise OmslamError(cfg_path, f"not valid YAML ({str(e).splitlines()[0]})") from None
        conf = id_config_from_release(cfg, cfg_path)
        ckpt = ckpt if ckpt is not None else read(file, trust)
    else:
        file, ckpt = path, (ckpt if ckpt is not None else read(path, trust))
        kind = kind_of(ckpt)
        if kind == "objectid":
            conf = IDNetConfig.from_dict(ckpt["config"])
        elif kind == "objectid-release":
            conf = id_config_for(ckpt["model"])
        else:
            raise OmslamError(path, f"not an identification network checkpoint (looks like: {kind})")
    model, rep = built_and_loaded(
        lambda: IDNet(conf), ckpt["model"], partial=partial, source=file, report_only=report_only
    )
    return model.eval(), rep


# ---------------------------------------------------------------------------------------------- writing


def save(
    path: str | Path,
    kind: str,
    config: dict,
    model: nn.Module,
    step: int = 0,
    optimizer=None,
    history: list | None = None,
) -> None:
    """omslam's own checkpoint, written atomically (loads with weights_only=True)."""
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "kind": kind,
        "config": config,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "step": int(step),
        "history": history or [],
    }
    if optimizer is not None:
        payload["optimizer"] = optimizer.state_dict()
    with atomic_path(Path(path)) as tmp:
        torch.save(payload, tmp)


def describe(path: str | Path, trust: bool = False) -> dict:
    """What a checkpoint file or release folder holds and whether it loads completely."""
    path = resolve(path)
    if path.is_dir():  # the release's identification folder
        ckpt, kind = read(path / "last_model.pth", trust), "objectid-release"
    else:
        ckpt = read(path, trust)
        kind = kind_of(ckpt)
    tensors = ckpt["model"]
    info = {
        "path": str(path),
        "kind": kind,
        "tensors": len(tensors),
        "values": int(sum(t.numel() for t in tensors.values() if isinstance(t, Tensor))),
        "prefixes": sorted({k.split(".")[0] for k in tensors}),
        "extra_entries": sorted(k for k in ckpt if k != "model"),
    }
    if ckpt.get("format") == FORMAT:
        info["config"], info["step"] = ckpt.get("config"), ckpt.get("step")
    loader = load_noc if kind in ("noc", "noc-detectron2") else load_id if kind.startswith("objectid") else None
    if loader is None:
        info["loads"], info["report"] = False, ["neither a NOC nor an identification network"]
        return info
    _, rep = loader(path, trust, partial=True, ckpt=ckpt, report_only=True)
    info["loads"], info["report"] = rep.complete, rep.lines()
    return info
