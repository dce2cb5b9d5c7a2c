"""Captures as capture tools write them: the lens models, the transforms.json and COLMAP
readers, the scene kind and its normalised coordinates (data/cameras.py, transforms.py,
colmap.py, scene_kind.py)."""
import json
import os

import numpy as np
import pytest

from cheaper_nerf_tf.config import DataConfig
from cheaper_nerf_tf.data import (
    cameras,
    load_scene,
    procedural_360,
    resolve_dataset_type,
    scene_kind,
)
from cheaper_nerf_tf.data.transforms import load_transforms
from cheaper_nerf_tf.errors import DataError
from cheaper_nerf_tf.rendering import rays
from conftest import FERN

FRUIT = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "captures",
                     "fruit")
OPENCV = cameras.Intrinsics(64, 48, 50.0, 52.0, 33.0, 23.0, "OPENCV",
                            (-0.2, 0.05, 0.01, 0.0, 0.003, -0.002))
FISHEYE = cameras.Intrinsics(64, 48, 30.0, 30.0, 32.0, 24.0, "OPENCV_FISHEYE",
                             (0.05, -0.01, 0.002, -0.0005, 0.0, 0.0))


@pytest.mark.parametrize("intr", [OPENCV, FISHEYE], ids=["opencv", "fisheye"])
def test_the_inverse_lens_is_the_forward_one_undone(intr):
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-0.6, 0.6, (2, 500))
    xd, yd = intr.distort(x, y)
    ux, uy = intr.undistort(xd, yd)
    np.testing.assert_allclose(ux, x, atol=1e-10)
    np.testing.assert_allclose(uy, y, atol=1e-10)
    # every pixel's ray projects back onto its pixel centre (float32 table: 1e-3 px)
    table = intr.directions()
    v, u = np.meshgrid(np.arange(intr.height) + 0.5, np.arange(intr.width) + 0.5,
                       indexing="ij")
    np.testing.assert_allclose(intr.project(table), np.stack([u, v], -1), atol=1e-3)


def test_a_distorted_lens_bends_the_rays_a_pinhole_would_send():
    flat = cameras.Intrinsics(64, 48, 50.0, 52.0, 33.0, 23.0)
    corner_bent, corner_flat = OPENCV.directions()[0, 0], flat.directions()[0, 0]
    assert np.linalg.norm(corner_bent - corner_flat) > 0.05  # barrel: -0.2 k1 moves it
    np.testing.assert_allclose(OPENCV.directions()[23, 32], flat.directions()[23, 32],
                               atol=1e-3)  # about nothing at the principal point


def test_the_centred_pinhole_table_is_nerfs_own_formula():
    intr = cameras.pinhole(6, 4, 5.0)
    assert intr.is_centred_pinhole()
    py, px = np.meshgrid(np.arange(4), np.arange(6), indexing="ij")
    np.testing.assert_allclose(intr.directions(),
                               rays.camera_directions(px, py, 4, 6, 5.0).numpy(), atol=1e-6)


def test_colmap_parameters_map_onto_the_models():
    simple = cameras.from_colmap("SIMPLE_RADIAL", 10, 8, [9.0, 5.0, 4.0, -0.1])
    assert (simple.fx, simple.fy, simple.model, simple.dist[0]) == (9.0, 9.0, "OPENCV", -0.1)
    cv = cameras.from_colmap("OPENCV", 10, 8, [9, 8, 5, 4, 0.1, 0.2, 0.3, 0.4])
    assert cv.dist == (0.1, 0.2, 0.0, 0.0, 0.3, 0.4)
    with pytest.raises(DataError, match="undistort the images first"):
        cameras.from_colmap("FOV", 10, 8, [1, 2, 3, 4, 5])
    with pytest.raises(DataError, match="expected 4"):
        cameras.from_colmap("PINHOLE", 10, 8, [1, 2, 3])


def test_an_uninvertible_lens_is_refused():
    wild = cameras.Intrinsics(64, 48, 5.0, 5.0, 32.0, 24.0, "OPENCV", (-3.0, 0, 0, 0, 0, 0))
    with pytest.raises(DataError, match="cannot be inverted"):
        wild.directions()


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return procedural_360.write_capture(str(tmp_path_factory.mktemp("capture")), n_views=16,
                                        width=40, height=30)


def test_a_transforms_capture_is_read_with_its_lens_and_found_to_be_360(capture):
    cfg = DataConfig(scene="custom", data_dir=capture)
    assert resolve_dataset_type(cfg) == "transforms"
    lines = []
    scene = load_scene(cfg, log=lines.append)
    assert scene.kind == "360" and "360" in lines[0] and "from the cameras" in lines[0]
    assert scene.intrinsics.model == "OPENCV" and scene.intrinsics.dist[0] == -0.05
    assert (scene.height, scene.width) == (30, 40)
    assert list(scene.splits["test"]) == [0, 8] and len(scene.splits["train"]) == 14
    # normalised: the ball the cameras look at on the origin, the cameras in [-1, 1]^3
    # with the largest coordinate 1, their up +z
    pos = scene.poses[:, :3, 3]
    assert np.abs(pos).max() == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(pos.mean(0)[:2], 0.0, atol=1e-5)
    assert np.all(scene.poses[:, 2, 1] > 0.9)
    # a photo's pixels are what its lens's rays see in the generator's world (the
    # file's own matrix, its positions scaled back), so the table is the lens
    d = scene.directions()
    assert d is not None and d.shape == (30, 40, 3)
    frame = json.load(open(os.path.join(capture, "transforms.json")))["frames"][1]
    c2w = np.asarray(frame["transform_matrix"])
    dirs = d.reshape(-1, 3) @ c2w[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    eye = c2w[:3, 3] / 3.0  # write_capture's scale
    want = procedural_360.colours(np.broadcast_to(eye, dirs.shape), dirs)
    np.testing.assert_allclose(scene.images[1].reshape(-1, 3), want, atol=1.0 / 255)
    # the normalisation is one similarity of the world: relative camera positions keep
    # their ratios
    raw = np.stack([np.asarray(f["transform_matrix"])[:3, 3] for f in json.load(
        open(os.path.join(capture, "transforms.json")))["frames"]])
    ratio = np.linalg.norm(pos[1] - pos[0]) / np.linalg.norm(raw[1] - raw[0])
    assert np.linalg.norm(pos[5] - pos[2]) == pytest.approx(
        ratio * np.linalg.norm(raw[5] - raw[2]), rel=1e-4)


def test_forced_kinds_and_downscaling_keep_the_lens(capture):
    lines = []
    scene = load_transforms(capture, kind="object", log=lines.append)
    assert scene.kind == "object" and "--scene_kind" in lines[0]
    assert scene.far > scene.near > 0 and scene.far < 10
    half = scene.downscaled(2)
    assert half.intrinsics.width == 20 and half.intrinsics.cx == pytest.approx(
        scene.intrinsics.cx / 2)
    assert half.directions().shape == (15, 20, 3)


def test_near_moves_where_every_ray_starts_and_bad_ones_are_one_line(capture):
    import dataclasses

    cfg = DataConfig(scene="custom", data_dir=capture)
    default = load_scene(cfg, log=lambda s: None)
    moved = load_scene(dataclasses.replace(cfg, near=0.1), log=lambda s: None)
    assert default.near == pytest.approx(0.2) and moved.near == pytest.approx(0.1)
    assert moved.far == default.far
    with pytest.raises(DataError, match="not before the scene's far bound"):
        load_scene(dataclasses.replace(cfg, near=2e3), log=lambda s: None)
    if os.path.isdir(FERN):  # a forward-facing capture in NDC takes none
        with pytest.raises(DataError, match="sampled in NDC"):
            load_scene(DataConfig(scene="fern", data_dir=FERN, near=0.2), log=lambda s: None)


def _edit(capture, tmp_path, change):
    import shutil

    root = str(tmp_path / "edited")
    shutil.copytree(capture, root)
    path = os.path.join(root, "transforms.json")
    meta = json.load(open(path))
    change(meta, root)
    json.dump(meta, open(path, "w"))
    return root


@pytest.mark.parametrize("change, message", [
    (lambda m, r: os.remove(os.path.join(r, m["frames"][3]["file_path"])), "image not found"),
    (lambda m, r: m.update(camera_model="EQUIRECTANGULAR"), "camera_model 'EQUIRECTANGULAR'"),
    (lambda m, r: m["frames"][2].update(transform_matrix=[[float("nan")] * 4] * 4), "NaN"),
    (lambda m, r: m["frames"][2].update(transform_matrix=[1, 2, 3]), "4x4"),
    (lambda m, r: m.update(frames=[]), "no 'frames'"),
    (lambda m, r: [m.pop(k) for k in ("fl_x", "fl_y")], "no focal length"),
    (lambda m, r: m["frames"][1].update(fl_x=99.0), "different intrinsics"),
    (lambda m, r: m.update(train_filenames=["images/nope.png"], test_filenames=[]),
     "names 'images/nope.png'"),
], ids=["missing-image", "model", "nan", "shape", "no-frames", "no-focal", "two-cameras",
        "split-names"])
def test_a_broken_transforms_file_is_one_line_naming_it(capture, tmp_path, change, message):
    root = _edit(capture, tmp_path, change)
    with pytest.raises(DataError, match=message) as e:
        load_transforms(root, log=lambda s: None)
    assert "\n" not in str(e.value)


def test_split_lists_and_extensionless_paths_are_honoured(capture, tmp_path):
    def change(meta, root):
        for fr in meta["frames"]:
            fr["file_path"] = fr["file_path"][:-4]  # Blender's habit: no extension
        names = [fr["file_path"] for fr in meta["frames"]]
        meta.update(train_filenames=names[2:], test_filenames=names[:2])

    scene = load_transforms(_edit(capture, tmp_path, change), log=lambda s: None)
    assert list(scene.splits["test"]) == [0, 1] and len(scene.splits["train"]) == 14


def test_a_colmap_model_reads_as_the_same_capture(capture, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    meta = json.load(open(os.path.join(capture, "transforms.json")))
    root = tmp_path / "colmap"
    (root / "images").mkdir(parents=True)
    (root / "sparse" / "0").mkdir(parents=True)
    rec = pycolmap.Reconstruction()
    k1, k2, p1, p2 = meta["k1"], meta["k2"], meta["p1"], meta["p2"]
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        model="OPENCV", width=meta["w"], height=meta["h"], camera_id=1,
        params=[meta["fl_x"], meta["fl_y"], meta["cx"], meta["cy"], k1, k2, p1, p2]))
    for i, fr in enumerate(meta["frames"]):
        name = os.path.basename(fr["file_path"])
        os.link(os.path.join(capture, fr["file_path"]), root / "images" / name)
        c2w = np.asarray(fr["transform_matrix"])
        c2w[:3, :3] = c2w[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # OpenGL -> OpenCV
        w2c = np.linalg.inv(c2w)
        rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[:3, :3]), w2c[:3, 3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1,
                                                        image_id=i + 1), rigid)
    rec.write(str(root / "sparse" / "0"))
    cfg = DataConfig(scene="custom", data_dir=str(root))
    assert resolve_dataset_type(cfg) == "colmap"
    a, b = load_scene(cfg, log=lambda s: None), load_transforms(capture, log=lambda s: None)
    assert a.kind == b.kind == "360" and a.intrinsics == b.intrinsics
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-5)


def test_the_kind_comes_from_where_the_cameras_look():
    ring = np.stack([rays.orbit_pose(th, -20.0, 3.0) for th in range(0, 360, 30)])
    assert scene_kind.classify(ring)[0] == "360"
    forward = np.stack([rays.look_at(np.array([x, 0.1 * x, 0.0]), np.array([0, 0, -5.0]),
                                     np.array([0, 1.0, 0])) for x in np.linspace(-1, 1, 9)])
    kind, why = scene_kind.classify(forward)
    assert kind == "forward" and "degrees" in why
    assert scene_kind.classify(forward, has_alpha=True)[0] == "object"


def test_normalising_puts_the_focus_on_the_origin_and_up_on_z():
    # a ring around (5, -2, 1), tilted so that its up is world +y, 10 units across
    tilt = np.array([[1.0, 0, 0, 5], [0, 0, 1, -2], [0, -1, 0, 1], [0, 0, 0, 1]])
    ring = np.stack([tilt @ rays.orbit_pose(th, -20.0, 5.0) for th in range(0, 360, 30)])
    norm = scene_kind.normalise(ring, "360")
    pos = norm.poses[:, :3, 3]
    assert np.abs(pos).max() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(pos[:, :2].mean(0), 0.0, atol=1e-6)
    assert np.all(norm.poses[:, 2, 1] > 0.9)  # each camera's up about +z
    # the transform maps the world's cameras onto the normalised ones
    np.testing.assert_allclose((norm.transform @ ring[:, :, 3:])[:, :3, 0], pos, atol=1e-5)
    assert (norm.near, norm.far) == (scene_kind.NEAR_360, scene_kind.FAR)
    # the orbit goes round the origin at the cameras' height, looking at it
    eye = norm.render_poses[:, :3, 3]
    assert np.allclose(eye[:, 2], pos[:, 2].mean(), atol=1e-5)
    look = -norm.render_poses[:, :3, 2]
    np.testing.assert_allclose(np.cross(look, -eye), 0.0, atol=1e-5)


@pytest.mark.skipif(not os.path.isdir(FRUIT), reason="../shared/data/captures/fruit absent")
def test_the_fruit_capture_reads_as_a_360_scene_through_its_lens():
    scene = load_transforms(FRUIT, log=lambda s: None)
    assert scene.kind == "360" and (scene.height, scene.width) == (806, 605)
    assert len(scene.splits["test"]) == 11 and scene.intrinsics.distorted
    intr = scene.intrinsics
    u = intr.project(scene.directions())
    assert np.abs(u[..., 0] - (np.arange(605) + 0.5)).max() < 1e-2


def test_peer_patches_are_the_same_pixels_on_both_sides():
    from experiments.peers import patches

    a, b = patches.corners(3, 806, 605), patches.corners(3, 806, 605)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, patches.corners(4, 806, 605))
    assert a.min() >= 0 and a[:, 0].max() <= 806 - patches.SIZE
    image = np.random.default_rng(0).random((806, 605, 3))
    crops = patches.crop(image, 3)
    centres = patches.pixel_centres(3, 806, 605)
    rows, cols = (centres[..., 0] - 0.5).astype(int), (centres[..., 1] - 0.5).astype(int)
    np.testing.assert_array_equal(crops, image[rows, cols])
