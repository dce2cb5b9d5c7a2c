"""A method owns its choices: each built-in one's defaults, a flag over them, the record a
run keeps, older runs' settings, and a new method added as one class plus register()."""

import ast
import json
import os

import keras
import numpy as np
import pytest

from cheaper_nerf_tf import methods
from cheaper_nerf_tf.cli.flags import config_from_flagfile
from cheaper_nerf_tf.config import Config
from cheaper_nerf_tf.errors import ConfigError
from cheaper_nerf_tf.methods.hooks import Hook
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
        "cheaper_occ": (4, True, "aabb"), "cheaper_hash": (1, True, "aabb")}
    assert (got["cheaper_occ"].occ_warmup, got["cheaper_occ"].render_step) == (200, 0)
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
    settings and vanilla ignored --pool_factor: Config.from_dict reads such a record as
    the run used it."""
    old = {"render": {"method": "cheaper_hash", "pool_factor": 4, "hash_pool_factor": 1,
                      "occ_warmup": 200, "hash_occ_warmup": 64, "render_step": 0.0,
                      "hash_render_step": -1.0, "march_segments": 0}}
    r = Config.from_dict(old).render
    assert (r.pool_factor, r.occ_warmup, r.render_step, r.march_segments) == (1, 64, -1, 1)
    vanilla = Config.from_dict({"render": {"method": "vanilla", "pool_factor": 4}})
    assert methods.resolve(vanilla).render.stage_pool_factor("coarse") == 1


def test_no_module_outside_methods_tests_a_methods_name():
    """The rest of the package asks the method (config_legacy.py reads older runs' records)."""
    names = set(methods.names())
    found = []
    for folder, _, files in os.walk(PACKAGE):
        if os.path.basename(folder) == "methods":
            continue
        for name in files:
            if not name.endswith(".py") or (name == "config_legacy.py" and folder == PACKAGE):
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
