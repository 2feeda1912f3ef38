"""Held-out texture quality measures used by the benchmark."""

import numpy as np

from planarrecon_blender.core.texture.preview import exposure_matched, masked_psnr, masked_ssim


def test_ssim_is_one_for_identical_images_and_drops_with_noise():
    rng = np.random.default_rng(0)
    img = (rng.uniform(0, 255, (60, 80, 3))).astype(np.uint8)
    img = np.ascontiguousarray(np.repeat(np.repeat(img[::4, ::4], 4, 0), 4, 1)[:60, :80])
    mask = np.ones(img.shape[:2], bool)
    assert abs(masked_ssim(img, img, mask) - 1.0) < 1e-9
    noisy = np.clip(img + rng.normal(0, 25, img.shape), 0, 255).astype(np.uint8)
    s = masked_ssim(noisy, img, mask)
    assert 0.2 < s < 0.95
    assert masked_psnr(noisy, img, mask) < 25


def test_ssim_and_psnr_use_only_the_masked_pixels():
    a = np.full((40, 40, 3), 100, np.uint8)
    b = a.copy()
    b[:, 20:] = 0  # differs only outside the mask
    mask = np.zeros((40, 40), bool)
    mask[:, :10] = True
    assert masked_psnr(a, b, mask) == float("inf")
    assert masked_ssim(a, b, mask) > 0.999
    assert np.isnan(masked_ssim(a, b, np.zeros_like(mask)))


def test_exposure_matching_removes_a_per_channel_gain_but_not_texture_error():
    rng = np.random.default_rng(1)
    frame = rng.uniform(40, 200, (30, 40, 3)).astype(np.uint8)
    mask = np.ones(frame.shape[:2], bool)
    mask[:5] = False
    darker = np.clip(frame * np.array([0.8, 0.85, 0.9]), 0, 255).astype(np.uint8)
    matched, gains = exposure_matched(darker, frame, mask)
    assert np.allclose(gains, 1 / np.array([0.8, 0.85, 0.9]), atol=0.01)
    assert masked_psnr(matched, frame, mask) > masked_psnr(darker, frame, mask) + 10
    assert (matched[~mask] == darker[~mask]).all()  # pixels outside the mask are left alone
    # a wrong texture stays wrong: a gain cannot turn noise into the frame
    other = rng.uniform(40, 200, frame.shape).astype(np.uint8)
    assert masked_psnr(exposure_matched(other, frame, mask)[0], frame, mask) < 15
