"""Sensor noise on the third-person frame (LIBERO-Plus §3.2F, plus LIBERO-PRO's dark_noise).

Five ImageNet-C corruptions with LIBERO-Plus's 10 severities, and Gaussian (dark) noise. Spatial
parameters (blur radii, swap distances) are given for 256-px frames in LIBERO-Plus; they are scaled
by width/256 so a 64-px frame gets the same relative corruption. Level L of the axis uses severities
{2L-1, 2L}; the type is drawn per episode, the noise itself is re-sampled every step.
"""

from __future__ import annotations

from typing import Any, ClassVar

import cv2
import numpy as np

from .base import Perturbation

NOISE_TYPES = ("motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur", "gaussian_noise")

_MOTION = [(5, 2), (8, 3), (10, 4), (12, 5), (15, 6), (18, 8), (20, 10), (25, 12), (30, 15), (35, 20)]
_ZOOM_MAX = [1.11, 1.16, 1.21, 1.26, 1.31, 1.36, 1.41, 1.46, 1.51, 1.56]
_ZOOM_STEP = [0.01, 0.01, 0.02, 0.02, 0.03, 0.01, 0.01, 0.02, 0.02, 0.03]
_FOG = [(0.5, 3.0), (1.0, 2.8), (1.5, 2.5), (2.0, 2.2), (2.5, 2.0), (3.0, 1.8), (3.5, 1.6), (4.0, 1.5), (4.5, 1.4), (5.0, 1.3)]
_GLASS = [(0.5, 1, 3), (0.7, 1, 3), (0.9, 2, 3), (1.0, 2, 2), (1.1, 3, 2), (1.3, 3, 2), (1.5, 4, 2), (1.8, 4, 2), (2.2, 5, 1), (2.5, 5, 1)]
# dark_noise (LIBERO-PRO): brightness b and sigma on the 0-255 scale, from mild to the code default.
_GAUSS = [(0.95, 4), (0.9, 6), (0.85, 8), (0.8, 10), (0.75, 12), (0.68, 12), (0.6, 16), (0.52, 20), (0.46, 22), (0.42, 24)]


def _scale(img: np.ndarray) -> float:
    return img.shape[1] / 256.0


def motion_blur(img: np.ndarray, s: int, rng: np.random.Generator) -> np.ndarray:
    radius, sigma = _MOTION[s - 1]
    k = _scale(img)
    radius, sigma = max(1.0, radius * k), max(0.5, sigma * k)
    angle = rng.uniform(-45, 45)
    size = int(2 * np.ceil(radius) + 1)
    kern = np.zeros((size, size), np.float32)
    c = size // 2
    # A one-sided line (ImageMagick -motion-blur) with Gaussian falloff along it.
    d = np.arange(0, int(np.ceil(radius)) + 1)
    w = np.exp(-(d ** 2) / (2 * sigma ** 2))
    dx, dy = np.cos(np.deg2rad(angle)), np.sin(np.deg2rad(angle))
    for di, wi in zip(d, w):
        x, y = int(round(c + di * dx)), int(round(c + di * dy))
        kern[y, x] += wi
    kern /= kern.sum()
    return cv2.filter2D(img, -1, kern, borderType=cv2.BORDER_REFLECT)


def gaussian_blur(img: np.ndarray, s: int, rng: np.random.Generator) -> np.ndarray:
    sigma = max(0.3, s * _scale(img))
    return cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, borderType=cv2.BORDER_REFLECT)


def zoom_blur(img: np.ndarray, s: int, rng: np.random.Generator) -> np.ndarray:
    h, w = img.shape[:2]
    x = img.astype(np.float32)
    out = x.copy()
    zooms = np.arange(1.0, _ZOOM_MAX[s - 1], _ZOOM_STEP[s - 1])[1:]
    for z in zooms:
        zh, zw = int(np.ceil(h * z)), int(np.ceil(w * z))
        big = cv2.resize(x, (zw, zh), interpolation=cv2.INTER_LINEAR)
        t, l = (zh - h) // 2, (zw - w) // 2
        out += big[t : t + h, l : l + w]
    return np.clip(out / (len(zooms) + 1), 0, 255).astype(np.uint8)


def _plasma(size: int, wibbledecay: float, rng: np.random.Generator) -> np.ndarray:
    """Diamond-square plasma fractal in [0, 1] (the fog map of ImageNet-C); `size` a power of 2."""
    m = np.zeros((size, size), np.float64)
    step, wibble = size, 100.0
    while step >= 2:
        half = step // 2
        ul = m[0:size:step, 0:size:step]  # known grid corners (wrapping)
        centre = ul + np.roll(ul, -1, 0) + np.roll(ul, -1, 1) + np.roll(np.roll(ul, -1, 0), -1, 1)
        m[half:size:step, half:size:step] = centre / 4 + rng.uniform(-wibble, wibble, ul.shape)
        c = m[half:size:step, half:size:step]
        # diamond points: each edge midpoint averages its two corners and two neighbouring centres
        top = ul + np.roll(ul, -1, 1) + c + np.roll(c, 1, 0)
        m[0:size:step, half:size:step] = top / 4 + rng.uniform(-wibble, wibble, ul.shape)
        left = ul + np.roll(ul, -1, 0) + c + np.roll(c, 1, 1)
        m[half:size:step, 0:size:step] = left / 4 + rng.uniform(-wibble, wibble, ul.shape)
        step = half
        wibble /= wibbledecay
    m -= m.min()
    return m / max(m.max(), 1e-12)


def fog(img: np.ndarray, s: int, rng: np.random.Generator) -> np.ndarray:
    c0, decay = _FOG[s - 1]
    h, w = img.shape[:2]
    x = img.astype(np.float32) / 255.0
    mx = x.max()
    p = cv2.resize(_plasma(256, decay, rng).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    x = x + c0 * p[..., None]
    return (np.clip(x * mx / (mx + c0), 0, 1) * 255).astype(np.uint8)


def glass_blur(img: np.ndarray, s: int, rng: np.random.Generator) -> np.ndarray:
    """Blur, jitter every pixel by up to ±δ (scaled, sub-pixel, `iterations` times), blur again."""
    sigma, delta, iters = _GLASS[s - 1]
    k = _scale(img)
    sigma, delta = max(0.3, sigma * k), delta * k
    h, w = img.shape[:2]
    x = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    for _ in range(iters):
        mx = (xs + rng.uniform(-delta, delta, (h, w))).astype(np.float32)
        my = (ys + rng.uniform(-delta, delta, (h, w))).astype(np.float32)
        x = cv2.remap(x, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return cv2.GaussianBlur(x, (0, 0), sigmaX=sigma)


def gaussian_noise(img: np.ndarray, s: int, rng: np.random.Generator) -> np.ndarray:
    b, sigma = _GAUSS[s - 1]
    x = img.astype(np.float32) * b + rng.normal(0.0, sigma, img.shape)
    return np.clip(x, 0, 255).astype(np.uint8)


CORRUPTIONS = {
    "motion_blur": motion_blur,
    "gaussian_blur": gaussian_blur,
    "zoom_blur": zoom_blur,
    "fog": fog,
    "glass_blur": glass_blur,
    "gaussian_noise": gaussian_noise,
}


def corrupt(img: np.ndarray, kind: str, severity: int, rng: np.random.Generator) -> np.ndarray:
    if kind not in CORRUPTIONS:
        raise ValueError(f"unknown noise type {kind!r}; choose one of {', '.join(NOISE_TYPES)}")
    if not 1 <= severity <= 10:
        raise ValueError(f"noise severity must be in 1..10, got {severity}")
    return CORRUPTIONS[kind](np.ascontiguousarray(img), severity, rng)


class SensorNoise(Perturbation):
    """Corrupts the third-person frame only; wrist frames are never touched (LIBERO-Plus)."""

    axis: ClassVar[str] = "sensor_noise"
    hooks = frozenset({"step"})

    def __init__(self, level: int, seed: int = 0, types: tuple[str, ...] | list[str] = NOISE_TYPES, **kw: Any):
        super().__init__(level, seed, **kw)
        bad = [t for t in types if t not in CORRUPTIONS]
        if bad:
            raise ValueError(f"sensor_noise: unknown noise types {bad}; choose from {list(NOISE_TYPES)}")
        self.types = tuple(types)
        self._kind: str | None = None
        self._sev = 0

    def begin_episode(self) -> None:
        super().begin_episode()
        self._kind = None

    def _step(self, image: np.ndarray, t: int, rng: np.random.Generator) -> np.ndarray:
        if self._kind is None:  # drawn once per episode; the noise is re-sampled every step
            self._kind = self.types[int(rng.integers(len(self.types)))]
            self._sev = int(2 * self.level - 1 + rng.integers(2))
            self.params.update(type=self._kind, severity=self._sev)
        return corrupt(image, self._kind, self._sev, rng)
