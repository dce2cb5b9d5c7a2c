"""The keypoint noise read from verified matches."""

import os

import numpy as np
import pytest

from cheaper_nerf_tf.capture import ladder, noise
from conftest import FERN


def _two_view(rng, n=4000, f=400.0, size=(640, 480)):
    """Points seen by two cameras (K shared); returns F, the true matches x1, x2 [n, 2]."""
    k = np.array([[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1]])
    angle = np.radians(8.0)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0],
                    [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([-0.5, 0.05, 0.02])  # camera 2 from camera 1: x2 = R x1 + t
    xyz = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1, n), rng.uniform(3, 6, n)], 1)
    x1 = xyz @ k.T
    x2 = (xyz @ rot.T + t) @ k.T
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    inv_k = np.linalg.inv(k)
    return inv_k.T @ (tx @ rot) @ inv_k, x1[:, :2] / x1[:, 2:], x2[:, :2] / x2[:, 2:]


def test_sampson_distance_is_zero_on_the_geometry_and_the_offset_across_it():
    f, x1, x2 = _two_view(np.random.default_rng(0), n=50)
    assert np.max(noise.sampson_distances(f, x1, x2)) < 1e-8
    # moving x2 by d along the normal of its epipolar line changes the residual by d |l|;
    # the distance is that over the gradient's length, from both images
    line = np.concatenate([x1, np.ones((50, 1))], 1) @ f.T
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    moved = x2 + 0.7 * normal
    ftx2 = np.concatenate([moved, np.ones((50, 1))], 1) @ f
    expect = 0.7 * np.linalg.norm(line[:, :2], axis=1) / np.sqrt(
        np.sum(line[:, :2] ** 2, 1) + np.sum(ftx2[:, :2] ** 2, 1))
    np.testing.assert_allclose(noise.sampson_distances(f, x1, moved), expect, rtol=1e-9)


@pytest.mark.parametrize("sigma", [0.3, 1.2])
def test_the_median_sampson_distance_recovers_the_noise_of_the_keypoints(sigma):
    rng = np.random.default_rng(1)
    f, x1, x2 = _two_view(rng)
    d = noise.sampson_distances(f, x1 + rng.normal(0, sigma, x1.shape),
                                x2 + rng.normal(0, sigma, x2.shape))
    # 5% of outliers, as RANSAC's 4-px inlier band lets through, barely move the median
    d[: len(d) // 20] = rng.uniform(0, 4, len(d) // 20)
    assert noise.MAD_TO_SIGMA * np.median(d) == pytest.approx(sigma, rel=0.06)


def test_blurred_photos_read_as_noisier_than_sharp_ones(tmp_path):
    """fern's first six photos, and the same blurred (sigma 3 px): what the database of
    real matches says, through pycolmap's own extraction and verification."""
    pycolmap = pytest.importorskip("pycolmap")
    if not os.path.isdir(os.path.join(FERN, "images_8")):
        pytest.skip("fern is not in the shared data")
    from PIL import Image, ImageFilter

    names = sorted(os.listdir(os.path.join(FERN, "images_8")))[:6]
    sigmas = {}
    for kind in ("sharp", "blurred"):
        folder = tmp_path / kind
        folder.mkdir()
        for name in names:
            img = Image.open(os.path.join(FERN, "images_8", name)).convert("RGB")
            if kind == "blurred":
                img = img.filter(ImageFilter.GaussianBlur(3))
            img.save(folder / name)
        db = str(tmp_path / f"{kind}.db")
        extract, matching, verify, _ = ladder.options(ladder.LADDER[0], 504)
        pycolmap.extract_features(db, str(folder), extraction_options=extract,
                                  camera_mode=pycolmap.CameraMode.SINGLE,
                                  device=pycolmap.Device.cpu)
        pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verify,
                                  device=pycolmap.Device.cpu)
        sigmas[kind], used = noise.keypoint_sigma(db)
        assert used > 1000
    # 0.30 and 0.70 px over all twenty photos (docs/lab-notebook.md)
    assert 0.15 < sigmas["sharp"] < 0.45 and sigmas["blurred"] > 1.6 * sigmas["sharp"]


def test_sharpening_keeps_names_and_sizes_and_steepens_a_blurred_edge(tmp_path):
    from PIL import Image, ImageFilter

    from cheaper_nerf_tf.capture import features

    edge = np.zeros((40, 60, 3), np.uint8)
    edge[:, 30:] = 200
    src = tmp_path / "src"
    src.mkdir()
    blurred = Image.fromarray(edge).filter(ImageFilter.GaussianBlur(3))
    blurred.save(src / "a.png")
    blurred.save(src / "b.jpg", quality=95)
    out = features.sharpen_photos(str(src), ["a.png", "b.jpg"], str(tmp_path / "out"), 60)
    for name in ("a.png", "b.jpg"):
        before = np.asarray(Image.open(src / name), np.float32)[20, :, 0]
        after = np.asarray(Image.open(os.path.join(out, name)), np.float32)
        assert after.shape == (40, 60, 3)
        # the steepest step across the edge grows, and it stays where it was
        assert np.abs(np.diff(after[20, :, 0])).max() > 1.3 * np.abs(np.diff(before)).max()
        assert abs(np.argmax(np.diff(after[20, :, 0])) - np.argmax(np.diff(before))) <= 1
