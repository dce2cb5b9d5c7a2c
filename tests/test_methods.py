"""A method owns its choices: each built-in one's defaults, a flag over them, the record a
run keeps, older runs' settings, and a new method added as one class plus register()."""

import ast
import json
import os

import keras
import numpy as np
import pytest
import tensorflow as tf

from cheaper_nerf_tf import methods
from cheaper_nerf_tf.cli.flags import config_from_flagfile
from cheaper_nerf_tf.config import Config, RenderConfig, TrainConfig
from cheaper_nerf_tf.errors import ConfigError
from cheaper_nerf_tf.methods.hooks import Hook
from cheaper_nerf_tf.rendering.samplers import StratifiedSampler
from cheaper_nerf_tf.training.trainer import Trainer
from conftest import tiny_config

PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                       "cheaper_nerf_tf")
EMBEDDED = "experiments/configs/embedded.flags"


def render_of(method, *flags):
    return config_from_flagfile(EMBEDDED, [f"--method={method}", *flags]).render


def test_each_method_fills_the_settings_it_owns():
    got = {m: render_of(m) for m in methods.names()}
    assert {m: (r.pool_factor, r.density_mask, r.ray_clip) for m, r in got.items()} == {
        "vanilla": (1, False, "none"), "cheaper": (4, True, "none"),
        "cheaper_occ": (4, True, "aabb"), "cheaper_hash": (1, True, "aabb"),
        "cheaper_prop": (1, True, "aabb")}
    assert (got["cheaper_occ"].occ_warmup, got["cheaper_occ"].render_step) == (200, 0)
    assert got["cheaper_prop"].render_step == 0  # the proposal places n_samples
    assert (got["cheaper_hash"].occ_warmup, got["cheaper_hash"].render_step,
            got["cheaper_hash"].march_segments) == (64, -1, 1)
    assert [m for m in methods.names() if methods.get(m).grid] == ["cheaper_occ",
                                                                   "cheaper_hash"]


def test_a_flag_beats_the_method_and_an_unknown_method_is_one_line():
    r = render_of("cheaper_hash", "--pool_factor=4", "--occ_warmup=10", "--nodensity_mask")
    assert (r.pool_factor, r.occ_warmup, r.density_mask) == (4, 10, False)
    assert render_of("vanilla", "--ray_clip=aabb").ray_clip == "aabb"
    with pytest.raises(ConfigError, match="--method='nerfacto' is not one of vanilla, "):
        render_of("nerfacto")
    with pytest.raises(ConfigError, match="cheaper_hash has one field and no fine stage"):
        render_of("cheaper_hash", "--n_importance=8")


def test_an_older_runs_config_reads_as_it_trained():
    """Before methods owned their defaults, cheaper_hash had its own copies of four
    settings and vanilla ignored --pool_factor; before they owned the learning rate it
    read hash_lrate and hash_weight_decay; before the hash field had its own section its
    settings sat in the model's: config_of_record reads each record as the run used it."""
    old = {"render": {"method": "cheaper_hash", "pool_factor": 4, "hash_pool_factor": 1,
                      "occ_warmup": 200, "hash_occ_warmup": 64, "render_step": 0.0,
                      "hash_render_step": -1.0, "march_segments": 0},
           "model": {"netwidth": 128, "hash_levels": 8, "hash_log2_size": 17},
           "train": {"lrate": 1e-3, "hash_lrate": 2e-2, "hash_weight_decay": 1e-5}}
    cfg = methods.config_of_record(old)
    r = cfg.render
    assert (r.pool_factor, r.occ_warmup, r.render_step, r.march_segments) == (1, 64, -1, 1)
    assert (cfg.train.lrate, cfg.train.weight_decay) == (2e-2, 1e-5)
    assert (cfg.hash.hash_levels, cfg.hash.hash_log2_size, cfg.model.netwidth) == (8, 17, 128)
    assert methods.fold_record(methods.fold_record(old)) == methods.fold_record(old)
    # a NeRF method's record: its own lrate, no weight decay
    nerf = methods.config_of_record({"render": {"method": "cheaper_occ", "pool_factor": 4},
                                     "train": {"lrate": 1e-3, "hash_lrate": 1e-2,
                                               "hash_weight_decay": 1e-6}}).train
    assert (nerf.lrate, nerf.weight_decay) == (1e-3, 0.0)
    vanilla = methods.config_of_record({"render": {"method": "vanilla", "pool_factor": 4}})
    assert methods.resolve(vanilla).render.stage_pool_factor("coarse") == 1
    # today's layout has no twins left to read
    with pytest.raises(ConfigError, match="unknown TrainConfig keys"):
        Config.from_dict({"train": {"hash_lrate": 1e-2}})


def test_the_learning_rate_and_weight_decay_are_the_methods():
    for name, (lrate, decay) in {"vanilla": (5e-4, 0.0), "cheaper": (5e-4, 0.0),
                                 "cheaper_occ": (5e-4, 0.0), "cheaper_hash": (1e-2, 1e-6),
                                 "cheaper_prop": (1e-2, 1e-6)}.items():
        t = methods.resolve(Config(render=RenderConfig(method=name))).train
        assert (t.lrate, t.weight_decay) == (lrate, decay), name
        given = methods.resolve(Config(render=RenderConfig(method=name),
                                       train=TrainConfig(lrate=3e-3, weight_decay=0.0))).train
        assert (given.lrate, given.weight_decay) == (3e-3, 0.0)


def test_no_module_outside_methods_tests_a_methods_name():
    """The rest of the package asks the method (methods/legacy.py reads older records)."""
    names = set(methods.names())
    found = []
    for folder, _, files in os.walk(PACKAGE):
        if os.path.basename(folder) == "methods":
            continue
        for name in files:
            if not name.endswith(".py"):
                continue
            path = os.path.join(folder, name)
            for node in ast.walk(ast.parse(open(path).read())):
                if isinstance(node, ast.Compare) and any(
                        isinstance(c, ast.Constant) and c.value in names
                        for c in [node.left, *node.comparators]):
                    found.append(f"{os.path.relpath(path, PACKAGE)}:{node.lineno}")
    assert not found, "method names compared outside methods/: " + ", ".join(found)


class CountSteps(Hook):
    def __init__(self):
        self.steps = []

    def after_step(self, info):
        self.steps.append(info.step)


class Toy(methods.Method):
    """A new method in one class: Cheaper-NeRF's mask with pairs pooled, trained by SGD,
    with a hook of its own."""

    name = "toy"
    defaults = {"pool_factor": 2, "density_mask": True}

    def __init__(self):
        self.counter = CountSteps()

    def make_optimizer(self, cfg, variables=()):
        return keras.optimizers.SGD(learning_rate=cfg.train.lrate)

    def hooks(self, trainer):
        return [self.counter]


@pytest.fixture
def toy():
    method = methods.register(Toy())
    yield method
    methods.unregister("toy")


def test_a_registered_method_trains_resumes_and_is_recorded(tiny_embedded, tmp_path, toy):
    cfg = tiny_config(tiny_embedded, tmp_path / "run", "toy", max_steps=3, image_every=0)
    trainer = Trainer(cfg, log=lambda s: None)
    stats = trainer.train()
    assert stats["steps_run"] == 3 and np.isfinite(stats["loss"]) and toy.counter.steps == [1, 2, 3]
    assert isinstance(trainer.optimizer, keras.optimizers.SGD)
    assert trainer.coarse.pool_factor == 2 and trainer.fine.pool_factor == 2
    with open(tmp_path / "run" / "config.json") as f:
        recorded = json.load(f)["render"]
    assert (recorded["method"], recorded["pool_factor"], recorded["density_mask"]) == (
        "toy", 2, True)
    again = Trainer(cfg.replace(train={"max_steps": 4}), log=lambda s: None)
    assert again.train()["steps_run"] == 1 and toy.counter.steps[-1] == 4


class EvenSampler(StratifiedSampler):
    """A new sampler in one class: the stratified samples, with each ray's opacity as a
    loss term of its own."""

    def loss_terms(self, samples, out):
        return {"opacity": out.acc}


class ToyLoss(methods.Method):
    """A method that brings a sampler and a loss term: the trainer knows neither."""

    name = "toy_loss"
    fine_stage = False

    def build_sampler(self, cfg, scene, box, step):
        return EvenSampler(cfg.render.n_samples)

    def losses(self, cfg, rendered, target):
        out = super().losses(cfg, rendered, target)
        out["opacity"] = 1e-3 * tf.reduce_mean(rendered.terms["opacity"])
        return out


def test_a_new_sampler_and_a_loss_term_train_and_are_logged_by_name(tiny_embedded, tmp_path):
    """The train step sums the method's terms in order and logs each (train/loss_<name>);
    training/ names none of them."""
    methods.register(ToyLoss())
    try:
        cfg = tiny_config(tiny_embedded, tmp_path / "run", "toy_loss", max_steps=2,
                          image_every=0).replace(render={"n_importance": 0})
        trainer = Trainer(cfg, log=lambda s: None)
        assert isinstance(trainer.sampler, EvenSampler)
        stats = trainer.train()
    finally:
        methods.unregister("toy_loss")
    assert stats["steps_run"] == 2
    assert stats["loss_opacity"] > 0 and stats["loss_rgb_coarse"] > 0
    assert stats["loss"] == pytest.approx(stats["loss_rgb_coarse"] + stats["loss_opacity"])
    training = os.path.join(PACKAGE, "training")
    for name in os.listdir(training):
        if name.endswith(".py"):
            text = open(os.path.join(training, name)).read()
            for term in ("interlevel", "distortion", "rgb_coarse"):
                assert term not in text, f"training/{name} names the loss term {term}"


def test_a_methods_training_is_a_function_of_its_seed():
    """experiments/fingerprint.py, the check a refactor keeps every method bit-identical
    by, reads the same digests twice in one process (a marcher and a proposal run)."""
    import tempfile

    from cheaper_nerf_tf.data import procedural
    from experiments.fingerprint import fingerprint

    root = tempfile.mkdtemp()
    procedural.write_scene(os.path.join(root, "scene"), size=16, n_train=6, n_val=2, n_test=2)
    for case in ("hash_march", "prop"):
        first, again = (fingerprint(case, os.path.join(root, "scene"), os.path.join(root, r), 4)
                        for r in ("a", "b"))
        assert first == again and len(first["losses"]) == 4
