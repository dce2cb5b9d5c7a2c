"""Input that should not get past the front door: flag ranges, malformed scene files,
unusual image formats, and files a user may have downloaded from anywhere."""

import dataclasses
import json
import math
import os
import tempfile
import types

import imageio.v3 as iio
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cheaper_nerf_tf import config as config_lib
from cheaper_nerf_tf import methods
from cheaper_nerf_tf.data import Scene, load_blender, load_llff
from cheaper_nerf_tf.errors import ConfigError, DataError, UserError
from conftest import write_blender_scene

# --- flag ranges ---------------------------------------------------------------------------


def numeric_fields():
    sections = {"data": config_lib.DataConfig, "model": config_lib.ModelConfig,
                "render": config_lib.RenderConfig, "train": config_lib.TrainConfig}
    for section, cls in sections.items():
        for f in dataclasses.fields(cls):
            default = getattr(cls(), f.name)
            if isinstance(default, (int, float)) and not isinstance(default, bool):
                yield section, f.name, default


def test_every_numeric_setting_has_a_range():
    missing = [name for _, name, _ in numeric_fields() if name not in config_lib.RANGES]
    assert not missing, f"settings without a range check: {missing}"


def _outside(spec: str, is_int: bool):
    """Values just outside an interval spec such as '(0, 1]' (and NaN for floats)."""
    lo, hi = (float(x) for x in spec[1:-1].split(","))
    out = [lo if spec[0] == "(" else lo - 1]
    if math.isfinite(hi):
        out.append(hi if spec[-1] == ")" else hi + 1)
    if not is_int:
        out.append(float("nan"))
    return [int(v) if is_int else v for v in out]


@pytest.mark.parametrize("section,name,default", list(numeric_fields()))
def test_out_of_range_values_are_one_line_naming_the_flag(section, name, default):
    spec = config_lib.RANGES[name]
    config_lib.Config().validate()  # the defaults themselves are in range
    for value in _outside(spec, isinstance(default, int)):
        cfg = config_lib.Config().replace(**{section: {name: value}})
        with pytest.raises(ConfigError) as e:
            cfg.validate()
        msg = str(e.value)
        assert msg.startswith(f"--{name}=") and spec in msg and "\n" not in msg


def test_unknown_precision_and_method_names_are_rejected():
    with pytest.raises(ConfigError, match="--precision='bf16' is not one of"):
        config_lib.Config(train=config_lib.TrainConfig(precision="bf16")).validate()
    with pytest.raises(ConfigError, match="--method='cheap' is not one of vanilla, cheaper"):
        methods.resolve(config_lib.Config(render=config_lib.RenderConfig(method="cheap")))
    with pytest.raises(ConfigError, match="--aabb=.*6 finite numbers"):
        config_lib.Config(render=config_lib.RenderConfig(
            aabb=(0, 0, 0, 1, 1, float("inf")))).validate()


# --- image formats ---------------------------------------------------------------------------


def test_blender_reads_16_bit_and_grayscale_pngs(tmp_path):
    root = write_blender_scene(tmp_path / "scene", size=8)
    train0 = os.path.join(root, "train", "r_0.png")
    gray = iio.imread(train0)[..., :3].mean(-1).astype(np.uint8)
    iio.imwrite(train0, gray)
    scene = load_blender(root)
    assert scene.images.shape[1:] == (8, 8, 3)
    np.testing.assert_allclose(scene.images[0], np.repeat(gray[..., None], 3, -1) / 255.0,
                               atol=1e-6)
    iio.imwrite(train0, gray.astype(np.uint16) * 257)  # the same picture in 16 bits
    assert iio.imread(train0).dtype == np.uint16
    np.testing.assert_allclose(load_blender(root).images[0], scene.images[0], atol=1e-6)


def write_llff_scene(root, n=3, size=(6, 8), channels=3, poses_bounds=None):
    os.makedirs(os.path.join(root, "images_8"), exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        img = (rng.random(size + (channels,)) * 255).astype(np.uint8)
        iio.imwrite(os.path.join(root, "images_8", f"{i:03d}.png"), img)
    if poses_bounds is None:
        poses_bounds = []
        for i in range(n):
            # LLFF's [down, right, back] columns, cameras side by side looking along -z
            rot = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], np.float64)
            hwf = np.array([[size[0] * 8], [size[1] * 8], [50.0]])
            pose = np.concatenate([rot, [[0.1 * i], [0], [0]], hwf], 1)
            poses_bounds.append(np.concatenate([pose.ravel(), [2.0, 10.0]]))
        poses_bounds = np.array(poses_bounds)
    np.save(os.path.join(root, "poses_bounds.npy"), poses_bounds)
    return str(root)


def test_llff_alpha_channels_are_composited_over_black(tmp_path):
    rgb = load_llff(write_llff_scene(tmp_path / "rgb"), llffhold=2)
    root = write_llff_scene(tmp_path / "rgba", channels=4)
    path = os.path.join(root, "images_8", "000.png")
    img = iio.imread(path)
    img[..., 3] = 255
    img[0, 0, 3] = 0  # one transparent pixel
    iio.imwrite(path, img)
    scene = load_llff(root, llffhold=2)
    assert scene.images.shape[-1] == 3 and rgb.images.shape == scene.images.shape
    np.testing.assert_allclose(scene.images[0, 0, 0], 0.0)
    np.testing.assert_allclose(scene.images[0, 1:, 1:], img[1:, 1:, :3] / 255.0, atol=1e-6)


def test_nan_in_poses_or_bounds_is_rejected(tmp_path):
    root = write_llff_scene(tmp_path / "llff")
    pb = np.load(os.path.join(root, "poses_bounds.npy"))
    for col in (3, 16):  # a rotation entry, a far bound
        bad = pb.copy()
        bad[1, col] = np.nan
        np.save(os.path.join(root, "poses_bounds.npy"), bad)
        with pytest.raises(DataError, match=r"NaN or Inf in row\(s\) \[1\]"):
            load_llff(root)
    blender = write_blender_scene(tmp_path / "blender", size=8)
    path = os.path.join(blender, "transforms_test.json")
    with open(path) as f:
        meta = json.load(f)
    meta["frames"][0]["transform_matrix"][0][3] = "Infinity"
    with open(path, "w") as f:
        json.dump(meta, f)
    with pytest.raises(DataError, match="transform_matrix of ./test/r_0 .* NaN or Inf"):
        load_blender(blender)


def test_a_pickled_poses_bounds_is_rejected_without_running_it(tmp_path):
    root = write_llff_scene(tmp_path / "llff")
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    np.save(os.path.join(root, "poses_bounds.npy"), np.array([Payload()], dtype=object),
            allow_pickle=True)
    with pytest.raises(DataError, match="cannot read .*poses_bounds.npy as a numeric"):
        load_llff(root)
    assert not marker.exists()


# --- malformed scene files (property tests) ---------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=8),
    lambda children: st.lists(children, max_size=5)
    | st.dictionaries(st.text(max_size=6), children, max_size=5),
    max_leaves=20)
matrices = st.one_of(
    json_values,
    st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=True) | st.integers(),
                      min_size=0, max_size=5), min_size=0, max_size=5))
frames = st.lists(st.one_of(
    json_values,
    st.fixed_dictionaries({"file_path": st.sampled_from(["./train/r_0", "./train/r_1", "",
                                                          "../x", "./train/r_0.png"])
                           | json_values,
                           "transform_matrix": matrices})), max_size=3)
transforms = st.one_of(
    json_values,
    st.fixed_dictionaries({"camera_angle_x": json_values | st.floats(-4, 4),
                           "frames": frames}),
    st.binary(max_size=64))  # not even text


def assert_sane(scene: Scene):
    assert np.all(np.isfinite(scene.poses)) and np.all(np.isfinite(scene.images))
    assert math.isfinite(scene.focal) and scene.focal > 0 and scene.near < scene.far


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(content=transforms)
def test_malformed_transforms_json_gives_only_project_errors(content):
    with tempfile.TemporaryDirectory() as tmp:
        root = write_blender_scene(os.path.join(tmp, "scene"), size=4)
        data = content if isinstance(content, bytes) else json.dumps(content).encode()
        with open(os.path.join(root, "transforms_train.json"), "wb") as f:
            f.write(data)
        try:
            scene = load_blender(root)
        except UserError:
            return
        assert_sane(scene)


def _filled(rows, cols, fill, dtype):
    with np.errstate(invalid="ignore", over="ignore"):  # NaN/Inf cast to int on purpose
        return np.full((rows, cols), fill).astype(dtype)


poses_arrays = st.one_of(
    st.builds(_filled,
              st.integers(0, 4), st.sampled_from([15, 16, 17, 18]),
              st.floats(allow_nan=True, allow_infinity=True) | st.integers(-5, 5),
              st.sampled_from(["float32", "float64", "int64", "bool", "complex64"])),
    st.builds(lambda vals: np.array(vals, np.float64).reshape(-1, 17),
              st.lists(st.floats(-1e6, 1e6) | st.sampled_from([0.0, np.nan, np.inf]),
                       min_size=17 * 3, max_size=17 * 3)),
    st.builds(lambda x: np.array(x), st.lists(st.floats(), max_size=5)))


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(arr=poses_arrays | st.binary(max_size=200), perturb=st.booleans())
def test_malformed_poses_bounds_gives_only_project_errors(arr, perturb):
    with tempfile.TemporaryDirectory() as tmp:
        root = write_llff_scene(os.path.join(tmp, "llff"))
        path = os.path.join(root, "poses_bounds.npy")
        if isinstance(arr, bytes):
            with open(path, "wb") as f:
                f.write(arr)
        else:
            good = np.load(path)
            if perturb and arr.shape == good.shape and arr.dtype.kind == "f":
                arr = good + arr  # a valid file with some entries damaged
            np.save(path, arr)
        try:
            scene = load_llff(root, llffhold=2)
        except UserError:
            return
        assert_sane(scene)


def test_every_setting_is_declared_once_with_its_help_and_every_flag_has_a_setting():
    """config.py declares each setting once; the flags are generated from it."""
    from absl import flags

    from cheaper_nerf_tf.cli.flags import define_flags

    settings = {f.name: f for _, f in config_lib.settings()}
    assert not [n for n, f in settings.items() if not f.metadata["help"].strip()], \
        "settings without help"
    values = flags.FlagValues()
    define_flags(values)
    defined = {name for name in values if name not in flags.FlagValues()}
    assert defined == set(settings), (f"flags without a setting: {defined - set(settings)}; "
                                      f"settings without a flag: {set(settings) - defined}")
    for name, f in settings.items():
        assert values[name].help.endswith(f.metadata["help"])  # enums get their choices first
        if f.metadata["choices"]:
            assert f.default in f.metadata["choices"]


def test_the_resume_check_covers_exactly_the_settings_that_shape_variables():
    """checkpoints.settings_mismatch reads config.setting's `shapes`: changing any such
    setting is named, changing any other is not."""
    from cheaper_nerf_tf.methods import kinds
    from cheaper_nerf_tf.training.checkpoints import settings_mismatch

    base = methods.resolve(kinds.kind_defaults(config_lib.Config().replace(
        render={"method": "cheaper_occ", "n_importance": 8},
        model={"netdepth_fine": 4, "netwidth_fine": 64}, train={"precision": "mixed_float16"}),
        types.SimpleNamespace(kind="object", name="a box")))
    # a group's settings shape only the runs of a method that has the part
    group_base = {"hash": base.replace(render={"method": "cheaper_hash", "n_importance": 0}),
                  "proposal": base.replace(render={"method": "cheaper_prop",
                                                   "n_importance": 0})}
    for section, f in config_lib.settings():
        rule = f.metadata["shapes"]
        if rule in group_base:  # cheaper_occ has neither part
            old = getattr(getattr(base, section), f.name)
            unshaped = dataclasses.replace(getattr(base, section), **{
                f.name: old + ((1,) if isinstance(old, tuple) else 1)})
            assert not settings_mismatch(base.to_dict(),
                                         base.replace(**{section: vars(unshaped)}).to_dict())
        checked = group_base.get(rule, base)
        value = getattr(getattr(checked, section), f.name)
        if value is None:  # left open past the kind and the method (--near: the loader's)
            other = 0.5
        elif isinstance(value, bool):
            other = not value
        elif f.metadata["shapes"] == "presence":  # only whether it is > 0 counts
            other = 0 if value else 1
        elif isinstance(value, (int, float)):
            other = value + 1
        elif isinstance(value, tuple):
            other = value + (1,)
        elif f.metadata["choices"]:
            other = next(c for c in f.metadata["choices"] if c != value)
        else:
            other = value + "x"
        changed = checked.replace(**{section: {f.name: other}})
        named = settings_mismatch(checked.to_dict(), changed.to_dict())
        assert bool(named) == bool(f.metadata["shapes"]), (f.name, named)
        if named:
            assert named[0].startswith(f"--{f.name}")
