"""--appearance: each training photo's colour transform (rendering/appearance.py), centred
so that the mean photo is the field alone; trained, checkpointed and resumed with the run."""

import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf.errors import UserError
from cheaper_nerf_tf.rendering.appearance import PhotoColour
from conftest import tiny_config


def test_each_photo_gets_its_own_transform_and_their_mean_is_the_identity():
    rng = np.random.default_rng(0)
    colour = PhotoColour(4)
    a = rng.normal(0, 0.1, (4, 3, 3)).astype(np.float32)
    b = rng.normal(0, 0.1, (4, 3)).astype(np.float32)
    colour.matrix.assign(a)
    colour.offset.assign(b)
    rgb = rng.uniform(size=(6, 3)).astype(np.float32)
    photo = np.array([0, 1, 2, 3, 3, 0])
    got = colour(tf.constant(rgb), tf.constant(photo)).numpy()
    ac, bc = a - a.mean(0), b - b.mean(0)
    want = np.stack([rgb[r] @ (np.eye(3) + ac[p]) + bc[p] for r, p in enumerate(photo)])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # the photos' transforms average to the identity: a held-out view renders as the field
    mean = np.mean([colour(tf.constant(rgb), tf.fill([6], p)).numpy() for p in range(4)], 0)
    np.testing.assert_allclose(mean, rgb, rtol=1e-5, atol=1e-6)


def test_a_fresh_code_is_the_identity_and_its_gradient_reaches_the_codes():
    colour = PhotoColour(3)
    rgb = tf.constant([[0.2, 0.4, 0.6], [0.9, 0.1, 0.5]])
    photo = tf.constant([0, 2])
    with tf.GradientTape() as tape:
        out = colour(rgb, photo)
        loss = tf.reduce_sum(tf.square(out - 0.5))
    np.testing.assert_array_equal(out.numpy(), rgb.numpy())
    grads = tape.gradient(loss, colour.trainable_variables)
    assert all(float(tf.reduce_max(tf.abs(g))) > 0 for g in grads)
    # a photo no ray came from still moves (the centring spreads each step over all)
    assert float(tf.reduce_max(tf.abs(grads[1][1]))) > 0


def test_a_run_with_appearance_trains_its_codes_and_resumes_them(tiny_embedded, tmp_path):
    from cheaper_nerf_tf.training.trainer import Trainer

    cfg = tiny_config(tiny_embedded, tmp_path / "run", max_steps=3, image_every=0,
                      appearance=True)
    trainer = Trainer(cfg, log=lambda s: None)
    assert trainer.appearance.num_photos == len(trainer.scene.splits["train"])
    trainer.train()
    codes = trainer.appearance.matrix.numpy()
    assert np.abs(codes).max() > 0  # the optimizer moved them
    again = Trainer(cfg, log=lambda s: None)
    again.restore()
    np.testing.assert_array_equal(again.appearance.matrix.numpy(), codes)
    # left open, the setting follows the run's record: it resumes with its codes
    open_ = Trainer(tiny_config(tiny_embedded, tmp_path / "run", max_steps=3, image_every=0),
                    log=lambda s: None)
    assert open_.appearance is not None
    # typed off, the folder of a run with codes is refused (a shape setting)
    plain = tiny_config(tiny_embedded, tmp_path / "run", max_steps=3, image_every=0,
                        appearance=False)
    with pytest.raises(UserError, match="appearance"):
        Trainer(plain, log=lambda s: None).restore()


def test_an_older_run_keeps_what_it_trained_with_when_the_kind_default_changes(tmp_path):
    import json

    from cheaper_nerf_tf.config import Config, TrainConfig
    from cheaper_nerf_tf.training.rundir import recorded_open_settings

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    open_cfg = Config(train=TrainConfig(run_dir=str(run)))
    (run / "config.json").write_text(json.dumps({"train": {"batch_size": 1024}}))
    assert recorded_open_settings(str(run), open_cfg) == {}  # no checkpoint: a new run
    (run / "checkpoints" / "checkpoint").write_text("")
    # recorded before --appearance and --empty_near existed: trained without either
    assert recorded_open_settings(str(run), open_cfg) == {
        "train": {"appearance": False, "empty_near": 0.0}}
    (run / "config.json").write_text(json.dumps({"train": {"appearance": True,
                                                           "empty_near": 0.01}}))
    assert recorded_open_settings(str(run), open_cfg) == {
        "train": {"appearance": True, "empty_near": 0.01}}
    typed = Config(train=TrainConfig(run_dir=str(run), appearance=False, empty_near=0.0))
    assert recorded_open_settings(str(run), typed) == {}  # typed: check_settings decides
    fresh = Config(train=TrainConfig(run_dir=str(run), fresh=True))
    assert recorded_open_settings(str(run), fresh) == {}
