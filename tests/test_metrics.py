"""PSNR, SSIM and LPIPS."""

import numpy as np
import pytest
from skimage.metrics import structural_similarity

from cheaper_nerf_tf.evaluation import metrics


def test_psnr():
    a = np.zeros((8, 8, 3), np.float32)
    assert metrics.psnr(a, a + 0.1) == pytest.approx(20.0, rel=1e-5)
    assert metrics.psnr(a, a) == float("inf")


@pytest.mark.parametrize("seed", [0, 1])
def test_ssim_agrees_with_scikit_image(seed):
    rng = np.random.default_rng(seed)
    a = rng.random((40, 48, 3)).astype(np.float32)
    b = np.clip(a + rng.normal(0, 0.2, a.shape), 0, 1).astype(np.float32)
    ref = structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
                                use_sample_covariance=False, data_range=1.0, channel_axis=-1)
    assert metrics.ssim(a, b) == pytest.approx(ref, abs=1e-5)
    assert metrics.ssim(a, a) == pytest.approx(1.0)


def _smooth_image(size=64):
    y, x = np.mgrid[0:size, 0:size] / size
    return np.stack([x, y, 0.5 + 0.5 * np.sin(6 * x * y)], -1).astype(np.float32)


@pytest.mark.parametrize("net", ["vgg", "alex"])
def test_lpips_zero_for_identical_and_grows_with_noise_and_blur(net):
    from scipy.ndimage import uniform_filter

    img = _smooth_image()
    rng = np.random.default_rng(0)
    assert metrics.lpips(img, img, net) == pytest.approx(0.0, abs=1e-7)
    noisy = [np.clip(img + rng.normal(0, s, img.shape), 0, 1) for s in (0.02, 0.1, 0.3)]
    d_noise = [metrics.lpips(img, n, net) for n in noisy]
    assert 0 < d_noise[0] < d_noise[1] < d_noise[2]
    blurred = [uniform_filter(img, size=(k, k, 1)) for k in (3, 7, 15)]
    d_blur = [metrics.lpips(img, b, net) for b in blurred]
    assert 0 < d_blur[0] < d_blur[1] < d_blur[2]


def test_lpips_weights_load_only_numpy(tmp_path, monkeypatch):
    import pickle

    (tmp_path / "vgg16.ckpt").write_bytes(pickle.dumps({"x": {"y": print}}))
    monkeypatch.setenv("LPIPS_WEIGHTS_DIR", str(tmp_path))
    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        metrics._load_params("vgg")
