"""Scene loaders, ray generation and the embedded analytic scene."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf.config import DataConfig, TrainConfig
from cheaper_nerf_tf.data import batching, load_blender, load_llff, load_scene, procedural
from cheaper_nerf_tf.errors import DataError
from cheaper_nerf_tf.rendering import rays
from conftest import FERN, LEGO_100, ROOT, shared_scene, write_blender_scene


def assert_rotations_orthonormal(poses):
    rot = poses[:, :3, :3].astype(np.float64)
    eye = np.broadcast_to(np.eye(3), rot.shape)
    np.testing.assert_allclose(rot @ np.transpose(rot, [0, 2, 1]), eye, atol=1e-4)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-4)


def assert_centre_ray_along_minus_z(scene):
    """The ray through the image centre runs along the camera's -z axis."""
    h, w = scene.height, scene.width
    # pixel centres sit at i + 0.5, so the point (w/2, h/2) is "pixel" (w/2 - 0.5, h/2 - 0.5)
    px = tf.constant([w / 2 - 0.5])
    py = tf.constant([h / 2 - 0.5])
    c2w = scene.poses[:1]
    o, d = rays.rays_from_pixels(px, py, c2w, h, w, scene.focal)
    d = d.numpy()[0] / np.linalg.norm(d.numpy()[0])
    np.testing.assert_allclose(d, -c2w[0, :3, 2], atol=1e-5)
    np.testing.assert_allclose(o.numpy()[0], c2w[0, :3, 3], atol=1e-6)


def test_embedded_scene_loads_in_blender_layout(tiny_embedded):
    scene = load_scene(DataConfig(scene="embedded", data_dir=tiny_embedded, procedural_size=16))
    assert {k: len(v) for k, v in scene.splits.items()} == {"train": 6, "val": 2, "test": 2}
    assert scene.images.shape == (10, 16, 16, 3) and scene.images.dtype == np.float32
    assert 0.0 <= scene.images[:].min() and scene.images[:].max() <= 1.0
    assert scene.focal == pytest.approx(0.5 * 16 / np.tan(0.5 * procedural.CAMERA_ANGLE_X))
    assert (scene.near, scene.far) == (2.0, 6.0)
    np.testing.assert_array_equal(scene.background, [1, 1, 1])
    assert_rotations_orthonormal(scene.poses)
    assert_centre_ray_along_minus_z(scene)


def test_embedded_scene_is_deterministic(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    for root in (a, b):
        procedural.write_scene(root, size=8, n_train=2, n_val=1, n_test=1)
    for split in ("train", "test"):
        with open(os.path.join(a, f"transforms_{split}.json")) as f1, \
                open(os.path.join(b, f"transforms_{split}.json")) as f2:
            assert f1.read() == f2.read()
    sa = load_blender(a)
    sb = load_blender(b)
    np.testing.assert_array_equal(sa.images, sb.images)


def test_pngs_match_the_exact_renderer(tiny_embedded):
    """What the loader reads back is the exact rendering, up to 8-bit rounding."""
    scene = load_blender(tiny_embedded)
    analytic = procedural.AnalyticScene()
    i = scene.splits["test"][0]
    o, d = rays.image_rays(16, 16, scene.focal, scene.poses[i])
    out = analytic.render_exact(tf.reshape(o, [-1, 3]), tf.reshape(d, [-1, 3]), 2.0, 6.0)
    expected = out["rgb"].numpy() + (1 - out["acc"].numpy()[:, None])  # over white
    np.testing.assert_allclose(scene.images[i].reshape(-1, 3), expected, atol=2.5 / 255)


def test_slab_transmits_exp_minus_sigma_length():
    """A slab of density sigma and thickness L transmits exp(-sigma L), exactly."""
    sigma, half = 3.0, 0.25
    slab = procedural.Primitive("box", (0.0, 0.0, 0.0), (10.0, 10.0, half), sigma, (1, 1, 1))
    scene = procedural.AnalyticScene([slab], light=(0, 0, 1), ambient=1.0)
    o = np.array([[0.0, 0.0, 3.0], [0.2, -0.1, 3.0]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -2.0]])  # |d| = 2: same physical path
    out = scene.render_exact(o, d, 0.0, 6.0)
    np.testing.assert_allclose(out["acc"].numpy(), 1 - np.exp(-sigma * 2 * half), rtol=1e-12)
    np.testing.assert_allclose(out["rgb"].numpy()[:, 0], 1 - np.exp(-sigma * 2 * half),
                               rtol=1e-12)
    # expected depth of the first ray: integral over [2.75, 3.25] of t sigma exp(-sigma (t-2.75))
    t = np.linspace(2.75, 3.25, 200001)
    integrand = t * sigma * np.exp(-sigma * (t - 2.75))
    np.testing.assert_allclose(out["depth"].numpy()[0], np.trapezoid(integrand, t), rtol=1e-8)


def test_analytic_field_matches_primitives():
    scene = procedural.AnalyticScene()
    dense = scene.primitives[0]
    pts = np.array([[dense.center, [1.4, 1.4, 1.4]]])
    rgb, sigma = scene.field(pts, np.array([[0.0, 0.0, -1.0]]))
    assert sigma.numpy()[0, 0] == dense.density and sigma.numpy()[0, 1] == 0.0
    assert np.all(rgb.numpy()[0, 0] > 0) and np.all(rgb.numpy()[0, 0] <= 1)
    np.testing.assert_array_equal(scene.density(pts).numpy(), sigma.numpy())


def test_lego_100_loader():
    root = shared_scene(LEGO_100)
    scene = load_blender(root)
    assert {k: len(v) for k, v in scene.splits.items()} == {"train": 100, "val": 100, "test": 200}
    assert scene.images.shape[1:] == (100, 100, 3)
    with open(os.path.join(root, "transforms_train.json")) as f:
        angle = json.load(f)["camera_angle_x"]
    assert scene.focal == pytest.approx(0.5 * 100 / np.tan(0.5 * angle))
    assert_rotations_orthonormal(scene.poses)
    assert_centre_ray_along_minus_z(scene)
    skipped = load_blender(root, testskip=8, downscale=2)
    assert len(skipped.splits["test"]) == 25 and skipped.images.shape[1:] == (50, 50, 3)
    assert skipped.focal == pytest.approx(scene.focal / 2)


def test_fern_loader():
    root = shared_scene(FERN)
    scene = load_llff(root, factor=8, llffhold=8)
    assert scene.images.shape == (20, 378, 504, 3)
    np.testing.assert_array_equal(scene.splits["test"], [0, 8, 16])
    assert len(scene.splits["train"]) == 17
    raw = np.load(os.path.join(root, "poses_bounds.npy"))
    assert scene.focal == pytest.approx(raw[0, 14] * 504 / raw[0, 9])
    assert scene.ndc and (scene.near, scene.far) == (0.0, 1.0)
    assert_rotations_orthonormal(scene.poses)
    assert_centre_ray_along_minus_z(scene)
    # recentring puts the average camera at the origin, looking down -z
    np.testing.assert_allclose(scene.poses[:, :3, 3].mean(0), 0.0, atol=1e-5)
    sph = load_llff(root, do_spherify=True)
    assert not sph.ndc and sph.near > 0 and sph.far > sph.near
    np.testing.assert_allclose(np.sqrt((sph.poses[:, :3, 3] ** 2).sum(-1).mean()), 1.0, rtol=1e-5)
    assert_rotations_orthonormal(sph.poses)


def test_blender_downscale_is_an_area_average(tmp_path):
    root = write_blender_scene(tmp_path / "s", size=8, frames=1)
    full = load_blender(root, white_bkgd=False)
    half = load_blender(root, white_bkgd=False, downscale=2)
    assert half.images.shape[1:] == (4, 4, 3)
    assert half.focal == pytest.approx(full.focal / 2)
    # over black, compositing is rgb * alpha; block means of straight RGBA first
    import imageio.v3 as iio

    rgba = iio.imread(os.path.join(root, "train", "r_0.png")).astype(np.float64) / 255
    block = rgba.reshape(4, 2, 4, 2, 4).mean((1, 3))
    # images are stored as uint8: the nearest level, within half of one
    np.testing.assert_allclose(half.images[0], block[..., :3] * block[..., 3:],
                               atol=0.5 / 255 + 1e-6)


# --- bad input: one line naming the file and the fix ----------------------------------------

def test_missing_data_dir(tmp_path):
    with pytest.raises(DataError, match=r"scene folder not found: .*nope.*DATA_DIR"):
        load_blender(str(tmp_path / "nope"))


def test_missing_split_file(blender_dir):
    os.remove(os.path.join(blender_dir, "transforms_val.json"))
    with pytest.raises(DataError, match=r"transforms_val\.json"):
        load_blender(blender_dir)


def test_json_without_frames(blender_dir):
    with open(os.path.join(blender_dir, "transforms_test.json"), "w") as f:
        json.dump({"camera_angle_x": 0.7}, f)
    with pytest.raises(DataError, match=r"transforms_test\.json has no 'frames'"):
        load_blender(blender_dir)


def test_image_of_another_size(blender_dir):
    import imageio.v3 as iio

    iio.imwrite(os.path.join(blender_dir, "val", "r_1.png"), np.zeros((4, 4, 4), np.uint8))
    with pytest.raises(DataError, match=r"r_1\.png is 4x4 but .* is 8x8"):
        load_blender(blender_dir)


def test_poses_bounds_of_wrong_shape(tmp_path):
    root = tmp_path / "llff"
    (root / "images_8").mkdir(parents=True)
    np.save(root / "poses_bounds.npy", np.zeros((3, 15)))
    with pytest.raises(DataError, match=r"poses_bounds\.npy has shape \(3, 15\); expected \[N, 17\]"):
        load_llff(str(root))


def test_unknown_scene():
    with pytest.raises(DataError, match=r"unknown scene 'drumz'"):
        load_scene(DataConfig(scene="drumz"))


def test_messages_are_one_line(blender_dir):
    os.remove(os.path.join(blender_dir, "transforms_train.json"))
    with pytest.raises(DataError) as e:
        load_blender(blender_dir)
    assert "\n" not in str(e.value)


@pytest.mark.slow
def test_command_line_errors_exit_2_without_traceback(tmp_path):
    cmd = [sys.executable, "-m", "cheaper_nerf_tf.cli.train", "--scene=lego",
           f"--data_dir={tmp_path / 'missing'}", f"--run_dir={tmp_path / 'run'}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    err = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(err) == 1 and "missing" in err[0]


def test_makefile_rejects_unknown_scene():
    proc = subprocess.run(["make", "-s", "check-scene", "SCENE=drumz"], capture_output=True,
                          text=True, cwd=ROOT, timeout=60)
    assert proc.returncode != 0
    assert "unknown SCENE=drumz" in proc.stderr and "lego" in proc.stderr


# --- rays -----------------------------------------------------------------------------------

def test_ray_batches_are_a_function_of_seed_and_step(tiny_embedded):
    scene = load_blender(tiny_embedded)
    b = batching.RayBatcher(scene.images, scene.poses, scene.focal, batch_size=64, seed=3)
    x, y = b.batch(tf.constant(7)), b.batch(tf.constant(7))
    z = b.batch(tf.constant(8))
    np.testing.assert_array_equal(x["rgb"].numpy(), y["rgb"].numpy())
    assert not np.array_equal(x["origins"].numpy(), z["origins"].numpy()) or \
        not np.array_equal(x["rgb"].numpy(), z["rgb"].numpy())
    np.testing.assert_allclose(np.linalg.norm(x["viewdirs"].numpy(), axis=-1), 1.0, rtol=1e-5)
    first = next(iter(b.dataset(7, 9)))
    np.testing.assert_array_equal(first["rgb"].numpy(), x["rgb"].numpy())


def test_ray_batch_colours_match_their_pixels(tiny_embedded):
    """Each batch ray's colour is the pixel that the ray passes through."""
    scene = load_blender(tiny_embedded)
    b = batching.RayBatcher(scene.images, scene.poses, scene.focal, batch_size=32, seed=0)
    batch = b.batch(tf.constant(0))
    h = w = 16
    all_o, all_d, all_rgb = [], [], []
    for i in range(len(scene.images)):
        o, d = rays.image_rays(h, w, scene.focal, scene.poses[i])
        all_o.append(o.numpy().reshape(-1, 3))
        all_d.append(d.numpy().reshape(-1, 3))
        all_rgb.append(scene.images[i].reshape(-1, 3))
    all_o, all_d, all_rgb = map(np.concatenate, (all_o, all_d, all_rgb))
    for o, d, c in zip(batch["origins"].numpy(), batch["directions"].numpy(), batch["rgb"].numpy()):
        j = np.argmin(np.abs(all_o - o).sum(1) + np.abs(all_d - d).sum(1))
        np.testing.assert_allclose(all_rgb[j], c)


def test_precrop_keeps_rays_in_the_centre(tiny_embedded):
    scene = load_blender(tiny_embedded)
    b = batching.RayBatcher(scene.images, scene.poses, scene.focal, batch_size=512, seed=0,
                        precrop_iters=5, precrop_frac=0.5)
    crop = b.batch(tf.constant(4))["pixels"].numpy()
    assert crop[:, 1:].min() >= 4 and crop[:, 1:].max() < 12  # the central 8x8 of 16x16
    full = b.batch(tf.constant(5))["pixels"].numpy()
    assert full[:, 1:].min() < 4 and full[:, 1:].max() >= 12
    assert set(full[:, 0]) == set(range(len(scene.images)))


# --- images: uint8, read on first use -------------------------------------------------------

def test_image_set_reads_each_image_once_and_on_first_use():
    from cheaper_nerf_tf.data.images import ImageSet

    rng = np.random.default_rng(0)
    data = rng.random((5, 4, 6, 3)).astype(np.float32)
    reads = []

    def read(i):
        reads.append(i)
        return data[i]

    images = ImageSet(5, 4, 6, read)
    assert images.shape == (5, 4, 6, 3) and len(images) == 5 and reads == []
    np.testing.assert_allclose(images[2], data[2], atol=0.5 / 255 + 1e-7)
    assert images[2].dtype == np.float32 and reads == [2]
    images[2], images[-3]  # cached: no second read
    assert reads == [2] and images.resident_bytes == 4 * 6 * 3
    # lists, slices, boolean masks and tuples index as a float32 array would
    q = np.rint(data * 255) / 255
    np.testing.assert_allclose(images[[4, 0]], q[[4, 0]], atol=1e-6)
    np.testing.assert_allclose(images[1:3], q[1:3], atol=1e-6)
    np.testing.assert_allclose(images[np.arange(5) % 2 == 0], q[::2], atol=1e-6)
    np.testing.assert_allclose(images[3, 1:, 2], q[3, 1:, 2], atol=1e-6)
    np.testing.assert_allclose(np.asarray(images), q, atol=1e-6)
    # the stored form without keeping it resident
    fresh = ImageSet(5, 4, 6, read)
    np.testing.assert_array_equal(fresh.uint8([1], cache=False)[0], np.rint(data[1] * 255))
    assert fresh.resident_bytes == 0
    with pytest.raises(IndexError):
        images[5]


def test_blender_scene_reads_test_images_only_when_used(tmp_path):
    root = write_blender_scene(tmp_path / "s", size=8, frames=2)
    scene = load_blender(root)
    train, test = scene.splits["train"], scene.splits["test"]
    per_image = 8 * 8 * 3
    assert scene.images.resident_bytes == len(train) * per_image  # uint8, train split only
    scene.images[test[0]]
    assert scene.images.resident_bytes == (len(train) + 1) * per_image
    # the batcher samples the stored uint8 training pixels and converts them per batch
    b = batching.scene_batcher(scene, TrainConfig(seed=0), batch_size=16)
    assert b.images.dtype == tf.uint8
    rgb, pix = b.batch(0)["rgb"].numpy(), b.batch(0)["pixels"].numpy()
    want = np.stack([scene.images[train[i]][r, c] for i, r, c in pix])
    np.testing.assert_array_equal(rgb, want)
