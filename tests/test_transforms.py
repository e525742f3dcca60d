"""VLA-Adapter augmentation in torch: colour maths, crop geometry, per-camera independence."""

import math

import numpy as np
import pytest
import torch

from anchoralign.data.transforms import (ImageAugment, center_crop_resize, hsv_to_rgb, rgb_to_hsv,
                                         to_float_chw)

IDENTITY = dict(crop_area=1.0, brightness=0.0, contrast=(1.0, 1.0), saturation=(1.0, 1.0), hue=0.0)


def test_hsv_known_colours_and_roundtrip():
    rgb = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.5, 0.5, 0.5], [1.0, 1.0, 0]])
    img = rgb.T.reshape(3, 5, 1)  # [3, H=5, W=1]
    hsv = rgb_to_hsv(img)
    np.testing.assert_allclose(hsv[0, :, 0], [0, 1 / 3, 2 / 3, 0, 1 / 6], atol=1e-6)
    np.testing.assert_allclose(hsv[1, :, 0], [1, 1, 1, 0, 1], atol=1e-6)
    np.testing.assert_allclose(hsv[2, :, 0], [1, 1, 1, 0.5, 1], atol=1e-6)
    x = torch.rand(2, 3, 3, 9, 9)
    assert (hsv_to_rgb(rgb_to_hsv(x)) - x).abs().max() < 1e-5
    # a hue shift of a third of a turn takes red to green
    shifted = hsv.clone()
    shifted[0] = (shifted[0] + 1 / 3) % 1
    np.testing.assert_allclose(hsv_to_rgb(shifted)[:, 0, 0], [0, 1, 0], atol=1e-6)


def test_identity_settings_are_identity():
    x = torch.rand(2, 3, 16, 16)
    assert (ImageAugment(**IDENTITY)(x) - x).abs().max() < 1e-6
    assert (center_crop_resize(x, 1.0) - x).abs().max() < 1e-5


def test_crop_is_90_percent_area_at_aspect_one():
    # a horizontal ramp: a crop of side s keeps a span of s of the ramp
    w = 64
    ramp = torch.linspace(0, 1, w).view(1, 1, 1, w).expand(1, 3, w, w).contiguous()
    out = center_crop_resize(ramp, 0.9)
    span = (out[0, 0, 0, -1] - out[0, 0, 0, 0]).item()
    assert span == pytest.approx(math.sqrt(0.9), abs=0.03)
    aug = ImageAugment(**{**IDENTITY, "crop_area": 0.9})
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        o = aug(ramp, generator=g)
        s = (o[0, 0, 0, -1] - o[0, 0, 0, 0]).item()
        assert s == pytest.approx(span, abs=0.03)  # same size, random position
        assert o[0, 0, 0, 0] >= -1e-6 and o[0, 0, 0, -1] <= 1 + 1e-6  # the crop stays inside the image


def test_brightness_and_contrast_ranges():
    x = torch.full((200, 3, 4, 4), 0.5)
    out = ImageAugment(**{**IDENTITY, "brightness": 0.2})(x, generator=torch.Generator().manual_seed(0))
    delta = out[:, 0, 0, 0] - 0.5
    assert delta.min() >= -0.2 - 1e-6 and delta.max() <= 0.2 + 1e-6 and delta.std() > 0.08
    x = torch.rand(200, 3, 8, 8)
    out = ImageAugment(**{**IDENTITY, "contrast": (0.8, 1.2)})(x, generator=torch.Generator().manual_seed(0))
    ratio = out.std(dim=(-2, -1)) / x.std(dim=(-2, -1))
    assert ratio.min() > 0.79 and ratio.max() < 1.21 and ratio.std() > 0.05
    np.testing.assert_allclose(out.mean(dim=(-2, -1)), x.mean(dim=(-2, -1)), atol=0.02)  # about the mean


def test_full_augment_per_camera_independent_and_seeded():
    x = torch.rand(1, 3, 32, 32).expand(2, 3, 32, 32).contiguous()  # the same image on both cameras
    aug = ImageAugment()
    a = aug(x, generator=torch.Generator().manual_seed(3))
    b = aug(x, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)  # seeded
    assert (a[0] - a[1]).abs().mean() > 1e-3  # cameras draw their own parameters
    assert a.min() >= 0 and a.max() <= 1 and a.shape == x.shape
    batched = aug(torch.rand(4, 2, 3, 16, 16))
    assert batched.shape == (4, 2, 3, 16, 16)


def test_to_float_chw_and_resize():
    frames = {"front": np.full((8, 8, 3), 255, np.uint8), "wrist": np.zeros((8, 8, 3), np.uint8)}
    x = to_float_chw(frames, ("front", "wrist"))
    assert x.shape == (2, 3, 8, 8) and x[0].min() == 1.0 and x[1].max() == 0.0
    y = to_float_chw(frames, ("front", "wrist"), size=4)
    assert y.shape == (2, 3, 4, 4) and torch.allclose(y[0], torch.ones(3, 4, 4))
