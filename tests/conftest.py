"""Shared fixtures: tiny scenes written into tmp_path, and the shared real scenes."""

import json
import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_DATA = os.environ.get("CHEAPER_NERF_SHARED_DATA",
                             os.path.join(ROOT, "..", "shared", "data"))
LEGO_100 = os.path.join(SHARED_DATA, "nerf_synthetic", "lego_100")
FERN = os.path.join(SHARED_DATA, "nerf_llff_data", "fern")


def tiny_config(data_dir, run_dir, method="vanilla", **train):
    """A 2-step run of a tiny network on a scene of 16x16 views (tiny_embedded), with a
    fine stage except for cheaper_occ; **train overrides TrainConfig."""
    from cheaper_nerf_tf.config import Config, DataConfig, ModelConfig, RenderConfig, TrainConfig

    t = dict(run_dir=str(run_dir), batch_size=64, max_steps=2, log_every=1, image_every=2,
             ckpt_every=1)
    t.update(train)
    return Config(data=DataConfig(scene="embedded", data_dir=data_dir, procedural_size=16),
                  model=ModelConfig(netdepth=2, netwidth=16, netdepth_fine=2, netwidth_fine=16,
                                    skips=(), multires=4, multires_views=2),
                  # cheaper_occ marches along its grid, which has no fine stage
                  render=RenderConfig(method=method, n_samples=16, chunk=256,
                                      n_importance=0 if method == "cheaper_occ" else 8),
                  train=TrainConfig(**t))


def shared_scene(path: str) -> str:
    """The path of a shared scene, or skip the test saying where it was looked for."""
    if not os.path.isdir(path):
        pytest.skip(f"shared scene not found at {path} (set CHEAPER_NERF_SHARED_DATA)")
    return path


def write_blender_scene(root, size=8, frames=2, splits=("train", "val", "test"), alpha=True):
    """A tiny Blender-layout scene: random RGBA PNGs and poses on a circle."""
    import imageio.v3 as iio

    from cheaper_nerf_tf.rendering import rays

    rng = np.random.default_rng(0)
    for split in splits:
        os.makedirs(os.path.join(root, split), exist_ok=True)
        out = []
        for i in range(frames):
            img = (rng.random((size, size, 4 if alpha else 3)) * 255).astype(np.uint8)
            iio.imwrite(os.path.join(root, split, f"r_{i}.png"), img)
            pose = rays.orbit_pose(360.0 * i / frames, -30.0, 4.0)
            out.append({"file_path": f"./{split}/r_{i}", "transform_matrix": pose.tolist()})
        with open(os.path.join(root, f"transforms_{split}.json"), "w") as f:
            json.dump({"camera_angle_x": 0.69, "frames": out}, f)
    return str(root)


@pytest.fixture
def blender_dir(tmp_path):
    return write_blender_scene(tmp_path / "scene")


@pytest.fixture(scope="session")
def tiny_embedded(tmp_path_factory):
    """The embedded analytic scene at 16x16 with few views, written once per session."""
    from cheaper_nerf_tf.data import procedural

    root = str(tmp_path_factory.mktemp("embedded16"))
    procedural.write_scene(root, size=16, n_train=6, n_val=2, n_test=2)
    return root
