"""mapping.losses: SSIM against an independent scipy implementation, the depth term's masking, PSNR, a view's loss with
and without its image."""

import numpy as np
import pytest
import torch
from scipy import ndimage

from mapping.losses import SSIM_C1, SSIM_C2, depth_loss, photometric_loss, psnr, ssim, view_loss


def _ssim_scipy(x: np.ndarray, y: np.ndarray) -> float:
    """Wang et al. 2004 with an 11x11, sigma 1.5 Gaussian window, zero padding, per channel."""
    k = np.exp(-((np.arange(11) - 5.0) ** 2) / (2 * 1.5 ** 2))
    k = np.outer(k, k) / k.sum() ** 2
    vals = []
    for ch in range(x.shape[2]):
        a, b = x[..., ch], y[..., ch]

        def f(t):
            return ndimage.correlate(t, k, mode="constant", cval=0.0)

        ma, mb = f(a), f(b)
        saa, sbb, sab = f(a * a) - ma ** 2, f(b * b) - mb ** 2, f(a * b) - ma * mb
        vals.append(((2 * ma * mb + SSIM_C1) * (2 * sab + SSIM_C2)) / ((ma ** 2 + mb ** 2 + SSIM_C1) * (saa + sbb + SSIM_C2)))
    return float(np.mean(vals))


def test_ssim_matches_independent_scipy_implementation():
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(23, 31, 3))
    y = np.clip(x + rng.normal(0, 0.1, size=x.shape), 0, 1)
    got = float(ssim(torch.from_numpy(x), torch.from_numpy(y)))
    assert got == pytest.approx(_ssim_scipy(x, y), abs=1e-10)
    assert float(ssim(torch.from_numpy(x), torch.from_numpy(x))) == pytest.approx(1.0, abs=1e-12)


def test_ssim_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="ssim needs"):
        ssim(torch.zeros(4, 4, 3), torch.zeros(4, 5, 3))


def test_photometric_loss_is_zero_for_identical_images_and_grows_with_noise():
    rng = np.random.default_rng(1)
    x = torch.from_numpy(rng.uniform(size=(20, 20, 3)))
    assert float(photometric_loss(x, x)) == pytest.approx(0.0, abs=1e-12)
    small = float(photometric_loss(x, (x + 0.02).clamp(0, 1)))
    large = float(photometric_loss(x, (x + 0.2).clamp(0, 1)))
    assert 0 < small < large


def test_depth_loss_ignores_invalid_tof_pixels_and_compares_expected_depth():
    alpha = torch.tensor([[1.0, 0.8], [0.9, 0.0]])
    expected = torch.tensor([[2.0, 3.0], [1.0, 0.0]])
    depth = expected * alpha  # accumulated depth
    tof = torch.tensor([[2.5, 3.0], [0.0, 4.0]])
    # valid: (0,0) err 0.5; (0,1) err 0; (1,0) invalid; (1,1) uncovered: |0 - 0 * 4| = 0
    assert float(depth_loss(depth, alpha, tof)) == pytest.approx(0.5 / 3)
    assert float(depth_loss(depth, alpha, torch.zeros(2, 2))) == 0.0


def test_psnr_of_known_error():
    x = torch.zeros(10, 10, 3)
    assert psnr(x, x + 0.1) == pytest.approx(20.0)
    assert psnr(x, x) == float("inf")


def test_view_loss_of_a_depth_only_view_is_the_depth_term_alone():
    rng = np.random.default_rng(3)
    img, ref = (torch.tensor(rng.uniform(size=(12, 16, 3)), dtype=torch.float32) for _ in range(2))
    depth = torch.tensor(rng.uniform(1.0, 3.0, (12, 16)), dtype=torch.float32)
    alpha = torch.tensor(rng.uniform(0.2, 1.0, (12, 16)), dtype=torch.float32)
    tof = torch.tensor(np.where(rng.uniform(size=(12, 16)) < 0.8, rng.uniform(1.0, 3.0, (12, 16)), 0.0),
                       dtype=torch.float32)
    d = depth_loss(depth, alpha, tof)
    assert float(view_loss(img, depth, alpha, ref, tof, 0.2, 0.5)) == pytest.approx(
        float(photometric_loss(img, ref, 0.2) + 0.5 * d), rel=1e-6)
    assert float(view_loss(img, depth, alpha, None, tof, 0.2, 0.5)) == pytest.approx(0.5 * float(d), rel=1e-6)
    # no image and no depth weight: nothing to learn, a zero that still backpropagates
    img.requires_grad_(True)
    depth.requires_grad_(True)
    zero = view_loss(img, depth, alpha, None, tof, 0.2, 0.0)
    zero.backward()
    assert float(zero.detach()) == 0.0 and img.grad is None and torch.count_nonzero(depth.grad) == 0
