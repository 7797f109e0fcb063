"""The batched training warp against the export's unbatched reference (the one the runtime's
photometric check is tested against), on the synthetic sequence's true K, depth and motion."""
import numpy as np
import pytest
import torch

from ppgeo_export import photometric as ref
from ppgeo_export.synthetic import load_sequence, pose_params, write_sequence
from ppgeo_train import warp


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    d = tmp_path_factory.mktemp("synthetic")
    write_sequence(str(d))
    return load_sequence(str(d))


def test_transformation_matches_reference():
    g = torch.Generator().manual_seed(0)
    aa, t = torch.randn(5, 3, generator=g) * 0.1, torch.randn(5, 3, generator=g)
    for invert in (False, True):
        batched = warp.transformation_from_parameters(aa, t, invert)
        for i in range(5):
            one = ref.transformation_from_parameters(aa[i].numpy(), t[i].numpy(), invert)
            torch.testing.assert_close(batched[i], one, atol=1e-6, rtol=0)


def test_intrinsics_from_heads(seq):
    heads = seq["intrinsics_heads"]
    K = warp.intrinsics(torch.tensor([heads["focal"]]), torch.tensor([heads["offset"]]), 160, 320)
    np.testing.assert_allclose(K[0].numpy(), seq["K"], rtol=1e-6)


# SSIM's variances are differences of means (E[x^2] - E[x]^2): the depthwise convolution's
# summation order moves them by float32 rounding, amplified where the image is smooth.
SSIM_ATOL = 1e-5
LOSS_ATOL = 1e-4


def test_ssim_matches_reference():
    g = torch.Generator().manual_seed(1)
    x, y = torch.rand(2, 3, 24, 40, generator=g), torch.rand(2, 3, 24, 40, generator=g)
    torch.testing.assert_close(warp.ssim(x, y), ref.SSIM()(x, y), atol=SSIM_ATOL, rtol=0)


def test_warp_and_automask_match_reference_on_true_geometry(seq):
    target = torch.from_numpy(seq["images"][1])
    sources = [torch.from_numpy(seq["images"][s]) for s in (0, 2)]
    depth = torch.from_numpy(seq["depth_map"])
    K = torch.from_numpy(seq["K_f32"])
    Ts = [torch.from_numpy(seq["T_f32"][s]) for s in (0, 2)]
    # The poses as the pose decoder states them, through the batched transformation.
    p = [pose_params(s) for s in (0, 2)]
    Tb = [warp.transformation_from_parameters(torch.tensor([q["axisangle"]], dtype=torch.float32),
                                              torch.tensor([q["translation"]], dtype=torch.float32),
                                              invert=q["invert"]) for q in p]
    for a, b in zip(Tb, Ts):
        torch.testing.assert_close(a[0], b, atol=1e-5, rtol=0)
    warped = [warp.warp(s[None], depth[None, None], K[None], T[None]) for s, T in zip(sources, Ts)]
    for w, s, T in zip(warped, sources, Ts):
        torch.testing.assert_close(w[0], ref.warp(s, depth, K, T)[0], atol=1e-5, rtol=0)
    identity = warp.identity_losses(target[None], [s[None] for s in sources])
    loss, kept = warp.automasked_min(target[None], identity, warped)
    m = ref.automask(target, sources, [w[0] for w in warped])
    torch.testing.assert_close(loss[0], m["min"], atol=LOSS_ATOL, rtol=0)
    assert abs(float(kept) - float(m["keep"].float().mean())) < 1e-3
    # The true geometry explains the frames: warped error well under the unwarped one.
    assert float(loss.mean()) < 0.5 * float(identity.min(1).values.mean())


def test_gaussian_blur_matches_a_direct_convolution():
    """The separable blur against the 2-D Gaussian summed directly over reflected borders."""
    g = torch.Generator().manual_seed(2)
    x = torch.rand(2, 3, 12, 20, generator=g, dtype=torch.float64)
    for sigma in (0.7, 1.5, 4.0):  # 4.0: the radius is cut to the image's height - 1
        r = max(1, min(int(np.ceil(3 * sigma)), 11))
        taps = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
        kernel = np.outer(taps, taps) / taps.sum() ** 2
        padded = np.pad(x.numpy(), ((0, 0), (0, 0), (r, r), (r, r)), mode="reflect")
        expected = np.zeros_like(x.numpy())
        for dy in range(2 * r + 1):
            for dx in range(2 * r + 1):
                expected += kernel[dy, dx] * padded[:, :, dy:dy + 12, dx:dx + 20]
        np.testing.assert_allclose(warp.gaussian_blur(x, sigma).numpy(), expected, atol=1e-12, rtol=0)
    assert warp.gaussian_blur(x, 0.0) is x


def test_blur_fades_out_linearly_to_none():
    blur = warp.Blur(0.03, 400)
    assert blur.sigma(0, 128) == pytest.approx(3.84)
    assert blur.sigma(200, 128) == pytest.approx(1.92)
    assert blur.sigma(200, 320) == pytest.approx(4.8)  # a fraction of the width: the same at any size
    assert blur.sigma(395, 128) == 0.0  # under half a pixel: none
    assert blur.sigma(400, 128) == 0.0 and blur.sigma(10_000, 128) == 0.0
