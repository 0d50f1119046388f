"""Network inputs built from one RGB-D frame, as the released networks were trained on them.

All image outputs are uint8 [H x W x 3]. The NOC network takes BGR (Detectron2's input format), the
identification network RGB.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from matplotlib import colormaps

# Detectron2's default pixel mean (BGR); the std is 1, so the network sees mean-subtracted 0-255 values.
PIXEL_MEAN_BGR = (103.530, 116.280, 123.675)
SIZE_DIVISIBILITY = 32
DEPTH_COLOUR_RANGE_M = 10.0


def colour_depth(depth_m: np.ndarray, max_depth: float) -> np.ndarray:
    """Reverse-jet colouring of depth / max_depth, RGB uint8 [H x W x 3]; invalid depth (0) maps
    to the colour of 0, as the release does."""
    cmap = colormaps["jet_r"]
    v = np.asarray(depth_m, np.float64) / max(float(max_depth), 1e-9)
    return np.round(cmap(v)[..., :3] * 255.0).astype(np.uint8)


def colour_normals(depth_m: np.ndarray) -> np.ndarray:
    """Colour-coded normals at half resolution, BGR uint8 [H/2 x W/2 x 3]: bilateral filter on
    metric depth (d=-1, sigma 4), 2x2 mean downsample, 5x5 Sobel, n = normalize(-zx, -zy, 1),
    [-1, 1] -> [0, 255]."""
    z = cv2.bilateralFilter(np.asarray(depth_m, np.float32), -1, 4.0, 4.0)
    h, w = z.shape[0] // 2 * 2, z.shape[1] // 2 * 2
    z = z[:h, :w].reshape(h // 2, 2, w // 2, 2).mean(axis=(1, 3))
    zx = cv2.Sobel(z, cv2.CV_64F, 1, 0, ksize=5)
    zy = cv2.Sobel(z, cv2.CV_64F, 0, 1, ksize=5)
    n = np.dstack((-zx, -zy, np.ones_like(zx)))
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    rgb = np.clip(np.round((n + 1.0) / 2.0 * 255.0), 0, 255).astype(np.uint8)
    return rgb[..., ::-1].copy()


def to_network_tensor(bgr: np.ndarray) -> torch.Tensor:
    """uint8 BGR [H x W x 3] -> float [3 x H x W] with the pixel mean subtracted (std 1)."""
    t = torch.from_numpy(np.ascontiguousarray(bgr)).permute(2, 0, 1).float()
    return t - torch.tensor(PIXEL_MEAN_BGR).view(3, 1, 1)


def pad_batch(images: list[torch.Tensor], divisor: int = SIZE_DIVISIBILITY) -> torch.Tensor:
    """[3 x H_i x W_i] -> [B x 3 x H x W], zero-padded bottom/right to a common multiple of ``divisor``
    (after mean subtraction, so padding is the mean colour, as in Detectron2)."""
    h = max(int(im.shape[-2]) for im in images)
    w = max(int(im.shape[-1]) for im in images)
    h, w = -(-h // divisor) * divisor, -(-w // divisor) * divisor
    out = images[0].new_zeros((len(images), images[0].shape[0], h, w))
    for b, im in enumerate(images):
        out[b, :, : im.shape[-2], : im.shape[-1]] = im
    return out


def noc_inputs(color_rgb: np.ndarray, depth_m: np.ndarray) -> dict[str, torch.Tensor]:
    """The three NOC-network inputs of one frame, each [3 x H x W] float, mean-subtracted:
    ``color`` (BGR), ``depth`` (jet_r of depth / 10 m, BGR), ``normal`` (half resolution, BGR)."""
    return {
        "color": to_network_tensor(np.ascontiguousarray(color_rgb[..., ::-1])),
        "depth": to_network_tensor(colour_depth(depth_m, DEPTH_COLOUR_RANGE_M)[..., ::-1]),
        "normal": to_network_tensor(colour_normals(depth_m)),
    }


def resize_frame(color: np.ndarray, depth: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Colour (area-averaged) and depth (nearest, so no invalid/valid mixing) at ``scale``."""
    if scale == 1.0:
        return color, depth
    h, w = depth.shape
    size = (int(round(w * scale)), int(round(h * scale)))
    return (
        cv2.resize(color, size, interpolation=cv2.INTER_AREA),
        cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST),
    )


def pixel_grid(boxes: torch.Tensor, size: int = 32) -> torch.Tensor:
    """Image coordinates (u, v) of the centres of a size x size lattice over each box:
    [K x 4] -> [K x 2 x size x size]."""
    t = (torch.arange(size, dtype=boxes.dtype, device=boxes.device) + 0.5) / size
    x0, y0, x1, y1 = boxes.unbind(1)
    u = x0[:, None] + t[None] * (x1 - x0)[:, None]
    v = y0[:, None] + t[None] * (y1 - y0)[:, None]
    return torch.stack([u[:, None, :].expand(-1, size, -1), v[:, :, None].expand(-1, -1, size)], dim=1)
