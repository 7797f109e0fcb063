"""The synthetic calibration sequence and the torch photometric reference, checked against the
known geometry and against independent numpy arithmetic (bilinear + border, SSIM, projection)."""
import json
import os

import numpy as np
import pytest
from PIL import Image

from ppgeo_export import photometric as P
from ppgeo_export import synthetic as S
from ppgeo_export.photometric_fixtures import scaled_K, write_reference


@pytest.fixture(scope="module")
def seq_dir(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("synthetic"))
    write_reference(d, seed=0)
    return d


@pytest.fixture(scope="module")
def seq(seq_dir):
    return S.load_sequence(seq_dir)


def check(seq, K):
    im = seq["images"]
    return P.photometric_check(im[1], [im[0], im[2]], seq["depth_map"], K,
                               [seq["T_f32"][0], seq["T_f32"][2]])


def numpy_bilinear_border(img, u, v):
    """Bilinear sampling at pixel coordinates, coordinates clamped to the image (border padding)."""
    _, h, w = img.shape
    u, v = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
    x0 = np.minimum(np.floor(u), w - 2).astype(int)
    y0 = np.minimum(np.floor(v), h - 2).astype(int)
    ax, ay = u - x0, v - y0
    img = img.astype(np.float64)
    top = img[:, y0, x0] * (1 - ax) + img[:, y0, x0 + 1] * ax
    bot = img[:, y0 + 1, x0] * (1 - ax) + img[:, y0 + 1, x0 + 1] * ax
    return top * (1 - ay) + bot * ay


def numpy_warp(src, depth, K, T):
    """Per-pixel pinhole back-projection, rigid transform and projection, in float64."""
    h, w = depth.shape
    K, T, depth = np.float64(K), np.float64(T), np.float64(depth)
    ys, xs = np.mgrid[0:h, 0:w]
    cam = np.stack([(xs - K[0, 2]) / K[0, 0] * depth, (ys - K[1, 2]) / K[1, 1] * depth, depth])
    p = np.einsum("ij,jhw->ihw", T[:3, :3], cam) + T[:3, 3, None, None]
    u, v = K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]
    return numpy_bilinear_border(src, u, v), np.stack([u, v], -1)


def numpy_ssim(x, y):
    def box(a):
        a = np.pad(a, ((0, 0), (1, 1), (1, 1)), mode="reflect")
        return sum(a[:, i:i + a.shape[1] - 2, j:j + a.shape[2] - 2] for i in range(3) for j in range(3)) / 9
    x, y = np.float64(x), np.float64(y)
    mx, my = box(x), box(y)
    sx, sy, sxy = box(x * x) - mx ** 2, box(y * y) - my ** 2, box(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    n = (2 * mx * my + c1) * (2 * sxy + c2)
    d = (mx ** 2 + my ** 2 + c1) * (sx + sy + c2)
    return np.clip((1 - n / d) / 2, 0, 1)


def test_generator_is_deterministic_for_a_seed(tmp_path, seq_dir):
    S.write_sequence(str(tmp_path / "a"), seed=0)
    S.write_sequence(str(tmp_path / "b"), seed=3)
    for name in sorted(os.listdir(tmp_path / "a")):
        same = (tmp_path / "a" / name).read_bytes() == open(os.path.join(seq_dir, name), "rb").read()
        assert same, name
    a, b = S.load_sequence(str(tmp_path / "a")), S.load_sequence(str(tmp_path / "b"))
    assert np.abs(a["images"][1] - b["images"][1]).mean() > 0.1     # the seed changes the texture
    np.testing.assert_array_equal(a["depth_map"], b["depth_map"])   # not the geometry
    assert a["T"] == b["T"]


def test_sequence_files(seq_dir, seq):
    with open(os.path.join(seq_dir, "sequence.json")) as f:
        meta = json.load(f)
    assert (meta["width"], meta["height"], meta["target"], meta["seed"]) == (320, 160, 1, 0)
    assert sorted(meta["T"]) == ["0", "2"] and np.array(meta["T"]["0"]).shape == (4, 4)
    for k, e in enumerate(meta["frames"]):
        assert os.path.getsize(os.path.join(seq_dir, e["raw"])) == 3 * 160 * 320 * 4
        png = np.asarray(Image.open(os.path.join(seq_dir, e["png"]))).transpose(2, 0, 1) / 255.0
        assert np.abs(png - seq["images"][k]).max() <= 0.5 / 255 + 1e-6
    depth = seq["depth_map"]
    assert 3.0 < depth.min() and depth.max() < 25.0  # the box: ground near, far wall at z = 24
    img = seq["images"][1]
    assert 0.0 < img.min() and img.max() < 1.0 and img.std() > 0.2  # strong contrast, unclipped


def test_pose_params_reproduce_T(seq):
    for s, T in seq["T_f32"].items():
        pp = seq["pose_params"][str(s)]
        assert pp["invert"] == (s < seq["target"])  # PPGeo: invert=(frame_id < 0)
        M = P.transformation_from_parameters(pp["axisangle"], pp["translation"], pp["invert"])
        np.testing.assert_allclose(M.numpy(), T, atol=1e-5)


def test_true_geometry_grid_hits_the_same_surface_point(seq_dir, seq):
    """Project the target's ray-cast world points into frame 0 directly and compare with the
    torch grid (checks T's direction, X_src = T X_tgt, and the pixel-centre convention)."""
    points, _ = S.ray_cast(1)
    cam0 = (points - S.POSITIONS[0]) @ S.yaw_rotation(S.YAWS[0])  # world -> frame-0 camera
    pix = cam0 @ S.K.T
    expect = pix[..., :2] / pix[..., 2:]
    grid = S.read_f32(os.path.join(seq_dir, "reference", "grid.f32"), (160, 320, 2))
    assert np.abs(grid - expect).max() < 1e-3  # measured 6.5e-5 px


def test_true_geometry_error_is_near_zero(seq):
    r = check(seq, seq["K_f32"])
    # Measured (seed 0): min error 8.8e-5, identity baseline 0.173, automask keeps 100 %;
    # source 0 alone: reprojection 1.2e-4 vs identity 0.217 (source 2 loses its borders).
    assert r["min_error_mean"] < 1e-3
    assert r["min_error_mean"] < 0.01 * r["identity_mean"]
    assert r["identity_mean"] > 0.1
    assert r["automask_fraction"] > 0.999
    m = r["maps"]
    assert m["reprojection"][0].mean() < 0.1 * m["identity"][0].mean()


def test_wrong_focal_length_is_clearly_worse(seq):
    true = check(seq, seq["K_f32"])["min_error_mean"]
    focal = check(seq, scaled_K(seq["K_f32"], 1.2, 1.0))["min_error_mean"]
    full = check(seq, scaled_K(seq["K_f32"], 1.2, 1.2))["min_error_mean"]
    # Measured: true 8.8e-5, fx/fy x1.2 0.0138, fx/fy/cx/cy x1.2 0.083. Forward motion hardly
    # observes the focal length (it cancels for motion along the axis); the yaw carries the signal.
    assert focal > 30 * true and focal > 5e-3
    assert full > 0.3 * check(seq, seq["K_f32"])["identity_mean"]


@pytest.mark.parametrize("T", [
    np.array([[1, 0, 0, 0.4], [0, 1, 0, -0.1], [0, 0, 1, -0.8], [0, 0, 0, 1]], np.float32),
    np.block([[S.yaw_rotation(0.08) @ np.array([[1, 0, 0], [0, np.cos(0.03), -np.sin(0.03)],
                                                [0, np.sin(0.03), np.cos(0.03)]]), np.zeros((3, 1))],
              [np.zeros((1, 3)), np.ones((1, 1))]]).astype(np.float32),
], ids=["translation", "rotation"])
def test_torch_warp_matches_numpy(seq, T):
    src, depth, K = seq["images"][0], seq["depth_map"], seq["K_f32"]
    warped, grid = P.warp(P.as_f32(src), P.as_f32(depth), P.as_f32(K), P.as_f32(T))
    ref, ref_grid = numpy_warp(src, depth, K, T)
    assert (ref_grid[..., 0] < 0).any() or (ref_grid[..., 0] > 319).any()  # border padding is hit
    assert np.abs(grid.numpy() - ref_grid).max() < 1e-3
    assert np.abs(warped.numpy() - ref).max() < 1e-5  # measured 4.7e-6 (translation), 3.7e-6 (rotation)


def test_reference_fixtures(seq_dir):
    ref = os.path.join(seq_dir, "reference")
    with open(os.path.join(ref, "index.json")) as f:
        index = json.load(f)
    files = {e["name"]: e for e in index["files"]}
    for e in files.values():
        assert os.path.getsize(os.path.join(ref, e["name"])) == 4 * np.prod(e["shape"])
    load = lambda n: S.read_f32(os.path.join(ref, n), files[n]["shape"])
    # Sampler: torch grid_sample (align_corners=True, border) against numpy bilinear + clamp.
    img, grid = load("sampler_image.f32"), load("sampler_grid.f32")
    assert grid[..., 0].min() < -4 and grid[..., 0].max() > 63 + 4
    out = numpy_bilinear_border(img, np.float64(grid[..., 0]), np.float64(grid[..., 1]))
    assert np.abs(load("sampler_out.f32") - out).max() < 1e-5
    # SSIM and the reprojection loss against numpy.
    x, y = load("ssim_x.f32"), load("ssim_y.f32")
    ssim = numpy_ssim(x, y)
    assert np.abs(load("ssim_map.f32") - ssim).max() < 1e-5
    loss = 0.85 * ssim.mean(0) + 0.15 * np.abs(y - np.float64(x)).mean(0)
    assert np.abs(load("ssim_reprojection.f32") - loss).max() < 1e-5
    cases = index["automask"]["cases"]
    assert set(cases) == {"true", "k_focal_x1.2", "k_all_x1.2"}
    assert cases["true"]["min_error_mean"] < 0.01 * cases["true"]["identity_mean"]
    assert index["tolerance_abs"] == 1e-4
