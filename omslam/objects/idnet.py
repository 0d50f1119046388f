"""The object identification network: an embedding per detection, to match objects across frames.

Four ResNet-18 trunks without weight sharing (foreground / background x colour / depth), summed per
branch, concatenated [B x 1024 x 7 x 7] -> MaxPool 2 -> conv 2x2 to 2048 -> global max pool ->
ReLU -> Linear 1024. Embeddings are not normalized; distances are mean squared differences.

Inputs per detection: a crop around the box scaled by the context factor (clamped to the image),
resized to 224 x 224: RGB in [0, 1] and jet_r of depth / (frame's maximum depth), each split into
foreground (inside the mask) and background.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch
import torchvision
from torch import Tensor, nn
from torchvision.ops import FrozenBatchNorm2d

from ..errors import ConfigError
from .preprocess import DEPTH_COLOUR_RANGE_M, colour_depth


@dataclass
class IDNetConfig:
    trunk: str = "resnet18"  # resnet18 (release) | resnet34 | resnet50
    norm: str = "frozen"  # frozen (release) | batch
    background: bool = True  # the bg_net branches (all_5 has them)
    depth: bool = True
    embedding_dim: int = 1024
    box_scale: float = 5.0  # context factor of the crop
    crop_size: int = 224
    normalized_depth: bool = True  # jet_r of depth / frame max (else / 10 m)
    global_pool: str = "max"  # max | avg
    margin: float = 1.0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> IDNetConfig:
        return cls(**d)


ID_PRESETS = {
    "release": IDNetConfig(),
    "cpu_small": IDNetConfig(norm="batch", crop_size=112),
}


def _trunk(conf: IDNetConfig) -> nn.Sequential:
    norm = (lambda c: FrozenBatchNorm2d(c, eps=1e-5)) if conf.norm == "frozen" else nn.BatchNorm2d
    build = getattr(torchvision.models, conf.trunk)
    r = build(weights=None, norm_layer=norm)
    return nn.Sequential(nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool), r.layer1, r.layer2, r.layer3, r.layer4)


class IDNet(nn.Module):
    def __init__(self, conf: IDNetConfig | None = None):
        super().__init__()
        self.conf = conf = conf or IDNetConfig()
        if conf.trunk not in ("resnet18", "resnet34", "resnet50"):
            raise ConfigError("trunk", f"unknown trunk {conf.trunk!r}; choose resnet18, resnet34 or resnet50")
        if conf.crop_size < 112:  # the head needs at least 4 x 4 trunk cells (stride 32)
            raise ConfigError("crop_size", f"must be at least 112, got {conf.crop_size}")
        self.fg_net = _trunk(conf)
        width = 2048 if conf.trunk == "resnet50" else 512
        if conf.depth:
            self.fg_net_depth = _trunk(conf)
        if conf.background:
            self.bg_net = _trunk(conf)
            if conf.depth:
                self.bg_net_depth = _trunk(conf)
        pool = nn.AdaptiveMaxPool2d(1) if conf.global_pool == "max" else nn.AdaptiveAvgPool2d(1)
        branches = 2 if conf.background else 1
        self.output = nn.Sequential(
            nn.MaxPool2d(2),
            nn.Conv2d(width * branches, width * 4, 2),
            pool,
            nn.ReLU(True),
            nn.Flatten(),
            nn.Linear(width * 4, conf.embedding_dim),
        )

    def forward(self, rgb: Tensor, depth: Tensor, mask: Tensor) -> Tensor:
        """rgb, depth [B x 3 x S x S] in [0, 1]; mask [B x 1 x S x S] bool -> embeddings [B x D]."""
        fg_m, bg_m = mask.float(), (~mask).float()
        fg = self.fg_net(rgb * fg_m)
        if self.conf.depth:
            fg = fg + self.fg_net_depth(depth * fg_m)
        feats = [fg]
        if self.conf.background:
            bg = self.bg_net(rgb * bg_m)
            if self.conf.depth:
                bg = bg + self.bg_net_depth(depth * bg_m)
            feats.append(bg)
        return self.output(torch.cat(feats, dim=1))


def crop_window(box, width: int, height: int, scale: float) -> tuple[int, int, int, int]:
    """The box (x0, y0, x1, y1) scaled about its centre by ``scale``, clamped to the image, rounded."""
    x0, y0, x1, y1 = (float(b) for b in box)
    cx, cy, w, h = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) * scale, (y1 - y0) * scale
    a, b = max(0.0, cx - w / 2), max(0.0, cy - h / 2)
    c, d = min(float(width), cx + w / 2), min(float(height), cy + h / 2)
    return int(round(a)), int(round(b)), max(int(round(c)), int(round(a)) + 1), max(int(round(d)), int(round(b)) + 1)


def crops(conf: IDNetConfig, color_rgb: np.ndarray, depth_m: np.ndarray, boxes, masks) -> tuple[Tensor, Tensor, Tensor]:
    """Network inputs for the detections of one frame: rgb, depth [N x 3 x S x S] in [0, 1] and
    mask [N x 1 x S x S]. ``boxes`` [N x 4] pixel boxes, ``masks`` [N x H x W] bool."""
    h, w = depth_m.shape
    s = conf.crop_size
    valid = depth_m[depth_m > 0]
    top = float(valid.max()) if conf.normalized_depth and valid.size else DEPTH_COLOUR_RANGE_M
    coloured = colour_depth(depth_m, top)
    rgb_out, depth_out, mask_out = [], [], []
    for box, mask in zip(boxes, masks):
        x0, y0, x1, y1 = crop_window(box, w, h, conf.box_scale)
        rgb_out.append(cv2.resize(color_rgb[y0:y1, x0:x1], (s, s), interpolation=cv2.INTER_CUBIC))
        depth_out.append(cv2.resize(coloured[y0:y1, x0:x1], (s, s), interpolation=cv2.INTER_CUBIC))
        m = cv2.resize(mask[y0:y1, x0:x1].astype(np.float32), (s, s), interpolation=cv2.INTER_LINEAR)
        mask_out.append(m > 0.5)

    def stack(ims):
        if not ims:
            return torch.zeros((0, 3, s, s))
        return torch.from_numpy(np.stack(ims)).permute(0, 3, 1, 2).float() / 255.0

    mk = torch.from_numpy(np.stack(mask_out))[:, None] if mask_out else torch.zeros((0, 1, s, s), dtype=torch.bool)
    return stack(rgb_out), stack(depth_out), mk
