"""VLA-Adapter's (OpenVLA's) training image augmentation in pure torch.

Order and ranges as VLA-Adapter's RLDS pipeline (docs/design.md §6.7): a random
crop of 90% of the area at aspect 1 resized back, brightness +-0.2 (additive, as
`tf.image.random_brightness`), contrast x[0.8, 1.2] about each channel's mean,
saturation x[0.8, 1.2] and hue +-0.05 of a turn (in HSV), clipping to [0, 1] after each
step. Every image (each camera of each sample) draws its own parameters. Augmentation
is for training only; `center_crop_resize` is VLA-Adapter's evaluation counterpart
(`center_crop=True`) for policies trained with the crop.

torchvision is not installable next to this torch, hence the torch-only ops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


def rgb_to_hsv(x: torch.Tensor) -> torch.Tensor:
    """[..., 3, H, W] RGB in [0, 1] -> HSV with hue in [0, 1).

    Written with masks and arithmetic rather than `where`/argmax: 3-4x faster on a CPU.
    """
    r, g, b = x.unbind(-3)
    maxc, minc = x.amax(dim=-3), x.amin(dim=-3)
    delta = maxc - minc
    s = delta / maxc.clamp_min(1e-12)  # 0 where maxc == 0 (delta is 0 there too)
    # hue sector by the largest channel: r -> (g-b)/d, g -> 2 + (b-r)/d, b -> 4 + (r-g)/d
    mr = (maxc == r).to(x.dtype)
    mg = (maxc == g).to(x.dtype) * (1 - mr)
    mb = 1 - mr - mg
    h = (mr * (g - b) + mg * (b - r) + mb * (r - g)) / delta.clamp_min(1e-12) + 2 * mg + 4 * mb
    h = (h / 6.0) % 1.0 * (delta > 0)
    return torch.stack([h, s, maxc], dim=-3)


def hsv_to_rgb(x: torch.Tensor) -> torch.Tensor:
    """Inverse of `rgb_to_hsv`: channel n = v (1 - s clamp(min(k, 4 - k), 0, 1)), k = (n' + 6h) mod 6."""
    h, s, v = x.unbind(-3)
    offsets = torch.tensor([5.0, 3.0, 1.0], dtype=x.dtype, device=x.device).view(3, 1, 1)
    k = (offsets + (h * 6.0).unsqueeze(-3)) % 6.0
    return v.unsqueeze(-3) * (1.0 - s.unsqueeze(-3) * torch.clamp(torch.minimum(k, 4.0 - k), 0.0, 1.0))


def _crop_resize(x: torch.Tensor, side: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor) -> torch.Tensor:
    """Crop squares of relative `side` centred at (cx, cy) in [-1, 1] coords, resized to x's size."""
    m = x.shape[0]
    theta = torch.zeros(m, 2, 3, dtype=x.dtype, device=x.device)
    theta[:, 0, 0] = side
    theta[:, 1, 1] = side
    theta[:, 0, 2] = cx
    theta[:, 1, 2] = cy
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def center_crop_resize(images: torch.Tensor, area: float = 0.9) -> torch.Tensor:
    """Evaluation-time centre crop of `area` (side sqrt(area)) resized back; [..., 3, H, W]."""
    lead = images.shape[:-3]
    x = images.reshape(-1, *images.shape[-3:])
    side = torch.full((x.shape[0],), math.sqrt(area), dtype=x.dtype)
    zero = torch.zeros_like(side)
    return _crop_resize(x, side, zero, zero).reshape(*lead, *images.shape[-3:])


@dataclass
class ImageAugment:
    """Random crop + colour jitter; call on float images [..., 3, H, W] in [0, 1]."""

    crop_area: float = 0.9
    brightness: float = 0.2
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: float = 0.05

    def __post_init__(self) -> None:
        if not 0 < self.crop_area <= 1:
            raise ValueError(f"crop_area must be in (0, 1], got {self.crop_area}")
        self.contrast = tuple(self.contrast)
        self.saturation = tuple(self.saturation)

    def __call__(self, images: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        lead = images.shape[:-3]
        x = images.reshape(-1, *images.shape[-3:]).float()
        m = x.shape[0]

        def u(lo: float, hi: float) -> torch.Tensor:
            return torch.rand(m, generator=generator) * (hi - lo) + lo

        if self.crop_area < 1:
            side = math.sqrt(self.crop_area)
            room = 1.0 - side  # the crop centre may move this far from the image centre
            x = _crop_resize(x, torch.full((m,), side), u(-room, room), u(-room, room))
        view = (m, 1, 1, 1)
        if self.brightness > 0:
            x = (x + u(-self.brightness, self.brightness).view(view)).clamp(0, 1)
        if self.contrast != (1.0, 1.0):
            mean = x.mean(dim=(-2, -1), keepdim=True)
            x = ((x - mean) * u(*self.contrast).view(view) + mean).clamp(0, 1)
        if self.saturation != (1.0, 1.0) or self.hue > 0:
            hsv = rgb_to_hsv(x)
            h, s, v = hsv.unbind(-3)
            s = (s * u(*self.saturation).view(m, 1, 1)).clamp(0, 1)
            h = (h + u(-self.hue, self.hue).view(m, 1, 1)) % 1.0
            x = hsv_to_rgb(torch.stack([h, s, v], dim=-3)).clamp(0, 1)
        return x.reshape(*lead, *images.shape[-3:])


def to_float_chw(frames: dict[str, np.ndarray], cameras: tuple[str, ...], size: int | None = None) -> torch.Tensor:
    """uint8 HWC frames per camera -> float [N_cam, 3, H, W] in [0, 1] (optionally resized, antialiased)."""
    x = torch.stack([torch.from_numpy(frames[c]).permute(2, 0, 1) for c in cameras]).float().div_(255.0)
    if size is not None and tuple(x.shape[-2:]) != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False).clamp_(0, 1)
    return x
