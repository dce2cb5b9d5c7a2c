"""The house's plan, checked: runs trained before a refactor still resume after it."""

import os
import shutil
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "fixtures"))

import make_checkpoint_v1 as v1  # noqa: E402


def test_a_run_trained_before_the_package_move_resumes(tmp_path):
    """tests/fixtures/checkpoint_v1 was written by the code before the package layout
    moved (commit 80ba4e7): today's code restores every variable, renders the same
    colours and keeps training it."""
    from cheaper_nerf_tf.config import Config
    from cheaper_nerf_tf.datasets import procedural
    from cheaper_nerf_tf.train_lib import Trainer

    scene = str(tmp_path / "scene")
    procedural.write_scene(scene, size=16, n_train=6, n_val=2, n_test=2)
    run = str(tmp_path / "run")
    shutil.copytree(v1.OUT, run)
    s = {k: dict(v) for k, v in v1.SETTINGS.items()}
    s["data"]["data_dir"] = scene
    s["train"].update(run_dir=run, max_steps=6)
    expected = np.load(os.path.join(v1.OUT, "expected.npz"))
    trainer = Trainer(Config().replace(**s), log=lambda m: None)
    assert trainer.restore() == int(expected["step"]) == 4
    out = trainer.make_render_fn()(*v1.probe_rays())
    np.testing.assert_allclose(out["rgb"].numpy(), expected["rgb"], atol=1e-5)
    np.testing.assert_allclose(out["acc"].numpy(), expected["acc"], atol=1e-5)
    np.testing.assert_array_equal(trainer.grid.occupied.numpy(), expected["occupied"])
    stats = trainer.train()
    assert stats["steps_run"] == 2 and trainer.step_value == 6
