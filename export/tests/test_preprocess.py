"""The preprocessing reference, checked against independent numpy arithmetic."""
import numpy as np
import pytest

from ppgeo_export import preprocess


def test_exact_size_is_a_crop_only():
    rgb = np.random.default_rng(0).integers(0, 256, (180, 320, 3), dtype=np.uint8)
    x = preprocess.to_tensor(rgb)
    assert x.shape == (1, 3, 160, 320) and x.dtype == np.float32
    np.testing.assert_array_equal(x[0].transpose(1, 2, 0), rgb[10:170].astype(np.float32) / 255)


def _tent_2x(a: np.ndarray, axis: int) -> np.ndarray:
    """Antialiased bilinear at exactly 2x: the triangle filter widened to support 2 samples source
    pixels at distances 0.5 and 1.5 from each output centre, i.e. weights (1, 3, 3, 1) / 8."""
    a = np.moveaxis(a, axis, 0).astype(np.float64)
    n = a.shape[0] // 2
    out = np.empty((n,) + a.shape[1:])
    for i in range(1, n - 1):
        out[i] = (a[2 * i - 1] + 3 * a[2 * i] + 3 * a[2 * i + 1] + a[2 * i + 2]) / 8
    out[0], out[-1] = out[1], out[-2]  # edges renormalise differently; not compared
    return np.moveaxis(out, 0, axis)


def test_2x_downscale_is_the_widened_tent_filter():
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (360, 640, 3), dtype=np.uint8)
    ref = _tent_2x(_tent_2x(rgb, 1), 0)
    got = preprocess.resize_crop_u8(rgb).astype(np.float64)
    # rows 10..170 of the 180-row resize; skip the first/last column (edge renormalisation).
    # PIL rounds to u8 after each pass, hence up to 1 LSB.
    assert np.abs(got[:, 1:-1] - ref[10:170, 1:-1]).max() <= 1.0


def test_rejects_non_rgb():
    with pytest.raises(ValueError, match="HxWx3 uint8"):
        preprocess.to_tensor(np.zeros((10, 10), np.uint8))
