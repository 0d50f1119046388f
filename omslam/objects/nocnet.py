"""The NOC prediction network: a multi-modal Mask R-CNN with NOC, scale and symmetry heads.

Built from torchvision parts (ResNet, FPN, RPN, RoIHeads, roi_align) switched to the Detectron2
behaviours the released ``model_sym.pth`` was trained with: stride in the 1x1 conv of each
bottleneck, frozen BN (eps 1e-5), anchors without rounding, aligned ROIAlign with sampling ratio 0
and Detectron2's FPN level assignment. Classes are 1..9 here (torchvision puts background first);
``checkpoints.py`` maps Detectron2's background-last rows onto that.

Shapes: images [B x 3 x H x W] (mean-subtracted BGR), features per level [B x C x H/s x W/s],
pooled ROI features [K x C x 16 x 16], NOCs [K x 3 x 32 x 32].
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
import torchvision
from torch import Tensor, nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import BackboneWithFPN
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.models.detection.roi_heads import (
    RoIHeads,
    fastrcnn_loss,
    maskrcnn_inference,
    maskrcnn_loss,
    paste_masks_in_image,
)
from torchvision.models.detection.rpn import RegionProposalNetwork, RPNHead
from torchvision.ops import FrozenBatchNorm2d, roi_align
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

from ..errors import ConfigError
from .classes import CLASSES
from .losses import noc_losses
from .preprocess import pixel_grid

MODALITIES = ("color", "depth", "normal")


@dataclass
class NOCNetConfig:
    """The release's architecture by default; ``cpu_small`` is a configuration for CPU experiments."""

    backbone: str = "resnet50"  # resnet50 (release) | resnet18
    norm: str = "frozen"  # frozen (release; needs pretrained statistics) | group (training from scratch)
    modalities: tuple[str, ...] = MODALITIES
    fpn_channels: int = 256
    box_fc: int = 1024
    head_channels: int = 256  # mask and NOC heads
    mlp_hidden: int = 1024  # scale and symmetry heads
    num_classes: int = len(CLASSES)
    input_scale: float = 1.0  # frames are resized by this before the network (the release: 640 x 480 as is)
    # inference, as the release
    score_threshold: float = 0.5
    nms_threshold: float = 0.3
    noc_mask_threshold: float = 0.4
    mask_threshold: float = 0.5
    detections_per_image: int = 100
    rpn_pre_nms: tuple[int, int] = (2000, 1000)  # train, test; per FPN level
    rpn_post_nms: tuple[int, int] = (1000, 1000)
    roi_batch_per_image: int = 512
    # losses (paper weights)
    loss_noc: float = 4.0
    loss_proc_rot: float = 2.0
    loss_proc_trans: float = 20.0
    loss_scale: float = 1.0
    loss_sym: float = 1.0
    procrustes_loss: bool = True

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NOCNetConfig:
        d = dict(d)
        for k in ("modalities", "rpn_pre_nms", "rpn_post_nms"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


NOC_PRESETS = {
    "release": NOCNetConfig(),
    "cpu_small": NOCNetConfig(
        backbone="resnet18",
        norm="group",
        fpn_channels=64,
        box_fc=256,
        head_channels=64,
        mlp_hidden=256,
        input_scale=0.5,
        rpn_pre_nms=(600, 300),
        rpn_post_nms=(300, 100),
        roi_batch_per_image=128,
    ),
}


def _norm_layer(kind: str):
    if kind == "frozen":
        return lambda c: FrozenBatchNorm2d(c, eps=1e-5)
    if kind == "group":
        return lambda c: nn.GroupNorm(min(32, c // 4), c)
    raise ConfigError("norm", f"unknown norm {kind!r}; choose frozen or group")


def resnet_fpn(conf: NOCNetConfig) -> BackboneWithFPN:
    """ResNet + FPN (p2..p6). For bottleneck ResNets the stride moves into the 1x1 conv (Detectron2's
    STRIDE_IN_1X1), which changes what the released weights compute."""
    builders = {"resnet50": torchvision.models.resnet50, "resnet18": torchvision.models.resnet18}
    if conf.backbone not in builders:
        raise ConfigError("backbone", f"unknown backbone {conf.backbone!r}; choose resnet18 or resnet50")
    build = builders[conf.backbone]
    net = build(weights=None, norm_layer=_norm_layer(conf.norm))
    if conf.backbone == "resnet50":
        for layer in (net.layer2, net.layer3, net.layer4):
            layer[0].conv1.stride, layer[0].conv2.stride = (2, 2), (1, 1)
    widths = [256, 512, 1024, 2048] if conf.backbone == "resnet50" else [64, 128, 256, 512]
    fpn = BackboneWithFPN(
        net,
        {"layer1": "0", "layer2": "1", "layer3": "2", "layer4": "3"},
        widths,
        conf.fpn_channels,
        extra_blocks=LastLevelMaxPool(),
    )
    # Detectron2 freezes the stem and res2 (FREEZE_AT 2).
    for m in (net.conv1, net.bn1, net.layer1):
        m.requires_grad_(False)
    return fpn


CPU = torch.device("cpu")


class UnroundedAnchors(AnchorGenerator):
    """Detectron2's anchors: same order and centres as torchvision's, without rounding the sizes."""

    def generate_anchors(self, scales, aspect_ratios, dtype=torch.float32, device=CPU):
        scales = torch.as_tensor(scales, dtype=dtype, device=device)
        ratios = torch.as_tensor(aspect_ratios, dtype=dtype, device=device)
        h = (torch.sqrt(ratios)[:, None] * scales[None, :]).view(-1)
        w = (1 / torch.sqrt(ratios)[:, None] * scales[None, :]).view(-1)
        return torch.stack([-w, -h, w, h], dim=1) / 2


class LevelROIAlign(nn.Module):
    """Multi-level aligned ROIAlign with Detectron2's level rule:
    level = floor(4 + log2(sqrt(area) / 224 + 1e-8)) clamped to p2..p5. Returns [K x C x S x S]."""

    def __init__(self, output_size: int, levels=("0", "1", "2", "3"), strides=(4, 8, 16, 32)):
        super().__init__()
        self.output_size, self.levels, self.strides = output_size, levels, strides

    def forward(self, features: dict[str, Tensor], boxes: list[Tensor], image_shapes=None) -> Tensor:
        rois = torchvision.ops._utils.convert_boxes_to_roi_format(boxes)
        first = features[self.levels[0]]
        out = first.new_zeros((rois.shape[0], first.shape[1], self.output_size, self.output_size))
        if rois.shape[0] == 0:
            return out
        size = torch.sqrt(((rois[:, 3] - rois[:, 1]) * (rois[:, 4] - rois[:, 2])).clamp(min=0))
        level = torch.floor(4 + torch.log2(size / 224 + 1e-8)).clamp(2, 2 + len(self.levels) - 1).long() - 2
        for li, (name, stride) in enumerate(zip(self.levels, self.strides)):
            idx = torch.nonzero(level == li).squeeze(1)
            if idx.numel():
                out[idx] = roi_align(
                    features[name],
                    rois[idx],
                    self.output_size,
                    spatial_scale=1.0 / stride,
                    sampling_ratio=0,
                    aligned=True,
                )
        return out


def _mlp_head(channels: int, pooled: int, hidden: int, outputs: int) -> nn.Sequential:
    """conv5x5/2 (+ReLU, applied in NOCHead.forward) -> flatten -> fc -> fc -> outputs; the
    parameters sit at indices 0, 2, 4, 6 as in the release."""
    return nn.Sequential(
        nn.Conv2d(channels, channels, 5, stride=2, padding=2),
        nn.Flatten(),
        nn.Linear(channels * (pooled // 2) ** 2, hidden),
        nn.ReLU(True),
        nn.Linear(hidden, hidden),
        nn.ReLU(True),
        nn.Linear(hidden, outputs),
    )


class NOCHead(nn.Module):
    """On pooled mask features [K x C x 16 x 16]: NOCs [K x 3 x 32 x 32] (class-agnostic),
    scales [K x classes x 3], symmetry logits [K x classes x 4]."""

    def __init__(self, in_channels: int, hidden: int, mlp_hidden: int, num_classes: int, pooled: int = 16):
        super().__init__()
        self.num_classes = num_classes

        def conv(cin, cout, k=3):
            return nn.Conv2d(cin, cout, k, padding=k // 2)

        self.pre_convs = nn.Sequential(*[conv(in_channels if i == 0 else hidden, hidden) for i in range(4)])
        self.upsample = nn.Sequential(conv(hidden, hidden * 4), nn.PixelShuffle(2))
        self.post_convs = nn.Sequential(conv(hidden, hidden))
        self.shared_mlp = nn.Sequential(conv(hidden, hidden, 1), conv(hidden, hidden, 1))
        self.output = conv(hidden, 3, 1)
        self.scale_head = _mlp_head(in_channels, pooled, mlp_hidden, num_classes * 3)
        self.sym_head = _mlp_head(in_channels, pooled, mlp_hidden, num_classes * 4)
        # Class weights of the symmetry cross-entropy (rarer classes weigh more); part of the release's state dict.
        self.sym_loss = nn.CrossEntropyLoss(weight=torch.tensor([0.22, 0.43, 0.78, 1.0]))

    @staticmethod
    def _relu_all(seq: nn.Sequential, x: Tensor) -> Tensor:
        for m in seq:
            x = m(x)
            if isinstance(m, nn.Conv2d):
                x = F.relu(x)
        return x

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        y = self._relu_all(self.pre_convs, x)
        y = self.upsample[1](F.relu(self.upsample[0](y)))
        y = self._relu_all(self.shared_mlp, self._relu_all(self.post_convs, y))
        noc = self.output(y)
        k = x.shape[0]
        scale_in = F.relu(self.scale_head[0](x))
        sym_in = F.relu(self.sym_head[0](x))
        scales = self.scale_head[1:](scale_in).view(k, self.num_classes, 3)
        syms = self.sym_head[1:](sym_in).view(k, self.num_classes, 4)
        return noc, scales, syms


class NOCRoIHeads(RoIHeads):
    """torchvision's box and mask branches plus the NOC head on the mask branch's pooled features."""

    def __init__(self, conf: NOCNetConfig, noc_head: NOCHead, **kwargs):
        super().__init__(**kwargs)
        self.conf = conf
        self.noc_head = noc_head

    def forward(self, features, proposals, image_shapes, targets=None):
        if self.training:
            proposals, matched_idxs, labels, regression_targets = self.select_training_samples(proposals, targets)
        box_features = self.box_head(self.box_roi_pool(features, proposals, image_shapes))
        class_logits, box_regression = self.box_predictor(box_features)
        if self.training:
            loss_cls, loss_box = fastrcnn_loss(class_logits, box_regression, labels, regression_targets)
            losses = {"loss_classifier": loss_cls, "loss_box_reg": loss_box}
            pos = [torch.nonzero(lab > 0).squeeze(1) for lab in labels]
            roi_boxes = [p[i] for p, i in zip(proposals, pos)]
            roi_matched = [m[i] for m, i in zip(matched_idxs, pos)]
            pooled = self.mask_roi_pool(features, roi_boxes, image_shapes)
            if pooled.shape[0] == 0:  # no positive ROI: the heads get no signal (and empty autograd breaks)
                zero = class_logits.new_zeros(())
                for k in ("loss_mask", "loss_noc", "loss_scale", "loss_sym", "loss_proc_rot", "loss_proc_trans"):
                    losses[k] = zero
                return [], losses
            mask_logits = self.mask_predictor(self.mask_head(pooled))
            losses["loss_mask"] = maskrcnn_loss(
                mask_logits, roi_boxes, [t["masks"] for t in targets], [t["labels"] for t in targets], roi_matched
            )
            noc, scales, syms = self.noc_head(pooled)
            losses.update(
                noc_losses(self.conf, self.noc_head.sym_loss, noc, scales, syms, roi_boxes, roi_matched, targets)
            )
            return [], losses
        boxes, scores, labels = self.postprocess_detections(class_logits, box_regression, proposals, image_shapes)
        pooled = self.mask_roi_pool(features, boxes, image_shapes)
        mask_probs = maskrcnn_inference(self.mask_predictor(self.mask_head(pooled)), labels)
        noc, scales, syms = self.noc_head(pooled)
        out, start = [], 0
        for b, s, lab, probs in zip(boxes, scores, labels, mask_probs):
            n = len(b)
            sl = slice(start, start + n)
            rows = torch.arange(n, device=b.device)
            cls = lab - 1
            out.append(
                {
                    "boxes": b,
                    "scores": s,
                    "classes": cls,
                    "mask_probs": probs[:, 0],
                    "noc": noc[sl],
                    "scales": scales[sl][rows, cls],
                    "symmetry": syms[sl][rows, cls].argmax(-1),
                }
            )
            start += n
        return out, {}


class NOCNet(nn.Module):
    """Inputs per image: a dict of modality -> [3 x H x W] (``preprocess.noc_inputs``); the normal
    input is at half resolution."""

    def __init__(self, conf: NOCNetConfig | None = None):
        super().__init__()
        self.conf = conf = conf or NOCNetConfig()
        unknown = set(conf.modalities) - set(MODALITIES)
        if "color" not in conf.modalities or unknown:
            raise ConfigError("modalities", f"must include color and be among {', '.join(MODALITIES)}")
        self.backbone = resnet_fpn(conf)
        if "depth" in conf.modalities:
            self.depth_backbone = resnet_fpn(conf)
        if "normal" in conf.modalities:
            self.normal_backbone = resnet_fpn(conf)
        c = conf.fpn_channels
        anchors = UnroundedAnchors(((32,), (64,), (128,), (256,), (512,)), ((0.5, 1.0, 2.0),) * 5)
        self.rpn = RegionProposalNetwork(
            anchors,
            RPNHead(c, 3),
            0.7,
            0.3,
            256,
            0.5,
            {"training": conf.rpn_pre_nms[0], "testing": conf.rpn_pre_nms[1]},
            {"training": conf.rpn_post_nms[0], "testing": conf.rpn_post_nms[1]},
            0.7,
        )
        n = conf.num_classes + 1
        self.roi_heads = NOCRoIHeads(
            conf,
            NOCHead(c, conf.head_channels, conf.mlp_hidden, conf.num_classes),
            box_roi_pool=LevelROIAlign(7),
            box_head=TwoMLPHead(c * 49, conf.box_fc),
            box_predictor=FastRCNNPredictor(conf.box_fc, n),
            fg_iou_thresh=0.5,
            bg_iou_thresh=0.5,
            batch_size_per_image=conf.roi_batch_per_image,
            positive_fraction=0.25,
            bbox_reg_weights=None,
            score_thresh=conf.score_threshold,
            nms_thresh=conf.nms_threshold,
            detections_per_img=conf.detections_per_image,
            mask_roi_pool=LevelROIAlign(16),
            mask_head=MaskRCNNHeads(c, [conf.head_channels] * 4, 1),
            mask_predictor=MaskRCNNPredictor(conf.head_channels, conf.head_channels, n),
        )

    def features(self, batch: dict[str, Tensor]) -> OrderedDict:
        """Average of the modalities' FPN features; the half-resolution normal features are
        nearest-upsampled x2 and centre-cropped to the colour features' sizes."""
        feats = self.backbone(batch["color"])
        count = 1
        if "depth" in self.conf.modalities:
            for k, v in self.depth_backbone(batch["depth"]).items():
                feats[k] = feats[k] + v
            count += 1
        if "normal" in self.conf.modalities:
            for k, v in self.normal_backbone(batch["normal"]).items():
                feats[k] = feats[k] + _centre_crop(F.interpolate(v, scale_factor=2.0, mode="nearest"), feats[k].shape)
            count += 1
        return OrderedDict((k, v / count) for k, v in feats.items())

    def forward(
        self,
        inputs: list[dict[str, Tensor]],
        targets: list[dict] | None = None,
        full_sizes: list[tuple[int, int]] | None = None,
    ):
        """Training: a dict of losses. Inference: per image a dict with boxes [N x 4], scores [N],
        classes [N] (0..8), mask_probs [N x 32 x 32], masks [N x H x W] bool, noc [N x 3 x 32 x 32]
        (zero where the mask probability <= noc_mask_threshold), pixel_grid [N x 2 x 32 x 32],
        scales [N x 3], symmetry [N]. With ``full_sizes`` (the frames were downscaled for the network)
        boxes, grids and masks are returned in full-resolution pixels."""
        from .preprocess import pad_batch

        sizes = [tuple(int(s) for s in x["color"].shape[-2:]) for x in inputs]
        batch = {m: pad_batch([x[m] for x in inputs]) for m in self.conf.modalities}
        images = ImageList(batch["color"], sizes)
        feats = self.features(batch)
        proposals, rpn_losses = self.rpn(images, feats, targets)
        dets, roi_losses = self.roi_heads(feats, proposals, sizes, targets)
        if self.training:
            return {**rpn_losses, **roi_losses}
        for d, size, full in zip(dets, sizes, full_sizes or sizes):
            f = torch.tensor(
                [full[1] / size[1], full[0] / size[0]] * 2, dtype=d["boxes"].dtype, device=d["boxes"].device
            )
            d["boxes"] = d["boxes"] * f
            d["masks"] = (
                paste_masks_in_image(d["mask_probs"][:, None], d["boxes"], full)[:, 0] > self.conf.mask_threshold
            )
            d["pixel_grid"] = pixel_grid(d["boxes"], d["noc"].shape[-1])
            d["noc"] = d["noc"] * (d["mask_probs"] > self.conf.noc_mask_threshold)[:, None]
        return dets


def _centre_crop(x: Tensor, shape) -> Tensor:
    h, w = int(shape[-2]), int(shape[-1])
    if x.shape[-2] < h or x.shape[-1] < w:
        x = F.pad(x, (0, max(0, w - x.shape[-1]), 0, max(0, h - x.shape[-2])))
    top, left = (x.shape[-2] - h) // 2, (x.shape[-1] - w) // 2
    return x[..., top : top + h, left : left + w]


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
